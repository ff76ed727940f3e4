"""Firmware emulator: fault SPEC, lock-step time, watchdog in simulated time, injected faults."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rehabdata.config import Config
from rehabdata.drivers.board import BoardDriver
from rehabdata.drivers.emulator import FaultSpecError, FirmwareEmulator, emulator_for, parse_faults
from rehabdata.drivers.patient import VirtualPatient
from rehabdata.drivers.physics import RobotSim
from rehabdata.errors import UserError
from rehabdata.schema import Fault

CFG = Config()
PERIOD = 1.0 / CFG.control.rate_hz


def make(transport: str = "direct", **kw) -> tuple[FirmwareEmulator, BoardDriver]:
    emu = FirmwareEmulator(RobotSim(CFG, seed=2), CFG, transport=transport, **kw)
    url = emu.start()
    b = BoardDriver(url, CFG, clock=emu)
    b.open()
    b.zero()
    return emu, b


def test_parse_faults() -> None:
    f = parse_faults(
        "bitflip=1e-3,drop=2e-3,delay=0.01,delay_ms=6,disconnect@3,reset@5,"
        "stuck_encoder@2:0.5,imu_saturation@4"
    )
    assert (f.bitflip, f.drop, f.delay, f.delay_ms) == (1e-3, 2e-3, 0.01, 6.0)
    assert [(e.kind, e.at_s, e.duration_s) for e in f.events] == [
        ("stuck_encoder", 2.0, 0.5),
        ("disconnect", 3.0, 0.3),
        ("imu_saturation", 4.0, 0.5),
        ("reset", 5.0, 0.0),
    ]
    assert parse_faults("").events == [] and parse_faults(None).bitflip == 0
    for bad in ("bitflip=2", "flood=1", "explode@1", "drop=x", "disconnect@-1"):
        with pytest.raises(FaultSpecError) as e:
            parse_faults(bad)
        assert isinstance(e.value, UserError) and repr(bad) in str(e.value)


def test_lockstep_advances_one_period_per_command() -> None:
    emu, b = make()
    t0 = emu.sim.t
    for i in range(1, 51):
        s = b.step((0.1, 0.0))
        assert emu.sim.t == pytest.approx(t0 + i * PERIOD, abs=1e-9)
        assert s.board_time_us == pytest.approx((emu.sim.t - emu.boot_s) * 1e6, abs=1)
    assert emu.watchdog_trips == 0 and emu.commands == 50
    emu.stop()


def test_watchdog_zeroes_torque_within_20ms_of_simulated_time() -> None:
    emu, b = make()
    for _ in range(25):
        b.step((0.5, -0.5))
    assert emu.sim.truth()["enabled"]
    last = emu.last_cmd_s
    emu.run_for(0.1)  # the host goes silent; the board keeps running
    assert emu.watchdog_trips == 1
    ep = emu.episodes[0]
    assert ep.last_cmd_s == last
    # torque was applied until exactly the watchdog limit (commands carried torque), no longer
    assert 20 - 1e-6 <= ep.torque_after_loss_ms <= 20 + 1e-6
    assert ep.trip_s - last <= 0.020 + 1e-9
    tr = emu.sim.truth()
    assert not tr["enabled"] and not np.any(tr["tau_cmd"])
    s = b.latest()
    assert s.status & 4  # Status.WATCHDOG
    # commands come back: torque is applied again
    b.step((0.5, -0.5))
    assert emu.sim.truth()["enabled"] and any(e["kind"] == "commands_resumed" for e in emu.log)
    assert emu.max_torque_after_link_loss_ms() <= 20.0
    emu.stop()


def test_zero_command_before_loss_counts_zero_torque_time() -> None:
    emu, b = make()
    for _ in range(5):
        b.step((0.5, 0.5))
    b.step((0.0, 0.0), enable=False)
    emu.run_for(0.05)
    assert emu.watchdog_trips == 1 and emu.episodes[0].torque_after_loss_ms == 0.0
    emu.stop()


def test_disconnect_over_pty_reconnects_and_watchdog_holds() -> None:
    emu, b = make("pty", faults="disconnect@0.2:0.1")
    t_end = time.monotonic() + 5
    while emu.board_s_total() < 0.6 and time.monotonic() < t_end:
        b.step((0.3, 0.3), timeout_s=0.05)
    assert emu.disconnects == 1
    assert b.stats.disconnects == 1 and b.stats.reconnects == 1
    assert emu.watchdog_trips == 1
    assert emu.max_torque_after_link_loss_ms() <= 20.0
    assert b.faults == 0 and emu.enable  # back to normal
    emu.stop()


def test_socket_transport_lockstep() -> None:
    emu, b = make("socket")
    assert emu.url.startswith("socket://127.0.0.1:")
    for _ in range(20):
        s = b.step((0.0, 0.0))
    assert s.cmd_seq == b.last_sent[0] and b.stats.drops == 0
    emu.stop()


def test_stuck_encoder_and_imu_saturation() -> None:
    emu, b = make(faults="stuck_encoder@0.1:0.2,imu_saturation@0.4:0.1")
    counts, truth, sat = [], [], []
    for _ in range(150):  # 0.6 s, pushing so the robot moves
        s = b.step((0.4, 0.4))
        counts.append(s.encoder_counts)
        truth.append(emu.sim.truth()["q"].copy())
        sat.append(bool(s.faults & Fault.IMU_SATURATED))
    counts = np.array(counts)
    truth = np.array(truth)
    stuck = slice(27, 73)  # board time 0.108 .. 0.292 s
    assert np.all(counts[stuck] == counts[stuck][0])  # frozen ...
    assert np.ptp(truth[stuck, 0]) > 1e-3  # ... while the joint moved
    assert np.ptp(counts[80:100, 0]) > 0  # and it moves again afterwards
    sat = np.array(sat)
    assert sat[102:123].all() and not sat[:95].any() and not sat[130:].any()
    # one FAULT_REPORT as the saturation sets (code 2, its bit), none while it lasts
    reports = [(f, why) for _, f, why in b.fault_log if why.startswith("board fault report")]
    assert reports == [(int(Fault.IMU_SATURATED), "board fault report code 2")]
    emu.stop()


def test_bitflip_and_drop_are_seen_by_the_driver() -> None:
    emu, b = make(faults="bitflip=1e-3,drop=1e-3", seed=3)
    for _ in range(1500):
        b.step((0.0, 0.0), timeout_s=0.01)
    assert emu.bits_flipped > 50
    assert b.stats.crc_errors > 0 and b.stats.sequence_gaps > 0
    lost = emu.states_sent - b.stats.states
    assert lost > 0 and b.stats.drops == pytest.approx(lost, abs=2)
    emu.stop()


def test_delay_reorders_nothing_silently() -> None:
    emu, b = make(faults="delay=0.05,delay_ms=8", seed=4)
    for _ in range(400):
        b.step((0.0, 0.0), timeout_s=0.01)
    assert emu.frames_delayed > 5
    assert b.stats.sequence_gaps > 0  # a late frame shows up as a gap
    emu.stop()


def test_a_reply_held_back_in_lock_step_comes_when_the_host_asks_again() -> None:
    """In lock-step the board's time moves only with the host's ticks: a HELLO_REPLY or a
    ZERO_REPLY held back for delay came out only once torques flowed, which they never did
    (the host waits for those replies first). Nine replies in ten held back: the handshake
    and the zeroing still succeed, with the host's retries."""
    emu, b = make(faults="delay=0.9,delay_ms=8", seed=0)
    assert b.offsets is not None and emu.zeroed
    for _ in range(50):
        b.step((0.0, 0.0), timeout_s=0.01)
    assert emu.frames_delayed > 30 and b.stats.states >= 45
    emu.stop()


