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
   scaling so they keep full authority, and the sum is clipped per joint to the limit.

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
        self.estopped = False
        self.count = 0

    # --- e-stop ----------------------------------------------------------------------------
    def estop(self) -> None:
        self.estopped = True

    def release(self) -> None:
        self.estopped = False

    # --- the limiter -----------------------------------------------------------------------
    def apply(self, tau: Array, state) -> tuple[Array, int | Array]:
        """Limited torques and Safety flags (int for one state, (N,) uint32 for a batch)."""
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
            q[bad] = self.robot.inverse_kinematics(self.ws.c, check=False)
        if self.estopped:
            out = np.zeros_like(t)
            flags |= np.uint32(Safety.ESTOP)
            self.count += 1
            return (out[0], int(flags[0])) if single else (out, flags)

        s = self.cfg.safety
        jx = np.atleast_3d(self.robot.jacobian(q)).reshape(-1, 2, 2)
        jx = np.where(np.isfinite(jx), jx, 0.0)
        det = jx[:, 0, 0] * jx[:, 1, 1] - jx[:, 0, 1] * jx[:, 1, 0]
        scale = max(self.robot.l1, self.robot.l2) ** 2
        ok = np.abs(det) > 1e-9 * scale
        # handle force of the controller's torques: F = Jx^-T tau
        f = np.zeros_like(t)
        if ok.any():
            jt = np.transpose(jx[ok], (0, 2, 1))
            f[ok] = np.linalg.solve(jt, t[ok][..., None])[..., 0]
        # 2a. force limit
        fn = np.linalg.norm(f, axis=1)
        over = fn > s.max_handle_force
        if over.any():
            f[over] *= (s.max_handle_force / fn[over])[:, None]
            flags[over] |= np.uint32(Safety.FORCE_LIMIT)
        extra = np.zeros_like(f)  # limiter's own handle forces
        speed = np.linalg.norm(v, axis=1)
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
        t, flags = self._joint_walls(t, q, qd, flags)
        over = np.abs(t) > self.tau_max
        if over.any():
            t = np.clip(t, -self.tau_max, self.tau_max)
            flags[over.any(axis=1)] |= np.uint32(Safety.TORQUE_LIMIT)
        t[bad] = 0.0
        self.count += int(np.count_nonzero(flags))
        return (t[0], int(flags[0])) if single else (t, flags)

    def _brake(self, t, flags, bit, depth, grad, rate):
        """Braking zone before a soft wall: moving towards the hard limit faster than the
        wall and the torque limit could stop (w_allow = sqrt(a d), a = tau_max / (2 I_max)) is
        damped with B = 0.8 I_min / T (passive: damping only, B T / I < 1 for any I >= I_min)."""
        dist = self.margin - depth  # to the hard limit
        zone = (depth > -2.0 * self.margin) & (rate < 0)
        if not zone.any():
            return t, flags
        w_allow = np.sqrt(np.maximum(dist, 0.0) * self.tau_max / (2.0 * self.inertia))
        excess = np.maximum(-rate - w_allow, 0.0)
        act = zone & (excess > 0)
        if act.any():
            into = _dot(t, grad)
            g2 = np.maximum(_dot(grad, grad), 1e-12)
            rem = act & (into < 0)
            t[rem] -= (into[rem] / g2[rem])[:, None] * grad[rem]
            t[act] += (0.8 * self.inertia_min / self.period * excess[act])[:, None] * grad[act]
            flags[act] |= np.uint32(bit)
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

    def _joint_walls(self, t, q, qd, flags):
        r = self.robot
        lo = np.broadcast_to(np.asarray(r.joint_min, float), (2,))
        hi = np.broadcast_to(np.asarray(r.joint_max, float), (2,))
        for i in range(2):
            e = np.zeros((len(q), 2))
            e[:, i] = 1.0
            # lower wall: coordinate c = q_i, pushed up
            d_lo = lo[i] + self.margin - q[:, i]
            d_hi = q[:, i] - (hi[i] - self.margin)
            t, flags = self._wall(t, flags, Safety.JOINT_WALL, d_lo, e, qd[:, i])
            t, flags = self._wall(t, flags, Safety.JOINT_WALL, d_hi, -e, -qd[:, i])
        if r.name == "fivebar":
            gam = np.atleast_2d(r.distal_angles(q))
            near = np.any(
                (gam < r.stop_min + 3 * self.margin) | (gam > r.stop_max - 3 * self.margin), axis=1
            )
            if not near.any():
                return t, flags
            idx = np.flatnonzero(near)
            qn = q[idx]
            h = 1e-6
            grads = []
            for i in range(2):
                dq = np.zeros(2)
                dq[i] = h
                gp = np.atleast_2d(r.distal_angles(qn + dq))
                gm = np.atleast_2d(r.distal_angles(qn - dq))
                grads.append((gp - gm) / (2 * h))
            grad = np.zeros((len(q), 2, 2))  # (N, elbow, joint)
            grad[idx] = np.where(np.isfinite(g := np.stack(grads, -1)), g, 0.0)
            for k in range(2):
                g = grad[:, k, :]
                rate = _dot(g, qd)
                d_lo = np.where(near, r.stop_min + self.margin - gam[:, k], -9.0)
                d_hi = np.where(near, gam[:, k] - (r.stop_max - self.margin), -9.0)
                t, flags = self._wall(t, flags, Safety.STOP_WALL, d_lo, g, rate)
                t, flags = self._wall(t, flags, Safety.STOP_WALL, d_hi, -g, -rate)
        return t, flags
