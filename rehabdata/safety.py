"""The safety limiter: always the last step before torques leave (issue 5, docs/control.md).

:meth:`SafetyLimiter.apply` takes the controller's joint torques and the state estimate and
returns the torques to send with the :class:`~rehabdata.schema.Safety` bits of every
intervention. It works on one state ((2,) arrays) or a batch ((N, 2) arrays, for tests). In
order:

1. non-finite input -> zero torque (ZERO_TORQUE); e-stop -> zero torque (ESTOP);
2. handle-force limit (FORCE_LIMIT), speed limit (SPEED_LIMIT: no force along the motion,
   braking damping above the limit), singularity guard (SINGULARITY_GUARD: below
   ``min_dexterity`` the controller's force is scaled down by dexterity/min_dexterity and the
   hand is damped, harder when moving fast), workspace wall (WORKSPACE_WALL: a spring-damper
   beyond the user ellipse grown by ``workspace_margin``; the controller may not push outward);
3. torque limit on the controller's torques, scaling the vector to keep its direction
   (TORQUE_LIMIT);
4. joint-space soft walls ``joint_margin_deg`` inside the joint limits (JOINT_WALL) and, for the
   five-bar, inside the 30-150 deg proximal-distal stops (STOP_WALL): the controller's torque
   into the wall is removed and a spring-damper wall pushes back; the walls come after the
   scaling so they keep full authority, and the sum is clipped per joint to the limit. Before
   each wall a braking curve v_max(d) = sqrt(2 a d) limits the speed towards the hard limit to
   what the torque limit can stop against the patient envelope (see :meth:`_brake`), so the
   joint limits and stops hold, not just the soft walls' start.

One state ((2,) torques, the loop's per-tick call) takes a scalar path in plain floats
(:meth:`SafetyLimiter.apply_one`, ~15 us); batches the NumPy path (:meth:`apply_batch`); both
give the same torques and flags (tests/core/test_safety.py).

Passivity bound (FIELD-NOTES "Virtual walls at 250 Hz"). The classic passivity condition of a
sampled wall (Colgate & Schenkel 1997) is ``b > K T / 2 + |B|``; it assumes a backward-difference
velocity and forbids virtual damping. The stability bound that counts virtual damping
(Gil, Avello & Sanchez 2004) is ``K < 2 (b + B) / T``. We use half of it,

    K <= (b + B) / T,

with b the identified device damping at the handle (``safety.device_damping``), B the virtual
damping and T the control period: with exactly sampled velocity and zero-order hold, a mass
thrown at such a wall never leaves faster than it came (tests/core/test_safety.py checks 10,000
random contacts), whereas at the full stability bound it can gain 25 % energy. Joint walls use
the same bound with the joint viscous friction as b.
"""

from __future__ import annotations

import math

import numpy as np

from rehabdata.config import Config
from rehabdata.errors import ConfigError
from rehabdata.exercises.workspace import Workspace, user_workspace
from rehabdata.kinematics import robot_from_config
from rehabdata.schema import Safety

# the flags of the per-tick path as plain ints (an IntFlag member costs 0.25 us to read and
# convert, and an IntFlag `|` 1.8 us, in a tight loop)
_ESTOP = int(Safety.ESTOP)
_FORCE_LIMIT = int(Safety.FORCE_LIMIT)
_JOINT_WALL = int(Safety.JOINT_WALL)
_SINGULARITY_GUARD = int(Safety.SINGULARITY_GUARD)
_SPEED_LIMIT = int(Safety.SPEED_LIMIT)
_STOP_WALL = int(Safety.STOP_WALL)
_TORQUE_LIMIT = int(Safety.TORQUE_LIMIT)
_WORKSPACE_WALL = int(Safety.WORKSPACE_WALL)
_ZERO_TORQUE = int(Safety.ZERO_TORQUE)

Array = np.ndarray


def passivity_bound(device_damping: float, virtual_damping: float, period: float) -> float:
    """Largest virtual stiffness K <= (b + B) / T accepted for a loop period T (see module)."""
    return (device_damping + virtual_damping) / period


def stiffness_limit(cfg: Config, damping: float) -> float:
    """min(safety.max_stiffness, passivity bound) for a virtual damping ``damping``."""
    T = 1.0 / cfg.control.rate_hz
    return min(cfg.safety.max_stiffness, passivity_bound(cfg.safety.device_damping, damping, T))


