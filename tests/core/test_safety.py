"""Safety limiter: limits always hold, walls are passive, unsafe gains are refused."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rehabdata.config import Config, config_from_dict, serial2r_config
from rehabdata.errors import UserError
from rehabdata.estimation import HandleKinematics
from rehabdata.kinematics import robot_from_config
from rehabdata.plan import build_plan
from rehabdata.safety import SafetyLimiter, passivity_bound
from rehabdata.schema import Safety

CFGS = [Config(), serial2r_config("tabletop"), serial2r_config("vertical")]
LIMITERS = [SafetyLimiter(c) for c in CFGS]


def _state(q, qd, robot):
    q, qd = np.atleast_2d(q), np.atleast_2d(qd)
    jx = np.atleast_3d(robot.jacobian(q)).reshape(-1, 2, 2)
    x = np.atleast_2d(robot.forward_kinematics(q))
    v = np.einsum("nij,nj->ni", np.nan_to_num(jx), qd)
    return types.SimpleNamespace(q=q, qd=qd, hand_pos=x, hand_vel=v)


def _tick_case(data):
    k = data.draw(st.integers(0, 2))
    lim = LIMITERS[k]
    r = lim.robot
    # a random handle point anywhere in (or a little beyond) the user workspace
    a, b = lim.ws.semi_axes
    u = data.draw(st.floats(-1.4, 1.4)), data.draw(st.floats(-1.4, 1.4))
    p = lim.ws.c + np.array([u[0] * a, u[1] * b])
    q = r.inverse_kinematics(p, check=False)
    if not np.isfinite(q).all():
        q = r.inverse_kinematics(lim.ws.c)
    qd = np.array([data.draw(st.floats(-6, 6)), data.draw(st.floats(-6, 6))])
    tau = np.array([data.draw(st.floats(-200, 200)), data.draw(st.floats(-200, 200))])
    return lim, tau, _state(q, qd, r)


def _check_tick(lim, tau, s):
    out, flags = lim.apply(tau, s)
    assert np.all(np.isfinite(out))
    assert np.max(np.abs(out)) <= lim.tau_max + 1e-9
    if np.max(np.abs(tau)) > lim.tau_max + 1e-6 and not (flags & ~int(Safety.TORQUE_LIMIT)):
        assert flags & Safety.TORQUE_LIMIT


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_commanded_torque_never_exceeds_limit(data):
    _check_tick(*_tick_case(data))


@pytest.mark.slow
@settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_commanded_torque_never_exceeds_limit_10000(data):
    _check_tick(*_tick_case(data))


def _contact(m, b, K, B, v0, T=0.004):
    """1-DOF mass m with physical damping b thrown at v0 into a sampled (zero-order hold)
    spring-damper wall at x = 0; exact integration between samples. Returns exit/entry
    kinetic energy."""
    x, v = -1e-4, v0
    for _ in range(20000):
        F = -K * x - B * v if x > 0 else 0.0
        # exact solution of m v' = F - b v over T with F held
        e = math.exp(-b * T / m)
        vinf = F / b
        x += vinf * T + (v - vinf) * (m / b) * (1 - e)
        v = vinf + (v - vinf) * e
        if x < 0 and v < 0:
            break
    return (v * v) / (v0 * v0) if x < 0 else 0.0


def _energy_case(data):
    m = data.draw(st.floats(0.3, 5.0))
    b = data.draw(st.floats(0.5, 5.0))
    B = data.draw(st.floats(0.0, 60.0))
    v0 = data.draw(st.floats(0.01, 1.5))
    frac = data.draw(st.floats(0.05, 1.0))
    K = frac * passivity_bound(b, B, 0.004)
    assert _contact(m, b, K, B, v0) <= 1.0 + 1e-9


@settings(max_examples=500, deadline=None)
@given(st.data())
def test_walls_at_the_passivity_bound_never_gain_energy(data):
    _energy_case(data)


@pytest.mark.slow
@settings(max_examples=10_000, deadline=None)
@given(st.data())
def test_walls_never_gain_energy_10000(data):
    _energy_case(data)


def test_full_stability_bound_can_gain_energy():
    # why we use half of K < 2 (b + B) / T: at the full bound a light mass gains energy
    worst = max(_contact(0.45, 1.5, 0.99 * 2 * (1.5 + B) / 0.004, B, 0.12) for B in (20, 43))
    assert worst > 1.0


def _rollouts(k: int, n: int, seconds: float, seed: int):
    """n cheap joint-space rollouts (diagonal reflected inertia, viscous friction, random
    controller torques and patient forces with spasm bursts) through the batched limiter."""
    cfg = CFGS[k]
    lim = SafetyLimiter(cfg)
    r = lim.robot
    rng = np.random.default_rng(seed)
    T, sub = 1 / cfg.control.rate_hz, 4
    inertia = rng.uniform(lim.inertia_min, lim.inertia, (n, 1))  # joint inertia, arm or not
    bq = cfg.robot.viscous_friction
    a, b = lim.ws.semi_axes
    u = rng.uniform(-0.9, 0.9, (n, 2)) / np.sqrt(2)
    q = r.inverse_kinematics(lim.ws.c + u * [a, b])
    qd = rng.normal(0, 1.0, (n, 2))
    gain = rng.uniform(0, 1, (n, 1))
    targets = lim.ws.c + rng.uniform(-1.5, 1.5, (n, 2)) * [a, b]
    push = rng.normal(0, 1, (n, 2))
    push *= (rng.uniform(0, 6, n) / np.maximum(np.linalg.norm(push, axis=1), 1e-9))[:, None]
    spasm_t = rng.uniform(0, seconds, n)
    spasm_f = rng.normal(0, 1, (n, 2)) * rng.uniform(0, 4, (n, 1))
    # the braking envelope (docs/control.md): patient torque per joint below what the soft wall
    # holds at the hard limit (lim.tau_hold), joint inertia within [inertia_min, inertia]
    tau_p_max = 0.8 * lim.tau_hold
    max_tau = 0.0
    qmin = np.broadcast_to(np.asarray(r.joint_min, float), (2,))
    qmax = np.broadcast_to(np.asarray(r.joint_max, float), (2,))
    worst = -math.inf
    for i in range(int(seconds / T)):
        s = _state(q, qd, r)
        kx = gain * 3000.0
        f_ctrl = kx * (targets - s.hand_pos) - 30 * gain * s.hand_vel
        tau_c = np.einsum("nji,nj->ni", np.nan_to_num(r.jacobian(q)), f_ctrl)
        tau, _ = lim.apply(tau_c, s)
        max_tau = max(max_tau, float(np.max(np.abs(tau))))
        f_p = push + np.where((np.abs(i * T - spasm_t) < 0.2)[:, None], spasm_f, 0.0)
        tau_p = np.einsum("nji,nj->ni", np.nan_to_num(r.jacobian(q)), f_p)
        tau_p = np.clip(tau_p, -tau_p_max, tau_p_max)
        for _ in range(sub):
            qdd = (tau + tau_p - bq * qd) / inertia
            qd = qd + qdd * T / sub
            q = q + qd * T / sub
        worst = max(worst, float(np.max(qmin - q)), float(np.max(q - qmax)))
        if r.name == "fivebar":
            g = np.atleast_2d(r.distal_angles(q))
            worst = max(worst, float(np.nanmax(r.stop_min - g)), float(np.nanmax(g - r.stop_max)))
    return max_tau, lim.tau_max, worst


@pytest.mark.parametrize("k", [0, 1, 2])
def test_random_scenarios_respect_torque_and_joint_limits(k):
    max_tau, tau_max, worst = _rollouts(k, 300, 1.0, seed=k)
    assert max_tau <= tau_max + 1e-9
    assert worst <= 0.0, f"a joint passed its limit by {math.degrees(worst):.3f} deg"
    # the limits hold with room to spare (measured: >= 1.3 deg on every robot)
    assert worst < -math.radians(0.5)


@pytest.mark.slow
@pytest.mark.parametrize("k", [0, 1, 2])
def test_random_scenarios_10000(k):
    max_tau, tau_max, worst = _rollouts(k, 3334, 2.0, seed=100 + k)
    assert max_tau <= tau_max + 1e-9 and worst <= 0.0


def test_estop_and_bad_state_give_zero_torque():
    lim = SafetyLimiter(Config())
    q = lim.robot.inverse_kinematics(lim.ws.c)
    s = _state(q, np.zeros(2), lim.robot)
    lim.estop()
    tau, flags = lim.apply(np.array([[1.0, 1.0]]), s)
    assert np.all(tau == 0) and flags[0] & Safety.ESTOP
    lim.release()
    s.hand_vel = np.array([[np.nan, 0.0]])
    tau, flags = lim.apply(np.array([[1.0, 1.0]]), s)
    assert np.all(tau == 0) and flags[0] & Safety.ZERO_TORQUE


def test_walls_push_back_and_block_the_controller():
    lim = SafetyLimiter(Config())
    r = lim.robot
    # beyond the workspace wall: a controller pushing outward is cancelled, the wall pushes in
    p = lim.ws.c + [0.0, lim.ws.semi_axes[1] + 0.03]
    q = r.inverse_kinematics(p)
    s = _state(q, np.zeros(2), r)
    tau_out = r.joint_torques(q, np.array([0.0, 10.0]))
    tau, flags = lim.apply(tau_out, s)
    f = r.handle_force(q, tau)
    assert flags & Safety.WORKSPACE_WALL and f[1] < 0
    # speed limit brakes
    s2 = _state(r.inverse_kinematics(lim.ws.c), np.zeros(2), r)
    s2.hand_vel = np.array([[1.5, 0.0]])
    tau, flags = lim.apply(np.zeros((1, 2)), s2)
    assert flags[0] & Safety.SPEED_LIMIT and r.handle_force(s2.q[0], tau[0])[0] < 0


def test_unsafe_gain_is_refused_before_torque():
    cfg = config_from_dict({"impedance": {"attractor_stiffness": 9000.0}})
    with pytest.raises(UserError, match="unsafe"):
        build_plan(cfg, exercise="square", level=1)
    cfg = config_from_dict(
        {"impedance": {"overrides": {"square": {"1": {"stiffness": 1900, "damping": 1}}}}}
    )
    with pytest.raises(UserError, match="unsafe"):
        build_plan(cfg, exercise="square", level=1)


def test_out_of_workspace_target_is_refused():
    with pytest.raises(UserError, match="outside the user workspace"):
        from rehabdata.plan import PlanRunner, plan_from_dict

        plan = plan_from_dict(
            {
                "block": [
                    {
                        "exercise": "centre_out",
                        "level": 1,
                        "repetitions": 8,
                        "params": {"radius": 0.35},
                    }
                ]
            }  # fmt: skip
        )
        PlanRunner(Config(), plan)


def test_robot_models_available():
    for c in CFGS:
        assert robot_from_config(c.robot).name == c.robot.model


def _random_states(lim, n, rng):
    """n random single states: handle points in and beyond the user workspace, plus joint
    configurations near the joint limits and stops, fast joints, big torques."""
    r = lim.robot
    a, b = lim.ws.semi_axes
    p = lim.ws.c + rng.uniform(-1.6, 1.6, (n, 2)) * [a, b]
    q = r.inverse_kinematics(p, check=False)
    lo = np.broadcast_to(np.asarray(r.joint_min, float), (2,))
    hi = np.broadcast_to(np.asarray(r.joint_max, float), (2,))
    near = rng.uniform(0, 1, n) < 0.3
    q_edge = np.where(rng.uniform(0, 1, (n, 2)) < 0.5, lo, hi) + rng.normal(0, 0.15, (n, 2))
    q = np.where(near[:, None] & np.isfinite(q), q_edge, q)
    q = np.where(np.isfinite(q), q, r.inverse_kinematics(lim.ws.c))
    if r.name == "fivebar":  # keep theta1 > theta2 and the legs able to close
        q = np.where((q[:, :1] > q[:, 1:]) & np.isfinite(r.forward_kinematics(q)), q, q[::-1])
    qd = rng.normal(0, 3, (n, 2))
    tau = rng.normal(0, 4, (n, 2))
    return q, qd, tau


def _against_batch(k: int, seed: int):
    """3000 random states of limiter k and the batch path's torques and flags for them."""
    lim = LIMITERS[k]
    q, qd, tau = _random_states(lim, 3000, np.random.default_rng(seed))
    batch = _state(q, qd, lim.robot)
    tb, fb = lim.apply_batch(tau, batch)
    return lim, lim.robot, q, qd, tau, batch, tb, fb


