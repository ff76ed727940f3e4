"""Impedance law, levels, perturbations and closed-loop acceptance on the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rehabdata.config import Config, config_from_dict, serial2r_config
from rehabdata.control import (
    PerturbationGenerator,
    channel_force,
    gravity_torque,
    impedance_force,
    level_params,
)
from rehabdata.kinematics import robot_from_config
from rehabdata.schema import Phase, Safety

CFGS = {
    "fivebar": Config(),
    "serial2r-tabletop": serial2r_config("tabletop"),
    "serial2r-vertical": serial2r_config("vertical"),
}


def test_impedance_force_analytic():
    f = impedance_force([0, 0], [0.1, 0], [0.01, 0.02], [0, 0], 500.0, 20.0, ff=np.array([1, 0]))
    assert np.allclose(f, [500 * 0.01 - 20 * 0.1 + 1, 500 * 0.02])
    K = np.diag([100.0, 300.0])
    assert np.allclose(impedance_force([0, 0], [0, 0], [0.1, 0.1], [0, 0], K, 0.0), [10, 30])


@pytest.mark.parametrize("name", list(CFGS))
def test_joint_torques_do_the_same_virtual_work(name):
    r = robot_from_config(CFGS[name].robot)
    q = r.inverse_kinematics(np.array([0.02, 0.33]) if r.name == "fivebar" else [-0.15, 0.1])
    F, qd, h = np.array([3.0, -2.0]), np.array([0.3, -0.2]), 1e-6
    tau = r.joint_torques(q, F)
    pdot = (r.forward_kinematics(q + h * qd) - r.forward_kinematics(q - h * qd)) / (2 * h)
    assert tau @ qd == pytest.approx(F @ pdot, rel=1e-6)


def test_channel_is_free_inside_and_stiff_outside():
    path = np.array([[0.0, 0.0], [1.0, 0.0]])
    f, d = channel_force([0.5, 0.005], [0.2, 0.0], path, 0.02, 1000.0, 20.0)
    assert d == pytest.approx(0.005) and np.allclose(f, 0)  # inside, moving along: free
    f, _ = channel_force([0.5, 0.03], [0.0, 0.0], path, 0.02, 1000.0, 20.0)
    assert np.allclose(f, [0, -1000 * 0.02])
    f, _ = channel_force([0.5, -0.005], [0.0, -0.1], path, 0.02, 1000.0, 20.0)
    assert np.allclose(f, 0)  # inside, moving towards the wall: still free
    f, _ = channel_force([0.5, -0.03], [0.1, -0.1], path, 0.02, 1000.0, 20.0)
    assert np.allclose(f, [0, 1000 * 0.02 + 20 * 0.1])  # beyond it: spring and normal damping
    f, _ = channel_force([0.5, 0.03], [0.0, -0.1], path, 0.02, 1000.0, 20.0)
    assert np.allclose(f, [0, -1000 * 0.02 + 20 * 0.1])  # coming back in: damped too


def test_gravity_compensation_is_the_potential_gradient():
    r = robot_from_config(serial2r_config("vertical").robot)
    m, mh, g = 0.25, 0.2, 9.80665

    def V(q):
        y1 = r.l1 * math.sin(q[0])
        y2 = y1 + r.l2 * math.sin(q[0] + q[1])
        return g * (m * y1 / 2 + m * (y1 + y2) / 2 + mh * y2)

    q, h = np.array([0.7, 1.1]), 1e-6
    fd = [(V(q + h * e) - V(q - h * e)) / (2 * h) for e in np.eye(2)]
    assert np.allclose(gravity_torque(r, q, m, mh), fd, rtol=1e-6)
    assert np.allclose(gravity_torque(robot_from_config(Config().robot), q, m, mh), 0)


def test_perturbations_match_configured_statistics():
    amp, dur, rate, T, dt = 5.0, 0.2, 0.8, 2000.0, 0.004
    gen = PerturbationGenerator(amp, dur, rate, seed=3)
    on, lens, dirs, run = [], [], [], 0
    for i in range(int(T / dt)):
        f, started = gen.force(i * dt)
        mag = float(np.hypot(*f))
        if started:
            dirs.append(math.atan2(f[1], f[0]))
        if mag > 0:
            assert mag == pytest.approx(amp)
            run += 1
        elif run:
            lens.append(run * dt)
            run = 0
        on.append(mag > 0)
    n = gen.count
    assert abs(n - rate * T) < 4 * math.sqrt(rate * T)  # Poisson count
    assert np.mean(lens) == pytest.approx(dur, abs=dt)
    assert abs(np.mean(np.cos(dirs))) < 0.1 and abs(np.mean(np.sin(dirs))) < 0.1
    assert np.mean(on) == pytest.approx(rate * dur, rel=0.1)


def test_specialist_override():
    cfg = config_from_dict({"impedance": {"overrides": {"square": {"1": {"stiffness": 400}}}}})
    assert level_params(cfg, "square", 1).stiffness == 400
    assert level_params(cfg, "circle", 1).stiffness == cfg.impedance.attractor_stiffness
    assert level_params(cfg, "square", 2).channel_width == cfg.impedance.channel_width


@pytest.mark.parametrize("name", list(CFGS))
def test_level1_square_passive_patient_tracks_within_5mm(name):
    from rehabdata.sim_session import run_plan

    cfg = CFGS[name]
    if name.endswith("vertical"):  # the passive arm's weight is supported at the handle
        cfg = config_from_dict({**cfg.to_dict(), "impedance": {"arm_support_mass": 1.2}})
    run = run_plan(cfg, patient="passive", exercise="square", level=1, repetitions=1)
    s = run.summary()
    assert s["tracking_rms_mm"] <= 5.0, s
    assert s["trials"] == 1


class _Hand:
    """The attributes RobotSim.truth() reads from a patient."""

    mass = 0.0
    target = None
    emg = (0.0, 0.0)
    in_spasm = False

    def intention(self, t):
        return (0.0,) * 6


class _Driver(_Hand):
    """A hand that drags the handle along +x at constant speed through a stiff spring."""

    def __init__(self, x0, speed, k=4000.0, b=80.0):
        self.x0, self.speed, self.k, self.b = np.asarray(x0, float), speed, k, b
        self.log = []

    def force(self, t, x, y, vx, vy):
        xd = self.x0 + np.array([self.speed * t, 0.0])
        f = self.k * (xd - [x, y]) + self.b * (np.array([self.speed, 0.0]) - [vx, vy])
        self.log.append((t, f[0], f[1]))
        return float(f[0]), float(f[1])


@pytest.mark.parametrize("name", ["fivebar", "serial2r-tabletop"])
def test_level3_resists_less_than_1N_at_0_2_m_per_s(name):
    from rehabdata.sim_session import run_plan

    # transparency as the hardware allows: 80 % of the modelled joint friction compensated
    cfg = config_from_dict({**CFGS[name].to_dict(), "impedance": {"friction_compensation": 0.8}})
    from rehabdata.exercises import user_workspace

    ws = user_workspace(robot_from_config(cfg.robot))
    x0 = ws.c - [0.08, 0.0]
    hand = _Driver(x0, 0.2)
    run_plan(cfg, patient=hand, exercise="free", level=3, seconds=0.8, start=x0)
    log = np.array(hand.log)
    steady = log[(log[:, 0] > 0.3) & (log[:, 0] < 0.8)]
    assert np.max(np.hypot(steady[:, 1], steady[:, 2])) < 1.0


def test_level2_channel_holds_a_drifting_hand():
    from rehabdata.sim_session import run_plan

    cfg = Config()

    class Drifter(_Hand):
        """Follows the moving dot along the path but drifts 4 N sideways (+y)."""

        mass = 1.2

        def __init__(self):
            self.target = None

        def show_target(self, xy, t=None):
            self.target = None if xy is None else np.array(xy)

        def force(self, t, x, y, vx, vy):
            f = np.array([0.0, 4.0 + 0.5 * math.sin(3 * t)])
            if self.target is not None:
                f += 60.0 * (self.target - [x, y]) - 8.0 * np.array([vx, vy])
            return float(f[0]), float(f[1])

    run = run_plan(cfg, patient=Drifter(), exercise="square", level=2, repetitions=1,
                   screen_step=0.0)  # fmt: skip
    fr = run.frames
    sel = (fr["trial_index"] >= 0) & (fr["phase"] == Phase.MOVEMENT)
    from rehabdata.exercises import polyline_distance

    tr = run.runner.results[0]
    path = np.vstack([fr["target_pos"][sel]])
    dev, _, _ = polyline_distance(fr["hand_pos"][sel], path)
    w = cfg.impedance.channel_width
    assert dev.max() <= w / 2 + 0.005, (dev.max(), tr)


def _spasm_run(spasm_damping: bool, params, seconds: float = 30.0):
    from rehabdata.drivers.patient import VirtualPatient
    from rehabdata.sim_session import run_plan

    cfg = config_from_dict({"impedance": {"spasm_damping": spasm_damping}})
    run = run_plan(cfg, patient=VirtualPatient(params, seed=4), exercise="centre_out", level=3,
                   seconds=seconds, seed=4, record=("patient_in_spasm",))  # fmt: skip
    sp = run.truth["patient_in_spasm"].astype(bool)
    speed = np.hypot(*run.frames["hand_vel"].T)
    edges = np.flatnonzero(np.diff(np.r_[0, sp.astype(int), 0]))
    peaks = np.array([speed[a:b].max() for a, b in zip(edges[::2], edges[1::2], strict=True)])
    return run, peaks


@pytest.mark.slow
def test_spasm_damping_halves_the_peak_speed_of_spasms():
    """Level 3 centre-out, a moderate patient with frequent strong spasms (same seed, so the
    same spasm events); the sim truth ``patient_in_spasm`` marks the spasm windows."""
    from rehabdata.drivers.patient import preset

    pat = preset("moderate").replace(spasm_rate=20.0, spasm_force=15.0)
    off, p_off = _spasm_run(False, pat)
    on, p_on = _spasm_run(True, pat)
    assert len(p_off) == len(p_on) >= 6  # the same spasm windows
    assert p_on.max() <= 0.5 * p_off.max(), (p_on, p_off)
    assert p_on.mean() <= 0.5 * p_off.mean(), (p_on, p_off)
    ev = [e for e in on.events if e["kind"] == "SPASM"]
    assert len(ev) >= 2 * 5 and not [e for e in off.events if e["kind"] == "SPASM"]
    assert np.any(on.frames["safety_flags"] & int(Safety.SPASM_DAMPING))


def test_spasm_detector_stays_quiet_without_spasms():
    from rehabdata.drivers.patient import preset

    run, peaks = _spasm_run(True, preset("mild").replace(spasm_rate=0.0), seconds=12.0)
    assert len(peaks) == 0
    assert not [e for e in run.events if e["kind"] == "SPASM"]


@pytest.mark.slow
def test_level4_perturbations_in_a_simulated_run_match_the_configuration():
    """Level 4 free movement with a healthy patient on the simulator: the pulses found in the
    recorded frames (the controller's handle force, and the torque actually sent mapped back to
    the handle) and the NOTE events have the configured rate, duration and amplitude."""
    from rehabdata.sim_session import run_plan

    amp, dur, rate, secs = 5.0, 0.1, 2.0, 60.0
    cfg = config_from_dict({"impedance": {"perturbation_amplitude": amp,
                                          "perturbation_duration": dur,
                                          "perturbation_rate": rate}})  # fmt: skip
    run = run_plan(cfg, patient="healthy", exercise="free", level=4, seconds=secs, seed=2)
    fr, T = run.frames, 1.0 / cfg.control.rate_hz
    mag = np.hypot(*fr["handle_force_cmd"].T)
    on = mag > 0.5 * amp
    assert np.allclose(mag[on], amp) and np.all(mag[~on] < 0.5)  # nothing else pushes
    edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
    starts, lens = edges[::2], (edges[1::2] - edges[::2]) * T
    ev = [e for e in run.events if e["kind"] == "NOTE" and "perturbation" in e["data"]]
    n, t_run = len(starts), len(fr) * T
    assert len(ev) == n and n > 0
    assert [e["tick"] for e in ev] == fr["tick"][starts].tolist()
    assert abs(n - rate * t_run) < 4 * math.sqrt(rate * t_run), (n, rate * t_run)
    assert np.mean(lens) == pytest.approx(dur, abs=T) and np.all(np.abs(lens - dur) <= T)
    assert np.mean(on) == pytest.approx(rate * dur, rel=0.2)
    # the torque sent carries the pulse wherever the limiter did not intervene (the healthy
    # hand, pushed around, sometimes meets the workspace wall)
    robot = run.runner.robot
    f_sent = np.array([robot.handle_force(q, t) for q, t in
                       zip(fr["joint_angle"], fr["joint_torque_cmd"], strict=True)])  # fmt: skip
    free = on & (fr["safety_flags"] == 0)
    assert free.sum() > 0.9 * on.sum()
    assert np.allclose(f_sent[free], fr["handle_force_cmd"][free], atol=1e-6 * amp)
    gaps = np.diff(starts) * T
    assert gaps.min() >= dur - T and np.mean(gaps) == pytest.approx(1 / rate, rel=0.25)
    ev_dirs = np.array([e["data"]["direction"] for e in ev])
    assert np.allclose(np.hypot(*ev_dirs.T), amp)
    assert np.allclose(fr["handle_force_cmd"][starts], ev_dirs)
