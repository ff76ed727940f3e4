"""Segmentation of a reaching trial into reaction, movement, correction and hold phases.

METRICS.md (after Kinarm Standard Tests, Visually Guided Reaching):

- onset, speed-only rule (``pos`` not given): the speed first exceeds a threshold after the
  target appears; the threshold is 10 % of the trial's peak speed, or an absolute speed
  (0.02-0.03 m/s) when ``abs_threshold`` is given. If the hand is already above threshold when
  the target appears, the onset is the last sub-threshold sample before it, so the reaction
  time is negative (the patient moved early);
- onset, start-zone rule (``pos`` given; what :func:`rehabdata.analysis.scores.trial_metrics`
  uses): a tremor or a small oscillation about the start position crosses a speed threshold
  but does not carry the hand anywhere, so the movement is first recognised by the hand
  *leaving the start zone*: its displacement from ``start`` along the start -> target
  direction exceeds ``start_zone`` (default :data:`START_ZONE_FRACTION` = 10 % of the
  start-target distance, e.g. 1.4 cm for a 0.14 m reach). From that exit the onset is found by
  searching *backwards* for the last sample at which the onset speed was at or below the
  threshold (10 % of its peak, or ``abs_threshold``); the onset is the sample after it. This
  is the two-step rule of the reaching literature: detect the movement with a criterion noise
  cannot meet, then date it by the last threshold crossing before (Teasdale et al., J Mot
  Behav 25(2) 1993 on onset detected after the fact; Coderre et al., Neurorehabil Neural
  Repair 24(6) 2010, Kinarm VGR: onset searched back from the movement, reaction time from
  target appearance). The onset speed is taken from positions low-passed at ``onset_fc``
  (zero-phase Butterworth, :data:`ONSET_FC` = 5 Hz in ``trial_metrics``), for the onset only:
  the metrics keep the 10 Hz filter. A hand that never goes as far as the start zone's size
  from where it was at the trial's first sample made no reach, whatever its speed did (held
  still with sensor noise, a tremor, a drift of a few millimetres): the trial has no
  movement (``onset_rule`` "in_zone"), rather than an "onset" in noise whose path-length
  ratio and smoothness read hundreds of standard deviations off. A hand that goes that far
  but never along the start -> target direction (the wrong way) gets the speed-only rule. The
  search may go back before the target appeared (negative reaction time);
- primary offset: the first sample after onset from which the hand stays at rest for ``hold_s``
  (100 ms). At rest: the speed is at or below the threshold, or (with ``pos``) the hand goes
  nowhere: its extent over :data:`REST_WINDOW_S` centred on the sample is at most the threshold
  times the window's duration (the speed rule applied to where the hand got to, which for a
  steady movement is its speed) and at most ``rel_threshold`` of the hand's excursion. A
  tremor while the hand holds at the target keeps the speed above threshold but goes nowhere:
  without this the movement ran on through the hold;
- final offset: the start of the last sub-threshold stretch that lasts ``hold_s`` (or the trial
  end, when the trial ends while moving: ``complete`` is False);
- phases: REACTION = target appearance .. onset, MOVEMENT = onset .. primary offset,
  CORRECTION = primary offset .. final offset, HOLD = final offset .. trial end.

Indices are sample indices into the trial's arrays; ``Segments`` converts to seconds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from rehabdata.analysis.metrics import MetricError, lowpass
from rehabdata.schema import Phase

#: Start zone of the start-zone onset rule, as a fraction of the start-target distance.
START_ZONE_FRACTION = 0.10
#: Window [s] of the rest rule (a hand that goes nowhere is at rest, whatever its speed): at
#: least a period of a 4-5 Hz tremor, so that its to and fro is seen as going nowhere.
REST_WINDOW_S = 0.25
#: Low-pass cut-off [Hz] of the onset speed (onset detection only; metrics use 10 Hz).
ONSET_FC = 5.0


@dataclass(frozen=True)
class Segments:
    """Phase boundaries of one trial (sample indices; ``onset`` is None without movement)."""

    n: int
    fs: float
    target_on: int
    onset: int | None
    offset: int | None  # end of the primary movement
    final_offset: int | None  # end of the last correction
    threshold: float
    complete: bool
    onset_threshold: float | None = None  # threshold of the onset speed (None: ``threshold``)
    onset_rule: str = "speed"  # "speed", "start_zone" or "in_zone" (no reach; module doc)

    @property
    def moved(self) -> bool:
        return self.onset is not None

    @property
    def reaction_time(self) -> float:
        """Onset - target appearance [s] (negative: moved early); nan without movement."""
        return (self.onset - self.target_on) / self.fs if self.moved else float("nan")

    @property
    def movement_time(self) -> float:
        """Onset to final offset [s] (primary movement plus corrections)."""
        return (self.final_offset - self.onset) / self.fs if self.moved else float("nan")

    @property
    def primary_time(self) -> float:
        return (self.offset - self.onset) / self.fs if self.moved else float("nan")

    @property
    def correction_time(self) -> float:
        return (self.final_offset - self.offset) / self.fs if self.moved else float("nan")

    @property
    def hold_time(self) -> float:
        return (self.n - self.final_offset) / self.fs if self.moved else float("nan")

    def phases(self) -> np.ndarray:
        """A :class:`rehabdata.schema.Phase` label (int8) for every sample."""
        out = np.full(self.n, int(Phase.IDLE), dtype=np.int8)
        if not self.moved:
            out[self.target_on :] = int(Phase.REACTION)
            return out
        out[min(self.target_on, self.onset) : self.onset] = int(Phase.REACTION)
        out[self.onset : self.offset] = int(Phase.MOVEMENT)
        out[self.offset : self.final_offset] = int(Phase.CORRECTION)
        out[self.final_offset :] = int(Phase.HOLD)
        return out

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(
            reaction_time=self.reaction_time,
            movement_time=self.movement_time,
            correction_time=self.correction_time,
            hold_time=self.hold_time,
        )
        return d


def _runs_below(below: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of True in ``below``."""
    d = np.diff(np.concatenate(([0], below.astype(np.int8), [0])))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def _going_nowhere(pos: np.ndarray, th: float, need: int, fs: float, most: float) -> np.ndarray:
    """Samples about which the hand's extent over ``need`` samples (the diagonal of the box its
    path fills, so the same in every direction; the window centred, cut at the trial's ends)
    is at most ``th`` [m/s] times the window's duration, and at most ``most`` [m] (a share of
    the hand's excursion: a movement shorter than the window is not at rest for fitting in
    it)."""
    n = pos.shape[0]
    if need < 2 or n < need:
        return np.zeros(n, bool)
    h = need // 2
    p = np.pad(pos, ((h, need - 1 - h), (0, 0)), mode="edge")  # (the edge adds no extent)
    w = np.lib.stride_tricks.sliding_window_view(p, need, axis=0)  # (n, 2, need)
    extent = np.linalg.norm(w.max(axis=2) - w.min(axis=2), axis=1)
    i = np.arange(n)
    covered = np.minimum(i + need - h, n) - np.maximum(i - h, 0)  # samples really in it
    return (extent <= th * (covered - 1) / fs) & (extent <= most)