@pytest.mark.parametrize("k", [0, 1, 2])
def test_single_state_fast_path_equals_batch_path(k):
    lim, r, q, qd, tau, batch, tb, fb = _against_batch(k, 42 + k)
    seen = 0
    for i in range(len(q)):
        one = types.SimpleNamespace(
            q=q[i].copy(), qd=qd[i].copy(), hand_pos=batch.hand_pos[i], hand_vel=batch.hand_vel[i]
        )
        t1, f1 = lim.apply(tau[i], one)
        assert isinstance(f1, int) and t1.shape == (2,)
        assert f1 == int(fb[i]), (i, Safety(f1), Safety(int(fb[i])))
        np.testing.assert_allclose(t1, tb[i], rtol=0, atol=1e-12)
        seen |= f1
    # the random states exercise every limiter branch of the robot
    want = Safety.FORCE_LIMIT | Safety.SPEED_LIMIT | Safety.WORKSPACE_WALL | Safety.TORQUE_LIMIT
    want |= Safety.JOINT_WALL | Safety.SINGULARITY_GUARD
    if r.name == "fivebar":
        want |= Safety.STOP_WALL
    assert seen & want == want, Safety(want & ~seen)
    # non-finite input and e-stop on the fast path
    one = types.SimpleNamespace(q=q[0], qd=np.array([np.nan, 0.0]), hand_pos=q[0], hand_vel=q[0])
    t1, f1 = lim.apply(tau[0], one)
    assert np.all(t1 == 0) and f1 & Safety.ZERO_TORQUE
    lim.estop()
    try:
        t1, f1 = lim.apply(tau[0], _state(q[0], qd[0], r))
        assert np.all(t1 == 0) and f1 & Safety.ESTOP
    finally:
        lim.release()


