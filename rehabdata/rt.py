"""Real-time helpers for the control process: SCHED_FIFO, CPU affinity, mlockall, gc freeze,
and a CPU kept awake.

Each request is tried on its own; what the OS refuses is reported, never fatal, so the loop runs
anywhere (a laptop without privileges, a container) and says what it could not get.

Linux calls: ``sched_setscheduler(2)`` with ``SCHED_FIFO`` (needs CAP_SYS_NICE or an rtprio
rlimit), ``sched_setaffinity(2)``, ``mlockall(2)`` with ``MCL_CURRENT | MCL_FUTURE`` (needs
CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK), and CPython's ``gc.freeze()`` (3.7+) followed by
``gc.disable()`` so no collector pause lands in a tick.

Keeping the loop's CPU awake (:class:`KeepAwake`) is the user-space form of the kernel's
``idle=poll``: a process at ``SCHED_IDLE`` pinned to the loop's CPU runs whenever the loop
sleeps, so that CPU never halts. On a virtual machine a halted vCPU is woken by its host, and a
busy host does that late: a 1 ms wake-up probe saw 18-35 wake-ups a second more than 1 ms late
(up to 13 ms) on an idle vCPU, and 3 a second (up to 5 ms) on one kept busy
(docs/realtime.md). ``SCHED_IDLE`` runs only when nothing else on that CPU wants to, and any
other thread preempts it at once; on bare metal it keeps the CPU out of its deeper C-states
too. It costs the rest of that core (the loop's spin already takes most of it).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import select
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

MCL_CURRENT, MCL_FUTURE = 1, 2


@dataclass
class RtReport:
    """What :func:`acquire` obtained, and why it did not get the rest."""

    sched_fifo: bool = False
    priority: int = 0
    affinity: list[int] | None = None
    mlockall: bool = False
    gc_frozen: bool = False
    keep_awake: bool = False
    refused: dict[str, str] = field(default_factory=dict)
    #: what release() restores: this thread's CPU mask, and the other threads moved off the CPU
    _prev_mask: set[int] | None = field(default=None, repr=False, compare=False)
    _moved: dict[int, set[int]] = field(default_factory=dict, repr=False, compare=False)
    _awake: KeepAwake | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        return {
            "sched_fifo": self.sched_fifo,
            "priority": self.priority,
            "affinity": self.affinity,
            "mlockall": self.mlockall,
            "gc_frozen": self.gc_frozen,
            "keep_awake": self.keep_awake,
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
                ("CPU kept awake", self.keep_awake),
            )
            if ok
        ]
        text = "real-time: " + (", ".join(got) if got else "nothing")
        if self.refused:
            text += "; not granted: " + "; ".join(f"{k} ({v})" for k, v in self.refused.items())
        return text


def _mask() -> set[int] | None:
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


#: this process's CPUs when rt was imported, before any keep_off narrowed a thread's mask
BASE_MASK = _mask()


def usable_cpus() -> list[int]:
    """The CPUs this process may run on (:data:`BASE_MASK`), sorted; [] where unknown."""
    return sorted(BASE_MASK or _mask() or ())


def default_cpu() -> int | None:
    """The last CPU this process may run on (the first one usually takes the interrupts)."""
    cpus = _mask()
    return max(cpus) if cpus and len(cpus) > 1 else None


def control_cpu(cpu: int | None = -1) -> int | None:
    """The CPU a control loop started from this process should be pinned to, for ``cpu``
    (``-1``: the last of :data:`BASE_MASK`, so that a thread narrowed by :func:`keep_off`, and
    a process it starts, still name the same CPU; None on a single CPU)."""
    if cpu is None:
        return None
    if cpu != -1:
        return cpu
    cpus = BASE_MASK or _mask()
    return max(cpus) if cpus and len(cpus) > 1 else None


def _threads() -> list[int]:
    return threads_of(os.getpid()) or [threading.get_native_id()]


def threads_of(pid: int) -> list[int]:
    """The thread ids of process ``pid`` (empty if it is gone)."""
    try:
        return [int(t) for t in os.listdir(f"/proc/{int(pid)}/task")]
    except OSError:
        return []


def keep_off(cpu: int | None, tids: list[int] | None = None) -> dict[int, set[int]]:
    """Move the threads ``tids`` (default: every thread of this process) off ``cpu``, the
    control loop's CPU, so that nothing of ours runs there between its ticks and its caches stay
    warm (a sleeping loop woken on a CPU that ran the emulator, the recorder or the app computes
    its tick about twice as slowly). A thread allowed only ``cpu`` is left alone, and threads
    started later inherit the mask of the thread that starts them. Returns the previous masks,
    for :func:`restore_affinity`; empty where the OS has no affinity calls."""
    prev: dict[int, set[int]] = {}
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        return prev
    for tid in _threads() if tids is None else tids:
        try:
            mask = os.sched_getaffinity(tid)
            rest = mask - {cpu}
            if rest and rest != mask:
                os.sched_setaffinity(tid, rest)
                prev[tid] = mask
        except OSError:  # the thread ended, or no permission: not ours to insist on
            pass
    return prev


#: CPUs this process keeps off for good (reserve): restore_affinity then leaves threads narrow
_RESERVED: set[int] = set()


def reserve(cpu: int) -> dict[int, set[int]]:
    """Keep this process, and what it starts from now on, off ``cpu`` until :func:`unreserve`
    (the session app does, for its control loops); ``restore_affinity`` does not undo it."""
    _RESERVED.add(cpu)
    return keep_off(cpu)


def unreserve(cpu: int, prev: dict[int, set[int]]) -> None:
    """End :func:`reserve`: every thread of this process may use ``cpu`` again."""
    _RESERVED.discard(cpu)
    restore_affinity(prev, cpu)


def restore_affinity(prev: dict[int, set[int]], cpu: int | None = None) -> None:
    """Undo :func:`keep_off` for the threads that still exist. With ``cpu``, also give it back
    to this process's threads started meanwhile from a narrowed thread (their mask is
    :data:`BASE_MASK` without ``cpu``)."""
    for tid, mask in prev.items():
        try:
            os.sched_setaffinity(tid, mask)
        except OSError:
            pass
    prev.clear()
    if cpu is None or not BASE_MASK or cpu in _RESERVED:
        return
    narrowed = BASE_MASK - {cpu}
    for tid in _threads():
        try:
            if os.sched_getaffinity(tid) == narrowed:
                os.sched_setaffinity(tid, BASE_MASK)
        except OSError:
            pass


#: the companion of KeepAwake: pinned, SCHED_IDLE (else nice 19), killed with its parent
_AWAKE_CODE = r"""
import ctypes, os, signal, sys
cpu, parent = int(sys.argv[1]), int(sys.argv[2])
try:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG: die with the control process
    if os.getppid() != parent:
        raise SystemExit(0)
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        os.nice(19)
except Exception as e:
    print("refused", type(e).__name__, e, flush=True)
    raise SystemExit(0)
