"""Everything one recorded session writes, fed by frame batches and events.

:class:`SessionWriter` owns the session folder's writers: the MCAP stream (every frame and
event), the LeRobot dataset (one episode per trial, committed when the trial ends) and the
manifest (written at the start, completed by :meth:`SessionWriter.close`). The recorder process
(:mod:`rehabdata.recorders.process`) and :func:`rehabdata.session.write_session_from_frames`
both drive it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata.schema import EventKind

from .lerobot_writer import LeRobotFastWriter
from .manifest import finish_manifest, new_manifest, session_info, utc_after, write_manifest
from .mcap_writer import McapSessionWriter

MCAP_NAME = "session.mcap"
LEROBOT_DIR = "lerobot"


def default_task(
    exercise_id: int, plan: dict[str, Any] | None = None, level: int | None = None
) -> str:
    """The task string of an exercise: its name from the exercise registry (or the plan), and
    the assistance level (0, off, to 4) when known: ``"centre_out, level 2"``;
    ``"exercise <id>"`` for an id nobody knows."""
    name = None
    try:
        from rehabdata.exercises import EXERCISES  # name -> id

        name = next((n for n, i in EXERCISES.items() if i == int(exercise_id) and i), None)
    except Exception:  # noqa: BLE001 - a bare install still names tasks
        name = None
    if name is None and plan:
        names = plan.get("exercise_names") or {}
        name = names.get(str(int(exercise_id))) or names.get(int(exercise_id))
        if name is None and plan.get("exercise"):
            name = str(plan["exercise"])
    text = str(name) if name else f"exercise {int(exercise_id)}"
    return f"{text}, level {int(level)}" if level in (0, 1, 2, 3, 4) else text


def trial_task(trial: np.ndarray, plan: dict[str, Any] | None = None) -> str:
    """:func:`default_task` of one trial's frames: its exercise, and the assistance level most
    of its frames were at."""
    levels = np.asarray(trial["assist_level"], dtype=np.int64)
    level = int(np.bincount(levels[levels >= 0]).argmax()) if (levels >= 0).any() else None
    return default_task(int(trial["exercise_id"][0]), plan, level)


def channel_widths(events: Iterable[Mapping[str, Any]]) -> dict[int, float]:
    """Trial index -> the full width [m] of the channel its TRIAL_START event records (0: no
    channel; the width after the plan's and the specialist's overrides). Trials without such
    an event, or with a width that is not a finite number, are left out."""
    out: dict[int, float] = {}
    for e in events:
        if e.get("kind") not in ("TRIAL_START", EventKind.TRIAL_START):
            continue
        w = (e.get("data") or {}).get("channel_width")
        if not isinstance(w, bool) and isinstance(w, int | float) and math.isfinite(w):
            out[int(e.get("trial_index", -1))] = max(float(w), 0.0)
    return out


class TrialSplitter:
    """Cut a frame stream into trials: maximal runs of equal ``trial_index >= 0``.

    :meth:`feed` returns the trials that ended inside the batch; :meth:`flush` the one in
    progress.
    """

    def __init__(self) -> None:
        self._parts: list[np.ndarray] = []
        self._current = -1

    @property
    def in_progress(self) -> int:
        return self._current

    def feed(self, frames: np.ndarray) -> list[np.ndarray]:
        done: list[np.ndarray] = []
        if len(frames) == 0:
            return done
        tr = frames["trial_index"]
        cuts = np.flatnonzero(tr[1:] != tr[:-1]) + 1
        starts = np.concatenate(([0], cuts))
        ends = np.concatenate((cuts, [len(frames)]))
        for a, b in zip(starts, ends, strict=True):
            k = int(tr[a])
            if k != self._current:
                if self._parts:
                    done.append(np.concatenate(self._parts))
                self._parts = []
                self._current = k
            if k >= 0:
                self._parts.append(frames[a:b].copy())
        return done

    def flush(self) -> np.ndarray | None:
        out = np.concatenate(self._parts) if self._parts else None
        self._parts = []
        self._current = -1
        return out


class SessionWriter:
    """Write one session folder (which must be new): manifest, session.mcap, lerobot/.

    The MCAP chunk is closed every ``flush_period_s`` (0.75 s) so that, with the recorder's
    drain batch of at most 64 frames (0.26 s), a crash loses at most about one second.
    """

    def __init__(
        self,
        folder: str | Path,
        *,
        session_id: str,
        patient_id: str,
        cfg: Any,
        plan: dict[str, Any] | None = None,
        calibration: dict[str, Any] | None = None,
        lerobot: bool = True,
        json_frames: bool = True,
        fsync: bool = True,
        task_for: Callable[[np.ndarray], str] | None = None,
        started_utc: str | None = None,
        flush_period_s: float = 0.75,
        reserved: bool = False,
    ) -> None:
        self.folder = Path(folder)
        self.plan = plan or {}
        # a given start time (a simulated programme) also dates the end: start + duration
        self.started_utc = started_utc
        self.session_id, self.patient_id = session_id, patient_id
        self.manifest = new_manifest(session_id, patient_id, cfg, self.plan, started_utc)
        if reserved:  # made empty by the caller (rehabdata.session.reserve_session_folder)
            if not self.folder.is_dir() or self.folder.is_symlink() or any(self.folder.iterdir()):
                raise FileExistsError(f"{self.folder}: the reserved session folder is not empty")
        else:
            self.folder.mkdir(parents=True, exist_ok=False)
        write_manifest(self.folder, self.manifest)
        rate = float(cfg.control.rate_hz)
        info = {**session_info(self.manifest), "rate_hz": rate}
        self.mcap = McapSessionWriter(
            self.folder / MCAP_NAME,
            info,
            config=cfg.to_dict(),
            calibration=calibration or {"robot": cfg.to_dict()["robot"]},
            json_frames=json_frames,
            fsync=fsync,
            flush_period_s=flush_period_s,
        )
        self.lerobot = (
            LeRobotFastWriter(
                self.folder / LEROBOT_DIR,
                fps=int(round(rate)),
                robot_type=cfg.robot.model,
                repo_id=f"rehabdata/{session_id}",
                fsync=fsync,
            )
            if lerobot
            else None
        )
        self.task_for = task_for or (lambda trial: trial_task(trial, self.plan))
        self.splitter = TrialSplitter()
        self._widths: dict[int, float] = {}  # trial index -> channel width, from TRIAL_START
        self.trials = 0
        self.ring_overflows = 0
        self._t_first: int | None = None
        self._t_last: int | None = None
        self.closed = False

    def write_frames(self, frames: np.ndarray) -> None:
        if len(frames):
            if self._t_first is None:
                self._t_first = int(frames["t_ns"][0])
            self._t_last = int(frames["t_ns"][-1])
        self.mcap.write_frames(frames)
        for trial in self.splitter.feed(frames):
            self._episode(trial)

    def _episode(self, trial: np.ndarray) -> None:
        self.trials += 1
        width = self._widths.pop(int(trial["trial_index"][0]), math.nan)
        if self.lerobot is not None:
            # the archive first: what the dataset holds (fsynced at its commit) the MCAP must
            # hold too, so its chunk with the trial's last frames and TRIAL_END is closed
            self.mcap.flush()
            self.lerobot.add_episode(
                trial, self.task_for(trial), width,
                session_id=self.session_id, patient_id=self.patient_id,
            )  # fmt: skip

    def write_event(self, event: dict[str, Any]) -> None:
        self.mcap.write_event(event)
        self._widths.update(channel_widths((event,)))

    def counts(self) -> dict[str, Any]:
        fr = self.mcap.frames_written
        return {
            "frames": fr,
            "events": self.mcap.events_written,
            "trials": self.trials,
            "episodes": self.lerobot.total_episodes if self.lerobot else 0,
            "lerobot_frames": self.lerobot.total_frames if self.lerobot else 0,
            "ring_overflows": self.ring_overflows,
            "mcap_flushes": self.mcap.flushes,
            "duration_s": (
                (self._t_last - self._t_first) / 1e9 if self._t_first is not None else 0.0
            ),
        }

    def close(self, status: str = "complete", **extra: Any) -> dict[str, Any]:
        """Commit the trial in progress, close the MCAP, complete the manifest."""
        if self.closed:
            return self.manifest
        last = self.splitter.flush()
        if last is not None:
            self._episode(last)
        counts = self.counts()
        if self.started_utc and "ended_utc" not in extra:
            extra["ended_utc"] = utc_after(self.started_utc, counts["duration_s"])
        # (locked until the manifest is complete: `rehab recover` of a session whose MCAP is
        # closed and whose manifest still says recording would race this write)
        self.mcap.close({"status": status, "counts": counts}, keep_lock=True)
        self.closed = True
        try:
            self.manifest = finish_manifest(self.folder, self.manifest, status, counts, **extra)
        finally:
            self.mcap.unlock()
        return self.manifest
