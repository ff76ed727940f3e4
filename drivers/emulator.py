"""Firmware emulator: the master board's firmware, in Python, wrapped around the simulator.

It speaks the wire protocol (:mod:`rehabdata.drivers.protocol`) over

- ``"pty"``: a pseudo-terminal (``os.openpty``, raw mode on the master). The driver opens a
  stable symlink to the slave (like ``/dev/serial/by-id/...``), so after an injected
  disconnect the device comes back at the same path;
- ``"socket"``: a loopback TCP socket (``socket://127.0.0.1:PORT``);
- ``"direct"``: an in-process port (``emu://N``) that runs the firmware synchronously inside
  the driver's write, with no thread at all (lock-step only; deterministic and fastest).

Time modes:

- ``"lockstep"`` (virtual time): each host tick (a torque command, or a frame that arrived
  damaged or was dropped, since the board cannot tell those apart) advances physics by one
  control period, then one state report goes out. :meth:`FirmwareEmulator.run_for` free-runs
  the board with no commands (to test the watchdog in simulated time).
- ``"wall"``: an own thread runs physics at 1 kHz against the wall clock and sends state
  reports at the control rate.

The board watchdog zeroes torque when no valid command came for ``link.watchdog_ms``: torque is
never applied beyond that many milliseconds after the last valid command (checked per physics
substep in board time). Every loss of commands is logged (:attr:`FirmwareEmulator.episodes`), so
``max_torque_after_link_loss_ms`` is measured as the board saw it.

Faults are injected from a SPEC such as ``bitflip=1e-3,drop=1e-3,delay=1e-3,disconnect@3``
(see :func:`parse_faults`).
"""

from __future__ import annotations

import functools
import itertools
import math
import os
import select
import socket
import struct
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import serial

from rehabdata.config import Config
from rehabdata.drivers import protocol as P
from rehabdata.drivers.link import register_url
from rehabdata.drivers.physics import SimStatus
from rehabdata.errors import UserError
from rehabdata.schema import Fault

FIRMWARE_VERSION = (1, 0, 0)
# plain ints for the per-tick status word (IntFlag arithmetic is slow)
_S_ENABLED = int(P.Status.ENABLED)
_S_ZEROED = int(P.Status.ZEROED)
_S_WATCHDOG = int(P.Status.WATCHDOG)
_S_BOOTED = int(P.Status.BOOTED)
_S_TORQUE_SAT = int(P.Status.TORQUE_SATURATED)
_S_HARD_STOP = int(P.Status.AT_HARD_STOP)
_SIM_TORQUE_SAT = int(SimStatus.TORQUE_SATURATED)
_SIM_HARD_STOP = int(SimStatus.AT_HARD_STOP)
_F_IMU_SAT = int(Fault.IMU_SATURATED)
_T_TORQUE = P.T_TORQUE
_EVENT_DEFAULT_S = {"disconnect": 0.3, "reset": 0.0, "stuck_encoder": 1.0, "imu_saturation": 0.5}
_RATES = ("bitflip", "drop", "delay", "delay_ms")


#: a shown dot that moved less than this since the last update is pursued, not re-reached
PURSUIT_JUMP_M = 5e-3


class FaultSpecError(UserError):
    """A fault-injection SPEC (``rehab link-test --inject``, ``rehab run --faults``) cannot be
    parsed."""


@dataclass
class FaultEvent:
    kind: str
    at_s: float
    duration_s: float
    done: bool = False


@dataclass
class FaultSpec:
    """Rates (per byte for bitflip, per frame for drop/delay) and one-shot events (board s)."""

    bitflip: float = 0.0
    drop: float = 0.0
    delay: float = 0.0
    delay_ms: float = 10.0
    events: list[FaultEvent] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "bitflip": self.bitflip,
            "drop": self.drop,
            "delay": self.delay,
            "delay_ms": self.delay_ms,
            "events": [f"{e.kind}@{e.at_s:g}:{e.duration_s:g}" for e in self.events],
        }

    def check_within(self, seconds: float, flag: str) -> None:
        """Refuse (FaultSpecError, one line) an event a run of ``seconds`` would end before:
        asked for and never injected, the run would look like a link that stood the fault."""
        late = [e for e in self.events if e.at_s >= seconds]
        if late:
            names = ", ".join(f"{e.kind}@{e.at_s:g}" for e in late)
            raise FaultSpecError(f"{flag}: {names} comes after the run's end ({seconds:g} s)")


