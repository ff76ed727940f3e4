"""Reference trajectories: minimum-jerk profiles and their time scaling of closed curves.

Minimum jerk (Flash & Hogan, J Neurosci 1985, 5:1688): between rest points x0 and x1 over T,
    x(t) = x0 + (x1 - x0) s(tau),  s = 10 tau^3 - 15 tau^4 + 6 tau^5,  tau = t / T,
    s' = (30 tau^2 - 60 tau^3 + 30 tau^4) / T,  s'' = (60 tau - 180 tau^2 + 120 tau^3) / T^2.
Peak speed 1.875 |x1 - x0| / T at tau = 1/2; peak jerk 60 |x1 - x0| / T^3 at tau = 0 and 1.
"""

from __future__ import annotations

import math

import numpy as np

Array = np.ndarray

#: paths up to this many points take the plain-float path of :func:`nearest_on_polyline`
SCALAR_PATH_POINTS = 16


def minimum_jerk_scalar(tau: Array) -> tuple[Array, Array, Array]:
    """s, ds/dtau, d2s/dtau2 of the minimum-jerk profile at tau (clipped to [0, 1])."""
    t = np.clip(np.asarray(tau, dtype=float), 0.0, 1.0)
    s = t**3 * (10 - 15 * t + 6 * t**2)
    ds = 30 * t**2 * (1 - t) ** 2
    dds = 60 * t - 180 * t**2 + 120 * t**3
    inside = (np.asarray(tau) >= 0) & (np.asarray(tau) <= 1)
    return s, np.where(inside, ds, 0.0), np.where(inside, dds, 0.0)


def minimum_jerk(x0: Array, x1: Array, duration: float, t: Array) -> tuple[Array, Array, Array]:
    """Position, velocity and acceleration (len(t), 2) of a minimum-jerk move x0 -> x1."""
    x0, x1 = np.asarray(x0, float), np.asarray(x1, float)
    s, ds, dds = minimum_jerk_scalar(np.asarray(t, float) / duration)
    d = x1 - x0
    return (
        x0 + s[:, None] * d,
        (ds / duration)[:, None] * d,
        (dds / duration**2)[:, None] * d,
    )


def numerical_derivatives(pos: Array, dt: float) -> tuple[Array, Array]:
    """Velocity and acceleration of sampled positions by central differences."""
    vel = np.gradient(pos, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)
    return vel, acc


def polyline_distance(points: Array, path: Array) -> tuple[Array, Array, Array]:
    """Distance from each point (N, 2) to the polyline ``path`` (M, 2), the nearest path point
    and the unit tangent of the nearest segment (both (N, 2))."""
    p = np.atleast_2d(np.asarray(points, float))
    a, b = path[:-1], path[1:]
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    L2 = np.where(L2 > 0, L2, 1.0)
    ap = p[:, None, :] - a[None]
    u = np.clip(np.einsum("nmj,mj->nm", ap, ab) / L2, 0.0, 1.0)
    near = a[None] + u[..., None] * ab[None]
    d2 = np.sum((p[:, None, :] - near) ** 2, axis=-1)
    k = np.argmin(d2, axis=1)
    idx = np.arange(len(p))
    tan = ab[k] / np.sqrt(L2[k])[:, None]
    return np.sqrt(d2[idx, k]), near[idx, k], tan


def nearest_on_polyline(x: float, y: float, path) -> tuple[float, float, float, float, float]:
    """:func:`polyline_distance` for one point in plain floats (the control tick's form):
    ``(d, near_x, near_y, tan_x, tan_y)``. Same arithmetic and tie-breaking (first nearest
    segment; NaN propagates like ``np.argmin``); paths longer than :data:`SCALAR_PATH_POINTS`
    go through the NumPy version. A short path may be a list of points (``Trial.rows.path``),
    which saves the conversion. It remembers the last call by the path object: a path must not
    be changed in place once used (make a new one)."""
    m = _LAST[0]  # one read: another thread may replace it meanwhile
    if m is not None and m[0] is path and m[1] == x and m[2] == y:
        return m[3]  # the channel and the score of one tick ask the same
    n = len(path)
    if n > SCALAR_PATH_POINTS:
        d, near, tan = polyline_distance((x, y), path)
        r = float(d[0]), float(near[0, 0]), float(near[0, 1]), float(tan[0, 0]), float(tan[0, 1])
        _LAST[0] = (path, x, y, r)
        return r
    pts = path.tolist() if isinstance(path, np.ndarray) else path
    ax, ay = pts[0]
    best = bnx = bny = btx = bty = math.nan
    first = True
    for bx, by in pts[1:]:
        abx, aby = bx - ax, by - ay
        L2 = abx * abx + aby * aby
        if not L2 > 0:
            L2 = 1.0
        u = ((x - ax) * abx + (y - ay) * aby) / L2
        if u < 0.0:
            u = 0.0
        elif u > 1.0:
            u = 1.0
        nx, ny = ax + u * abx, ay + u * aby
        dx, dy = x - nx, y - ny
        d2 = dx * dx + dy * dy
        if first or d2 < best or (d2 != d2 and best == best):
            first = False
            best, bnx, bny = d2, nx, ny
            s = math.sqrt(L2)
            btx, bty = abx / s, aby / s
        ax, ay = bx, by
    r = math.sqrt(best), bnx, bny, btx, bty
    _LAST[0] = (path, x, y, r)
    return r


# nearest_on_polyline's memory of its last call (a trial's path is never changed in place)
_LAST: list = [None]
