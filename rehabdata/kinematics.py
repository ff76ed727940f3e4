"""Kinematics of the two planar rehabilitation robots (shared/ROBOTS.md).

Both models share one interface (:class:`RobotModel`) and are vectorised: joint angles ``q`` and
handle positions ``p`` are arrays of shape (N, 2) (a single (2,) vector also works and gives a
(2,) answer). Units are SI: metres, radians, newtons, newton-metres.

Out-of-reach points and points beyond the joint limits are never returned as silent NaN:
``inverse_kinematics(p)`` raises :class:`~rehabdata.errors.UnreachableError` naming the first bad
point, and ``inverse_kinematics(p, check=False)`` returns NaN rows together with the documented
mask ``reachable(p)`` so callers can tell them apart.

Jacobian convention: ``jacobian(q)`` is the (N, 2, 2) matrix ``Jx`` with ``p_dot = Jx @ q_dot``;
the torque for a handle force F is ``tau = Jx^T F`` (virtual work), so ``F . p_dot == tau . q_dot``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Protocol

import numpy as np

from rehabdata.errors import UnreachableError

Array = np.ndarray


class Singularity(IntEnum):
    """Classification of a configuration (codes stored in frames as integers)."""

    NONE = 0
    TYPE_I = 1  # serial: a leg stretched or folded, det K = 0 (workspace boundary)
    TYPE_II = 2  # parallel: distal links aligned, det J = 0
    BOTH = 3


def _as2(a: Array | list | tuple) -> tuple[Array, bool]:
    arr = np.asarray(a, dtype=float)
    single = arr.ndim == 1
    arr = np.atleast_2d(arr)
    if arr.shape[-1] != 2 or arr.ndim != 2:
        raise ValueError(f"expected shape (N, 2) or (2,), got {np.shape(a)}")
    return arr, single


def _out(arr: Array, single: bool) -> Array:
    return arr[0] if single else arr


def _cond_inv(m: Array) -> Array:
    """sigma_min / sigma_max of each 2x2 matrix in ``m`` (N, 2, 2), 0 where degenerate."""
    s = np.linalg.svd(m, compute_uv=False)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(s[:, 0] > 0, s[:, 1] / s[:, 0], 0.0)
    return np.nan_to_num(d, nan=0.0)


class RobotModel(Protocol):
    """What every robot model offers (vectorised over (N, 2))."""

    name: str
    l1: float
    l2: float

    def forward_kinematics(self, q: Array) -> Array: ...
    def inverse_kinematics(self, p: Array, *, check: bool = True) -> Array: ...
    def reachable(self, p: Array) -> Array: ...
    def jacobian(self, q: Array) -> Array: ...
    def joint_torques(self, q: Array, force: Array) -> Array: ...
    def handle_force(self, q: Array, tau: Array) -> Array: ...
    def dexterity(self, q: Array) -> Array: ...
    def singularity(self, q: Array, tol: float = 1e-3) -> Array: ...
    def within_limits(self, q: Array) -> Array: ...
    def link_points(self, q: Array) -> Array: ...


@dataclass
class FiveBar:
    """Symmetric planar five-bar with both motors on one coaxial base pivot O at the origin.

    Proximal links ``l1`` driven by theta1, theta2 (from +x); distal links ``l2`` meet at the
    handle P. Working configuration: theta1 > theta2 (elbow 1 counter-clockwise of OP).

    Branch returned by :meth:`forward_kinematics`: the handle on the far side of the elbow chord
    from O (the two circles of radius l2 about the elbows meet twice; we return the intersection
    farther along the bisector of theta1 and theta2). This is the branch the IK of ROBOTS.md
    produces wherever ``r**2 > l1**2 - l2**2``, that is everywhere when l1 <= l2; for l1 > l2 the
    type II singularity at ``r**2 = l1**2 - l2**2`` separates the other branch.
    """

    l1: float = 0.3
    l2: float = 0.3
    joint_min: float = math.radians(-45.0)
    joint_max: float = math.radians(225.0)
    stop_min: float = math.radians(30.0)
    stop_max: float = math.radians(150.0)
    name: str = "fivebar"

    # --- kinematics -------------------------------------------------------------------------
    def elbows(self, q: Array) -> tuple[Array, Array]:
        q, _ = _as2(q)
        e1 = self.l1 * np.stack([np.cos(q[:, 0]), np.sin(q[:, 0])], axis=-1)
        e2 = self.l1 * np.stack([np.cos(q[:, 1]), np.sin(q[:, 1])], axis=-1)
        return e1, e2

    # --- one configuration in plain floats (the control loop's per-tick calls) ------------------
    def _fk1(self, t1: float, t2: float) -> tuple[float, float, float, float, float, float]:
        """(px, py, e1x, e1y, e2x, e2y) of one configuration: the same maths as
        :meth:`forward_kinematics` without NumPy's per-call overhead."""
        l1, l2 = self.l1, self.l2
        e1x, e1y = l1 * math.cos(t1), l1 * math.sin(t1)
        e2x, e2y = l1 * math.cos(t2), l1 * math.sin(t2)
        cx, cy = e1x - e2x, e1y - e2y
        d = math.sqrt(cx * cx + cy * cy)
        h2 = l2**2 - (d / 2) ** 2
        if h2 < 0 and h2 > -1e-12 * l2**2:
            h2 = 0.0
        if h2 < 0 or d == 0 or not math.isfinite(d):
            return (math.nan, math.nan, e1x, e1y, e2x, e2y)
        h = math.sqrt(h2)
        return ((e1x + e2x) / 2 + h * (cy / d), (e1y + e2y) / 2 + h * (-cx / d), e1x, e1y, e2x, e2y)

    def _single(self, q: Array) -> tuple[float, float, bool] | None:
        """(theta1, theta2, batch) when ``q`` is one configuration, of shape (2,) or a batch of
        one (1, 2) (``batch`` True: the result gets the batch axis back), else None."""
        if isinstance(q, np.ndarray):
            if q.shape == (2,):
                return float(q[0]), float(q[1]), False
            if q.shape == (1, 2):
                return float(q[0, 0]), float(q[0, 1]), True
            return None
        if isinstance(q, (list, tuple)) and len(q) == 2 and not hasattr(q[0], "__len__"):
            return float(q[0]), float(q[1]), False
        return None

    def forward_kinematics(self, q: Array) -> Array:
        """Handle position P (N, 2) from joint angles (N, 2); NaN where the legs cannot close.

        Follows ROBOTS.md: D = |E1 - E2|, beta = acos(D / 2 l2); the handle lies at
        height l2 sin(beta) above the midpoint of the elbow chord, on the side away from O.
        """
        one = self._single(q)
        if one is not None:
            px, py, *_ = self._fk1(one[0], one[1])
            return np.array([[px, py]]) if one[2] else np.array([px, py])
        q, single = _as2(q)
        e1, e2 = self.elbows(q)
        chord = e1 - e2
        d = np.linalg.norm(chord, axis=-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            h2 = self.l2**2 - (d / 2) ** 2
            # distal links aligned (d = 2 l2, type II): round-off must not turn h = 0 into NaN
            h2 = np.where((h2 < 0) & (h2 > -1e-12 * self.l2**2), 0.0, h2)
            h = np.sqrt(h2)
            # unit normal to the chord; for theta1 > theta2 rotating E2->E1 by -90 deg points away
            # from O (towards the bisector direction)
            n = np.stack([chord[:, 1], -chord[:, 0]], axis=-1) / d[:, None]
        p = (e1 + e2) / 2 + h[:, None] * n
        return _out(p, single)

    def reachable(self, p: Array) -> Array:
        """Mask (N,) of handle positions with a working-branch IK solution inside the joint
        limits and the proximal-distal angle stops."""
        p, single = _as2(p)
        q = self._ik_raw(p)
        ok = np.all(np.isfinite(q), axis=-1) & self.within_limits(q)
        return _out(ok, single)

    def _ik_raw(self, p: Array) -> Array:
        x, y = p[:, 0], p[:, 1]
        r = np.hypot(x, y)
        phi = np.arctan2(y, x)
        with np.errstate(invalid="ignore", divide="ignore"):
            c = (self.l1**2 + r**2 - self.l2**2) / (2 * self.l1 * r)
        # working branch only: for l1 > l2 the type II circle r^2 = l1^2 - l2^2 bounds it inside
        # (nearer O the same formula gives the other assembly mode, which FK does not return)
        inner = r**2 < self.l1**2 - self.l2**2 - 1e-12 * self.l1**2
        psi = np.where((np.abs(c) <= 1.0) & ~inner, np.arccos(np.clip(c, -1, 1)), np.nan)
        # joint angles continuous on [-pi/2, 3pi/2): only the +y half plane is used
        phi = np.where(phi < -np.pi / 2, phi + 2 * np.pi, phi)
        return np.stack([phi + psi, phi - psi], axis=-1)

    def inverse_kinematics(self, p: Array, *, check: bool = True) -> Array:
        """Joint angles (N, 2) of the working configuration theta1 > theta2 (ROBOTS.md):
        theta1 = phi + psi, theta2 = phi - psi, phi = atan2(y, x),
        psi = acos((l1^2 + r^2 - l2^2) / (2 l1 r)).
        Only the working branch (the one :meth:`forward_kinematics` returns) is reachable: for
        l1 > l2 points with r^2 < l1^2 - l2^2 (inside the type II circle) are out of reach.

        With ``check`` (default) raises :class:`UnreachableError` when any point is out of reach
        or beyond the joint limits or stops; with ``check=False`` such rows are NaN (see
        :meth:`reachable`).
        """
        p, single = _as2(p)
        q = self._ik_raw(p)
        ok = np.all(np.isfinite(q), axis=-1) & self.within_limits(q)
        if check and not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise UnreachableError(
                f"handle position {p[i].tolist()} m (point {i}) is outside the five-bar's "
                f"workspace (reach, joint limits or angle stops)"
            )
        q = np.where(ok[:, None], q, np.nan)
        return _out(q, single)

    def jk(self, q: Array) -> tuple[Array, Array]:
        """The closed-loop Jacobians J (N, 2, 2) and K (N, 2, 2) with J P_dot = K theta_dot."""
        q, _ = _as2(q)
        p = np.atleast_2d(self.forward_kinematics(q))
        x, y = p[:, 0], p[:, 1]
        c1, s1, c2, s2 = np.cos(q[:, 0]), np.sin(q[:, 0]), np.cos(q[:, 1]), np.sin(q[:, 1])
        l1 = self.l1
        J = np.empty((len(q), 2, 2))
        J[:, 0, 0] = x - l1 * c1
        J[:, 0, 1] = y - l1 * s1
        J[:, 1, 0] = x - l1 * c2
        J[:, 1, 1] = y - l1 * s2
        K = np.zeros((len(q), 2, 2))
        K[:, 0, 0] = l1 * (y - l1 * s1) * c1 - l1 * (x - l1 * c1) * s1
        K[:, 1, 1] = l1 * (y - l1 * s2) * c2 - l1 * (x - l1 * c2) * s2
        return J, K

    def jacobian(self, q: Array) -> Array:
        """J' = J^-1 K (N, 2, 2): P_dot = J' theta_dot. NaN where det J = 0 (type II)."""
        one = self._single(q)
        if one is not None:
            t1, t2, batch = one
            x, y, e1x, e1y, e2x, e2y = self._fk1(t1, t2)
            l1 = self.l1
            a, b, c, d = x - e1x, y - e1y, x - e2x, y - e2y  # rows of J
            k1 = l1 * b * math.cos(t1) - l1 * a * math.sin(t1)
            k2 = l1 * d * math.cos(t2) - l1 * c * math.sin(t2)
            det = a * d - b * c
            if det == 0 or not math.isfinite(det):
                jx = np.full((2, 2), math.nan)
            else:  # J^-1 K with J^-1 = [[d, -b], [-c, a]] / det and K = diag(k1, k2)
                jx = np.array([[d / det * k1, -b / det * k2], [-c / det * k1, a / det * k2]])
            return jx[None] if batch else jx
        q, single = _as2(q)
        J, K = self.jk(q)
        det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            inv = np.empty_like(J)
            inv[:, 0, 0] = J[:, 1, 1] / det
            inv[:, 0, 1] = -J[:, 0, 1] / det
            inv[:, 1, 0] = -J[:, 1, 0] / det
            inv[:, 1, 1] = J[:, 0, 0] / det
            jx = inv @ K
        return _out(jx, single)

    def joint_torques(self, q: Array, force: Array) -> Array:
        """tau = (J^-1 K)^T F for a handle force F (N, 2) in newtons."""
        q, single = _as2(q)
        f, _ = _as2(force)
        jx = np.atleast_3d(self.jacobian(q)).reshape(-1, 2, 2)
        return _out(np.einsum("nji,nj->ni", jx, f), single)

    def handle_force(self, q: Array, tau: Array) -> Array:
        """The handle force whose joint torques are ``tau`` (inverse of joint_torques)."""
        q, single = _as2(q)
        t, _ = _as2(tau)
        jx = np.atleast_3d(self.jacobian(q)).reshape(-1, 2, 2)
        return _out(np.linalg.solve(np.transpose(jx, (0, 2, 1)), t[..., None])[..., 0], single)

    def dexterity(self, q: Array) -> Array:
        """1 / cond(J^-1 K) = sigma_min / sigma_max in [0, 1] (0 at either singularity)."""
        q, single = _as2(q)
        J, K = self.jk(q)
        # cond(J^-1 K) = cond(K^-1 J); use the pseudo-safe form via SVD of J^-1 K
        jx = np.atleast_3d(self.jacobian(q)).reshape(-1, 2, 2)
        bad = ~np.all(np.isfinite(jx), axis=(1, 2))
        jx = np.where(bad[:, None, None], 0.0, jx)
        d = _cond_inv(jx)
        return _out(np.where(bad, 0.0, d), single)

    def distal_angles(self, q: Array) -> Array:
        """Interior angle at each elbow between proximal and distal link (N, 2), radians.

        Interior and exterior angles map [30, 150] deg onto itself, so the stops read the same.
        """
        one = self._single(q)
        if one is not None:
            px, py, *elb = self._fk1(one[0], one[1])
            out = []
            for ex, ey in ((elb[0], elb[1]), (elb[2], elb[3])):
                bx, by = px - ex, py - ey  # elbow -> P; elbow -> O is (-ex, -ey)
                den = math.hypot(ex, ey) * math.hypot(bx, by)
                cos = (-ex * bx - ey * by) / den if den > 0 else math.nan
                out.append(math.acos(min(1.0, max(-1.0, cos))) if math.isfinite(cos) else math.nan)
            return np.array([out]) if one[2] else np.array(out)
        q, single = _as2(q)
        p = np.atleast_2d(self.forward_kinematics(q))
        e1, e2 = self.elbows(q)
        out = []
        for e in (e1, e2):
            a = -e  # elbow -> O
            b = p - e  # elbow -> P
            cos = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
            out.append(np.arccos(np.clip(cos, -1, 1)))
        return _out(np.stack(out, axis=-1), single)

    def within_limits(self, q: Array) -> Array:
        """Mask: joints inside [joint_min, joint_max], theta1 > theta2, and both
        proximal-distal angles inside the stops."""
        q, single = _as2(q)
        finite = np.all(np.isfinite(q), axis=-1)
        qq = np.where(finite[:, None], q, 0.0)
        ok = finite & np.all((qq >= self.joint_min - 1e-12) & (qq <= self.joint_max + 1e-12), -1)
        ok &= qq[:, 0] > qq[:, 1]
        with np.errstate(invalid="ignore"):
            ang = np.atleast_2d(self.distal_angles(qq))
        ok &= np.all((ang >= self.stop_min - 1e-12) & (ang <= self.stop_max + 1e-12), -1)
        ok &= np.all(np.isfinite(ang), -1)
        return _out(ok, single)

    def singularity(self, q: Array, tol: float = 1e-3) -> Array:
        """Classify each configuration: type I where |det K| / l^4 < tol (a leg stretched or
        folded), type II where |det J| / l^2 < tol (distal links aligned); both gives BOTH.

        With the coaxial base a stretched or folded leg forces the other leg into the same pose,
        so near the reach boundaries det J vanishes too and the answer is BOTH. Configurations
        whose handle is undefined (theta1 == theta2: coincident elbows, the handle free to turn
        about them; or legs too far apart to close) are classified BOTH, the safe side.
        """
        q, single = _as2(q)
        J, K = self.jk(q)
        scale = max(self.l1, self.l2)
        with np.errstate(invalid="ignore"):
            det_j = np.abs(J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]) / scale**2
            det_k = np.abs(K[:, 0, 0] * K[:, 1, 1]) / scale**4
        undefined = ~(np.isfinite(det_j) & np.isfinite(det_k))
        kind = np.where(undefined | (det_k < tol), int(Singularity.TYPE_I), 0) + np.where(
            undefined | (det_j < tol), int(Singularity.TYPE_II), 0
        )
        return _out(kind.astype(np.int8), single)

    def link_points(self, q: Array) -> Array:
        """Polyline of the linkage for drawing (N, 5, 2): E1, O, E2, P, E1 -- each leg ends at P."""
        q, single = _as2(q)
        e1, e2 = self.elbows(q)
        p = np.atleast_2d(self.forward_kinematics(q))
        o = np.zeros_like(p)
        pts = np.stack([p, e1, o, e2, p], axis=1)
        return pts[0] if single else pts

    @property
    def reach(self) -> tuple[float, float]:
        """Radial range (r_min, r_max) allowed by the angle stops (law of cosines)."""

        def r(g: float) -> float:
            return math.sqrt(self.l1**2 + self.l2**2 - 2 * self.l1 * self.l2 * math.cos(g))

        return r(self.stop_min), r(self.stop_max)


