"""Wire protocol: test vectors against reference CRC/COBS, round trips, decoder fuzz, bit flips."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rehabdata.drivers import protocol as P

VECTORS = Path(P.__file__).with_name("vectors.json")


# -- independent reference implementations (from the specifications, not from the code) -------
def crc_ref(data: bytes) -> int:
    """Bitwise CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, MSB first, no final xor."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def cobs_ref(data: bytes) -> bytes:
    """COBS encoder after Cheshire & Baker (1999): blocks of up to 254 non-zero bytes.

    A maximal block (code 0xFF) implies no zero after it, so data ending right after one gets
    no further code byte.
    """
    out = bytearray()
    block = bytearray()
    full = False
    for b in data:
        full = False
        if b == 0:
            out += bytes((len(block) + 1,)) + block
            block = bytearray()
        else:
            block.append(b)
            if len(block) == 254:
                out += b"\xff" + block
                block = bytearray()
                full = True
    if not full:
        out += bytes((len(block) + 1,)) + block
    return bytes(out)


#: Payload layouts as docs/protocol.md tabulates them (field order and struct codes).
LAYOUT = {
    "HELLO": ("<H", ["protocol"]),
    "HELLO_REPLY": (
        "<HBBBBBBII",
        [
            "protocol",
            "fw_major",
            "fw_minor",
            "fw_patch",
            "robot_type",
            "capabilities",
            "reason",
            "encoder_cpr",
            "board_uid",
        ],
    ),
    "TORQUE": ("<IBff", ["seq", "enable", "tau1", "tau2"]),
    "HEARTBEAT": ("<IQ", ["seq", "host_time_us"]),
    "HEARTBEAT_ECHO": ("<IQQ", ["seq", "host_time_us", "board_time_us"]),
    "ZERO": ("<IBff", ["seq", "method", "q1", "q2"]),
    "ZERO_REPLY": ("<IBff", ["seq", "result", "offset1", "offset2"]),
    "FAULT_REPORT": ("<IQIH", ["seq", "board_time_us", "faults", "code"]),
}
TYPE_BYTE = {
    "HELLO": 0x01,
    "TORQUE": 0x02,
    "HEARTBEAT": 0x03,
    "ZERO": 0x04,
    "HELLO_REPLY": 0x81,
    "STATE": 0x82,
    "HEARTBEAT_ECHO": 0x83,
    "ZERO_REPLY": 0x84,
    "FAULT_REPORT": 0x85,
}


def ref_payload(type_name: str, f: dict) -> bytes:
    if type_name == "STATE":
        nf, ne = len(f["force"]), len(f["emg"])
        head = struct.pack(
            "<IQii" + "f" * 6 + "f" * 6 + "ff" + "HIIBB",
            f["seq"],
            f["board_time_us"],
            *f["encoder_counts"],
            *f["imu_accel"],
            *f["imu_gyro"],
            *f["motor_current"],
            f["status"],
            f["faults"],
            f["cmd_seq"],
            nf,
            ne,
        )
        return head + struct.pack(f"<{nf + ne}f", *f["force"], *f["emg"])
    fmt, names = LAYOUT[type_name]
    return struct.pack(fmt, *(f[n] for n in names))


def ref_frame(type_name: str, f: dict) -> bytes:
    body = bytes((TYPE_BYTE[type_name],)) + ref_payload(type_name, f)
    return cobs_ref(body + crc_ref(body).to_bytes(2, "little")) + b"\x00"


def load_vectors() -> list[dict]:
    doc = json.loads(VECTORS.read_text())
    assert doc["protocol_version"] == P.PROTOCOL_VERSION
    return doc["vectors"]


# -- primitives --------------------------------------------------------------------------------
def test_crc_check_value() -> None:
    # the catalogue check value of CRC-16/CCITT-FALSE
    assert P.crc16(b"123456789") == 0x29B1 == crc_ref(b"123456789")


@pytest.mark.parametrize(
    "raw, enc",
    [  # examples from the COBS paper / the usual reference table
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
        (b"\x00" + bytes(range(1, 255)), b"\x01\xff" + bytes(range(1, 255))),
    ],
)
def test_cobs_reference_examples(raw: bytes, enc: bytes) -> None:
    assert cobs_ref(raw) == enc
    assert P._cobs_encode(raw) == enc


def test_every_type_has_a_vector() -> None:
    types = {v["type"] for v in load_vectors()}
    assert types == set(TYPE_BYTE)


