"""Wire protocol between the PC and the robot's master board (docs/protocol.md).

A frame on the wire is ``COBS(type ‖ payload ‖ crc16) ‖ 0x00``:

- ``type`` is one byte (host → board below 0x80, board → host from 0x80);
- ``payload`` is a little-endian packed struct (the :data:`STRUCTS` below);
- ``crc16`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor;
  check value 0x29B1 for ``b"123456789"``) over ``type ‖ payload``, sent little-endian;
- COBS (Cheshire & Baker, "Consistent Overhead Byte Stuffing", IEEE/ACM Trans. Netw. 7(2), 1999)
  removes every 0x00 so a 0x00 byte delimits frames and a receiver resynchronises at the next one.

:class:`FrameDecoder` is the streaming receiver: feed it arbitrary chunks, it returns the
messages completed so far, counts CRC errors, COBS garbage, oversize and malformed frames, and
never raises on bad input. Encoding uses precompiled :class:`struct.Struct` objects.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field, fields
from enum import IntEnum, IntFlag
from typing import Any, ClassVar

from cobs import cobs

from rehabdata.drivers.errors import ProtocolError

#: Version of this protocol; the handshake refuses a board that speaks another one.
PROTOCOL_VERSION = 1
#: Longest accepted frame on the wire (COBS-encoded, without the delimiter). Longer is oversize.
MAX_FRAME = 255
#: Most optional channels of each kind a state report may carry.
MAX_FORCE = 3
MAX_EMG = 8
DELIMITER = b"\x00"

_crc = binascii.crc_hqx
_cobs_encode = cobs.encode
_cobs_decode = cobs.decode
_CobsError = cobs.DecodeError


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF)."""
    return _crc(data, 0xFFFF)


class MsgType(IntEnum):
    """Message type byte. Host → board < 0x80 ≤ board → host."""

    HELLO = 0x01
    TORQUE = 0x02
    HEARTBEAT = 0x03
    ZERO = 0x04
    HELLO_REPLY = 0x81
    STATE = 0x82
    HEARTBEAT_ECHO = 0x83
    ZERO_REPLY = 0x84
    FAULT_REPORT = 0x85


class RobotType(IntEnum):
    FIVEBAR = 0
    SERIAL2R = 1


class Capability(IntFlag):
    """Optional hardware announced in the handshake."""

    NONE = 0
    FORCE_SENSOR = 1 << 0
    EMG = 1 << 1
    IMU = 1 << 2


class Status(IntFlag):
    """Board status bits in a state report."""

    NONE = 0
    ENABLED = 1 << 0  # torque output enabled
    ZEROED = 1 << 1  # homing done since power-on
    WATCHDOG = 1 << 2  # watchdog holds torque at zero (no valid command for 20 ms)
    BOOTED = 1 << 3  # first reports after a reset
    TORQUE_SATURATED = 1 << 4  # a commanded torque exceeded the motor limit and was clipped
    AT_HARD_STOP = 1 << 5  # a joint is against a mechanical stop (limit switch)


class ZeroMethod(IntEnum):
    IMU = 0  # the board homes itself with the link IMUs
    SET = 1  # the current pose is the given reference angles


class ZeroResult(IntEnum):
    OK = 0
    FAILED = 1
    BUSY = 2


class HelloReason(IntEnum):
    REPLY = 0  # answer to a HELLO
    BOOT = 1  # sent unsolicited after power-on or reset


@dataclass(slots=True)
class Hello:
    """Host → board: start of the handshake."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    protocol: int = PROTOCOL_VERSION


@dataclass(slots=True)
class HelloReply:
    """Board → host: who the board is (reply to HELLO, or announcement after a reset)."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO_REPLY
    protocol: int = PROTOCOL_VERSION
    fw_major: int = 0
    fw_minor: int = 0
    fw_patch: int = 0
    robot_type: int = RobotType.FIVEBAR
    capabilities: int = Capability.IMU
    reason: int = HelloReason.REPLY
    encoder_cpr: int = 8192
    board_uid: int = 0

    @property
    def firmware(self) -> str:
        return f"{self.fw_major}.{self.fw_minor}.{self.fw_patch}"