def check_gains(cfg: Config) -> None:
    """Refuse (ConfigError) any preset, override or adaptation limit whose stiffness exceeds
    :func:`stiffness_limit` for its damping. Called before any torque is sent."""
    from rehabdata.control import level_params

    imp = cfg.impedance

    def need(what: str, k: float, b: float) -> None:
        lim = stiffness_limit(cfg, b)
        if k > lim + 1e-9:
            raise ConfigError(
                f"{what} = {k:g} N/m is unsafe: with damping {b:g} N s/m at "
                f"{cfg.control.rate_hz:g} Hz the limit is {lim:g} N/m "
                f"(min of safety.max_stiffness and (b + B)/T)"
            )

    need("impedance.attractor_stiffness", imp.attractor_stiffness, imp.attractor_damping)
    need("impedance.channel_stiffness", imp.channel_stiffness, imp.channel_damping)
    need("impedance.wall_stiffness", imp.wall_stiffness, imp.wall_damping)
    for ex, levels in imp.overrides.items():
        for lvl in levels:
            p = level_params(cfg, ex, int(lvl))
            need(f"impedance.overrides.{ex}.{lvl}.stiffness", p.stiffness, p.damping)
    if cfg.aan.mode != "off":
        b = min(imp.attractor_damping, imp.channel_damping)
        need("aan.k_max", cfg.aan.k_max, b)
    js = cfg.safety
    jb = cfg.robot.viscous_friction + joint_wall_damping(cfg)
    jlim = jb * cfg.control.rate_hz
    if js.soft_wall_stiffness > jlim + 1e-9:
        raise ConfigError(
            f"safety.soft_wall_stiffness = {js.soft_wall_stiffness:g} N m/rad exceeds the "
            f"passivity bound {jlim:g} N m/rad of the joint walls"
        )


def joint_wall_damping(cfg: Config) -> float:
    """Joint wall damping (N m s/rad): enough that soft_wall_stiffness meets the bound twice."""
    T = 1.0 / cfg.control.rate_hz
    return max(0.1, 2.0 * cfg.safety.soft_wall_stiffness * T - cfg.robot.viscous_friction)


def _rows(a, n: int) -> Array:
    a = np.asarray(a, float)
    return np.broadcast_to(np.atleast_2d(a), (n, a.shape[-1])).copy()


def _dot(a: Array, b: Array) -> Array:
    return np.einsum("ij,ij->i", a, b)


