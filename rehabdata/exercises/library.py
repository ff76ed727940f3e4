"""The exercises: reference target(t), trial boundaries and phases, success rules, task strings.

Each exercise turns its parameters and the user workspace into a stream of :class:`Trial`
objects sampled at the control period. Protocols follow shared/METRICS.md: centre-out reaching
to 8 targets on a 0.14 m radius, out and back (InMotion); circle, square (five-bar
demonstration) and figure-eight tracing; free exploration for workspace measurement; tracking a
moving target; and a game where targets appear at random. Sizes default to the protocol value,
shrunk to fit the workspace; a size given explicitly that does not fit is refused.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from rehabdata.errors import UserError
from rehabdata.exercises.trajectory import (
    SCALAR_PATH_POINTS,
    PolylineIndex,
    minimum_jerk,
    minimum_jerk_scalar,
    nearest_on_polyline,
)
from rehabdata.exercises.workspace import Workspace
from rehabdata.schema import Phase

Array = np.ndarray

#: Exercise codes stored in the frame field ``exercise_id``.
EXERCISES: dict[str, int] = {
    "none": 0,
    "centre_out": 1,
    "circle": 2,
    "square": 3,
    "figure_eight": 4,
    "free": 5,
    "tracking": 6,
    "game": 7,
}
EXERCISE_NAMES = {v: k for k, v in EXERCISES.items()}

#: What the patient is told for each exercise.
TASKS: dict[str, str] = {
    "centre_out": "Move to the target that lights up, hold it, then come back to the centre.",
    "circle": "Trace the circle, following the moving dot.",
    "square": "Trace the square, following the moving dot.",
    "figure_eight": "Trace the figure eight, following the moving dot.",
    "free": "Move the handle freely and explore as far as is comfortable in every direction.",
    "tracking": "Keep the handle on the moving target.",
    "game": "Hit each target as soon as it appears.",
}

#: Default parameters of each exercise (seconds, metres).
DEFAULTS: dict[str, dict[str, float]] = {
    "centre_out": {
        "radius": 0.14,
        "reaction": 0.5,
        "move_time": 1.5,
        "hold": 0.5,
        "rest": 0.3,
        "tolerance": 0.015,
    },
    "circle": {"radius": 0.08, "lap_time": 6.0, "reaction": 0.5, "hold": 0.3, "tolerance": 0.01},
    "square": {"side": 0.12, "edge_time": 1.5, "reaction": 0.5, "hold": 0.3, "tolerance": 0.01},
    "figure_eight": {
        "width": 0.2,
        "height": 0.1,
        "lap_time": 8.0,
        "reaction": 0.5,
        "hold": 0.3,
        "tolerance": 0.012,
    },
    "free": {"duration": 30.0, "area_fraction": 0.3},
    "tracking": {"duration": 20.0, "amplitude": 0.6, "speed": 1.0, "tolerance": 0.02},
    "game": {"reaction": 0.3, "move_time": 1.2, "time_limit": 2.5, "tolerance": 0.02},
}
_SIZE_KEYS = {"radius", "side", "width", "height", "amplitude"}
#: the game's targets lie inside this share of the workspace ellipse (about its centre)
GAME_AREA = 0.8
#: peak over mean speed of a minimum-jerk movement (15/8; Flash & Hogan 1985)
MINJERK_PEAK = 1.875
#: the range of each parameter a plan may set (sizes [m] also have to fit the workspace);
#: times [s] short enough to make the reference faster than the safety limit are refused by
#: the plan's check of the reference speed (rehabdata.plan)
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "radius": (0.01, 1.0), "side": (0.01, 1.0), "width": (0.01, 1.0), "height": (0.01, 1.0),
    "amplitude": (0.05, 1.0), "tolerance": (0.001, 0.1), "area_fraction": (0.01, 1.0),
    "speed": (0.05, 5.0), "reaction": (0.05, 10.0), "hold": (0.05, 10.0), "rest": (0.05, 60.0),
    "move_time": (0.2, 20.0), "edge_time": (0.2, 60.0), "lap_time": (1.0, 300.0),
    "time_limit": (0.3, 60.0), "duration": (1.0, 1800.0),
}  # fmt: skip

#: the largest tracking amplitude (a fraction of the workspace's semi-axes, on each axis): with
#: both axes at their peak at once the target is amp * sqrt 2 of the way to the ellipse's edge
TRACKING_MAX_AMPLITUDE = 1.0 / math.sqrt(2.0)

#: Levels each exercise allows (free exploration has no path to attract to or guide along).
LEVELS: dict[str, tuple[int, ...]] = {name: (1, 2, 3, 4) for name in TASKS} | {"free": (3, 4)}


@dataclass
class Trial:
    """One trial sampled at ``dt``: the reference, the phase, what the screen shows."""

    exercise: str
    index: int
    kind: str  # "reach" (point to point), "path" (shape), "track", "free"
    dt: float
    pos: Array  # (n, 2) reference position
    vel: Array  # (n, 2)
    acc: Array  # (n, 2)
    phase: Array  # (n,) int8 schema.Phase
    screen: Array  # (n, 2) what the screen shows, NaN = nothing
    path: Array  # (m, 2) polyline the channel follows (level 2) and deviation is measured to
    goal: Array | None = None
    tolerance: float = 0.01
    params: dict[str, float] = field(default_factory=dict)

    @property
    def task(self) -> str:
        return TASKS[self.exercise]

    @property
    def n(self) -> int:
        return len(self.pos)

    @property
    def duration(self) -> float:
        return self.n * self.dt

    @property
    def start(self) -> Array:
        return self.pos[0]

    @property
    def end(self) -> Array:
        return self.pos[-1]

    def index_at(self, t: float) -> int:
        return min(max(int(round(t / self.dt)), 0), self.n - 1)

    @cached_property
    def rows(self) -> TrialRows:
        """The samples as plain Python lists, for the control tick (built once, on first use:
        a trial's arrays must not be changed after it is generated; make a new Trial)."""
        g = self.goal
        return TrialRows(
            pos=[tuple(r) for r in self.pos.tolist()],
            vel=[tuple(r) for r in self.vel.tolist()],
            screen=[tuple(r) for r in self.screen.tolist()],
            phase=self.phase.tolist(),
            n=self.n,
            duration=self.duration,
            goal=None if g is None else (float(g[0]), float(g[1])),
            peak_speed=self.peak_speed,
            # short paths as plain points for nearest_on_polyline, long ones and shapes indexed
            # (a shape's tells how far along it the hand is); a moving target's path is the
            # stretch of it about the row of the tick (TrialRows.path_at)
            path=(
                self.path.tolist()
                if len(self.path) <= SCALAR_PATH_POINTS and self.kind != "path"
                else PolylineIndex(self.path)
            ),
            window=_track_window(self.dt) if self.kind == "track" else 0,
        )

    @property
    def peak_speed(self) -> float:
        return float(np.max(np.linalg.norm(self.vel, axis=1))) if self.n else 0.0


@dataclass(frozen=True)
class TrialRows:
    """:attr:`Trial.rows`: per-sample tuples ``(x, y)`` and phase ints, no NumPy per tick."""

    pos: list[tuple[float, float]]
    vel: list[tuple[float, float]]
    screen: list[tuple[float, float]]
    phase: list[int]
    n: int
    duration: float
    goal: tuple[float, float] | None
    peak_speed: float
    path: Any  # list of [x, y], or a PolylineIndex when longer than SCALAR_PATH_POINTS
    window: int = 0  # a track's: the rows between the points of the stretch (path_at)
    _at: list = field(default_factory=lambda: [-1, None])  # path_at's last (row, stretch)

    def path_at(self, i: int) -> Any:
        """The path the channel follows and the deviation is measured to at row ``i``: the
        trial's, or, for a moving target (``track``), the stretch of its path from
        :data:`TRACK_WINDOW_S` before the row to as long after, as at most 15 points (the
        same list for the same row). The whole 20 s curve would guide the hand to whatever
        part of it is nearest, not to the target, and cost a pass over 5000 segments a tick."""
        w = self.window
        if not w:
            return self.path
        at = self._at
        if at[0] == i:
            return at[1]
        pos, n = self.pos, self.n
        lo = i - TRACK_WINDOW_POINTS * w
        while lo < 0:
            lo += w
        hi = min(i + TRACK_WINDOW_POINTS * w, n - 1)
        pts = pos[lo : hi + 1 : w]
        if len(pts) < 2:
            pts = [pos[max(i - 1, 0)], pos[min(i + 1, n - 1)]]
        at[0], at[1] = i, pts
        return pts


#: a moving target's path about its row (TrialRows.path_at): this long before and after it [s],
#: in this many points on each side
TRACK_WINDOW_S, TRACK_WINDOW_POINTS = 0.25, 7


def _track_window(dt: float) -> int:
    """The rows between two points of a track's stretch of path at sampling period ``dt``."""
    return max(1, math.ceil(TRACK_WINDOW_S / dt / TRACK_WINDOW_POINTS))


_MOVEMENT = int(Phase.MOVEMENT)
_TRACING = frozenset(int(p) for p in (Phase.MOVEMENT, Phase.HOLD))
#: a shape's success: traced along this fraction of its length at least, in stretches of
#: 1 / PATH_BINS of it (TrialScore.coverage)
PATH_BINS, PATH_COVERAGE_MIN = 20, 0.9
_NEAR_GOAL = frozenset(int(p) for p in (Phase.MOVEMENT, Phase.HOLD, Phase.CORRECTION))


class TrialScore:
    """Accumulates a trial's samples and applies the exercise's success rule."""

    def __init__(self, trial: Trial) -> None:
        self.trial = trial
        self.n = 0
        self.sq_err = 0.0
        self.path_dev_sum = 0.0
        self.path_dev_max = 0.0
        self.min_goal = math.inf
        self.hand: list[Array] = []
        # a shape's: the stretches of it (of PATH_BINS) the hand was traced along
        self.traced = [False] * PATH_BINS
        self._near = 2.0 * trial.tolerance

    def update(self, i: int, hand: Array) -> None:
        tr = self.trial
        rows = tr.rows  # plain floats: called every control tick
        ph = rows.phase[i]
        if tr.kind == "free":
            if i % 5 == 0:
                self.hand.append(np.array(hand, float))
            return
        h0, h1 = float(hand[0]), float(hand[1])
        kind = tr.kind
        if ph == _MOVEMENT or kind == "track":
            p0, p1 = rows.pos[i]
            e0, e1 = h0 - p0, h1 - p1
            self.sq_err += e0 * e0 + e1 * e1
            dev = nearest_on_polyline(h0, h1, rows.path_at(i))[0]
            self.path_dev_sum += dev
            if dev > self.path_dev_max:
                self.path_dev_max = dev
            self.n += 1
        if kind == "path" and ph in _TRACING:
            (d, *_), frac = rows.path.nearest(h0, h1)
            if d <= self._near:  # (the hand near the shape there, not cutting across)
                self.traced[min(int(frac * PATH_BINS), PATH_BINS - 1)] = True
        g = rows.goal
        if g is not None and ph in _NEAR_GOAL:
            d0, d1 = h0 - g[0], h1 - g[1]
            d = math.sqrt(d0 * d0 + d1 * d1)
            if d < self.min_goal:
                self.min_goal = d

    @property
    def rms_error(self) -> float:
        return math.sqrt(self.sq_err / self.n) if self.n else 0.0

    @property
    def mean_deviation(self) -> float:
        return self.path_dev_sum / self.n if self.n else 0.0

    @property
    def coverage(self) -> float:
        """The fraction of a shape the hand traced (:data:`PATH_BINS` stretches of equal
        length; one counts once the nearest point of the hand, within twice the tolerance of
        it, fell in it during the movement or the hold)."""
        return sum(self.traced) / PATH_BINS

    def area(self) -> float:
        if len(self.hand) < 3:
            return 0.0
        from scipy.spatial import ConvexHull, QhullError

        try:
            return float(ConvexHull(np.asarray(self.hand)).volume)
        except QhullError:
            return 0.0

    def result(self, workspace: Workspace) -> dict[str, Any]:
        tr = self.trial
        out: dict[str, Any] = {
            "rms_error_m": self.rms_error,
            "mean_deviation_m": self.mean_deviation,
            "max_deviation_m": self.path_dev_max,
        }
        if tr.kind == "reach":
            out["min_goal_distance_m"] = self.min_goal
            ok = self.min_goal <= tr.tolerance
        elif tr.kind == "free":
            a = self.area()
            out["area_m2"] = a
            ok = a >= tr.params["area_fraction"] * workspace.area
        elif tr.kind == "track":
            ok = self.rms_error <= tr.tolerance
        else:
            # on the shape, and around it: a hand that stayed on the start point deviates from
            # no path
            out["path_coverage"] = c = self.coverage
            ok = self.mean_deviation <= tr.tolerance and c >= PATH_COVERAGE_MIN
        out["success"] = bool(ok)
        return out


def exercise_params(name: str, params: dict[str, Any] | None, ws: Workspace) -> dict[str, float]:
    """Merge ``params`` over the defaults, fit default sizes to the workspace, and refuse
    unknown keys, non-positive values and explicit sizes that do not fit."""
    if name not in TASKS:
        raise UserError(f"unknown exercise {name!r}; choose one of {', '.join(TASKS)}")
    p = dict(DEFAULTS[name])
    given = dict(params or {})
    for k, v in given.items():
        if k not in p:
            raise UserError(f"exercise {name}: unknown parameter {k!r}; known: {', '.join(p)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise UserError(f"exercise {name}: parameter {k} = {v!r} must be a positive number")
        lo, hi = PARAM_RANGES[k]
        if not lo <= v <= hi:
            raise UserError(
                f"exercise {name}: parameter {k} = {v!r} is out of range [{lo:g}, {hi:g}]"
            )
        p[k] = float(v)
    if name == "tracking" and p["amplitude"] > TRACKING_MAX_AMPLITUDE:
        raise UserError(
            f"exercise tracking: parameter amplitude = {p['amplitude']:g} could take the moving "
            f"target out of the workspace (at most {TRACKING_MAX_AMPLITUDE:.3f} of its "
            "semi-axes on both axes at once: 1/sqrt 2)"
        )
    if name == "game" and p["time_limit"] < p["move_time"]:
        raise UserError(
            f"exercise game: parameter time_limit = {p['time_limit']:g} s is shorter than "
            f"move_time = {p['move_time']:g} s (the target shows for time_limit: the reference "
            "would not reach it)"
        )
    a, b = ws.semi_axes
    fit = {
        "centre_out": ("radius", min(a, b)),
        "circle": ("radius", 0.9 * min(a, b)),
        "square": ("side", 0.9 * math.sqrt(2) * min(a, b)),
        "figure_eight": ("width", 1.8 * a),
    }
    if name in fit:
        key, limit = fit[name]
        if key not in given:
            p[key] = min(p[key], limit)
    if name == "figure_eight" and "height" not in given:
        p["height"] = min(p["height"], 1.8 * b)
    return p


def _pad(phase: Phase, seconds: float, at: Array, dt: float) -> tuple[Array, ...]:
    n = max(int(round(seconds / dt)), 0)
    pos = np.repeat(np.asarray(at, float)[None], n, axis=0)
    z = np.zeros((n, 2))
    return pos, z, z.copy(), np.full(n, int(phase), np.int8)


def _cat(*parts: tuple[Array, ...]) -> tuple[Array, ...]:
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(4))


def _move(x0: Array, x1: Array, seconds: float, dt: float, phase: Phase) -> tuple[Array, ...]:
    n = max(int(round(seconds / dt)), 1)
    t = (np.arange(n) + 1) * dt
    pos, vel, acc = minimum_jerk(x0, x1, seconds, t)
    return pos, vel, acc, np.full(n, int(phase), np.int8)


def _curve(f, seconds: float, dt: float) -> tuple[Array, ...]:
    """A closed curve p = f(s), s in [0, 2 pi], with minimum-jerk time scaling s(t)."""
    n = max(int(round(seconds / dt)), 2)
    tau = (np.arange(n) + 1) * dt / seconds
    s, ds, dds = minimum_jerk_scalar(tau)
    s, ds, dds = 2 * np.pi * s, 2 * np.pi * ds / seconds, 2 * np.pi * dds / seconds**2
    p, dp, ddp = f(s)
    vel = dp * ds[:, None]
    acc = ddp * (ds**2)[:, None] + dp * dds[:, None]
    return p, vel, acc, np.full(n, int(Phase.MOVEMENT), np.int8)


#: the points of a traced curve's path (circle, figure eight): evenly spaced along it, so that
#: no stretch is denser than another (a 0.08 m circle: 1.3 mm apart, 2.5 um off the curve)
PATH_POINTS = 401


def _even_along(points: Array, n: int) -> Array:
    """``n`` points evenly spaced along the polyline ``points``, its ends kept."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 0])  # (repeated points: the reference at rest)
    s, pts = s[keep], points[keep]
    u = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(u, s, pts[:, 0]), np.interp(u, s, pts[:, 1])], -1)


def _trial(name, index, kind, dt, parts, screen, path, goal, p) -> Trial:
    pos, vel, acc, phase = parts
    return Trial(
        name, index, kind, dt, pos, vel, acc, phase, screen, np.asarray(path, float), goal,
        p.get("tolerance", 0.01), p,
    )  # fmt: skip


def generate(
    name: str, p: dict[str, float], ws: Workspace, dt: float, rng: np.random.Generator
) -> Iterator[Trial]:
    """Endless stream of trials of exercise ``name`` (the plan decides how many to run)."""
    c = ws.c
    nan2 = np.full(2, np.nan)
    index = 0
    if name == "centre_out":
        angles = np.arange(8) * np.pi / 4
        while True:
            for k in rng.permutation(8):
                goal = c + p["radius"] * np.array([math.cos(angles[k]), math.sin(angles[k])])
                parts = _cat(
                    _pad(Phase.REACTION, p["reaction"], c, dt),
                    _move(c, goal, p["move_time"], dt, Phase.MOVEMENT),
                    _pad(Phase.HOLD, p["hold"], goal, dt),
                    _move(goal, c, p["move_time"], dt, Phase.RETURN),
                    _pad(Phase.REST, p["rest"], c, dt),
                )
                screen = np.where((parts[3] == Phase.RETURN)[:, None], c, goal)
                screen[parts[3] == Phase.REST] = nan2
                yield _trial(name, index, "reach", dt, parts, screen, [c, goal], goal, p)
                index += 1
    elif name in ("circle", "square", "figure_eight"):
        if name == "circle":
            r = p["radius"]

            def f(s):
                u = np.stack([np.cos(s), np.sin(s)], -1)
                du = np.stack([-np.sin(s), np.cos(s)], -1)
                return c + r * u, r * du, -r * u

            move = _curve(f, p["lap_time"], dt)
            start = c + np.array([r, 0.0])
        elif name == "figure_eight":
            w, h = p["width"] / 2, p["height"]  # Gerono lemniscate: (w sin s, h sin s cos s)

            def f(s):
                pp = np.stack([w * np.sin(s), h * np.sin(s) * np.cos(s)], -1)
                dp = np.stack([w * np.cos(s), h * np.cos(2 * s)], -1)
                ddp = np.stack([-w * np.sin(s), -2 * h * np.sin(2 * s)], -1)
                return c + pp, dp, ddp

            move = _curve(f, p["lap_time"], dt)
            start = c.copy()
        else:
            half = p["side"] / 2
            corners = c + half * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]])
            move = _cat(
                *[_move(corners[i], corners[i + 1], p["edge_time"], dt, Phase.MOVEMENT)
                  for i in range(4)]
            )  # fmt: skip
            start = corners[0]
        parts = _cat(
            _pad(Phase.REACTION, p["reaction"], start, dt),
            move,
            _pad(Phase.HOLD, p["hold"], start, dt),
        )
        if name == "square":
            path = corners  # (the exact shape: 4 segments)
        else:  # the closed curve, in PATH_POINTS points evenly spaced along it
            path = _even_along(np.vstack([start[None], move[0], start[None]]), PATH_POINTS)
        while True:
            yield _trial(name, index, "path", dt, parts, parts[0].copy(), path, None, p)
            index += 1
    elif name == "tracking":
        a, b = ws.semi_axes
        amp = p["amplitude"]
        while True:
            ph = rng.uniform(0, 2 * np.pi, 4)
            n = int(round(p["duration"] / dt))
            t = np.arange(n) * dt
            w = 2 * np.pi * p["speed"] * np.array([0.11, 0.23, 0.13, 0.19])
            # sum of two sines per axis, each axis bounded by amp x semi-axis (amplitudes 0.6+0.4)
            pos = c + amp * np.stack(
                [a * (0.6 * np.sin(w[0] * t + ph[0]) + 0.4 * np.sin(w[1] * t + ph[1])),
                 b * (0.6 * np.sin(w[2] * t + ph[2]) + 0.4 * np.sin(w[3] * t + ph[3]))], -1
            )  # fmt: skip
            vel = np.gradient(pos, dt, axis=0)
            acc = np.gradient(vel, dt, axis=0)
            phase = np.full(n, int(Phase.MOVEMENT), np.int8)
            yield _trial(name, index, "track", dt, (pos, vel, acc, phase), pos, pos, None, p)
            index += 1
    elif name == "free":
        while True:
            parts = _pad(Phase.MOVEMENT, p["duration"], c, dt)
            screen = np.full((len(parts[0]), 2), np.nan)
            yield _trial(name, index, "free", dt, parts, screen, np.stack([c, c]), None, p)
            index += 1
    elif name == "game":
        prev = c.copy()
        a, b = ws.semi_axes
        while True:
            for _ in range(100):
                rr, th = math.sqrt(rng.uniform(0, GAME_AREA**2)), rng.uniform(0, 2 * np.pi)
                goal = c + rr * np.array([a * math.cos(th), b * math.sin(th)])
                if np.linalg.norm(goal - prev) > 0.05:
                    break
            parts = _cat(
                _pad(Phase.REACTION, p["reaction"], prev, dt),
                _move(prev, goal, p["move_time"], dt, Phase.MOVEMENT),
                _pad(Phase.HOLD, max(p["time_limit"] - p["move_time"], 0.0), goal, dt),
            )
            screen = np.repeat(goal[None], len(parts[0]), axis=0)
            yield _trial(name, index, "reach", dt, parts, screen, [prev, goal], goal, p)
            prev = goal
            index += 1
    else:  # pragma: no cover - exercise_params refuses unknown names first
        raise UserError(f"unknown exercise {name!r}")


def check_trial_in_workspace(trial: Trial, ws: Workspace) -> None:
    """Refuse (UnreachableError, a UserError) a trial whose reference leaves the workspace."""
    ws.check(trial.pos, what=f"{trial.exercise} reference point")  # (every row)