@pytest.mark.parametrize("vec", load_vectors(), ids=lambda v: v["name"])
def test_vectors(vec: dict) -> None:
    data = bytes.fromhex(vec["hex"])
    # bytes agree with the independent reference encoding of the tabulated layout
    assert data == ref_frame(vec["type"], vec["fields"])
    # bytes -> message
    msg = P.decode_frame(data)
    assert P.MsgType(msg.TYPE).name == vec["type"]
    assert P.to_fields(msg) == vec["fields"]
    # message -> bytes
    assert P.encode(P.from_fields(vec["type"], vec["fields"])) == data
    assert data.count(0) == 1 and data.endswith(b"\x00")


def test_torque_encoder_matches_generic() -> None:
    enc = P.TorqueEncoder()
    for seq, en, a, b in [(1, True, 0.5, -1.25), (2**32 - 1, False, 0.0, 0.0), (7, True, 3.0, 0)]:
        assert enc.encode(seq, en, a, b) == P.encode(P.TorqueCommand(seq, int(en), a, b))


# -- round trips -------------------------------------------------------------------------------
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
u8 = st.integers(0, 255)
i32 = st.integers(-(2**31), 2**31 - 1)

MESSAGES = st.one_of(
    st.builds(P.Hello, st.integers(0, 65535)),
    st.builds(P.HelloReply, st.integers(0, 65535), u8, u8, u8, u8, u8, u8, u32, u32),
    st.builds(P.TorqueCommand, u32, u8, f32, f32),
    st.builds(P.Heartbeat, u32, u64),
    st.builds(P.HeartbeatEcho, u32, u64, u64),
    st.builds(P.ZeroRequest, u32, u8, f32, f32),
    st.builds(P.ZeroReply, u32, u8, f32, f32),
    st.builds(P.FaultReport, u32, u64, u32, st.integers(0, 65535)),
    st.builds(
        P.State,
        u32,
        u64,
        st.tuples(i32, i32),
        st.tuples(*[f32] * 6),
        st.tuples(*[f32] * 6),
        st.tuples(f32, f32),
        st.integers(0, 65535),
        u32,
        u32,
        st.lists(f32, max_size=P.MAX_FORCE).map(tuple),
        st.lists(f32, max_size=P.MAX_EMG).map(tuple),
    ),
)


@settings(max_examples=400, deadline=None)
@given(MESSAGES)
def test_round_trip_every_type(msg) -> None:
    data = P.encode(msg)
    assert data.count(0) == 1
    assert len(data) - 1 <= P.MAX_FRAME
    assert P.decode_frame(data) == msg
    assert data == ref_frame(P.MsgType(msg.TYPE).name, P.to_fields(msg))


@settings(max_examples=100, deadline=None)
@given(st.lists(MESSAGES, min_size=1, max_size=8), st.data())
def test_decoder_any_chunking(msgs, data) -> None:
    stream = b"".join(P.encode(m) for m in msgs)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    dec = P.FrameDecoder()
    out = []
    prev = 0
    for c in [*cuts, len(stream)]:
        out += dec.feed(stream[prev:c])
        prev = c
    assert out == msgs
    assert dec.stats.bad == 0


def test_encode_rejects_out_of_range() -> None:
    from rehabdata.drivers.errors import ProtocolError

    with pytest.raises(ProtocolError):
        P.encode(P.TorqueCommand(2**32, 1, 0.0, 0.0))
    with pytest.raises(ProtocolError):
        P.encode(P.State(force=(0.0,) * 4))


# -- fuzz --------------------------------------------------------------------------------------
GOOD = [m for _, m in P.example_messages()]
GOOD_FRAMES = [P.encode(m) for m in GOOD]