def _dexterity(m: Array) -> Array:
    """sigma_min / sigma_max of 2x2 matrices in closed form: with t = |m|_F^2 / (2 |det m|),
    the ratio is t - sqrt(t^2 - 1) (sigma_max^2 + sigma_min^2 = |m|_F^2,
    sigma_max sigma_min = |det m|); 0 where det m = 0."""
    fro2 = np.sum(m * m, axis=(-2, -1))
    det = np.abs(m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        tt = fro2 / (2 * det)
        d = np.where(det > 0, tt - np.sqrt(np.maximum(tt * tt - 1, 0.0)), 0.0)
    return np.nan_to_num(d)


def _pair(a) -> tuple[float, float]:
    """The two floats of a (2,) or (1, 2) array (or a pair)."""
    if isinstance(a, np.ndarray):
        if a.ndim != 1:
            a = a.reshape(-1)
        return float(a[0]), float(a[1])
    return float(a[0]), float(a[1])


class SafetyLimiter:
    """Torque, force, speed, joint, stop, workspace and singularity limits, e-stop."""

    SLOW_SPEED = 0.1  # m/s allowed where dexterity is low

    def __init__(self, cfg: Config, robot=None, workspace: Workspace | None = None) -> None:
        self.cfg = cfg
        self.robot = robot or robot_from_config(cfg.robot)
        s = cfg.safety
        self.ws = workspace or user_workspace(self.robot, s.min_dexterity)
        self.period = 1.0 / cfg.control.rate_hz
        self.tau_max = min(s.max_joint_torque, cfg.robot.motor_torque_max * cfg.robot.gear_ratio)
        self.margin = math.radians(s.joint_margin_deg)
        self.k_joint = s.soft_wall_stiffness
        self.b_joint = joint_wall_damping(cfg)
        imp = cfg.impedance
        self.k_ws = min(imp.wall_stiffness, stiffness_limit(cfg, imp.wall_damping))
        self.b_ws = imp.wall_damping
        # braking damping for the speed limit and singularity guard, within what the loop
        # period allows for the smallest plausible moving mass (0.5 kg): B T / m < 1
        self.b_brake = min(40.0, 0.5 / self.period)
        r = cfg.robot
        # joint inertia estimate for the braking zone (rotor through the gearbox, links, handle
        # and a 2 kg arm at the reach of the first link)
        base = r.rotor_inertia * r.gear_ratio**2 + r.link_mass * r.l1**2 / 3
        self.inertia_min = base + (r.link_mass + r.handle_mass) * r.l1**2  # no arm: damping
        self.inertia = base + (r.link_mass + r.handle_mass + 2.0) * r.l1**2  # with arm: speed
        # braking envelope: the patient may push with up to tau_hold per joint (what the soft
        # wall holds at the hard limit); the rest of the torque limit brakes the worst inertia
        self.tau_hold = self.k_joint * self.margin
        self.reserve = 0.5 * self.margin  # the braking curve ends this far inside the limit
        self.b_stop = 0.8 * self.inertia_min / self.period  # B T / I_min = 0.8: never reverses
        # constants of the scalar path
        rb = self.robot
        self._fivebar = rb.name == "fivebar"
        self._l1, self._l2 = float(rb.l1), float(rb.l2)
        self._det_eps = 1e-9 * max(rb.l1, rb.l2) ** 2
        lo = np.broadcast_to(np.asarray(rb.joint_min, float), (2,))
        hi = np.broadcast_to(np.asarray(rb.joint_max, float), (2,))
        self._lo, self._hi = (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1]))
        self._stops = (float(getattr(rb, "stop_min", 0.0)), float(getattr(rb, "stop_max", 0.0)))
        self._ws_c = (float(self.ws.c[0]), float(self.ws.c[1]))
        a, b = self.ws.semi_axes
        self._ws_ab = (float(a) + s.workspace_margin, float(b) + s.workspace_margin)
        self._centre_q = tuple(
            float(v) for v in np.ravel(self.robot.inverse_kinematics(self.ws.c, check=False))
        )
        # braking deceleration of a joint wall (g a unit vector: _brake1's acc, same floats)
        cap = self.tau_max * 1.0 / 1.0
        self._acc_joint = max(cap - self.tau_hold * (1.0 + 0.0), 0.1 * cap) / self.inertia
        self.estopped = False
        self.count = 0

    # --- e-stop ----------------------------------------------------------------------------
    def estop(self) -> None:
        self.estopped = True

    def release(self) -> None:
        self.estopped = False

    # --- the limiter -----------------------------------------------------------------------
    def apply(self, tau: Array, state) -> tuple[Array, int | Array]:
        """Limited torques and Safety flags (int for one state, (N,) uint32 for a batch).

        One state ((2,) torques) takes :meth:`apply_one`, plain floats; a batch the NumPy path
        :meth:`apply_batch`. Both give the same result (tests/core/test_safety.py)."""
        if np.ndim(tau) == 1:
            return self.apply_one(tau, state)
        return self.apply_batch(tau, state)

    def apply_batch(self, tau: Array, state) -> tuple[Array, int | Array]:
        """The vectorised limiter (also takes one state; see :meth:`apply`)."""
        tau_in = np.asarray(tau, float)
        single = tau_in.ndim == 1
        t = np.atleast_2d(tau_in).copy()
        n = len(t)
        q, qd = _rows(state.q, n), _rows(state.qd, n)
        x, v = _rows(state.hand_pos, n), _rows(state.hand_vel, n)
        flags = np.zeros(n, np.uint32)
        bad = ~(
            np.isfinite(t).all(1)
            & np.isfinite(q).all(1)
            & np.isfinite(qd).all(1)
            & np.isfinite(x).all(1)
            & np.isfinite(v).all(1)
        )
        if bad.any():
            flags[bad] |= np.uint32(Safety.ZERO_TORQUE)
            t[bad] = 0.0
            q, qd, x, v = (np.where(bad[:, None], 0.0, a) for a in (q, qd, x, v))
            q[bad] = self._centre_q
        if self.estopped:
            out = np.zeros_like(t)
            flags |= np.uint32(Safety.ESTOP)
            self.count += 1
            return (out[0], int(flags[0])) if single else (out, flags)

        s = self.cfg.safety
        jx = np.atleast_3d(self.robot.jacobian(q)).reshape(-1, 2, 2)
        jx = np.where(np.isfinite(jx), jx, 0.0)
        det = jx[:, 0, 0] * jx[:, 1, 1] - jx[:, 0, 1] * jx[:, 1, 0]
        ok = np.abs(det) > self._det_eps
        # handle force of the controller's torques: F = Jx^-T tau (2x2 inverse in closed form)
        f = np.zeros_like(t)
        if ok.any():
            dd = det[ok]
            j, tt = jx[ok], t[ok]
            f[ok, 0] = (j[:, 1, 1] * tt[:, 0] - j[:, 1, 0] * tt[:, 1]) / dd
            f[ok, 1] = (j[:, 0, 0] * tt[:, 1] - j[:, 0, 1] * tt[:, 0]) / dd
        # 2a. force limit
        fn = np.sqrt(f[:, 0] * f[:, 0] + f[:, 1] * f[:, 1])
        over = fn > s.max_handle_force
        if over.any():
            f[over] *= (s.max_handle_force / fn[over])[:, None]
            flags[over] |= np.uint32(Safety.FORCE_LIMIT)
        extra = np.zeros_like(f)  # limiter's own handle forces
        speed = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1])
        vhat = v / np.where(speed > 0, speed, 1.0)[:, None]
        # 2b. speed limit
        fast = speed > s.max_speed
        if fast.any():
            along = _dot(f, vhat)
            push = fast & (along > 0)
            f[push] -= along[push, None] * vhat[push]
            extra[fast] -= self.b_brake * (speed[fast] - s.max_speed)[:, None] * vhat[fast]
            flags[fast] |= np.uint32(Safety.SPEED_LIMIT)
        # 2c. singularity guard
        dex = _dexterity(jx)
        low = dex < s.min_dexterity
        if low.any():
            ratio = np.clip(dex / max(s.min_dexterity, 1e-9), 0.0, 1.0)
            f[low] *= ratio[low, None]
            b = self.b_brake * (1.0 - ratio) * np.where(speed > self.SLOW_SPEED, 1.0, 0.25)
            extra[low] -= b[low, None] * v[low]
            flags[low] |= np.uint32(Safety.SINGULARITY_GUARD)
        # 2d. workspace wall
        depth, nrm = self.ws.outside(x, grow=s.workspace_margin)
        wall = depth > 0
        if wall.any():
            out_push = _dot(f, nrm)
            pw = wall & (out_push > 0)
            f[pw] -= out_push[pw, None] * nrm[pw]
            vn = _dot(v, nrm)
            fw = np.maximum(self.k_ws * depth + self.b_ws * vn, 0.0)  # the wall never pulls
            extra[wall] -= fw[wall, None] * nrm[wall]
            flags[wall] |= np.uint32(Safety.WORKSPACE_WALL)
        f_tot = f + extra
        # tau = Jx^T F (left as is where Jx is singular; the torque limit still applies)
        t = np.where(ok[:, None], np.einsum("nji,nj->ni", jx, f_tot), t)
        # 3. torque limit on the controller's part, keeping its direction
        m = np.max(np.abs(t), axis=1)
        big = m > self.tau_max
        if big.any():
            t[big] *= (self.tau_max / m[big])[:, None]
            flags[big] |= np.uint32(Safety.TORQUE_LIMIT)
        # 4. joint soft walls and stop walls (they take priority), then a per-joint clip
        t, flags = self._joint_walls(t, q, qd, jx, flags)
        over = np.abs(t) > self.tau_max
        if over.any():
            t = np.clip(t, -self.tau_max, self.tau_max)
            flags[over.any(axis=1)] |= np.uint32(Safety.TORQUE_LIMIT)
        t[bad] = 0.0
        self.count += int(np.count_nonzero(flags))
        return (t[0], int(flags[0])) if single else (t, flags)

    def _brake(self, t, flags, bit, depth, grad, rate):
        """Braking before a limit: a coordinate c moving towards its hard limit faster than
        ``v_max(d) = sqrt(2 a d)`` (d to the hard limit less ``reserve``) is damped with
        B = 0.8 I_min / (T |g|^2) on its whole speed (passive: damping only, and it never
        reverses the motion within a tick for any inertia >= I_min); above 0.8 v_max the
        controller may no longer push towards the limit. ``a`` is the deceleration the torque
        limit guarantees against the patient envelope ``tau_hold`` per joint for the worst-case
        inertia: a = (tau_max |g|^2 / |g|_inf - tau_hold |g|_1) / I_max (|g| = 1 for a joint)."""
        g2 = _dot(grad, grad)
        ginf = np.maximum(np.max(np.abs(grad), axis=1), 1e-12)
        g1 = np.sum(np.abs(grad), axis=1)
        cap = self.tau_max * g2 / ginf
        acc = np.maximum(cap - self.tau_hold * g1, 0.1 * cap) / self.inertia
        avail = np.maximum(self.margin - depth - self.reserve, 0.0)
        v_max = np.sqrt(2.0 * acc * avail)
        sp = -rate
        guard = (sp > 0) & (sp > 0.8 * v_max) & (g2 > 1e-12)
        if not guard.any():
            return t, flags
        into = _dot(t, grad)
        g2s = np.maximum(g2, 1e-12)
        rem = guard & (into < 0)
        t[rem] -= (into[rem] / g2s[rem])[:, None] * grad[rem]
        act = guard & (sp > v_max)
        t[act] += (self.b_stop / g2s[act] * sp[act])[:, None] * grad[act]
        flags[rem | act] |= np.uint32(bit)
        return t, flags

    def _wall(self, t, flags, bit, depth, grad, rate):
        """Add a one-sided spring-damper wall on a coordinate c with gradient ``grad`` = dc/dq,
        ``depth`` > 0 inside the wall (c pushed the wrong way), ``rate`` = dc/dt."""
        t, flags = self._brake(t, flags, bit, depth, grad, rate)
        inside = depth > 0
        if not inside.any():
            return t, flags
        g2 = np.maximum(_dot(grad, grad), 1e-12)
        into = _dot(t, grad)  # generalised force along c: negative pushes deeper
        rem = inside & (into < 0)
        t[rem] -= (into[rem] / g2[rem])[:, None] * grad[rem]
        # wall "force" on c (N m/rad units), spring plus two-sided damping, never pulling;
        # tau = w dc/dq so that tau . qd = w dc/dt (virtual work)
        w = np.maximum(self.k_joint * depth - self.b_joint * rate, 0.0)
        t[inside] += w[inside, None] * grad[inside]
        flags[inside] |= np.uint32(bit)
        return t, flags

    def _stop_coords(self, q, jx):
        """Five-bar proximal-distal angles gamma (N, 2) and their gradients (N, elbow, joint),
        analytic: d gamma_k / d theta_j = (delta_kj E_k' . (P - E_k) + E_k . Jx[:, j])
        / (|E_k| |P - E_k| sin gamma_k), with E_k' = d E_k / d theta_k; 0 where undefined."""
        r = self.robot
        l1 = self._l1
        c, s_ = np.cos(q), np.sin(q)
        ex, ey = l1 * c, l1 * s_  # (N, 2): elbow k coordinates
        cx, cy = ex[:, 0] - ex[:, 1], ey[:, 0] - ey[:, 1]
        d = np.sqrt(cx * cx + cy * cy)
        with np.errstate(invalid="ignore", divide="ignore"):
            h2 = self._l2**2 - (d / 2) ** 2
            h2 = np.where((h2 < 0) & (h2 > -1e-12 * self._l2**2), 0.0, h2)
            h = np.sqrt(h2)
            px = (ex[:, 0] + ex[:, 1]) / 2 + h * (cy / d)
            py = (ey[:, 0] + ey[:, 1]) / 2 + h * (-cx / d)
            bx, by = px[:, None] - ex, py[:, None] - ey
            den = np.sqrt(ex * ex + ey * ey) * np.sqrt(bx * bx + by * by)
            cos = (-ex * bx - ey * by) / den
            gam = np.arccos(np.clip(cos, -1.0, 1.0))
            sn = np.sqrt(np.maximum(1.0 - cos * cos, 0.0)) * den
            grad = np.empty((len(q), 2, 2))
            for k in range(2):
                for j in range(2):
                    num = ex[:, k] * jx[:, 0, j] + ey[:, k] * jx[:, 1, j]
                    if j == k:
                        num = num + (-ey[:, k] * bx[:, k] + ex[:, k] * by[:, k])
                    grad[:, k, j] = num / sn[:, k]
        fine = np.isfinite(grad) & (sn[:, :, None] > 1e-12)
        grad = np.where(fine, grad, 0.0)
        del r
        return gam, grad

    def _joint_walls(self, t, q, qd, jx, flags):
        lo, hi = self._lo, self._hi
        for i in range(2):
            e = np.zeros((len(q), 2))
            e[:, i] = 1.0
            # lower wall: coordinate c = q_i, pushed up
            d_lo = lo[i] + self.margin - q[:, i]
            d_hi = q[:, i] - (hi[i] - self.margin)
            t, flags = self._wall(t, flags, Safety.JOINT_WALL, d_lo, e, qd[:, i])
            t, flags = self._wall(t, flags, Safety.JOINT_WALL, d_hi, -e, -qd[:, i])
        if self._fivebar:
            smin, smax = self._stops
            gam, grad = self._stop_coords(q, jx)
            good = np.isfinite(gam)
            for k in range(2):
                g = grad[:, k, :]
                rate = _dot(g, qd)
                d_lo = np.where(good[:, k], smin + self.margin - gam[:, k], -9.0)
                d_hi = np.where(good[:, k], gam[:, k] - (smax - self.margin), -9.0)
                t, flags = self._wall(t, flags, Safety.STOP_WALL, d_lo, g, rate)
                t, flags = self._wall(t, flags, Safety.STOP_WALL, d_hi, -g, -rate)
        return t, flags

    # --- one state in plain floats (the loop's per-tick call) ------------------------------
    def _jac1(self, t1: float, t2: float):
        """Jx (four floats, row-major) of one configuration, NaN where undefined, and for the
        five-bar the handle and elbow coordinates (the same maths as the kinematics)."""
        l1, l2 = self._l1, self._l2
        c1, s1, c2, s2 = math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2)
        if not self._fivebar:
            c12, s12 = math.cos(t1 + t2), math.sin(t1 + t2)
            return (-l1 * s1 - l2 * s12, -l2 * s12, l1 * c1 + l2 * c12, l2 * c12), None
        e1x, e1y, e2x, e2y = l1 * c1, l1 * s1, l1 * c2, l1 * s2
        cx, cy = e1x - e2x, e1y - e2y
        d = math.sqrt(cx * cx + cy * cy)
        h2 = l2**2 - (d / 2) ** 2
        if h2 < 0 and h2 > -1e-12 * l2**2:
            h2 = 0.0
        if h2 < 0 or d == 0:
            nan = math.nan
            return (nan, nan, nan, nan), (nan, nan, e1x, e1y, e2x, e2y)
        h = math.sqrt(h2)
        x = (e1x + e2x) / 2 + h * (cy / d)
        y = (e1y + e2y) / 2 + h * (-cx / d)
        a, b, c, dd = x - l1 * c1, y - l1 * s1, x - l1 * c2, y - l1 * s2  # rows of J
        k1 = l1 * b * c1 - l1 * a * s1
        k2 = l1 * dd * c2 - l1 * c * s2
        det = a * dd - b * c
        if det == 0:
            nan = math.nan
            return (nan, nan, nan, nan), (x, y, e1x, e1y, e2x, e2y)
        # J^-1 K with J^-1 = [[d, -b], [-c, a]] / det, K = diag(k1, k2)
        jx = ((dd / det) * k1, (-b / det) * k2, (-c / det) * k1, (a / det) * k2)
        return jx, (x, y, e1x, e1y, e2x, e2y)

    def _brake1(self, t0, t1, fl, bit, depth, g0, g1, rate):
        g2 = g0 * g0 + g1 * g1
        ginf = max(abs(g0), abs(g1), 1e-12)
        cap = self.tau_max * g2 / ginf
        acc = max(cap - self.tau_hold * (abs(g0) + abs(g1)), 0.1 * cap) / self.inertia
        v_max = math.sqrt(2.0 * acc * max(self.margin - depth - self.reserve, 0.0))
        sp = -rate
        if not (sp > 0 and sp > 0.8 * v_max and g2 > 1e-12):
            return t0, t1, fl
        g2s = max(g2, 1e-12)
        into = t0 * g0 + t1 * g1
        hit = False
        if into < 0:
            t0, t1 = t0 - into / g2s * g0, t1 - into / g2s * g1
            hit = True
        if sp > v_max:
            w = self.b_stop / g2s * sp
            t0, t1 = t0 + w * g0, t1 + w * g1
            hit = True
        return t0, t1, (fl | bit) if hit else fl

    def _wall1(self, t0, t1, fl, bit, depth, g0, g1, rate):
        if rate >= 0.0 and not depth > 0:
            return t0, t1, fl  # not moving towards the limit and outside the wall: no-op
        t0, t1, fl = self._brake1(t0, t1, fl, bit, depth, g0, g1, rate)
        if not depth > 0:
            return t0, t1, fl
        g2 = max(g0 * g0 + g1 * g1, 1e-12)
        into = t0 * g0 + t1 * g1
        if into < 0:
            t0, t1 = t0 - into / g2 * g0, t1 - into / g2 * g1
        w = max(self.k_joint * depth - self.b_joint * rate, 0.0)
        return t0 + w * g0, t1 + w * g1, fl | bit

    def apply_one(self, tau, state) -> tuple[Array, int]:
        """:meth:`apply_batch` for one state in plain floats (no per-call NumPy algebra)."""
        t0, t1 = _pair(tau)
        q0, q1 = _pair(state.q)
        w0, w1 = _pair(state.qd)
        x0, x1 = _pair(state.hand_pos)
        v0, v1 = _pair(state.hand_vel)
        t0, t1, fl = self._limit(t0, t1, q0, q1, w0, w1, x0, x1, v0, v1, None, None)
        return np.array([t0, t1]), fl

    def apply_xy(self, t0: float, t1: float, state) -> tuple[float, float, int]:
        """:meth:`apply_one` in plain floats, the control loop's call: torques in, limited
        torques and flags out. A loop state carries its handle kinematics (``state.kin``, a
        :class:`rehabdata.estimation.HandleKinematics` updated at ``state.q``): its joint and
        handle floats, Jacobian and elbows are used as they are instead of being read out of
        the arrays and computed again. Without it (or where it failed) the arrays are read."""
        kin = getattr(state, "kin", None)
        if (
            kin is None
            or not kin.ok
            or kin.fivebar is not self._fivebar
            or kin.l1 != self._l1
            or kin.l2 != self._l2
        ):
            q0, q1 = _pair(state.q)
            w0, w1 = _pair(state.qd)
            x0, x1 = _pair(state.hand_pos)
            v0, v1 = _pair(state.hand_vel)
            return self._limit(float(t0), float(t1), q0, q1, w0, w1, x0, x1, v0, v1, None, None)
        x, y = kin.x, kin.y
        return self._limit(
            float(t0), float(t1), kin.q1, kin.q2, kin.w1, kin.w2, x, y, kin.vx, kin.vy,
            (kin.j00, kin.j01, kin.j10, kin.j11),
            (x, y, kin.e1x, kin.e1y, kin.e2x, kin.e2y) if self._fivebar else None,
        )  # fmt: skip

    def warm(self, t0: float, t1: float, state) -> None:
        """:meth:`apply_xy` once more, changing nothing (its only state, the count of limited
        states, is put back): the control loop's warming pass
        (:class:`rehabdata.loop.TickWarmer`)."""
        n = self.count
        self.apply_xy(t0, t1, state)
        self.count = n

    def _limit(self, t0, t1, q0, q1, w0, w1, x0, x1, v0, v1, jx, fk) -> tuple[float, float, int]:
        """The limiter of one state in floats; ``jx, fk`` as :meth:`_jac1` returns them at
        ``q`` (None: computed here)."""
        fl = 0
        z = t0 + t1 + q0 + q1 + w0 + w1 + x0 + x1 + v0 + v1  # NaN if any is NaN or infinite
        bad = z - z != 0.0
        if bad:
            fl = _ZERO_TORQUE
            t0 = t1 = w0 = w1 = x0 = x1 = v0 = v1 = 0.0
            q0, q1 = self._centre_q
            jx = None
        if self.estopped:
            self.count += 1
            return 0.0, 0.0, fl | _ESTOP
        s = self.cfg.safety
        if jx is None:
            jx, fk = self._jac1(q0, q1)
        j00, j01, j10, j11 = jx
        j00, j01 = (j00 if math.isfinite(j00) else 0.0), (j01 if math.isfinite(j01) else 0.0)
        j10, j11 = (j10 if math.isfinite(j10) else 0.0), (j11 if math.isfinite(j11) else 0.0)
        det = j00 * j11 - j01 * j10
        ok = abs(det) > self._det_eps
        f0 = f1 = 0.0
        if ok:
            f0 = (j11 * t0 - j10 * t1) / det
            f1 = (j00 * t1 - j01 * t0) / det
        # 2a. force limit
        fn = math.sqrt(f0 * f0 + f1 * f1)
        if fn > s.max_handle_force:
            k = s.max_handle_force / fn
            f0, f1 = f0 * k, f1 * k
            fl |= _FORCE_LIMIT
        e0 = e1 = 0.0
        speed = math.sqrt(v0 * v0 + v1 * v1)
        sd = speed if speed > 0 else 1.0
        h0, h1 = v0 / sd, v1 / sd
        # 2b. speed limit
        if speed > s.max_speed:
            along = f0 * h0 + f1 * h1
            if along > 0:
                f0, f1 = f0 - along * h0, f1 - along * h1
            bb = self.b_brake * (speed - s.max_speed)
            e0, e1 = e0 - bb * h0, e1 - bb * h1
            fl |= _SPEED_LIMIT
        # 2c. singularity guard
        fro2 = j00 * j00 + j01 * j01 + j10 * j10 + j11 * j11
        adet = abs(det)
        if adet > 0:
            tt = fro2 / (2 * adet)
            dex = tt - math.sqrt(max(tt * tt - 1, 0.0))
            if not math.isfinite(dex):
                dex = 0.0
        else:
            dex = 0.0
        if dex < s.min_dexterity:
            ratio = min(max(dex / max(s.min_dexterity, 1e-9), 0.0), 1.0)
            f0, f1 = f0 * ratio, f1 * ratio
            b = self.b_brake * (1.0 - ratio) * (1.0 if speed > self.SLOW_SPEED else 0.25)
            e0, e1 = e0 - b * v0, e1 - b * v1
            fl |= _SINGULARITY_GUARD
        # 2d. workspace wall (Workspace.outside for one point)
        a, b = self._ws_ab
        dx, dy = x0 - self._ws_c[0], x1 - self._ws_c[1]
        rho = math.sqrt((dx / a) ** 2 + (dy / b) ** 2)
        g0, g1 = dx / a**2, dy / b**2
        gn = math.sqrt(g0 * g0 + g1 * g1)
        gn = gn if gn > 0 else 1.0
        depth = max(rho - 1.0, 0.0) * rho / gn
        if depth > 0:
            n0, n1 = g0 / gn, g1 / gn
            out_push = f0 * n0 + f1 * n1
            if out_push > 0:
                f0, f1 = f0 - out_push * n0, f1 - out_push * n1
            fw = max(self.k_ws * depth + self.b_ws * (v0 * n0 + v1 * n1), 0.0)
            e0, e1 = e0 - fw * n0, e1 - fw * n1
            fl |= _WORKSPACE_WALL
        if ok:
            F0, F1 = f0 + e0, f1 + e1
            t0, t1 = j00 * F0 + j10 * F1, j01 * F0 + j11 * F1
        # 3. torque limit keeping the direction
        tm = self.tau_max
        m = max(abs(t0), abs(t1))
        if m > tm:
            t0, t1 = t0 * (tm / m), t1 * (tm / m)
            fl |= _TORQUE_LIMIT
        # 4. joint walls, stop walls, per-joint clip
        # (a joint wall is a no-op outside it unless moving towards the limit faster than
        # 0.8 v_max: that cheap test first, the same floats as _brake1, then the full wall)
        mg, lo, hi = self.margin, self._lo, self._hi
        jw = _JOINT_WALL
        ja, rsv, sqrt = 2.0 * self._acc_joint, self.reserve, math.sqrt
        d = lo[0] + mg - q0
        if d > 0 or (w0 < 0 and -w0 > 0.8 * sqrt(ja * max(mg - d - rsv, 0.0))):
            t0, t1, fl = self._wall1(t0, t1, fl, jw, d, 1.0, 0.0, w0)
        d = q0 - (hi[0] - mg)
        if d > 0 or (w0 > 0 and w0 > 0.8 * sqrt(ja * max(mg - d - rsv, 0.0))):
            t0, t1, fl = self._wall1(t0, t1, fl, jw, d, -1.0, -0.0, -w0)
        d = lo[1] + mg - q1
        if d > 0 or (w1 < 0 and -w1 > 0.8 * sqrt(ja * max(mg - d - rsv, 0.0))):
            t0, t1, fl = self._wall1(t0, t1, fl, jw, d, 0.0, 1.0, w1)
        d = q1 - (hi[1] - mg)
        if d > 0 or (w1 > 0 and w1 > 0.8 * sqrt(ja * max(mg - d - rsv, 0.0))):
            t0, t1, fl = self._wall1(t0, t1, fl, jw, d, -0.0, -1.0, -w1)
        if self._fivebar:
            t0, t1, fl = self._stop_walls1(t0, t1, fl, fk, (j00, j01, j10, j11), w0, w1)
        if t0 > tm or t0 < -tm or t1 > tm or t1 < -tm:
            t0, t1 = min(max(t0, -tm), tm), min(max(t1, -tm), tm)
            fl |= _TORQUE_LIMIT
        if bad:
            t0 = t1 = 0.0
        if fl:
            self.count += 1
        return t0, t1, fl

    def _stop_walls1(self, t0, t1, fl, fk, jx, w0, w1):
        px, py, e1x, e1y, e2x, e2y = fk
        if not (math.isfinite(px) and math.isfinite(py)):
            return t0, t1, fl
        smin, smax = self._stops
        mg, sw = self.margin, _STOP_WALL
        j00, j01, j10, j11 = jx
        for k, (ex, ey) in enumerate(((e1x, e1y), (e2x, e2y))):
            bx, by = px - ex, py - ey
            den = math.sqrt(ex * ex + ey * ey) * math.sqrt(bx * bx + by * by)
            if not den > 0:
                continue
            cos = (-ex * bx - ey * by) / den
            gam = math.acos(min(1.0, max(-1.0, cos)))
            sn = math.sqrt(max(1.0 - cos * cos, 0.0)) * den
            if sn > 1e-12:
                own = -ey * bx + ex * by
                g0 = (ex * j00 + ey * j10 + (own if k == 0 else 0.0)) / sn
                g1 = (ex * j01 + ey * j11 + (own if k == 1 else 0.0)) / sn
                g0 = g0 if math.isfinite(g0) else 0.0
                g1 = g1 if math.isfinite(g1) else 0.0
            else:
                g0 = g1 = 0.0
            rate = g0 * w0 + g1 * w1
            # (_wall1's own no-op test first: one of the two is a no-op unless inside it)
            d = smin + mg - gam
            if not rate >= 0.0 or d > 0:
                t0, t1, fl = self._wall1(t0, t1, fl, sw, d, g0, g1, rate)
            d = gam - (smax - mg)
            if not -rate >= 0.0 or d > 0:
                t0, t1, fl = self._wall1(t0, t1, fl, sw, d, -g0, -g1, -rate)
        return t0, t1, fl
