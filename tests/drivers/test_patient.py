"""Virtual patient and recovery model: minimum-jerk reaches, impairments, reproducibility."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import curve_fit

from rehabdata.config import Config
from rehabdata.drivers.patient import PatientParams, VirtualPatient, movement_time, preset
from rehabdata.drivers.physics import RobotSim
from rehabdata.drivers.recovery import RecoveryModel

START = (0.0, 0.30)
TARGET = (0.0, 0.44)  # a 0.14 m centre-out reach
FS = 100.0


def sparc(v: np.ndarray, fs: float, fc: float = 10.0, amp: float = 0.05, pad: int = 4) -> float:
    """SPARC from METRICS.md (Balasubramanian et al. 2015), written out here independently."""
    nfft = int(2 ** (math.ceil(math.log2(len(v))) + pad))
    f = np.arange(nfft) * fs / nfft
    mag = np.abs(np.fft.fft(v, nfft))
    mag = mag / mag.max()
    keep = f <= fc
    f, mag = f[keep], mag[keep]
    idx = np.flatnonzero(mag >= amp)
    f, mag = f[idx[0] : idx[-1] + 1], mag[idx[0] : idx[-1] + 1]
    return float(-np.sum(np.hypot(np.diff(f) / (f[-1] - f[0]), np.diff(mag))))


def test_sparc_helper_matches_the_published_reference():
    t = np.arange(-1, 1, 0.01)
    assert sparc(np.exp(-5 * t**2), 100) == pytest.approx(-1.41403, abs=1e-5)


def mj_speed(t, t0, T, D):
    tau = np.clip((t - t0) / T, 0, 1)
    return D / T * 30 * tau**2 * (1 - tau) ** 2


def mj_fit_residual(t: np.ndarray, v: np.ndarray) -> float:
    """Normalised RMS deviation of a speed profile from its best-fit minimum-jerk profile."""
    pk = int(np.argmax(v))
    p0 = (t[pk] - 0.5, 1.0, float(np.trapezoid(v, t)))
    popt, _ = curve_fit(mj_speed, t, v, p0=p0, maxfev=20000)
    return float(np.sqrt(np.mean((v - mj_speed(t, *popt)) ** 2)) / v.max())


def _moving(r):
    v = r["speed"]
    on = np.flatnonzero(v > 0.1 * v.max())
    return r["t"][on[0] : on[-1] + 1], v[on[0] : on[-1] + 1]


@pytest.mark.parametrize("mt,dist", [(0.9, 0.14), (0.6, 0.14), (1.3, 0.14), (0.9, 0.07)])
def test_healthy_reach_is_minimum_jerk_with_its_parameters(mt, dist):
    params = PatientParams(movement_time=mt)
    p = VirtualPatient(params, seed=1)
    target = (START[0], START[1] + dist)
    r = p.simulate_reach(START, target, fs=1000.0)
    T = movement_time(params, dist)
    v = r["speed"]
    assert v.max() == pytest.approx(1.875 * dist / T, rel=5e-3)
    # peak at the middle of the movement, which starts after the reaction time
    onset = r["onset"]
    assert abs(onset - params.reaction_time) < 5 * params.reaction_jitter
    assert r["t"][np.argmax(v)] == pytest.approx(onset + T / 2, abs=2e-3)
    # duration above 10 % of peak: 16 tau^2 (1 - tau)^2 >= 0.1
    ta = (1 - math.sqrt(1 - 4 * math.sqrt(0.1 / 16))) / 2
    tm, _ = _moving(r)
    assert tm[-1] - tm[0] == pytest.approx(T * (1 - 2 * ta), abs=3e-3)
    # bell shape: the whole profile is the analytic one
    assert np.abs(v - mj_speed(r["t"], onset, T, dist)).max() < 0.01 * v.max()
    assert np.linalg.norm(r["pos"][-1] - target) < 1e-4


def test_reach_with_the_robot_transparent():
    """The patient moves the unpowered five-bar: slower (the robot's inertia is unknown to the
    patient's feed-forward) but a single bell-shaped reach to the target."""
    pat = VirtualPatient("healthy", seed=2)
    sim = RobotSim(Config(), patient=pat)
    p0 = sim.truth()["hand_pos"]
    target = p0 + np.array([0.0, 0.14])
    pat.show_target(target)
    speed, pos = [], []
    for _ in range(500):
        sim.advance(0.004)
        tr = sim.truth()
        speed.append(np.hypot(*tr["hand_vel"]))
        pos.append(tr["hand_pos"])
    speed = np.array(speed)
    T = movement_time(pat.params, 0.14)
    assert speed.max() == pytest.approx(1.875 * 0.14 / T, rel=0.25)
    assert np.linalg.norm(pos[-1] - target) < 0.01
    sm = np.convolve(speed, np.ones(5) / 5, mode="same")
    peaks = [i for i in range(1, len(sm) - 1) if sm[i] > sm[i - 1] and sm[i] >= sm[i + 1]]
    assert len([i for i in peaks if sm[i] > 0.2 * sm.max()]) == 1


def test_impairment_makes_the_speed_profile_less_smooth():
    res = {}
    for name in ("healthy", "moderate", "severe"):
        sp, dev = [], []
        for seed in range(5):
            r = VirtualPatient(name, seed=seed).simulate_reach(START, TARGET, fs=FS)
            t, v = _moving(r)
            sp.append(sparc(v, FS))
            dev.append(mj_fit_residual(t, v))
        res[name] = (np.mean(sp), np.mean(dev))
    h, m, s = res["healthy"], res["moderate"], res["severe"]
    assert h[1] < 0.03  # healthy: the minimum-jerk profile itself
    assert m[1] > 3 * h[1] and s[1] > m[1] * 0.9
    assert m[0] < h[0] - 0.1 and s[0] < m[0]


def test_same_seed_same_reach_and_seeds_differ():
    a = VirtualPatient("moderate", seed=4).simulate_reach(START, TARGET)
    b = VirtualPatient("moderate", seed=4).simulate_reach(START, TARGET)
    c = VirtualPatient("moderate", seed=5).simulate_reach(START, TARGET)
    assert np.array_equal(a["pos"], b["pos"]) and np.array_equal(a["emg"], b["emg"])
    n = min(len(a["pos"]), len(c["pos"]))
    assert not np.allclose(a["pos"][:n], c["pos"][:n])


def test_passive_hand_only_damps():
    p = VirtualPatient("passive")
    fx, fy = p.force(0.0, 0.0, 0.3, 0.2, -0.1)
    b = p.params.passive_damping
    assert (fx, fy) == pytest.approx((-b * 0.2, b * 0.1))
    p.show_target((0.1, 0.4))
    assert p.force(1.0, 0.0, 0.3, 0.0, 0.0) == (0.0, 0.0)  # ignores targets


def test_weakness_scales_the_force():
    f = []
    for w in (0.0, 0.5):
        p = VirtualPatient(PatientParams(weakness=w), seed=0)
        p.force(0.0, 0.0, 0.3, 0.0, 0.0)
        p.show_target((0.0, 0.44))
        p.force(0.0, 0.0, 0.3, 0.0, 0.0)
        f.append(np.array(p.force(0.5, 0.0, 0.3, 0.0, 0.0)))  # hand held back mid-reach
    assert np.linalg.norm(f[1]) == pytest.approx(0.5 * np.linalg.norm(f[0]), rel=1e-9)


def test_spasticity_resists_fast_movement_only():
    p = VirtualPatient(PatientParams(spasticity=20.0, passive_damping=0.0))
    assert p.force(0.0, 0, 0, 0.04, 0.0) == (0.0, 0.0)  # below the catch speed
    fx, _ = p.force(0.01, 0, 0, 0.30, 0.0)
    assert fx == pytest.approx(-20.0 * (0.30 - 0.05))


def test_tremor_frequency():
    params = PatientParams(tremor_amplitude=1.0, tremor_freq=5.0)
    r = VirtualPatient(params, seed=0).simulate_reach(START, START, fs=200.0, duration=6.0)
    acc = np.gradient(r["vel"], 1 / 200.0, axis=0)
    acc = acc[200:] - acc[200:].mean(0)
    spec = np.abs(np.fft.rfft(acc, axis=0)).sum(1)
    f = np.fft.rfftfreq(len(acc), 1 / 200.0)
    assert f[np.argmax(spec)] == pytest.approx(5.0, abs=0.2)


def test_spasm_rate_is_poisson():
    params = PatientParams(spasm_rate=6.0, spasm_force=5.0)
    p = VirtualPatient(params, seed=3)
    onsets = 0
    prev = False
    for i in range(60000):  # 10 min at 100 Hz
        p.force(i * 0.01, 0, 0, 0, 0)
        onsets += p.in_spasm and not prev
        prev = p.in_spasm
    # bursts can merge, so count at most the expected 60, at least 60 - 4 sigma - merges
    assert 35 <= onsets <= 60 + 4 * math.sqrt(60)


def test_range_of_motion_limits_the_reach():
    params = PatientParams(rom_radius=0.08)
    r = VirtualPatient(params).simulate_reach(START, TARGET)
    assert np.linalg.norm(r["pos"][-1] - np.array(START)) == pytest.approx(0.08, abs=1e-3)


def test_fatigue_lowers_strength_with_active_time():
    params = PatientParams(fatigue=0.4, fatigue_time=100.0)
    p = VirtualPatient(params)
    p.force(0.0, 0, 0.3, 0, 0)
    p.show_target((0.0, 0.35))
    for i in range(1, 10001):
        p.force(i * 0.02, 0, 0.3, 0, 0)  # 200 s engaged
    expected = 1 - 0.4 * (1 - math.exp(-200.0 / 100.0))
    assert p.strength() == pytest.approx(expected, rel=1e-2)


def test_emg_rises_with_effort():
    r = VirtualPatient(PatientParams(stiffness=400), seed=0).simulate_reach(START, TARGET, fs=FS)
    emg = r["emg"].sum(1)
    rest = emg[r["t"] < r["onset"]]
    move = emg[(r["t"] > r["onset"]) & (r["t"] < r["onset"] + 0.3)]
    assert move.mean() > 2 * rest.mean() + 1e-3


def test_preset_names():
    assert preset("healthy") == PatientParams()
    assert preset("severe").impaired and not preset("healthy").impaired
    with pytest.raises(ValueError):
        preset("nope")


# --- recovery ------------------------------------------------------------------------------
def test_recovery_profiles():
    base = preset("moderate")
    imp = RecoveryModel(base, "improving", seed=1)
    assert imp.params(0) == base
    w = [imp.params(s).weakness for s in range(0, 40)]
    assert w[-1] < 0.5 * w[0]
    assert np.mean(w[30:]) < np.mean(w[10:20]) < np.mean(w[:5])
    assert all(PatientParams().weakness <= x < 1 for x in w)
    stable = RecoveryModel(base, "stable", seed=1)
    s = [stable.params(i).spasticity for i in range(30)]
    assert abs(np.mean(s) - base.spasticity) < 0.1 * base.spasticity and np.std(s) > 0
    worse = RecoveryModel(base, "worsening", seed=1)
    assert worse.params(30).spasticity > 1.3 * base.spasticity
    assert worse.params(30).rom_radius < base.rom_radius


def test_recovery_is_seeded_and_order_free():
    m = RecoveryModel(preset("severe"), "improving", seed=7)
    a = [m.params(i) for i in range(10)]
    b = [m.params(i) for i in reversed(range(10))][::-1]
    assert a == b
    assert RecoveryModel(preset("severe"), "improving", seed=8).params(5) != a[5]
    with pytest.raises(ValueError):
        RecoveryModel(preset("severe"), "sideways")
