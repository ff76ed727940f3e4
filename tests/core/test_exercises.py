"""Exercises: minimum-jerk maths, placement in the workspace, trials and success rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rehabdata.config import Config, serial2r_config
from rehabdata.errors import UserError
from rehabdata.exercises import (
    EXERCISES,
    TASKS,
    TrialScore,
    check_trial_in_workspace,
    exercise_params,
    generate,
    minimum_jerk,
    polyline_distance,
    user_workspace,
)
from rehabdata.kinematics import robot_from_config
from rehabdata.schema import Phase

CONFIGS = {
    "fivebar": Config(),
    "serial2r-tabletop": serial2r_config("tabletop"),
    "serial2r-vertical": serial2r_config("vertical"),
}


def test_minimum_jerk_flash_hogan():
    T, d = 1.2, np.array([0.14, -0.05])
    t = np.linspace(0, T, 2401)
    pos, vel, acc = minimum_jerk([0, 0], d, T, t)
    assert np.allclose(pos[0], 0) and np.allclose(pos[-1], d)
    speed = np.linalg.norm(vel, axis=1)
    assert speed.max() == pytest.approx(1.875 * np.linalg.norm(d) / T, rel=1e-6)
    assert np.allclose(np.gradient(pos, t, axis=0)[5:-5], vel[5:-5], atol=1e-5)
    assert np.allclose(np.gradient(vel, t, axis=0)[5:-5], acc[5:-5], atol=1e-4)


def test_polyline_distance_analytic():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    d, near, tan = polyline_distance(np.array([[0.5, 0.3], [1.4, 0.5], [-1.0, 0.0]]), path)
    assert np.allclose(d, [0.3, 0.4, 1.0])
    assert np.allclose(near, [[0.5, 0], [1, 0.5], [0, 0]])
    assert np.allclose(tan[1], [0, 1])


@pytest.mark.parametrize("name", list(CONFIGS))
def test_workspace_reachable_and_dexterous(name):
    robot = robot_from_config(CONFIGS[name].robot)
    ws = user_workspace(robot)
    th = np.linspace(0, 2 * np.pi, 360)
    rim = ws.c + np.stack([ws.semi_axes[0] * np.cos(th), ws.semi_axes[1] * np.sin(th)], -1)
    assert robot.reachable(rim).all() and robot.reachable(ws.c).all()
    if name == "fivebar":
        assert ws.semi_axes == (0.30, 0.14)  # ROBOTS.md 600 x 280 mm
        # dexterity is a function of r only: the ellipse mean is best where it sits
        for dy in (-0.02, 0.02):
            q = robot.inverse_kinematics(rim + [0, dy], check=False)
            ok = np.isfinite(q).all(1)
            assert not ok.all() or robot.dexterity(q).mean() <= ws.mean_dexterity + 0.02
    else:
        q = robot.inverse_kinematics(rim)
        assert robot.dexterity(q).min() >= 0.24  # placed at 1.25 x the 0.2 guard (sampled)


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("exercise", list(TASKS))
def test_every_exercise_fits_every_robot(name, exercise):
    robot = robot_from_config(CONFIGS[name].robot)
    ws = user_workspace(robot)
    p = exercise_params(exercise, None, ws)
    gen = generate(exercise, p, ws, 0.004, np.random.default_rng(1))
    for _ in range(3):
        tr = next(gen)
        check_trial_in_workspace(tr, ws)
        assert tr.pos.shape == tr.vel.shape == (tr.n, 2) and len(tr.phase) == tr.n
        assert np.isfinite(tr.pos).all() and tr.task == TASKS[exercise]
        if exercise != "free":
            assert (tr.phase == Phase.MOVEMENT).any()
            # velocity is the derivative of the reference (continuity: no jumps)
            fd = np.gradient(tr.pos, 0.004, axis=0)
            assert np.abs(fd - tr.vel)[2:-2].max() < 0.05
    assert EXERCISES[exercise] > 0


def test_centre_out_eight_targets_out_and_back():
    ws = user_workspace(robot_from_config(Config().robot))
    p = exercise_params("centre_out", None, ws)
    gen = generate("centre_out", p, ws, 0.004, np.random.default_rng(0))
    trials = [next(gen) for _ in range(8)]
    goals = np.array([t.goal for t in trials])
    assert np.allclose(np.linalg.norm(goals - ws.c, axis=1), 0.14)
    ang = np.sort(np.degrees(np.arctan2(*(goals - ws.c).T[::-1])) % 360)
    assert np.allclose(ang, np.arange(8) * 45, atol=1e-6)
    for t in trials:
        assert np.allclose(t.pos[0], ws.c) and np.allclose(t.pos[-1], ws.c)  # out and back
        moving = t.phase == Phase.MOVEMENT
        assert np.allclose(t.pos[moving][-1], t.goal, atol=1e-9)


def test_explicit_size_that_does_not_fit_is_refused():
    ws = user_workspace(robot_from_config(serial2r_config().robot))
    assert exercise_params("centre_out", None, ws)["radius"] <= ws.inner_radius
    p = exercise_params("centre_out", {"radius": 0.3}, ws)
    gen = generate("centre_out", p, ws, 0.004, np.random.default_rng(0))
    with pytest.raises(UserError, match="outside the user workspace"):
        for _ in range(8):
            check_trial_in_workspace(next(gen), ws)
    with pytest.raises(UserError, match="unknown parameter"):
        exercise_params("square", {"radius": 0.1}, ws)


def test_a_tracking_target_stays_in_the_workspace_at_any_phase():
    """Each axis of the tracking target is a sum of two sines bounded by amplitude x
    semi-axis, so both peak together at amplitude x sqrt 2 of the ellipse: an amplitude above
    1/sqrt 2 is refused (random phases could reach beyond the edge in some later trial, which a
    check of the first trials does not see), and at the bound every row of 100 trials is in."""
    from rehabdata.exercises.library import TRACKING_MAX_AMPLITUDE

    ws = user_workspace(robot_from_config(Config().robot))
    with pytest.raises(UserError, match="out of the workspace"):
        exercise_params("tracking", {"amplitude": 0.72}, ws)
    p = exercise_params("tracking", {"amplitude": TRACKING_MAX_AMPLITUDE}, ws)
    a, b = ws.semi_axes
    for seed in range(3):
        gen = generate("tracking", p, ws, 0.004, np.random.default_rng(seed))
        for _ in range(100):
            pos = next(gen).pos
            rho = np.hypot((pos[:, 0] - ws.c[0]) / a, (pos[:, 1] - ws.c[1]) / b)
            assert rho.max() <= 1.0 + 1e-9


def test_success_rules():
    ws = user_workspace(robot_from_config(Config().robot))
    for ex, offset, expect in [("square", 0.0, True), ("square", 0.03, False)]:
        tr = next(generate(ex, exercise_params(ex, None, ws), ws, 0.004, np.random.default_rng(0)))
        sc = TrialScore(tr)
        for i in range(tr.n):
            sc.update(i, tr.pos[i] + [0.0, offset])
        res = sc.result(ws)
        assert res["success"] is expect, (ex, offset, res)
        assert res["rms_error_m"] == pytest.approx(offset, abs=1e-9)
    for reach, expect in [(1.0, True), (0.6, False)]:  # a hand falling short of the target
        tr = next(generate("centre_out", exercise_params("centre_out", None, ws), ws, 0.004,
                           np.random.default_rng(0)))  # fmt: skip
        sc = TrialScore(tr)
        for i in range(tr.n):
            sc.update(i, ws.c + reach * (tr.pos[i] - ws.c))
        res = sc.result(ws)
        assert res["success"] is expect
        assert res["min_goal_distance_m"] == pytest.approx((1 - reach) * 0.14, abs=1e-6)
    tr = next(generate("free", exercise_params("free", None, ws), ws, 0.004,
                       np.random.default_rng(0)))  # fmt: skip
    sc = TrialScore(tr)
    th = np.linspace(0, 2 * math.pi, tr.n)
    for i in range(tr.n):  # sweep the whole ellipse boundary: area ~ pi a b
        sc.update(i, ws.c + 0.99 * np.array(ws.semi_axes) * [math.cos(th[i]), math.sin(th[i])])
    res = sc.result(ws)
    assert res["area_m2"] == pytest.approx(0.99**2 * ws.area, rel=0.01) and res["success"]
