"""Board driver against the firmware emulator: handshake, zeroing, faults, errors, cost."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

from rehabdata.config import Config, serial2r_config
from rehabdata.drivers import protocol as P
from rehabdata.drivers.board import BoardDriver, RobotMismatchError
from rehabdata.drivers.clock import VirtualClock
from rehabdata.drivers.emulator import FirmwareEmulator
from rehabdata.drivers.errors import (
    BoardFaultError,
    HandshakeError,
    NoDeviceError,
    PortBusyError,
    ProtocolVersionError,
)
from rehabdata.drivers.physics import RobotSim
from rehabdata.schema import Fault


def make(cfg: Config | None = None, **kw) -> tuple[FirmwareEmulator, BoardDriver]:
    cfg = cfg or Config()
    emu = FirmwareEmulator(
        RobotSim(cfg, seed=1), cfg, transport=kw.pop("transport", "direct"), **kw
    )
    url = emu.start()
    return emu, BoardDriver(url, cfg, clock=emu)


def test_handshake_and_zeroing_give_true_angles() -> None:
    emu, b = make()
    info = b.open()
    assert (info.protocol, info.robot_type, info.encoder_cpr) == (1, "fivebar", 8192)
    assert info.firmware == "1.0.0" and not info.has_emg
    b.zero()
    cfg = Config()
    res = 2 * math.pi / (cfg.robot.encoder_cpr * cfg.robot.gear_ratio)
    slack = res + math.radians(cfg.robot.backlash_deg)
    for _ in range(100):
        s = b.step((0.3, -0.2))
        q = b.joint_angles(s)
        qt = emu.sim.truth()["q"]
        assert abs(q[0] - qt[0]) <= slack and abs(q[1] - qt[1]) <= slack
    assert s.cmd_seq == b.last_sent[0]
    assert b.faults == 0 and b.stats.drops == 0
    b.close()
    assert not emu.enable  # close() commanded zero torque
    emu.stop()


def test_serial2r_state_carries_force_and_emg() -> None:
    cfg = serial2r_config()
    emu, b = make(cfg)
    info = b.open()
    assert info.robot_type == "serial2r" and info.has_force_sensor and info.has_emg
    s = b.step((0.0, 0.0))
    assert len(s.force) == 2 and len(s.emg) == 2
    emu.stop()


def test_protocol_version_mismatch_names_port_and_versions() -> None:
    emu, b = make(protocol=2)
    with pytest.raises(ProtocolVersionError) as e:
        b.open()
    msg = str(e.value)
    assert emu.url in msg and "version 2" in msg and "version 1" in msg
    emu.stop()


def test_robot_mismatch() -> None:
    cfg = serial2r_config()
    emu = FirmwareEmulator(RobotSim(cfg), cfg, transport="direct")
    url = emu.start()
    with pytest.raises(RobotMismatchError, match="serial2r"):
        BoardDriver(url, Config(), clock=emu).open()
    emu.stop()


def test_no_answer_no_device_busy() -> None:
    with pytest.raises(HandshakeError, match="loop://"):
        BoardDriver("loop://", Config(), handshake_timeout_s=0.1).open()
    with pytest.raises(NoDeviceError, match="/nonexistent/ttyACM0"):
        BoardDriver("/nonexistent/ttyACM0", Config()).open()
    emu, b = make(transport="pty")
    b.open()
    with pytest.raises(PortBusyError, match=emu.url):
        BoardDriver(emu.url, Config()).open()
    b.close()
    emu.stop()


def test_no_torque_goes_out_before_the_board_is_zeroed() -> None:
    """Before zero() the angles are the encoders' counts since power-on, so every joint and
    workspace limit computed from them is wrong: a caller's torque went out as it was."""
    emu, b = make()
    b.open()
    b.latest()
    assert b.send_torque((0.4, 0.4)) == Fault.BOARD_FAULT
    assert not emu.enable and not emu.tau.any() and b.blocked_commands == 1
    assert b.send_torque((0.0, 0.0), enable=False) == 0  # (zero torque asks nothing)
    b.zero()
    assert b.send_torque((0.4, 0.4)) == 0
    assert emu.enable and emu.tau[0] == pytest.approx(0.4)
    emu.stop()


