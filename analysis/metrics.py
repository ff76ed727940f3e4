"""Movement metrics: pure functions of a trial's samples, each with its reference.

Units are SI (m, s, m/s, N, J, rad). Conventions for awkward inputs, the same everywhere:

- empty input, fewer samples than the metric needs, a non-positive sampling rate or arrays of
  mismatched shape raise :class:`MetricError` (a ``ValueError``) with a clear message;
- input holding NaN gives ``nan`` (a gap in the recording is never silently bridged);
- input without movement (all-zero speed) gives ``nan`` for the smoothness metrics (smoothness
  of no movement is undefined) and the natural value elsewhere (0 path length, ...); a constant
  non-zero speed is a box: LDLJ ``nan`` (no jerk inside it), SPARC finite (its spectrum is a
  sinc).

Filtering: positions are low-passed with a zero-phase Butterworth filter (:func:`lowpass`,
``scipy.signal.filtfilt``, 2nd order, 10 Hz by default) before differentiating, the Kinarm
standard; :data:`FILTER_DESCRIPTION` says which filter was used and is stored with the metrics.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy import signal
from scipy.spatial import ConvexHull, QhullError

from rehabdata.errors import UserError

FILTER_ORDER = 2
FILTER_FC = 10.0


class MetricError(UserError, ValueError):
    """A metric was asked of an input it cannot be computed from (empty, too short, bad fs)."""


def finite_or_none(x) -> float | None:
    """``x`` as a float if it is a finite number, else None (missing, NaN, not a number): how
    a stored or loaded value enters a table or a JSON model."""
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def filter_description(fc: float = FILTER_FC, order: int = FILTER_ORDER) -> str:
    """Plain description of the position filter, recorded with every analysis."""
    return f"Butterworth low-pass order {order}, fc {fc:g} Hz, zero-phase (scipy filtfilt)"


FILTER_DESCRIPTION = filter_description()


def _vec(x, name: str, min_len: int = 1) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        raise MetricError(f"{name} must be one-dimensional, got a single number")
    if a.ndim != 1:
        a = a.reshape(-1) if a.size == a.shape[0] else a
    if a.ndim != 1:
        raise MetricError(f"{name} must be one-dimensional, got shape {np.shape(x)}")
    if a.size < min_len:
        raise MetricError(f"{name} needs at least {min_len} samples, got {a.size}")
    return a


def _points(x, name: str, min_len: int = 1) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise MetricError(f"{name} must have shape (N, 2), got {a.shape}")
    if a.shape[0] < min_len:
        raise MetricError(f"{name} needs at least {min_len} samples, got {a.shape[0]}")
    return a


def _fs(fs: float) -> float:
    fs = float(fs)
    if not math.isfinite(fs) or fs <= 0:
        raise MetricError(f"sampling rate fs must be positive, got {fs}")
    return fs


# --------------------------------------------------------------------------------- filtering


@functools.lru_cache(maxsize=32)
def _butter(order: int, wn: float) -> tuple[np.ndarray, np.ndarray]:
    """Butterworth coefficients, designed once per (order, normalised cut-off): every trial of a
    session uses the same filter, and the design costs more than the filtering."""
    b, den = signal.butter(order, wn)
    b.flags.writeable = den.flags.writeable = False
    return b, den


def lowpass(x, fs: float, fc: float = FILTER_FC, order: int = FILTER_ORDER) -> np.ndarray:
    """Zero-phase Butterworth low-pass along axis 0 (``scipy.signal.butter`` + ``filtfilt``).

    The field's standard before differentiating positions (Kinarm Standard Tests: 2nd-order,
    ~10 Hz, forward-backward). Needs at least 3 samples; shorter padding is used for short
    inputs. ``fc`` must lie below the Nyquist frequency ``fs/2``.
    """
    fs = _fs(fs)
    a = np.asarray(x, dtype=float)
    if a.shape[0] < 3:
        raise MetricError(f"low-pass filter needs at least 3 samples, got {a.shape[0]}")
    if not 0 < fc < fs / 2:
        raise MetricError(f"cut-off fc = {fc} Hz must lie in (0, fs/2 = {fs / 2} Hz)")
    b, den = _butter(order, fc / (fs / 2))
    padlen = min(3 * max(len(b), len(den)), a.shape[0] - 1)
    return signal.filtfilt(b, den, a, axis=0, padlen=padlen)


def velocity(pos, fs: float, fc: float | None = FILTER_FC) -> np.ndarray:
    """Velocity of sampled positions: optional :func:`lowpass`, then central differences."""
    fs = _fs(fs)
    p = np.asarray(pos, dtype=float)
    if p.shape[0] < 3:
        raise MetricError(f"velocity needs at least 3 samples, got {p.shape[0]}")
    if fc is not None:
        p = lowpass(p, fs, fc)
    return np.gradient(p, 1.0 / fs, axis=0)


def speed(vel) -> np.ndarray:
    """Tangential speed |v| of (N, 2) velocities."""
    return np.linalg.norm(np.asarray(vel, dtype=float), axis=1)


# -------------------------------------------------------------------------------- smoothness


def sparc(speed, fs: float, *, fc: float = 10.0, amp_th: float = 0.05, pad_level: int = 4) -> float:
    """Spectral arc length (SPARC) of a speed profile.

    Balasubramanian, Melendez-Calderon, Roby-Brami & Burdet, "On the analysis of movement
    smoothness", J NeuroEng Rehabil 12:112 (2015); Balasubramanian et al., IEEE TBME 59(8) 2012.
    With N samples, nfft = 2^(ceil(log2 N) + pad_level); M(f) = |FFT(v, nfft)| / max; keep the
    bins with f <= fc, and inside those the contiguous range from the first to the last bin with
    M >= amp_th; SPARC = -sum sqrt((Δf / (f_last - f_first))^2 + ΔM^2). Smoothest about -1.4;
    more negative is less smooth. Dimensionless.

    Returns nan for NaN-holding or all-zero input; raises :class:`MetricError` for fewer than 3
    samples or a non-positive fs. If a single bin passes the threshold, the arc length is 0.
    """
    fs = _fs(fs)
    v = _vec(speed, "speed", 3)
    if not np.all(np.isfinite(v)):
        return float("nan")
    nfft = int(2 ** (math.ceil(math.log2(v.size)) + pad_level))
    mag = np.abs(np.fft.rfft(v, nfft))
    top = mag.max()
    if top == 0.0:
        return float("nan")
    mag = mag / top
    f = np.arange(mag.size) * (fs / nfft)
    keep = f <= fc
    f, mag = f[keep], mag[keep]
    above = np.flatnonzero(mag >= amp_th)
    if above.size < 2:
        return 0.0
    f = f[above[0] : above[-1] + 1]
    mag = mag[above[0] : above[-1] + 1]
    df = np.diff(f) / (f[-1] - f[0])
    return float(-np.sum(np.sqrt(df**2 + np.diff(mag) ** 2)))


def dlj(speed, fs: float) -> float:
    """Dimensionless jerk of a speed profile (speed form, METRICS.md).

    dt = 1/fs, T = N dt, jerk = (second difference of v) / dt^2,
    DLJ = -(T^3 / v_peak^2) * sum(jerk^2) dt (Hogan & Sternad, J Mot Behav 41(6) 2009;
    Balasubramanian et al. 2015). Not the position form (T^5 / A^2), which gives other values.
    Returns nan for NaN-holding input or zero peak speed; MetricError below 3 samples.
    """
    fs = _fs(fs)
    v = _vec(speed, "speed", 3)
    if not np.all(np.isfinite(v)):
        return float("nan")
    vpeak = np.max(np.abs(v))
    if vpeak == 0.0:
        return float("nan")
    dt = 1.0 / fs
    jerk = np.diff(v, n=2) / dt**2
    duration = v.size * dt
    return float(-(duration**3 / vpeak**2) * np.sum(jerk**2) * dt)


def ldlj(speed, fs: float) -> float:
    """Log dimensionless jerk: LDLJ = -ln|DLJ| (see :func:`dlj`; Balasubramanian et al. 2015).

    More negative is less smooth. Returns nan for NaN-holding input and for input without jerk
    or without movement (constant speed: DLJ = 0, the log is undefined); MetricError below 3
    samples or for a non-positive fs.
    """
    d = dlj(speed, fs)
    if not math.isfinite(d) or d == 0.0:
        return float("nan")
    return float(-math.log(abs(d)))


def n_speed_peaks(speed, *, min_prominence: float = 0.05) -> float:
    """Number of speed maxima (Kinarm Standard Tests "speed maxima count").

    Local maxima found by ``scipy.signal.find_peaks`` whose prominence is at least
    ``min_prominence`` x the peak speed (so sensor noise is not counted). A single-peaked
    minimum-jerk reach gives 1. Returns nan for NaN-holding input, 0 for all-zero speed.
    """
    v = _vec(speed, "speed", 1)
    if not np.all(np.isfinite(v)):
        return float("nan")
    top = v.max()
    if top <= 0:
        return 0.0
    padded = np.concatenate(([0.0], v, [0.0]))  # a maximum at either end counts
    peaks, _ = signal.find_peaks(padded, prominence=min_prominence * top)
    return float(len(peaks))


def speed_metric(speed) -> float:
    """Speed metric v_mean / v_peak (Rohrer et al., J Neurosci 22(18) 2002); minimum jerk 8/15.

    Returns nan for NaN-holding or all-zero speed.
    """
    v = _vec(speed, "speed", 1)
    if not np.all(np.isfinite(v)) or v.max() <= 0:
        return float("nan")
    return float(v.mean() / v.max())


def time_to_peak(speed) -> float:
    """Time to peak speed as a percentage of movement time (0 = at onset, 100 = at offset).

    Minimum jerk: 50 %. Needs 2 samples; nan for NaN-holding or all-zero speed.
    """
    v = _vec(speed, "speed", 2)
    if not np.all(np.isfinite(v)) or v.max() <= 0:
        return float("nan")
    return float(100.0 * np.argmax(v) / (v.size - 1))


def peak_speed(speed) -> float:
    """Peak speed [m/s]; nan for NaN-holding input."""
    v = _vec(speed, "speed", 1)
    return float(v.max()) if np.all(np.isfinite(v)) else float("nan")


def mean_speed(speed) -> float:
    """Mean speed [m/s]; nan for NaN-holding input."""
    v = _vec(speed, "speed", 1)
    return float(v.mean()) if np.all(np.isfinite(v)) else float("nan")


# ---------------------------------------------------------------- accuracy and efficiency


def path_length(pos) -> float:
    """Length of the sampled path, sum |p[i+1] - p[i]| [m]; nan if it holds NaN."""
    p = _points(pos, "pos", 1)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def path_length_ratio(pos, start=None, target=None) -> float:
    """Path length / straight start-target distance (Kinarm; ideal 1, a semicircle pi/2).

    ``start`` and ``target`` default to the first and last samples. Raises MetricError when
    start and target coincide (the ratio is undefined); nan for NaN-holding input.
    """
    p = _points(pos, "pos", 2)
    a = p[0] if start is None else np.asarray(start, dtype=float)
    b = p[-1] if target is None else np.asarray(target, dtype=float)
    d = float(np.linalg.norm(b - a))
    if not math.isfinite(d):
        return float("nan")
    if d == 0.0:
        raise MetricError("path length ratio: start and target coincide")
    return path_length(p) / d


def _perp_distances(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    u = b - a
    n = float(np.linalg.norm(u))
    if n == 0.0:
        raise MetricError("perpendicular deviation: start and target coincide")
    u = u / n
    rel = p - a
    return np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])


def perpendicular_deviations(pos, start, target) -> dict[str, float]:
    """Distance of each sample from the start-target line: ``max``, ``mean`` and ``rmse`` [m].

    Kinarm Visually Guided Reaching "maximum/mean perpendicular deviation"; RMSE as in
    Colombo et al. 2005. A semicircle of radius r sampled uniformly in angle: max r,
    mean 2r/pi, rmse r/sqrt 2. nan for NaN-holding input.
    """
    p = _points(pos, "pos", 1)
    d = _perp_distances(p, np.asarray(start, float), np.asarray(target, float))
    if not np.all(np.isfinite(d)):
        nan = float("nan")
        return {"max": nan, "mean": nan, "rmse": nan}
    return {"max": float(d.max()), "mean": float(d.mean()), "rmse": float(np.sqrt(np.mean(d**2)))}


def first_speed_minimum(speed) -> int:
    """Index of the first local speed minimum after the first speed peak (or the last sample).
    Minima, like peaks, count from a prominence of 5 % of the peak speed: a wiggle of sensor
    noise on the way down is not the end of the first submovement."""
    v = _vec(speed, "speed", 1)
    prominence = 0.05 * v.max()
    peaks, _ = signal.find_peaks(np.concatenate(([0.0], v, [0.0])), prominence=prominence)
    first_peak = int(peaks[0]) - 1 if peaks.size else int(np.argmax(v))
    after = v[first_peak:]
    mins, _ = signal.find_peaks(-after, prominence=prominence)
    return first_peak + int(mins[0]) if mins.size else v.size - 1


def initial_direction_error(pos, speed, target) -> float:
    """Initial direction (aiming) error [rad], absolute, in [0, pi].

    Angle between onset->target and onset->hand at the first speed minimum (Kinarm Visually
    Guided Reaching "initial direction angle"). ``pos`` and ``speed`` start at movement onset.
    nan for NaN-holding input or if the hand has not moved by the first speed minimum.
    """
    p = _points(pos, "pos", 2)
    v = _vec(speed, "speed", 2)
    if v.size != p.shape[0]:
        raise MetricError("initial direction error: pos and speed lengths differ")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        return float("nan")
    i = first_speed_minimum(v)
    a = p[i] - p[0]
    b = np.asarray(target, float) - p[0]
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        return float("nan")
    c = np.clip(np.dot(a, b) / (na * nb), -1.0, 1.0)
    return float(math.acos(c))


def endpoint_error(end_pos, target) -> float:
    """Distance from the hand at movement offset to the target [m]."""
    return float(np.linalg.norm(np.asarray(end_pos, float) - np.asarray(target, float)))


# ------------------------------------------------------------------ shapes, range, workspace


def circle_axis_ratio(pos) -> float:
    """sqrt(lambda_min / lambda_max) of the path's covariance (PCA): 1 for a circle, b/a for an
    ellipse sampled uniformly in angle (Krebs et al. circle drawing). Needs 3 samples; nan for
    NaN-holding input or a path that does not move.
    """
    p = _points(pos, "pos", 3)
    if not np.all(np.isfinite(p)):
        return float("nan")
    lam = np.linalg.eigvalsh(np.cov(p.T))
    if lam[-1] <= 0:
        return float("nan")
    return float(math.sqrt(max(lam[0], 0.0) / lam[-1]))


def radius_error(pos, center, radius: float) -> float:
    """Mean absolute radial error mean(| |p - c| - r |) [m] of a circle-drawing path."""
    p = _points(pos, "pos", 1)
    r = np.linalg.norm(p - np.asarray(center, float), axis=1)
    return float(np.mean(np.abs(r - float(radius))))


def distance_to_polyline(pos, curve) -> np.ndarray:
    """Euclidean distance of each point of ``pos`` to the polyline ``curve`` (point-to-segment)."""
    p = _points(pos, "pos", 1)
    c = _points(curve, "curve", 1)
    if c.shape[0] == 1:
        return np.linalg.norm(p - c[0], axis=1)
    a, b = c[:-1], c[1:]
    ab = b - a
    ab2 = np.einsum("ij,ij->i", ab, ab)
    ab2 = np.where(ab2 == 0, 1.0, ab2)
    out = np.empty(p.shape[0])
    step = max(1, 2_000_000 // max(1, a.shape[0]))
    for s in range(0, p.shape[0], step):
        q = p[s : s + step, None, :]
        t = np.clip(np.einsum("nij,ij->ni", q - a, ab) / ab2, 0.0, 1.0)
        proj = a + t[..., None] * ab
        out[s : s + step] = np.sqrt(np.min(np.sum((q - proj) ** 2, axis=2), axis=1))
    return out


def tracking_error(pos, curve) -> dict[str, float]:
    """Mean and max distance of the hand path to a reference curve (polyline) [m]."""
    d = distance_to_polyline(pos, curve)
    if not np.all(np.isfinite(d)):
        return {"mean": float("nan"), "max": float("nan")}
    return {"mean": float(d.mean()), "max": float(d.max())}


def workspace_area(pos) -> float:
    """Convex hull area of the handle path [m^2] (``ConvexHull(...).volume`` is the area in 2D).

    A 360-point circle of radius 0.1 gives 0.0314143. Fewer than 3 distinct points, or
    collinear points, span no area: 0.0. NaN samples are dropped.
    """
    p = _points(pos, "pos", 0)
    p = p[np.all(np.isfinite(p), axis=1)]
    if np.unique(p, axis=0).shape[0] < 3:
        return 0.0
    try:
        return float(ConvexHull(p).volume)
    except QhullError:
        return 0.0


def joint_range_of_motion(angles) -> np.ndarray:
    """Range (max - min) of each column of joint angles [rad], ignoring NaN."""
    a = np.asarray(angles, float)
    if a.shape[0] == 0:
        raise MetricError("range of motion of an empty recording")
    return np.nanmax(a, axis=0) - np.nanmin(a, axis=0)


# ------------------------------------------------------------------------ force and assistance


def interaction_force(force) -> dict[str, float]:
    """Mean and peak magnitude of the (N, 2) interaction force [N]; nan if it holds NaN."""
    f = np.linalg.norm(_points(force, "force", 1), axis=1)
    if not np.all(np.isfinite(f)):
        return {"mean": float("nan"), "peak": float("nan")}
    return {"mean": float(f.mean()), "peak": float(f.max())}


def robot_work(force, vel, fs: float) -> dict[str, float]:
    """Work of the robot on the hand, W = ∫ F_robot · v dt [J], split by the sign of the power.

    ``assisting`` = ∫ max(P, 0) dt >= 0 (the robot pushes along the motion), ``resisting`` =
    ∫ min(P, 0) dt <= 0, ``total`` their sum; rectangle rule with dt = 1/fs.
    """
    fs = _fs(fs)
    f = _points(force, "force", 1)
    v = _points(vel, "vel", 1)
    if f.shape != v.shape:
        raise MetricError(f"force {f.shape} and velocity {v.shape} differ in shape")
    power = np.einsum("ij,ij->i", f, v)
    if not np.all(np.isfinite(power)):
        nan = float("nan")
        return {"assisting": nan, "resisting": nan, "total": nan}
    pos = float(np.sum(np.clip(power, 0, None)) / fs)
    neg = float(np.sum(np.clip(power, None, 0)) / fs)
    return {"assisting": pos, "resisting": neg, "total": pos + neg}


def assistance_fraction(robot_force, patient_force, vel, fs: float) -> float:
    """Share of the positive work on the handle done by the robot, in [0, 1].

    W_robot+ / (W_robot+ + W_patient+), with each W+ from :func:`robot_work`. 0: the patient did
    all the driving work; 1: the robot did. nan when neither did positive work.
    """
    wr = robot_work(robot_force, vel, fs)["assisting"]
    wp = robot_work(patient_force, vel, fs)["assisting"]
    tot = wr + wp
    if not math.isfinite(tot) or tot <= 0:
        return float("nan")
    return float(wr / tot)


def active_movement_index(pos, robot_active) -> float:
    """Active movement index (Colombo et al., IEEE TNSRE 13(3) 2005), in [0, 1].

    Share of the path length covered without the robot taking over: the length of the steps
    starting at samples where ``robot_active`` is false, over the whole path length. nan for
    a path that does not move or holds NaN.
    """
    p = _points(pos, "pos", 2)
    m = np.asarray(robot_active, dtype=bool).reshape(-1)
    if m.size != p.shape[0]:
        raise MetricError("active movement index: pos and robot_active lengths differ")
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    total = float(np.sum(steps))
    if not math.isfinite(total) or total == 0.0:
        return float("nan")
    return float(np.sum(steps[~m[:-1]]) / total)


# ---------------------------------------------------------------------------------------- EMG


def emg_rest_threshold(rest, k: float = 3.0) -> float:
    """Onset threshold mean + k·SD of a resting EMG window (Hodges & Bui, EEG Clin Neurophysiol
    101, 1996). Needs 2 samples; NaN samples are ignored."""
    r = _vec(rest, "rest window", 2)
    r = r[np.isfinite(r)]
    if r.size < 2:
        raise MetricError("EMG rest window has fewer than 2 finite samples")
    return float(r.mean() + k * r.std(ddof=1))


def emg_onset(emg, fs: float, rest_end: int, *, k: float = 3.0, min_duration: float = 0.025):
    """Index of EMG onset: the first sample after the rest window ``emg[:rest_end]`` from which
    the envelope stays above :func:`emg_rest_threshold` for ``min_duration`` seconds (Hodges &
    Bui 1996). Returns None when the muscle never activates.
    """
    fs = _fs(fs)
    x = _vec(emg, "emg", 3)
    if not 2 <= rest_end < x.size:
        raise MetricError(f"EMG rest window end {rest_end} must lie in [2, {x.size})")
    th = emg_rest_threshold(x[:rest_end], k)
    need = max(1, int(round(min_duration * fs)))
    above = np.concatenate((x[rest_end:] > th, [False]))
    run = 0
    for i, a in enumerate(above):
        run = run + 1 if a else 0
        if run >= need:
            return rest_end + i - need + 1
    return None
