"""The session app's live feed, taken on the recorder side (never from the control loop).

The recorder process (:func:`rehabdata.recorders.process.recorder_main`) calls an
:class:`AppTap` after each drain of the shared-memory rings. The tap puts on a
``multiprocessing`` queue every event, and the newest frame at most :data:`RATE_HZ` times a
second, as small plain dicts (the app process turns them into the page's state messages, see
:mod:`rehabdata.app.backend`). It also copies what the screen shows (the status block's
``screen``, the same value the virtual patient sees) at the time of the frame.

A put never blocks the recorder: the queue is unbounded and drained by the app; if it is broken
(the app went away) the tap stops publishing and the recording goes on.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

RATE_HZ = 60.0


def frame_message(f: np.void, screen: Any = None) -> dict[str, Any]:
    """The fields the app needs from one frame, as plain Python values."""
    return {
        "t_ns": int(f["t_ns"]),
        "tick": int(f["tick"]),
        "hand": [float(f["hand_pos"][0]), float(f["hand_pos"][1])],
        "q": [float(f["joint_angle"][0]), float(f["joint_angle"][1])],
        "target_pos": [float(f["target_pos"][0]), float(f["target_pos"][1])],
        "trial_index": int(f["trial_index"]),
        "phase": int(f["phase"]),
        "exercise_id": int(f["exercise_id"]),
        "assist_level": int(f["assist_level"]),
        "stiffness": float(f["stiffness"]),
        "damping": float(f["damping"]),
        "fault_flags": int(f["fault_flags"]),
        "safety_flags": int(f["safety_flags"]),
        "screen": screen,
    }


class AppTap:
    """Publishes events and the newest frame (throttled) to ``queue`` (see the module)."""

    def __init__(self, queue: Any, shm: Any, rate_hz: float = RATE_HZ) -> None:
        self.queue, self.shm = queue, shm
        self.period_ns = int(1e9 / rate_hz)
        self.next_ns = 0
        self.pending: np.void | None = None
        self.frames = 0
        self.broken = False

    def _put(self, msg: dict[str, Any]) -> None:
        if self.broken:
            return
        try:
            self.queue.put_nowait(msg)
        except (OSError, ValueError, AssertionError):
            self.broken = True

    def _screen(self) -> list[float] | None:
        st = self.shm.status
        if not int(st["screen_on"]):
            return None
        s = st["screen"]
        return [float(s[0]), float(s[1])]

    def __call__(self, events: list[dict[str, Any]], frames: np.ndarray) -> None:
        if events:
            self._put({"kind": "events", "events": events})
        if len(frames):
            self.frames += len(frames)
            self.pending = frames[-1]
        now = time.monotonic_ns()
        if self.pending is not None and now >= self.next_ns:
            self.next_ns = now + self.period_ns
            msg = frame_message(self.pending, self._screen())
            msg.update(kind="frame", frames=self.frames)
            self._put(msg)
            self.pending = None

    def flush(self) -> None:
        """Publish the last frame held back by the throttle, then an end marker."""
        self.next_ns = 0
        self([], np.zeros(0))
        self._put({"kind": "end", "frames": self.frames})