def test_stale_state_commands_zero_torque() -> None:
    cfg = Config()
    emu = FirmwareEmulator(RobotSim(cfg), cfg, transport="direct")
    clock = VirtualClock()
    b = BoardDriver(emu.start(), cfg, clock=clock)
    b.open()
    b.zero()
    assert b.send_torque((0.4, 0.4)) == 0
    assert emu.enable and emu.tau[0] == pytest.approx(0.4)
    b.latest()
    clock.advance(cfg.control.stale_ms * 1e-3 + 1e-3)  # host time moves, no new state
    f = b.send_torque((0.4, 0.4))
    assert f & Fault.STALE_STATE
    assert "stale" in b.fault_reason and "20 ms" in b.fault_reason
    assert not emu.enable and not emu.tau.any()  # the board got zero torque, enable off
    b.latest()  # the state answering that command is fresh: the fault clears
    assert b.faults == 0
    assert b.send_torque((0.4, 0.4)) == 0 and emu.enable
    emu.stop()


def test_board_fault_and_bad_frame_burst_zero_torque() -> None:
    emu, b = make(faults="imu_saturation@0.1:0.2")
    b.open()
    b.zero()
    seen = 0
    for _ in range(50):  # 0.2 s
        s = b.step((0.2, 0.2))
        if s.faults & Fault.IMU_SATURATED:
            seen += 1
            assert b.send_torque((0.2, 0.2)) & Fault.BOARD_FAULT
            assert "board reports" in b.fault_reason
            assert not emu.enable
    assert seen >= 20
    emu.stop()
    emu, b = make()
    b.open()
    b.zero()
    emu.faults.bitflip = 0.2  # from now on nearly every frame is damaged
    for _ in range(20):
        b.send_torque((0.2, 0.2))
        b.latest()
    assert b.faults & Fault.BAD_FRAMES and "bad frames in a row" in b.fault_reason
    assert b.last_sent[1] is False and b.last_sent[2:] == (0.0, 0.0)
    emu.stop()


@pytest.mark.parametrize("transport", ["direct", "pty"])
def test_board_reset_latches_until_rezeroed(transport: str) -> None:
    emu, b = make(faults="reset@0.2", transport=transport)
    b.open()
    b.zero()
    for _ in range(100):
        b.step((0.1, 0.1))
    assert b.board_resets == 1 and b.offsets is None
    assert b.faults & Fault.BOARD_FAULT and "reset" in b.fault_reason
    assert b.send_torque((0.1, 0.1)) and not emu.enable
    b.zero()
    s = b.step((0.1, 0.1))
    assert b.faults == 0 and emu.enable
    q = b.joint_angles(s)
    assert np.allclose(q, emu.sim.truth()["q"], atol=2e-3)
    b.close()
    emu.stop()


def test_heartbeat_gives_rtt() -> None:
    emu, b = make(transport="pty", time_mode="wall")
    b = BoardDriver(emu.url, Config())  # wall clock
    b.open()
    for _ in range(3):
        b.heartbeat()
        time.sleep(0.01)
        b.latest()
    assert b.stats.rtt_samples >= 2 and 0 < b.stats.rtt_ms < 500  # ms, not us or s
    b.close()
    emu.stop()