def parse_faults(spec: str | None) -> FaultSpec:
    """Parse ``"bitflip=1e-3,drop=1e-3,delay=1e-2,delay_ms=8,disconnect@3,reset@5:0,..."``.

    ``NAME=RATE`` sets a rate (bitflip per byte, drop and delay per frame, both directions;
    delay_ms how long a delayed frame waits). ``EVENT@SECONDS[:DURATION]`` schedules a one-shot
    event in board time: disconnect (default 0.3 s away), reset, stuck_encoder (1 s),
    imu_saturation (0.5 s).
    """
    fs = FaultSpec()
    if not spec:
        return fs
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        try:
            if "@" in item:
                kind, _, when = item.partition("@")
                at, _, dur = when.partition(":")
                if kind not in _EVENT_DEFAULT_S:
                    raise ValueError(f"unknown event {kind!r}")
                d = float(dur) if dur else _EVENT_DEFAULT_S[kind]
                t = float(at)
                if not (t >= 0 and d >= 0):
                    raise ValueError("times must be >= 0")
                fs.events.append(FaultEvent(kind, t, d))
            else:
                name, _, val = item.partition("=")
                if name not in _RATES:
                    raise ValueError(f"unknown rate {name!r}")
                v = float(val)
                if not (0.0 <= v <= (1e4 if name == "delay_ms" else 1.0)):
                    raise ValueError(f"{name} out of range")
                setattr(fs, name, v)
        except ValueError as e:
            raise FaultSpecError(
                f"fault spec {spec!r}: bad item {item!r} ({e}); expected e.g. "
                "bitflip=1e-3,drop=1e-3,delay=1e-3,disconnect@3,reset@5,stuck_encoder@2,"
                "imu_saturation@4 (rates in [0, 1], times in seconds)"
            ) from None
    fs.events.sort(key=lambda e: e.at_s)
    return fs


# -- transports ------------------------------------------------------------------------------
_FRAME_FINISH_S = 0.05  # how long a write waits for room to finish a frame it began


def _write_whole(fd: Any, write: Any, data: bytes) -> bool:
    """Write one frame whole, as a board's UART sends it, or drop it whole when the host has
    stopped reading (no room at all): half a frame would also spoil the next one on the wire.
    A frame begun and not finished within ``_FRAME_FINISH_S`` stays torn (the receiver counts
    one bad frame). ``write`` is a non-blocking write to ``fd`` that returns the bytes taken."""
    try:
        n = write(data)
    except OSError:  # BlockingIOError too: no room at all
        return False
    if n == len(data):
        return True
    rest = memoryview(data)[n:]  # there was room for part of it: finish it
    deadline = time.monotonic() + _FRAME_FINISH_S
    while rest:
        if time.monotonic() > deadline:
            return False
        try:
            select.select([], [fd], [], 0.005)
            rest = rest[write(rest) :]
        except BlockingIOError:
            continue
        except (OSError, ValueError):  # closed meanwhile (the link went down)
            return False
    return True


class _PtyTransport:
    """Pseudo-terminal with a stable symlink the driver opens."""

    def __init__(self, link_path: str | None) -> None:
        self._dir: str | None = None
        if link_path is None:
            self._dir = tempfile.mkdtemp(prefix="rehab-emu-")
            link_path = os.path.join(self._dir, "ttyEMU0")
        self.url = link_path
        self.master = -1
        self.slave = -1

    def up(self) -> None:
        if self._dir is not None:  # (removed by a stop: an emulator may start again)
            os.makedirs(self._dir, exist_ok=True)
        self.master, self.slave = os.openpty()
        self._write = functools.partial(os.write, self.master)  # (a new master each time)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        tmp = f"{self.url}.tmp{os.getpid()}"
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, self.url)

    def down(self) -> None:
        try:
            os.unlink(self.url)
        except FileNotFoundError:
            pass
        for fd in (self.master, self.slave):
            if fd >= 0:
                os.close(fd)
        self.master = self.slave = -1

    def fileno(self) -> int:
        return self.master

    def read(self) -> bytes:
        if self.master < 0:
            return b""
        try:
            return os.read(self.master, 65536)
        except (BlockingIOError, OSError):
            return b""

    def write(self, data: bytes) -> bool:
        if self.master < 0:
            return False
        return _write_whole(self.master, self._write, data)


class _SocketTransport:
    """Loopback TCP: one client at a time, same port after a disconnect."""

    def __init__(self, port: int = 0) -> None:
        self.port = port
        self.server: socket.socket | None = None
        self.client: socket.socket | None = None
        self.url = ""

    def up(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self.port))
        s.listen(1)
        s.setblocking(False)
        self.port = s.getsockname()[1]
        self.url = f"socket://127.0.0.1:{self.port}"
        self.server = s

    def down(self) -> None:
        for s in (self.client, self.server):
            if s is not None:
                s.close()
        self.client = self.server = None

    def _accept(self) -> None:
        if self.server is None:
            return
        try:
            c, _ = self.server.accept()
        except (BlockingIOError, OSError):
            return
        c.setblocking(False)
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.client is not None:
            self.client.close()
        self.client = c

    def fileno(self) -> int:
        if self.client is not None:
            return self.client.fileno()
        return self.server.fileno() if self.server is not None else -1

    def read(self) -> bytes:
        if self.client is None:
            self._accept()
            return b""
        try:
            data = self.client.recv(65536)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if not data:
            self.client.close()
            self.client = None
            self._accept()
        return data

    def write(self, data: bytes) -> bool:
        if self.client is None:
            return False
        return _write_whole(self.client, self.client.send, data)


