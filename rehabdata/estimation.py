"""Encoder + IMU Kalman fusion per joint, and handle velocity/acceleration through the Jacobians.

Model (one joint, state ``x = [theta, omega, alpha, b]``: angle, velocity, acceleration, and the
bias of the tangential accelerometer):

    x_k+1 = F(dt) x_k + w,   F = [[1, dt, dt^2/2, 0], [0, 1, dt, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    z_k   = H x_k + v,       H = [[1, 0, 0, 0],          encoder angle
                                  [0, 0, r, 1]]          IMU tangential acceleration r*alpha + b

Process noise: continuous white jerk of spectral density ``jerk_psd`` on the (theta, omega,
alpha) chain (Bar-Shalom, Li & Kirubarajan, *Estimation with Applications to Tracking and
Navigation*, 2001, sec. 6.2.3; ``filterpy.common.Q_continuous_white_noise(3, dt, q)``), plus a
random walk of the bias with ``accel_bias_walk^2 * dt``. Measurement noise: encoder
``q_enc^2 / 12 + b^2 / 12`` with ``q_enc = 2 pi / (cpr * gear)`` (uniform quantisation error,
Widrow & Kollar, *Quantization Noise*, 2008, ch. 4) and the gearbox backlash ``b``: the encoder
counts the motor shaft, the state (and the IMU) is the link, and the motor sits anywhere in the
dead band ``[-b/2, b/2]`` around it (uniform, variance ``b^2 / 12``; a stiff controller makes it
chatter there at tens of Hz while the link stands still); accelerometer white noise
``accel_noise^2``.

Two paths compute the same filter:

* the full filter, ``filterpy.kalman.KalmanFilter`` with the true ``dt`` (start-up, a missing
  measurement, a period further than ``dt_tolerance`` from nominal, a gated outlier);
* the steady-state fast path: the constant gain ``K = P H^T (H P H^T + R)^-1`` where ``P`` solves
  the discrete algebraic Riccati equation ``P = F P F^T - F P H^T (H P H^T + R)^-1 H P F^T + Q``
  (``scipy.linalg.solve_discrete_are``), written out in plain floats. The filter returns to it
  once every element of the full filter's gain is back within ``GAIN_RTOL`` (1 %) of it.

Innovation gating: the normalised innovation squared ``NIS = y^T S^-1 y`` is chi-square with 2
degrees of freedom for a consistent filter; above the ``gate_probability`` quantile the step goes
to the full filter, which tests each measurement alone (1 degree of freedom) and drops the ones
that fail. :class:`InnovationStats` keeps the counts and the NIS mean (2 when well tuned).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

# filterpy and scipy are imported where a filter is built, not at module import: the CLI loads
# this module for argument parsing and must start fast.
from rehabdata.config import Config

#: the fast path takes over again once every element of the full filter's gain is within this
#: fraction of the steady-state gain (a few steps after one missed sample at 250 Hz; the slow
#: bias row of the gain would take thousands of steps to reach 0.1 %, for no visible benefit)
GAIN_RTOL = 1e-2
#: after this many consecutive rejections of one measurement the filter trusts it again
MAX_REJECTED_RUN = 5
SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class JointNoise:
    """Noise model of one joint's filter (SI units)."""

    encoder_step: float  # rad per count, joint side
    imu_radius: float  # m
    accel_noise: float  # m/s^2, per sample
    accel_bias: float  # m/s^2, power-on standard deviation
    accel_bias_walk: float  # m/s^2/sqrt(s)
    jerk_psd: float  # rad^2/s^5
    backlash: float = 0.0  # rad, joint side: motor-to-link dead band the encoder sees

    @property
    def encoder_var(self) -> float:
        """Encoder angle noise about the link: quantisation q^2 / 12 plus backlash b^2 / 12."""
        return (self.encoder_step**2 + self.backlash**2) / 12.0

    @classmethod
    def from_config(cls, cfg: Config) -> JointNoise:
        r, s, e = cfg.robot, cfg.sensors, cfg.estimator
        return cls(
            encoder_step=encoder_step(r.encoder_cpr, r.gear_ratio),
            imu_radius=r.imu_radius,
            accel_noise=max(s.accel_noise, 1e-6),
            accel_bias=max(s.accel_bias, 1e-6),
            accel_bias_walk=s.accel_bias_walk,
            jerk_psd=e.jerk_psd,
            backlash=math.radians(r.backlash_deg),
        )


