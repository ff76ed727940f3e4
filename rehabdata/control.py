"""Cartesian impedance control and the four assistance levels (issue 5, docs/control.md).

The law, in handle coordinates (Hogan, "Impedance control", ASME J Dyn Syst 1985)::

    F = K (x_d - x) + B (v_d - v) + F_ff

is mapped to joint torques through the robot model, ``tau = Jx^T F`` (``Jx = J^-1 K`` for the
five-bar, so ``tau = (J^-1 K)^T F``; the serial arm's Jacobian for the 2R), plus joint-space
feed-forward: gravity compensation for the vertical 2R mount and optional partial friction and
inertia compensation for transparency.

Assistance levels (shared/ROBOTS.md "Control modes"):

1. a stiff attractor moving along the minimum-jerk reference (the robot moves the hand);
2. a virtual channel around the path: free inside ``+-width/2``, a stiff damped wall beyond,
   free along the path;
3. transparent: no virtual force (optional residual damping);
4. level 3 plus seeded random force pulses (:class:`PerturbationGenerator`).

Levels 1-3 may add spasm damping (:class:`SpasmDamper`). The safety limiter
(:mod:`rehabdata.safety`) always runs after this module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rehabdata.config import IMPEDANCE_OVERRIDE_KEYS, Config
from rehabdata.exercises.trajectory import nearest_on_polyline
from rehabdata.schema import Safety

Array = np.ndarray
Pair = tuple[float, float] | Array  # (2,): two floats, or an array
G = 9.80665


@dataclass
class ControlState:
    """What the controller and the limiter read each tick (joint and handle estimates)."""

    t: float  # s since the session started
    q: Array  # (2,) rad
    qd: Array  # (2,) rad/s
    hand_pos: Array  # (2,) m
    hand_vel: Array  # (2,) m/s
    tick: int = 0
    qdd: Array | None = None  # (2,) rad/s^2
    hand_acc: Array | None = None  # (2,) m/s^2
    interaction_force: Array | None = None  # (2,) N, measured or estimated patient force
    t_ns: int | None = None  # monotonic host time for events; defaults to t

    @property
    def time_ns(self) -> int:
        return int(self.t_ns) if self.t_ns is not None else int(round(self.t * 1e9))


@dataclass
class ControlOutput:
    """What the controller returns each tick (before the limiter).

    The four pairs may be tuples of two floats or (2,) arrays; the plan runner returns tuples
    (four small arrays cost 2.4 us more in a tight loop).
    """

    tau: Pair  # N m joint torques
    force: Pair  # N handle force commanded
    target_pos: Pair  # m
    target_vel: Pair  # m/s
    assist_level: int = 0
    stiffness: float = 0.0
    damping: float = 0.0
    exercise_id: int = 0
    trial_index: int = -1
    phase: int = 0
    flags: int = 0  # schema.Safety bits set by the controller (SPASM_DAMPING, PASSIVITY)
    events: list[dict[str, Any]] = field(default_factory=list)
    screen: Array | None = None  # what the screen shows the patient (None: nothing)
    done: bool = False


@dataclass(frozen=True)
class LevelParams:
    """Impedance parameters in force for one exercise and level (after specialist overrides)."""

    level: int
    stiffness: float
    damping: float
    channel_width: float = 0.0
    perturbation_amplitude: float = 0.0
    perturbation_duration: float = 0.15
    perturbation_rate: float = 0.0


def level_params(cfg: Config, exercise: str, level: int) -> LevelParams:
    """The preset of ``level`` with the specialist's override for ``exercise`` applied."""
    imp = cfg.impedance
    if level == 1:
        k, b = imp.attractor_stiffness, imp.attractor_damping
    elif level == 2:
        k, b = imp.channel_stiffness, imp.channel_damping
    else:
        k, b = 0.0, imp.transparent_damping
    base = {
        "stiffness": k,
        "damping": b,
        "channel_width": imp.channel_width if level == 2 else 0.0,
        "perturbation_amplitude": imp.perturbation_amplitude if level == 4 else 0.0,
        "perturbation_duration": imp.perturbation_duration,
        "perturbation_rate": imp.perturbation_rate if level == 4 else 0.0,
    }
    over = imp.overrides.get(exercise, {}).get(str(level), {})
    for key in IMPEDANCE_OVERRIDE_KEYS:
        if key in over:
            base[key] = float(over[key])
    return LevelParams(level=level, **base)


