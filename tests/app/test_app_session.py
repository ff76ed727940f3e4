"""A session run by the app is a recording like any other: the manifest is complete, the MCAP
and the LeRobot dataset load with the project's loaders, ``rehab info``, ``rehab analyze`` and
``rehab replay`` read it; and pause/resume reach the control loop (PAUSE/RESUME events)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from rehabdata.app.backend import SessionBackend
from rehabdata.config import Config

pytestmark = pytest.mark.slow

PLAN = """
name = "two reaches"
[[block]]
exercise = "centre_out"
level = 3
repetitions = 2
"""


def test_app_session_is_a_normal_recording(tmp_path, capsys):
    plan = tmp_path / "plan.toml"
    plan.write_text(PLAN)
    b = SessionBackend(Config(), tmp_path / "DATA", "P002", plan_file=plan, lerobot=True)
    assert b.start()[0]
    t_end = time.monotonic() + 60
    while (b.session is None or b.session.frames < 500) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert b.session is not None, b._start_error
    assert b.pause()[0]
    assert b.snapshot()["paused"] is True  # (the flag, at once)
    t_end = time.monotonic() + 5  # the loop pauses at its next tick (and records the PAUSE)
    while b.session.shm.status_dict()["phase"] != "paused" and time.monotonic() < t_end:
        time.sleep(0.02)
    assert b.session.shm.status_dict()["phase"] == "paused"
    assert b.resume()[0]
    last = b.wait_ended(90)  # the plan runs to its end
    assert last is not None and last["status"] == "complete" and not last["stopped"]
    assert last["control_result"]["reason"] == "end of plan"
    folder = Path(last["folder"])

    from rehabdata.cli import main
    from rehabdata.datasets.loaders import load_session

    capsys.readouterr()
    assert main(["info", str(folder), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["status"] == "complete" and info["mcap_complete"]
    m = load_session(folder, source="mcap")
    r = load_session(folder, source="lerobot")
    assert len(m.trials) == 2 and len(r.trials) == 2
    kinds = set(m.events["kind"])
    assert {"SESSION_START", "TRIAL_START", "TRIAL_END", "PAUSE", "RESUME"} <= kinds
    # from its first frame on, the estimate is the board's (the first tick waits for the
    # board's first state: no frame at q = 0, the hand at the base)
    from rehabdata.datasets.loaders import structured_mcap

    frames = structured_mcap(folder / "session.mcap")[0]
    assert np.all(np.hypot(*frames["hand_pos"].T) > 0.1)  # (the workspace is 0.2-0.5 m out)
    assert main(["analyze", str(folder), "--no-store", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert len(res["trials"]) == 2
    assert main(["replay", str(folder), "--save", str(tmp_path / "s.rrd"), "--json"]) == 0
    assert (tmp_path / "s.rrd").stat().st_size > 0
