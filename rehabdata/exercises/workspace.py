"""The user workspace of each robot and mount: an ellipse placed where dexterity is best.

Five-bar (shared/ROBOTS.md): a 600 mm x 280 mm ellipse (semi-axes 0.30, 0.14 m) whose centre is
placed on the symmetry axis to maximise its mean dexterity, keeping every point reachable inside
the joint limits and stops. Serial 2R: the largest disc (radius <= 0.15 m) inside the reachable
annulus whose points all keep dexterity above the singularity guard's threshold (1.25 x
``safety.min_dexterity``), centre again maximising mean dexterity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rehabdata.errors import UnreachableError

Array = np.ndarray


@dataclass(frozen=True)
class Workspace:
    """An axis-aligned ellipse (centre, semi-axes) in metres with its mean dexterity."""

    centre: tuple[float, float]
    semi_axes: tuple[float, float]
    mean_dexterity: float
    min_dexterity: float

    @property
    def c(self) -> Array:
        return np.asarray(self.centre)

    @property
    def inner_radius(self) -> float:
        """Radius of the largest circle about the centre inside the ellipse."""
        return min(self.semi_axes)

    @property
    def area(self) -> float:
        return math.pi * self.semi_axes[0] * self.semi_axes[1]

    def rho(self, p: Array, grow: float = 0.0) -> Array:
        """Normalised ellipse radius (1 on the boundary grown by ``grow`` metres)."""
        p = np.atleast_2d(np.asarray(p, float))
        a, b = self.semi_axes[0] + grow, self.semi_axes[1] + grow
        d = p - self.c
        return np.sqrt((d[:, 0] / a) ** 2 + (d[:, 1] / b) ** 2)

    def contains(self, p: Array, tol: float = 1e-9) -> Array:
        return self.rho(p) <= 1.0 + tol

    def outside(self, p: Array, grow: float = 0.0) -> tuple[Array, Array]:
        """Approximate penetration depth beyond the grown ellipse (>= 0) and outward normal."""
        p = np.atleast_2d(np.asarray(p, float))
        a, b = self.semi_axes[0] + grow, self.semi_axes[1] + grow
        d = p - self.c
        rho = np.sqrt((d[:, 0] / a) ** 2 + (d[:, 1] / b) ** 2)
        g = np.stack([d[:, 0] / a**2, d[:, 1] / b**2], -1)
        gn = np.linalg.norm(g, axis=-1)
        gn = np.where(gn > 0, gn, 1.0)
        # first-order distance (rho - 1) / |grad rho| with grad rho = g / rho
        depth = np.maximum(rho - 1.0, 0.0) * rho / gn
        return depth, g / gn[:, None]

    def check(self, p: Array, what: str = "target") -> None:
        """Raise :class:`UnreachableError` if any point lies outside the user workspace."""
        p = np.atleast_2d(np.asarray(p, float))
        bad = ~self.contains(p, tol=1e-6)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise UnreachableError(
                f"{what} {np.round(p[i], 4).tolist()} m is outside the user workspace (ellipse "
                f"centre {list(self.centre)} m, semi-axes {list(self.semi_axes)} m)"
            )


def _samples(c: Array, a: float, b: float) -> Array:
    t = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    bd = np.stack([a * np.cos(t), b * np.sin(t)], -1)
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9)), -1).reshape(-1, 2)
    g = g[np.sum(g**2, -1) <= 1.0] * [a, b]
    return c[:, None, :] + np.vstack([bd, g])[None]


def _best(robot, centres: Array, a: float, b: float, dmin: float) -> Workspace | None:
    pts = _samples(centres, a, b)
    n, m, _ = pts.shape
    flat = pts.reshape(-1, 2)
    ok = robot.reachable(flat).reshape(n, m).all(axis=1)
    if not ok.any():
        return None
    cand = flat.reshape(n, m, 2)[ok].reshape(-1, 2)
    q = robot.inverse_kinematics(cand, check=False)
    d = robot.dexterity(q).reshape(-1, m)
    good = d.min(axis=1) >= dmin
    if not good.any():
        return None
    mean = np.where(good, d.mean(axis=1), -1.0)
    k = int(np.argmax(mean))
    c = centres[ok][k]
    return Workspace(
        (round(float(c[0]), 4), round(float(c[1]), 4)), (a, b), float(mean[k]), float(d[k].min())
    )


_CACHE: dict[tuple, Workspace] = {}


def _placed(robot, min_dex: float) -> Workspace:
    if robot.name == "fivebar":
        r_max = robot.l1 + robot.l2
        ys = np.linspace(0.0, r_max, 121)
        ws = _best(robot, np.stack([np.zeros_like(ys), ys], -1), 0.30 * r_max / 0.6, 0.14, 0.0)
        if ws is None:
            ws = _best(robot, np.stack([np.zeros_like(ys), ys], -1), 0.15, 0.10, 0.0)
    else:
        reach = robot.l1 + robot.l2
        xs, ys = np.meshgrid(np.linspace(-reach, reach, 41), np.linspace(0.0, reach, 21))
        centres = np.stack([xs.ravel(), ys.ravel()], -1)
        ws = None
        for r in np.arange(0.15, 0.02, -0.01):
            ws = _best(robot, centres, float(round(r, 3)), float(round(r, 3)), 1.25 * min_dex)
            if ws is not None:
                break
    if ws is None:
        raise UnreachableError(f"no user workspace fits the {robot.name} geometry")
    return ws


def user_workspace(robot, min_dexterity: float = 0.2) -> Workspace:
    """The user workspace ellipse of ``robot`` (a FiveBar or Serial2R), cached per geometry."""
    key = (
        robot.name,
        robot.l1,
        robot.l2,
        getattr(robot, "elbow", ""),
        str(getattr(robot, "joint_min", "")),
        str(getattr(robot, "joint_max", "")),
        str(getattr(robot, "stop_min", "")),
        str(getattr(robot, "stop_max", "")),
    )
    key = (*key, float(min_dexterity))
    if key not in _CACHE:
        _CACHE[key] = _placed(robot, float(min_dexterity))
    return _CACHE[key]