# --- pure force laws ---------------------------------------------------------------------------


def impedance_force(
    x: Array, v: Array, x_d: Array, v_d: Array, K: float | Array, B: float | Array, ff=0.0
) -> Array:
    """F = K (x_d - x) + B (v_d - v) + ff (Hogan 1985); K, B scalars or 2x2 matrices."""
    e, ed = np.asarray(x_d) - np.asarray(x), np.asarray(v_d) - np.asarray(v)
    fk = K @ e if np.ndim(K) == 2 else K * e
    fb = B @ ed if np.ndim(B) == 2 else B * ed
    return fk + fb + ff


def channel_force(
    x: Array, v: Array, path: Array, width: float, K: float, B: float
) -> tuple[Array, float]:
    """Virtual channel (a haptic tunnel around ``path``): with n the unit normal from the
    nearest path point to the hand and d the distance, beyond the wall (d > width/2)

        F = -K (d - width/2) n - B (v . n) n,

    a spring-damper normal to the path, and no force inside the channel or along the path
    (the patient's own deviation inside it is not held back). Returns (F, d)."""
    f0, f1, d = channel_force_xy(
        float(x[0]), float(x[1]), float(v[0]), float(v[1]), path, width, K, B
    )
    return np.array([f0, f1]), d


def channel_force_xy(
    x0: float, x1: float, v0: float, v1: float, path: Array, width: float, K: float, B: float
) -> tuple[float, float, float]:
    """:func:`channel_force` in plain floats (the control tick): ``(F_x, F_y, d)``."""
    d, nx, ny, tx, ty = nearest_on_polyline(x0, x1, path)
    if d > 1e-9:
        n0, n1 = (x0 - nx) / d, (x1 - ny) / d
    else:  # on the path: the normal is the tangent turned by 90 degrees
        n0, n1 = -ty, tx
    pen = d - width / 2
    if pen <= 0.0:
        return 0.0, 0.0, d
    c = -K * pen - B * (v0 * n0 + v1 * n1)
    return c * n0, c * n1, d


def gravity_torque(robot, q: Array, link_mass: float, handle_mass: float) -> Array:
    """Joint torques that hold the vertical serial arm against gravity (uniform links, centre
    of mass at mid-length, a point handle): tau_g = dV/dq with
    V = g [m l1/2 s1 + m (l1 s1 + l2/2 s12) + m_h (l1 s1 + l2 s12)]. Zero on a table."""
    if getattr(robot, "mount", "tabletop") != "vertical":
        return np.zeros(2)
    t1, t12 = q[0], q[0] + q[1]
    c1, c12 = math.cos(t1), math.cos(t12)
    m, mh, l1, l2 = link_mass, handle_mass, robot.l1, robot.l2
    tau2 = G * (m * l2 / 2 + mh * l2) * c12
    tau1 = G * (m * l1 / 2 + m * l1 + mh * l1) * c1 + tau2
    return np.array([tau1, tau2])


def friction_torque(qd: Array, viscous: float, coulomb: float, v_c: float = 0.01) -> Array:
    """Model joint friction b qd + c tanh(qd / v_c) (the simulator's smooth Coulomb model)."""
    qd = np.asarray(qd, float)
    return viscous * qd + coulomb * np.tanh(qd / v_c)


# --- stateful pieces --------------------------------------------------------------------------


class PerturbationGenerator:
    """Seeded rectangular force pulses for level 4.

    Onset-to-onset gaps are ``duration + Exp(1/rate - duration)``, so pulses never overlap and
    their mean rate is exactly ``rate`` (when ``rate * duration < 1``); each pulse has the
    configured ``amplitude`` in a uniformly random direction.
    """

    def __init__(self, amplitude: float, duration: float, rate: float, seed: int = 0) -> None:
        self.amplitude, self.duration, self.rate = amplitude, duration, rate
        self.rng = np.random.default_rng(seed)
        self.next_onset = self._gap() if rate > 0 and amplitude > 0 else math.inf
        self.end = -math.inf
        self.direction = np.zeros(2)
        self.count = 0

    def _gap(self) -> float:
        mean = max(1.0 / self.rate - self.duration, 1e-6)
        return self.duration + float(self.rng.exponential(mean))

    def force(self, t: float) -> tuple[Array, bool]:
        """Force at block time ``t`` (call in increasing t) and whether a pulse just started."""
        started = False
        if t >= self.next_onset:
            th = float(self.rng.uniform(0, 2 * np.pi))
            self.direction = np.array([math.cos(th), math.sin(th)])
            self.end = self.next_onset + self.duration
            self.next_onset += self._gap()
            self.count += 1
            started = True
        if t < self.end:
            return self.amplitude * self.direction, started
        return np.zeros(2), started


