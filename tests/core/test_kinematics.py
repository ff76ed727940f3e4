"""Kinematics of both robots against round trips, finite differences, virtual work and known
singular configurations (ROBOTS.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rehabdata.config import Config, serial2r_config
from rehabdata.errors import UnreachableError, UserError
from rehabdata.kinematics import FiveBar, Serial2R, Singularity, robot_from_config

RNG = np.random.default_rng(12345)


def _random_reachable(robot, n: int) -> np.ndarray:
    """n uniformly random handle positions inside the robot's reachable set (rejection)."""
    reach = robot.l1 + robot.l2
    out = []
    while sum(len(o) for o in out) < n:
        p = RNG.uniform([-reach, -reach], [reach, reach], (4 * n, 2))
        out.append(p[robot.reachable(p)])
    return np.concatenate(out)[:n]


def _fd_jacobian(fk, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = [(fk(q + h * e) - fk(q - h * e)) / (2 * h) for e in np.eye(2)]
    return np.stack(cols, axis=-1)


# --- round trips ------------------------------------------------------------------------------


@pytest.mark.parametrize("l1,l2", [(0.3, 0.3), (0.25, 0.35), (0.4, 0.3)])
def test_fivebar_fk_ik_round_trip(l1, l2):
    fb = FiveBar(l1=l1, l2=l2)
    p = _random_reachable(fb, 10_000)
    q = fb.inverse_kinematics(p)
    assert np.all(q[:, 0] > q[:, 1])  # working configuration theta1 > theta2
    np.testing.assert_allclose(fb.forward_kinematics(q), p, atol=1e-9, rtol=0)


def test_fivebar_ik_matches_law_of_cosines():
    """Independent check: each leg's elbow is l1 from O and l2 from P."""
    fb = FiveBar()
    p = _random_reachable(fb, 2000)
    e1, e2 = fb.elbows(fb.inverse_kinematics(p))
    for e in (e1, e2):
        np.testing.assert_allclose(np.linalg.norm(e, axis=1), fb.l1, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(p - e, axis=1), fb.l2, atol=1e-12)


@pytest.mark.parametrize("elbow", ["up", "down"])
def test_serial2r_fk_ik_round_trip_both_branches(elbow):
    arm = Serial2R(l1=0.2, l2=0.2, elbow=elbow)
    p = _random_reachable(arm, 10_000)
    q = arm.inverse_kinematics(p)
    assert np.all(q[:, 1] >= 0) if elbow == "up" else np.all(q[:, 1] <= 0)
    np.testing.assert_allclose(arm.forward_kinematics(q), p, atol=1e-9, rtol=0)


def test_serial2r_ik_from_random_joint_angles():
    """Start from joints: IK on the branch of theta2's sign gives back the same joints."""
    arm = Serial2R(l1=0.25, l2=0.18)
    q = np.stack([RNG.uniform(0.05, math.pi - 0.05, 10_000), RNG.uniform(-3.0, 3.0, 10_000)], -1)
    q = q[np.abs(np.sin(q[:, 1])) > 1e-3]
    p = arm.forward_kinematics(q)
    for elbow, sel in (("up", q[:, 1] > 0), ("down", q[:, 1] < 0)):
        back = arm.inverse_kinematics(p[sel], check=False, elbow=elbow)
        ok = np.all(np.isfinite(back), axis=1)
        assert ok.mean() > 0.95
        np.testing.assert_allclose(back[ok], q[sel][ok], atol=1e-9)
        np.testing.assert_allclose(arm.forward_kinematics(back[ok]), p[sel][ok], atol=1e-9)


# --- Jacobians and power ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "robot", [FiveBar(), FiveBar(l1=0.4, l2=0.3), Serial2R(), Serial2R(l1=0.3)]
)
def test_jacobian_matches_central_differences(robot):
    p = _random_reachable(robot, 500)
    q = robot.inverse_kinematics(p)
    if isinstance(robot, FiveBar):  # stay clear of the singular set where FD is ill-posed
        q = q[robot.dexterity(q) > 0.05]
    fd = _fd_jacobian(robot.forward_kinematics, q)
    np.testing.assert_allclose(robot.jacobian(q), fd, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("robot", [FiveBar(), Serial2R(), Serial2R(mount="vertical")])
def test_power_consistency(robot):
    """F . P_dot == tau . theta_dot with tau = joint_torques(q, F) and P_dot by differences."""
    p = _random_reachable(robot, 1000)
    q = robot.inverse_kinematics(p)
    q = q[robot.dexterity(q) > 0.05]
    qd = RNG.normal(size=q.shape)
    force = RNG.normal(scale=20.0, size=q.shape)
    h = 1e-6
    pd = (robot.forward_kinematics(q + h * qd) - robot.forward_kinematics(q - h * qd)) / (2 * h)
    tau = robot.joint_torques(q, force)
    np.testing.assert_allclose(np.sum(force * pd, 1), np.sum(tau * qd, 1), atol=1e-5, rtol=1e-6)
    # handle_force inverts joint_torques
    np.testing.assert_allclose(robot.handle_force(q, tau), force, atol=1e-6, rtol=1e-6)


def test_single_vector_shapes():
    fb = FiveBar()
    q = fb.inverse_kinematics([0.0, 0.4])
    assert q.shape == (2,)
    assert fb.jacobian(q).shape == (2, 2)
    assert fb.joint_torques(q, [1.0, 0.0]).shape == (2,)
    assert np.ndim(fb.dexterity(q)) == 0


# --- dexterity --------------------------------------------------------------------------------


def test_fivebar_dexterity_closed_form():
    """Symmetric legs give K = A diag(1, -1), so cond(J^-1 K) = cond(J) and the dexterity is
    min(tan d, cot d), d the angle between a distal link and PO: cos d = (r^2 + l2^2 - l1^2) /
    (2 r l2); 1 where the distal links are perpendicular."""
    for l1, l2 in ((0.3, 0.3), (0.25, 0.35)):
        fb = FiveBar(l1=l1, l2=l2)
        p = _random_reachable(fb, 2000)
        r = np.hypot(p[:, 0], p[:, 1])
        d = np.arccos((r**2 + l2**2 - l1**2) / (2 * r * l2))
        expect = np.minimum(np.tan(d), 1 / np.tan(d))
        np.testing.assert_allclose(fb.dexterity(fb.inverse_kinematics(p)), expect, atol=1e-9)
    # L = 0.3: isotropic at r = 2 L cos 45 deg
    fb = FiveBar()
    assert fb.dexterity(fb.inverse_kinematics([0.0, 0.6 * math.cos(math.pi / 4)])) == (
        pytest.approx(1.0, abs=1e-12)
    )


def test_fivebar_dexterity_depends_only_on_radius():
    fb = FiveBar()
    phi = np.radians(np.linspace(50, 130, 9))
    p = 0.4 * np.stack([np.cos(phi), np.sin(phi)], -1)
    d = fb.dexterity(fb.inverse_kinematics(p))
    assert np.ptp(d) < 1e-12


# --- singularities ----------------------------------------------------------------------------


def test_fivebar_type_one_stretched_and_folded():
    """A stretched or folded leg: det K = 0 (with the coaxial base both legs, so det J too)."""
    free = FiveBar(stop_min=0.0, stop_max=math.pi, joint_min=-math.pi, joint_max=2 * math.pi)
    for r in (0.6 - 1e-9, 1e-9):  # stretched at R_max, folded at |l1 - l2| = 0
        q = free.inverse_kinematics([0.0, r])
        kind = int(free.singularity(q))
        assert kind & Singularity.TYPE_I
        assert free.dexterity(q) < 1e-3
    # elbows coincident (theta1 == theta2): handle undefined, never classified NONE
    assert int(free.singularity([1.0, 1.0])) == Singularity.BOTH


def test_fivebar_type_two_distal_links_aligned():
    """l1 > l2: at r^2 = l1^2 - l2^2 the distal links lie on one line through P (det J = 0)
    while neither leg is stretched (det K != 0), inside the joint limits and the stops."""
    l1, l2 = 0.4, 0.3
    fb = FiveBar(l1=l1, l2=l2)
    r = math.sqrt(l1**2 - l2**2)
    psi = math.acos(r / l1)
    q = np.array([math.pi / 2 + psi, math.pi / 2 - psi])
    p = fb.forward_kinematics(q)
    np.testing.assert_allclose(p, [0.0, r], atol=1e-7)  # sqrt amplifies round-off here
    e1, e2 = fb.elbows(q)
    u1, u2 = p - e1[0], p - e2[0]
    assert abs(u1[0] * u2[1] - u1[1] * u2[0]) < 1e-7 * l2**2  # aligned
    assert fb.within_limits(q)
    assert int(fb.singularity(q)) == Singularity.TYPE_II
    assert fb.dexterity(q) < 1e-6
    # inside that circle is the other assembly mode: not reachable on the working branch
    assert not fb.reachable([0.0, 0.9 * r])


def test_fivebar_regular_configuration():
    fb = FiveBar()
    q = fb.inverse_kinematics([0.05, 0.42])
    assert int(fb.singularity(q)) == Singularity.NONE


@pytest.mark.parametrize("t2,expect", [(0.0, 1), (math.pi, 1), (-math.pi, 1), (1.0, 0)])
def test_serial2r_singularities(t2, expect):
    arm = Serial2R()
    q = np.array([0.7, t2])
    assert int(arm.singularity(q)) == expect * Singularity.TYPE_I
    assert arm.det_jacobian(q) == pytest.approx(arm.l1 * arm.l2 * math.sin(t2), abs=1e-15)
    np.testing.assert_allclose(np.linalg.det(arm.jacobian(q)), arm.det_jacobian(q), atol=1e-15)


# --- out of reach and limits ------------------------------------------------------------------


@pytest.mark.parametrize(
    "robot,p",
    [
        (FiveBar(), [0.0, 0.65]),  # beyond l1 + l2
        (FiveBar(), [0.0, 0.59]),  # inside reach but elbow angle beyond the 150 deg stop
        (FiveBar(), [0.0, 0.10]),  # elbow angle below the 30 deg stop
        (FiveBar(), [0.0, -0.40]),  # -y half plane: joint limits
        (Serial2R(), [0.0, 0.45]),
        (Serial2R(), [0.0, -0.39]),  # theta1 would be beyond [0, 180] deg on both branches
    ],
)
def test_unreachable_raises_or_masks(robot, p):
    with pytest.raises(UnreachableError) as err:
        robot.inverse_kinematics(np.array([[0.0, 0.4 if robot.name == "fivebar" else 0.2], p]))
    assert isinstance(err.value, UserError)
    assert "point 1" in str(err.value)
    q = robot.inverse_kinematics(np.array([p]), check=False)
    assert np.all(np.isnan(q))
    assert not robot.reachable(np.array(p))


def test_nan_rows_always_come_with_a_false_mask():
    for robot in (FiveBar(), FiveBar(l1=0.4, l2=0.3), Serial2R(), Serial2R(elbow="down")):
        p = RNG.uniform(-0.8, 0.8, (20_000, 2))
        q = robot.inverse_kinematics(p, check=False)
        nan_rows = np.any(np.isnan(q), axis=1)
        np.testing.assert_array_equal(nan_rows, ~robot.reachable(p))
        assert robot.within_limits(q[~nan_rows]).all()


def test_fivebar_stop_radii():
    """Law of cosines: r = sqrt(l1^2 + l2^2 - 2 l1 l2 cos g) at the 30 and 150 deg stops."""
    fb = FiveBar()
    lo, hi = fb.reach
    assert lo == pytest.approx(2 * 0.3 * math.sin(math.radians(15)))
    assert hi == pytest.approx(2 * 0.3 * math.sin(math.radians(75)))
    assert fb.reachable([0.0, lo + 1e-4]) and not fb.reachable([0.0, lo - 1e-4])
    assert fb.reachable([0.0, hi - 1e-4]) and not fb.reachable([0.0, hi + 1e-4])


# --- from config ------------------------------------------------------------------------------


def test_robot_from_config_defaults_reproduce_the_prototype():
    fb = robot_from_config(Config().robot)
    assert isinstance(fb, FiveBar)
    assert (fb.l1, fb.l2) == (0.3, 0.3)
    assert math.degrees(fb.joint_min) == pytest.approx(-45)
    assert math.degrees(fb.joint_max) == pytest.approx(225)
    assert math.degrees(fb.stop_min) == pytest.approx(30)
    assert math.degrees(fb.stop_max) == pytest.approx(150)
    arm = robot_from_config(serial2r_config("vertical").robot)
    assert isinstance(arm, Serial2R)
    assert (arm.l1, arm.l2, arm.mount) == (0.2, 0.2, "vertical")
    np.testing.assert_allclose(arm.gravity, [0.0, -9.80665])
