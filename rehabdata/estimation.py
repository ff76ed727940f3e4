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

* the full filter with the true ``dt`` (start-up, a missing measurement, a period further than
  ``dt_tolerance`` from nominal, a gated outlier), from the steady-state covariance when it
  takes over from the fast path. Its engine is ``filterpy.kalman.KalmanFilter``
  (``estimator.full_filter = "filterpy"``), or by default the same predict and update written
  out in plain floats for this model (``"floats"``): filterpy's NumPy calls on 4 x 4 matrices
  cost about 18 us per joint and step (28 us with the conversions around them), the floats
  5 us (``rehab bench estimator``), and the loop runs the full filter for about 12 steps
  after each lost sample. The tests hold the floats to filterpy to 1e-9;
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
#: after this many consecutive rejections of one measurement (encoder, IMU) the filter trusts
#: it again. The encoder's is 2: a glitch is one sample, while a motion the model missed (an
#: impact, a spasm's onset) goes on, and each sample rejected is one the filter runs blind
#: (with 5, 230 counts past a hard stop)
MAX_REJECTED_RUN = (2, 5)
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


#: the ten distinct elements of a symmetric 4 x 4 covariance, in the order the float engine keeps
#: them: (0,0) (0,1) (0,2) (0,3) (1,1) (1,2) (1,3) (2,2) (2,3) (3,3)
_SYM = ((0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3))
#: the full filter's engines: "floats" (the covariance in plain floats, the real-time loop's) and
#: "filterpy" (``filterpy.kalman.KalmanFilter``, the reference the floats are tested against)
ENGINES = ("floats", "filterpy")


def _sym10(P: np.ndarray) -> list[float]:
    """The ten distinct elements of a symmetric 4 x 4 matrix (its upper triangle, ``_SYM``)."""
    P = np.asarray(P, dtype=float)
    return [float(0.5 * (P[i, j] + P[j, i])) for i, j in _SYM]


def _full4(p: list[float]) -> np.ndarray:
    """The symmetric 4 x 4 matrix of the ten elements ``p`` (``_SYM`` order)."""
    P = np.empty((4, 4))
    for (i, j), v in zip(_SYM, p, strict=True):
        P[i, j] = P[j, i] = v
    return P


