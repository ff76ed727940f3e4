"""`rehab run --sim` with a plan: the real loop over the pty, with the plan's figures."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rehabdata.config import Config


@pytest.mark.slow
def test_run_exercise_reports_plan_figures():
    out = subprocess.run(
        [sys.executable, "-m", "rehabdata", "run", "--sim", "--exercise", "square", "--level",
         "1", "--seconds", "12", "--json"],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    d = json.loads(out.stdout)
    assert d["ok"] and d["torque_zero_at_end"]
    for k in ("tracking_rms_mm", "max_torque_nm", "max_force_n", "safety_interventions",
              "trials", "successes", "rate_hz_achieved", "period_error_p99_ms"):  # fmt: skip
        assert k in d, k
    # level 1 (the robot leads along the square) on the wall-clock simulator
    assert 0 < d["tracking_rms_mm"] <= 10.0
    assert d["trials"] >= 1
    assert d["max_torque_nm"] <= Config().safety.max_joint_torque + 1e-6


def test_run_rejects_a_bad_exercise_before_starting():
    out = subprocess.run(
        [sys.executable, "-m", "rehabdata", "run", "--sim", "--exercise", "juggling", "--json"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert "juggling" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert out.stdout == ""