@pytest.mark.slow
def test_wall_clock_mode_streams_at_the_control_rate() -> None:
    emu = FirmwareEmulator(RobotSim(CFG), CFG, transport="pty", time_mode="wall")
    b = BoardDriver(emu.start(), CFG)
    b.open()
    n0 = b.stats.states
    b0 = emu.board_s_total()  # (the handshake took board time too)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:
        b.send_torque((0.0, 0.0))
        b.latest()
        time.sleep(PERIOD)
    n = b.stats.states - n0
    board_s = emu.board_s_total() - b0
    # one state per period of the board's own time (a host stall of more than 100 ms makes
    # the emulator resynchronise, and that stretch has neither board time nor states)
    assert 0.9 * CFG.control.rate_hz * board_s - 3 < n < 1.1 * CFG.control.rate_hz * board_s + 3
    assert board_s > 0.5
    assert abs(board_s - (time.monotonic() - t0)) < 0.3
    b.close()
    emu.stop()


def test_show_target_reaches_the_patient() -> None:
    pat = VirtualPatient(seed=0)
    emu = FirmwareEmulator(RobotSim(CFG, patient=pat), CFG, transport="direct")
    emu.start()
    emu.show_target((0.05, 0.4))
    assert pat.target == (0.05, 0.4)
    emu.show_target(None)
    assert pat.target is None
    emu.stop()


def test_bad_arguments() -> None:
    with pytest.raises(UserError):
        FirmwareEmulator(RobotSim(CFG), CFG, transport="usb")
    with pytest.raises(UserError):
        FirmwareEmulator(RobotSim(CFG), CFG, transport="direct", time_mode="wall")


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--seed", "-3"], "-3 must be a whole number >= 0"),
        (["--config", "/nonexistent/x.toml"], "no such config file"),
        (["--inject", "bogus"], "bad item 'bogus'"),
    ],
)
def test_the_emulator_process_refuses_bad_arguments_in_one_line(capsys, args, needle):
    """`python -m rehabdata.drivers.emulator` (what EmulatorProcess starts, and a developer
    runs by hand): a bad seed, config or fault spec is one line on stderr and exit code 2,
    before any board is served."""
    from rehabdata.drivers.emulator import main

    try:
        code = main(args)
    except SystemExit as e:  # (argparse refuses while parsing)
        code = e.code
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    line = err.strip().splitlines()[-1]
    assert line.startswith("python -m rehabdata.drivers.emulator: error:") and needle in line, err
    assert "Traceback" not in err


def test_a_pty_emulator_leaves_no_temporary_folder() -> None:
    """The pty's own temporary folder goes with the emulator (1500 of them were left in /tmp),
    and an emulator started again makes it anew."""
    import os

    emu = emulator_for(transport="pty", time_mode="wall")
    folder = os.path.dirname(emu.start())
    assert os.path.isdir(folder)
    emu.stop()
    assert not os.path.exists(folder)
    assert os.path.dirname(emu.start()) == folder and os.path.isdir(folder)
    emu.stop()
    assert not os.path.exists(folder)
