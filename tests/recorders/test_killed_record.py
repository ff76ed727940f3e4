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


def _group_alive(pgid: int) -> bool:
    """A process of group ``pgid`` still runs (a zombie, exited but not yet reaped, does not
    count: where no init reaps orphans, it stays in the group)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # (ended meanwhile)
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def _wait(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_record_stops_its_loop_and_closes_the_session(tmp_path, sig):
    rehab = Path(sys.executable).with_name("rehab")
    folder = tmp_path / "P001" / "s1"
    cmd = [
        str(rehab), "record", "--sim", "--patient", "P001", "--exercise", "centre_out",
        "--level", "3", "--seconds", "60", "--realtime", "--data", str(tmp_path),
        "--session-id", "s1", "--no-lerobot",
    ]  # fmt: skip
    p = subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        mcap = folder / "session.mcap"
        # frames are flowing: the MCAP holds more than its header and first chunk
        _wait(lambda: mcap.exists() and mcap.stat().st_size > 200_000, 60, "frames on disk")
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
    assert m["loop_error"] == ""
    if sig == signal.SIGTERM:
        assert p.returncode == 130, (p.returncode, err)
        assert err.strip().splitlines() == ["rehab: interrupted"], err
    else:
        assert p.returncode == -signal.SIGKILL


def _children(pid: int) -> list[int]:
    """The processes ``pid`` started, oldest first."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append((int(fields[19]), int(stat.parent.name)))  # (start time, pid)
    return [p for _, p in sorted(out)]


@pytest.mark.slow
def test_a_control_process_that_dies_leaves_a_closed_interrupted_session(tmp_path):
    """The loop's process killed (out of memory, say) while `rehab record` lives: the recorder
    drains what came and closes the session as interrupted, and the command ends."""
    rehab = Path(sys.executable).with_name("rehab")
    folder = tmp_path / "P001" / "s1"
    cmd = [
        str(rehab), "record", "--sim", "--patient", "P001", "--exercise", "centre_out",
        "--level", "3", "--seconds", "60", "--realtime", "--data", str(tmp_path),
        "--session-id", "s1", "--no-lerobot",
    ]  # fmt: skip
    p = subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        mcap = folder / "session.mcap"
        _wait(lambda: mcap.exists() and mcap.stat().st_size > 200_000, 60, "frames on disk")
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