def encoder_step(cpr: int, gear_ratio: float) -> float:
    """Joint angle of one encoder count: q = 2 pi / (cpr * gear)."""
    return 2.0 * math.pi / (cpr * gear_ratio)


def transition(dt: float) -> np.ndarray:
    """F(dt) of the constant-acceleration model with a constant bias."""
    return np.array(
        [[1.0, dt, 0.5 * dt * dt, 0.0], [0.0, 1.0, dt, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]]
    )


def measurement_matrix(imu_radius: float) -> np.ndarray:
    """H: encoder angle, and tangential acceleration r*alpha + b."""
    return np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, imu_radius, 1.0]])


def process_noise(dt: float, noise: JointNoise) -> np.ndarray:
    """Q(dt): continuous white jerk on (theta, omega, alpha), random-walk bias."""
    q = np.zeros((4, 4))
    from filterpy.common import Q_continuous_white_noise

    q[:3, :3] = Q_continuous_white_noise(dim=3, dt=dt, spectral_density=noise.jerk_psd)
    q[3, 3] = noise.accel_bias_walk**2 * dt
    return q


def measurement_noise(noise: JointNoise) -> np.ndarray:
    """R = diag((q_enc^2 + b^2) / 12, accel_noise^2)."""
    return np.diag([noise.encoder_var, noise.accel_noise**2])


@dataclass(frozen=True)
class SteadyState:
    """The steady-state solution at one period: prior/posterior covariance, gain, S."""

    dt: float
    P_prior: np.ndarray
    P_post: np.ndarray
    K: np.ndarray  # (4, 2)
    S: np.ndarray  # (2, 2)


def steady_state(dt: float, noise: JointNoise) -> SteadyState:
    """Solve the filtering DARE for the prior covariance and derive gain and posterior."""
    F, H = transition(dt), measurement_matrix(noise.imu_radius)
    Q, R = process_noise(dt, noise), measurement_noise(noise)
    from scipy.linalg import solve_discrete_are

    P = solve_discrete_are(F.T, H.T, Q, R)
    P = 0.5 * (P + P.T)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    I_KH = np.eye(4) - K @ H
    P_post = I_KH @ P @ I_KH.T + K @ R @ K.T  # Joseph form, as filterpy
    return SteadyState(dt, P, P_post, K, S)


class InnovationStats:
    """Running innovation statistics of one joint's filter."""

    __slots__ = (
        "steps",
        "fast_steps",
        "full_steps",
        "gated",
        "rejected_angle",
        "rejected_accel",
        "nis_sum",
        "nis_last",
        "nis_max",
        "nis_n",
        "recoveries",
    )

    def __init__(self) -> None:
        self.steps = self.fast_steps = self.full_steps = 0
        self.gated = self.rejected_angle = self.rejected_accel = 0
        self.nis_sum = self.nis_last = self.nis_max = 0.0
        self.recoveries = self.nis_n = 0

    def to_dict(self) -> dict:
        n = max(self.nis_n, 1)
        return {
            "steps": self.steps,
            "fast_steps": self.fast_steps,
            "full_steps": self.full_steps,
            "gated": self.gated,
            "rejected_angle": self.rejected_angle,
            "rejected_accel": self.rejected_accel,
            "nis_mean": float(self.nis_sum / n),
            "nis_expected": 2.0,
            "nis_max": float(self.nis_max),
            "recoveries": self.recoveries,
        }


