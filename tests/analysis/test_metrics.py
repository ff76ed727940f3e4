"""Metrics against published reference values, analytic cases and monalysa."""

from __future__ import annotations

import math

import numpy as np
import pytest
from monalysa.quality import smoothness as mq

from rehabdata.analysis import metrics as m


def mj_speed(n: int) -> np.ndarray:
    tau = np.linspace(0, 1, n)
    return 30 * tau**4 - 60 * tau**3 + 30 * tau**2


# ------------------------------------------------------------------ METRICS.md reference table


def test_gaussian_reference_values():
    t = np.arange(-1, 1, 0.01)
    v = np.exp(-5 * t**2)
    assert m.sparc(v, 100) == pytest.approx(-1.41403, abs=1e-5)
    assert m.ldlj(v, 100) == pytest.approx(-5.81636, abs=1e-5)
    assert m.dlj(v, 100) == pytest.approx(-335.74684, abs=1e-5)


def test_minimum_jerk_reference_values():
    t = np.arange(0, 1, 0.01)
    v = 30 * t**4 - 60 * t**3 + 30 * t**2
    assert m.sparc(v, 100) == pytest.approx(-1.405829, abs=1e-5)
    v = mj_speed(1001)
    assert m.sparc(v, 1000) == pytest.approx(-1.40243, abs=1e-5)
    assert m.ldlj(v, 1000) == pytest.approx(-5.32003, abs=1e-5)


@pytest.mark.parametrize("duration", [0.5, 1.0, 2.0])
def test_sparc_of_minimum_jerk_independent_of_duration(duration):
    fs = 1000
    n = int(round(duration * fs)) + 1
    assert m.sparc(mj_speed(n) / duration, fs) == pytest.approx(-1.40243, abs=1e-5)


def test_submovements_are_less_smooth():
    fs = 250
    one = mj_speed(251)
    two = np.concatenate([mj_speed(126), mj_speed(126)])
    assert m.sparc(two, fs) < m.sparc(one, fs)
    assert m.ldlj(two, fs) < m.ldlj(one, fs)
    assert m.n_speed_peaks(one) == 1
    assert m.n_speed_peaks(two) == 2


# --------------------------------------------------------------------- monalysa, 1,000 profiles