def test_latest_returns_each_new_state_and_send_torque_reaches_the_board() -> None:
    """The hot path over a pty, with the emulator thread paused: after each state written,
    latest() returns it (a pty may split a frame: then the one before, never an older one), and
    every torque command arrives whole and in order. What the two calls cost is measured by
    ``python -m benchmarks link`` (latest_plus_send_us, beside a raw pty read and write)."""
    emu, b = make(transport="pty")
    b = BoardDriver(emu.url, Config())
    b.open()
    b.zero()  # (no torque goes out before)
    emu.pause()
    master = emu.transport.master
    zeroed = int(P.Status.ZEROED)  # (the states of a board that was zeroed)
    # States the emulator sent before it paused may still be on the wire: take them in, then
    # a state numbered just below the test's, so that "the one before" exists from i = 0.
    os.write(master, P.encode(P.State(seq=99, board_time_us=0, status=zeroed)))
    t_end = time.monotonic() + 2.0
    while (s := b.latest()) is None or s.seq != 99:
        assert time.monotonic() < t_end, "the drained state never arrived"
        time.sleep(0.001)
    n = 2000
    got = []
    sent = bytearray()
    for i in range(n):
        os.write(master, P.encode(P.State(seq=i + 100, board_time_us=10 * i, status=zeroed)))
        got.append(b.latest().seq - 100)
        b.send_torque((0.1, -0.2 + i * 1e-4))
        if i % 100 == 0:  # keep the pty's buffer towards the emulator from filling
            while chunk := emu.transport.read():
                sent += chunk
    time.sleep(0.05)
    while chunk := emu.transport.read():
        sent += chunk
    b.close()
    emu.stop()
    lag = np.arange(n) - np.array(got)
    assert lag.min() >= 0 and lag.max() <= 1 and np.count_nonzero(lag) < n // 20, np.unique(lag)
    cmds = [m for m in P.FrameDecoder().feed(bytes(sent)) if m.TYPE == P.MsgType.TORQUE]
    taus = [m.tau2 for m in cmds if m.tau1 == pytest.approx(0.1, abs=1e-6)]
    assert len(taus) >= n
    np.testing.assert_allclose(taus[-n:], -0.2 + np.arange(n) * 1e-4, atol=1e-6)


def test_receive_takes_in_new_states_and_latest_returns_the_newest() -> None:
    """receive() (what the loop calls while it spins) decodes what came and says whether a new
    state did; latest() then returns that state, with the fault bookkeeping. In lock-step the
    board answers each command with one state, so the answers are exact."""
    emu, b = make()
    try:
        b.open()
        b.zero()
        while b.receive():
            pass
        s0 = b.latest()
        assert not b.receive()  # nothing came since
        assert b.latest() is s0
        for _ in range(3):
            b.send_torque((0.1, -0.1), True)
            assert b.receive()  # the state answering it
            s1 = b.latest()
            assert s1 is not s0 and s1.seq > s0.seq and s1.cmd_seq == b.last_sent[0]
            assert not b.receive()
            s0 = s1
        assert b.faults == 0
    finally:
        b.close()
        emu.stop()


def test_the_warming_pass_sends_nothing_and_changes_nothing() -> None:
    """BoardDriver.warm (the control loop's warming pass) encodes the last command again:
    nothing reaches the board, and the next command is numbered and encoded as without it."""
    emu, b = make()
    b.open()
    b.zero()
    b.step((0.3, -0.2))
    seq, sent, out, applied = b._seq, b.last_sent, b.stats.frames_out, emu.cmd_seq
    assert applied == seq
    for _ in range(5):
        b.warm()
    assert (b._seq, b.last_sent, b.stats.frames_out, emu.cmd_seq) == (seq, sent, out, applied)
    s = b.step((0.1, 0.1))
    assert s.cmd_seq == seq + 1 == b.last_sent[0] and b.stats.frames_out == out + 1
    b.close()
    emu.stop()


def test_a_state_that_comes_late_is_no_board_reset() -> None:
    """A state delayed on the way arrives after newer ones (its clock behind theirs): it is
    counted as late and dropped, the newest state stays the newest, and no board reset is
    latched (which wiped the zeroing and held the torque at zero for good)."""
    from rehabdata.drivers.emulator import parse_faults

    emu, b = make()
    b.open()
    b.zero()
    emu.faults = parse_faults("delay=0.05,delay_ms=10")  # (from now: a lock-step emulator
    # releases a delayed frame on its ticks, and zeroing sends none)
    seqs = []
    for _ in range(300):
        s = b.step((0.1, -0.1), timeout_s=0.02)  # (a delayed answer: the next tick's comes)
        if s is not None:
            seqs.append(s.seq)
    emu_delayed = emu.report().get("frames_delayed", 0)
    resets, offsets, late = b.board_resets, b.offsets, b.late_states
    b.close()
    emu.stop()
    assert emu_delayed > 5 and late > 0
    assert resets == 0 and offsets is not None
    assert all(n >= m for m, n in zip(seqs, seqs[1:], strict=False))  # never back in time
    assert b.stats_dict()["late_states"] == b.late_states