@pytest.mark.parametrize("k", [0, 1, 2])
def test_loop_call_with_its_kinematics_equals_batch_path(k):
    """apply_xy, the control loop's call, reads the loop's HandleKinematics (state.kin) instead
    of the arrays and its own Jacobian: same torques and flags as the batch path."""
    lim, _, q, qd, tau, batch, tb, fb = _against_batch(k, 7 + k)
    kin = HandleKinematics.from_config(CFGS[k])
    used = degenerate = 0
    for i in range(len(q)):
        ok = kin.update(q[i, 0], q[i, 1], qd[i, 0], qd[i, 1], 0.0, 0.0)
        if ok and abs(kin.j00 * kin.j11 - kin.j01 * kin.j10) < 1e-12:
            degenerate += 1  # the handle on a base pivot: J is round-off in both codes
            continue
        one = types.SimpleNamespace(
            q=q[i], qd=qd[i], hand_pos=batch.hand_pos[i], hand_vel=batch.hand_vel[i], kin=kin
        )
        t0, t1, f = lim.apply_xy(float(tau[i, 0]), float(tau[i, 1]), one)
        assert isinstance(t0, float) and isinstance(f, int)
        assert f == int(fb[i]), (i, Safety(f), Safety(int(fb[i])))
        np.testing.assert_allclose([t0, t1], tb[i], rtol=0, atol=1e-9)
        used += ok
    assert used > 0.9 * len(q)  # the kinematics path, not the fallback, was tested
    assert degenerate < 0.1 * len(q)  # (the generator folds unreachable points onto a pivot)
    # a state without kinematics, and one whose kinematics failed, read the arrays
    one = types.SimpleNamespace(q=q[0], qd=qd[0], hand_pos=batch.hand_pos[0],
                                hand_vel=batch.hand_vel[0], kin=None)  # fmt: skip
    t0, t1, f = lim.apply_xy(float(tau[0, 0]), float(tau[0, 1]), one)
    np.testing.assert_allclose([t0, t1], tb[0], rtol=0, atol=1e-12)
    assert f == int(fb[0])