class JointKalman:
    """Encoder + IMU Kalman filter of one joint, with the steady-state fast path.

    ``step(dt, angle, accel)`` takes the time since the previous sample and the two measurements
    (``nan`` for a missing one). The estimate is in ``theta, omega, alpha, bias``; ``nis`` is the
    last normalised innovation squared; ``fast`` says whether the last step took the fast path.
    """

    def __init__(
        self,
        noise: JointNoise,
        nominal_dt: float,
        *,
        gate_probability: float = 0.9999,
        dt_tolerance: float = 0.10,
        use_steady_state: bool = True,
        theta0: float = 0.0,
        P0: np.ndarray | None = None,
    ) -> None:
        self.noise = noise
        self.nominal_dt = float(nominal_dt)
        self.dt_tolerance = float(dt_tolerance)
        self.use_steady_state = use_steady_state
        from filterpy.kalman import KalmanFilter
        from scipy.stats import chi2

        self.gate2 = float(chi2.ppf(gate_probability, 2))
        self.gate1 = float(chi2.ppf(gate_probability, 1))
        self.stats = InnovationStats()
        self._H = measurement_matrix(noise.imu_radius)
        self._R = measurement_noise(noise)
        self.ss = steady_state(self.nominal_dt, noise)
        dt = self.nominal_dt
        self._F = transition(dt)
        self._Q = process_noise(dt, noise)
        self._K_abs = np.abs(self.ss.K)
        self._fq = {dt: (self._F, self._Q)}  # (F, Q) of each dt the full filter has seen
        self._r00, self._r11 = float(self._R[0, 0]), float(self._R[1, 1])
        # plain-float constants of the fast path
        self._dt, self._hdt2, self._r = dt, 0.5 * dt * dt, noise.imu_radius
        K = self.ss.K
        (self._k00, self._k01), (self._k10, self._k11) = K[0], K[1]
        (self._k20, self._k21), (self._k30, self._k31) = K[2], K[3]
        Si = np.linalg.inv(self.ss.S)
        self._si00, self._si01, self._si11 = float(Si[0, 0]), float(Si[0, 1]), float(Si[1, 1])
        self.kf = KalmanFilter(dim_x=4, dim_z=2)
        self.kf.H = self._H.copy()
        self.kf.R = self._R.copy()
        self.reset(theta0, P0=P0)

    # --- state -------------------------------------------------------------------------------
    def reset(self, theta0: float = 0.0, bias0: float = 0.0, P0: np.ndarray | None = None) -> None:
        """Start again at rest at ``theta0`` with accelerometer bias ``bias0``.

        The default covariance ``P0`` is the steady-state posterior widened by a few encoder
        counts of angle, 3 rad/s of velocity and 30 rad/s^2 of acceleration, and it keeps the
        steady-state bias variance: the bias is measured at rest during zeroing
        (:func:`rest_bias`), so the slow bias mode need not converge from the power-on spread
        (which takes about a minute at 250 Hz). Pass ``P0`` to start from anything else.
        """
        n = self.noise
        if P0 is None:
            P0 = self.ss.P_post + np.diag([(4 * n.encoder_step) ** 2, 10.0, 1000.0, 0.0])
        self.P0 = np.array(P0, dtype=float)
        self._rejected_run = [0, 0]
        self.theta, self.omega, self.alpha, self.bias = float(theta0), 0.0, 0.0, float(bias0)
        self.kf.x = np.array([[self.theta], [0.0], [0.0], [self.bias]])
        self.kf.P = np.array(P0, dtype=float)
        self.fast = False
        self._full = True
        self.nis = 0.0

    def start_steady(self, x: np.ndarray | None = None) -> None:
        """Jump straight to the steady-state covariance (and optionally a state)."""
        if x is not None:
            self.theta, self.omega, self.alpha, self.bias = (float(v) for v in np.ravel(x))
        self.kf.P = self.ss.P_post.copy()
        self._full = not self.use_steady_state

    @property
    def x(self) -> np.ndarray:
        return np.array([self.theta, self.omega, self.alpha, self.bias])

    @property
    def P(self) -> np.ndarray:
        """Posterior covariance (the steady-state one while on the fast path)."""
        return self.ss.P_post.copy() if not self._full else self.kf.P.copy()

    def predicted(self, ahead: float) -> tuple[float, float, float]:
        """Angle, velocity, acceleration extrapolated ``ahead`` seconds (state unchanged)."""
        a = self.alpha
        return (
            self.theta + self.omega * ahead + 0.5 * a * ahead * ahead,
            self.omega + a * ahead,
            a,
        )

    # --- the filter ----------------------------------------------------------------------------
    def step(self, dt: float, angle: float, accel: float) -> None:
        """One predict + update with the sample ``dt`` seconds after the previous one."""
        st = self.stats
        st.steps += 1
        if (
            not self._full
            and abs(dt - self._dt) <= self.dt_tolerance * self._dt
            and angle - angle == 0.0  # finite (NaN: missing)
            and accel - accel == 0.0
        ):
            # fast path: fixed gain, plain floats
            d = self._dt
            al = self.alpha
            p0 = self.theta + self.omega * d + al * self._hdt2
            p1 = self.omega + al * d
            p3 = self.bias
            y0 = angle - p0
            y1 = accel - (self._r * al + p3)
            nis = y0 * y0 * self._si00 + 2.0 * y0 * y1 * self._si01 + y1 * y1 * self._si11
            if nis <= self.gate2:
                self.theta = p0 + self._k00 * y0 + self._k01 * y1
                self.omega = p1 + self._k10 * y0 + self._k11 * y1
                self.alpha = al + self._k20 * y0 + self._k21 * y1
                self.bias = p3 + self._k30 * y0 + self._k31 * y1
                self.nis = nis
                st.fast_steps += 1
                st.nis_n += 1
                st.nis_sum += nis
                st.nis_last = nis
                if nis > st.nis_max:
                    st.nis_max = nis
                self.fast = True
                return
            # an outlier: hand over to the full filter from the steady-state covariance
            self.kf.P = self.ss.P_post.copy()
            self._full = True
        self._full_step(dt, angle, accel)

    def _full_step(self, dt: float, angle: float, accel: float) -> None:
        st, kf = self.stats, self.kf
        st.full_steps += 1
        self.fast = False
        nominal = abs(dt - self._dt) <= self.dt_tolerance * self._dt
        FQ = self._fq.get(dt)
        if FQ is None:  # board times are whole microseconds: a few dts recur, keep them
            if len(self._fq) >= 64:
                self._fq.clear()
                self._fq[self._dt] = (self._F, self._Q)
            FQ = self._fq[dt] = (transition(dt), process_noise(dt, self.noise))
        kf.x = np.array([[self.theta], [self.omega], [self.alpha], [self.bias]])
        kf.predict(F=FQ[0], Q=FQ[1])
        # the innovation and its covariance in plain floats: H = [[1, 0, 0, 0], [0, 0, r, 1]]
        x, P, r = kf.x, kf.P, self._r
        y = (angle - float(x[0, 0]), accel - (r * float(x[2, 0]) + float(x[3, 0])))
        p02, p03, p22, p23 = float(P[0, 2]), float(P[0, 3]), float(P[2, 2]), float(P[2, 3])
        s00 = float(P[0, 0]) + self._r00
        s01 = r * p02 + p03
        s11 = r * r * p22 + 2.0 * r * p23 + float(P[3, 3]) + self._r11
        sdiag = (s00, s11)
        have = [angle - angle == 0.0, accel - accel == 0.0]  # finite (NaN: missing)
        use = list(have)
        nis = 0.0
        if have[0] and have[1]:
            det = s00 * s11 - s01 * s01
            nis = (y[0] * y[0] * s11 - 2.0 * y[0] * y[1] * s01 + y[1] * y[1] * s00) / det
            if nis > self.gate2:
                st.gated += 1
                e = (y[0] * y[0] / s00, y[1] * y[1] / s11)
                for i in range(2):
                    if e[i] > self.gate1:
                        use[i] = False
                if use[0] and use[1]:  # jointly unlikely, each alone plausible: drop the larger
                    use[0 if e[0] >= e[1] else 1] = False
        elif have[0] or have[1]:
            i = 0 if have[0] else 1
            nis = y[i] * y[i] / sdiag[i]
            if nis > self.gate1:
                st.gated += 1
                use[i] = False
        for i in range(2):
            if have[i] and not use[i]:
                if i == 0:
                    st.rejected_angle += 1
                else:
                    st.rejected_accel += 1
                self._rejected_run[i] += 1
                if self._rejected_run[i] >= MAX_REJECTED_RUN:
                    # the model, not the sensor, is wrong: widen the covariance and take it
                    st.recoveries += 1
                    kf.P = kf.P + self.P0
                    if i == 0:
                        kf.x[0, 0] = angle
                    use[i] = True
                    self._rejected_run[i] = 0
            else:
                self._rejected_run[i] = 0
        both = use[0] and use[1]
        if both:
            kf.update(np.array([[angle], [accel]]))
        elif use[0] or use[1]:
            i = 0 if use[0] else 1
            kf.update(
                np.array([[angle if i == 0 else accel]]),
                R=self._R[i : i + 1, i : i + 1],
                H=self._H[i : i + 1],
            )
        x = kf.x
        self.theta, self.omega = float(x[0, 0]), float(x[1, 0])
        self.alpha, self.bias = float(x[2, 0]), float(x[3, 0])
        self.nis = nis
        st.nis_last = nis
        if both:  # the consistency statistic counts accepted joint updates only
            st.nis_n += 1
            st.nis_sum += nis
            st.nis_max = max(st.nis_max, nis)
        if (
            self.use_steady_state
            and nominal
            and both
            and bool((np.abs(kf.K - self.ss.K) <= GAIN_RTOL * self._K_abs).all())
        ):
            self._full = False