class DirectPort:
    """An in-process serial-like port: writes run the firmware synchronously."""

    def __init__(self, emu: FirmwareEmulator) -> None:
        self._emu = emu
        self._rx = bytearray()
        self.is_open = True

    def _check(self) -> None:
        if not self.is_open or self._emu._direct_port is not self:
            raise serial.SerialException("device disconnected")

    @property
    def in_waiting(self) -> int:
        self._check()
        return len(self._rx)

    def read(self, n: int = 1) -> bytes:
        self._check()
        data = bytes(self._rx[:n])
        del self._rx[:n]
        return data

    def write(self, data: bytes) -> int:
        self._check()
        self._emu._on_bytes(data if type(data) is bytes else bytes(data))
        return len(data)

    def wait_readable(self, timeout_s: float) -> bool:
        return bool(self._rx)

    def close(self) -> None:
        self.is_open = False


class _DirectTransport:
    _ids = itertools.count(1)

    def __init__(self, emu: FirmwareEmulator) -> None:
        self.emu = emu
        self.url = f"emu://{next(self._ids)}"
        self.alive = False

    def _open(self) -> DirectPort:
        if not self.alive:
            raise OSError("emulated device unplugged")
        port = DirectPort(self.emu)
        self.emu._direct_port = port
        return port

    def up(self) -> None:
        self.alive = True
        register_url(self.url, self._open)

    def down(self) -> None:
        self.alive = False
        self.emu._direct_port = None

    def close(self) -> None:
        self.down()
        register_url(self.url, None)

    def fileno(self) -> int:
        return -1

    def read(self) -> bytes:
        return b""

    def write(self, data: bytes) -> bool:
        port = self.emu._direct_port
        if port is None:
            return False
        port._rx += data
        return True


# -- the firmware ----------------------------------------------------------------------------
@dataclass
class LossEpisode:
    """Commands stopped (board time, s) and when torque was last applied after that."""

    last_cmd_s: float
    trip_s: float
    torque_until_s: float

    @property
    def torque_after_loss_ms(self) -> float:
        return round(max(0.0, self.torque_until_s - self.last_cmd_s) * 1e3, 6)  # to the ns


