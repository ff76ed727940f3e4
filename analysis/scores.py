"""Per-trial metrics, z-scores against a reference cohort, task scores and session summaries.

Scoring follows the Kinarm Standard Tests convention (Scott & Dukelow; Simmatis et al., JNER
2017): each metric becomes a z-score against a reference population (the shipped healthy
virtual cohort, or the patient's own baseline), signed so that positive is worse, clipped at 0
(one-sided), and a trial's task score is the root-mean-square of its one-sided z-scores: 0 is
best, about 1 is typical healthy variability. Assisted trials (levels 1, 2, 4) and unassisted
trials are summarised and scored apart. Dose comes first: active minutes and repetitions
against the prescription (:class:`rehabdata.config.PatientConfig`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata.analysis import metrics as m
from rehabdata.analysis.segmentation import ONSET_FC, START_ZONE_FRACTION, segment_reach
from rehabdata.config import PatientConfig
from rehabdata.schema import Phase

#: Metrics that enter the quality score: name -> (unit, +1 if larger is worse else -1).
SCORED: dict[str, tuple[str, int]] = {
    "sparc": ("", -1),
    "ldlj": ("", -1),
    "n_speed_peaks": ("", +1),
    "speed_metric": ("", -1),
    "path_length_ratio": ("", +1),
    "max_perpendicular_deviation": ("m", +1),
    "initial_direction_error": ("rad", +1),
    "endpoint_error": ("m", +1),
    "movement_time": ("s", +1),
    "reaction_time": ("s", +1),
}

#: Units of every per-trial metric (scored or descriptive).
UNITS: dict[str, str] = {
    **{k: u for k, (u, _) in SCORED.items()},
    "mean_perpendicular_deviation": "m",
    "rmse_perpendicular_deviation": "m",
    "peak_speed": "m/s",
    "mean_speed": "m/s",
    "time_to_peak": "%",
    "correction_time": "s",
    "hold_time": "s",
    "workspace_area": "m^2",
    "interaction_force_mean": "N",
    "interaction_force_peak": "N",
    "robot_work_assisting": "J",
    "robot_work_resisting": "J",
    "assistance_fraction": "",
    "active_movement_index": "",
    "assist_level": "",
    "success": "",
    # shape, tracking and free-exploration trials (not scored)
    "tracking_error_rms": "m",
    "tracking_error_mean": "m",
    "path_deviation_mean": "m",
    "path_deviation_max": "m",
    "circle_axis_ratio": "",
    "radius_error": "m",
    "path_length": "m",
    "reach_distance": "m",
}

#: How each exercise (``exercise_id``, :data:`rehabdata.exercises.EXERCISES`) is analysed:
#: "reach" (point to point, reach metrics, scored against the cohort), "game" (reach metrics
#: to random targets at random distances, reported but not scored), "shape" (circle, square,
#: figure eight), "tracking" and "free" (shape metrics, not scored). Code 0 ("none": synthetic
#: or legacy sessions) is a reach.
EXERCISE_KINDS: dict[str, str] = {
    "none": "reach",
    "centre_out": "reach",
    "game": "game",
    "circle": "shape",
    "square": "shape",
    "figure_eight": "shape",
    "tracking": "tracking",
    "free": "free",
}
#: Phases outside the analysis window of a trial: the way back to the centre and the rest.
EXCLUDED_PHASES = (int(Phase.RETURN), int(Phase.REST))

#: Smallest SD a z-score divides by, per metric. The path length ratio of the virtual healthy
#: cohort is 1.0014 +- 0.0018 (its reaches are straight: only curvature enters the ratio), so
#: z-scores against it would be ~50 for a mildly curved reach and swamp every other metric;
#: 0.02 is the spread of the healthy ratio before it was made curvature-only (endpoint scatter
#: of 2-4 mm on 0.14 m), keeping the task score on its previous scale.
#: Every reach of the healthy cohort has one speed peak (SD 0: no z-score at all, and a
#: fragmented reach scored as well as a smooth one); 0.5 puts one extra peak at z = 2, the
#: edge of the healthy range.
MIN_SD: dict[str, float] = {"path_length_ratio": 0.02, "n_speed_peaks": 0.5}

#: Power the robot's handle force puts into the hand's motion (F . v) above which the robot
#: counts as "taking over" for the active movement index: 0.05 N along a hand moving at
#: 0.2 m/s, above the noise of a commanded force that holds still.
ROBOT_ACTIVE_POWER_W = 0.01
#: the shortest movement (onset to final offset) whose SPARC and LDLJ are given [s]
MIN_SMOOTHNESS_S = 0.1
#: assist levels whose trials count as unassisted: 0 (no controller) and 3 (transparent: the
#: plan's unassisted assessment level, :mod:`rehabdata.plan`); 1, 2 guide, 4 perturbs
UNASSISTED_LEVELS = (0, 3)
#: how much the robot helps in a trial of each assist level (the dashboard's assistance trend
#: and its ``rising_assistance`` alert): 2 the robot moves the hand (level 1), 1 virtual walls
#: guide it (level 2), 0 no help (0 off, 3 free movement, 4 free movement with perturbations,
#: which make the task harder, not easier). The level numbers themselves do not order the help:
#: going from level 1 to 3 is progress, yet the number rises.
ASSISTANCE_GRADE: dict[int, int] = {1: 2, 2: 1}


def assistance_grade(level: int) -> int:
    """:data:`ASSISTANCE_GRADE` of an assist level (0 for the levels without help)."""
    return ASSISTANCE_GRADE.get(int(level), 0)


def analysable(pos: np.ndarray) -> bool:
    """Positions a trial's metrics can be taken from: 8 samples or more, none NaN."""
    return pos.shape[0] >= 8 and bool(np.all(np.isfinite(pos)))


