"""Real-time helpers for the control process: SCHED_FIFO, CPU affinity, mlockall, gc freeze.

Each request is tried on its own; what the OS refuses is reported, never fatal, so the loop runs
anywhere (a laptop without privileges, a container) and says what it could not get.

Linux calls: ``sched_setscheduler(2)`` with ``SCHED_FIFO`` (needs CAP_SYS_NICE or an rtprio
rlimit), ``sched_setaffinity(2)``, ``mlockall(2)`` with ``MCL_CURRENT | MCL_FUTURE`` (needs
CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK), and CPython's ``gc.freeze()`` (3.7+) followed by
``gc.disable()`` so no collector pause lands in a tick.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass
class RtReport:
    """What :func:`acquire` obtained, and why it did not get the rest."""

    sched_fifo: bool = False
    priority: int = 0
    affinity: list[int] | None = None
    mlockall: bool = False
    gc_frozen: bool = False
    refused: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "sched_fifo": self.sched_fifo,
            "priority": self.priority,
            "affinity": self.affinity,
            "mlockall": self.mlockall,
            "gc_frozen": self.gc_frozen,
            "refused": dict(self.refused),
        }

    def summary(self) -> str:
        got = [
            n
            for n, ok in (
                (f"SCHED_FIFO {self.priority}", self.sched_fifo),
                (f"CPU {self.affinity}", self.affinity is not None),
                ("mlockall", self.mlockall),
                ("gc frozen", self.gc_frozen),
            )
            if ok
        ]
        text = "real-time: " + (", ".join(got) if got else "nothing")
        if self.refused:
            text += "; not granted: " + "; ".join(f"{k} ({v})" for k, v in self.refused.items())
        return text


def default_cpu() -> int | None:
    """The last CPU this process may run on (the first one usually takes the interrupts)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return cpus[-1] if len(cpus) > 1 else None


def acquire(
    *,
    priority: int = 50,
    cpu: int | None = -1,
    lock_memory: bool = True,
    freeze_gc: bool = True,
    fifo: bool = True,
) -> RtReport:
    """Ask for what a real-time loop wants; return what was granted.

    ``cpu=-1`` pins to :func:`default_cpu`, ``None`` leaves the affinity alone.
    """
    rep = RtReport()
    if fifo:
        try:
            prio = max(os.sched_get_priority_min(os.SCHED_FIFO), priority)
            prio = min(os.sched_get_priority_max(os.SCHED_FIFO), prio)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            rep.sched_fifo, rep.priority = True, prio
        except (AttributeError, OSError) as e:
            rep.refused["sched_fifo"] = _why(e)
    if cpu is not None:
        target = default_cpu() if cpu == -1 else cpu
        if target is None:
            rep.refused["affinity"] = "only one CPU available"
        else:
            try:
                os.sched_setaffinity(0, {target})
                rep.affinity = [target]
            except (AttributeError, OSError) as e:
                rep.refused["affinity"] = _why(e)
    if lock_memory:
        err = _mlockall()
        if err is None:
            rep.mlockall = True
        else:
            rep.refused["mlockall"] = err
    if freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        rep.gc_frozen = True
    return rep


def release(rep: RtReport) -> None:
    """Undo what :func:`acquire` changed in this process (gc, scheduler, memory lock)."""
    if rep.gc_frozen:
        gc.unfreeze()
        gc.enable()
        rep.gc_frozen = False
    if rep.sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
        rep.sched_fifo = False
    if rep.mlockall:
        libc = _libc()
        if libc is not None:
            libc.munlockall()
        rep.mlockall = False


def _why(e: BaseException) -> str:
    if isinstance(e, PermissionError):
        return "permission denied"
    if isinstance(e, AttributeError):
        return "not supported on this OS"
    return str(e) or type(e).__name__


def _libc():
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


def _mlockall() -> str | None:
    libc = _libc()
    if libc is None or not hasattr(libc, "mlockall"):
        return "no libc mlockall"
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return os.strerror(err) if err else "failed"
    return None