class SpasmDamper:
    """Detects involuntary bursts and adds damping until they subside (levels 1-3).

    A burst is a hand motion the exercise does not need: an acceleration (10 ms low-passed)
    above ``max(accel_threshold, 2 x the trial's peak reference acceleration)``, a speed above
    ``max(speed_threshold, 2 x the trial's peak reference speed)`` or a (20 ms low-passed) jerk
    above ``jerk_threshold``. The acceleration catches a spasm within a few ticks of its onset,
    long before the speed builds up. While a trigger holds, and for ``hold`` s after, the
    controller adds ``-extra_damping (v - v_d)``. :meth:`update` returns ``"start"``/``"end"``
    when a spasm begins/ends so the plan can log SPASM events.
    """

    def __init__(
        self, speed: float, jerk: float, extra: float, hold: float, accel: float = math.inf
    ) -> None:
        self.speed_threshold, self.jerk_threshold = speed, jerk
        self.accel_threshold = accel
        self.extra, self.hold = extra, hold
        self.active = False
        self.last_trigger = -math.inf
        self.started_at = 0.0
        self.peak_speed = 0.0
        self._acc: Array | None = None
        self._vel: Array | None = None
        self._jerk = 0.0
        self._acc_lp = np.zeros(2)

    def restart(self) -> None:
        """Forget the filtered motion (after a pause: the hand moved while nothing was
        watched), keeping whether damping is on."""
        self._acc = self._vel = None
        self._jerk = 0.0
        self._acc_lp = np.zeros(2)

    def update(
        self,
        t: float,
        v: Array,
        a: Array | None,
        dt: float,
        v_ref_peak: float,
        a_ref_peak: float = 0.0,
    ):
        speed = float(np.hypot(v[0], v[1]))
        if a is None and self._vel is not None and dt > 0:
            a = (v - self._vel) / dt
        if a is not None and self._acc is not None and dt > 0:
            j = float(np.hypot(*(a - self._acc))) / dt
            alpha = dt / (0.02 + dt)
            self._jerk += alpha * (j - self._jerk)
        if a is not None and dt > 0:
            self._acc_lp = self._acc_lp + dt / (0.01 + dt) * (np.asarray(a, float) - self._acc_lp)
        self._acc = None if a is None else np.array(a, float)
        self._vel = np.array(v, float)
        acc = float(np.hypot(*self._acc_lp))
        trig = (
            speed > max(self.speed_threshold, 2.0 * v_ref_peak)
            or acc > max(self.accel_threshold, 2.0 * a_ref_peak)
            or (self._jerk > self.jerk_threshold and speed > 0.5 * self.speed_threshold)
        )
        if trig:
            self.last_trigger = t
        what = None
        if trig and not self.active:
            self.active, self.started_at, self.peak_speed, what = True, t, speed, "start"
        elif self.active:
            self.peak_speed = max(self.peak_speed, speed)
            if t - self.last_trigger > self.hold:
                self.active, what = False, "end"
        return what