def trial_metrics(
    t_s: np.ndarray,
    pos: np.ndarray,
    target,
    *,
    start=None,
    fs: float | None = None,
    robot_force: np.ndarray | None = None,
    patient_force: np.ndarray | None = None,
    target_on: int = 0,
    fc: float = m.FILTER_FC,
    end: int | None = None,
) -> dict[str, float]:
    """Every reach metric of one trial, from its time [s] and hand positions (N, 2) [m].

    ``end``: where the analysis window ends (exclusive; default all of ``pos``). The positions
    after it (the way back) are filtered with the window, so a window that ends while the hand
    still moves (a slow patient, cut at the end of the hold) has no filter edge there: the
    zero-phase filter's ends bend the speed of the last tenth of a second (an LDLJ of -9.7
    for a minimum-jerk reach cut while moving, against -3.4 filtered whole and then cut).

    Positions are low-passed (:func:`metrics.lowpass`) and differentiated; the trial is
    segmented (:func:`segmentation.segment_reach`; onset by the start-zone rule on positions
    low-passed at :data:`segmentation.ONSET_FC`, robust to tremor), and smoothness and
    accuracy metrics are taken from onset to final offset. A trial without movement gets nan
    movement metrics.
    """
    whole = np.asarray(pos, float)
    pos = whole if end is None else whole[: int(end)]
    if fs is None:
        dt = np.diff(np.asarray(t_s, float))
        fs = 1.0 / float(np.median(dt)) if dt.size else float("nan")
    nan = float("nan")
    out: dict[str, float] = dict.fromkeys(SCORED, nan)
    if not analysable(pos):
        return out
    src = whole if analysable(whole) else pos  # (positions missing after the window: not used)
    vel = m.velocity(src, fs, fc if fc < fs / 2 else None)[: pos.shape[0]]
    v = m.speed(vel)
    target = np.asarray(target, float)
    start = pos[target_on] if start is None else np.asarray(start, float)
    seg = segment_reach(
        v,
        fs,
        target_on=target_on,
        pos=pos,
        start=start,
        target=target,
        onset_fc=ONSET_FC if ONSET_FC < fs / 2 else None,
    )
    out["reaction_time"] = seg.reaction_time
    out["workspace_area"] = m.workspace_area(pos)
    if robot_force is not None:
        w = m.robot_work(robot_force, vel, fs)
        out["robot_work_assisting"] = w["assisting"]
        out["robot_work_resisting"] = w["resisting"]
        # the robot takes over where it drives the hand: where it does work on it at more
        # than ROBOT_ACTIVE_POWER_W (F . v); a force that resists the hand (a wall, a patient
        # ahead of the reference) is not moving it. Any force over 1 N counted as taking over
        # read a healthy patient at level 1 as 0.09 active and a passive one as 0.42 (a light
        # hand is moved with less than 1 N)
        power = np.einsum("ij,ij->i", np.asarray(robot_force, float), vel)
        active = power > ROBOT_ACTIVE_POWER_W
        out["active_movement_index"] = m.active_movement_index(pos, active)
        if patient_force is not None:
            out["assistance_fraction"] = m.assistance_fraction(robot_force, patient_force, vel, fs)
    if patient_force is not None:
        f = m.interaction_force(patient_force)
        out["interaction_force_mean"], out["interaction_force_peak"] = f["mean"], f["peak"]
    else:  # (not measured: unknown, the keys there as for every trial)
        out["interaction_force_mean"] = out["interaction_force_peak"] = nan
        out["assistance_fraction"] = nan
    if not seg.moved or seg.final_offset - seg.onset < 3:
        return out
    if not float(np.linalg.norm(target - start)) > 0:  # (no start-target line: no reach to
        return out  # measure; its deviation raised, and stopped the whole session's analysis)
    sl = slice(seg.onset, seg.final_offset)
    vs, ps = v[sl], pos[sl]
    dev = m.perpendicular_deviations(ps, start, target)
    # a movement shorter than MIN_SMOOTHNESS_S leaves one or two spectral bins below 10 Hz:
    # its SPARC (0 or -1) and LDLJ read smoother than a minimum-jerk reach; none is given
    smooth = (seg.final_offset - seg.onset) / fs >= MIN_SMOOTHNESS_S
    chord = float(np.linalg.norm(ps[-1] - ps[0]))
    min_chord = max(START_ZONE_FRACTION * float(np.linalg.norm(target - start)), 1e-9)
    out.update(
        sparc=m.sparc(vs, fs) if smooth else nan,
        ldlj=m.ldlj(vs, fs) if smooth else nan,
        n_speed_peaks=m.n_speed_peaks(vs),
        speed_metric=m.speed_metric(vs),
        time_to_peak=m.time_to_peak(vs),
        peak_speed=m.peak_speed(vs),
        mean_speed=m.mean_speed(vs),
        # Kinarm VGR: hand path from onset to final offset over the straight distance between
        # the hand at those two samples (>= 1; a reach that stops short shows in endpoint_error);
        # none over a distance shorter than the start zone (a reach aborted and pulled back:
        # the ratio of a path to almost nothing, thousands)
        path_length_ratio=m.path_length(ps) / chord if chord >= min_chord else nan,
        max_perpendicular_deviation=dev["max"],
        mean_perpendicular_deviation=dev["mean"],
        rmse_perpendicular_deviation=dev["rmse"],
        initial_direction_error=m.initial_direction_error(ps, vs, target),
        endpoint_error=m.endpoint_error(pos[seg.final_offset - 1], target),
        movement_time=seg.movement_time,
        correction_time=seg.correction_time,
        hold_time=seg.hold_time,
    )
    return out


