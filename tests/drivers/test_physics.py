"""Acceptance tests of the physics simulator (issue 3): energy, statics, convergence, sensors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from rehabdata.config import Config, serial2r_config
from rehabdata.drivers.patient import VirtualPatient
from rehabdata.drivers.physics import RobotSim, SimStatus


def _cfg(base: Config, **robot) -> Config:
    return dataclasses.replace(base, robot=dataclasses.replace(base.robot, **robot))


CONFIGS = {
    "fivebar": Config(),
    "serial2r": serial2r_config(),
    "serial2r-vertical": serial2r_config("vertical"),
}
START = {"fivebar": (0.05, 0.30), "serial2r": (0.0, 0.25), "serial2r-vertical": (0.0, 0.25)}


def _sim(name: str, **robot) -> RobotSim:
    cfg = _cfg(CONFIGS[name], **robot)
    sim = RobotSim(cfg)
    sim.set_state(sim.model.inverse_kinematics(np.array(START[name])))
    return sim


@pytest.mark.parametrize("name", list(CONFIGS))
def test_energy_never_increases_with_friction_and_no_input(name):
    sim = _sim(name)
    sim.set_state(sim.truth()["q"], (3.0, -2.0))  # fast enough to hit stops on the way
    energy = [sum(sim.energy())]
    for _ in range(3000):
        sim.advance(1e-3)
        energy.append(sum(sim.energy()))
    e = np.array(energy)
    assert e[-1] < 0.05 * e[0] + 1e-9 or name == "serial2r-vertical"
    # no increase beyond floating-point round-off of the energy itself
    assert np.diff(e).max() <= 1e-12 * abs(e[0]) + 1e-15


@pytest.mark.parametrize("name", list(CONFIGS))
def test_energy_conserved_without_friction(name):
    """Checks the velocity-product terms h(q, qd) against the mass matrix: a wrong h drifts."""
    sim = _sim(name, viscous_friction=0.0, coulomb_friction=0.0, backlash_deg=0.0)
    sim.set_state(sim.truth()["q"], (0.6, 0.3))
    e0 = sum(sim.energy())
    worst = 0.0
    n = 0
    for n in range(500):  # noqa: B007 -- up to 0.5 s, until a stop is touched (the vertical arm falls)
        sim.advance(1e-3)
        if sim.truth()["tau_stops"].any():
            break
        worst = max(worst, abs(sum(sim.energy()) - e0))
    assert n > 150
    assert worst < 1e-5 * e0


@pytest.mark.parametrize("name", ["fivebar", "serial2r"])
def test_mass_matrix_matches_link_kinetic_energy(name):
    """1/2 qd^T M qd against the kinetic energies of the rods and handle from finite-differenced
    positions of the link end points (kinematics module, not the simulator's own formulas)."""
    sim = _sim(name)
    cfg = sim.cfg.robot
    model = sim.model
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = model.inverse_kinematics(np.array(START[name]) + rng.uniform(-0.03, 0.03, 2))
        qd = rng.normal(0, 1.0, 2)
        sim.set_state(q, qd)
        ke_sim = sim.energy()[0]
        h = 1e-7
        qa, qb = q - qd * h, q + qd * h
        m = cfg.link_mass

        def rod(va, vb, m=m):  # uniform rod with end velocities va, vb
            return m / 6 * (va @ va + va @ vb + vb @ vb)

        if name == "fivebar":
            ea, eb = model.elbows(qa), model.elbows(qb)
            pa, pb = model.forward_kinematics(qa), model.forward_kinematics(qb)
            vp = (pb - pa) / (2 * h)
            ve = [((eb[i] - ea[i]) / (2 * h))[0] for i in range(2)]
            ke = 0.5 * (cfg.link_mass * cfg.l1**2 / 3) * (qd @ qd)  # proximal rods about O
            ke += sum(rod(v, vp) for v in ve) + 0.5 * cfg.handle_mass * vp @ vp
        else:
            la, lb = model.link_points(qa), model.link_points(qb)
            v = (lb - la) / (2 * h)  # O, E, P
            ke = 0.5 * (m * cfg.l1**2 / 3) * qd[0] ** 2 + rod(v[1], v[2])
            ke += 0.5 * cfg.handle_mass * v[2] @ v[2]
        ke += 0.5 * cfg.gear_ratio**2 * cfg.rotor_inertia * (qd @ qd)
        assert ke_sim == pytest.approx(ke, rel=1e-6)


@pytest.mark.parametrize("name", ["fivebar", "serial2r"])
def test_static_handle_force_balances_model_joint_torques(name):
    sim = _sim(name, backlash_deg=0.0)
    q0 = sim.truth()["q"]
    for force in ((8.0, 0.0), (-3.0, 5.0), (0.0, -10.0)):
        sim.set_state(q0)
        sim.external_force = force
        sim.command(-sim.model.joint_torques(q0, np.array(force)), True)
        sim.advance(1.0)
        tr = sim.truth()
        assert np.abs(tr["q"] - q0).max() < 1e-9
        assert np.abs(tr["hand_vel"]).max() < 1e-9
        # and an unbalanced force does move it
        sim.command(-0.5 * sim.model.joint_torques(q0, np.array(force)), True)
        sim.advance(0.2)
        assert np.abs(sim.truth()["hand_pos"] - tr["hand_pos"]).max() > 1e-4


def test_gravity_balanced_by_the_potential_gradient():
    """Vertical 2R held by tau = dV/dq (finite differences of the simulator's potential)."""
    sim = _sim("serial2r-vertical", backlash_deg=0.0)
    q0 = sim.truth()["q"]
    h = 1e-6
    grad = []
    for i in range(2):
        dq = np.zeros(2)
        dq[i] = h
        sim.set_state(q0 + dq)
        vp = sim.energy()[1]
        sim.set_state(q0 - dq)
        vm = sim.energy()[1]
        grad.append((vp - vm) / (2 * h))
    assert abs(grad[0]) > 0.1  # gravity does load the shoulder
    sim.set_state(q0)
    sim.command(grad, True)
    sim.advance(1.0)
    assert np.abs(sim.truth()["q"] - q0).max() < 1e-6


def _trajectory(name: str, dt: float) -> np.ndarray:
    cfg = CONFIGS[name]
    pat = VirtualPatient("mild", seed=3)
    sim = RobotSim(cfg, patient=pat, dt=dt)
    pat.show_target((0.08, 0.40) if name == "fivebar" else (0.05, 0.30))
    out = []
    for _ in range(500):  # 2 s at 250 Hz
        t = sim.t
        sim.command(
            [0.3 * math.sin(2 * math.pi * 1.3 * t), 0.2 * math.cos(2 * math.pi * 0.7 * t)], True
        )
        sim.advance(0.004)
        out.append(sim.truth()["hand_pos"])
    return np.array(out)


@pytest.mark.parametrize("name", ["fivebar", "serial2r-vertical"])
def test_halving_the_step_changes_a_2s_trajectory_by_less_than_0_1_mm(name):
    a = _trajectory(name, 1e-3)
    b = _trajectory(name, 5e-4)
    assert np.ptp(a, axis=0).max() > 0.03  # it really moved
    assert np.abs(a - b).max() < 1e-4


def test_torque_saturation():
    sim = _sim("fivebar")
    tmax = sim.cfg.robot.motor_torque_max * sim.cfg.robot.gear_ratio
    sim.command([100.0, -100.0], True)
    assert sim.truth()["tau_cmd"].tolist() == [tmax, -tmax]
    assert sim.sensors().status & SimStatus.TORQUE_SATURATED
    sim.command([1.0, -1.0], False)  # disabled: no torque
    assert sim.truth()["tau_cmd"].tolist() == [0.0, 0.0]


def test_joint_hard_stop_holds_full_torque():
    sim = _sim("serial2r", backlash_deg=0.0)
    lo = sim.model.joint_min[0]
    sim.set_state((lo + 0.05, 1.5))
    sim.command([-50.0, 0.0], True)  # saturates, drives joint 1 into its lower limit
    sim.advance(1.0)
    tr = sim.truth()
    tmax = sim.cfg.robot.motor_torque_max * sim.cfg.robot.gear_ratio
    pen = lo - tr["q"][0]
    assert 0 < pen < 1.2 * tmax / sim.cfg.sim.stop_stiffness
    assert abs(tr["qd"][0]) < 1e-3
    assert sim.sensors().status & SimStatus.AT_HARD_STOP


def test_fivebar_angle_stops_limit_the_reach():
    sim = _sim("fivebar", backlash_deg=0.0)
    # pull the handle outward hard: the legs stretch until the 150 deg stop
    u = np.array(START["fivebar"]) / np.hypot(*START["fivebar"])
    sim.external_force = 40.0 * u  # radial: no moment about the base pivot
    worst = 0.0
    for _ in range(300):
        sim.advance(0.004)
        ang = np.degrees(sim.model.distal_angles(sim.truth()["q"]))
        worst = max(worst, ang.max())
    final = np.degrees(sim.model.distal_angles(sim.truth()["q"])).max()
    # 40 N at the handle is about 0.1 rad of generalised stop force at 1000 N m/rad
    assert 150.0 < final < 153.0
    assert worst < 156.0  # dynamic overshoot on impact
    assert abs(sim.truth()["hand_vel"]).max() < 1e-3  # it comes to rest at the stop


def test_backlash_lost_motion_after_torque_reversal():
    sim = _sim("fivebar")
    b = math.radians(sim.cfg.robot.backlash_deg)
    j = sim.cfg.robot.gear_ratio**2 * sim.cfg.robot.rotor_inertia
    tau = 0.2
    sim.command([tau, 0.0], True)
    sim.advance(0.05)
    assert sim.truth()["backlash_offset"][0] == pytest.approx(b / 2)
    sim.command([-tau, 0.0], True)  # reversal: the motor crosses the whole gap b
    n = 0
    while sim.truth()["tau_transmitted"][0] == 0.0:
        sim.advance(1e-3)
        n += 1
        assert n < 1000
    expected = math.sqrt(2 * b * j / tau)  # b = 1/2 (tau / J) t^2
    assert n * 1e-3 == pytest.approx(expected, abs=2e-3)
    assert sim.truth()["backlash_offset"][0] == pytest.approx(-b / 2)


def test_backlash_offset_stays_in_the_gap_when_the_torque_reverses_mid_gap():
    # a motor coasting across the gap while the torque already pulls back stops on the flank;
    # it used to pass through it (offsets of twice the half-gap under a chattering controller)
    sim = _sim("fivebar")
    half = 0.5 * math.radians(sim.cfg.robot.backlash_deg)
    worst = 0.0
    for k in range(400):
        sim.command([0.02 if (k // 3) % 2 == 0 else -0.02, 0.0], True)
        sim.advance(1e-3)
        worst = max(worst, abs(sim.truth()["backlash_offset"][0]))
    assert worst <= half + 1e-15


@pytest.mark.parametrize("name", ["fivebar", "serial2r"])
def test_encoder_quantisation_within_half_a_count(name):
    sim = _sim(name)
    cpr, n = sim.cfg.robot.encoder_cpr, sim.cfg.robot.gear_ratio
    count = 2 * math.pi / (cpr * n)
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = sim.model.inverse_kinematics(np.array(START[name]) + rng.uniform(-0.04, 0.04, 2))
        sim.set_state(q)
        s = sim.sensors()
        err = s.encoder_counts * count - sim.truth()["motor_angle"]
        assert np.abs(err).max() <= 0.5 * count * (1 + 1e-9)


def test_imu_power_on_bias_matches_config():
    cfg = Config()
    biases = np.array([RobotSim(cfg, seed=s).truth()["imu_accel_bias"] for s in range(400)])
    sd = biases.std()
    n = biases.size
    # sample sd of n normal draws: relative standard error 1/sqrt(2n)
    assert abs(sd / cfg.sensors.accel_bias - 1) < 4 / math.sqrt(2 * n)
    assert abs(biases.mean()) < 4 * cfg.sensors.accel_bias / math.sqrt(n)


def test_imu_bias_random_walk_variance_grows_linearly():
    cfg = Config()
    walk = cfg.sensors.accel_bias_walk
    T = 40.0
    drift = []
    for seed in range(40):
        sim = RobotSim(cfg, seed=seed, dt=0.05)  # at rest: a coarse step is enough here
        b0 = sim.truth()["imu_accel_bias"]
        for _ in range(40):
            sim.advance(1.0)
            sim.sensors()
        drift.append(sim.truth()["imu_accel_bias"] - b0)
    var = np.var(np.array(drift))
    n = 40 * 6
    assert abs(var / (walk**2 * T) - 1) < 4 * math.sqrt(2 / n)


def test_imu_at_rest_reads_bias_plus_gravity_and_tracks_tangential_acceleration():
    cfg = Config()
    sim = RobotSim(cfg, seed=2)
    bias = sim.truth()["imu_accel_bias"]
    acc = np.array([sim.sensors().imu_accel for _ in range(400)])
    expected = bias + np.array([0, 0, 9.80665, 0, 0, 9.80665])
    se = cfg.sensors.accel_noise / math.sqrt(400)
    assert np.abs(acc.mean(0) - expected).max() < 5 * se
    assert acc.std(0) == pytest.approx(np.full(6, cfg.sensors.accel_noise), rel=0.2)
    # in motion: tangential = r qdd, radial = -r qd^2 (+ bias, noise)
    r = cfg.robot.imu_radius
    sim.command([0.8, -0.5], True)
    res = []
    for _ in range(100):
        sim.advance(0.001)
        s, tr = sim.sensors(), sim.truth()
        bias = tr["imu_accel_bias"]
        ideal_t = r * tr["qdd"]
        ideal_r = -r * tr["qd"] ** 2
        res.append(
            np.r_[
                s.imu_accel[[1, 4]] - bias[[1, 4]] - ideal_t,
                s.imu_accel[[0, 3]] - bias[[0, 3]] - ideal_r,
            ]
        )
        g = s.imu_gyro[[2, 5]] - tr["qd"]
        assert np.abs(g).max() < 6 * cfg.sensors.gyro_noise
    res = np.array(res)
    assert np.abs(res).max() < 6 * cfg.sensors.accel_noise
    assert np.abs(ideal_t).max() > 1.0  # the check is not trivial


def test_imu_saturates_at_range():
    cfg = dataclasses.replace(
        Config(), sensors=dataclasses.replace(Config().sensors, accel_range=2.0)
    )
    sim = RobotSim(cfg)
    a = sim.sensors().imu_accel
    assert a[2] == pytest.approx(2.0) and a[5] == pytest.approx(2.0)


def test_serial2r_force_sensor_and_current():
    cfg = serial2r_config()
    sim = RobotSim(cfg, seed=1)
    sim.external_force = (4.0, -2.0)
    q0 = sim.truth()["q"]
    tau = -sim.model.joint_torques(q0, np.array(sim.external_force))
    sim.command(tau, True)
    f = np.array([sim.sensors().force_sensor for _ in range(300)])
    assert f.mean(0) == pytest.approx([4.0, -2.0], abs=5 * cfg.sensors.force_noise / math.sqrt(300))
    cur = np.array([sim.sensors().motor_current for _ in range(300)]).mean(0)
    assert cur == pytest.approx(tau / (cfg.sim.motor_kt * cfg.robot.gear_ratio), abs=0.01)
    assert not RobotSim(Config()).sensors().force_sensor.any()  # the five-bar has none


def test_same_seed_same_sensors():
    a, b = RobotSim(Config(), seed=5), RobotSim(Config(), seed=5)
    for s in (a, b):
        s.command([0.2, 0.1], True)
        s.advance(0.1)
    sa, sb = a.sensors(), b.sensors()
    assert np.array_equal(sa.imu_accel, sb.imu_accel)
    assert np.array_equal(sa.encoder_counts, sb.encoder_counts)
    assert not np.array_equal(sa.imu_accel, RobotSim(Config(), seed=6).sensors().imu_accel)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_fused_accel_and_sensor_values_match_the_reference(name):
    """The hot path (fused _accel, sensor_values) gives the reference's numbers bit for bit,
    inside the workspace and on the stops."""
    rng = np.random.default_rng(4)
    sim = RobotSim(CONFIGS[name], patient=VirtualPatient("moderate", seed=1), seed=2)
    ref = RobotSim(CONFIGS[name], patient=VirtualPatient("moderate", seed=1), seed=2)
    sim.patient.show_target((0.05, 0.35))
    ref.patient.show_target((0.05, 0.35))
    lo, hi = np.array(sim.qmin), np.array(sim.qmax)
    for i in range(400):
        q = rng.uniform(lo - 0.2, hi + 0.2)
        v = rng.normal(0.0, 2.0, 2)
        t = 0.01 * i
        sim.tau_tx = ref.tau_tx = tuple(rng.normal(0.0, 1.0, 2))
        a = sim._accel(t, q[0], q[1], v[0], v[1])
        b = ref._accel_ref(t, q[0], q[1], v[0], v[1])
        if not all(map(math.isfinite, b)):  # a singular five-bar pose: both fail alike
            assert not all(map(math.isfinite, a))
            continue
        assert a == b
        assert sim._last_args == ref._last_args and sim._minv == ref._minv
    for _ in range(50):
        sim.command((0.3, -0.2), True)
        sim.advance(0.004)
        vals = sim.sensor_values()
        s = RobotSim.sensors(sim)  # the next sample: compare its layout with a twin below
        assert len(vals) == 21 and isinstance(s.status, int)
    a = RobotSim(CONFIGS[name], seed=5)
    b = RobotSim(CONFIGS[name], seed=5)
    for _ in range(20):
        a.advance(0.004)
        b.advance(0.004)
        v, s = a.sensor_values(), b.sensors()
        assert tuple(s.encoder_counts) == v[:2]
        assert np.array_equal(s.imu_accel, np.array(v[2:8], dtype=np.float32))
        assert np.array_equal(s.imu_gyro, np.array(v[8:14], dtype=np.float32))
        assert np.array_equal(s.motor_current, np.array(v[14:16], dtype=np.float32))
        assert s.status == v[20]
