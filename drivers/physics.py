"""Rigid-body physics simulator of the two rehabilitation robots (docs/simulation.md).

``RobotSim(cfg, patient=None, seed=0, dt=1e-3)`` integrates the joint-space dynamics

    M(q) q_dd + h(q, q_d) = tau_motor + tau_friction + tau_stops + tau_gravity + Jx(q)^T F_hand

with velocity Verlet (kick-drift-kick, velocity-dependent forces evaluated at the Euler-predicted
velocity: second order, one force evaluation per step) at ``dt`` (1 ms by default).

Mass matrix, by point masses (Lagrange: M = sum m_k J_k^T J_k, h = sum m_k J_k^T a_k|q_dd=0):

- each proximal link is a uniform rod rotating about the base: m l1^2 / 3;
- each distal link (five-bar) or the second link (2R) is a uniform rod, dynamically equal to
  point masses m/6 at each end and 2m/3 at its centre (exact for mass, centre and inertia);
- the handle (plus the patient's arm mass) is a point mass at P;
- the rotor inertia reflected through the gearbox, N^2 J_rotor, adds to each joint's diagonal.

Five-bar point velocities come from the closed-loop Jacobian Jx = J^-1 K (ROBOTS.md); the handle's
velocity-product acceleration comes from differentiating the loop constraints |P - E_i|^2 = l2^2
twice: J a_P = [r_i . a_Ei - |P_d - E_di|^2]_i with r_i = P - E_i and a_Ei = -l1 theta_di^2 e_i.

Friction (joint side): -b q_d - F_c tanh(q_d / v_s), always dissipative. Hard stops: unilateral
penalty contacts max(0, k p + c p_d) on the joint limits and on the five-bar's proximal-distal
angle stops (both dissipative: the damper can only push). Backlash: a dead band of width b
between motor and link per joint; while the motor crosses it (after a torque reversal) it
accelerates with tau / (N^2 J_rotor) and transmits no torque, and it re-engages inelastically.
Torque saturation: |tau| <= motor_torque_max * gear_ratio.

The hot loop uses plain Python floats: 2x2 numpy per step is several times slower.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntFlag
from math import cos as _cos
from math import sin as _sin
from math import sqrt as _sqrt
from math import tanh as _tanh

import numpy as np

from rehabdata.config import Config
from rehabdata.kinematics import robot_from_config

G = 9.80665
_ZERO2 = np.zeros(2, dtype=np.float32)
_ZERO2.setflags(write=False)


class SimStatus(IntFlag):
    """Status bits the simulated board reports."""

    NONE = 0
    ENABLED = 1 << 0
    TORQUE_SATURATED = 1 << 1
    AT_HARD_STOP = 1 << 2
    IN_BACKLASH = 1 << 3


@dataclass
class SensorSample:
    """What the board measures now (architecture.md: Simulator)."""

    encoder_counts: np.ndarray  # int32 (2,), motor-side counts
    imu_accel: np.ndarray  # (6,) m/s^2: imu1 x (radial), y (tangential), z; imu2 x, y, z
    imu_gyro: np.ndarray  # (6,) rad/s
    motor_current: np.ndarray  # (2,) A
    force_sensor: np.ndarray  # (2,) N, zeros if the robot has none
    emg: np.ndarray  # (2,) uV envelope, zeros if the robot has none
    status: int
    faults: int
    t: float = 0.0  # simulated time of the sample, s


class RobotSim:
    """Physics of the configured robot with an optional virtual patient on the handle.

    Additions to the agreed interface: ``q0`` (initial joint angles), :meth:`set_state`,
    :attr:`external_force` (an extra constant handle force in N, e.g. a test load),
    :attr:`model` (the kinematic model), :meth:`energy`.
    """

    def __init__(
        self, cfg: Config | None = None, patient=None, seed: int = 0, dt: float = 1e-3, q0=None
    ):
        cfg = cfg or Config()
        self.cfg = cfg
        self.patient = patient
        self.dt = float(dt)
        self.model = robot_from_config(cfg.robot)
        r = cfg.robot
        s = cfg.sim
        self.fivebar = r.model == "fivebar"
        self.gravity = G if (r.model == "serial2r" and r.mount == "vertical") else 0.0
        self.l1, self.l2 = r.l1, r.l2
        n = r.gear_ratio
        self.gear = n
        self.j_rotor = n * n * r.rotor_inertia
        self.m_link = r.link_mass
        self.m_handle = r.handle_mass
        self.b_visc = r.viscous_friction
        self.f_coul = r.coulomb_friction
        self.v_s = s.coulomb_velocity
        self.k_stop = s.stop_stiffness
        self.c_stop = s.stop_damping
        self.tau_max = r.motor_torque_max * n
        self.backlash = math.radians(r.backlash_deg)
        self.qmin = [float(v) for v in np.broadcast_to(self.model.joint_min, (2,))]
        self.qmax = [float(v) for v in np.broadcast_to(self.model.joint_max, (2,))]
        if self.fivebar:
            self.cmin = math.cos(self.model.stop_min)  # interior angle stops as cosines
            self.cmax = math.cos(self.model.stop_max)
            self.g_min, self.g_max = self.model.stop_min, self.model.stop_max
        self._rng = np.random.default_rng(seed)
        sc = cfg.sensors
        self._accel_bias = self._rng.normal(0.0, sc.accel_bias, 6).tolist()
        self._sc = sc
        self._imu_r = r.imu_radius
        self._current_noise = s.current_noise
        self._has_force = bool(r.has_force_sensor)
        self._has_emg = bool(r.has_emg)
        self._noise_w = 24 if self._has_emg else 22  # standard normals per sample
        self._bias_t = 0.0
        self._external_force = (0.0, 0.0)
        self._count_scale = n * r.encoder_cpr / (2 * math.pi)
        self._kt_joint = s.motor_kt * n  # joint-side N m per A
        self._c = self._consts()
        self._accel = self._accel_fivebar if self.fivebar else self._accel_serial
        self._noise: list[float] = []  # standard normals drawn in blocks for sensors()
        self._noise_i = 0
        if q0 is None:
            p0 = (0.0, 0.35) if self.fivebar else (0.0, 0.25)
            q0 = self.model.inverse_kinematics(np.array(p0))
        self.set_state(q0)

    @property
    def external_force(self) -> tuple[float, float]:
        """An extra handle force in N (test loads, perturbations), added to the patient's."""
        return self._external_force

    @external_force.setter
    def external_force(self, f) -> None:
        self._external_force = (float(f[0]), float(f[1]))
        self._dirty = True

    # --- state -------------------------------------------------------------------------------
    def set_state(self, q, qd=(0.0, 0.0), t: float | None = None) -> None:
        """Put the robot at joint angles ``q`` with velocity ``qd`` (motor centred in the gap)."""
        self.q1, self.q2 = float(q[0]), float(q[1])
        self.v1, self.v2 = float(qd[0]), float(qd[1])
        if t is not None:
            self.t = float(t)
        elif not hasattr(self, "t"):
            self.t = 0.0
        self.tau_cmd = (0.0, 0.0)
        self.enabled = False
        # backlash state per joint: motor - link offset, its rate, engaged side (-1, 0, +1)
        self.bl = [0.0, 0.0]
        self.bl_v = [0.0, 0.0]
        self.bl_side = [0, 0]
        self.tau_tx = (0.0, 0.0)
        self.saturated = False
        self._dirty = True
        self._eval_store(self.t)

    def command(self, tau_joint, enable: bool) -> None:
        """Joint-side torque command [N m]; saturated at motor_torque_max * gear_ratio."""
        if enable:
            t1, t2 = float(tau_joint[0]), float(tau_joint[1])
            if not (math.isfinite(t1) and math.isfinite(t2)):
                t1 = t2 = 0.0
            m = self.tau_max
            self.saturated = abs(t1) > m or abs(t2) > m
            t1 = m if t1 > m else (-m if t1 < -m else t1)
            t2 = m if t2 > m else (-m if t2 < -m else t2)
        else:
            t1 = t2 = 0.0
            self.saturated = False
        self.tau_cmd = (t1, t2)
        self.enabled = bool(enable)
        if self._dirty:
            return
        # the acceleration is linear in the transmitted torque: update it without a new
        # force evaluation (M^-1 from the last one)
        o1, o2 = self.tau_tx
        self._update_backlash(0.0)
        d1, d2 = self.tau_tx[0] - o1, self.tau_tx[1] - o2
        i00, i01, i11 = self._minv
        self.a1 += i00 * d1 + i01 * d2
        self.a2 += i01 * d1 + i11 * d2

    # --- dynamics ----------------------------------------------------------------------------
    def _kin(self, q1, q2, v1, v2):
        """Handle position/velocity, Jx, velocity-product accel of P, and the mass matrix."""
        l1 = self.l1
        c1, s1, c2, s2 = math.cos(q1), math.sin(q1), math.cos(q2), math.sin(q2)
        md = self.m_link
        mP = self.m_handle + (self.patient.mass if self.patient is not None else 0.0) + md / 6.0
        if self.fivebar:
            e1x, e1y, e2x, e2y = l1 * c1, l1 * s1, l1 * c2, l1 * s2
            dx, dy = e1x - e2x, e1y - e2y
            d2 = dx * dx + dy * dy
            d = math.sqrt(d2)
            hh = self.l2 * self.l2 - 0.25 * d2
            h = math.sqrt(hh) if hh > 0.0 else 0.0
            px = 0.5 * (e1x + e2x) + h * dy / d
            py = 0.5 * (e1y + e2y) - h * dx / d
            r1x, r1y, r2x, r2y = px - e1x, py - e1y, px - e2x, py - e2y
            det = r1x * r2y - r1y * r2x
            k1 = l1 * (c1 * r1y - s1 * r1x)
            k2 = l1 * (c2 * r2y - s2 * r2x)
            idet = 1.0 / det
            j00 = r2y * k1 * idet
            j01 = -r1y * k2 * idet
            j10 = -r2x * k1 * idet
            j11 = r1x * k2 * idet
            vx = j00 * v1 + j01 * v2
            vy = j10 * v1 + j11 * v2
            # velocity-product accelerations
            ae1x, ae1y = -e1x * v1 * v1, -e1y * v1 * v1
            ae2x, ae2y = -e2x * v2 * v2, -e2y * v2 * v2
            w1x, w1y = vx + l1 * s1 * v1, vy - l1 * c1 * v1  # P_d - E1_d
            w2x, w2y = vx + l1 * s2 * v2, vy - l1 * c2 * v2
            b1 = r1x * ae1x + r1y * ae1y - (w1x * w1x + w1y * w1y)
            b2 = r2x * ae2x + r2y * ae2y - (w2x * w2x + w2y * w2y)
            apx = (r2y * b1 - r1y * b2) * idet
            apy = (-r2x * b1 + r1x * b2) * idet
            mP += md / 6.0  # two distal ends at P
            mC = 2.0 * md / 3.0
            # distal centres: J_C1 = (A1 + Jx)/2, A1 = [[-l1 s1, 0], [l1 c1, 0]]
            a00, a10 = 0.5 * (j00 - l1 * s1), 0.5 * (j10 + l1 * c1)
            a01, a11 = 0.5 * j01, 0.5 * j11
            b00, b10 = 0.5 * j00, 0.5 * j10
            b01, b11 = 0.5 * (j01 - l1 * s2), 0.5 * (j11 + l1 * c2)
            ac1x, ac1y = 0.5 * (ae1x + apx), 0.5 * (ae1y + apy)
            ac2x, ac2y = 0.5 * (ae2x + apx), 0.5 * (ae2y + apy)
            dia = md * l1 * l1 / 3.0 + md / 6.0 * l1 * l1 + self.j_rotor
            m00 = (
                dia
                + mP * (j00 * j00 + j10 * j10)
                + mC * (a00 * a00 + a10 * a10 + b00 * b00 + b10 * b10)
            )
            m11 = (
                dia
                + mP * (j01 * j01 + j11 * j11)
                + mC * (a01 * a01 + a11 * a11 + b01 * b01 + b11 * b11)
            )
            m01 = mP * (j00 * j01 + j10 * j11) + mC * (
                a00 * a01 + a10 * a11 + b00 * b01 + b10 * b11
            )
            h1 = mP * (j00 * apx + j10 * apy) + mC * (
                a00 * ac1x + a10 * ac1y + b00 * ac2x + b10 * ac2y
            )
            h2 = mP * (j01 * apx + j11 * apy) + mC * (
                a01 * ac1x + a11 * ac1y + b01 * ac2x + b11 * ac2y
            )
            g1 = g2 = 0.0
            pe = 0.0
            extra = (r1x, r1y, r2x, r2y, c1, s1, c2, s2)
        else:
            l2 = self.l2
            c12, s12 = math.cos(q1 + q2), math.sin(q1 + q2)
            ex, ey = l1 * c1, l1 * s1
            px, py = ex + l2 * c12, ey + l2 * s12
            j00, j01 = -l1 * s1 - l2 * s12, -l2 * s12
            j10, j11 = l1 * c1 + l2 * c12, l2 * c12
            vx = j00 * v1 + j01 * v2
            vy = j10 * v1 + j11 * v2
            w = v1 + v2
            aex, aey = -ex * v1 * v1, -ey * v1 * v1
            apx, apy = aex - l2 * c12 * w * w, aey - l2 * s12 * w * w
            mC = 2.0 * md / 3.0
            # link-2 centre: J_C = (J_E + Jx)/2, J_E = [[-l1 s1, 0], [l1 c1, 0]]
            a00, a10 = 0.5 * (j00 - l1 * s1), 0.5 * (j10 + l1 * c1)
            a01, a11 = 0.5 * j01, 0.5 * j11
            acx, acy = 0.5 * (aex + apx), 0.5 * (aey + apy)
            d1 = md * l1 * l1 / 3.0 + md / 6.0 * l1 * l1 + self.j_rotor
            m00 = d1 + mP * (j00 * j00 + j10 * j10) + mC * (a00 * a00 + a10 * a10)
            m11 = self.j_rotor + mP * (j01 * j01 + j11 * j11) + mC * (a01 * a01 + a11 * a11)
            m01 = mP * (j00 * j01 + j10 * j11) + mC * (a00 * a01 + a10 * a11)
            h1 = mP * (j00 * apx + j10 * apy) + mC * (a00 * acx + a10 * acy)
            h2 = mP * (j01 * apx + j11 * apy) + mC * (a01 * acx + a11 * acy)
            g = self.gravity
            if g:
                # generalised gravity force: sum m_k J_k^T (0, -g); rod 1 centre at l1/2
                g1 = -g * (md * 0.5 * ex + md / 6.0 * ex + mP * j10 + mC * a10)
                g2 = -g * (mP * j11 + mC * a11)
                pe = g * (md * 0.5 * ey + md / 6.0 * ey + mP * py + mC * 0.5 * (ey + py))
            else:
                g1 = g2 = pe = 0.0
            extra = None
        return (
            px,
            py,
            vx,
            vy,
            j00,
            j01,
            j10,
            j11,
            apx,
            apy,
            m00,
            m01,
            m11,
            h1,
            h2,
            g1,
            g2,
            pe,
            extra,
        )

    def _stops(self, q1, q2, v1, v2, k, extra):
        """Hard-stop torques and stored energy (joint limits; five-bar angle stops)."""
        ks, cs = self.k_stop, self.c_stop
        t1 = t2 = pe = 0.0
        lo1, lo2, hi1, hi2 = self.qmin[0], self.qmin[1], self.qmax[0], self.qmax[1]
        if q1 < lo1:
            p = lo1 - q1
            f = ks * p - cs * v1
            t1 += f if f > 0 else 0.0
            pe += 0.5 * ks * p * p
        elif q1 > hi1:
            p = q1 - hi1
            f = ks * p + cs * v1
            t1 -= f if f > 0 else 0.0
            pe += 0.5 * ks * p * p
        if q2 < lo2:
            p = lo2 - q2
            f = ks * p - cs * v2
            t2 += f if f > 0 else 0.0
            pe += 0.5 * ks * p * p
        elif q2 > hi2:
            p = q2 - hi2
            f = ks * p + cs * v2
            t2 -= f if f > 0 else 0.0
            pe += 0.5 * ks * p * p
        if extra is not None:
            r1x, r1y, r2x, r2y, c1, s1, c2, s2 = extra
            l2 = self.l2
            j00, j01, j10, j11 = k[4], k[5], k[6], k[7]
            l1 = self.l1
            for i in (0, 1):
                if i == 0:
                    rx, ry, c, s = r1x, r1y, c1, s1
                else:
                    rx, ry, c, s = r2x, r2y, c2, s2
                cg = -(c * rx + s * ry) / l2  # cos of the interior angle at elbow i
                if self.cmax < cg < self.cmin:
                    continue
                cross = c * ry - s * rx  # sign of the signed angle from (-e) to r
                sg = -1.0 if cross > 0 else 1.0
                gam = math.acos(max(-1.0, min(1.0, cg)))
                # d(psi_r)/dq_j = cross(r, Jx[:, j] - A_i[:, j]) / l2^2 ; d(angle -e)/dq = e_i
                ea0 = j00 - (-l1 * s if i == 0 else 0.0)
                ea1 = j10 - (l1 * c if i == 0 else 0.0)
                eb0 = j01 - (-l1 * s if i == 1 else 0.0)
                eb1 = j11 - (l1 * c if i == 1 else 0.0)
                dpsi0 = (rx * ea1 - ry * ea0) / (l2 * l2)
                dpsi1 = (rx * eb1 - ry * eb0) / (l2 * l2)
                dg0 = sg * (dpsi0 - (1.0 if i == 0 else 0.0))
                dg1 = sg * (dpsi1 - (1.0 if i == 1 else 0.0))
                gd = dg0 * v1 + dg1 * v2
                if gam < self.g_min:
                    p = self.g_min - gam
                    f = ks * p - cs * gd
                    f = f if f > 0 else 0.0
                else:
                    p = gam - self.g_max
                    f = -(ks * p + cs * gd)
                    f = f if f < 0 else 0.0
                t1 += f * dg0
                t2 += f * dg1
                pe += 0.5 * ks * p * p
        return t1, t2, pe

    def _accel_ref(self, t, q1, q2, v1, v2):
        """Joint accelerations through :meth:`_kin` and :meth:`_stops` (the reference; the hot
        loop uses the fused, equivalent :meth:`_accel_fivebar` / :meth:`_accel_serial`)."""
        k = self._kin(q1, q2, v1, v2)
        px, py, vx, vy, j00, j01, j10, j11 = k[:8]
        fx, fy = self._external_force
        pat = self.patient
        if pat is not None:
            pfx, pfy = pat.force(t, px, py, vx, vy)
            fx += pfx
            fy += pfy
        else:
            pfx = pfy = 0.0
        st1, st2, _ = self._stops(q1, q2, v1, v2, k, k[18])
        fc, vs, bv = self.f_coul, self.v_s, self.b_visc
        tt1, tt2 = self.tau_tx
        r1 = tt1 + st1 + k[15] - k[13] + j00 * fx + j10 * fy - bv * v1 - fc * math.tanh(v1 / vs)
        r2 = tt2 + st2 + k[16] - k[14] + j01 * fx + j11 * fy - bv * v2 - fc * math.tanh(v2 / vs)
        m00, m01, m11 = k[10], k[11], k[12]
        idet = 1.0 / (m00 * m11 - m01 * m01)
        a1 = (m11 * r1 - m01 * r2) * idet
        a2 = (m00 * r2 - m01 * r1) * idet
        self._last_args = (q1, q2, v1, v2, pfx, pfy, st1, st2)
        self._minv = (m11 * idet, -m01 * idet, m00 * idet)
        return a1, a2

    def _consts(self) -> tuple:
        """Constants of the fused acceleration (the patient's arm mass included)."""
        pm = self.patient.mass if self.patient is not None else 0.0
        md, l1 = self.m_link, self.l1
        mP = self.m_handle + pm + md / 6.0  # the same sums, in the same order, as _kin
        if self.fivebar:
            mP += md / 6.0
        dia = md * l1 * l1 / 3.0 + md / 6.0 * l1 * l1 + self.j_rotor
        self._c_mass = pm
        lo1, lo2, hi1, hi2 = self.qmin[0], self.qmin[1], self.qmax[0], self.qmax[1]
        stops = (self.cmax, self.cmin) if self.fivebar else (0.0, 0.0)
        return (l1, self.l2, mP, 2.0 * md / 3.0, dia, self.j_rotor, md, self.b_visc,
                self.f_coul, self.v_s, lo1, hi1, lo2, hi2, *stops, self.gravity)  # fmt: skip

    def _check_consts(self) -> None:
        pat = self.patient
        if (pat.mass if pat is not None else 0.0) != self._c_mass:
            self._c = self._consts()

    def _accel_fivebar(self, t, q1, q2, v1, v2):
        """:meth:`_accel_ref` for the five-bar with _kin and the stop check inlined (same
        arithmetic, same order: bit-identical)."""
        (l1, l2, mP, mC, dia, _, _, bv, fc, vs, lo1, hi1, lo2, hi2, cmax, cmin, _) = self._c
        c1, s1, c2, s2 = _cos(q1), _sin(q1), _cos(q2), _sin(q2)
        e1x, e1y, e2x, e2y = l1 * c1, l1 * s1, l1 * c2, l1 * s2
        dx, dy = e1x - e2x, e1y - e2y
        d2 = dx * dx + dy * dy
        d = _sqrt(d2)
        hh = l2 * l2 - 0.25 * d2
        h = _sqrt(hh) if hh > 0.0 else 0.0
        px = 0.5 * (e1x + e2x) + h * dy / d
        py = 0.5 * (e1y + e2y) - h * dx / d
        r1x, r1y, r2x, r2y = px - e1x, py - e1y, px - e2x, py - e2y
        det = r1x * r2y - r1y * r2x
        k1 = l1 * (c1 * r1y - s1 * r1x)
        k2 = l1 * (c2 * r2y - s2 * r2x)
        idet = 1.0 / det
        j00 = r2y * k1 * idet
        j01 = -r1y * k2 * idet
        j10 = -r2x * k1 * idet
        j11 = r1x * k2 * idet
        vx = j00 * v1 + j01 * v2
        vy = j10 * v1 + j11 * v2
        ae1x, ae1y = -e1x * v1 * v1, -e1y * v1 * v1
        ae2x, ae2y = -e2x * v2 * v2, -e2y * v2 * v2
        w1x, w1y = vx + l1 * s1 * v1, vy - l1 * c1 * v1
        w2x, w2y = vx + l1 * s2 * v2, vy - l1 * c2 * v2
        b1 = r1x * ae1x + r1y * ae1y - (w1x * w1x + w1y * w1y)
        b2 = r2x * ae2x + r2y * ae2y - (w2x * w2x + w2y * w2y)
        apx = (r2y * b1 - r1y * b2) * idet
        apy = (-r2x * b1 + r1x * b2) * idet
        a00, a10 = 0.5 * (j00 - l1 * s1), 0.5 * (j10 + l1 * c1)
        a01, a11 = 0.5 * j01, 0.5 * j11
        b00, b10 = 0.5 * j00, 0.5 * j10
        b01, b11 = 0.5 * (j01 - l1 * s2), 0.5 * (j11 + l1 * c2)
        ac1x, ac1y = 0.5 * (ae1x + apx), 0.5 * (ae1y + apy)
        ac2x, ac2y = 0.5 * (ae2x + apx), 0.5 * (ae2y + apy)
        m00 = (
            dia
            + mP * (j00 * j00 + j10 * j10)
            + mC * (a00 * a00 + a10 * a10 + b00 * b00 + b10 * b10)
        )
        m11 = (
            dia
            + mP * (j01 * j01 + j11 * j11)
            + mC * (a01 * a01 + a11 * a11 + b01 * b01 + b11 * b11)
        )
        m01 = mP * (j00 * j01 + j10 * j11) + mC * (a00 * a01 + a10 * a11 + b00 * b01 + b10 * b11)
        h1 = mP * (j00 * apx + j10 * apy) + mC * (a00 * ac1x + a10 * ac1y + b00 * ac2x + b10 * ac2y)
        h2 = mP * (j01 * apx + j11 * apy) + mC * (a01 * ac1x + a11 * ac1y + b01 * ac2x + b11 * ac2y)
        fx, fy = self._external_force
        pat = self.patient
        if pat is not None:
            pfx, pfy = pat.force(t, px, py, vx, vy)
            fx += pfx
            fy += pfy
        else:
            pfx = pfy = 0.0
        if (
            lo1 <= q1 <= hi1
            and lo2 <= q2 <= hi2
            and cmax < -(c1 * r1x + s1 * r1y) / l2 < cmin
            and cmax < -(c2 * r2x + s2 * r2y) / l2 < cmin
        ):
            st1 = st2 = 0.0
        else:
            k = (px, py, vx, vy, j00, j01, j10, j11)
            st1, st2, _ = self._stops(q1, q2, v1, v2, k, (r1x, r1y, r2x, r2y, c1, s1, c2, s2))
        tt1, tt2 = self.tau_tx
        r1 = tt1 + st1 + 0.0 - h1 + j00 * fx + j10 * fy - bv * v1 - fc * _tanh(v1 / vs)
        r2 = tt2 + st2 + 0.0 - h2 + j01 * fx + j11 * fy - bv * v2 - fc * _tanh(v2 / vs)
        idet = 1.0 / (m00 * m11 - m01 * m01)
        self._last_args = (q1, q2, v1, v2, pfx, pfy, st1, st2)
        self._minv = (m11 * idet, -m01 * idet, m00 * idet)
        return (m11 * r1 - m01 * r2) * idet, (m00 * r2 - m01 * r1) * idet

    def _accel_serial(self, t, q1, q2, v1, v2):
        """:meth:`_accel_ref` for the serial 2R with _kin and the stop check inlined."""
        (l1, l2, mP, mC, d1, jr, md, bv, fc, vs, lo1, hi1, lo2, hi2, _, _, g) = self._c
        c1, s1 = _cos(q1), _sin(q1)
        c12, s12 = _cos(q1 + q2), _sin(q1 + q2)
        ex, ey = l1 * c1, l1 * s1
        px, py = ex + l2 * c12, ey + l2 * s12
        j00, j01 = -l1 * s1 - l2 * s12, -l2 * s12
        j10, j11 = l1 * c1 + l2 * c12, l2 * c12
        vx = j00 * v1 + j01 * v2
        vy = j10 * v1 + j11 * v2
        w = v1 + v2
        aex, aey = -ex * v1 * v1, -ey * v1 * v1
        apx, apy = aex - l2 * c12 * w * w, aey - l2 * s12 * w * w
        a00, a10 = 0.5 * (j00 - l1 * s1), 0.5 * (j10 + l1 * c1)
        a01, a11 = 0.5 * j01, 0.5 * j11
        acx, acy = 0.5 * (aex + apx), 0.5 * (aey + apy)
        m00 = d1 + mP * (j00 * j00 + j10 * j10) + mC * (a00 * a00 + a10 * a10)
        m11 = jr + mP * (j01 * j01 + j11 * j11) + mC * (a01 * a01 + a11 * a11)
        m01 = mP * (j00 * j01 + j10 * j11) + mC * (a00 * a01 + a10 * a11)
        h1 = mP * (j00 * apx + j10 * apy) + mC * (a00 * acx + a10 * acy)
        h2 = mP * (j01 * apx + j11 * apy) + mC * (a01 * acx + a11 * acy)
        if g:
            g1 = -g * (md * 0.5 * ex + md / 6.0 * ex + mP * j10 + mC * a10)
            g2 = -g * (mP * j11 + mC * a11)
        else:
            g1 = g2 = 0.0
        fx, fy = self._external_force
        pat = self.patient
        if pat is not None:
            pfx, pfy = pat.force(t, px, py, vx, vy)
            fx += pfx
            fy += pfy
        else:
            pfx = pfy = 0.0
        if lo1 <= q1 <= hi1 and lo2 <= q2 <= hi2:
            st1 = st2 = 0.0
        else:
            st1, st2, _ = self._stops(q1, q2, v1, v2, None, None)
        tt1, tt2 = self.tau_tx
        r1 = tt1 + st1 + g1 - h1 + j00 * fx + j10 * fy - bv * v1 - fc * _tanh(v1 / vs)
        r2 = tt2 + st2 + g2 - h2 + j01 * fx + j11 * fy - bv * v2 - fc * _tanh(v2 / vs)
        idet = 1.0 / (m00 * m11 - m01 * m01)
        self._last_args = (q1, q2, v1, v2, pfx, pfy, st1, st2)
        self._minv = (m11 * idet, -m01 * idet, m00 * idet)
        return (m11 * r1 - m01 * r2) * idet, (m00 * r2 - m01 * r1) * idet

    @property
    def _last(self):
        """(kinematics of the last force evaluation, patient fx, fy, stop torques 1, 2)."""
        q1, q2, v1, v2, pfx, pfy, st1, st2 = self._last_args
        return self._kin(q1, q2, v1, v2), pfx, pfy, st1, st2

    def _eval_store(self, t):
        self._check_consts()
        self._update_backlash(0.0)
        self.a1, self.a2 = self._accel(t, self.q1, self.q2, self.v1, self.v2)
        self._dirty = False

    def _update_backlash(self, h: float) -> None:
        """Advance the motor-link dead band by h and set the transmitted torques."""
        t1, t2 = self.tau_cmd
        b = self.backlash
        if b <= 0.0:
            self.tau_tx = (t1, t2)
            return
        half = 0.5 * b
        out = [t1, t2]
        for i, tau in ((0, t1), (1, t2)):
            side = self.bl_side[i]
            if side != 0 and tau * side >= 0.0:
                continue  # engaged and pushing into the flank (or zero): transmits tau
            if side != 0:  # torque reversed: leave the flank
                self.bl_side[i] = 0
                self.bl_v[i] = 0.0
            out[i] = 0.0
            if tau == 0.0:
                self.bl_v[i] = 0.0
                continue
            self.bl_v[i] += h * tau / self.j_rotor
            self.bl[i] += h * self.bl_v[i]
            # the motor cannot leave the gap: reaching a flank it stops there (inelastic), and
            # engages if the torque pushes into it. A motor still coasting outwards while the
            # torque already pulls back stops on the flank too (it used to pass through it).
            if self.bl[i] >= half:
                self.bl[i], self.bl_v[i] = half, 0.0
                if tau > 0.0:
                    self.bl_side[i], out[i] = 1, tau
            elif self.bl[i] <= -half:
                self.bl[i], self.bl_v[i] = -half, 0.0
                if tau < 0.0:
                    self.bl_side[i], out[i] = -1, tau
        self.tau_tx = (out[0], out[1])

    def advance(self, duration_s: float) -> None:
        """Integrate for ``duration_s`` seconds in steps of ``dt`` (rounded to whole steps)."""
        n = int(round(duration_s / self.dt))
        if self._dirty:
            self._eval_store(self.t)
        else:
            self._check_consts()  # the patient's arm mass is part of the mass matrix
        h = self.dt
        hh = 0.5 * h
        q1, q2, v1, v2, a1, a2 = self.q1, self.q2, self.v1, self.v2, self.a1, self.a2
        t0 = self.t
        accel = self._accel
        bl = self._update_backlash
        # both motors engaged on the flank they push into (or no backlash): the dead band stays
        # as it is for the whole call (tau_cmd is constant here), tau_tx = tau_cmd already
        t1, t2 = self.tau_cmd
        s1, s2 = self.bl_side
        steady = self.backlash <= 0.0 or (s1 != 0 and t1 * s1 >= 0.0 and s2 != 0 and t2 * s2 >= 0.0)
        for i in range(1, n + 1):
            w1 = v1 + hh * a1
            w2 = v2 + hh * a2
            q1 += h * w1
            q2 += h * w2
            if not steady:
                bl(h)
            a1, a2 = accel(t0 + i * h, q1, q2, v1 + h * a1, v2 + h * a2)
            v1 = w1 + hh * a1
            v2 = w2 + hh * a2
        self.q1, self.q2, self.v1, self.v2, self.a1, self.a2 = q1, q2, v1, v2, a1, a2
        self.t = t0 + n * h

    # --- measurements ------------------------------------------------------------------------
    def energy(self) -> tuple[float, float]:
        """(kinetic, potential) energy in J of robot plus the patient's arm mass on the handle."""
        k = self._kin(self.q1, self.q2, self.v1, self.v2)
        m00, m01, m11 = k[10], k[11], k[12]
        v1, v2 = self.v1, self.v2
        ke = 0.5 * (m00 * v1 * v1 + 2 * m01 * v1 * v2 + m11 * v2 * v2)
        _, _, pe_stop = self._stops(self.q1, self.q2, v1, v2, k, k[18])
        return ke, k[17] + pe_stop

    def truth(self) -> dict:
        """Ground truth of every simulated quantity (SI units)."""
        k, pfx, pfy, st1, st2 = self._last
        px, py, vx, vy, j00, j01, j10, j11, apx, apy = k[:10]
        a1, a2 = self.a1, self.a2
        ax = j00 * a1 + j01 * a2 + apx
        ay = j10 * a1 + j11 * a2 + apy
        ke, pe = self.energy()
        pat = self.patient
        out = {
            "t": self.t,
            "q": np.array([self.q1, self.q2]),
            "qd": np.array([self.v1, self.v2]),
            "qdd": np.array([a1, a2]),
            "motor_angle": np.array([self.q1 + self.bl[0], self.q2 + self.bl[1]]),
            "backlash_offset": np.array(self.bl),
            "hand_pos": np.array([px, py]),
            "hand_vel": np.array([vx, vy]),
            "hand_acc": np.array([ax, ay]),
            "patient_force": np.array([pfx, pfy]),
            # force on the handle from outside (hand: muscle force minus the arm's inertia)
            "interaction_force": self.truth_force(),
            "external_force": np.array(self.external_force),
            "tau_cmd": np.array(self.tau_cmd),
            "tau_transmitted": np.array(self.tau_tx),
            "tau_stops": np.array([st1, st2]),
            "enabled": self.enabled,
            "saturated": self.saturated,
            "energy": ke + pe,
            "kinetic_energy": ke,
            "potential_energy": pe,
            "imu_accel_bias": np.array(self._accel_bias),
            "mass_matrix": np.array([[k[10], k[11]], [k[11], k[12]]]),
        }
        if pat is not None:
            out["target"] = None if pat.target is None else np.array(pat.target)
            out["intended_pos"] = np.array(pat.intention(self.t)[:2])
            out["emg_envelope"] = np.array(pat.emg)
            out["patient_in_spasm"] = pat.in_spasm
        return out

    def _imu_kinematics(self):
        """Specific force (radial x, tangential y, z) and rate of each IMU body, noise-free."""
        r = self.cfg.robot.imu_radius
        q1, q2, v1, v2, a1, a2 = self.q1, self.q2, self.v1, self.v2, self.a1, self.a2
        gz = G if self.gravity == 0.0 else 0.0  # table-top: gravity along -z reads +g on z
        gp = self.gravity  # vertical plane: gravity along -y
        if self.fivebar:
            bodies = ((q1, v1, a1, 0.0, 0.0), (q2, v2, a2, 0.0, 0.0))
        else:
            # IMU 2 on link 2 at imu_radius from the elbow; elbow acceleration added
            l1 = self.l1
            c1, s1 = math.cos(q1), math.sin(q1)
            aex = -l1 * s1 * a1 - l1 * c1 * v1 * v1
            aey = l1 * c1 * a1 - l1 * s1 * v1 * v1
            bodies = ((q1, v1, a1, 0.0, 0.0), (q1 + q2, v1 + v2, a1 + a2, aex, aey))
        out = []
        for phi, w, al, bx, by in bodies:
            c, s = math.cos(phi), math.sin(phi)
            # body-frame components of the base-point acceleration and of -g
            rad = bx * c + by * s - r * w * w + gp * s
            tan = -bx * s + by * c + r * al + gp * c
            out.append((rad, tan, gz, w))
        return out

    def sensors(self) -> SensorSample:
        """What the board measures now: quantised encoders, noisy biased IMUs, currents, ...

        Encoders count the motor shaft (link angle plus backlash offset), rounded to the
        nearest count: joint angle = counts 2 pi / (cpr N). IMU axes per body: x radial
        (outward along the link), y tangential (increasing angle), z out of the plane;
        accelerometers read specific force (a - g) plus power-on bias, bias random walk and
        white noise, clipped at accel_range; gyro z = body rate + noise.
        """
        (c1, c2, a0, a1, a2, a3, a4, a5, g0, g1, g2, g3, g4, g5, i1, i2, f1, f2, e1, e2,
         status) = self.sensor_values()  # fmt: skip
        return SensorSample(
            encoder_counts=np.array((c1, c2), dtype=np.int32),
            imu_accel=np.array((a0, a1, a2, a3, a4, a5), dtype=np.float32),
            imu_gyro=np.array((g0, g1, g2, g3, g4, g5), dtype=np.float32),
            motor_current=np.array((i1, i2), dtype=np.float32),
            force_sensor=np.array((f1, f2), dtype=np.float32) if self._has_force else _ZERO2,
            emg=np.array((e1, e2), dtype=np.float32) if self._has_emg else _ZERO2,
            status=status,
            faults=0,
            t=self.t,
        )

    def sensor_values(self) -> tuple:
        """:meth:`sensors` as one flat tuple of Python numbers, no arrays (the emulator's
        per-tick path): ``(count1, count2, accel x6, gyro x6, current x2, force x2, emg x2,
        status)``; the floats are float64 (the wire rounds them to float32, as the arrays do).
        Draws the same noise, in the same order, as :meth:`sensors`."""
        sc = self._sc
        scale = self._count_scale
        bl = self.bl
        q1, q2 = self.q1, self.q2
        c1 = round((q1 + bl[0]) * scale)
        c2 = round((q2 + bl[1]) * scale)
        w = self._noise_w
        i = self._noise_i
        nz = self._noise
        if i + w > len(nz):
            nz = self._noise = self._rng.standard_normal(64 * w).tolist()
            i = 0
        self._noise_i = i + w
        (n0, n1, n2, n3, n4, n5, n6, n7, n8, n9, n10, n11, n12, n13, n14, n15,
         b0, b1, b2, b3, b4, b5) = nz[i : i + 22]  # fmt: skip
        t = self.t
        dt_b = t - self._bias_t
        bias = self._accel_bias
        walk = sc.accel_bias_walk
        if dt_b > 0 and walk > 0:
            k = walk * math.sqrt(dt_b)
            bias[0] += k * b0
            bias[1] += k * b1
            bias[2] += k * b2
            bias[3] += k * b3
            bias[4] += k * b4
            bias[5] += k * b5
        self._bias_t = t
        # IMU kinematics: specific force (radial x, tangential y, z) and rate of each body
        v1, v2, a1, a2 = self.v1, self.v2, self.a1, self.a2
        r = self._imu_r
        gz = G if self.gravity == 0.0 else 0.0  # table-top: gravity along -z reads +g on z
        gp = self.gravity  # vertical plane: gravity along -y
        if self.fivebar:
            p1, w1, al1, bx1, by1 = q1, v1, a1, 0.0, 0.0
            p2, w2, al2, bx2, by2 = q2, v2, a2, 0.0, 0.0
        else:
            # IMU 2 on link 2 at imu_radius from the elbow; elbow acceleration added
            l1 = self.l1
            cc, ss = _cos(q1), _sin(q1)
            p1, w1, al1, bx1, by1 = q1, v1, a1, 0.0, 0.0
            p2, w2, al2 = q1 + q2, v1 + v2, a1 + a2
            bx2 = -l1 * ss * a1 - l1 * cc * v1 * v1
            by2 = l1 * cc * a1 - l1 * ss * v1 * v1
        cc, ss = _cos(p1), _sin(p1)
        r1 = bx1 * cc + by1 * ss - r * w1 * w1 + gp * ss
        t1 = -bx1 * ss + by1 * cc + r * al1 + gp * cc
        cc, ss = _cos(p2), _sin(p2)
        r2 = bx2 * cc + by2 * ss - r * w2 * w2 + gp * ss
        t2 = -bx2 * ss + by2 * cc + r * al2 + gp * cc
        an = sc.accel_noise
        acc = [
            r1 + bias[0] + an * n0,
            t1 + bias[1] + an * n1,
            gz + bias[2] + an * n2,
            r2 + bias[3] + an * n3,
            t2 + bias[4] + an * n4,
            gz + bias[5] + an * n5,
        ]
        lim = sc.accel_range
        if max(acc) > lim or min(acc) < -lim:
            acc = [lim if x > lim else (-lim if x < -lim else x) for x in acc]
        gn = sc.gyro_noise
        cn = self._current_noise
        if self.enabled:
            kt = self._kt_joint
            tc1, tc2 = self.tau_cmd
            i1 = tc1 / kt + cn * n12
            i2 = tc2 / kt + cn * n13
        else:
            i1 = cn * n12
            i2 = cn * n13
        if self._has_force:
            fx, fy = self._truth_force_xy()
            f1 = fx + sc.force_noise * n14
            f2 = fy + sc.force_noise * n15
        else:
            f1 = f2 = 0.0
        if self._has_emg:
            pat = self.patient
            env = pat.emg if pat is not None else (0.0, 0.0)
            en = sc.emg_rest_noise
            e1 = abs(env[0] + en * nz[i + 22])
            e2 = abs(env[1] + en * nz[i + 23])
        else:
            e1 = e2 = 0.0
        status = 1 if self.enabled else 0  # SimStatus bits as plain ints
        if self.saturated:
            status |= 2
        la = self._last_args
        if la[6] != 0.0 or la[7] != 0.0:
            status |= 4
        if self.backlash > 0 and (self.bl_side[0] == 0 or self.bl_side[1] == 0):
            status |= 8
        return (c1, c2, acc[0], acc[1], acc[2], acc[3], acc[4], acc[5],
                gn * n6, gn * n7, gn * n8 + w1, gn * n9, gn * n10, gn * n11 + w2,
                i1, i2, f1, f2, e1, e2, status)  # fmt: skip

    def _truth_force_xy(self) -> tuple[float, float]:
        q1, q2, v1, v2, pfx, pfy, _, _ = self._last_args
        k = self._kin(q1, q2, v1, v2)
        j00, j01, j10, j11, apx, apy = k[4], k[5], k[6], k[7], k[8], k[9]
        mp = self.patient.mass if self.patient is not None else 0.0
        ax = j00 * self.a1 + j01 * self.a2 + apx
        ay = j10 * self.a1 + j11 * self.a2 + apy
        ex, ey = self.external_force
        return pfx + ex - mp * ax, pfy + ey - mp * ay

    def truth_force(self) -> np.ndarray:
        """Force the hand exerts on the handle now (N): patient force minus arm inertia."""
        return np.array(self._truth_force_xy())