def _onset_speed(v, pos, fs, onset_fc) -> np.ndarray:
    """Speed for onset detection: from ``pos`` low-passed at ``onset_fc`` (components, so a
    tremor stays an oscillation through zero), else ``v`` itself low-passed."""
    if onset_fc is None or onset_fc >= fs / 2 or v.size < 3:
        if pos is None:
            return v
        return np.linalg.norm(np.gradient(pos, 1.0 / fs, axis=0), axis=1)
    if pos is None:
        return np.maximum(lowpass(v, fs, onset_fc), 0.0)
    p = lowpass(pos, fs, onset_fc)
    return np.linalg.norm(np.gradient(p, 1.0 / fs, axis=0), axis=1)


def _zone_size(start, target, start_zone) -> float | None:
    """The start zone [m]: ``start_zone``, else :data:`START_ZONE_FRACTION` of the start-target
    distance; None without either."""
    if start_zone is not None:
        return float(start_zone)
    if target is None:
        return None
    dist = float(np.linalg.norm(np.asarray(target, float).reshape(2) - start))
    return START_ZONE_FRACTION * dist if dist else None


def _zone_exit(pos, start, target, zone) -> int | None:
    """First sample whose displacement from ``start`` along start -> target exceeds ``zone``
    (the radial distance when there is no target direction); None if the hand stays inside."""
    if zone is None:
        return None
    d = pos - start
    dist = None
    if target is not None:
        u = np.asarray(target, float).reshape(2) - start
        dist = float(np.linalg.norm(u))
    if dist:
        along = d @ (u / dist)
    else:
        along = np.linalg.norm(d, axis=1)
    out = np.flatnonzero(along > zone)
    return int(out[0]) if out.size and out[0] > 0 else None


