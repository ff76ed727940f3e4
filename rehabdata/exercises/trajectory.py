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
    segment; NaN propagates like ``np.argmin``). ``path``: a list of points, an (m, 2) array,
    or a :class:`PolylineIndex` (a long path: exact, without a pass over every segment). An
    array longer than :data:`SCALAR_PATH_POINTS` goes through the NumPy version. It remembers
    the last call by the path object: a path must not be changed in place once used."""
    m = _LAST[0]  # one read: another thread may replace it meanwhile
    if m is not None and m[0] is path and m[1] == x and m[2] == y:
        return m[3]  # the channel and the score of one tick ask the same
    if isinstance(path, PolylineIndex):
        r = path.nearest(x, y)[0]
    elif len(path) > SCALAR_PATH_POINTS:
        d, near, tan = polyline_distance((x, y), path)
        r = float(d[0]), float(near[0, 0]), float(near[0, 1]), float(tan[0, 0]), float(tan[0, 1])
    else:
        r = _short(x, y, path.tolist() if isinstance(path, np.ndarray) else path)
    _LAST[0] = (path, x, y, r)
    return r


def _short(x: float, y: float, pts: list) -> tuple[float, float, float, float, float]:
    """:func:`nearest_on_polyline` on a short list of points: one pass, no set-up. (The same
    projection as :func:`_scan`, written out again on purpose: going through :func:`_segments`
    and :func:`_scan` took 1.6 us a call on a centre-out path where this takes 0.5, on the
    control tick.)"""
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
    return math.sqrt(best), bnx, bny, btx, bty


def _segments(pts: list) -> list[tuple[float, ...]]:
    """Per segment of the points ``pts``: ``(ax, ay, abx, aby, L2, tx, ty)`` (L2 = 1 for a
    segment of no length, as in :func:`polyline_distance`)."""
    out = []
    for (ax, ay), (bx, by) in zip(pts[:-1], pts[1:], strict=True):
        abx, aby = bx - ax, by - ay
        L2 = abx * abx + aby * aby
        if not L2 > 0:
            L2 = 1.0
        s = math.sqrt(L2)
        out.append((ax, ay, abx, aby, L2, abx / s, aby / s))
    return out


def _scan(x, y, segs, k0, k1, best, bk) -> tuple[float, float, float, float, float, int, float]:
    """The nearest of segments ``k0 .. k1 - 1`` if nearer than ``best`` (a squared distance;
    NaN: none yet), or as near and before segment ``bk``: ``(d2 or d, nx, ny, tx, ty, k, u)``
    with ``d`` (not squared) when ``bk`` < 0 on entry."""
    first = bk < 0
    bnx = bny = btx = bty = bu = math.nan
    for k in range(k0, k1):
        ax, ay, abx, aby, L2, tx, ty = segs[k]
        u = ((x - ax) * abx + (y - ay) * aby) / L2
        if u < 0.0:
            u = 0.0
        elif u > 1.0:
            u = 1.0
        nx, ny = ax + u * abx, ay + u * aby
        dx, dy = x - nx, y - ny
        d2 = dx * dx + dy * dy
        if (
            bk < 0
            or d2 < best
            or (d2 == best and k < bk)
            or (d2 != d2 and best == best)  # (NaN wins, as in np.argmin)
        ):
            best, bk, bnx, bny, btx, bty, bu = d2, k, nx, ny, tx, ty, u
    if first:
        return math.sqrt(best), bnx, bny, btx, bty, bk, bu
    return best, bnx, bny, btx, bty, bk, bu


class PolylineIndex:
    """A long polyline for :func:`nearest_on_polyline`, exact as :func:`polyline_distance`
    without a pass over every segment: the segments in runs of :attr:`RUN`, each in a bounding
    circle; a run whose circle is farther than the nearest segment found so far is skipped,
    and the search begins with the run of the last call's nearest (the hand moves little from
    one tick to the next). :meth:`nearest` also tells how far along the path the nearest point
    is (a fraction of its length). ``len()`` is the number of points."""

    RUN = 16
    SCANS = 3  # more runs than this to look into: one pass over every segment instead

    def __init__(self, path: Array) -> None:
        pts = np.asarray(path, float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"a polyline of (m >= 2, 2) points, not of shape {pts.shape}")
        self.points = pts
        self._n = len(pts)
        self._segs = _segments(pts.tolist())
        lengths = np.hypot(*np.diff(pts, axis=0).T)
        total = float(lengths.sum())
        self._total = total if total > 0 else 1.0
        self._cum = np.concatenate([[0.0], np.cumsum(lengths)])[:-1].tolist()
        self._len = lengths.tolist()
        runs = []
        for k0 in range(0, self._n - 1, self.RUN):
            k1 = min(k0 + self.RUN, self._n - 1)
            p = pts[k0 : k1 + 1]
            c = (p.min(axis=0) + p.max(axis=0)) / 2
            r = float(np.max(np.hypot(*(p - c).T)))
            # (a segment lies in the convex hull of its run's points, so in the circle; the
            # radius a little wider for rounding)
            runs.append((float(c[0]), float(c[1]), r * (1 + 1e-9) + 1e-12, k0, k1))
        self._runs = runs
        seg = np.array(self._segs)  # (the same floats, as arrays: the pass over them all)
        self._ax, self._ay, self._abx, self._aby, self._L2 = (seg[:, i].copy() for i in range(5))
        self._start = 0  # the run of the last nearest segment
        self._memo: tuple | None = None

    def __len__(self) -> int:
        return self._n

    def nearest(self, x: float, y: float) -> tuple[tuple[float, float, float, float, float], float]:
        """``((d, near_x, near_y, tan_x, tan_y), fraction)``: as :func:`polyline_distance`,
        and how far along the path the nearest point lies, 0 to 1."""
        m = self._memo
        if m is not None and m[0] == x and m[1] == y:
            return m[2]
        segs, runs = self._segs, self._runs
        if not (x - x == 0.0 and y - y == 0.0):  # NaN or infinite: every segment, in order
            d, nx, ny, tx, ty, k, u = _scan(x, y, segs, 0, len(segs), math.nan, -1)
            out = (d, nx, ny, tx, ty), math.nan
            self._memo = (x, y, out)
            return out
        j0 = self._start
        cx, cy, r, k0, k1 = runs[j0]
        best, nx, ny, tx, ty, bk, bu = _scan(x, y, segs, k0, k1, math.inf, 0)
        bj = j0
        sqrt = math.sqrt
        near = []  # the other runs that may hold a nearer segment
        for j, (cx, cy, r, _, _) in enumerate(runs):
            if j == j0:
                continue
            lb = sqrt((x - cx) * (x - cx) + (y - cy) * (y - cy)) - r
            if lb > 0.0 and lb * lb > best * (1.0 + 1e-9):
                continue  # every segment of the run is farther than the nearest so far
            near.append(j)
        if len(near) > self.SCANS:
            # (a point about as far from much of the path, as at a circle's centre: one pass
            # over every segment in NumPy, the same arithmetic, the first nearest as argmin's)
            ax, ay, abx, aby = self._ax, self._ay, self._abx, self._aby
            u = np.clip(((x - ax) * abx + (y - ay) * aby) / self._L2, 0.0, 1.0)
            dx, dy = x - (ax + u * abx), y - (ay + u * aby)
            k = int(np.argmin(dx * dx + dy * dy))
            best, nx, ny, tx, ty, bk, bu = _scan(x, y, segs, k, k + 1, math.inf, 0)
            bj = k // self.RUN
        else:
            for j in near:
                _, _, _, k0, k1 = runs[j]
                b2, nx2, ny2, tx2, ty2, k2, u2 = _scan(x, y, segs, k0, k1, best, bk)
                if k2 != bk and k2 >= 0 and (b2 < best or (b2 == best and k2 < bk)):
                    best, nx, ny, tx, ty, bk, bu, bj = b2, nx2, ny2, tx2, ty2, k2, u2, j
        self._start = bj
        frac = (self._cum[bk] + bu * self._len[bk]) / self._total
        out = (sqrt(best), nx, ny, tx, ty), frac
        self._memo = (x, y, out)
        return out


# nearest_on_polyline's memory of its last call (a trial's path is never changed in place)
_LAST: list = [None]
