"""rt: pinning the control loop to its CPU keeps everything else of ours off that CPU, and
release() puts every mask back."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from rehabdata import rt

pytestmark = pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs CPU affinity and two CPUs",
)


def _sleeper():
    ready, done = threading.Event(), threading.Event()
    tid: list[int] = []

    def run():
        tid.append(threading.get_native_id())
        ready.set()
        done.wait(10)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    ready.wait(5)
    return th, tid[0], done


def test_acquire_pins_this_thread_and_moves_the_others_off_then_release_restores():
    before = os.sched_getaffinity(0)
    th, tid, done = _sleeper()
    cpu = rt.control_cpu(-1)
    try:
        rep = rt.acquire(cpu=-1, fifo=False, lock_memory=False, freeze_gc=False)
        assert rep.affinity == [cpu]
        assert os.sched_getaffinity(0) == {cpu}
        assert cpu not in os.sched_getaffinity(tid)  # the other thread keeps off the loop's CPU
        rt.release(rep)
        assert os.sched_getaffinity(0) == before
        assert os.sched_getaffinity(tid) == before
    finally:
        os.sched_setaffinity(0, before)
        done.set()
        th.join(5)


def test_keep_off_moves_every_thread_and_restore_puts_them_back():
    before = os.sched_getaffinity(0)
    th, tid, done = _sleeper()
    try:
        cpu = rt.control_cpu(-1)
        moved = rt.keep_off(cpu)
        assert cpu not in os.sched_getaffinity(0) and cpu not in os.sched_getaffinity(tid)
        assert threading.get_native_id() in moved and tid in moved
        # a thread allowed only that CPU is left where it is (it has nowhere else to go)
        os.sched_setaffinity(tid, {cpu})
        assert rt.keep_off(cpu, [tid]) == {}
        assert os.sched_getaffinity(tid) == {cpu}
        rt.restore_affinity(moved)
        assert os.sched_getaffinity(0) == before and os.sched_getaffinity(tid) == before
        assert moved == {}
    finally:
        os.sched_setaffinity(tid, before)
        done.set()
        th.join(5)


def test_keep_off_reaches_the_threads_of_another_process():
    """What the app does for its recorder and simulated board, started before the loop."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        tids = rt.threads_of(p.pid)
        assert p.pid in tids
        cpu = rt.control_cpu(-1)
        before = os.sched_getaffinity(p.pid)
        moved = rt.keep_off(cpu, tids)
        assert cpu not in os.sched_getaffinity(p.pid)
        rt.restore_affinity(moved)
        assert os.sched_getaffinity(p.pid) == before
    finally:
        p.kill()
        p.wait(5)
    assert rt.threads_of(p.pid) == []  # gone


def test_a_narrowed_thread_still_names_the_loop_cpu_and_restore_widens_its_offspring():
    """A second session's control process is started from a thread the first one narrowed
    (or from one it started): it must still get the loop's CPU, and restoring after the loop
    gives that CPU back to threads started meanwhile."""
    base = os.sched_getaffinity(0)
    cpu = rt.control_cpu(-1)
    moved = rt.keep_off(cpu)
    try:
        assert cpu not in os.sched_getaffinity(0)
        assert rt.default_cpu() is None or rt.default_cpu() != cpu
        assert rt.control_cpu(-1) == cpu  # from BASE_MASK, not the narrowed mask
        th, tid, done = _sleeper()  # inherits the narrowed mask
        assert cpu not in os.sched_getaffinity(tid)
        rt.restore_affinity(moved, cpu)
        assert os.sched_getaffinity(0) == base
        assert os.sched_getaffinity(tid) == base
        done.set()
        th.join(5)
    finally:
        os.sched_setaffinity(0, base)


def test_thread_fifo_applies_to_the_calling_thread_only_and_not_to_what_it_starts():
    """The app's server thread: SCHED_FIFO for itself; the threads and processes it starts get
    the normal policy (SCHED_RESET_ON_FORK), and the test's own thread keeps its policy."""
    import subprocess
    import sys

    seen: dict[str, object] = {}

    def child_thread() -> None:
        seen["thread"] = os.sched_getscheduler(0)

    def run() -> None:
        seen["refused"] = rt.thread_fifo(20)
        seen["self"] = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        seen["prio"] = os.sched_getparam(0).sched_priority
        th = threading.Thread(target=child_thread)
        th.start()
        th.join(5)
        out = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                             capture_output=True, text=True, timeout=30)  # fmt: skip
        seen["process"] = int(out.stdout)

    mine = os.sched_getscheduler(0)
    th = threading.Thread(target=run)
    th.start()
    th.join(30)
    assert os.sched_getscheduler(0) == mine
    if seen["refused"] is not None:  # without CAP_SYS_NICE: said why, nothing changed
        assert isinstance(seen["refused"], str) and seen["self"] == mine
        return
    assert seen["self"] == os.SCHED_FIFO and seen["prio"] == 20
    assert seen["thread"] == os.SCHED_OTHER
    assert seen["process"] == os.SCHED_OTHER


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_keep_awake_runs_a_sched_idle_process_on_the_loop_cpu_until_release():
    before = os.sched_getaffinity(0)
    cpu = rt.control_cpu(-1)
    try:
        rep = rt.acquire(cpu=-1, fifo=False, lock_memory=False, freeze_gc=False, keep_awake=True)
        assert rep.keep_awake and "keep_awake" not in rep.refused, rep.refused
        assert rep.to_dict()["keep_awake"] and "CPU kept awake" in rep.summary()
        pid = rep._awake.proc.pid
        # pinned to the loop's CPU, at the policy that yields to every other thread there
        assert os.sched_getaffinity(pid) == {cpu}
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE
        rt.release(rep)
        assert not _alive(pid) and not rep.keep_awake
    finally:
        os.sched_setaffinity(0, before)


@pytest.mark.parametrize("cpu", [None, 4096], ids=["no cpu", "a cpu not there"])
def test_keep_awake_without_a_cpu_of_its_own_is_refused_not_fatal(cpu):
    before = os.sched_getaffinity(0)
    rep = rt.acquire(cpu=cpu, fifo=False, lock_memory=False, freeze_gc=False, keep_awake=True)
    try:
        assert not rep.keep_awake and rep._awake is None
        assert rep.refused.get("keep_awake"), rep.refused  # says why
    finally:
        rt.release(rep)
        os.sched_setaffinity(0, before)


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_the_cpu_kept_awake_dies_with_a_control_process_killed_outright():
    """SIGKILL leaves no release(): the companion must not go on burning the CPU."""
    code = (
        "from rehabdata import rt\n"
        "rep = rt.acquire(cpu=-1, fifo=False, lock_memory=False, freeze_gc=False,"
        " keep_awake=True)\n"
        "print(rep._awake.proc.pid if rep.keep_awake else -1, flush=True)\n"
        "import time; time.sleep(60)\n"
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        pid = int(p.stdout.readline())
        assert pid > 0 and _alive(pid)
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        end = time.monotonic() + 5
        while _alive(pid) and time.monotonic() < end:
            time.sleep(0.05)
        assert not _alive(pid)
    finally:
        p.kill()
        p.wait()