# ------------------------------------------------------------------------- reference cohort


@dataclass(frozen=True)
class ReferenceCohort:
    """Mean and SD of each scored metric in a reference population of trials."""

    stats: dict[str, dict[str, float]]  # name -> {"mean", "sd", "n"}
    source: str = ""

    @classmethod
    def from_trials(cls, rows: list[dict[str, float]], source: str = "") -> ReferenceCohort:
        """Build from per-trial metric dicts (e.g. a patient's own baseline sessions)."""
        stats = {}
        for k in SCORED:
            x = np.array([r.get(k, np.nan) for r in rows], float)
            x = x[np.isfinite(x)]
            if x.size >= 2:
                stats[k] = {"mean": float(x.mean()), "sd": float(x.std(ddof=1)), "n": int(x.size)}
        return cls(stats, source)

    @classmethod
    def load(cls, path: str | Path | None = None) -> ReferenceCohort:
        """The shipped healthy cohort (``analysis/reference_cohort.json``) or a given file."""
        if path is None:
            text = resources.files("rehabdata.analysis").joinpath("reference_cohort.json")
            data = json.loads(text.read_text(encoding="utf-8"))
        else:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        return cls(data["metrics"], data.get("source", ""))

    def z(self, name: str, value: float) -> float:
        """Signed z-score, positive = worse than the cohort mean."""
        st = self.stats.get(name)
        if st is None or not math.isfinite(value):
            return float("nan")
        sd = max(st["sd"], MIN_SD.get(name, 0.0))  # (the floor before the test: see MIN_SD)
        if not sd > 0:
            return float("nan")
        return SCORED[name][1] * (value - st["mean"]) / sd


_DEFAULT: ReferenceCohort | None = None


def default_cohort() -> ReferenceCohort:
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = ReferenceCohort.load()
    return _DEFAULT


