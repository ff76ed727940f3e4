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


def _shapes() -> dict[str, np.ndarray]:
    t = np.linspace(0, 2 * np.pi, 401)
    rng = np.random.default_rng(3)
    return {
        "circle": np.c_[0.08 * np.cos(t), 0.35 + 0.08 * np.sin(t)],
        "figure eight": np.c_[0.1 * np.sin(t), 0.35 + 0.05 * np.sin(2 * t)],  # (it crosses)
        "random walk": np.cumsum(rng.normal(0, 0.01, (300, 2)), axis=0),
        "with repeats": np.repeat(np.c_[np.cos(t[:40]), np.sin(t[:40])], 2, axis=0),
        "square": np.array([[0, 0], [0.1, 0], [0.1, 0.1], [0, 0.1], [0, 0]], float),
    }


@pytest.mark.parametrize("shape", list(_shapes()))
def test_the_polyline_index_finds_the_nearest_point_as_the_full_pass_does(shape):
    """The control tick's search of a long path (runs of segments in bounding circles, the
    nearer runs first; one pass over all when many are about as near, as at a circle's
    centre) against polyline_distance over every segment: the same distance, point and
    tangent (the first nearest segment), for points on, near and far from the path, the
    centre and a path traced tick by tick; and how far along it the point is."""
    from rehabdata.exercises.trajectory import PolylineIndex, nearest_on_polyline

    path = _shapes()[shape]
    ix = PolylineIndex(path)
    assert len(ix) == len(path)
    rng = np.random.default_rng(0)
    mid = (path[:-1] + path[1:]) / 2
    pts = np.concatenate([
        path, mid + rng.normal(0, 1e-3, mid.shape), rng.normal(path.mean(0), 0.1, (300, 2)),
        path.mean(0)[None], path[rng.integers(0, len(path), 50)] + rng.normal(0, 0.02, (50, 2)),
    ])  # fmt: skip
    seg = np.hypot(*np.diff(path, axis=0).T)
    cum = np.r_[0.0, np.cumsum(seg)]
    for x, y in pts.tolist():
        (d, nx, ny, tx, ty), frac = ix.nearest(x, y)
        D, N, T = polyline_distance((x, y), path)
        assert (d, nx, ny) == pytest.approx((D[0], N[0, 0], N[0, 1]), abs=1e-15)
        assert (tx, ty) == pytest.approx((T[0, 0], T[0, 1]), abs=1e-12)
        assert nearest_on_polyline(x, y, ix) == (d, nx, ny, tx, ty)
        # how far along: the arc length to the nearest point of the first nearest segment
        ab = np.diff(path, axis=0)
        u = np.clip((((x, y) - path[:-1]) * ab).sum(1) / np.where(seg > 0, seg**2, 1.0), 0, 1)
        k = int(np.argmin(np.hypot(*((x, y) - (path[:-1] + u[:, None] * ab)).T)))
        assert frac == pytest.approx((cum[k] + u[k] * seg[k]) / cum[-1], abs=1e-12)
    (d, *_), frac = ix.nearest(math.nan, 0.0)
    assert math.isnan(d) and math.isnan(frac)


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
