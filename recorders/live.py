"""Optional live Rerun view, fed by the recorder process (never by the control loop).

A thin adapter over :class:`rehabdata.analysis.replay.LiveView` (the replay engineer's class):
:func:`make_live_view` returns an object with ``log_frames(batch)`` and ``log_events(events)``,
or ``None`` when Rerun cannot start, so a missing viewer never stops a recording.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from rehabdata.errors import first_line


class _SafeLive:
    """Forward batches to the view; the first error disables it (the recording goes on)."""

    def __init__(self, view: Any) -> None:
        self.view = view

    def log_frames(self, frames: Any) -> None:
        if self.view is None:
            return
        try:
            self.view.log_frames(frames)
        except Exception as e:  # noqa: BLE001 - a viewer problem must not stop recording
            sys.stderr.write(f"rehab: live view stopped: {first_line(e)}\n")
            self.view = None

    def log_events(self, events: list[dict[str, Any]]) -> None:
        if self.view is None or not events:
            return
        try:
            self.view.log_events(events)
        except Exception as e:  # noqa: BLE001
            sys.stderr.write(f"rehab: live view stopped: {first_line(e)}\n")
            self.view = None


def make_live_view(cfg: Any, *, save: str | Path | None = None, spawn: bool = True) -> Any:
    """A live view for ``cfg`` (spawned viewer, or an .rrd file with ``save``), or None."""
    try:
        from rehabdata.analysis.replay import LiveView

        return _SafeLive(LiveView(cfg, spawn=spawn and save is None, save=save))
    except Exception as e:  # noqa: BLE001
        sys.stderr.write(f"rehab: no live view: {first_line(e)}\n")
        return None