def score_trial(metrics: dict[str, float], cohort: ReferenceCohort) -> tuple[dict, float]:
    """One-sided z-scores (max(0, z), 0 best) and the trial's task score (their RMS)."""
    z = {k: cohort.z(k, metrics.get(k, float("nan"))) for k in SCORED}
    one = [max(0.0, v) for v in z.values() if math.isfinite(v)]
    score = float(math.sqrt(np.mean(np.square(one)))) if one else float("nan")
    return z, score


# --------------------------------------------------------------------------- whole sessions


#: trial values that are 0 or 1, whose session value is their mean (a rate), not a median
RATES = ("success",)


def _nanmean(x: list[float]) -> float:
    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else float("nan")


def _nanmedian(x: list[float]) -> float:
    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    return float(np.median(a)) if a.size else float("nan")


def summarise(trials: list[dict[str, Any]]) -> dict[str, Any]:
    """Median of each metric and of the task score over a set of trials; ``n_scored``: the
    trials with a score (not those without movement or with a gap too long to bridge);
    ``n_no_movement``: the point-to-point trials in which the hand made no reach;
    ``n_interrupted``: the trials a pause or a fault interrupted (not scored);
    ``moved_fraction``: of the point-to-point trials in which it can be told, the share in
    which the hand made a reach (nan if none). ``success`` is a rate (the mean of the trials'
    0 or 1: the median of 9 successes in 16 said 1.0, of 7 in 16, 0.0)."""
    if not trials:
        return {
            "n_trials": 0,
            "n_scored": 0,
            "n_no_movement": 0,
            "n_interrupted": 0,
            "moved_fraction": float("nan"),
            "score": float("nan"),
            "metrics": {},
        }
    names = sorted({k for t in trials for k in t["metrics"]})
    told = [t["moved"] for t in trials if t.get("moved") is not None]
    return {
        "n_trials": len(trials),
        "n_scored": sum(1 for t in trials if math.isfinite(t.get("score", math.nan))),
        "n_no_movement": told.count(False),
        "n_interrupted": sum(1 for t in trials if t.get("interrupted")),
        "moved_fraction": told.count(True) / len(told) if told else float("nan"),
        "score": _nanmedian([t["score"] for t in trials]),
        "metrics": {
            k: (_nanmean if k in RATES else _nanmedian)(
                [t["metrics"].get(k, np.nan) for t in trials]
            )
            for k in names
        },
    }