@pytest.mark.parametrize("k", [0, 1, 2])
def test_the_warming_pass_changes_nothing(k):
    """warm, the control loop's warming pass, runs apply_xy on the state and leaves the limiter
    as it was: one warmed before every call limits as one never warmed, and counts the same."""
    cfg = CFGS[k]
    cold, warmed = SafetyLimiter(cfg), SafetyLimiter(cfg)
    _, _, q, qd, tau, batch, _, _ = _against_batch(k, 11 + k)
    kin = HandleKinematics.from_config(cfg)
    calls = []
    inner = warmed._limit
    warmed._limit = lambda *a: calls.append(a) or inner(*a)
    for i in range(600):
        kin.update(q[i, 0], q[i, 1], qd[i, 0], qd[i, 1], 0.0, 0.0)
        one = types.SimpleNamespace(
            q=q[i], qd=qd[i], hand_pos=batch.hand_pos[i], hand_vel=batch.hand_vel[i], kin=kin
        )
        t0, t1 = float(tau[i, 0]), float(tau[i, 1])
        warmed.warm(t0, t1, one)
        warmed.warm(-t1, 3 * t0, one)
        assert warmed.apply_xy(t0, t1, one) == cold.apply_xy(t0, t1, one)
        assert warmed.count == cold.count
    assert cold.count > 100  # the states were limited: the count was there to keep
    assert len(calls) == 3 * 600  # the warming ran the limiter