def rest_bias(tangential_accel: np.ndarray) -> float:
    """Accelerometer bias from samples taken at rest (joint acceleration zero): their mean.

    Its standard error is ``accel_noise / sqrt(n)``: 50 samples at 0.05 m/s^2 give 0.007 m/s^2,
    about the steady-state bias spread of the filter.
    """
    a = np.asarray(tangential_accel, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.mean(a)) if a.size else 0.0


def link2_tangential(tan2: float, q2: float, qd1: float, qdd1: float, l1: float) -> float:
    """Serial 2R: the part ``r phi2_dd + b2`` of the link-2 IMU's tangential reading.

    The IMU point is ``E + r u(phi2)`` with the elbow ``E = l1 u(theta1)``; the elbow's
    acceleration ``l1 (theta1_dd u_perp(theta1) - theta1_d^2 u(theta1))`` has the component
    ``l1 (theta1_dd cos theta2 + theta1_d^2 sin theta2)`` along the link-2 tangent, removed here.
    """
    return tan2 - l1 * (qdd1 * math.cos(q2) + qd1 * qd1 * math.sin(q2))


class JointEstimator:
    """The two joints' filters for the configured robot, fed with raw encoder angles and the
    tangential accelerometer readings (``imu_accel[3 * i + imu_axis]``).

    Five-bar: each IMU rides a proximal link about the base pivot, so its tangential reading is
    ``r theta_i_dd + b_i`` and each joint has its own filter.

    Serial 2R: IMU 1 reads ``r theta1_dd + b1``; IMU 2 rides link 2, whose absolute angle is
    ``phi2 = theta1 + theta2``, and reads ``r phi2_dd + l1 (theta1_dd cos theta2 + theta1_d^2
    sin theta2) + b2`` (the elbow's acceleration in the link-2 frame). The second filter therefore
    estimates ``phi2`` from the encoder sum (quantisation and backlash variance doubled) and the
    IMU reading minus the elbow term (from the first filter); the joint estimates are the
    differences. On the
    vertical mount both readings also contain ``g cos(phi)``, which is subtracted.

    After :meth:`step`: ``q1, q2, qd1, qd2, qdd1, qdd2, bias1, bias2, nis1, nis2``.
    """

    def __init__(self, cfg: Config, rate_hz: float | None = None) -> None:
        rate = float(rate_hz or cfg.control.rate_hz)
        self.nominal_dt = 1.0 / rate
        self.noise = JointNoise.from_config(cfg)
        self.serial = cfg.robot.model == "serial2r"
        self.l1 = cfg.robot.l1
        self.g = 9.80665 if self.serial and cfg.robot.mount == "vertical" else 0.0
        e = cfg.estimator
        noise2 = self.noise
        if self.serial:
            n = self.noise  # phi2 from the encoder sum: both quantisations and both dead bands
            noise2 = dataclasses.replace(
                n, encoder_step=n.encoder_step * SQRT2, backlash=n.backlash * SQRT2
            )
        self.joints = [
            JointKalman(
                n,
                self.nominal_dt,
                gate_probability=e.gate_probability,
                dt_tolerance=e.dt_tolerance,
                use_steady_state=e.steady_state,
            )
            for n in (self.noise, noise2)
        ]
        self.q1 = self.q2 = self.qd1 = self.qd2 = self.qdd1 = self.qdd2 = 0.0
        self.bias1 = self.bias2 = self.nis1 = self.nis2 = 0.0

    def compensate(
        self, angle1: float, angle2: float, tan1: float, tan2: float
    ) -> tuple[float, float, float, float]:
        """Measurements of the two filters: (angle, tangential acceleration) per body."""
        if not self.serial:
            return angle1, angle2, tan1, tan2
        phi2 = angle1 + angle2
        if self.g:
            tan1 = tan1 - self.g * math.cos(angle1)
            tan2 = tan2 - self.g * math.cos(phi2)
        return angle1, phi2, tan1, tan2

    def reset(self, angles: tuple[float, float], bias: tuple[float, float] = (0.0, 0.0)) -> None:
        a1, b1, _, _ = self.compensate(angles[0], angles[1], 0.0, 0.0)
        self.joints[0].reset(a1, bias[0])
        self.joints[1].reset(b1, bias[1])
        self._publish()

    def settle(self, bias: tuple[float, float]) -> None:
        """End of the rest window: the robot stood still, so velocity and acceleration are
        zero, and the accelerometer biases are ``bias`` (:func:`rest_bias`). The angles and
        the covariances are kept: the filters converged during the window, and a
        :meth:`reset` would widen them again and run the full filter for another 20 steps."""
        for j, b in zip(self.joints, bias, strict=True):
            j.omega = j.alpha = 0.0  # (the full step builds filterpy's x from these floats)
            j.bias = float(b)
        self._publish()

    def step(self, dt: float, angle1: float, angle2: float, tan1: float, tan2: float) -> None:
        """One sample: joint angles from the encoders [rad], tangential IMU readings [m/s^2]."""
        z1, z2, t1, t2 = self.compensate(angle1, angle2, tan1, tan2)
        j1, j2 = self.joints
        j1.step(dt, z1, t1)
        if self.serial:
            t2 = link2_tangential(t2, angle2, j1.omega, j1.alpha, self.l1)
        j2.step(dt, z2, t2)
        self._publish()

    def _publish(self) -> None:
        j1, j2 = self.joints
        self.q1, self.qd1, self.qdd1 = j1.theta, j1.omega, j1.alpha
        if self.serial:
            self.q2 = j2.theta - j1.theta
            self.qd2 = j2.omega - j1.omega
            self.qdd2 = j2.alpha - j1.alpha
        else:
            self.q2, self.qd2, self.qdd2 = j2.theta, j2.omega, j2.alpha
        self.bias1, self.bias2 = j1.bias, j2.bias
        self.nis1, self.nis2 = j1.nis, j2.nis

    def predicted(self, ahead: float) -> tuple[float, float, float, float, float, float]:
        """(q1, q2, qd1, qd2, qdd1, qdd2) extrapolated ``ahead`` seconds past the last sample."""
        a, b = self.joints[0].predicted(ahead), self.joints[1].predicted(ahead)
        if self.serial:
            b = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
        return a[0], b[0], a[1], b[1], a[2], b[2]

    @property
    def fast(self) -> bool:
        return self.joints[0].fast and self.joints[1].fast

    def stats(self) -> dict:
        return {f"joint{i + 1}": j.stats.to_dict() for i, j in enumerate(self.joints)}