def summarise_exercises(trials: list[dict[str, Any]]) -> dict[str, Any]:
    """Per exercise and assistance class (``"<exercise> unassisted"`` / ``"... assisted"``):
    number of trials, kind and the session value of each metric, as :func:`summarise` (all
    trials, scored or not)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for t in trials:
        key = f"{t.get('exercise', 'none')} {'assisted' if t['assisted'] else 'unassisted'}"
        groups.setdefault(key, []).append(t)
    out = {}
    for key, ts in groups.items():
        s = summarise(ts)
        s["kind"] = ts[0].get("kind", "reach")
        s["assist_levels"] = sorted({int(t["assist_level"]) for t in ts})
        out[key] = s
    return out


def dose(trials: list[dict[str, Any]], prescription: PatientConfig | None = None) -> dict:
    """Active minutes (time in trials) and repetitions, against the prescribed minutes."""
    p = prescription or PatientConfig()
    active_s = float(sum(t.get("duration_s", 0.0) for t in trials))
    return {
        "active_minutes": active_s / 60.0,
        "repetitions": len(trials),
        "prescribed_minutes": p.minutes_per_session,
        "fraction_of_prescription": active_s / 60.0 / p.minutes_per_session,
    }


def shape_metrics(
    pos: np.ndarray,
    ref: np.ndarray,
    *,
    exercise: str = "",
    fs: float,
    fc: float = m.FILTER_FC,
) -> dict[str, float]:
    """Metrics of a trial that is not point to point: hand positions ``pos`` (N, 2) [m] against
    the reference the screen showed at each sample ``ref`` (N, 2) (the moving dot,
    ``target_pos``), over the trial's moving part.

    ``tracking_error_rms``/``_mean``: time-aligned |hand - reference|; ``path_deviation_mean``/
    ``_max``: distance of the hand to the reference's path (polyline, timing ignored);
    ``path_length``; ``workspace_area`` (convex hull of the hand path); for a circle also
    ``circle_axis_ratio`` and ``radius_error`` (centre and radius of the reference). Free
    exploration has no reference: only ``workspace_area`` and ``path_length``.
    """
    nan = float("nan")
    pos = np.asarray(pos, float)
    out: dict[str, float] = {"workspace_area": nan, "path_length": nan}
    if not analysable(pos):
        return out
    p = m.lowpass(pos, fs, fc) if fc < fs / 2 else pos
    out["workspace_area"] = m.workspace_area(p)
    out["path_length"] = m.path_length(p)
    if exercise == "free" or ref is None:
        return out
    ref = np.asarray(ref, float)
    ok = np.all(np.isfinite(ref), axis=1)
    if ok.sum() < 2:
        return out
    e = np.linalg.norm(p[ok] - ref[ok], axis=1)
    out["tracking_error_rms"] = float(np.sqrt(np.mean(e**2)))
    out["tracking_error_mean"] = float(np.mean(e))
    curve = ref[ok]
    if curve.shape[0] > 2000:
        curve = curve[:: int(np.ceil(curve.shape[0] / 2000))]
    d = m.tracking_error(p, curve)
    out["path_deviation_mean"], out["path_deviation_max"] = d["mean"], d["max"]
    if exercise == "circle":
        # resampled uniformly along the path: the dot moves with minimum-jerk timing (slow at
        # the start point), and a time-uniform sample would bias the centre and the covariance
        pu, ru = _by_arc_length(p), _by_arc_length(ref[ok])
        c = ru.mean(axis=0)
        r = float(np.mean(np.linalg.norm(ru - c, axis=1)))
        out["circle_axis_ratio"] = m.circle_axis_ratio(pu)
        out["radius_error"] = m.radius_error(pu, c, r)
    return out


def _by_arc_length(p: np.ndarray, n: int = 360) -> np.ndarray:
    """``n`` points evenly spaced along the polyline ``p`` (by arc length)."""
    s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))))
    if s[-1] <= 0:
        return p
    u = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(u, s, p[:, 0]), np.interp(u, s, p[:, 1])])


def _trial_window(phase: np.ndarray) -> int:
    """End (exclusive) of a trial's analysis window: the first RETURN or REST sample, so the
    window runs from the target's appearance (the trial's first sample) to the end of the hold."""
    out = np.flatnonzero(np.isin(phase, EXCLUDED_PHASES))
    return int(out[0]) if out.size else int(phase.size)


def _exercise_name(code: int) -> str:
    from rehabdata.exercises import EXERCISE_NAMES

    return EXERCISE_NAMES.get(int(code), "none")


def analyze_trials(
    frames,
    fs: float,
    *,
    targets: dict[int, Any] | None = None,
    starts: dict[int, Any] | None = None,
    successes: set[int] | None = None,
    cohort: ReferenceCohort | None = None,
    force_measured: bool = True,
    held: list[tuple[float, float]] | None = None,
) -> list[dict[str, Any]]:
    """Metrics and scores of every trial of a session's frames.

    ``held``: the spans ``(t0_ns, t1_ns)`` in which the session was paused (PAUSE to RESUME);
    the frames with a fault (``fault_flags``) are held too. The robot's torque is off and the
    plan's clock stands still there, so the frames describe the interruption, not the
    patient: a trial with a held stretch longer than :data:`MAX_BRIDGED_GAP_S` in its
    analysis window is ``interrupted`` (no metrics, no score, as after a gap), and held
    frames never count in ``duration_s`` (the dose).

    ``force_measured`` False (a robot without a handle force sensor: its frames hold 0 for
    the patient's force): the metrics of the patient's force (``interaction_force_*``,
    ``assistance_fraction``) are NaN, not the zero recorded.

    ``frames`` is a :data:`rehabdata.schema.FRAME_DTYPE` array or a DataFrame with
    :func:`rehabdata.schema.column_names` columns. Trials are the contiguous runs of one
    ``trial_index >= 0``; the exercise (``exercise_id``) decides how a trial is analysed
    (:data:`EXERCISE_KINDS`).

    Point-to-point trials (centre-out, game): the window runs from the target's appearance
    (the trial's first sample: the plan runner shows the target from the REACTION phase on) to
    the end of the hold; the way back (RETURN) and the rest (REST) are left out. The target is
    the one shown in the trial (``targets``, from the TRIAL_START event's ``goal``/``target``;
    else ``target_pos`` at the window's last sample, where the reference holds on the goal) and
    the start is ``starts`` (TRIAL_START ``start``) or the hand at the target's appearance.
    Only "reach" trials get a task score; the others have score nan and ``z`` empty.
    """
    cols = _columns(frames)
    cohort = cohort or default_cohort()
    ti = cols["trial_index"]
    change = np.flatnonzero(np.diff(ti) != 0) + 1
    bounds = np.concatenate(([0], change, [ti.size]))
    out = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if b - a < 2 or ti[a] < 0:  # (no frames at all: one run from 0 to 0)
            continue
        k = int(ti[a])
        name = _exercise_name(int(np.median(cols["exercise_id"][a:b])))
        kind = EXERCISE_KINDS.get(name, "reach")
        level = int(np.median(cols["assist_level"][a:b]))
        # the trial on a uniform grid: frames the recording lacks (a skipped deadline) are
        # filled in, or, after a gap too long to bridge, the trial gets no metrics
        tc, filled, gap_s = _uniform_trial(cols, a, b, fs)
        nb = len(tc["t_ns"])
        phase = tc["phase"]
        hold = _held_frames(tc, held)
        if kind in ("reach", "game"):
            s0, e = 0, max(_trial_window(phase), 2)
            pos = tc["hand_pos"][:e]
            tgt = (targets or {}).get(k)
            tgt = tc["target_pos"][e - 1] if tgt is None else np.asarray(tgt, float)
            start = (starts or {}).get(k)
            start = pos[0] if start is None else np.asarray(start, float)
            met = trial_metrics(
                None,
                tc["hand_pos"],  # (filtered whole: no filter edge where the window ends)
                tgt,
                start=start,
                fs=fs,
                robot_force=tc["handle_force_cmd"][:e],
                patient_force=tc["interaction_force"][:e] if force_measured else None,
                end=e,
            )
            met["reach_distance"] = float(np.linalg.norm(np.asarray(tgt, float) - start))
            # no movement: the hand never went the start zone's size (segmentation: held
            # still, a tremor, a drift); None where that cannot be told (positions missing)
            moved = bool(math.isfinite(met["reaction_time"])) if analysable(pos) else None
        else:
            moved = None  # (shapes)
            mv = np.flatnonzero(phase == int(Phase.MOVEMENT))
            s0, e = (int(mv[0]), int(mv[-1]) + 1) if mv.size >= 8 else (0, nb)
            met = shape_metrics(tc["hand_pos"][s0:e], tc["target_pos"][s0:e], exercise=name, fs=fs)
            f = m.interaction_force(tc["interaction_force"][s0:e])
            if not force_measured:
                f = {"mean": float("nan"), "peak": float("nan")}
            met["interaction_force_mean"], met["interaction_force_peak"] = f["mean"], f["peak"]
            if e - s0 >= 3:
                vel = m.velocity(tc["hand_pos"][s0:e], fs, None)
                w = m.robot_work(tc["handle_force_cmd"][s0:e], vel, fs)
                met["robot_work_assisting"] = w["assisting"]
                met["robot_work_resisting"] = w["resisting"]
        interrupted = _longest_run(hold[s0:e]) / fs > MAX_BRIDGED_GAP_S
        if gap_s > MAX_BRIDGED_GAP_S or interrupted:
            met = dict.fromkeys(met, float("nan"))
            moved = None
        met["assist_level"] = float(level)
        met["success"] = float(k in successes) if successes is not None else float("nan")
        if kind == "reach":
            z, score = score_trial(met, cohort)
        else:
            z, score = {}, float("nan")
        out.append(
            {
                "trial_index": k,
                "exercise": name,
                "kind": kind,
                "t_start_s": float((cols["t_ns"][a] - cols["t_ns"][0]) / 1e9),
                "duration_s": float((nb - int(hold.sum())) / fs),  # (held: not active)
                "analysed_s": float((e - s0) / fs),
                "frames_filled": filled,
                "longest_gap_s": gap_s,
                "assisted": level not in UNASSISTED_LEVELS,
                "assist_level": level,
                "metrics": met,
                "z": z,
                "score": score,
                "moved": moved,
                "interrupted": interrupted,
            }
        )
    return out


def _held_frames(tc: dict[str, np.ndarray], held: list[tuple[float, float]] | None) -> np.ndarray:
    """Which of a trial's frames are held: paused (inside a span of ``held``) or faulted."""
    ff = tc.get("fault_flags")
    hold = np.zeros(len(tc["t_ns"]), bool) if ff is None else np.asarray(ff) != 0
    if held:
        t = tc["t_ns"].astype(np.int64)
        for t0, t1 in held:
            hold |= (t >= t0) & (t < t1)
    return hold


def _longest_run(mask: np.ndarray) -> int:
    """The length of the longest run of True in ``mask``."""
    from rehabdata.analysis.segmentation import _runs_below

    starts, ends = _runs_below(mask)
    return int((ends - starts).max()) if starts.size else 0


#: the longest gap [s] in a trial's frames that :func:`analyze_trials` bridges (the loop skips a
#: deadline when the host stalls it for more than a period); after a longer one the trial's
#: metrics are nan
MAX_BRIDGED_GAP_S = 0.04


def _uniform_trial(
    cols: dict[str, np.ndarray], a: int, b: int, fs: float
) -> tuple[dict[str, np.ndarray], int, float]:
    """Frames ``a:b`` of ``cols`` on the uniform grid at ``fs`` the metrics assume: where the
    recording lacks frames (a step of ``t_ns`` longer than 1.5 periods) they are filled in,
    floats linearly in time, integers (phase, level, ids) with the frame before. Returns the
    columns, the number of frames filled in and the longest step between recorded frames [s]
    (0 for one frame). Without a gap the columns are the recorded ones, unchanged."""
    tc = {n: v[a:b] for n, v in cols.items()}
    t = tc["t_ns"].astype(np.int64)
    if t.size < 2:
        return tc, 0, 0.0
    steps = np.diff(t)
    longest = float(steps.max()) * 1e-9
    period_ns = 1e9 / fs
    if steps.max() <= 1.5 * period_ns or not np.all(steps > 0):
        return tc, 0, longest
    n = int(round((t[-1] - t[0]) / period_ns)) + 1
    grid = t[0] + np.round(np.arange(n) * period_ns).astype(np.int64)
    grid[-1] = t[-1]
    prev = np.searchsorted(t, grid, side="right") - 1
    out: dict[str, np.ndarray] = {"t_ns": grid}
    tf = (t - t[0]).astype(float)
    gf = (grid - t[0]).astype(float)
    for name, v in tc.items():
        if name == "t_ns":
            continue
        if np.issubdtype(v.dtype, np.floating):
            flat = v.reshape(len(t), -1)
            cols2 = [np.interp(gf, tf, flat[:, j]) for j in range(flat.shape[1])]
            out[name] = np.stack(cols2, axis=1).reshape((n, *v.shape[1:])).astype(v.dtype)
        else:
            out[name] = v[prev]
    return out, n - len(t), longest


def _columns(frames) -> dict[str, np.ndarray]:
    """Structured frames or a flat DataFrame -> arrays per field used here."""
    if isinstance(frames, np.ndarray) and frames.dtype.names:
        names = frames.dtype.names
        return {n: np.asarray(frames[n]) for n in (*_FIELDS, *_OPTIONAL) if n in names}
    from rehabdata.schema import FIELD_BY_NAME, _unit_token

    out = {}
    for n in (*_FIELDS, *_OPTIONAL):
        f = FIELD_BY_NAME[n]
        unit = f"_{_unit_token(f.unit)}" if f.unit else ""
        if n in _OPTIONAL and f"{n}{unit}" not in frames:
            continue
        if f.shape == (1,):
            out[n] = frames[f"{n}{unit}"].to_numpy()
        else:
            out[n] = np.column_stack([frames[f"{n}_{e}{unit}"].to_numpy() for e in f.element_names])
    return out


_FIELDS = (
    "t_ns",
    "trial_index",
    "exercise_id",
    "phase",
    "hand_pos",
    "target_pos",
    "assist_level",
    "handle_force_cmd",
    "interaction_force",
)
#: fields used where a recording has them (frames made by hand may not)
_OPTIONAL = ("fault_flags",)


def patient_force_measured(meta: Mapping[str, Any]) -> bool:
    """Whether a session's frames measured the patient's force on the handle: not where its
    robot has no force sensor (``robot.has_force_sensor`` false in the manifest; the five-bar
    prototype's default). Unknown (no robot recorded): taken as measured."""
    robot = meta.get("robot") if isinstance(meta, Mapping) else None
    return not (isinstance(robot, Mapping) and robot.get("has_force_sensor") is False)


def analyze_session(session, *, cohort=None, prescription: PatientConfig | None = None) -> dict:
    """Per-trial metrics and the session summary of a loaded session
    (:func:`rehabdata.datasets.loaders.load_session`): dose, then quality scored apart for
    unassisted and assisted trials. The result is what the catalog stores."""
    meta = dict(getattr(session, "meta", {}) or {})
    frames = session.frames
    events = session.events
    fs = float(meta.get("fs") or meta.get("rate_hz") or 0) or _fs_from(frames)
    targets, starts, succ = {}, {}, set()
    pauses: list[tuple[int, bool]] = []
    rows = events.to_dict("records") if hasattr(events, "to_dict") else list(events or [])
    for e in rows:
        data = e.get("data") or {}
        if isinstance(data, str):
            try:
                data = json.loads(data)
            except ValueError:
                data = {}
        if e.get("kind") == "TRIAL_START":
            goal = data.get("target", data.get("goal"))  # synthetic: target; plan runner: goal
            if goal is not None:
                targets[int(e["trial_index"])] = goal
            if "start" in data:
                starts[int(e["trial_index"])] = data["start"]
        elif e.get("kind") == "SUCCESS":
            succ.add(int(e["trial_index"]))
        elif e.get("kind") in ("PAUSE", "RESUME"):
            t = m.finite_or_none(e.get("t_ns"))  # (None: missing, NaN from a table)
            if t is not None:
                pauses.append((int(t), e["kind"] == "PAUSE"))
    held, since = [], None  # the paused spans, PAUSE to RESUME (to the end if none came)
    for t, on in sorted(pauses):
        if on and since is None:
            since = t
        elif not on and since is not None:
            held.append((since, t))
            since = None
    if since is not None:
        held.append((since, math.inf))
    # a session loaded from its LeRobot dataset alone has the trials' boundaries (derived
    # events) but not their results: success unknown (NaN), not every trial failed
    known = meta.get("source") != "lerobot"
    trials = analyze_trials(
        frames, fs, targets=targets, starts=starts, successes=succ if known else None,
        cohort=cohort, force_measured=patient_force_measured(meta), held=held,
    )  # fmt: skip
    reach = [t for t in trials if t.get("kind", "reach") == "reach"]
    un = [t for t in reach if not t["assisted"]]
    asd = [t for t in reach if t["assisted"]]
    return {
        "session_id": meta.get("session_id", ""),
        "patient_id": meta.get("patient_id", ""),
        "fs": fs,
        "filter": m.FILTER_DESCRIPTION,
        "trials": trials,
        "summary": {
            "dose": dose(trials, prescription),
            "unassisted": summarise(un),
            "assisted": summarise(asd),
            "exercises": summarise_exercises(trials),
            "split_half": split_half(un),
            "bootstrap_se": bootstrap_se(un),
        },
    }


def split_half(trials: list[dict[str, Any]]) -> dict[str, tuple[float, float]]:
    """Session values (medians) from the even and the odd trials: two repeated measurements of
    the same state, from which progress.py estimates the test-retest SEM."""
    a, b = trials[0::2], trials[1::2]
    out = {}
    for k in (*SCORED, "score"):

        def val(ts, k=k):
            return _nanmedian([t["score"] if k == "score" else t["metrics"].get(k) for t in ts])

        out[k] = (val(a), val(b))
    return out


#: Bootstrap resamples for :func:`bootstrap_se` (seeded: the same trials give the same SE).
BOOTSTRAP_N = 200


def bootstrap_se(
    trials: list[dict[str, Any]], n_boot: int = BOOTSTRAP_N, seed: int = 0
) -> dict[str, float]:
    """Bootstrap standard error of each session value (the median over trials, as in
    :func:`summarise`): the SD of the median over ``n_boot`` resamples of the trials with
    replacement (Efron & Tibshirani, An Introduction to the Bootstrap, 1993, ch. 6). It is the
    within-session part of the test-retest SEM (:mod:`rehabdata.analysis.progress`); nan with
    fewer than 3 finite trial values."""
    rng = np.random.default_rng(seed)
    out = {}
    for k in (*SCORED, "score"):
        x = np.array([t["score"] if k == "score" else t["metrics"].get(k) for t in trials], float)
        x = x[np.isfinite(x)]
        if x.size < 3:
            out[k] = float("nan")
            continue
        idx = rng.integers(0, x.size, (n_boot, x.size))
        out[k] = float(np.std(np.median(x[idx], axis=1), ddof=1))
    return out


def _fs_from(frames) -> float:
    t = _columns(frames)["t_ns"] if len(frames) else np.array([0, 4_000_000])
    d = np.diff(t.astype(np.int64))
    return 1e9 / float(np.median(d)) if d.size else 250.0