class ImpedanceController:
    """The impedance law of each level in handle space, and its mapping to joint torques."""

    def __init__(self, cfg: Config, robot) -> None:
        self.cfg, self.robot = cfg, robot
        r = cfg.robot
        self.reflected_inertia = r.rotor_inertia * r.gear_ratio**2

    def handle_force(
        self,
        p: LevelParams,
        state: ControlState,
        x_d: Array,
        v_d: Array,
        path: Array | None,
    ) -> tuple[Array, float, float]:
        """Handle force for level ``p.level`` and the stiffness and damping in force."""
        x, v = np.asarray(state.hand_pos, float), np.asarray(state.hand_vel, float)
        if p.level == 1:
            return impedance_force(x, v, x_d, v_d, p.stiffness, p.damping), p.stiffness, p.damping
        if p.level == 2 and path is not None and len(path) >= 2:
            f, _ = channel_force(x, v, path, p.channel_width, p.stiffness, p.damping)
            return f, p.stiffness, p.damping
        return -p.damping * v, 0.0, p.damping

    def handle_force_xy(
        self,
        p: LevelParams,
        x0: float,
        x1: float,
        v0: float,
        v1: float,
        xd0: float,
        xd1: float,
        vd0: float,
        vd1: float,
        path: Array | None,
    ) -> tuple[float, float, float, float]:
        """:meth:`handle_force` in plain floats (the control tick): ``(F_x, F_y, K, B)``."""
        if p.level == 1:
            k, b = p.stiffness, p.damping
            return k * (xd0 - x0) + b * (vd0 - v0), k * (xd1 - x1) + b * (vd1 - v1), k, b
        if p.level == 2 and path is not None and len(path) >= 2:
            f0, f1, _ = channel_force_xy(
                x0, x1, v0, v1, path, p.channel_width, p.stiffness, p.damping
            )
            return f0, f1, p.stiffness, p.damping
        b = p.damping
        return -b * v0, -b * v1, 0.0, b

    def joint_torques_xy(self, state: Any, f0: float, f1: float) -> tuple[float, float]:
        """:meth:`joint_torques` in plain floats. Uses ``state.jacobian`` (``p_dot = J q_dot``,
        computed by the loop's handle kinematics at the same ``q``) when the state has one, so
        the tick does not evaluate the kinematics twice; otherwise the robot model's."""
        kin = getattr(state, "kin", None)
        if kin is not None and kin.ok:  # the loop's kinematics at state.q, in plain floats
            j00, j01, j10, j11 = kin.j00, kin.j01, kin.j10, kin.j11
        else:
            jac = getattr(state, "jacobian", None)
            if jac is None:
                t = self.joint_torques(state, np.array([f0, f1]))
                return float(t[0]), float(t[1])
            j00, j01 = float(jac[0, 0]), float(jac[0, 1])
            j10, j11 = float(jac[1, 0]), float(jac[1, 1])
        t0 = j00 * f0 + j10 * f1
        t1 = j01 * f0 + j11 * f1
        imp, r = self.cfg.impedance, self.cfg.robot
        if imp.gravity_compensation and getattr(self.robot, "mount", "tabletop") == "vertical":
            g = gravity_torque(
                self.robot, state.q, r.link_mass, r.handle_mass + imp.arm_support_mass
            )
            t0, t1 = t0 + float(g[0]), t1 + float(g[1])
        if imp.friction_compensation > 0:
            c, vis, cou = imp.friction_compensation, r.viscous_friction, r.coulomb_friction
            w0, w1 = float(state.qd[0]), float(state.qd[1])
            t0 = t0 + c * (vis * w0 + cou * math.tanh(w0 / 0.01))
            t1 = t1 + c * (vis * w1 + cou * math.tanh(w1 / 0.01))
        if imp.inertia_compensation > 0 and state.qdd is not None:
            m = imp.inertia_compensation * self.reflected_inertia
            t0, t1 = t0 + m * float(state.qdd[0]), t1 + m * float(state.qdd[1])
        if not math.isfinite(t0):
            t0 = 0.0
        if not math.isfinite(t1):
            t1 = 0.0
        return t0, t1

    def joint_torques(self, state: ControlState, force: Array) -> Array:
        """tau = Jx^T F + gravity + (fraction of) friction and inertia compensation."""
        q = np.asarray(state.q, float)
        tau = np.asarray(self.robot.joint_torques(q, force), float)
        imp, r = self.cfg.impedance, self.cfg.robot
        if imp.gravity_compensation:
            tau = tau + gravity_torque(
                self.robot, q, r.link_mass, r.handle_mass + imp.arm_support_mass
            )
        if imp.friction_compensation > 0:
            tau = tau + imp.friction_compensation * friction_torque(
                state.qd, r.viscous_friction, r.coulomb_friction
            )
        if imp.inertia_compensation > 0 and state.qdd is not None:
            tau = tau + imp.inertia_compensation * self.reflected_inertia * np.asarray(state.qdd)
        return np.where(np.isfinite(tau), tau, 0.0)


def clamp_gain(stiffness: float, damping: float, bound: float) -> tuple[float, int]:
    """Clamp a stiffness to the passivity bound; returns (K, Safety.PASSIVITY or 0)."""
    if stiffness > bound:
        return bound, int(Safety.PASSIVITY)
    return stiffness, 0
