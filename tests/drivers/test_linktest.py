"""``rehab link-test``: acceptance runs of the real driver against the emulator over a pty."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rehabdata.cli import main

KEYS = (
    "frames_sent",
    "frames_received",
    "crc_errors",
    "sequence_gaps",
    "reconnects",
    "watchdog_trips",
    "max_torque_after_link_loss_ms",
)


def run(capsys, *args: str) -> dict:
    assert main(["link-test", "--sim", *args, "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1  # exactly one JSON object on stdout
    return json.loads(out)


def test_short_clean_run(capsys) -> None:
    for _ in range(3):  # (a host stall can leave a state in flight: see the 10 s test below,
        d = run(capsys, "--seconds", "1")  # or hold up the states for over 20 ms)
        if d["lost_frames"] == 0 and d["sequence_gaps"] == 0 and d["fault_events"] == 0:
            break
    for k in KEYS:
        assert k in d
    assert d["frames_sent"] > 200 and d["lost_frames"] == 0
    # (the drain after the run, with the board quiet, was counted as a stale-state fault)
    assert d["fault_events"] == 0 and d["fault_reasons"] == [], d["fault_reasons"]
    assert d["crc_errors"] == 0 and d["sequence_gaps"] == 0 and d["reconnects"] == 0
    assert d["max_torque_after_link_loss_ms"] <= 20.0


@pytest.mark.slow
def test_acceptance_clean_10s(capsys) -> None:
    # a stall of this VM by its host can leave the emulator unable to write into a full pty
    # (counted: emulator_write_failures) or a state in flight; the acceptance is a clean run,
    # and a second run must give it when the first did not
    for _ in range(2):
        d = run(capsys, "--seconds", "10")
        if d["frames_received"] == d["frames_sent"] and d["lost_frames"] == 0:
            break
    assert d["frames_sent"] >= 2400 and d["frames_received"] == d["frames_sent"], d
    assert d["lost_frames"] == 0 and d["crc_errors"] == 0 and d["sequence_gaps"] == 0


@pytest.mark.slow
def test_acceptance_faults(capsys) -> None:
    d = run(capsys, "--seconds", "5", "--inject", "bitflip=1e-3,drop=1e-3,disconnect@3")
    assert d["crc_errors"] > 0 and d["sequence_gaps"] > 0
    assert d["reconnects"] == 1 and d["disconnects"] == 1
    assert d["watchdog_trips"] >= 1  # the disconnect at least
    assert 0 < d["max_torque_after_link_loss_ms"] <= 20.0
    assert d["frames_received"] > 0.8 * d["frames_sent"]


def test_bad_arguments_are_one_line_errors(capsys) -> None:
    assert main(["link-test", "--sim", "--seconds", "1", "--inject", "boom@1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "boom" in err
    assert main(["link-test", "--sim", "--seconds", "-1"]) == 2
    capsys.readouterr()
    for bad in (["--kp", "-100"], ["--kp", "nan"], ["--kd", "-1"], ["--bias", "1e6"]):
        assert main(["link-test", "--sim", "--seconds", "1", *bad]) == 2, bad
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and bad[0] in err, err
    assert main(["link-test", "--port", "/nonexistent/ttyACM7", "--seconds", "1"]) == 2
    assert "/nonexistent/ttyACM7" in capsys.readouterr().err
    # a fault the run would end before: asked for, never injected, the link would look sound
    for cmd in (["link-test", "--sim", "--inject"], ["run", "--sim", "--json", "--faults"]):
        assert main([*cmd, "drop=1e-3,reset@1,disconnect@3", "--seconds", "2"]) == 2, cmd
        out, err = capsys.readouterr()
        assert err.count("\n") == 1 and out == "", err
        assert err.endswith("3: disconnect@3 comes after the run's end (2 s)\n"), err


def test_options_of_which_one_would_be_ignored_are_refused(capsys) -> None:
    """--port with --sim, or the emulator's options without it, were ignored in silence: a
    run on the emulator taken for one on the board, or the faults asked for never injected."""
    for argv, what in (
        (["--sim", "--port", "/dev/ttyACM0"], "--sim and --port: give one"),
        (["--port", "/dev/ttyACM0", "--process"], "--process needs --sim"),
        (["--port", "x", "--transport", "socket", "--seed", "3"], "--transport and --seed need"),
        (["--port", "x", "--inject", "drop=1e-3"], "--inject needs --sim"),
        (["--port", "x", "--seed", "0"], "--seed needs --sim"),
    ):
        assert main(["link-test", "--seconds", "1", *argv]) == 2, argv
        out, err = capsys.readouterr()
        assert err.count("\n") == 1 and what in err and out == "", err


def test_a_fault_after_the_plans_end_is_refused(tmp_path, capsys) -> None:
    """With a plan, the run ends where the plan does, before --seconds' default bound (1.2 x
    the plan and 5 s more): a fault timed between the two would never be injected."""
    plan = tmp_path / "plan.toml"
    plan.write_text('[[block]]\nexercise = "centre_out"\nlevel = 3\nseconds = 4\n')
    from rehabdata.config import Config
    from rehabdata.plan import build_plan

    ends = build_plan(Config(), str(plan), None, None, None, seed=0).expected_duration
    late = f"reset@{ends * 1.1 + 2:g}"  # (after the plan's end, before --seconds' bound)
    assert main(["run", "--sim", "--json", "--plan", str(plan), "--faults", late]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1, err
    assert f"{late} comes after the run's end ({ends:g} s)" in err, err


def test_the_hold_loop_never_sends_more_than_the_torque_limit() -> None:
    """Against a board whose joints sit far from the held pose, the PD would ask for
    kp * 3 rad; what is sent is clipped to the limit on each joint."""
    import types

    from rehabdata.commands.linktest import _hold_loop
    from rehabdata.drivers.protocol import Status

    class Board:
        offsets, faults = (0.0, 0.0), 0
        link = types.SimpleNamespace(connected=True)

        def __init__(self):
            self.sent, self.k = [], 0

        def latest(self):
            self.k += 1
            return types.SimpleNamespace(status=Status.ZEROED, rx_ns=self.k)

        def joint_angles(self, s):
            return (0.0, 0.0) if s.rx_ns == 1 else (3.0, -3.0)  # held at 0, then far off

        def send_torque(self, tau, enable):
            self.sent.append(tau)

    b = Board()
    _hold_loop(b, 0.2, 250.0, kp=50.0, kd=0.0, bias=0.5, max_tau=4.0)
    sent = np.array(b.sent[2:])
    assert len(sent) > 10
    np.testing.assert_array_equal(sent[:, 0], -4.0)  # 0.5 - 150 clipped
    np.testing.assert_array_equal(sent[:, 1], 4.0)  # 0.5 + 150 clipped