class FirmwareEmulator:
    """The board's firmware around a ``RobotSim`` (see the module docstring).

    ``start()`` returns the URL the driver should open; ``stop()`` ends it. ``show_target(xy)``
    tells the virtual patient what the screen shows. :meth:`report` sums up what the board saw.
    """

    def __init__(
        self,
        sim: Any,
        cfg: Config | None = None,
        *,
        transport: str = "pty",
        time_mode: str = "lockstep",
        faults: FaultSpec | str | None = None,
        seed: int = 0,
        link_path: str | None = None,
        socket_port: int = 0,
        firmware: tuple[int, int, int] = FIRMWARE_VERSION,
        protocol: int = P.PROTOCOL_VERSION,
        board_uid: int = 0xE1A7,
    ) -> None:
        cfg = cfg or Config()
        if transport not in ("pty", "socket", "direct"):
            raise UserError(f"unknown emulator transport {transport!r}: pty, socket or direct")
        if time_mode not in ("lockstep", "wall"):
            raise UserError(f"unknown time mode {time_mode!r}: lockstep or wall")
        if transport == "direct" and time_mode == "wall":
            raise UserError("the direct transport runs in lock-step only")
        self.sim = sim
        self.cfg = cfg
        self.time_mode = time_mode
        self.faults = faults if isinstance(faults, FaultSpec) else parse_faults(faults)
        self.rng = np.random.default_rng(seed)
        self.period_s = 1.0 / cfg.control.rate_hz
        self.watchdog_s = cfg.link.watchdog_ms * 1e-3
        self.dt = float(getattr(sim, "dt", 1e-3))
        self.firmware = firmware
        self.protocol = protocol
        self.board_uid = board_uid
        r = cfg.robot
        self.robot_type = P.RobotType.SERIAL2R if r.model == "serial2r" else P.RobotType.FIVEBAR
        caps = P.Capability.IMU
        if r.has_force_sensor:
            caps |= P.Capability.FORCE_SENSOR
        if r.has_emg:
            caps |= P.Capability.EMG
        self.capabilities = int(caps)
        self._has_force = bool(r.has_force_sensor)
        self._has_emg = bool(r.has_emg)
        self._scale = 2 * np.pi / (r.encoder_cpr * r.gear_ratio)
        # the state report: one precompiled Struct for the head and this robot's extra channels
        n_extra = 2 * self._has_force + 2 * self._has_emg
        self._state_struct = struct.Struct(P.STATE_HEAD.format + "f" * n_extra)
        self._state_buf = bytearray(1 + self._state_struct.size)
        self._state_buf[0] = P.MsgType.STATE
        self._state_tail = (2 if self._has_force else 0, 2 if self._has_emg else 0)
        fast = getattr(sim, "sensor_values", None)
        self._sensor_values = fast if callable(fast) else None
        self._direct_port: DirectPort | None = None
        if transport == "pty":
            self.transport: Any = _PtyTransport(link_path)
        elif transport == "socket":
            self.transport = _SocketTransport(socket_port)
        else:
            self.transport = _DirectTransport(self)
        self.decoder = P.FrameDecoder()
        self.lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._running = False
        #: lock-step: called before each tick of the board, what the screen shows (an (x, y)
        #: or None), shown to the patient then (the screen's own clock is the loop's ticks:
        #: a host polling it in wall time would show a dot in virtual time out of step)
        self.screen_source: Callable[[], Any] | None = None
        self._screen_last: Any = None
        self._boot()
        self._t0 = float(sim.t)
        # counters
        self.states_sent = 0
        self.frames_out = 0
        self.frames_dropped_out = 0
        self.frames_dropped_in = 0
        self.frames_delayed = 0
        self.bits_flipped = 0
        self.commands = 0
        self.watchdog_trips = 0
        self.resets = 0
        self.disconnects = 0
        self.write_failures = 0
        self.episodes: list[LossEpisode] = []
        self.crash = ""
        self.log: list[dict[str, Any]] = []
        self._delayed: list[tuple[float, bytes]] = []
        self._disconnected_until = -1.0

    # -- board state -------------------------------------------------------------------------
    def _boot(self) -> None:
        self.seq = 0
        self.boot_s = float(self.sim.t)
        self.streaming = False
        self.host_ok = True  # the host's HELLO was of our protocol (or none came yet)
        self.zeroed = False
        self.enable = False
        self._tau = (0.0, 0.0)  # last commanded torques (plain floats; .tau as an array)
        self.cmd_seq = 0
        self.last_cmd_s = float(self.sim.t)
        self.tripped = True  # no torque until the first valid command
        self._torque_until = self.last_cmd_s
        self.applied_on = False
        self.count_offset = np.asarray(self.sim.sensors().encoder_counts, dtype=np.int64).copy()
        self.offsets = (0.0, 0.0)
        self.stuck_counts: tuple[int, int] | None = None
        self._stuck_until = -1.0
        self._sat_until = -1.0
        self._faults_last = 0  # the fault bits of the last state (a new one gets a FAULT_REPORT)
        self.sim.command(np.zeros(2), False)

    @property
    def board_s(self) -> float:
        return float(self.sim.t) - self.boot_s

    def now_ns(self) -> int:
        """Simulated time in ns (a clock for the driver in lock-step virtual time)."""
        return round(float(self.sim.t) * 1e9)

    def _note(self, kind: str, **kw: Any) -> None:
        self.log.append({"t": round(float(self.sim.t), 6), "kind": kind, **kw})

    # -- input -------------------------------------------------------------------------------
    def _flip(self, data: bytes) -> bytes:
        p = self.faults.bitflip
        if p <= 0 or not data:
            return data
        k = self.rng.binomial(len(data) * 8, p / 8)  # p per byte ≈ one flipped bit per byte
        if not k:
            return data
        b = bytearray(data)
        for pos in self.rng.integers(0, len(b) * 8, size=k):
            b[pos >> 3] ^= 1 << (pos & 7)
        self.bits_flipped += int(k)
        return bytes(b)

    def _on_bytes(self, data: bytes) -> None:
        with self.lock:
            faults = self.faults
            if faults.bitflip > 0:
                data = self._flip(data)
            dec = self.decoder
            bad0 = dec.n_bad
            msgs = dec.feed(data)
            ticks = dec.n_bad - bad0
            if (
                self._delayed
                and self.time_mode == "lockstep"
                and any(m.TYPE != _T_TORQUE for m in msgs)
            ):
                # in lock-step the board's time stands still between the host's ticks: a
                # host that asks again (HELLO, ZERO, a heartbeat) has waited, and what was
                # held back for delay comes out first (else a delayed reply never would)
                self._release_delayed(everything=True)
            for m in msgs:
                if faults.drop and self.rng.random() < faults.drop:
                    self.frames_dropped_in += 1
                    ticks += m.TYPE == _T_TORQUE
                    continue
                ticks += self._handle(m)
            if self.time_mode == "lockstep":
                src = self.screen_source
                if ticks and src is not None:
                    xy = src()
                    last = self._screen_last
                    if xy is not last and (
                        xy is None or last is None or xy[0] != last[0] or xy[1] != last[1]
                    ):
                        self._screen_last = xy
                        patient = getattr(self.sim, "patient", None)
                        if patient is not None:
                            show_to_patient(patient, xy, self.sim.t, self)
                for _ in range(ticks):
                    self._advance(self.period_s)
                    self._release_delayed()
                    self._send_state()

    def _handle(self, m: Any) -> int:
        t = m.TYPE
        if t == _T_TORQUE:
            if not self.host_ok:  # (a host of another protocol: its commands are not ours)
                return 0
            self.commands += 1
            now = float(self.sim.t)
            if self.tripped:
                self.tripped = False
                self._note("commands_resumed", gap_ms=round((now - self.last_cmd_s) * 1e3, 3))
            self.last_cmd_s = now
            self.cmd_seq = m.seq
            self.enable = bool(m.enable)
            self._tau = (m.tau1, m.tau2)
            self._apply()
            return 1
        if t == P.MsgType.HELLO:
            # (a host of another protocol learns ours from the reply; nothing more is said)
            self.host_ok = m.protocol == self.protocol
            self.streaming = self.host_ok
            self._out(P.encode(self._hello(P.HelloReason.REPLY)))
            if not self.host_ok:
                return 0
            if self.time_mode == "lockstep":
                self._send_state()  # the host has a state before its first command
        elif t == P.MsgType.HEARTBEAT:
            self._out(P.encode(P.HeartbeatEcho(m.seq, m.host_time_us, self._board_us())))
        elif t == P.MsgType.ZERO:
            self._zero(m)
        return 0

    def _hello(self, reason: int) -> P.HelloReply:
        fw = self.firmware
        return P.HelloReply(
            self.protocol,
            fw[0],
            fw[1],
            fw[2],
            int(self.robot_type),
            self.capabilities,
            int(reason),
            self.cfg.robot.encoder_cpr,
            self.board_uid,
        )

    def _zero(self, m: P.ZeroRequest) -> None:
        counts = self._counts()
        if m.method == P.ZeroMethod.SET:
            q = (m.q1, m.q2)
        else:  # IMU homing: the firmware finds the true pose (ground truth here)
            q = tuple(float(v) for v in np.asarray(self.sim.truth()["q"])[:2])
        self.offsets = (q[0] - self._scale * counts[0], q[1] - self._scale * counts[1])
        self.zeroed = True
        self._note("zeroed", offsets=list(self.offsets))
        self._out(P.encode(P.ZeroReply(m.seq, P.ZeroResult.OK, *self.offsets)))
        if self.time_mode == "lockstep":
            self._send_state()

    # -- physics and watchdog ------------------------------------------------------------------
    def _apply(self) -> None:
        on = not self.tripped and self.enable
        tau = self._tau
        self.sim.command(tau if on else (0.0, 0.0), on)
        self.applied_on = on and bool(tau[0] or tau[1])

    @property
    def tau(self) -> np.ndarray:
        """The last commanded torques (N m) as the board holds them."""
        return np.array(self._tau)

    def _advance(self, duration: float) -> None:
        """Integrate ``duration`` in whole substeps of dt, enforcing the watchdog per substep.

        While the watchdog cannot trip and no event is due within ``duration``, the substeps
        go to the simulator in one call (same result, less overhead).
        """
        sim = self.sim
        dt = self.dt
        n = max(1, round(duration / dt))
        t = float(sim.t)
        end = t + n * dt
        ev = self._next_event_s
        if (self.tripped or end - self.last_cmd_s <= self.watchdog_s + 1e-9) and (
            ev is None or end - self._t0 < ev
        ):
            sim.advance(n * dt)
            if self.applied_on:
                self._torque_until = float(sim.t)
            return
        for _ in range(n):
            t = float(sim.t)
            if not self.tripped and t + dt - self.last_cmd_s > self.watchdog_s + 1e-9:
                self._trip(t)
            sim.advance(dt)
            if self.applied_on:
                self._torque_until = float(sim.t)
            if ev is not None:
                self._events()
                ev = self._next_event_s

    def _trip(self, t: float) -> None:
        self.tripped = True
        self.watchdog_trips += 1
        until = max(self._torque_until, self.last_cmd_s)
        self.episodes.append(LossEpisode(self.last_cmd_s, t, until))
        self._note(
            "watchdog_trip",
            last_cmd=round(self.last_cmd_s, 6),
            torque_after_loss_ms=round((until - self.last_cmd_s) * 1e3, 3),
        )
        self._apply()
        self._out(
            P.encode(P.FaultReport(self.seq, self._board_us(), int(Fault.WATCHDOG), 1)),
        )

    @property
    def _next_event_s(self) -> float | None:
        for e in self.faults.events:
            if not e.done:
                return e.at_s
        return None

    def _events(self) -> None:
        for e in self.faults.events:
            if e.done or self.board_s_total() < e.at_s:
                continue
            e.done = True
            self._note(e.kind, duration_s=e.duration_s)
            if e.kind == "disconnect":
                self._disconnect(e.duration_s)
            elif e.kind == "reset":
                self.resets += 1
                self._boot()
                self.streaming = True
                self._out(P.encode(self._hello(P.HelloReason.BOOT)))
            elif e.kind == "stuck_encoder":
                self._stuck_until = float(self.sim.t) + e.duration_s
                self.stuck_counts = self._counts(raw=True)
            elif e.kind == "imu_saturation":
                self._sat_until = float(self.sim.t) + e.duration_s

    def board_s_total(self) -> float:
        """Seconds of board time since the emulator started (fault events use this)."""
        return float(self.sim.t) - self._t0

    def _disconnect(self, duration: float) -> None:
        self.disconnects += 1
        self.streaming = False
        self.transport.down()
        if self.time_mode == "lockstep":
            # the board keeps running while unplugged: free-run it (the watchdog trips)
            self._advance(duration)
            time.sleep(min(duration, 0.02))
            self._reconnect()
        else:
            self._disconnected_until = float(self.sim.t) + duration

    def _reconnect(self) -> None:
        self.transport.up()
        self._disconnected_until = -1.0
        self.decoder.reset()
        self._note("reconnected")

    # -- output ------------------------------------------------------------------------------
    def _board_us(self) -> int:
        return max(0, round(self.board_s * 1e6))

    def _counts(self, raw: bool = False) -> tuple[int, int]:
        c = np.asarray(self.sim.sensors().encoder_counts, dtype=np.int64)
        if not raw:
            c = c - self.count_offset
        return int(c[0]), int(c[1])

    def _send_state(self) -> None:
        if not self.streaming:
            return
        sim = self.sim
        fast = self._sensor_values
        if fast is not None:
            (c1, c2, a0, a1, a2, a3, a4, a5, g0, g1, g2, g3, g4, g5, i1, i2, f1, f2, e1, e2,
             sim_status) = fast()  # fmt: skip
            faults = 0
            accel = (a0, a1, a2, a3, a4, a5)
            gyro = (g0, g1, g2, g3, g4, g5)
        else:  # any simulator with sensors() -> SensorSample
            s = sim.sensors()
            c1, c2 = int(s.encoder_counts[0]), int(s.encoder_counts[1])
            accel = s.imu_accel.tolist()
            gyro = s.imu_gyro.tolist()
            i1, i2 = s.motor_current.tolist()[:2]
            f1, f2 = s.force_sensor[:2].tolist() if self._has_force else (0.0, 0.0)
            e1, e2 = s.emg[:2].tolist() if self._has_emg else (0.0, 0.0)
            faults = int(s.faults)
            sim_status = int(s.status)
        t = sim.t
        if self.stuck_counts is not None:
            if t < self._stuck_until:
                c1, c2 = self.stuck_counts
            else:
                self.stuck_counts = None
        off = self.count_offset
        if t < self._sat_until:
            rng = self.cfg.sensors.accel_range
            accel = [rng if a >= 0 else -rng for a in accel]
            faults |= _F_IMU_SAT
        status = 0  # SimStatus bits, mapped to the board's own
        if sim_status & _SIM_TORQUE_SAT:
            status |= _S_TORQUE_SAT
        if sim_status & _SIM_HARD_STOP:
            status |= _S_HARD_STOP
        tripped = self.tripped
        if self.enable and not tripped:
            status |= _S_ENABLED
        if self.zeroed:
            status |= _S_ZEROED
        if tripped:
            status |= _S_WATCHDOG
        board_s = t - self.boot_s
        if board_s < 0.1:
            status |= _S_BOOTED
        us = round(board_s * 1e6)
        self.seq = seq = (self.seq + 1) & 0xFFFFFFFF
        buf = self._state_buf
        self._state_struct.pack_into(
            buf,
            1,
            seq,
            us if us > 0 else 0,
            int(c1) - int(off[0]),
            int(c2) - int(off[1]),
            *accel,
            *gyro,
            i1,
            i2,
            status & 0xFFFF,
            faults & 0xFFFFFFFF,
            self.cmd_seq,
            *self._state_tail,
            *((f1, f2) if self._has_force else ()),
            *((e1, e2) if self._has_emg else ()),
        )
        self.states_sent += 1
        self._out(P.wrap_body(buf))
        if faults != self._faults_last:
            new = faults & ~self._faults_last
            self._faults_last = faults
            if new:  # (sent once, as a fault sets: code 2, a fault bit of the states)
                self._out(P.encode(P.FaultReport(seq, us if us > 0 else 0, new, 2)))

    def _out(self, frame: bytes) -> None:
        f = self.faults
        if not (f.drop or f.delay or f.bitflip > 0):  # a clean link: straight out
            if self.transport.write(frame):
                self.frames_out += 1
            else:
                self.write_failures += 1
            return
        if f.drop and self.rng.random() < f.drop:
            self.frames_dropped_out += 1
            return
        if f.delay and self.rng.random() < f.delay:
            self.frames_delayed += 1
            self._delayed.append((float(self.sim.t) + f.delay_ms * 1e-3, frame))
            return
        self._write(self._flip(frame))

    def _write(self, data: bytes) -> None:
        if self.transport.write(data):
            self.frames_out += 1
        else:
            self.write_failures += 1

    def _release_delayed(self, everything: bool = False) -> None:
        if not self._delayed:
            return
        t = math.inf if everything else float(self.sim.t)
        keep = []
        for due, fr in self._delayed:
            if due <= t:
                self._write(self._flip(fr))
            else:
                keep.append((due, fr))
        self._delayed = keep

    # -- running -----------------------------------------------------------------------------
    @property
    def url(self) -> str:
        return self.transport.url

    def start(self) -> str:
        """Bring the transport up (and the thread, unless direct); returns the URL to open."""
        self.transport.up()
        if isinstance(self.transport, _DirectTransport):
            return self.url
        self._running = True
        target = self._run_wall if self.time_mode == "wall" else self._run_lockstep
        self._thread = threading.Thread(
            target=self._guard, args=(target,), name="firmware-emulator", daemon=True
        )
        self._thread.start()
        return self.url

    def pause(self) -> dict[str, Any]:
        """Stop physics and state reports but keep the port open (to drain the wire)."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self.lock:
            self.streaming = False
            return self.report()

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self.lock:
            self.streaming = False
            if isinstance(self.transport, _DirectTransport):
                self.transport.close()
            else:
                self.transport.down()
                dir_ = getattr(self.transport, "_dir", None)
                if dir_ is not None:  # (the pty's own temporary folder: empty once it is down)
                    try:
                        os.rmdir(dir_)
                    except OSError:
                        pass

    def __enter__(self) -> FirmwareEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _guard(self, target: Any) -> None:
        try:
            target()
        except Exception as e:  # a firmware crash: record it, the tests look for it
            self.crash = f"{type(e).__name__}: {e}"
            self._note("crash", error=self.crash)
            raise

    def _wait_input(self, timeout: float) -> bytes:
        fd = self.transport.fileno()
        if fd < 0:
            time.sleep(max(0.0, min(timeout, 0.05)))
            return b""
        try:
            r, _, _ = select.select([fd], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            return b""
        return self.transport.read() if r else b""

    def _run_lockstep(self) -> None:
        while self._running:
            data = self._wait_input(0.05)
            if data:
                self._on_bytes(data)
            with self.lock:
                self._release_delayed()

    def _run_wall(self) -> None:
        step = self.dt
        t_wall0 = time.monotonic()
        t_sim0 = float(self.sim.t)
        next_state = t_sim0 + self.period_s
        while self._running:
            data = self.transport.read()  # what arrived while this thread was not running
            while data:  # is handled before the catch-up (a UART interrupt would have)
                self._on_bytes(data)
                data = self.transport.read()
            target = t_sim0 + (time.monotonic() - t_wall0)
            with self.lock:
                if self._disconnected_until >= 0 and float(self.sim.t) >= self._disconnected_until:
                    self._reconnect()
                n = int((target - float(self.sim.t)) / step)
                if n > 100:  # fell far behind (stalled): resynchronise instead of catching up
                    self._note("resync", behind_ms=round((target - float(self.sim.t)) * 1e3, 1))
                    t_sim0 = float(self.sim.t)
                    t_wall0 = time.monotonic()
                    next_state = t_sim0 + self.period_s
                    n = 1
                for _ in range(max(0, n)):
                    self._advance(step)
                    if float(self.sim.t) >= next_state - 1e-9:
                        next_state += self.period_s
                        self._send_state()
                self._release_delayed()
            nxt = t_wall0 + (float(self.sim.t) - t_sim0) + step
            data = self._wait_input(nxt - time.monotonic())
            while data:
                self._on_bytes(data)
                data = self.transport.read()

    def run_for(self, seconds: float) -> None:
        """Lock-step only: let the board run ``seconds`` with no host commands."""
        with self.lock:
            n = round(seconds / self.period_s)
            for _ in range(n):
                self._advance(self.period_s)
                self._send_state()

    def show_target(self, xy: Any) -> None:
        """Tell the virtual patient what the screen shows (None: nothing).

        A dot that moved less than :data:`PURSUIT_JUMP_M` since the last call is a moving
        target: the patient pursues it (``track_target``) instead of planning a new reach."""
        patient = getattr(self.sim, "patient", None)
        if patient is not None:
            with self.lock:
                show_to_patient(patient, xy, self.sim.t, self)

    # -- results -----------------------------------------------------------------------------
    def max_torque_after_link_loss_ms(self) -> float:
        return max((e.torque_after_loss_ms for e in self.episodes), default=0.0)

    def report(self) -> dict[str, Any]:
        return {
            "states_sent": self.states_sent,
            "frames_out": self.frames_out,
            "frames_dropped_out": self.frames_dropped_out,
            "frames_dropped_in": self.frames_dropped_in,
            "frames_delayed": self.frames_delayed,
            "bits_flipped": self.bits_flipped,
            "commands": self.commands,
            "bad_frames_in": self.decoder.stats.bad,
            "watchdog_trips": self.watchdog_trips,
            "link_loss_episodes": len(self.episodes),
            "max_torque_after_link_loss_ms": self.max_torque_after_link_loss_ms(),
            "watchdog_trips_at_s": [round(e.trip_s - self._t0, 4) for e in self.episodes[:20]],
            "disconnects": self.disconnects,
            "resets": self.resets,
            "write_failures": self.write_failures,
            "board_time_s": self.board_s_total(),
            "crash": self.crash,
        }


def emulator_for(cfg: Config | None = None, *, seed: int = 0, **kw: Any) -> FirmwareEmulator:
    """A firmware emulator around the project's simulator (``RobotSim``) with its patient."""
    from rehabdata.drivers.physics import RobotSim  # the other half of issue 3

    cfg = cfg or Config()
    patient = None
    try:
        from rehabdata.drivers.patient import VirtualPatient

        patient = VirtualPatient(seed=seed)
    except Exception:  # noqa: BLE001 - no patient: the handle is free
        patient = None
    sim = RobotSim(cfg, patient=patient, seed=seed)
    return FirmwareEmulator(sim, cfg, seed=seed, **kw)


