"""Kalman fusion: steady state against filterpy, convergence, fallback, gating, kinematics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from rehabdata.config import Config, serial2r_config
from rehabdata.estimation import (
    ENGINES,
    HandleKinematics,
    JointEstimator,
    JointKalman,
    JointNoise,
    encoder_step,
    link2_tangential,
    measurement_matrix,
    measurement_noise,
    process_noise,
    rest_bias,
    steady_state,
    transition,
)
from rehabdata.kinematics import robot_from_config

DT = 1.0 / 250.0
#: the tests of the full filter run on both its engines (plain floats, filterpy)
each_engine = pytest.mark.parametrize("engine", ENGINES)


def _noise(cfg: Config | None = None) -> JointNoise:
    return JointNoise.from_config(cfg or Config())


def _filterpy(noise: JointNoise, dt: float, x0, P0) -> KalmanFilter:
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F, kf.Q = transition(dt), process_noise(dt, noise)
    kf.H, kf.R = measurement_matrix(noise.imu_radius), measurement_noise(noise)
    kf.x = np.asarray(x0, float).reshape(4, 1)
    kf.P = np.array(P0, float)
    return kf


def _trajectory(n: int, dt: float, bias: float, noise: JointNoise, seed: int = 0):
    """A smooth two-tone joint motion, quantised encoder, noisy biased tangential accel."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    w1, w2 = 2 * math.pi * 0.4, 2 * math.pi * 1.1
    th = 0.6 * np.sin(w1 * t) + 0.15 * np.sin(w2 * t + 0.3) + 1.0
    om = 0.6 * w1 * np.cos(w1 * t) + 0.15 * w2 * np.cos(w2 * t + 0.3)
    al = -0.6 * w1**2 * np.sin(w1 * t) - 0.15 * w2**2 * np.sin(w2 * t + 0.3)
    q = noise.encoder_step
    enc = np.round(th / q) * q
    acc = noise.imu_radius * al + bias + rng.normal(0.0, noise.accel_noise, n)
    return t, th, om, al, enc, acc


def test_encoder_step_and_quantisation_variance():
    assert encoder_step(8192, 11.0) == pytest.approx(2 * math.pi / (8192 * 11))
    n = _noise()
    # the variance of a uniform error over one count is q^2 / 12
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, 200_000)
    q = n.encoder_step
    err = np.round(x / q) * q - x
    assert np.var(err) == pytest.approx(dataclasses.replace(n, backlash=0.0).encoder_var, rel=0.02)
    # plus the backlash dead band: the motor anywhere in [-b/2, b/2] about the link
    b = math.radians(Config().robot.backlash_deg)
    assert n.backlash == pytest.approx(b)
    assert n.encoder_var == pytest.approx((q * q + b * b) / 12.0)


