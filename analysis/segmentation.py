"""Segmentation of a reaching trial into reaction, movement, correction and hold phases.

METRICS.md (after Kinarm Standard Tests, Visually Guided Reaching):

- onset: the speed first exceeds a threshold after the target appears; the threshold is 10 % of
  the trial's peak speed, or an absolute speed (0.02-0.03 m/s) when ``abs_threshold`` is given.
  If the hand is already above threshold when the target appears, the onset is the last
  sub-threshold sample before it, so the reaction time is negative (the patient moved early);
- primary offset: the first sample after onset from which the speed stays below the threshold
  for ``hold_s`` (100 ms);
- final offset: the start of the last sub-threshold stretch that lasts ``hold_s`` (or the trial
  end, when the trial ends while moving: ``complete`` is False);
- phases: REACTION = target appearance .. onset, MOVEMENT = onset .. primary offset,
  CORRECTION = primary offset .. final offset, HOLD = final offset .. trial end.

Indices are sample indices into the trial's arrays; ``Segments`` converts to seconds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from rehabdata.analysis.metrics import MetricError

from rehabdata.schema import Phase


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


def segment_reach(
    speed,
    fs: float,
    *,
    target_on: int = 0,
    rel_threshold: float = 0.10,
    abs_threshold: float | None = None,
    hold_s: float = 0.100,
) -> Segments:
    """Segment one trial's speed profile [m/s] sampled at ``fs`` [Hz] (rules in module doc).

    ``target_on`` is the sample at which the target appeared. NaN samples count as below
    threshold. Raises :class:`MetricError` for empty input or ``target_on`` out of range.
    """
    v = np.asarray(speed, dtype=float).reshape(-1)
    n = v.size
    if n == 0:
        raise MetricError("cannot segment an empty trial")
    if fs <= 0:
        raise MetricError(f"sampling rate fs must be positive, got {fs}")
    if not 0 <= target_on < n:
        raise MetricError(f"target_on = {target_on} outside the trial (0..{n - 1})")
    v = np.where(np.isfinite(v), v, 0.0)
    peak = float(v[target_on:].max())
    th = float(abs_threshold) if abs_threshold is not None else rel_threshold * peak
    none = Segments(n, float(fs), target_on, None, None, None, th, False)
    if peak <= 0 or peak <= th:
        return none
    above = v > th
    if above[target_on]:
        before = np.flatnonzero(~above[: target_on + 1])
        onset = int(before[-1]) + 1 if before.size else 0
    else:
        onset = target_on + int(np.argmax(above[target_on:]))
    need = max(1, int(round(hold_s * fs)))
    starts, ends = _runs_below(~above)
    # sub-threshold runs after onset long enough (or reaching the trial end)
    ok = (starts > onset) & (((ends - starts) >= need) | (ends == n))
    # a run that reaches the end but is shorter than hold_s: the trial ended early
    long_enough = ok & ((ends - starts) >= need)
    if not np.any(ok):
        return Segments(n, float(fs), target_on, onset, n, n, th, False)
    offset = int(starts[np.argmax(ok)])
    final = int(starts[ok][-1])
    complete = bool(long_enough[ok][-1])
    # corrections begin only with movement after the primary offset
    if not np.any(above[offset:final]):
        final = offset
    return Segments(n, float(fs), target_on, onset, offset, final, th, complete)