def _random_profile(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    fs = float(rng.choice([100.0, 200.0, 250.0, 500.0]))
    dur = rng.uniform(0.3, 3.0)
    n = max(5, int(dur * fs))
    t = np.linspace(0, dur, n)
    v = np.zeros(n)
    for _ in range(rng.integers(1, 5)):  # overlapping minimum-jerk submovements
        t0 = rng.uniform(0, 0.6 * dur)
        d = rng.uniform(0.15, max(0.16, dur - t0))
        tau = np.clip((t - t0) / d, 0, 1)
        v += rng.uniform(0.05, 0.6) * (30 * tau**4 - 60 * tau**3 + 30 * tau**2) / d
    if rng.random() < 0.5:  # noisy half
        v = np.abs(v + rng.normal(0, rng.uniform(0.001, 0.05) * v.max(), n))
    return v, fs


def test_agreement_with_monalysa_on_1000_profiles():
    rng = np.random.default_rng(7)
    worst_s = worst_l = 0.0
    for _ in range(1000):
        v, fs = _random_profile(rng)
        ref_s = mq.sparc(v, fs)[0]
        ref_l = mq.log_dimensionless_jerk(v, fs)
        worst_s = max(worst_s, abs(m.sparc(v, fs) - ref_s))
        worst_l = max(worst_l, abs(m.ldlj(v, fs) - ref_l))
    assert worst_s < 1e-9
    assert worst_l < 1e-9


# ------------------------------------------------------------------------- edge-case contract


@pytest.mark.parametrize("f", [m.sparc, m.ldlj])
def test_smoothness_edge_cases(f):
    with pytest.raises(m.MetricError):
        f([], 100)
    with pytest.raises(m.MetricError):
        f([1.0, 2.0], 100)
    with pytest.raises(ValueError):
        f(mj_speed(50), 0)
    assert math.isnan(f(np.zeros(50), 100))
    v = mj_speed(50)
    v[10] = np.nan
    assert math.isnan(f(v, 100))


def test_ldlj_constant_speed_is_nan():
    assert math.isnan(m.ldlj(np.full(50, 0.3), 100))


def test_sparc_constant_speed_is_a_box():
    # a constant speed is a box with jumps at both ends: its sinc spectrum has side lobes, so
    # it is finite and less smooth than minimum jerk
    s = m.sparc(np.full(64, 0.3), 100)
    assert math.isfinite(s) and s < m.sparc(mj_speed(64), 100)


def test_speed_profile_shape_metrics_minimum_jerk():
    v = mj_speed(100001)
    assert m.speed_metric(v) == pytest.approx(8 / 15, abs=1e-4)
    assert m.time_to_peak(v) == pytest.approx(50.0, abs=1e-3)
    assert m.peak_speed(v) == pytest.approx(1.875, abs=1e-6)  # 30/16
    assert m.mean_speed(v) == pytest.approx(1.0, abs=1e-4)
    assert math.isnan(m.speed_metric(np.zeros(10)))
    assert math.isnan(m.time_to_peak(np.zeros(10)))
    assert m.n_speed_peaks(np.zeros(10)) == 0
    with pytest.raises(m.MetricError):
        m.speed_metric([])


# -------------------------------------------------------------------------------- geometry


def semicircle(r=0.1, n=20001):
    th = np.linspace(np.pi, 0, n)
    return np.c_[r * np.cos(th), r * np.sin(th)]


def test_semicircle_path_length_ratio_and_deviation():
    p = semicircle()
    assert m.path_length_ratio(p) == pytest.approx(math.pi / 2, rel=1e-6)
    d = m.perpendicular_deviations(p, p[0], p[-1])
    assert d["max"] == pytest.approx(0.1, rel=1e-9)
    assert d["mean"] == pytest.approx(0.2 / math.pi, rel=1e-4)
    assert d["rmse"] == pytest.approx(0.1 / math.sqrt(2), rel=1e-4)


def test_straight_line_is_ideal():
    p = np.c_[np.linspace(0, 0.14, 100), np.zeros(100)]
    assert m.path_length_ratio(p, [0, 0], [0.14, 0]) == pytest.approx(1.0)
    assert m.perpendicular_deviations(p, [0, 0], [0.14, 0])["max"] == 0
    with pytest.raises(m.MetricError):
        m.path_length_ratio(np.zeros((5, 2)))


def test_initial_direction_error_of_a_rotated_first_submovement():
    # first submovement heads 30 deg off the target, a correction follows
    ang = math.radians(30)
    n = 200
    s1 = np.cumsum(mj_speed(n)) / n * 0.1
    first = np.c_[s1 * math.cos(ang), s1 * math.sin(ang)]
    end1 = first[-1]
    target = np.array([0.14, 0.0])
    s2 = (np.cumsum(mj_speed(n)) / n)[:, None]
    second = end1 + s2 / s2[-1] * (target - end1)
    pos = np.vstack([first, second])
    spd = np.concatenate([mj_speed(n) * 0.1, mj_speed(n) * np.linalg.norm(target - end1)])
    assert m.initial_direction_error(pos, spd, target) == pytest.approx(ang, abs=2e-3)


def test_the_first_speed_minimum_is_not_a_wiggle_of_noise():
    """Two submovements, the first with a wiggle of 2 % of its peak speed on its way down (what
    sensor noise leaves after the 10 Hz filter): the first speed minimum is the one between
    the two, where the first submovement ends, not the wiggle (which it was at sample 120)."""
    n = 200
    v1 = mj_speed(n)
    k = int(0.6 * n)  # on the way down
    v1[k : k + 8] += 0.02 * v1.max() * np.sin(np.linspace(0.0, 2 * np.pi, 8))
    spd = np.concatenate([v1, 0.6 * mj_speed(n)])
    i = m.first_speed_minimum(spd)
    assert n - 3 <= i <= n + 2, i  # (the bells meet at zero speed between samples n-1 and n)


def test_endpoint_error():
    assert m.endpoint_error([0.03, 0.04], [0, 0]) == pytest.approx(0.05)


def test_circle_axis_ratio_and_radius_error():
    th = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    ellipse = np.c_[0.1 * np.cos(th), 0.05 * np.sin(th)]
    assert m.circle_axis_ratio(ellipse) == pytest.approx(0.5, rel=1e-9)
    circle = np.c_[0.1 * np.cos(th), 0.1 * np.sin(th)] + [0.2, 0.3]
    assert m.circle_axis_ratio(circle) == pytest.approx(1.0, rel=1e-9)
    assert m.radius_error(circle, [0.2, 0.3], 0.12) == pytest.approx(0.02, rel=1e-9)
    assert math.isnan(m.circle_axis_ratio(np.zeros((10, 2))))


def test_workspace_area_reference_and_degenerate():
    th = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    c = 0.1 * np.c_[np.cos(th), np.sin(th)]
    assert m.workspace_area(c) == pytest.approx(0.0314143, abs=1e-7)
    assert m.workspace_area(np.zeros((0, 2))) == 0.0
    assert m.workspace_area(np.c_[np.linspace(0, 1, 10), np.linspace(0, 1, 10)]) == 0.0
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [np.nan, 0]])
    assert m.workspace_area(sq) == pytest.approx(1.0)