@dataclass
class Serial2R:
    """Two-link serial arm, base joint at the origin (ROBOTS.md section 2).

    ``mount='tabletop'``: the horizontal plane, no gravity on the joints.
    ``mount='vertical'``: the vertical plane, gravity along -y.
    ``elbow='up'`` selects theta2 > 0 in :meth:`inverse_kinematics`, ``'down'`` theta2 < 0.
    """

    l1: float = 0.2
    l2: float = 0.2
    mount: str = "tabletop"
    elbow: str = "up"
    joint_min: tuple[float, float] = (0.0, -math.pi)
    joint_max: tuple[float, float] = (math.pi, math.pi)
    name: str = "serial2r"

    def __post_init__(self) -> None:
        if self.mount not in ("tabletop", "vertical"):
            raise ValueError(f"mount must be 'tabletop' or 'vertical', not {self.mount!r}")
        if self.elbow not in ("up", "down"):
            raise ValueError(f"elbow must be 'up' or 'down', not {self.elbow!r}")

    @property
    def gravity(self) -> Array:
        """Gravity vector in the robot plane (m/s^2)."""
        return np.array([0.0, -9.80665]) if self.mount == "vertical" else np.zeros(2)

    def forward_kinematics(self, q: Array) -> Array:
        q, single = _as2(q)
        t1, t12 = q[:, 0], q[:, 0] + q[:, 1]
        p = np.stack(
            [
                self.l1 * np.cos(t1) + self.l2 * np.cos(t12),
                self.l1 * np.sin(t1) + self.l2 * np.sin(t12),
            ],
            axis=-1,
        )
        return _out(p, single)

    def _ik_raw(self, p: Array, elbow: str) -> Array:
        x, y = p[:, 0], p[:, 1]
        c2 = (x**2 + y**2 - self.l1**2 - self.l2**2) / (2 * self.l1 * self.l2)
        ok = np.abs(c2) <= 1.0 + 1e-12
        s2 = np.sqrt(np.clip(1 - c2**2, 0, None)) * (1.0 if elbow == "up" else -1.0)
        t2 = np.arctan2(s2, np.clip(c2, -1, 1))
        t1 = np.arctan2(y, x) - np.arctan2(self.l2 * s2, self.l1 + self.l2 * np.clip(c2, -1, 1))
        t1 = (t1 + np.pi) % (2 * np.pi) - np.pi
        # keep theta1 in the table-top range [-pi/2, 3pi/2)
        t1 = np.where(t1 < -np.pi / 2, t1 + 2 * np.pi, t1)
        q = np.stack([t1, t2], axis=-1)
        return np.where(ok[:, None], q, np.nan)

    def inverse_kinematics(
        self, p: Array, *, check: bool = True, elbow: str | None = None
    ) -> Array:
        """Joint angles for the chosen elbow branch (``'up'``: theta2 >= 0, ``'down'``: <= 0).

        theta2 = atan2(+-sqrt(1 - c2^2), c2), c2 = (x^2 + y^2 - l1^2 - l2^2) / (2 l1 l2);
        theta1 = atan2(y, x) - atan2(l2 sin theta2, l1 + l2 cos theta2).
        Raises :class:`UnreachableError` (or NaN rows with ``check=False``) outside the annulus
        |l1 - l2| <= r <= l1 + l2 or beyond the joint limits.
        """
        p, single = _as2(p)
        q = self._ik_raw(p, elbow or self.elbow)
        ok = np.all(np.isfinite(q), axis=-1) & self.within_limits(q)
        if check and not ok.all():
            i = int(np.flatnonzero(~ok)[0])
            raise UnreachableError(
                f"handle position {p[i].tolist()} m (point {i}) is outside the serial arm's "
                f"workspace (reach {abs(self.l1 - self.l2):.3f}..{self.l1 + self.l2:.3f} m, "
                f"or joint limits)"
            )
        return _out(np.where(ok[:, None], q, np.nan), single)

    def reachable(self, p: Array) -> Array:
        p, single = _as2(p)
        q = self._ik_raw(p, self.elbow)
        return _out(np.all(np.isfinite(q), -1) & self.within_limits(q), single)

    def jacobian(self, q: Array) -> Array:
        q, single = _as2(q)
        t1, t12 = q[:, 0], q[:, 0] + q[:, 1]
        J = np.empty((len(q), 2, 2))
        J[:, 0, 0] = -self.l1 * np.sin(t1) - self.l2 * np.sin(t12)
        J[:, 0, 1] = -self.l2 * np.sin(t12)
        J[:, 1, 0] = self.l1 * np.cos(t1) + self.l2 * np.cos(t12)
        J[:, 1, 1] = self.l2 * np.cos(t12)
        return _out(J, single)

    def det_jacobian(self, q: Array) -> Array:
        """det J = l1 l2 sin(theta2)."""
        q, single = _as2(q)
        return _out(self.l1 * self.l2 * np.sin(q[:, 1]), single)

    def joint_torques(self, q: Array, force: Array) -> Array:
        """tau = J^T F."""
        q, single = _as2(q)
        f, _ = _as2(force)
        J = np.atleast_3d(self.jacobian(q)).reshape(-1, 2, 2)
        return _out(np.einsum("nji,nj->ni", J, f), single)

    def handle_force(self, q: Array, tau: Array) -> Array:
        q, single = _as2(q)
        t, _ = _as2(tau)
        J = np.atleast_3d(self.jacobian(q)).reshape(-1, 2, 2)
        return _out(np.linalg.solve(np.transpose(J, (0, 2, 1)), t[..., None])[..., 0], single)

    def dexterity(self, q: Array) -> Array:
        q, single = _as2(q)
        J = np.atleast_3d(self.jacobian(q)).reshape(-1, 2, 2)
        return _out(_cond_inv(J), single)

    def singularity(self, q: Array, tol: float = 1e-3) -> Array:
        """TYPE_I (serial) where |sin theta2| < tol: arm stretched (0) or folded (pi)."""
        q, single = _as2(q)
        kind = np.where(np.abs(np.sin(q[:, 1])) < tol, int(Singularity.TYPE_I), 0)
        return _out(kind.astype(np.int8), single)

    def within_limits(self, q: Array) -> Array:
        q, single = _as2(q)
        lo, hi = np.asarray(self.joint_min), np.asarray(self.joint_max)
        finite = np.all(np.isfinite(q), -1)
        qq = np.where(finite[:, None], q, 0.0)
        ok = finite & np.all((qq >= lo - 1e-12) & (qq <= hi + 1e-12), -1)
        return _out(ok, single)

    def link_points(self, q: Array) -> Array:
        """Polyline (N, 3, 2): base, elbow, handle."""
        q, single = _as2(q)
        e = self.l1 * np.stack([np.cos(q[:, 0]), np.sin(q[:, 0])], -1)
        p = np.atleast_2d(self.forward_kinematics(q))
        pts = np.stack([np.zeros_like(p), e, p], axis=1)
        return pts[0] if single else pts

    @property
    def reach(self) -> tuple[float, float]:
        return abs(self.l1 - self.l2), self.l1 + self.l2


def robot_from_config(robot_cfg) -> FiveBar | Serial2R:
    """The kinematic model for a :class:`rehabdata.config.RobotConfig`."""
    if robot_cfg.model == "fivebar":
        return FiveBar(
            l1=robot_cfg.l1,
            l2=robot_cfg.l2,
            joint_min=math.radians(robot_cfg.joint_min_deg),
            joint_max=math.radians(robot_cfg.joint_max_deg),
            stop_min=math.radians(robot_cfg.stop_min_deg),
            stop_max=math.radians(robot_cfg.stop_max_deg),
        )
    lo = math.radians(robot_cfg.joint_min_deg)
    hi = math.radians(robot_cfg.joint_max_deg)
    return Serial2R(
        l1=robot_cfg.l1,
        l2=robot_cfg.l2,
        mount=robot_cfg.mount,
        elbow=robot_cfg.elbow,
        joint_min=(lo, -math.pi),
        joint_max=(hi, math.pi),
    )