def _mutated_streams(rng: np.random.Generator, n: int):
    """``n`` streams: a mutated prefix, then a 0x00 and two good frames that must decode."""
    for _ in range(n):
        kind = rng.integers(0, 6)
        base = GOOD_FRAMES[rng.integers(0, len(GOOD_FRAMES))]
        if kind == 0:  # random garbage
            bad = rng.integers(0, 256, rng.integers(0, 400), dtype=np.uint8).tobytes()
        elif kind == 1:  # truncated frame
            bad = base[: rng.integers(0, len(base))]
        elif kind == 2:  # oversize: a long run without a delimiter
            bad = rng.integers(1, 256, rng.integers(P.MAX_FRAME, 3 * P.MAX_FRAME), dtype=np.uint8)
            bad = bad.tobytes()
        elif kind == 3:  # random bit flips in a good frame
            b = bytearray(base)
            for pos in rng.integers(0, len(b) * 8, rng.integers(1, 6)):
                b[pos >> 3] ^= 1 << (pos & 7)
            bad = bytes(b)
        elif kind == 4:  # bytes inserted/deleted
            b = bytearray(base)
            i = int(rng.integers(0, len(b)))
            if rng.random() < 0.5:
                b[i:i] = rng.integers(0, 256, rng.integers(1, 5), dtype=np.uint8).tobytes()
            else:
                del b[i : i + int(rng.integers(1, 5))]
            bad = bytes(b)
        else:  # garbage spliced between frames
            bad = base + rng.integers(0, 256, 30, dtype=np.uint8).tobytes() + base[:10]
        tail = [int(rng.integers(0, len(GOOD))) for _ in range(2)]
        yield bad, tail


def _fuzz(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    dec = P.FrameDecoder()  # one decoder across all streams: state must never be poisoned
    for bad, tail in _mutated_streams(rng, n):
        stream = bad + b"\x00" + GOOD_FRAMES[tail[0]] + GOOD_FRAMES[tail[1]]
        out = []
        i = 0
        while i < len(stream):  # in random chunks
            j = i + int(rng.integers(1, 64))
            out += dec.feed(stream[i:j])
            i = j
        assert out[-2:] == [GOOD[tail[0]], GOOD[tail[1]]]
        # nothing but good messages may come out (an intact part of the prefix is allowed)
        for m in out[:-2]:
            assert m in GOOD
    assert dec.stats.frames >= 2 * n


@pytest.mark.slow
@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1))
def test_fuzz_decoder_100k_streams(seed: int) -> None:
    """100 examples x 1000 streams = 100,000 mutated streams; no exception, always resumes."""
    _fuzz(seed, 1000)


@settings(max_examples=5, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_fuzz_decoder_quick(seed: int) -> None:
    _fuzz(seed, 400)


def test_decoder_counts_each_defect() -> None:
    good = GOOD_FRAMES[3]
    dec = P.FrameDecoder()
    flipped = bytearray(good)
    flipped[3] ^= 0x10
    assert dec.feed(bytes(flipped)) == []
    assert dec.stats.crc_errors + dec.stats.cobs_errors + dec.stats.malformed == 1
    assert dec.feed(b"\x01\x00") == [] and dec.stats.short == 1
    assert dec.feed(b"\x05\x01\x00") == [] and dec.stats.cobs_errors >= 1  # code runs past end
    assert dec.feed(b"\x7f" * 1000) == [] and dec.stats.oversize == 1
    assert dec.feed(b"\x7f" * 10 + b"\x00" + good) == [GOOD[3]]
    body = b"\x55\x01\x02"  # unknown type with a valid CRC
    raw = body + P.crc16(body).to_bytes(2, "little")
    assert dec.feed(P._cobs_encode(raw) + b"\x00") == [] and dec.stats.unknown_type == 1
    body = b"\x02\x01"  # a torque command of the wrong length with a valid CRC
    raw = body + P.crc16(body).to_bytes(2, "little")
    assert dec.feed(P._cobs_encode(raw) + b"\x00") == [] and dec.stats.malformed == 1
    assert dec.bad_streak == 0 or dec.stats.bad >= dec.bad_streak


def test_every_single_bit_flip_is_detected() -> None:
    """Exhaustive over every bit of every representative frame (delimiter included)."""
    after = GOOD_FRAMES[0] + GOOD_FRAMES[3]
    checked = 0
    for frame in GOOD_FRAMES:
        for bit in range(len(frame) * 8):
            b = bytearray(frame)
            b[bit >> 3] ^= 1 << (bit & 7)
            dec = P.FrameDecoder()
            out = dec.feed(bytes(b) + after)
            # the damaged frame never decodes (to anything), and the stream resumes: a flip of
            # the delimiter merges it with the next frame, which is then lost too
            delimiter = bit >= (len(frame) - 1) * 8
            expect = [GOOD[3]] if delimiter else [GOOD[0], GOOD[3]]
            assert out == expect, (frame.hex(), bit, out)
            assert dec.stats.bad >= 1
            checked += 1
    assert checked == sum(8 * len(f) for f in GOOD_FRAMES)