def segment_reach(
    speed,
    fs: float,
    *,
    target_on: int = 0,
    rel_threshold: float = 0.10,
    abs_threshold: float | None = None,
    hold_s: float = 0.100,
    pos=None,
    start=None,
    target=None,
    start_zone: float | None = None,
    onset_fc: float | None = None,
) -> Segments:
    """Segment one trial's speed profile [m/s] sampled at ``fs`` [Hz] (rules in module doc).

    ``target_on`` is the sample at which the target appeared. NaN samples count as below
    threshold. Raises :class:`MetricError` for empty input or ``target_on`` out of range.

    Robust onset (all optional; without them the speed-only rule, as before): ``pos`` (N, 2)
    hand positions [m] enable the start-zone rule; ``start`` (default ``pos[0]``, the hand at
    the trial start) and ``target`` give the start -> target direction; ``start_zone`` [m]
    (default 10 % of the start-target distance; needed when ``target`` is None, then radial);
    ``onset_fc`` [Hz] low-passes the onset speed (positions if given, else the speed). A hand
    that never goes the zone's size from its first position has no movement; one that never
    leaves the zone toward the target, or is outside it at the first sample, gets the
    speed-only rule.
    """
    v = np.asarray(speed, dtype=float).reshape(-1)
    n = v.size
    if n == 0:
        raise MetricError("cannot segment an empty trial")
    if not fs > 0 or not np.isfinite(fs):  # (NaN too)
        raise MetricError(f"sampling rate fs must be positive, got {fs}")
    if not 0 <= target_on < n:
        raise MetricError(f"target_on = {target_on} outside the trial (0..{n - 1})")
    v = np.where(np.isfinite(v), v, 0.0)
    if pos is not None:
        pos = np.asarray(pos, dtype=float)
        if pos.shape != (n, 2):
            raise MetricError(f"pos must have shape ({n}, 2), got {pos.shape}")
        if not np.all(np.isfinite(pos)):
            pos = None  # the start-zone rule needs a whole path; fall back to speed
    peak = float(v[target_on:].max())
    th = float(abs_threshold) if abs_threshold is not None else rel_threshold * peak
    none = Segments(n, float(fs), target_on, None, None, None, th, False)
    if peak <= 0 or peak <= th:
        return none
    above = v > th
    need = max(1, int(round(hold_s * fs)))
    if pos is not None:
        # a hand that goes nowhere is at rest whatever its speed: a tremor while it holds at
        # the target kept the speed above threshold, and the movement "ran on" through the
        # hold (6-17 speed peaks, no hold). At rest where the hand's extent over hold_s about
        # the sample, over hold_s, is at or below the threshold: the speed rule applied to
        # where the hand got to, which for a steady movement is its speed
        reach = float(np.linalg.norm(pos - pos[0], axis=1).max())  # (the hand's excursion)
        w = max(2, int(round(REST_WINDOW_S * fs)))
        above &= ~_going_nowhere(pos, th, w, float(fs), rel_threshold * reach)
    vo = _onset_speed(v, pos, float(fs), onset_fc)
    th_on = th
    if vo is not v:
        th_on = (
            float(abs_threshold)
            if abs_threshold is not None
            else rel_threshold * float(vo[target_on:].max())
        )
    exit_ = None
    if pos is not None:
        p0 = pos[0] if start is None else np.asarray(start, float).reshape(2)
        zone = _zone_size(p0, target, start_zone)
        # a hand that never went a start zone's size from where it was (held still, a
        # tremor, a drift) made no reach, however its speed crossed a threshold
        if zone is not None and float(np.linalg.norm(pos - pos[0], axis=1).max()) <= zone:
            return Segments(n, float(fs), target_on, None, None, None, th, False, None, "in_zone")
        exit_ = _zone_exit(pos, p0, target, zone)
    if exit_ is not None:
        # the last sample at or below threshold before the hand left the start zone
        before = np.flatnonzero(vo[: exit_ + 1] <= th_on)
        onset = int(before[-1]) + 1 if before.size else 0
        rule = "start_zone"
    else:
        above_on = vo > th_on
        if above_on[target_on]:
            before = np.flatnonzero(~above_on[: target_on + 1])
            onset = int(before[-1]) + 1 if before.size else 0
        else:
            if not above_on[target_on:].any():  # the low-passed speed never crosses its
                above_on = above  # threshold: the onset is where the speed itself does
            onset = target_on + int(np.argmax(above_on[target_on:]))
        rule = "speed"
    extra = (th_on if vo is not v else None, rule)
    starts, ends = _runs_below(~above)
    # the onset speed may cross its threshold before the metric speed does: offsets are runs
    # after the metric speed is above threshold
    moving = onset + int(np.argmax(above[onset:])) if np.any(above[onset:]) else onset
    # sub-threshold runs after onset long enough (or reaching the trial end)
    ok = (starts > moving) & (((ends - starts) >= need) | (ends == n))
    # a run that reaches the end but is shorter than hold_s: the trial ended early
    long_enough = ok & ((ends - starts) >= need)
    if not np.any(ok):
        return Segments(n, float(fs), target_on, onset, n, n, th, False, *extra)
    offset = int(starts[np.argmax(ok)])
    final = int(starts[ok][-1])
    complete = bool(long_enough[ok][-1])
    if above[-1]:  # moving again at the trial's end: the corrections last to the end
        final, complete = n, False
    # corrections begin only with movement after the primary offset
    if not np.any(above[offset:final]):
        final = offset
    return Segments(n, float(fs), target_on, onset, offset, final, th, complete, *extra)
