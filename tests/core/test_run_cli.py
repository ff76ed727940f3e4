"""`rehab run --sim` with a plan: the real loop over the pty, with the plan's figures."""

from __future__ import annotations

import json
import os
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
    # the host's share of the CPUs, read about every 0.1 s over the run (a Linux guest)
    h = d["host"]
    if os.path.exists("/proc/stat"):
        assert 0.0 <= h["steal_pct"] <= 100.0
        loop = h["steal_pct_loop_cpu"]  # (None when the loop has no CPU of its own)
        assert loop is None or 0.0 <= loop <= 100.0
        assert 60 <= h["intervals"] <= 20 * 12 and 0 <= h["intervals_with_steal"] <= h["intervals"]
        parts = [h[f"missed_deadline_pct_{k}"] for k in ("no_steal", "with_steal")]
        assert any(p is not None for p in parts)
        assert all(p is None or 0.0 <= p <= 100.0 for p in parts)


def test_run_rejects_a_bad_exercise_before_starting():
    out = subprocess.run(
        [sys.executable, "-m", "rehabdata", "run", "--sim", "--exercise", "juggling", "--json"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert "juggling" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert out.stdout == ""


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--seconds", "nan"], "--seconds nan"),
        (["--seconds", "1e12"], "--seconds"),
        (["--cpu", "99"], "--cpu 99"),
        (["--cpu", "-7"], "--cpu -7"),
        (["--faults", "bogus=1", "--seconds", "1"], "fault spec 'bogus=1'"),
    ],
)
def test_run_refuses_bad_options_in_one_line_before_starting(args, needle, capsys):
    from rehabdata.cli import main

    assert main(["run", "--sim", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err


def test_run_sections_times_each_part_of_the_tick():
    """``--sections``: median, p99 and mean of each section of the tick, in order, and the
    whole tick; the parts add up to the whole (the medians of parts need not, their means do)."""
    from rehabdata.loop import SECTIONS

    base = [sys.executable, "-m", "rehabdata", "run", "--sim", "--virtual", "--seconds", "2",
            "--exercise", "centre_out", "--level", "2", "--json"]  # fmt: skip
    d = json.loads(subprocess.run(base + ["--sections"], capture_output=True, text=True,
                                  timeout=120, check=True).stdout)  # fmt: skip
    sec = d["sections"]
    assert list(sec) == [*SECTIONS, "total"]
    for name, v in sec.items():
        assert 0 < v["median_us"] <= v["p99_us"], (name, v)
    parts = sum(v["mean_us"] for k, v in sec.items() if k != "total")
    assert parts == pytest.approx(sec["total"]["mean_us"], rel=1e-6)
    assert sec["controller"]["median_us"] > 0 and d["ticks"] >= 400
    plain = json.loads(subprocess.run(base, capture_output=True, text=True, timeout=120,
                                      check=True).stdout)  # fmt: skip
    assert "sections" not in plain


def test_in_virtual_time_the_patient_sees_the_dot_in_the_loop_s_time():
    """``--virtual`` runs the loop as fast as it goes; the screen was handed to the virtual
    patient by the parent, polling in wall time, so the dot jumped by whole stretches and the
    patient never traced the circle (86 mm from the dot). The emulator now reads the screen
    as the board ticks: the patient follows it as in wall time."""
    cmd = [sys.executable, "-m", "rehabdata", "run", "--sim", "--virtual", "--seconds", "16",
           "--exercise", "circle", "--level", "3", "--json"]  # fmt: skip
    d = json.loads(subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                                  check=True).stdout)  # fmt: skip
    assert d["ok"] and d["trials"] >= 2
    assert d["tracking_rms_mm"] < 20.0 and d["successes"] == d["trials"], d
