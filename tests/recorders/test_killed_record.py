"""`rehab record` killed mid-session: its control and recorder processes must not run on unseen.

SIGKILL of the command leaves no handler to run: the children see their parent's end
(``rt.watch_parent``), the loop stops with zero torque and the recorder closes the session.
SIGTERM is handled as Ctrl-C: the command stops the loop, waits for the session to close and
ends as interrupted.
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
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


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
    assert m["status"] == "complete", m
    assert m["counts"]["frames"] > 250 and m["counts"]["duration_s"] < 40, m["counts"]
    assert m["loop_error"] == ""
    if sig == signal.SIGTERM:
        assert p.returncode == 130, (p.returncode, err)
        assert err.strip().splitlines() == ["rehab: interrupted"], err
    else:
        assert p.returncode == -signal.SIGKILL