@dataclass(slots=True)
class TorqueCommand:
    """Host → board: joint-side torques [N m] and the enable flag."""

    TYPE: ClassVar[MsgType] = MsgType.TORQUE
    seq: int = 0
    enable: int = 0
    tau1: float = 0.0
    tau2: float = 0.0


@dataclass(slots=True)
class Heartbeat:
    """Host → board: echoed at once as HEARTBEAT_ECHO (round-trip time)."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    seq: int = 0
    host_time_us: int = 0


@dataclass(slots=True)
class HeartbeatEcho:
    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT_ECHO
    seq: int = 0
    host_time_us: int = 0
    board_time_us: int = 0


@dataclass(slots=True)
class ZeroRequest:
    """Host → board: zeroing/homing. ``SET`` declares the current pose to be (q1, q2) rad."""

    TYPE: ClassVar[MsgType] = MsgType.ZERO
    seq: int = 0
    method: int = ZeroMethod.IMU
    q1: float = 0.0
    q2: float = 0.0


@dataclass(slots=True)
class ZeroReply:
    """Board → host: ``q_i = offset_i + 2π · counts_i / (cpr · gear_ratio)``."""

    TYPE: ClassVar[MsgType] = MsgType.ZERO_REPLY
    seq: int = 0
    result: int = ZeroResult.OK
    offset1: float = 0.0
    offset2: float = 0.0


@dataclass(slots=True)
class FaultReport:
    """Board → host, sent when a fault bit sets. ``faults`` uses :class:`schema.Fault` bits."""

    TYPE: ClassVar[MsgType] = MsgType.FAULT_REPORT
    seq: int = 0
    board_time_us: int = 0
    faults: int = 0
    code: int = 0


@dataclass(slots=True)
class State:
    """Board → host state report at the control rate.

    ``force`` and ``emg`` are present only on boards that have them (their lengths travel in
    the frame). ``cmd_seq`` is the sequence number of the last valid torque command applied.
    ``rx_ns`` is filled by the host on receipt (not on the wire).
    """

    TYPE: ClassVar[MsgType] = MsgType.STATE
    seq: int = 0
    board_time_us: int = 0
    encoder_counts: tuple[int, int] = (0, 0)
    imu_accel: tuple[float, ...] = (0.0,) * 6
    imu_gyro: tuple[float, ...] = (0.0,) * 6
    motor_current: tuple[float, float] = (0.0, 0.0)
    status: int = 0
    faults: int = 0
    cmd_seq: int = 0
    force: tuple[float, ...] = ()
    emg: tuple[float, ...] = ()
    rx_ns: int = field(default=0, compare=False)


Message = Hello | HelloReply | TorqueCommand | Heartbeat | HeartbeatEcho
Message = Message | ZeroRequest | ZeroReply | FaultReport | State

#: Payload struct of each fixed-layout message (little-endian, packed).
STRUCTS: dict[MsgType, struct.Struct] = {
    MsgType.HELLO: struct.Struct("<H"),
    MsgType.HELLO_REPLY: struct.Struct("<HBBBBBBII"),
    MsgType.TORQUE: struct.Struct("<IBff"),
    MsgType.HEARTBEAT: struct.Struct("<IQ"),
    MsgType.HEARTBEAT_ECHO: struct.Struct("<IQQ"),
    MsgType.ZERO: struct.Struct("<IBff"),
    MsgType.ZERO_REPLY: struct.Struct("<IBff"),
    MsgType.FAULT_REPORT: struct.Struct("<IQIH"),
}
#: The type bytes as plain ints (an IntEnum member lookup costs ~0.25 us on the per-tick path).
T_STATE = int(MsgType.STATE)
T_TORQUE = int(MsgType.TORQUE)
T_HEARTBEAT_ECHO = int(MsgType.HEARTBEAT_ECHO)
_TORQUE_STRUCT = STRUCTS[MsgType.TORQUE]
#: Fixed head of a STATE payload; ``n_force`` then ``n_emg`` float32 follow.
STATE_HEAD = struct.Struct("<IQ2i6f6f2fHIIBB")
_F32 = struct.Struct("<f")

CLASSES: dict[MsgType, type] = {
    c.TYPE: c
    for c in (
        Hello,
        HelloReply,
        TorqueCommand,
        Heartbeat,
        HeartbeatEcho,
        ZeroRequest,
        ZeroReply,
        FaultReport,
        State,
    )
}
_FIELDS = {t: tuple(f.name for f in fields(c)) for t, c in CLASSES.items()}


def _wrap(body: bytes | bytearray) -> bytes:
    crc = _crc(body, 0xFFFF)
    return _cobs_encode(bytes(body) + bytes((crc & 0xFF, crc >> 8))) + DELIMITER


def wrap_body(body: bytes | bytearray) -> bytes:
    """Frame an already assembled ``type ‖ payload``: ``COBS(body ‖ crc16 LE) ‖ 0x00``."""
    return _wrap(body)


def frame(msg_type: int, payload: bytes) -> bytes:
    """Wrap a payload: ``COBS(type ‖ payload ‖ crc16 LE) ‖ 0x00``."""
    return _wrap(bytes((msg_type,)) + payload)


def payload_of(msg: Any) -> bytes:
    """The packed payload of a message."""
    t = msg.TYPE
    try:
        if t == MsgType.STATE:
            nf, ne = len(msg.force), len(msg.emg)
            if nf > MAX_FORCE or ne > MAX_EMG:
                raise ProtocolError(f"state carries {nf} force and {ne} EMG channels (max 3/8)")
            head = STATE_HEAD.pack(
                msg.seq,
                msg.board_time_us,
                *msg.encoder_counts,
                *msg.imu_accel,
                *msg.imu_gyro,
                *msg.motor_current,
                msg.status,
                msg.faults,
                msg.cmd_seq,
                nf,
                ne,
            )
            return head + struct.pack(f"<{nf + ne}f", *msg.force, *msg.emg)
        names = _FIELDS[t]
        return STRUCTS[t].pack(*(getattr(msg, n) for n in names))
    except struct.error as e:
        raise ProtocolError(f"cannot encode {type(msg).__name__}: {e}") from None


def encode(msg: Any) -> bytes:
    """One message → one delimited frame on the wire."""
    return frame(msg.TYPE, payload_of(msg))


class TorqueEncoder:
    """Allocation-light encoder of the hot-path torque command (one call per control tick)."""

    __slots__ = ("_buf",)

    def __init__(self) -> None:
        self._buf = bytearray(1 + STRUCTS[MsgType.TORQUE].size)
        self._buf[0] = MsgType.TORQUE

    def encode(self, seq: int, enable: bool, tau1: float, tau2: float) -> bytes:
        _TORQUE_STRUCT.pack_into(self._buf, 1, seq & 0xFFFFFFFF, 1 if enable else 0, tau1, tau2)
        return _wrap(self._buf)


def parse_body(body: bytes) -> Any:
    """``type ‖ payload`` (CRC already checked) → message; ValueError if malformed."""
    t = body[0]
    if t == T_STATE:
        n = STATE_HEAD.size + 1
        if len(body) < n:
            raise ValueError("short state")
        v = STATE_HEAD.unpack_from(body, 1)
        nf, ne = v[-2], v[-1]
        if nf > MAX_FORCE or ne > MAX_EMG or len(body) != n + 4 * (nf + ne):
            raise ValueError("bad state length")
        extra = struct.unpack_from(f"<{nf + ne}f", body, n) if nf + ne else ()
        return State(
            v[0],
            v[1],
            (v[2], v[3]),
            v[4:10],
            v[10:16],
            (v[16], v[17]),
            v[18],
            v[19],
            v[20],
            tuple(extra[:nf]),
            tuple(extra[nf:]),
        )
    s = STRUCTS.get(t)  # type: ignore[call-overload]
    if s is None:
        raise KeyError(t)
    if len(body) != 1 + s.size:
        raise ValueError("bad length")
    return CLASSES[t](*s.unpack_from(body, 1))


def decode_frame(encoded: bytes) -> Any:
    """One frame (with or without its 0x00) → message; raises ValueError on any defect."""
    if encoded.endswith(DELIMITER):
        encoded = encoded[:-1]
    try:
        raw = _cobs_decode(encoded)
    except _CobsError as e:
        raise ValueError(f"COBS: {e}") from None
    if len(raw) < 3:
        raise ValueError("short frame")
    body = raw[:-2]
    if _crc(body, 0xFFFF) != (raw[-2] | raw[-1] << 8):
        raise ValueError("CRC mismatch")
    try:
        return parse_body(body)
    except (KeyError, ValueError, struct.error) as e:
        raise ValueError(f"malformed: {e!r}") from None


@dataclass
class DecoderStats:
    """What a :class:`FrameDecoder` has seen. ``bad`` counts every rejected frame."""

    frames: int = 0
    bytes: int = 0
    crc_errors: int = 0
    cobs_errors: int = 0
    oversize: int = 0
    short: int = 0
    unknown_type: int = 0
    malformed: int = 0

    @property
    def bad(self) -> int:
        return (
            self.crc_errors
            + self.cobs_errors
            + self.oversize
            + self.short
            + self.unknown_type
            + self.malformed
        )

    def to_dict(self) -> dict[str, int]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["bad"] = self.bad
        return d


class FrameDecoder:
    """Streaming, non-blocking frame decoder. Never raises on bad input.

    ``feed(chunk)`` returns the list of messages completed by the chunk (often empty). A frame
    longer than :data:`MAX_FRAME` is counted as oversize and skipped up to the next 0x00; so is
    garbage. ``on_bad`` (if given) is called with the kind of each rejected frame, and
    ``bad_streak`` counts rejected frames since the last good one.
    """

    __slots__ = ("_buf", "_skipping", "stats", "bad_streak", "last_bad", "n_bad")

    def __init__(self) -> None:
        self._buf = bytearray()
        self._skipping = False
        self.stats = DecoderStats()
        self.bad_streak = 0
        self.last_bad = ""
        self.n_bad = 0  # = stats.bad, kept as one counter for the per-tick callers

    def reset(self) -> None:
        """Forget a partial frame (after a reconnect)."""
        self._buf.clear()
        self._skipping = False

    def _bad(self, kind: str) -> None:
        st = self.stats
        setattr(st, kind, getattr(st, kind) + 1)
        self.n_bad += 1
        self.bad_streak += 1
        self.last_bad = kind

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[Any]:
        out: list[Any] = []
        if not chunk:
            return out
        st = self.stats
        n = len(chunk)
        st.bytes += n
        buf = self._buf
        if (
            type(chunk) is bytes
            and not buf
            and not self._skipping
            and chunk[-1] == 0
            and chunk.find(0) == n - 1
            and 1 < n <= MAX_FRAME + 1
        ):  # the common case: exactly one whole frame (one per tick in lock-step)
            self._one(bytes(chunk[:-1]), out)
            if out:
                st.frames += 1
            return out
        buf += chunk
        start = 0
        n = len(buf)
        while start < n:
            end = buf.find(0, start)
            if end < 0:
                break
            seg_len = end - start
            if self._skipping:
                self._skipping = False
            elif seg_len == 0:
                pass  # idle delimiter
            elif seg_len > MAX_FRAME:
                self._bad("oversize")
            else:
                self._one(bytes(buf[start:end]), out)
            start = end + 1
        if start:
            del buf[:start]
        if len(buf) > MAX_FRAME:
            if not self._skipping:
                self._bad("oversize")
            self._skipping = True
            buf.clear()
        if out:
            st.frames += len(out)
        return out

    def _one(self, seg: bytes, out: list[Any]) -> None:
        try:
            raw = _cobs_decode(seg)
        except _CobsError:
            self._bad("cobs_errors")
            return
        except Exception:  # noqa: BLE001 - never let bad input escape
            self._bad("cobs_errors")
            return
        if len(raw) < 3:
            self._bad("short")
            return
        body = raw[:-2]
        if _crc(body, 0xFFFF) != (raw[-2] | raw[-1] << 8):
            self._bad("crc_errors")
            return
        try:
            msg = parse_body(body)
        except KeyError:
            self._bad("unknown_type")
            return
        except Exception:  # noqa: BLE001
            self._bad("malformed")
            return
        self.bad_streak = 0
        out.append(msg)


def to_fields(msg: Any) -> dict[str, Any]:
    """A message as a JSON-friendly dict (tuples as lists), for the vectors file and logs."""
    d: dict[str, Any] = {}
    for f in fields(msg):
        if f.name == "rx_ns":
            continue
        v = getattr(msg, f.name)
        d[f.name] = list(v) if isinstance(v, tuple) else int(v) if isinstance(v, IntEnum) else v
    return d


def from_fields(type_name: str, d: dict[str, Any]) -> Any:
    """Inverse of :func:`to_fields` given the :class:`MsgType` name."""
    cls = CLASSES[MsgType[type_name]]
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return cls(**kw)


def example_messages() -> list[tuple[str, Any]]:
    """Representative messages of every type (float values exact in float32) for the vectors."""
    return [
        ("hello", Hello(PROTOCOL_VERSION)),
        ("hello_reply_fivebar", HelloReply(1, 1, 0, 0, RobotType.FIVEBAR, 0b100, 0, 8192, 0xE1A7)),
        (
            "hello_reply_boot_serial2r",
            HelloReply(1, 1, 2, 3, RobotType.SERIAL2R, 0b111, 1, 4096, 7),
        ),
        ("torque_enabled", TorqueCommand(1, 1, 0.5, -1.25)),
        ("torque_disabled", TorqueCommand(0xFFFFFFFF, 0, 0.0, 0.0)),
        ("torque_zero_bytes", TorqueCommand(256, 1, 0.0, 2.0)),
        ("heartbeat", Heartbeat(7, 123_456_789)),
        ("heartbeat_echo", HeartbeatEcho(7, 123_456_789, 1_000_000)),
        ("zero_imu", ZeroRequest(1, ZeroMethod.IMU, 0.0, 0.0)),
        ("zero_set", ZeroRequest(2, ZeroMethod.SET, 1.5, 0.25)),
        ("zero_reply", ZeroReply(2, ZeroResult.OK, 2.5, -0.75)),
        ("fault_report", FaultReport(99, 20_000, 1 << 3, 1)),
        (
            "state_fivebar",
            State(
                42,
                168_000,
                (12345, -6789),
                (0.0, 0.5, 9.75, -0.125, 0.25, 9.8125),
                (0.0, 0.0, 0.5, 0.0, 0.0, -0.5),
                (0.25, -0.25),
                3,
                0,
                41,
            ),
        ),
        (
            "state_serial2r_force_emg",
            State(
                1,
                4_000,
                (0, 1 << 20),
                (1.0,) * 6,
                (-1.0,) * 6,
                (0.0, 0.0),
                2,
                1 << 7,
                0,
                (1.5, -2.5),
                (12.0, 3.5),
            ),
        ),
        ("state_all_zero", State()),
    ]


def write_vectors(path: str) -> None:
    """Write the test vectors file (``drivers/vectors.json``)."""
    import json

    vectors = [
        {"name": n, "type": MsgType(m.TYPE).name, "fields": to_fields(m), "hex": encode(m).hex()}
        for n, m in example_messages()
    ]
    doc = {
        "protocol_version": PROTOCOL_VERSION,
        "framing": "COBS(type | payload | crc16_le) | 0x00; crc16 = CRC-16/CCITT-FALSE over "
        "type | payload (poly 0x1021, init 0xFFFF); payload little-endian packed",
        "vectors": vectors,
    }
    with open(path, "w", encoding="utf-8") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")


if __name__ == "__main__":  # pragma: no cover - regenerate the vectors file
    import sys

    write_vectors(sys.argv[1] if len(sys.argv) > 1 else "drivers/vectors.json")