def show_to_patient(patient: Any, xy: Any, t: float, memo: Any) -> None:
    """Show ``xy`` (or nothing) to a virtual patient at simulated time ``t``; ``memo`` keeps the
    last shown position (attribute ``_shown``) to tell a moving dot from a new target."""
    last = getattr(memo, "_shown", None)
    if xy is None:
        memo._shown = None
        patient.show_target(None, t=t)
        return
    xy = np.asarray(xy, dtype=float)
    track = getattr(patient, "track_target", None)
    if last is not None and track is not None and np.hypot(*(xy - last)) < PURSUIT_JUMP_M:
        track(xy, t=t)
    elif last is None or np.hypot(*(xy - last)) > 1e-9:
        patient.show_target(xy, t=t)
    memo._shown = xy


__all__ = [
    "DirectPort",
    "EmulatorProcess",
    "FaultSpec",
    "FaultSpecError",
    "FirmwareEmulator",
    "LossEpisode",
    "emulator_for",
    "parse_faults",
]


# -- as a separate process ---------------------------------------------------------------------
class EmulatorProcess:
    """The firmware emulator in its own process (no GIL shared with the control loop).

    ``start()`` returns the URL to open; ``show_target(xy)`` is the side channel to the
    virtual patient; ``report()`` and ``stop()`` return :meth:`FirmwareEmulator.report`.
    Commands travel as JSON lines on the child's stdin, answers on its stdout.
    """

    def __init__(
        self,
        cfg: Config | None = None,
        *,
        transport: str = "pty",
        time_mode: str = "wall",
        faults: str | None = None,
        seed: int = 0,
    ) -> None:
        self.cfg = cfg or Config()
        self.args = ["--transport", transport, "--time", time_mode, "--seed", str(seed)]
        if faults:
            self.args += ["--inject", faults]
        self.proc: Any = None
        self.url = ""

    def start(self, timeout_s: float = 30.0) -> str:
        import subprocess
        import sys

        import tomli_w

        fd, path = tempfile.mkstemp(prefix="rehab-emu-", suffix=".toml")
        with os.fdopen(fd, "wb") as f:
            tomli_w.dump(self.cfg.to_dict(), f)
        self._cfg_path = path
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rehabdata.drivers.emulator", "--config", path, *self.args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.url = self._answer(timeout_s)["url"]
        return self.url

    def _answer(self, timeout_s: float = 10.0) -> dict[str, Any]:
        import json

        r, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        line = self.proc.stdout.readline() if r else ""
        if not line:
            raise UserError("the firmware emulator process did not answer")
        return json.loads(line)

    def _ask(self, **cmd: Any) -> dict[str, Any]:
        import json

        self.proc.stdin.write(json.dumps(cmd) + "\n")
        self.proc.stdin.flush()
        return self._answer()

    def show_target(self, xy: Any) -> None:
        self._ask(cmd="show_target", xy=None if xy is None else [float(xy[0]), float(xy[1])])

    def report(self) -> dict[str, Any]:
        return self._ask(cmd="report")

    def pause(self) -> dict[str, Any]:
        """Stop physics and state reports, keep the port open; returns the report."""
        return self._ask(cmd="pause")

    def stop(self) -> dict[str, Any]:
        if self.proc is None:
            return {}
        try:
            rep = self._ask(cmd="stop")
        except (UserError, OSError, ValueError):
            rep = {}
        try:
            self.proc.wait(timeout=5)
        except Exception:  # noqa: BLE001
            self.proc.kill()
        self.proc = None
        try:
            os.unlink(self._cfg_path)
        except OSError:
            pass
        return rep