def test_tracking_error_against_a_polyline():
    curve = np.array([[0, 0], [1, 0], [1, 1]])
    pts = np.array([[0.5, 0.1], [1.2, 0.5], [2.0, 2.0]])
    e = m.tracking_error(pts, curve)
    assert e["max"] == pytest.approx(math.hypot(1, 1))
    assert e["mean"] == pytest.approx((0.1 + 0.2 + math.sqrt(2)) / 3)


# ------------------------------------------------------------------------------- force, work


def test_robot_work_split_and_assistance_fraction():
    fs = 100.0
    n = 200  # 2 s
    vel = np.tile([0.1, 0.0], (n, 1))
    f = np.tile([5.0, 1.0], (n, 1))
    f[100:] *= -1  # resists for the second second
    w = m.robot_work(f, vel, fs)
    assert w["assisting"] == pytest.approx(5 * 0.1 * 1.0)
    assert w["resisting"] == pytest.approx(-5 * 0.1 * 1.0)
    assert w["total"] == pytest.approx(0.0)
    patient = np.tile([15.0, 0.0], (n, 1))
    # robot +0.5 J, patient +3.0 J
    assert m.assistance_fraction(f, patient, vel, fs) == pytest.approx(0.5 / 3.5)
    assert math.isnan(m.assistance_fraction(f * 0, patient * 0, vel, fs))
    fm = m.interaction_force(np.tile([3.0, 4.0], (10, 1)))
    assert fm == {"mean": pytest.approx(5.0), "peak": pytest.approx(5.0)}


def test_active_movement_index():
    p = np.c_[np.linspace(0, 1, 101), np.zeros(101)]
    mask = np.zeros(101, bool)
    mask[75:] = True
    assert m.active_movement_index(p, mask) == pytest.approx(0.75)
    assert m.active_movement_index(p, np.zeros(101, bool)) == pytest.approx(1.0)
    assert math.isnan(m.active_movement_index(np.zeros((5, 2)), np.zeros(5, bool)))


# ------------------------------------------------------------------------------------ EMG


def test_emg_onset_against_rest_threshold():
    rng = np.random.default_rng(1)
    fs = 1000.0
    x = np.abs(rng.normal(5, 1, 3000))
    x[1700:] += 30  # activation at 1.7 s
    on = m.emg_onset(x, fs, rest_end=1000)
    assert on == 1700
    assert m.emg_onset(np.abs(rng.normal(5, 1, 3000)), fs, 1000, k=6) is None
    with pytest.raises(m.MetricError):
        m.emg_onset(x, fs, rest_end=1)


# ------------------------------------------------------------------------------- filtering


def test_lowpass_then_differentiate_recovers_the_analytic_velocity():
    fs = 250.0
    t = np.arange(0, 2, 1 / fs)
    pos = np.c_[0.1 * np.sin(2 * np.pi * 0.5 * t), np.zeros_like(t)]
    noisy = pos + np.random.default_rng(0).normal(0, 2e-5, pos.shape)
    v = m.velocity(noisy, fs)
    truth = 0.1 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t)
    inner = slice(25, -25)
    assert np.max(np.abs(v[inner, 0] - truth[inner])) < 5e-3
    raw = np.gradient(noisy[:, 0], 1 / fs)
    assert np.std(raw[inner] - truth[inner]) > 2 * np.std(v[inner, 0] - truth[inner])
    with pytest.raises(m.MetricError):
        m.lowpass(np.zeros(2), fs)
    with pytest.raises(m.MetricError):
        m.lowpass(np.zeros(50), fs, fc=200)
    assert "filtfilt" in m.FILTER_DESCRIPTION


def test_a_single_number_or_a_nan_rate_is_a_metric_error():
    from rehabdata.analysis.segmentation import segment_reach

    for f in (lambda: m.sparc(5.0, 100), lambda: m.n_speed_peaks(np.float64(1)),
              lambda: segment_reach(np.ones(10), float("nan"))):  # fmt: skip
        with pytest.raises(m.MetricError):
            f()