print("ready", flush=True)
sys.stdout.close()
while True:
    pass
"""


class KeepAwake:
    """A process that keeps ``cpu`` from going idle while the loop sleeps (module docstring).
    :meth:`start` returns None when it runs, else why not; :meth:`stop` ends it. It dies with
    the thread that started it (``PR_SET_PDEATHSIG``; the control process's loop thread), however
    that ends."""

    def __init__(self, cpu: int) -> None:
        self.cpu = cpu
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 10.0) -> str | None:
        if not sys.platform.startswith("linux"):
            return "not supported on this OS"
        try:
            p = subprocess.Popen(
                [sys.executable, "-I", "-S", "-c", _AWAKE_CODE, str(self.cpu), str(os.getpid())],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                text=True,
            )
        except OSError as e:
            return _why(e)
        ready, _, _ = select.select([p.stdout], [], [], timeout_s)
        line = p.stdout.readline().strip() if ready else f"refused no answer in {timeout_s:g} s"
        p.stdout.close()
        if line != "ready":
            p.kill()
            p.wait()
            return line.removeprefix("refused").strip() or "it did not start"
        self.proc = p
        return None

    def stop(self) -> None:
        p, self.proc = self.proc, None
        if p is not None:
            p.kill()
            p.wait()


def acquire(
    *,
    priority: int = 50,
    cpu: int | None = -1,
    lock_memory: bool = True,
    freeze_gc: bool = True,
    fifo: bool = True,
    keep_awake: bool = False,
) -> RtReport:
    """Ask for what a real-time loop wants; return what was granted.

    ``cpu=-1`` pins to :func:`default_cpu`, ``None`` leaves the affinity alone. ``keep_awake``
    keeps the loop's CPU from going idle (:class:`KeepAwake`; only with a CPU of its own). It
    starts first, before this process runs SCHED_FIFO on that CPU.
    """
    rep = RtReport()
    target = control_cpu(cpu)
    if keep_awake:
        if target is None:
            rep.refused["keep_awake"] = "no CPU of its own for the loop"
        else:
            awake = KeepAwake(target)
            err = awake.start()
            if err is None:
                rep.keep_awake, rep._awake = True, awake
            else:
                rep.refused["keep_awake"] = err
    if fifo:
        try:
            prio = max(os.sched_get_priority_min(os.SCHED_FIFO), priority)
            prio = min(os.sched_get_priority_max(os.SCHED_FIFO), prio)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            rep.sched_fifo, rep.priority = True, prio
        except (AttributeError, OSError) as e:
            rep.refused["sched_fifo"] = _why(e)
    if cpu is not None:
        if target is None:
            rep.refused["affinity"] = "only one CPU available"
        else:
            try:
                prev = os.sched_getaffinity(0)
                os.sched_setaffinity(0, {target})
                rep.affinity, rep._prev_mask = [target], prev
            except (AttributeError, OSError) as e:
                rep.refused["affinity"] = _why(e)
            else:  # this process's other threads (an in-process emulator) go elsewhere
                me = threading.get_native_id()
                rep._moved = keep_off(target, [t for t in _threads() if t != me])
    if rep._awake is not None and rep.affinity is None:  # awake for a loop not on that CPU
        rep._awake.stop()
        rep._awake, rep.keep_awake = None, False
        rep.refused["keep_awake"] = "the loop was not pinned to its CPU"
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


def watch_parent(action: Any) -> bool:
    """Call ``action()`` (from a daemon thread) when the process that started this one ends,
    however it ends (SIGKILL included): multiprocessing's parent sentinel, a pipe that closes
    with that process. A control process then stops its loop with zero torque and a recorder
    closes its session, instead of running on unseen. Returns False where this process was
    not started by multiprocessing (nothing to watch). The watch costs nothing per tick: the
    thread sleeps in the kernel until the pipe closes."""
    import multiprocessing

    parent = multiprocessing.parent_process()
    if parent is None:
        return False

    def watch() -> None:
        parent.join()  # returns once the parent process has ended
        action()

    # a small stack: the control process locks its memory (mlockall), this thread's with it
    old = threading.stack_size(WATCH_STACK_BYTES)
    try:
        threading.Thread(target=watch, name="rehab-parent-watch", daemon=True).start()
    finally:
        threading.stack_size(old)
    return True


#: the stack of :func:`watch_parent`'s thread (it only waits: the default is 8 MiB)
WATCH_STACK_BYTES = 256 << 10


def hangup_is_ours() -> bool:
    """Whether this process should take SIGHUP as SIGTERM: it has one, and nobody set it to be
    ignored (``nohup``: what was started so must outlive the terminal)."""
    hup = getattr(signal, "SIGHUP", None)
    return hup is not None and signal.getsignal(hup) is not signal.SIG_IGN


def sigterm_self() -> None:
    """Send this process SIGTERM (its handler stops the loop cleanly): :func:`watch_parent`'s
    action for a control process."""
    os.kill(os.getpid(), signal.SIGTERM)


def thread_fifo(priority: int) -> str | None:
    """Put the calling thread (only) under SCHED_FIFO at ``priority``; None when granted, else
    why not. With SCHED_RESET_ON_FORK: the threads and processes it starts get the normal
    policy. Needs CAP_SYS_NICE or an rtprio rlimit."""
    try:
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except (AttributeError, OSError) as e:
        return _why(e)
    return None


def release(rep: RtReport) -> None:
    """Undo what :func:`acquire` changed in this process (gc, scheduler, memory lock, CPU
    affinity, the CPU kept awake)."""
    if rep._awake is not None:
        rep._awake.stop()
        rep._awake = None
        rep.keep_awake = False
    restore_affinity(rep._moved)
    if rep._prev_mask is not None:
        try:
            os.sched_setaffinity(0, rep._prev_mask)
        except OSError:
            pass
        rep._prev_mask = None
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


# --- the host's share of the CPUs ---------------------------------------------------------------
#: the kernel's CPU accounting (proc(5)): per CPU, clock ticks since boot in user, nice, system,
#: idle, iowait, irq, softirq and steal (then guest and guest_nice, counted in user already)
PROC_STAT = "/proc/stat"


def cpu_times(path: str = PROC_STAT) -> dict[str, tuple[int, int]]:
    """Steal and total time of each CPU since boot, in clock ticks: ``{"cpu": (steal, total)``
    for all CPUs, ``"cpu0"``, ``"cpu1"``, ...}. Steal is the time a virtual CPU was ready to run
    while its hypervisor ran something else (0 on bare metal). Empty where there is no such
    file, or it is not in that form."""
    out: dict[str, tuple[int, int]] = {}
    try:
        with open(path, encoding="ascii") as f:
            lines = f.read().splitlines()
    except (OSError, ValueError):
        return out
    for line in lines:
        if not line.startswith("cpu"):
            continue
        name, *fields = line.split()
        try:
            ticks = [int(x) for x in fields[:8]]
        except ValueError:
            continue
        if len(ticks) == 8:
            out[name] = (ticks[7], sum(ticks))
    return out


def steal_pct(before: dict[str, tuple[int, int]], after: dict[str, tuple[int, int]],
              cpu: int | None = None) -> float | None:  # fmt: skip
    """The share of CPU time (%) the hypervisor took between two :func:`cpu_times`, of one CPU
    or (``cpu=None``) of all of them; None when either reading lacks it or no time passed."""
    name = "cpu" if cpu is None else f"cpu{cpu}"
    if name not in before or name not in after:
        return None
    steal = after[name][0] - before[name][0]
    total = after[name][1] - before[name][1]
    return 100.0 * steal / total if total > 0 else None


class StealMeter:
    """:func:`cpu_times` read now and then (every 0.1 s in ``rehab run``, by the parent, off the
    control process), with the monotonic time of each reading; :meth:`figures` then tells how
    much of a run the host took, and how the loop kept time in the intervals it took none."""

    def __init__(self, path: str = PROC_STAT) -> None:
        self.path = path
        self.samples: list[tuple[int, dict[str, tuple[int, int]]]] = []

    def sample(self) -> None:
        t = time.monotonic_ns()
        times = cpu_times(self.path)
        if times:
            self.samples.append((t, times))

    def figures(self, frames: Any, rate_hz: float, loop_cpu: int | None) -> dict[str, Any]:
        """Over the run (the first reading to the last): ``steal_pct`` of all CPUs and
        ``steal_pct_loop_cpu`` of the loop's. Between each two readings with ticks of
        ``frames`` (the loop's frames: ``t_ns``, ``overrun``, ``period_us``, ``compute_us``)
        between them, whether the loop's CPU (all CPUs when it has none) lost time to the host:
        ``intervals`` and ``intervals_with_steal``; in those without and with, the missed
        deadlines (late ticks and skipped deadlines, as a percentage of their deadlines:
        ``missed_deadline_pct_no_steal``, ``..._with_steal``) and the median compute time
        (``tick_compute_median_us_no_steal``, ``..._with_steal``). Nones where there are fewer
        than two readings."""
        import numpy as np

        out: dict[str, Any] = {
            "steal_pct": None,
            "steal_pct_loop_cpu": None,
            "intervals": 0,
            "intervals_with_steal": 0,
            "missed_deadline_pct_no_steal": None,
            "missed_deadline_pct_with_steal": None,
            "tick_compute_median_us_no_steal": None,
            "tick_compute_median_us_with_steal": None,
        }
        s = self.samples
        if len(s) < 2:
            return out
        out["steal_pct"] = steal_pct(s[0][1], s[-1][1])
        if loop_cpu is not None:
            out["steal_pct_loop_cpu"] = steal_pct(s[0][1], s[-1][1], loop_cpu)
        if len(frames) == 0 or frames.dtype.names is None:
            return out
        name = f"cpu{loop_cpu}" if f"cpu{loop_cpu}" in s[0][1] else "cpu"
        at = np.array([ts for ts, _ in s], dtype=np.int64)
        stolen = np.diff([c.get(name, (0, 0))[0] for _, c in s]) > 0  # per interval
        t = frames["t_ns"].astype(np.int64)
        # each tick's interval: readings i and i + 1 with at[i] <= t < at[i + 1]
        i = np.searchsorted(at, t, side="right") - 1
        inside = (i >= 0) & (i < len(stolen))
        i = i[inside]
        late = frames["overrun"][inside] != 0
        compute = frames["compute_us"][inside].astype(float)
        # deadlines skipped before a tick: the whole periods its measured period spans, less one
        period = frames["period_us"].astype(float)
        skips = np.zeros(len(t))
        skips[1:] = np.maximum(0.0, np.round(period[1:] * rate_hz * 1e-6) - 1.0)
        skips = skips[inside]
        used = np.unique(i)
        out["intervals"] = int(used.size)
        out["intervals_with_steal"] = int(stolen[used].sum())
        k = stolen[i]
        for side, key in ((False, "no_steal"), (True, "with_steal")):
            m = k == side
            if m.any():
                deadlines = np.count_nonzero(m) + skips[m].sum()
                missed = np.count_nonzero(late[m]) + skips[m].sum()
                out[f"missed_deadline_pct_{key}"] = float(100.0 * missed / deadlines)
                out[f"tick_compute_median_us_{key}"] = float(np.median(compute[m]))
        return out