def _lose_first(b: BoardDriver, kind: type) -> list:
    """Make the driver's first message of ``kind`` vanish on the wire; the list it returns
    holds the lost message once that happened."""
    lost: list = []
    real_send = b.link.send

    def send(msg):
        if isinstance(msg, kind) and not lost:
            lost.append(msg)
            return True  # (gone on the wire)
        return real_send(msg)

    b.link.send = send
    return lost


def test_zeroing_asks_again_when_its_request_is_lost() -> None:
    """A zeroing request (or its reply) lost on the way is sent again within the timeout
    (link-test with half the frames dropped ended in a traceback: no zeroing reply in 1 s)."""
    emu, b = make()
    b.open()
    lost = _lose_first(b, P.ZeroRequest)
    offsets = b.zero(timeout_s=1.0)
    assert lost and offsets == b.offsets and b.faults == 0
    s = b.step((0.0, 0.0))
    truth = emu.sim.truth()["q"]
    np.testing.assert_allclose(b.joint_angles(s), truth, atol=2e-3)
    b.close()
    emu.stop()


def test_a_board_that_restarted_while_the_link_was_down_is_found_out() -> None:
    """The board resets while the link is down, so its boot announcement is lost; its states
    after the reconnect say it is not zeroed: the driver takes that for the reset (the old
    offsets made the joint angles wrong by degrees, with torque on)."""
    emu, b = make(faults="disconnect@0.2:1.0,reset@0.3")
    b.open()
    b.zero()
    for _ in range(400):
        b.step((0.2, 0.1), timeout_s=0.02)
    resets, offsets, faults, sent = b.board_resets, b.offsets, b.faults, b.last_sent
    b.close()
    emu.stop()
    assert resets >= 1 and offsets is None
    assert faults & int(Fault.BOARD_FAULT) and sent[1] is False and sent[2:] == (0.0, 0.0)


def test_another_board_after_a_reconnect_is_refused_for_good() -> None:
    """After a reconnect the board's HELLO_REPLY is checked again: another board (its id) is
    a fault that zeroing does not clear, and torque stays off (it was accepted silently, with
    the old board's offsets)."""
    emu, b = make(faults="disconnect@0.2:0.1")
    b.open()
    b.zero()
    emu.board_uid = 0x1234  # (what answers after the reconnect)
    for _ in range(150):
        b.step((0.2, 0.1), timeout_s=0.02)
    faults, sent, reconnects = b.faults, b.last_sent, b.stats.reconnects
    with pytest.raises(BoardFaultError, match="another board"):
        b.zero()
    b.close()
    emu.stop()
    assert reconnects >= 1 and faults & int(Fault.BOARD_FAULT)
    assert sent[1] is False and sent[2:] == (0.0, 0.0)


def test_hello_is_sent_again_after_a_reconnect_until_the_board_answers() -> None:
    """The board streams only after a HELLO: one lost on the way after a reconnect is sent
    again (every 50 ms), so the link does not stay stale for good."""
    emu, b = make(faults="disconnect@0.2:0.1")
    b.open()
    b.zero()
    lost = _lose_first(b, P.Hello)
    for _ in range(300):
        b.step((0.0, 0.0), timeout_s=0.02)
    streaming, faults = emu.streaming, b.faults
    b.close()
    emu.stop()
    assert lost and streaming and faults == 0


def test_the_emulator_does_not_talk_across_protocol_versions() -> None:
    """A host of another protocol gets the board's HELLO_REPLY (so it learns the version) and
    nothing more: no stream, and its torque commands are not applied."""
    from rehabdata.drivers.link import SerialLink

    emu = FirmwareEmulator(RobotSim(Config(), seed=1), Config(), transport="direct")
    link = SerialLink(emu.start())
    link.open()
    link.send(P.Hello(P.PROTOCOL_VERSION + 1))
    msgs = link.poll()
    link.send(P.TorqueCommand(1, True, 0.5, 0.5))
    assert [type(m).__name__ for m in msgs] == ["HelloReply"] and not emu.streaming
    assert emu.commands == 0 and not emu.enable
    link.close()
    emu.stop()
