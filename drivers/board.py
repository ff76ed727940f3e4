"""Board driver: handshake, zeroing, newest state, torque commands, heartbeat, fault handling.

The contract (docs/architecture.md)::

    board = BoardDriver(url, cfg)
    info = board.open()                 # handshake -> protocol, firmware, robot type
    board.zero()                        # zeroing/homing
    state = board.latest()              # newest State or None (non-blocking)
    board.send_torque(tau, enable)      # returns the active Fault flags (0: sent as asked)
    board.stats                         # crc_errors, drops, sequence_gaps, reconnects, rtt
    board.close()                       # zero torque, then close

Whenever a fault is active (the board reports one, the newest state is older than
``control.stale_ms``, ``link.bad_frame_burst`` bad frames came in a row, the link is down, or the
board reset since the last zeroing), :meth:`send_torque` sends zero torque with enable off
instead, and :attr:`faults` / :attr:`fault_reason` say why (bits of :class:`schema.Fault`).
Transient faults clear by themselves when good states flow again; a board reset latches until
:meth:`zero` (or :meth:`clear_faults`). The caller should ramp torque back in after any fault.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from rehabdata.config import Config
from rehabdata.drivers import protocol as P
from rehabdata.drivers.clock import WALL, Clock
from rehabdata.drivers.errors import BoardFaultError, HandshakeError, ProtocolVersionError
from rehabdata.drivers.link import LinkStats, SerialLink
from rehabdata.schema import Fault

BoardState = P.State
_T_STATE = P.T_STATE
_DISCONNECTED = int(Fault.DISCONNECTED)
_STALE = int(Fault.STALE_STATE)
_BAD_FRAMES = int(Fault.BAD_FRAMES)
_BOARD_FAULT = int(Fault.BOARD_FAULT)

_S_ZEROED = int(P.Status.ZEROED)
#: after a reconnect, HELLO is sent again this often (ns) until its reply comes
HELLO_RESEND_NS = 50_000_000
#: zeroing: the request is sent again this often (s) until its reply comes
ZERO_RESEND_S = 0.2
#: a state whose clock is behind the newest one's, but by less than LATE_US and whose number is
#: at most LATE_SEQ behind, came late (delayed on the way), not from a board that restarted
#: (which counts from 0 again, its clock too)
LATE_SEQ, LATE_US = 1 << 16, 1_000_000
_ROBOT_NAMES = {P.RobotType.FIVEBAR: "fivebar", P.RobotType.SERIAL2R: "serial2r"}
#: Board-reported fault bits that block torque.
_BLOCKING_BOARD = int(
    Fault.BOARD_FAULT | Fault.OVERCURRENT | Fault.ENCODER_STUCK | Fault.IMU_SATURATED
)


class RobotMismatchError(HandshakeError):
    """The board is a different robot than the configuration describes."""


@dataclass(frozen=True)
class BoardInfo:
    """What the handshake told us."""

    port: str
    protocol: int
    firmware: str
    robot_type: str
    capabilities: int
    encoder_cpr: int
    board_uid: int

    @property
    def has_force_sensor(self) -> bool:
        return bool(self.capabilities & P.Capability.FORCE_SENSOR)

    @property
    def has_emg(self) -> bool:
        return bool(self.capabilities & P.Capability.EMG)

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


class BoardDriver:
    """Driver of the master board over a :class:`SerialLink` (see the module docstring)."""

    def __init__(
        self,
        url: str,
        cfg: Config | None = None,
        *,
        clock: Clock = WALL,
        handshake_timeout_s: float | None = None,
        heartbeat_s: float | None = None,
        bad_frame_burst: int | None = None,
        check_robot: bool = True,
    ) -> None:
        cfg = cfg or Config()
        lc = cfg.link
        self.url = url
        self.cfg = cfg
        self.clock = clock
        self.link = SerialLink(
            url, baudrate=lc.baudrate, reconnect_s=lc.reconnect_ms * 1e-3, clock=clock
        )
        self.link.on_reconnect = self._on_reconnect
        self.handshake_timeout_s = (
            lc.handshake_timeout_s if handshake_timeout_s is None else handshake_timeout_s
        )
        self.heartbeat_ns = int(
            (lc.heartbeat_ms * 1e-3 if heartbeat_s is None else heartbeat_s) * 1e9
        )
        self.bad_frame_burst = lc.bad_frame_burst if bad_frame_burst is None else bad_frame_burst
        self.stale_ns = int(cfg.control.stale_ms * 1e6)
        self.check_robot = check_robot
        self.info: BoardInfo | None = None
        self.offsets: tuple[float, float] | None = None
        self._scale = 2 * math.pi / (cfg.robot.encoder_cpr * cfg.robot.gear_ratio)
        self._state: P.State | None = None
        self._last_rx = 0
        self._last_board_us = -1
        self._seq = 0
        self._zero_seq = 0
        self._zero_reply: P.ZeroReply | None = None
        self._hello: P.HelloReply | None = None
        self._next_hb = 0
        self._enc = P.TorqueEncoder()
        self._latched = 0
        self._board_faults = 0
        self.faults = int(Fault.DISCONNECTED)
        self.fault_reason = "not open"
        self.fault_log: deque[tuple[int, int, str]] = deque(maxlen=1000)
        self.fault_events = 0
        self.board_resets = 0
        self.late_states = 0  # states that came after a newer one (dropped, not a reset)
        self._refused = ""  # why the board on the link is not the one zeroed (never cleared)
        self._hello_due: int | None = None  # when to send HELLO again after a reconnect (ns)
        self.blocked_commands = 0
        self.last_sent: tuple[int, bool, float, float] = (0, False, 0.0, 0.0)

    # -- opening -------------------------------------------------------------------------
    def open(self) -> BoardInfo:
        """Open the port and handshake. Raises NoDevice/PortBusy/Handshake/ProtocolVersion."""
        self.link.open()
        reply = self._handshake()
        self.info = self._check_hello(reply)
        self._last_rx = self.clock.now_ns()
        self._update_faults(self._last_rx)
        return self.info

    def _handshake(self) -> P.HelloReply:
        deadline = time.monotonic() + self.handshake_timeout_s
        next_send = 0.0
        self._hello = None
        while True:
            now = time.monotonic()
            if now >= next_send:
                self.link.send(P.Hello(P.PROTOCOL_VERSION))
                next_send = now + 0.05
            self._pump()
            if self._hello is not None:
                return self._hello
            if now >= deadline:
                self.link.close()
                raise HandshakeError(
                    f"no handshake reply from {self.url} within {self.handshake_timeout_s:g} s: "
                    "is the board powered and running rehabdata firmware?",
                    self.url,
                )
            self.link.wait(0.005)

    def _check_hello(self, h: P.HelloReply) -> BoardInfo:
        if h.protocol != P.PROTOCOL_VERSION:
            self.link.close()
            raise ProtocolVersionError(
                f"board at {self.url} speaks protocol version {h.protocol}; this software speaks "
                f"version {P.PROTOCOL_VERSION} (update the firmware or rehabdata)",
                self.url,
            )
        info = self._info_of(h)
        robot = info.robot_type
        if self.check_robot:
            want = self.cfg.robot.model
            if robot != want:
                self.link.close()
                raise RobotMismatchError(
                    f"board at {self.url} is a {robot} robot but robot.model = {want!r}", self.url
                )
            if h.encoder_cpr != self.cfg.robot.encoder_cpr:
                self.link.close()
                raise RobotMismatchError(
                    f"board at {self.url} reports {h.encoder_cpr} encoder counts/rev but "
                    f"robot.encoder_cpr = {self.cfg.robot.encoder_cpr}",
                    self.url,
                )
        return info

    def _info_of(self, h: P.HelloReply) -> BoardInfo:
        robot = _ROBOT_NAMES.get(h.robot_type, f"unknown({h.robot_type})")
        return BoardInfo(
            self.url, h.protocol, h.firmware, robot, h.capabilities, h.encoder_cpr, h.board_uid
        )

    def _on_reconnect(self) -> None:
        self.link.send(P.Hello(P.PROTOCOL_VERSION))
        now = self.clock.now_ns()
        self._last_rx = now  # staleness counts from the reconnect
        self._hello_due = now + HELLO_RESEND_NS  # (until its reply comes: see latest)

    # -- receiving -----------------------------------------------------------------------
    def receive(self) -> bool:
        """Take in and decode what the board has sent so far (non-blocking), without the fault
        bookkeeping of :meth:`latest`; True if a new state came. A real-time loop calls it
        while it waits for its deadline, so that the tick itself finds the newest state
        already decoded."""
        old = self._state
        self._pump()
        return self._state is not old

    def _pump(self) -> None:
        msgs = self.link.poll()
        if not msgs:
            return
        now = self.clock.now_ns()
        for m in msgs:
            t = m.TYPE
            if t == _T_STATE:
                if m.board_time_us < self._last_board_us:
                    last = self._state
                    if (
                        last is not None
                        and 0 < (last.seq - m.seq) & 0xFFFFFFFF < LATE_SEQ
                        and self._last_board_us - m.board_time_us < LATE_US
                    ):
                        # an older state delivered late (after a newer one): not a reset;
                        # the newest stays the newest
                        self.late_states += 1
                        continue
                    self._board_reset("its clock went backwards")
                elif self.offsets is not None and not m.status & _S_ZEROED:
                    # zeroed here, but the board says it is not: it restarted unseen (while the
                    # link was down, its announcement lost)
                    self._board_reset("it reports it is not zeroed")
                self._last_board_us = m.board_time_us
                m.rx_ns = now
                self._state = m
                self._last_rx = now
                self._board_faults = m.faults
            elif t == P.MsgType.HELLO_REPLY:
                if self.info is not None:
                    changed = self._changed_board(m)
                    if changed:  # (a latch zeroing does not clear: not the board we zeroed)
                        self._refused = f"board at {self.url} {changed}"
                        self._latch(Fault.BOARD_FAULT, self._refused)
                    elif m.reason == P.HelloReason.BOOT:
                        self._board_reset("the board announced it")
                self._hello = m
                self._hello_due = None
            elif t == P.MsgType.ZERO_REPLY:
                if m.seq == self._zero_seq:
                    self._zero_reply = m
            elif t == P.MsgType.FAULT_REPORT:
                self._board_faults |= m.faults
                self.fault_log.append((now, int(m.faults), f"board fault report code {m.code}"))

    def _changed_board(self, h: P.HelloReply) -> str:
        """How a HELLO_REPLY after the first differs from the board the handshake found (its
        protocol, robot, encoder resolution or identity), or ''."""
        was, now = self.info, self._info_of(h)
        assert was is not None
        if now.protocol != was.protocol:
            return f"now speaks protocol {now.protocol}, not {was.protocol}"
        if now.robot_type != was.robot_type:
            return f"is now a {now.robot_type}, not the {was.robot_type} it was"
        if now.encoder_cpr != was.encoder_cpr:
            return f"now reports {now.encoder_cpr} encoder counts/rev, not {was.encoder_cpr}"
        if now.board_uid != was.board_uid:
            return f"is another board (id 0x{now.board_uid:x}, not 0x{was.board_uid:x})"
        return ""

    def _board_reset(self, why: str) -> None:
        self.board_resets += 1
        self.offsets = None
        self._last_board_us = -1
        self.link.forget_sequence()
        self._latch(Fault.BOARD_FAULT, f"board reset ({why}): zeroing lost, call zero() again")

    def _latch(self, bit: int, reason: str) -> None:
        self._latched |= int(bit)
        self.fault_log.append((self.clock.now_ns(), int(bit), reason))
        self._latched_reason = reason

    def _update_faults(self, now: int) -> int:
        f = self._latched
        if self._refused:
            f |= _BOARD_FAULT
        if not self.link.connected:
            f |= _DISCONNECTED
        elif now - self._last_rx > self.stale_ns:
            f |= _STALE
        if self.link.decoder.bad_streak >= self.bad_frame_burst:
            f |= _BAD_FRAMES
        bf = self._board_faults
        if bf & _BLOCKING_BOARD:
            f |= _BOARD_FAULT | (bf & _BLOCKING_BOARD)
        f = int(f)
        if f != self.faults:
            self.faults = f
            self.fault_reason = self._reason(f, now)
            if f:
                self.fault_events += 1
            self.fault_log.append((now, f, self.fault_reason))
        return f

    def _reason(self, f: int, now: int) -> str:
        if not f:
            return ""
        parts = []
        if f & Fault.DISCONNECTED:
            parts.append(f"link to {self.url} down ({self.link.disconnect_reason or 'closed'})")
        if f & Fault.STALE_STATE:
            age = (now - self._last_rx) / 1e6
            parts.append(f"stale state: none for {age:.1f} ms (limit {self.stale_ns / 1e6:g} ms)")
        if f & Fault.BAD_FRAMES:
            parts.append(
                f"{self.link.decoder.bad_streak} bad frames in a row "
                f"(last: {self.link.decoder.last_bad})"
            )
        if f & Fault.BOARD_FAULT:
            if self._refused:
                parts.append(self._refused)
            elif self._latched & Fault.BOARD_FAULT:
                parts.append(getattr(self, "_latched_reason", "board fault"))
            if self._board_faults:
                parts.append(f"board reports {Fault(self._board_faults & 0xFFFF)!r}")
        return "; ".join(parts)

    def latest(self, read: bool = True) -> P.State | None:
        """The newest state report (None before the first). Non-blocking; updates faults.

        ``read=False`` skips reading the port: the caller has just taken in what came
        (:meth:`receive`), and the empty read would cost a system call."""
        if read:
            self._pump()
        now = self.clock.now_ns()
        self._update_faults(now)
        if now >= self._next_hb:
            self._next_hb = now + self.heartbeat_ns
            self.link.heartbeat()
        due = self._hello_due
        if due is not None and now >= due and self.link.connected:  # (a HELLO lost on the
            self.link.send(P.Hello(P.PROTOCOL_VERSION))  # way: the board streams only after
            self._hello_due = now + HELLO_RESEND_NS  # one)
        return self._state

    def wait_state(self, timeout_s: float, for_cmd: int | None = None) -> P.State | None:
        """Block up to ``timeout_s`` (wall) for a new state report and return the newest state.

        With ``for_cmd``, wait for the state that answers torque command ``for_cmd`` (its
        ``cmd_seq``), as a lock-step emulator sends; otherwise for any state newer than the
        current one. Returns the newest state (possibly old) when the time runs out.
        """
        deadline = None  # read the wall clock only if the state is not there yet (lock-step)
        old = self._state
        resets = self.board_resets
        while True:
            s = self.latest()
            if s is not None and (
                (for_cmd is None and s is not old)
                or (for_cmd is not None and ((s.cmd_seq - for_cmd) & 0xFFFFFFFF) < 0x80000000)
                or self.board_resets != resets  # a reset board never answers that command
            ):
                return s
            if deadline is None:
                deadline = time.monotonic() + timeout_s
            left = deadline - time.monotonic()
            if left <= 0:
                return s
            self.link.wait(min(left, 0.002))

    def step(self, tau: Any, enable: bool = True, timeout_s: float = 0.5) -> P.State | None:
        """Lock-step tick: send torques, then wait for the state that answers them."""
        self.send_torque(tau, enable)
        return self.wait_state(timeout_s, for_cmd=self._seq)

    # -- commanding ----------------------------------------------------------------------
    def send_torque(self, tau: Any, enable: bool = True) -> int:
        """Send joint torques [N m]; sends zero with enable off while a fault is active.

        Returns the active :class:`schema.Fault` flags (0 when sent as asked). Torque goes
        out only once :meth:`zero` has succeeded: before, zero is sent with enable off and
        BOARD_FAULT returned (the angles, so every limit, are not known yet).
        """
        f = self._update_faults(self.clock.now_ns())
        if f:
            enable = False
            t1 = t2 = 0.0
            self.blocked_commands += 1
        elif enable and self.offsets is None:
            # never zeroed: the angles, so every joint and workspace limit, are not known
            # (after a reset the latched BOARD_FAULT says so; before the first zero() this)
            enable = False
            t1 = t2 = 0.0
            self.blocked_commands += 1
            f = _BOARD_FAULT
        elif enable:
            t1 = float(tau[0])
            t2 = float(tau[1])
        else:
            t1 = t2 = 0.0
        self._seq = seq = (self._seq + 1) & 0xFFFFFFFF
        self.link.send_frame(self._enc.encode(seq, enable, t1, t2))
        self.last_sent = (seq, enable, t1, t2)
        return f

    def warm(self) -> None:
        """Encode the last command again and send nothing: the control loop's warming pass
        (:class:`rehabdata.loop.TickWarmer`). The encoder's buffer gets the same bytes."""
        seq, enable, t1, t2 = self.last_sent
        self._enc.encode(seq, enable, t1, t2)

    def heartbeat(self) -> bool:
        return self.link.heartbeat()

    def zero(
        self,
        method: int = P.ZeroMethod.IMU,
        q_ref: tuple[float, float] = (0.0, 0.0),
        timeout_s: float = 1.0,
    ) -> tuple[float, float]:
        """Zeroing/homing; returns and stores the joint angle offsets [rad]."""
        if self._refused:
            raise BoardFaultError(f"{self._refused}: reconnect to the board you mean")
        self._zero_seq = (self._zero_seq + 1) & 0xFFFFFFFF
        self._zero_reply = None
        request = P.ZeroRequest(self._zero_seq, int(method), q_ref[0], q_ref[1])
        self.link.send(request)
        now = time.monotonic()
        deadline, resend = now + timeout_s, now + ZERO_RESEND_S
        resets = self.board_resets
        while self._zero_reply is None:
            now = time.monotonic()
            if now >= deadline:
                raise BoardFaultError(f"board at {self.url}: no zeroing reply in {timeout_s:g} s")
            if now >= resend:  # (the request or its reply lost on the way: ask again)
                self.link.send(request)
                resend = now + ZERO_RESEND_S
            self.link.wait(0.002)
            self._pump()
            if self.board_resets != resets:  # the board restarted meanwhile: what it answered
                self._zero_reply = None  # before is of the board it was; ask the new one
                resets = self.board_resets
                self.link.send(request)
        r = self._zero_reply
        if r.result != P.ZeroResult.OK:
            raise BoardFaultError(
                f"board at {self.url} refused zeroing: {P.ZeroResult(r.result).name}"
            )
        self.offsets = (r.offset1, r.offset2)
        self._latched &= ~int(Fault.BOARD_FAULT)
        self._update_faults(self.clock.now_ns())
        return self.offsets

    def clear_faults(self) -> None:
        """Forget latched faults (transient ones clear by themselves)."""
        self._latched = 0
        self._update_faults(self.clock.now_ns())

    def joint_angles(self, state: P.State) -> tuple[float, float]:
        """Joint angles [rad] from encoder counts and the zeroing offsets."""
        o = self.offsets or (0.0, 0.0)
        c = state.encoder_counts
        return (o[0] + self._scale * c[0], o[1] + self._scale * c[1])

    @property
    def stats(self) -> LinkStats:
        return self.link.stats

    def stats_dict(self) -> dict[str, Any]:
        d = self.link.stats.to_dict()
        d.update(
            fault_events=self.fault_events,
            board_resets=self.board_resets,
            late_states=self.late_states,
            blocked_commands=self.blocked_commands,
            commands_sent=self._seq,
        )
        return d

    def close(self) -> None:
        """Zero torque (twice, in case one is lost), then close the port."""
        if self.link.connected:
            for _ in range(2):
                self._seq = (self._seq + 1) & 0xFFFFFFFF
                self.link.send_frame(self._enc.encode(self._seq, False, 0.0, 0.0))
        self.link.close()
        self.faults = int(Fault.DISCONNECTED)
        self.fault_reason = "closed"

    def __enter__(self) -> BoardDriver:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