def main(argv: list[str] | None = None) -> int:
    """``python -m rehabdata.drivers.emulator``: serve one emulated board (see EmulatorProcess)."""
    import argparse
    import json
    import sys

    from rehabdata.cli import seed_arg
    from rehabdata.config import load_config

    p = argparse.ArgumentParser(prog="python -m rehabdata.drivers.emulator")
    p.add_argument("--config")
    p.add_argument("--transport", default="pty", choices=("pty", "socket"))
    p.add_argument("--time", default="wall", choices=("wall", "lockstep"))
    p.add_argument("--inject", default="")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument("--link-path")
    a = p.parse_args(argv)
    try:
        emu = emulator_for(
            load_config(a.config),
            seed=a.seed,
            transport=a.transport,
            time_mode=a.time,
            faults=a.inject,
            link_path=a.link_path,
        )
    except UserError as e:  # a bad config or fault spec: one line, as the rehab commands say it
        sys.stderr.write(f"{p.prog}: error: {e}\n")
        return 2

    def say(obj: dict[str, Any]) -> None:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()

    say({"url": emu.start()})
    try:
        for line in sys.stdin:
            cmd = json.loads(line)
            kind = cmd.get("cmd")
            if kind == "show_target":
                emu.show_target(cmd.get("xy"))
                say({"ok": True})
            elif kind == "report":
                say(emu.report())
            elif kind == "pause":
                emu.pause()
                say(emu.report())
            elif kind == "stop":
                break
            else:
                say({"error": f"unknown command {kind!r}"})
    finally:
        emu.stop()
        say(emu.report())
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