def test_riccati_solution_is_a_fixed_point_of_filterpy():
    n = _noise()
    ss = steady_state(DT, n)
    kf = _filterpy(n, DT, np.zeros(4), ss.P_post)
    for _ in range(3):
        kf.predict()
        np.testing.assert_allclose(kf.P, ss.P_prior, rtol=1e-9, atol=1e-18)
        kf.update(np.zeros(2))
        np.testing.assert_allclose(kf.K, ss.K, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(kf.P, ss.P_post, rtol=1e-9, atol=1e-18)


def test_steady_state_path_equals_filterpy():
    n = _noise()
    _, th, om, al, enc, acc = _trajectory(3000, DT, 0.02, n)
    x0 = [th[0], om[0], al[0], 0.02]
    j = JointKalman(n, DT)
    j.start_steady(np.array(x0))
    kf = _filterpy(n, DT, x0, j.ss.P_post)
    worst = 0.0
    for k in range(1, len(enc)):
        j.step(DT, enc[k], acc[k])
        assert j.fast
        kf.predict()
        kf.update(np.array([enc[k], acc[k]]))
        worst = max(worst, float(np.max(np.abs(j.x - kf.x[:, 0]))))
    assert worst < 1e-9
    assert j.stats.fast_steps == len(enc) - 1


@each_engine
def test_full_filter_converges_to_the_fast_path(engine):
    """From the default start covariance the full filter runs until its gain is within 1 %
    of the Riccati gain, then the fast path takes over; the state stays close to filterpy."""
    n = _noise()
    _, _, _, _, enc, acc = _trajectory(2000, DT, 0.0, n)
    j = JointKalman(n, DT, theta0=enc[0], engine=engine)
    kf = _filterpy(n, DT, j.x, j.P)
    first_fast = None
    for k in range(1, len(enc)):
        j.step(DT, enc[k], acc[k])
        kf.predict()
        kf.update(np.array([enc[k], acc[k]]))
        if first_fast is None and j.fast:
            first_fast = k
    assert first_fast is not None and first_fast < 100
    np.testing.assert_allclose(j.x, kf.x[:, 0], rtol=1e-3, atol=1e-4)


def test_filter_converges_on_synthetic_data():
    n = _noise()
    bias = 0.04
    t, th, om, al, enc, acc = _trajectory(int(10 / DT), DT, bias, n, seed=3)
    j = JointKalman(n, DT)
    # the start-up procedure: bias from a rest window, then go
    j.reset(enc[0], rest_bias(bias + np.random.default_rng(4).normal(0, n.accel_noise, 50)))
    est = np.zeros((len(t), 3))
    for k in range(1, len(t)):
        j.step(DT, enc[k], acc[k])
        est[k] = j.theta, j.omega, j.alpha
    s = slice(int(1 / DT), None)  # after one second
    angle_rmse = np.sqrt(np.mean((est[s, 0] - th[s]) ** 2))
    vel_rmse = np.sqrt(np.mean((est[s, 1] - om[s]) ** 2))
    fd = np.diff(enc) / DT
    fd_rmse = np.sqrt(np.mean((fd[s] - 0.5 * (om[1:] + om[:-1])[s]) ** 2))
    assert angle_rmse < n.encoder_step  # better than one encoder count
    assert vel_rmse < 0.25 * fd_rmse
    assert abs(j.bias - bias) < 0.02
    assert j.stats.gated == 0


@each_engine
def test_dropped_sample_takes_the_full_filter_with_the_true_dt(engine):
    n = _noise()
    _, th, om, al, enc, acc = _trajectory(400, DT, 0.0, n)
    j = JointKalman(n, DT, engine=engine)
    j.start_steady(np.array([th[0], om[0], al[0], 0.0]))
    for k in range(1, 200):
        j.step(DT, enc[k], acc[k])
    assert j.fast
    before = j.stats.full_steps
    x, P = j.x, j.P
    # sample 200 is lost: the next one arrives 2 periods after the last
    j.step(2 * DT, enc[201], acc[201])
    assert not j.fast and j.stats.full_steps == before + 1
    ref = _filterpy(n, 2 * DT, x, P)
    ref.predict()
    ref.update(np.array([enc[201], acc[201]]))
    np.testing.assert_allclose(j.x, ref.x[:, 0], rtol=1e-12, atol=1e-15)
    # the full filter goes on at the nominal dt until its gain is back at the fixed one
    j.step(DT, enc[202], acc[202])
    assert not j.fast
    ref.predict(F=transition(DT), Q=process_noise(DT, n))
    ref.update(np.array([enc[202], acc[202]]))
    np.testing.assert_allclose(j.x, ref.x[:, 0], rtol=1e-12, atol=1e-15)
    for k in range(203, 260):
        j.step(DT, enc[k], acc[k])
    assert j.fast
    # a second loss starts again from the steady-state covariance, not the first one's
    x, P = j.x, j.P
    j.step(2 * DT, enc[261], acc[261])
    ref = _filterpy(n, 2 * DT, x, P)
    ref.predict()
    ref.update(np.array([enc[261], acc[261]]))
    np.testing.assert_allclose(j.x, ref.x[:, 0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(j.P, ref.P, rtol=1e-9, atol=1e-20)
    # a period 5 % off stays on the fast path (tolerance 10 %); 20 % off does not
    for k in range(262, 320):
        j.step(DT, enc[k], acc[k])
    assert j.fast
    j.step(1.05 * DT, enc[320], acc[320])
    assert j.fast
    j.step(1.2 * DT, enc[321], acc[321])
    assert not j.fast


@each_engine
def test_missing_imu_updates_with_the_encoder_only(engine):
    n = _noise()
    _, th, om, al, enc, acc = _trajectory(300, DT, 0.0, n)
    j = JointKalman(n, DT, engine=engine)
    j.start_steady(np.array([th[0], om[0], al[0], 0.0]))
    for k in range(1, 100):
        j.step(DT, enc[k], acc[k])
    x, P = j.x, j.P
    j.step(DT, enc[100], math.nan)
    assert not j.fast
    ref = _filterpy(n, DT, x, P)
    ref.predict()
    ref.update(np.array([[enc[100]]]), R=ref.R[:1, :1], H=ref.H[:1])
    np.testing.assert_allclose(j.x, ref.x[:, 0], rtol=1e-12, atol=1e-15)


@each_engine
def test_outliers_are_gated_and_counted(engine):
    n = _noise()
    t, th, om, al, enc, acc = _trajectory(1000, DT, 0.0, n)
    j = JointKalman(n, DT, engine=engine)
    j.start_steady(np.array([th[0], om[0], al[0], 0.0]))
    for k in range(1, 500):
        j.step(DT, enc[k], acc[k])
    j.step(DT, enc[500] + 200 * n.encoder_step, acc[500])  # a glitch of 200 counts
    assert j.stats.rejected_angle == 1 and j.stats.gated == 1
    assert abs(j.theta - th[500]) < 3 * n.encoder_step
    j.step(DT, enc[501], acc[501] + 30.0)  # an accelerometer spike (impact, 3 g)
    assert j.stats.rejected_accel == 1
    for k in range(502, 1000):
        j.step(DT, enc[k], acc[k])
    assert abs(j.theta - th[-1]) < 2 * n.encoder_step
    assert j.fast
    d = j.stats.to_dict()
    assert d["gated"] == 2 and d["steps"] == 999 and 0 < d["nis_mean"] < 10


@each_engine
def test_a_wrong_model_recovers_instead_of_rejecting_forever(engine):
    n = _noise()
    j = JointKalman(n, DT, engine=engine)
    j.start_steady(np.array([0.0, 0, 0, 0]))
    # the joint is really somewhere else (e.g. after a reconnect): 1000 counts away
    for _ in range(20):
        j.step(DT, 1000 * n.encoder_step, 0.0)
    assert j.stats.recoveries >= 1
    assert abs(j.theta - 1000 * n.encoder_step) < 5 * n.encoder_step


@pytest.mark.parametrize("cfg", [Config(), serial2r_config()], ids=["fivebar", "serial2r"])
def test_handle_kinematics_against_the_model_and_finite_differences(cfg):
    model = robot_from_config(cfg.robot)
    hk = HandleKinematics.from_config(cfg)
    p0 = np.array([0.02, 0.36]) if cfg.robot.model == "fivebar" else np.array([0.05, 0.25])
    q0 = model.inverse_kinematics(p0)
    h = 1e-4

    def q_of(t):
        return q0 + np.array([0.1 * math.sin(3 * t), 0.08 * math.cos(2 * t)])

    for t in (0.1, 0.7, 1.3):
        q = q_of(t)
        qd = (q_of(t + h) - q_of(t - h)) / (2 * h)
        qdd = (q_of(t + h) - 2 * q + q_of(t - h)) / h**2
        assert hk.update(q[0], q[1], qd[0], qd[1], qdd[0], qdd[1])
        np.testing.assert_allclose([hk.x, hk.y], model.forward_kinematics(q), atol=1e-12)
        J = np.array([[hk.j00, hk.j01], [hk.j10, hk.j11]])
        np.testing.assert_allclose(J, model.jacobian(q), rtol=1e-9, atol=1e-12)
        p = [model.forward_kinematics(q_of(t + s)) for s in (-h, 0.0, h)]
        v_fd = (p[2] - p[0]) / (2 * h)
        a_fd = (p[2] - 2 * p[1] + p[0]) / h**2
        np.testing.assert_allclose([hk.vx, hk.vy], v_fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose([hk.ax, hk.ay], a_fd, rtol=1e-4, atol=1e-5)


def test_serial2r_link2_imu_compensation():
    """IMU 2 rides link 2: its tangential reading, computed here by finite differences of the
    IMU point's position, must turn into r * (theta1 + theta2)'' after compensation."""
    cfg = serial2r_config()
    r, l1 = cfg.robot.imu_radius, cfg.robot.l1
    h = 1e-4

    def q_of(t):
        return np.array([1.0 + 0.3 * math.sin(2 * t), 0.9 + 0.4 * math.cos(3 * t)])

    def imu2(t):
        q = q_of(t)
        e = l1 * np.array([math.cos(q[0]), math.sin(q[0])])
        return e + r * np.array([math.cos(q[0] + q[1]), math.sin(q[0] + q[1])])

    t = 0.4
    q = q_of(t)
    qd = (q_of(t + h) - q_of(t - h)) / (2 * h)
    qdd = (q_of(t + h) - 2 * q + q_of(t - h)) / h**2
    a = (imu2(t + h) - 2 * imu2(t) + imu2(t - h)) / h**2
    phi = q[0] + q[1]
    tangential = -a[0] * math.sin(phi) + a[1] * math.cos(phi)
    # what JointEstimator.step feeds the link-2 filter, given joint-1 estimates equal to the truth
    comp = link2_tangential(tangential, q[1], qd[0], qdd[0], l1)
    assert comp == pytest.approx(r * (qdd[0] + qdd[1]), rel=1e-4, abs=1e-5)


def test_joint_estimator_serial2r_tracks_both_joints():
    cfg = serial2r_config()
    est = JointEstimator(cfg)
    n = est.noise
    r, l1 = cfg.robot.imu_radius, cfg.robot.l1
    rng = np.random.default_rng(7)
    T = np.arange(int(6 / DT)) * DT
    q1 = 1.0 + 0.3 * np.sin(2 * T)
    q2 = 0.9 + 0.4 * np.cos(3 * T)
    qd1, qd2 = 0.6 * np.cos(2 * T), -1.2 * np.sin(3 * T)
    qdd1, qdd2 = -1.2 * np.sin(2 * T), -3.6 * np.cos(3 * T)
    q = n.encoder_step
    e1, e2 = np.round(q1 / q) * q, np.round(q2 / q) * q
    tan1 = r * qdd1 + rng.normal(0, n.accel_noise, len(T))
    tan2 = (
        r * (qdd1 + qdd2)
        + l1 * (qdd1 * np.cos(q2) + qd1**2 * np.sin(q2))
        + rng.normal(0, n.accel_noise, len(T))
    )
    est.reset((e1[0], e2[0]))
    out = np.zeros((len(T), 2))
    for k in range(1, len(T)):
        est.step(DT, e1[k], e2[k], tan1[k], tan2[k])
        out[k] = est.qd1, est.qd2
    s = slice(int(1 / DT), None)
    assert np.sqrt(np.mean((out[s, 0] - qd1[s]) ** 2)) < 0.01
    assert np.sqrt(np.mean((out[s, 1] - qd2[s]) ** 2)) < 0.02
    assert abs(est.q2 - q2[-1]) < 3 * q


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
@each_engine
def test_a_non_finite_measurement_is_missing_on_both_paths(bad, engine):
    """inf is no measurement, like NaN: the fast path hands over to the full filter, which
    updates with the other measurement only (and stays finite)."""
    n = _noise()
    _, th, om, al, enc, acc = _trajectory(300, DT, 0.0, n)
    for which in (0, 1):
        j = JointKalman(n, DT, engine=engine)
        j.start_steady(np.array([th[0], om[0], al[0], 0.0]))
        for k in range(1, 100):
            j.step(DT, enc[k], acc[k])
        assert j.fast
        x, P = j.x, j.P
        z = [enc[100], acc[100]]
        z[which] = bad
        j.step(DT, z[0], z[1])
        assert not j.fast and np.all(np.isfinite(j.x))
        ref = _filterpy(n, DT, x, P)
        ref.predict()
        keep = 1 - which
        ref.update(np.array([[z[keep]]]), R=ref.R[keep : keep + 1, keep : keep + 1],
                   H=ref.H[keep : keep + 1])  # fmt: skip
        np.testing.assert_allclose(j.x, ref.x[:, 0], rtol=1e-12, atol=1e-15)


def test_settle_zeroes_the_motion_sets_the_bias_and_keeps_the_covariance():
    cfg = Config()
    e = JointEstimator(cfg)
    e.reset((0.8, 2.3))
    rng = np.random.default_rng(1)
    q = encoder_step(cfg.robot.encoder_cpr, cfg.robot.gear_ratio)
    for _ in range(60):  # at rest, biased accelerometers
        e.step(DT, 0.8 + q * rng.integers(-1, 2), 2.3, 0.3 + rng.normal(0, 0.05), -0.2)
    P = [j.P for j in e.joints]
    th = [j.theta for j in e.joints]
    e.settle((0.3, -0.2))
    for j, p, t, b in zip(e.joints, P, th, (0.3, -0.2), strict=True):
        assert (j.omega, j.alpha, j.bias, j.theta) == (0.0, 0.0, b, t)
        np.testing.assert_array_equal(j.P, p)
    assert (e.qd1, e.qd2, e.qdd1, e.qdd2, e.bias1, e.bias2) == (0, 0, 0, 0, 0.3, -0.2)
    # the filters go on from there on the fast path (no second convergence)
    full0 = [j.stats.full_steps for j in e.joints]
    for _ in range(20):
        e.step(DT, 0.8, 2.3, 0.3, -0.2)
    assert [j.stats.full_steps for j in e.joints] == full0


def test_the_float_engine_equals_filterpy_on_a_rough_sequence():
    """The full filter in plain floats against filterpy's KalmanFilter, step by step from the
    wide start covariance, through lost samples (2 to 4 periods), jittered periods, missing
    and non-finite measurements, outliers (one of each sensor and both at once) and a model
    that is wrong for a while (the recovery): state and covariance agree to 1e-9."""
    n = _noise()
    _, _, _, _, enc, acc = _trajectory(1500, DT, 0.01, n, seed=5)
    rng = np.random.default_rng(11)
    a = JointKalman(n, DT, theta0=enc[0], engine="floats")
    b = JointKalman(n, DT, theta0=enc[0], engine="filterpy")
    paths = set()
    for k in range(1, len(enc)):
        dt, z0, z1 = DT, enc[k], acc[k]
        u = rng.random() * 2.0  # one step in 25 goes wrong, in one of seven ways
        if u < 0.015:
            dt = DT * rng.integers(2, 5)
        elif u < 0.03:
            dt = DT * (1 + rng.uniform(-0.3, 0.3))
        elif u < 0.04:
            z0 = math.nan
        elif u < 0.05:
            z1 = math.inf
        elif u < 0.06:
            z0 += 300 * n.encoder_step
        elif u < 0.07:
            z1 += 40.0
        elif u < 0.08:
            z0, z1 = z0 + 300 * n.encoder_step, z1 + 40.0
        if 900 <= k < 910:
            z0 += 2000 * n.encoder_step  # the joint is elsewhere for a while: the recovery
        a.step(dt, z0, z1)
        b.step(dt, z0, z1)
        paths.add(a.fast)
        assert a.fast == b.fast, k
        np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-12, err_msg=f"step {k}")
        np.testing.assert_allclose(a.P, b.P, rtol=1e-9, atol=1e-18, err_msg=f"step {k}")
    assert paths == {True, False}
    sa, sb = a.stats.to_dict(), b.stats.to_dict()
    assert sa == pytest.approx(sb, rel=1e-9)
    assert sa["gated"] > 10 and sa["recoveries"] >= 1 and sa["full_steps"] > 100


def test_an_unknown_engine_is_refused():
    with pytest.raises(ValueError, match="unknown Kalman engine 'numba'"):
        JointKalman(_noise(), DT, engine="numba")


@each_engine
def test_a_velocity_gone_wrong_is_put_right_by_the_recovery(engine):
    """A run of rejected encoder samples means the model is wrong: the recovery restarts the
    motion from the encoder. It took only the angle, so the innovation was zero and the
    velocity stayed as wrong as it was: 86 rad/s off on a still joint, for good (the gate then
    rejected every sample but each fifth)."""
    n = _noise()
    rng = np.random.default_rng(3)
    for off in (0.5, 10.0, 86.0):
        k = JointKalman(n, DT, engine=engine)
        k.start_steady([0.0, off, 0.0, 0.0])  # the joint stands still at 0
        w = []
        for _ in range(250):
            k.step(DT, 0.0, rng.normal(0.0, n.accel_noise))
            w.append(k.omega)
        assert max(abs(v) for v in w[25:]) < 0.01, (off, w[:8])
        assert k.stats.recoveries == 1 and k.stats.rejected_angle == 2


def test_a_recovery_widens_the_motion_not_the_bias():
    """The recovery widened the bias' variance too (doubled it): the slow bias row of the gain
    then took about two minutes to come back to the fixed gain, all of it on the full filter."""
    n = _noise()
    _, _, _, _, enc, acc = _trajectory(6000, DT, 0.01, n, seed=9)
    k = JointKalman(n, DT, theta0=enc[0])
    for i in range(1, 1500):
        k.step(DT, enc[i], acc[i])
    assert k.fast
    bias_var = k.P[3, 3]
    for i in range(1500, 1505):  # five outliers in a row: the recovery
        k.step(DT, enc[i] + 300 * n.encoder_step, acc[i])
    assert k.stats.recoveries >= 1
    assert k.P[3, 3] == pytest.approx(bias_var, rel=0.05)
    back = next(i for i in range(1505, 6000) if (k.step(DT, enc[i], acc[i]), k.fast)[1])
    assert back - 1505 < 100, back


def test_an_impact_that_both_sensors_see_is_taken_from_the_encoder():
    """A joint at 1 rad/s stopped dead between two samples (a hard stop): the encoder and the
    IMU (a deceleration far outside the model) both failed the gate, both were dropped, and the
    filter ran on blind past the stop (230 counts). The encoder, which cannot drift, is taken
    when both fail, and trusted again after two rejections in a row, not five."""
    n = _noise()
    q = n.encoder_step
    k = JointKalman(n, DT)
    k.start_steady([0.0, 1.0, 0.0, 0.0])
    th, err = 0.0, []
    for i in range(1, 60):
        stop = i == 30
        th = th if i > 30 else th + DT  # 1 rad/s, then at rest from sample 30 on
        acc = n.imu_radius * (-1.0 / DT if stop else 0.0)  # what the IMU sees of the stop
        k.step(DT, round(th / q) * q, acc)
        if i >= 30:
            err.append(abs(k.theta - th) / q)
    assert k.stats.gated >= 1
    assert max(err) < 60, [round(e, 1) for e in err[:8]]  # counts past the stop: one sample
    assert max(err[2:]) < 2 and abs(k.omega) < 0.05, [round(e, 1) for e in err[:8]]


def test_a_tremor_in_the_rest_window_is_still_an_arm_that_sags_is_not():
    """The rest window's still test: a 0.5 mm tremor at the handle (10 Hz, on a 0.3 m link)
    averages out and counts as still; an arm that sags 0.1 rad does not."""
    from rehabdata.estimation import rest_still

    t = np.arange(50) / 250.0
    tremor = 0.0005 / 0.3 * np.sin(2 * np.pi * 10 * t)
    assert rest_still(np.column_stack([1.0 + tremor, 2.0 - tremor]))
    assert not rest_still(np.column_stack([1.0 - 0.1 * t / t[-1], np.full(50, 2.0)]))
    assert rest_still(np.full((50, 2), np.nan))  # (no angles: nothing says it moved)