# --- handle kinematics in plain floats (the hot path) ------------------------------------------
class HandleKinematics:
    """Handle position, velocity ``J q_dot`` and acceleration ``J q_ddot + J_dot q_dot`` from the
    joint estimates, in plain floats (about a microsecond; the vectorised
    :mod:`rehabdata.kinematics` costs tens).

    Five-bar (shared/ROBOTS.md): with elbows ``E_i = l1 (cos th_i, sin th_i)`` the loop closure
    ``|P - E_i|^2 = l2^2`` differentiated once gives ``(P - E_i) . P_dot = (P - E_i) . E_i_dot``
    (the rows of ``J P_dot = K th_dot``) and twice
    ``(P - E_i) . P_ddot = (P - E_i) . E_i_ddot - |P_dot - E_i_dot|^2``, which contains the
    ``J_dot q_dot`` term exactly. Serial 2R: the textbook ``J`` and its time derivative.

    After :meth:`update`: ``x, y, vx, vy, ax, ay`` and the Jacobian ``j00, j01, j10, j11``
    (``p_dot = Jx q_dot``, ``tau = Jx^T F``); ``ok`` is False where the handle is undefined or
    the Jacobian singular. It keeps the joint state it was given (``q1, q2, w1, w2``) and, for
    the five-bar, the elbows ``e1x, e1y, e2x, e2y``, for the limiter (``SafetyLimiter.apply_xy``).
    """

    __slots__ = (
        "model",
        "fivebar",
        "l1",
        "l2",
        "q1",
        "q2",
        "w1",
        "w2",
        "e1x",
        "e1y",
        "e2x",
        "e2y",
        "x",
        "y",
        "vx",
        "vy",
        "ax",
        "ay",
        "j00",
        "j01",
        "j10",
        "j11",
        "ok",
    )

    def __init__(self, model: str, l1: float, l2: float) -> None:
        if model not in ("fivebar", "serial2r"):
            raise ValueError(f"unknown robot model {model!r}")
        self.model, self.l1, self.l2 = model, float(l1), float(l2)
        self.fivebar = model == "fivebar"
        #: the joint state of the last update, and (five-bar) the two elbows
        self.q1 = self.q2 = self.w1 = self.w2 = 0.0
        self.e1x = self.e1y = self.e2x = self.e2y = math.nan
        self.x = self.y = self.vx = self.vy = self.ax = self.ay = 0.0
        self.j00 = self.j01 = self.j10 = self.j11 = 0.0
        self.ok = False

    @classmethod
    def from_config(cls, cfg: Config) -> HandleKinematics:
        return cls(cfg.robot.model, cfg.robot.l1, cfg.robot.l2)

    def update(self, q1: float, q2: float, w1: float, w2: float, a1: float, a2: float) -> bool:
        self.q1, self.q2, self.w1, self.w2 = q1, q2, w1, w2
        if self.fivebar:
            return self._fivebar(q1, q2, w1, w2, a1, a2)
        return self._serial(q1, q2, w1, w2, a1, a2)

    def _serial(self, q1, q2, w1, w2, a1, a2) -> bool:
        l1, l2 = self.l1, self.l2
        c1, s1 = math.cos(q1), math.sin(q1)
        c12, s12 = math.cos(q1 + q2), math.sin(q1 + q2)
        w12, a12 = w1 + w2, a1 + a2
        self.x = l1 * c1 + l2 * c12
        self.y = l1 * s1 + l2 * s12
        self.j00 = -l1 * s1 - l2 * s12
        self.j01 = -l2 * s12
        self.j10 = l1 * c1 + l2 * c12
        self.j11 = l2 * c12
        self.vx = self.j00 * w1 + self.j01 * w2
        self.vy = self.j10 * w1 + self.j11 * w2
        self.ax = -l1 * (s1 * a1 + c1 * w1 * w1) - l2 * (s12 * a12 + c12 * w12 * w12)
        self.ay = l1 * (c1 * a1 - s1 * w1 * w1) + l2 * (c12 * a12 - s12 * w12 * w12)
        self.ok = abs(math.sin(q2)) > 1e-9
        return self.ok

    def _fivebar(self, q1, q2, w1, w2, a1, a2) -> bool:
        l1, l2 = self.l1, self.l2
        c1, s1, c2, s2 = math.cos(q1), math.sin(q1), math.cos(q2), math.sin(q2)
        e1x, e1y, e2x, e2y = l1 * c1, l1 * s1, l1 * c2, l1 * s2
        self.e1x, self.e1y, self.e2x, self.e2y = e1x, e1y, e2x, e2y
        cx, cy = e1x - e2x, e1y - e2y
        d2 = cx * cx + cy * cy
        h2 = l2 * l2 - 0.25 * d2
        if d2 <= 0.0 or h2 < 0.0:
            self.ok = False
            return False
        d = math.sqrt(d2)
        h = math.sqrt(h2)
        # handle on the far side of the elbow chord (the branch of rehabdata.kinematics.FiveBar)
        x = 0.5 * (e1x + e2x) + h * cy / d
        y = 0.5 * (e1y + e2y) - h * cx / d
        self.x, self.y = x, y
        # rows of J (P - E_i); K diagonal
        r1x, r1y, r2x, r2y = x - e1x, y - e1y, x - e2x, y - e2y
        det = r1x * r2y - r1y * r2x
        if abs(det) < 1e-15:
            self.ok = False
            return False
        # E_i_dot = l1 w_i (-s_i, c_i);  K_ii = (P - E_i) . l1 (-s_i, c_i)
        k1 = l1 * (-r1x * s1 + r1y * c1)
        k2 = l1 * (-r2x * s2 + r2y * c2)
        inv00, inv01, inv10, inv11 = r2y / det, -r1y / det, -r2x / det, r1x / det
        self.j00, self.j01 = inv00 * k1, inv01 * k2
        self.j10, self.j11 = inv10 * k1, inv11 * k2
        vx = self.j00 * w1 + self.j01 * w2
        vy = self.j10 * w1 + self.j11 * w2
        self.vx, self.vy = vx, vy
        # second derivative of the loop closure
        ed1x, ed1y = -e1y * w1, e1x * w1
        ed2x, ed2y = -e2y * w2, e2x * w2
        edd1x, edd1y = -e1y * a1 - e1x * w1 * w1, e1x * a1 - e1y * w1 * w1
        edd2x, edd2y = -e2y * a2 - e2x * w2 * w2, e2x * a2 - e2y * w2 * w2
        u1x, u1y, u2x, u2y = vx - ed1x, vy - ed1y, vx - ed2x, vy - ed2y
        b1 = r1x * edd1x + r1y * edd1y - (u1x * u1x + u1y * u1y)
        b2 = r2x * edd2x + r2y * edd2y - (u2x * u2x + u2y * u2y)
        self.ax = inv00 * b1 + inv01 * b2
        self.ay = inv10 * b1 + inv11 * b2
        self.ok = True
        return True
