"""`rehab record` killed mid-session: its control and recorder processes must not run on unseen.

SIGKILL of the command leaves no handler to run: the children see their parent's end
(``rt.watch_parent``), the loop stops with zero torque and the recorder closes the session as
interrupted. SIGTERM is handled as Ctrl-C: the command stops the loop, waits for the session
to close, marks it interrupted and ends as interrupted.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux processes")


def _running() -> list[tuple[int, int, int, int]]:
    """(pid, parent pid, process group, start time) of every process that runs; a zombie
    (exited, not yet reaped: where no init reaps orphans it stays in its group) does not."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # (ended meanwhile)
        if fields[0] != "Z":
            out.append((int(stat.parent.name), int(fields[1]), int(fields[2]), int(fields[19])))
    return out


def _group_alive(pgid: int) -> bool:
    """A process of group ``pgid`` still runs."""
    return any(group == pgid for _, _, group, _ in _running())


def _wait(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def _start_record(data: Path) -> subprocess.Popen:
    """`rehab record` of a 60 s wall-clock session P001/s1 into ``data``, in a process group of
    its own (its group id is its pid)."""
    rehab = Path(sys.executable).with_name("rehab")
    cmd = [
        str(rehab), "record", "--sim", "--patient", "P001", "--exercise", "centre_out",
        "--level", "3", "--seconds", "60", "--realtime", "--data", str(data),
        "--session-id", "s1", "--no-lerobot",
    ]  # fmt: skip
    return subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _wait_for_frames(folder: Path) -> None:
    """Frames are flowing: the session's MCAP holds more than its header and first chunk."""
    mcap = folder / "session.mcap"
    _wait(lambda: mcap.exists() and mcap.stat().st_size > 200_000, 60, "frames on disk")


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_record_stops_its_loop_and_closes_the_session(tmp_path, sig):
    folder = tmp_path / "P001" / "s1"
    p = _start_record(tmp_path)
    try:
        _wait_for_frames(folder)
        os.kill(p.pid, sig)
        out, err = p.communicate(timeout=30)
        # every process of the command ends, long before the 60 s session would have
        _wait(lambda: not _group_alive(p.pid), 20, "the control and recorder processes to end")
    finally:
        if _group_alive(p.pid):
            os.killpg(p.pid, signal.SIGKILL)
    m = json.loads((folder / "manifest.json").read_text())
    assert m["status"] == "interrupted", m  # (cut short: not the whole session it planned)
    assert m["counts"]["frames"] > 250 and m["counts"]["duration_s"] < 40, m["counts"]
    from rehabdata.recorders.mcap_reader import read_mcap

    end = read_mcap(folder / "session.mcap").end  # the MCAP says so too
    assert end is not None and end["status"] == "interrupted", end
    assert m["loop_error"] == ""
    if sig == signal.SIGTERM:
        assert p.returncode == 130, (p.returncode, err)
        assert err.strip().splitlines() == ["rehab: interrupted"], err
    else:
        assert p.returncode == -signal.SIGKILL


def _children(pid: int) -> list[int]:
    """The processes ``pid`` started, oldest first."""
    return [c for c, parent, _, _ in sorted(_running(), key=lambda r: r[3]) if parent == pid]


@pytest.mark.slow
def test_a_control_process_that_dies_leaves_a_closed_interrupted_session(tmp_path):
    """The loop's process killed (out of memory, say) while `rehab record` lives: the recorder
    drains what came and closes the session as interrupted, and the command ends."""
    folder = tmp_path / "P001" / "s1"
    p = _start_record(tmp_path)
    try:
        _wait_for_frames(folder)
        # the spawned processes, oldest first: the resource tracker, the recorder, the loop's
        spawned = [
            c for c in _children(p.pid) if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()
        ]
        assert len(spawned) == 2, spawned
        os.kill(spawned[1], signal.SIGKILL)
        p.communicate(timeout=30)
        _wait(lambda: not _group_alive(p.pid), 20, "the recorder to end")
    finally:
        if _group_alive(p.pid):
            os.killpg(p.pid, signal.SIGKILL)
    m = json.loads((folder / "manifest.json").read_text())
    assert m["status"] == "interrupted" and m["counts"]["frames"] > 250, m


@pytest.mark.parametrize(
    ("reason", "status"),
    [
        ("end of plan", "complete"),
        ("duration reached", "complete"),
        ("signal SIGTERM", "interrupted"),
        ("estop", "interrupted"),
        ("stop requested", "interrupted"),
        ("board fault for 30 s: DISCONNECTED", "interrupted"),
        ("time bound reached before the plan's end", "interrupted"),
    ],
)
def test_the_recorder_closes_a_session_as_the_loop_says_it_ended(tmp_path, reason, status):
    """Only the end a session was meant to have (its plan's, or its run time's) closes it as
    complete. A loop a signal stopped (its own watch of the killed command may wake before the
    recorder's) cut the session short, whatever the recorder has seen of its parent: the loop's
    reason, not the race between the two watches, decides; so do the e-stop (the app's STOP),
    a stop request and a fault that did not clear. (The recorder runs in a thread here, with no
    parent to watch.)"""
    import threading

    from rehabdata.config import Config
    from rehabdata.recorders.process import recorder_main
    from rehabdata.ring import LoopPhase, LoopShm

    shm = LoopShm.create(256)
    folder = tmp_path / "P001" / "s1"
    folder.parent.mkdir(parents=True)
    plan = {"exercise": "centre_out", "level": 3, "seconds": 5}
    args = (shm.name, str(folder), "s1", "P001", Config().to_dict(), plan)
    rec = threading.Thread(target=recorder_main, args=(*args, {"lerobot": False, "fsync": False}))
    try:
        rec.start()
        _wait(lambda: (folder / "manifest.json").exists(), 30, "the session to open")
        shm.set_reason(reason)
        shm.status["phase"] = int(LoopPhase.STOPPED)
        rec.join(30)
        assert not rec.is_alive()
    finally:
        shm.request_stop()
        shm.close()
        shm.unlink()
    m = json.loads((folder / "manifest.json").read_text())
    assert m["status"] == status, m
    assert ("interruption" in m) == (status == "interrupted"), m
    if status == "interrupted":
        assert (reason if reason != "estop" else "e-stop") in m["interruption"]["reason"]