class JointKalman:
    """Encoder + IMU Kalman filter of one joint, with the steady-state fast path.

    ``step(dt, angle, accel)`` takes the time since the previous sample and the two measurements
    (``nan`` for a missing one). The estimate is in ``theta, omega, alpha, bias``; ``nis`` is the
    last normalised innovation squared; ``fast`` says whether the last step took the fast path.

    The full filter is one of two engines computing the same equations (``engine``):
    ``"filterpy"`` is ``filterpy.kalman.KalmanFilter``'s predict and update; ``"floats"`` (the
    default) writes them out for this model in plain floats on the ten distinct covariance
    elements, 3 to 5 times faster (see the module docstring), because the real-time loop runs
    it after every missed sample (tests/core/test_estimation.py holds it to filterpy to 1e-9
    on the same inputs).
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
        engine: str = "floats",
    ) -> None:
        if engine not in ENGINES:
            raise ValueError(f"unknown Kalman engine {engine!r}: one of {', '.join(ENGINES)}")
        self.noise = noise
        self.nominal_dt = float(nominal_dt)
        self.dt_tolerance = float(dt_tolerance)
        self.use_steady_state = use_steady_state
        self.engine = engine
        from scipy.stats import chi2

        self.gate2 = float(chi2.ppf(gate_probability, 2))
        self.gate1 = float(chi2.ppf(gate_probability, 1))
        self.stats = InnovationStats()
        self._H = measurement_matrix(noise.imu_radius)
        self._R = measurement_noise(noise)
        self.ss = steady_state(self.nominal_dt, noise)
        dt = self.nominal_dt
        self._fq: dict[float, tuple] = {}  # F, Q and Q's floats of each dt the full filter saw
        self._ss_post = _sym10(self.ss.P_post)
        self._r00, self._r11 = float(self._R[0, 0]), float(self._R[1, 1])
        # plain-float constants of the fast path
        self._dt, self._hdt2, self._r = dt, 0.5 * dt * dt, noise.imu_radius
        K = self.ss.K
        self._ss_k = [float(v) for v in K.ravel()]  # row by row: k00 k01 k10 k11 ...
        self._ss_k_tol = [GAIN_RTOL * abs(v) for v in self._ss_k]
        (self._k00, self._k01), (self._k10, self._k11) = K[0], K[1]
        (self._k20, self._k21), (self._k30, self._k31) = K[2], K[3]
        Si = np.linalg.inv(self.ss.S)
        self._si00, self._si01, self._si11 = float(Si[0, 0]), float(Si[0, 1]), float(Si[1, 1])
        self.kf = None
        if engine == "filterpy":
            from filterpy.kalman import KalmanFilter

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
        self._p0 = _sym10(self.P0)
        # the same widening without the bias' terms (indices 3, 6, 8, 9 of _sym10), for the
        # recovery from a run of rejections: a wider bias takes minutes to narrow again
        self._p0_motion = [0.0 if n in (3, 6, 8, 9) else v for n, v in enumerate(self._p0)]
        self._rejected_run = [0, 0]
        self._rejected_angle = math.nan  # the last encoder angle the gate rejected
        self.theta, self.omega, self.alpha, self.bias = float(theta0), 0.0, 0.0, float(bias0)
        self._p = list(self._p0)
        self.fast = False
        self._full = True
        self.nis = 0.0

    def start_steady(self, x: np.ndarray | None = None) -> None:
        """Jump straight to the steady-state covariance (and optionally a state)."""
        if x is not None:
            self.theta, self.omega, self.alpha, self.bias = (float(v) for v in np.ravel(x))
        self._p = list(self._ss_post)
        self._full = not self.use_steady_state

    @property
    def x(self) -> np.ndarray:
        return np.array([self.theta, self.omega, self.alpha, self.bias])

    @property
    def P(self) -> np.ndarray:
        """Posterior covariance (the steady-state one while on the fast path)."""
        return _full4(self._ss_post if not self._full else self._p)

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
        if not self._full:
            if (
                abs(dt - self._dt) <= self.dt_tolerance * self._dt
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
            # an outlier, a missing measurement or an odd dt: the full filter takes over from
            # the steady-state covariance until its gain is back at the fixed one
            self._p = list(self._ss_post)
            self._full = True
        self._full_step(dt, angle, accel)

    def _transition(self, dt: float) -> tuple:
        """F(dt), Q(dt) and Q's distinct elements as floats, cached: board times are whole
        microseconds, so a few dts recur."""
        fq = self._fq.get(dt)
        if fq is None:
            if len(self._fq) >= 64:
                self._fq.clear()
            F, Q = transition(dt), process_noise(dt, self.noise)
            fq = self._fq[dt] = (F, Q, _sym10(Q))
        return fq

    def _full_step(self, dt: float, angle: float, accel: float) -> None:  # noqa: C901
        st = self.stats
        st.full_steps += 1
        self.fast = False
        nominal = abs(dt - self._dt) <= self.dt_tolerance * self._dt
        F, Q, q = self._transition(dt)
        # ---- predict: x = F x, P = F P F^T + Q
        kf = self.kf
        if kf is None:
            d, h = dt, 0.5 * dt * dt
            x0 = self.theta + d * self.omega + h * self.alpha
            x1 = self.omega + d * self.alpha
            x2, x3 = self.alpha, self.bias
            p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = self._p
            # A = F P (rows 0 and 1 change), then A F^T (columns 0 and 1 change)
            a00 = p00 + d * p01 + h * p02
            a01 = p01 + d * p11 + h * p12
            a02 = p02 + d * p12 + h * p22
            a03 = p03 + d * p13 + h * p23
            a11 = p11 + d * p12
            a12 = p12 + d * p22
            a13 = p13 + d * p23
            p = [
                a00 + d * a01 + h * a02 + q[0],
                a01 + d * a02 + q[1],
                a02 + q[2],
                a03 + q[3],
                a11 + d * a12 + q[4],
                a12 + q[5],
                a13 + q[6],
                p22 + q[7],
                p23 + q[8],
                p33 + q[9],
            ]
        else:
            kf.x = np.array([[self.theta], [self.omega], [self.alpha], [self.bias]])
            kf.P = _full4(self._p)
            kf.predict(F=F, Q=Q)
            x0, x1, x2, x3 = (float(v) for v in kf.x[:, 0])
            p = _sym10(kf.P)
        # ---- innovation and gating (plain floats): H = [[1, 0, 0, 0], [0, 0, r, 1]]
        r = self._r
        y0 = angle - x0
        y1 = accel - (r * x2 + x3)
        s00 = p[0] + self._r00
        s01 = r * p[2] + p[3]
        s11 = r * r * p[7] + 2.0 * r * p[8] + p[9] + self._r11
        have0, have1 = angle - angle == 0.0, accel - accel == 0.0  # finite (NaN: missing)
        use0, use1 = have0, have1
        nis = 0.0
        if have0 and have1:
            det = s00 * s11 - s01 * s01
            nis = (y0 * y0 * s11 - 2.0 * y0 * y1 * s01 + y1 * y1 * s00) / det
            if nis > self.gate2:
                st.gated += 1
                e0, e1 = y0 * y0 / s00, y1 * y1 / s11
                use0, use1 = e0 <= self.gate1, e1 <= self.gate1
                if use0 and use1:  # jointly unlikely, each alone plausible: drop the larger
                    if e0 >= e1:
                        use0 = False
                    else:
                        use1 = False
                elif not (use0 or use1):
                    # both far from the prediction: the motion left the model (an impact at a
                    # hard stop, a spasm's onset), not both sensors at once. The encoder, which
                    # neither drifts nor saturates, is taken: dropping both left the filter to
                    # extrapolate blind, 0.03 rad past a stop
                    use0 = True
        elif have0 or have1:
            nis = y0 * y0 / s00 if have0 else y1 * y1 / s11
            if nis > self.gate1:
                st.gated += 1
                use0 = use1 = False
        use = [use0, use1]
        recovered = False
        for i, hv in enumerate((have0, have1)):
            if hv and not use[i]:
                if i == 0:
                    st.rejected_angle += 1
                else:
                    st.rejected_accel += 1
                self._rejected_run[i] += 1
                if self._rejected_run[i] >= MAX_REJECTED_RUN[i]:
                    # the model, not the sensor, is wrong: widen the covariance of the motion
                    # (not the bias') and take the sensor
                    st.recoveries += 1
                    p = [a + b for a, b in zip(p, self._p0_motion, strict=True)]
                    if i == 0:
                        # start the motion again from the encoder: the angle it reads, the
                        # velocity of its last two readings, no acceleration. Only the angle
                        # taken left the velocity as wrong as it was (the innovation then
                        # zero), and a velocity 86 rad/s off stayed so for good
                        prev = self._rejected_angle
                        if prev - prev == 0.0 and dt > 0.0:
                            x1 = (angle - prev) / dt
                        x0, x2 = angle, 0.0
                    use[i] = True
                    recovered = True
                    self._rejected_run[i] = 0
                elif i == 0:
                    self._rejected_angle = angle
            else:
                self._rejected_run[i] = 0
        use0, use1 = use
        both = use0 and use1
        # ---- update
        k = None  # the 4 x 2 gain of a joint update (row by row), for the return to the fast path
        if kf is None:
            if recovered:  # the innovation again, from the widened (and restarted) prior
                y0 = angle - x0
                y1 = accel - (r * x2 + x3)
                s00 = p[0] + self._r00
                s01 = r * p[2] + p[3]
                s11 = r * r * p[7] + 2.0 * r * p[8] + p[9] + self._r11
            # P H^T: u = P[:, 0] (the encoder row), v = r P[:, 2] + P[:, 3] (the IMU row)
            u = (p[0], p[1], p[2], p[3])
            v = (r * p[2] + p[3], r * p[5] + p[6], r * p[7] + p[8], r * p[8] + p[9])
            if both:
                det = s00 * s11 - s01 * s01
                ia, ib, ic = s11 / det, -s01 / det, s00 / det  # S^-1
                k0 = [ia * u[i] + ib * v[i] for i in range(4)]
                k1 = [ib * u[i] + ic * v[i] for i in range(4)]
                dx = [k0[i] * y0 + k1[i] * y1 for i in range(4)]
                p = [p[n] - k0[i] * u[j] - k1[i] * v[j] for n, (i, j) in enumerate(_SYM)]
                k = (k0[0], k1[0], k0[1], k1[1], k0[2], k1[2], k0[3], k1[3])
            elif use0 or use1:
                w, s, yy = (u, s00, y0) if use0 else (v, s11, y1)
                kk = [w[i] / s for i in range(4)]
                dx = [kk[i] * yy for i in range(4)]
                p = [p[n] - kk[i] * w[j] for n, (i, j) in enumerate(_SYM)]
            else:
                dx = [0.0, 0.0, 0.0, 0.0]
            x0, x1, x2, x3 = x0 + dx[0], x1 + dx[1], x2 + dx[2], x3 + dx[3]
        else:
            kf.x = np.array([[x0], [x1], [x2], [x3]])
            kf.P = _full4(p)
            if both:
                kf.update(np.array([[angle], [accel]]))
                k = tuple(float(v) for v in kf.K.ravel())
            elif use0 or use1:
                i = 0 if use0 else 1
                kf.update(
                    np.array([[angle if i == 0 else accel]]),
                    R=self._R[i : i + 1, i : i + 1],
                    H=self._H[i : i + 1],
                )
            x0, x1, x2, x3 = (float(v) for v in kf.x[:, 0])
            p = _sym10(kf.P)
        self._p = p
        self.theta, self.omega, self.alpha, self.bias = x0, x1, x2, x3
        self.nis = nis
        st.nis_last = nis
        if both:  # the consistency statistic counts accepted joint updates only
            st.nis_n += 1
            st.nis_sum += nis
            if nis > st.nis_max:
                st.nis_max = nis
        if self.use_steady_state and nominal and k is not None:
            ss_k, tol = self._ss_k, self._ss_k_tol
            if all(abs(k[i] - ss_k[i]) <= tol[i] for i in range(8)):
                self._full = False


#: the most a joint angle may change over the rest window for the robot to count as still
#: [rad]: about 3 mm at the handle of a 0.3 m link, above a patient's tremor (a few tenths of
#: a millimetre, whose accelerations average out over the window), far below an arm that
#: sags at zero torque
REST_STILL_RAD = 0.01


def rest_still(angles: np.ndarray) -> bool:
    """Whether the joint angles of the rest window (rows of samples) stood still: each
    joint's range within :data:`REST_STILL_RAD` (NaN samples ignored)."""
    a = np.asarray(angles, dtype=float)
    a = a[np.all(np.isfinite(a), axis=1)]
    if not len(a):
        return True
    return bool(np.all(np.ptp(a, axis=0) <= REST_STILL_RAD))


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
                engine=e.full_filter,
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

    def settle(self, bias: tuple[float, float], still: bool = True) -> None:
        """End of the rest window. If the robot stood still (``still``, :func:`rest_still`),
        velocity and acceleration are zero and the accelerometer biases are ``bias``
        (:func:`rest_bias`); if it moved (a patient's hand, an arm falling at zero torque),
        neither holds, and the filters keep their own estimates. The angles and the
        covariances are kept: the filters converged during the window, and a :meth:`reset`
        would widen them again and run the full filter for another 20 steps."""
        if still:
            for j, b in zip(self.joints, bias, strict=True):
                j.omega = j.alpha = 0.0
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
