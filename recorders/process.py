"""The recorder process: drains the shared-memory frame ring into the session writers.

It runs in its own process (``multiprocessing`` spawn), attaches the control loop's
:class:`rehabdata.ring.LoopShm` by name, and repeatedly copies out whatever frames and events
are there (:meth:`FrameRing.read` and :meth:`MessageRing.pop_json` never block the producer) and
hands them to a :class:`~rehabdata.recorders.session_writer.SessionWriter`: MCAP (chunk closed
every second), LeRobot (an episode per finished trial) and an optional live view. A full ring is
never waited on: the producer drops and counts the frame (``FrameRing.overflows``); the recorder
copies that count and the tick gaps it sees into the manifest.

The session ends when the loop's status phase is STOPPED or FAILED (or ``stop`` is set) and the
rings are empty; the manifest is then completed as ``complete`` (STOPPED) or ``interrupted``.
Ctrl-C does not end the recorder (the control loop stops on it, and the recorder then closes
the session). When the process that started it ends (killed, say), the recorder asks the loop
to stop and closes the session once the loop has stopped, or as ``interrupted`` when the
loop's tick has stood still for :data:`ORPHAN_STALE_S`.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

DRAIN_MAX = 64  # 0.26 s at 250 Hz: what a crash can hold in hand, besides the unflushed chunk
IDLE_SLEEP_S = 0.004
#: with the process that started the recorder gone, how long the loop's tick may stand still
#: before the recorder closes the session as interrupted (the control process died too)
ORPHAN_STALE_S = 3.0


def drain_once(
    shm: Any,
    writer: Any,
    live: Any = None,
    last_tick: list[int] | None = None,
    tap: Any = None,
) -> int:
    """Move everything now in the rings into ``writer``; returns the number of frames moved.

    ``tap(events, frames)``, when given, sees the same events and frames after they were
    written (the session app's live feed, :mod:`rehabdata.recorders.app_tap`)."""
    events = shm.events.pop_json()
    for ev in events:
        writer.write_event(ev)
    frames = shm.frames.read(DRAIN_MAX)
    if len(frames):
        # the loop puts a tick's events into their ring before its frame: those of the frames
        # just read that came after the first look go in before the frames too (a TRIAL_END
        # would otherwise miss the flush that precedes its trial's commit to the dataset)
        late = shm.events.pop_json()
        for ev in late:
            writer.write_event(ev)
        if late:
            events = events + late
    if tap is not None:
        tap(events, frames)
    if len(frames):
        if last_tick is not None:
            ticks = frames["tick"]
            prev = last_tick[0]
            gaps = int(np.count_nonzero(np.diff(ticks) > 1)) + int(
                prev >= 0 and ticks[0] > prev + 1
            )
            last_tick[1] += gaps
            last_tick[0] = int(ticks[-1])
        writer.write_frames(frames)
        if live is not None:
            live.log_frames(frames)
    else:
        writer.mcap.maybe_flush()
    return len(frames)


#: the loop's reasons (``LoopResult.reason``) for the end a session was meant to have: the end
#: of its plan, or the run time it was given; a session that ends otherwise (the e-stop, a
#: signal, a fault that did not clear, a failure, a lost process) is closed as interrupted
PLANNED_ENDS = ("end of plan", "duration reached")


def recorder_main(
    shm_name: str,
    folder: str,
    session_id: str,
    patient_id: str,
    cfg_dict: dict[str, Any],
    plan: dict[str, Any] | None = None,
    options: dict[str, Any] | None = None,
    stop: Any = None,
    tap_queue: Any = None,
    cut: Any = None,
) -> None:
    """Entry point of the recorder process (all arguments picklable).

    ``tap_queue`` (a ``multiprocessing`` queue): the newest frame, at most 60 times a second,
    and every event go there too, for the session app (:mod:`rehabdata.recorders.app_tap`)."""
    from rehabdata import rt
    from rehabdata.config import config_from_dict
    from rehabdata.ring import LoopPhase, LoopShm

    from .live import make_live_view
    from .session_writer import SessionWriter

    orphaned = threading.Event()
    rt.watch_parent(orphaned.set)
    opts = options or {}
    cfg = config_from_dict(cfg_dict)
    shm = LoopShm.attach(shm_name)
    writer = SessionWriter(
        Path(folder),
        session_id=session_id,
        patient_id=patient_id,
        cfg=cfg,
        plan=plan,
        lerobot=opts.get("lerobot", True),
        json_frames=opts.get("json_frames", True),
        fsync=opts.get("fsync", True),
        reserved=opts.get("reserved", False),
    )
    live = make_live_view(cfg) if opts.get("live") else None
    if threading.current_thread() is threading.main_thread():  # (the viewer keeps Ctrl-C)
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # the loop stops on Ctrl-C; we close after
        signal.signal(signal.SIGHUP, signal.SIG_IGN)  # (a hang-up too: it reaches the group)
    tap = None
    if tap_queue is not None:
        from .app_tap import AppTap

        tap = AppTap(tap_queue, shm)
    done_phases = (int(LoopPhase.STOPPED), int(LoopPhase.FAILED))
    ticks = [-1, 0]  # last tick, gaps
    phase = -1
    stale_tick, stale_since = -1, 0.0
    try:
        while True:
            moved = drain_once(shm, writer, live, ticks, tap)
            if moved:
                continue
            phase = int(shm.status["phase"])
            stopping = phase in done_phases or (stop is not None and stop.is_set())
            if stopping and shm.frames.available() == 0 and not shm.events.pending():
                break
            if orphaned.is_set():  # no one started us any more: stop the loop, then close
                shm.request_stop()
                tick, now = int(shm.status["tick"]), time.monotonic()
                if tick != stale_tick:
                    stale_tick, stale_since = tick, now
                elif now - stale_since > ORPHAN_STALE_S:
                    phase = -1  # the loop is gone too: interrupted
                    break
            time.sleep(IDLE_SLEEP_S)
        writer.ring_overflows = shm.frames.overflows
        if tap is not None:
            tap.flush()
        # a loop stopped by a signal, or because no one started us any more (its own watch
        # may see that first and stop the loop before ours wakes), did not end as planned
        st = shm.status_dict()
        by_user = cut is not None and cut.is_set()  # (Ctrl-C or SIGTERM of the command)
        reason = str(st["reason"])
        planned = phase == int(LoopPhase.STOPPED) and reason in PLANNED_ENDS
        status = "complete" if planned and not by_user and not orphaned.is_set() else "interrupted"
        if by_user:
            why = "stopped by Ctrl-C or SIGTERM"
        elif orphaned.is_set():  # (the loop's reason is then our own stop request, or none)
            why = "the command that started the session ended"
        elif reason == "estop":
            why = "stopped with the e-stop (STOP)"
        elif phase == int(LoopPhase.FAILED):
            why = f"control loop failed: {st.get('error') or reason or 'no reason given'}"
        elif phase != int(LoopPhase.STOPPED):
            why = "the control loop ended without stopping (its process died)"
        else:
            why = f"control loop: {reason or 'stopped'}"
        extra = {"interruption": {"reason": why}} if status == "interrupted" else {}
        writer.close(
            status,
            ring={"overflows": shm.frames.overflows, "tick_gaps": ticks[1]},
            loop_error=st.get("error", ""),
            **extra,
        )
    finally:
        shm.close()
