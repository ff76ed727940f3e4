"""Shared memory between the control process and the rest: frames, events, commands, status.

One :class:`multiprocessing.shared_memory.SharedMemory` segment holds four parts, so one name is
all another process needs (:meth:`LoopShm.attach`):

* a **frame ring** of :data:`rehabdata.schema.FRAME_DTYPE` records. Single producer (the control
  loop), single consumer (the recorder). The producer fills a preallocated record
  (:attr:`FrameRing.record` and its field views) and :meth:`FrameRing.push` copies its bytes into
  the next slot, or packs a flat list of values straight into the slot
  (:meth:`FrameRing.push_values`, the loop's way), then publishes the write index. It never
  blocks: when the ring is full the frame is dropped, :attr:`FrameRing.overflows` counts it and
  the status block says so; the consumer sees the gap in ``tick``.
* an **event ring** of fixed-size byte slots carrying JSON objects with the keys of
  :data:`rehabdata.schema.EVENT_FIELDS` (loop -> recorder), and a **command ring** of the same kind
  (session app -> loop: parameter mailbox, one writer).
* a **control block**: stop / e-stop / pause flags any process may set (one byte each, so no
  read-modify-write); the loop polls them every tick by reading one 32-bit word.
* a **status block** the loop writes (phase, connected, zeroed, faults, link statistics, timing
  counters, what real-time features it obtained, the last error) and anyone may read.

Ordering: the producer writes the payload first and the index second. On x86-64 (total store
order) a consumer that sees the new index also sees the payload; the indices are aligned 64-bit
words, so they are never torn. Weakly ordered CPUs (ARM) are not covered by this argument.

Only the creator registers the segment with the multiprocessing resource tracker and unlinks it;
attaching processes do not (Python 3.11 would otherwise unlink it when any of them exits).
"""

from __future__ import annotations

import functools
import json
import os
import struct
from collections.abc import Callable
from enum import IntEnum, IntFlag
from multiprocessing import resource_tracker, shared_memory
from typing import Any

import numpy as np

from rehabdata.schema import FRAME_DTYPE, SCHEMA_VERSION

MAGIC = 0x52454842  # "REHB"
LAYOUT_VERSION = 2  # (2: the status block's `reason`)
_ALIGN = 64

# header words (uint64)
_H_MAGIC, _H_LAYOUT, _H_SCHEMA, _H_ITEMSIZE = 0, 1, 2, 3
_H_NFRAMES, _H_NEVENTS, _H_EVBYTES, _H_NCMDS, _H_CMDBYTES = 4, 5, 6, 7, 8
_HEADER_WORDS = 16
# ring index block: one cache line per index (write, read, overflows)
_IDX_STRIDE = _ALIGN // 8


class LoopPhase(IntEnum):
    """Where the control process is (status block ``phase``)."""

    CREATED = 0
    STARTING = 1
    HANDSHAKE = 2
    ZEROING = 3
    RAMP = 4
    RUNNING = 5
    PAUSED = 6
    STOPPING = 7
    STOPPED = 8
    FAILED = 9


class RtGranted(IntFlag):
    """Real-time features the control process obtained (status block ``rt``)."""

    NONE = 0
    SCHED_FIFO = 1
    AFFINITY = 2
    MLOCKALL = 4
    GC_FROZEN = 8
    KEEP_AWAKE = 16


STATUS_DTYPE = np.dtype(
    [
        ("phase", np.int32),
        ("pid", np.int32),
        ("connected", np.uint8),
        ("zeroed", np.uint8),
        ("rt", np.uint8),
        ("estopped", np.uint8),
        ("rate_hz", np.float64),
        ("tick", np.int64),
        ("t_ns", np.int64),
        ("fault_flags", np.uint32),
        ("safety_flags", np.uint32),
        ("overruns", np.int64),
        ("missed_samples", np.int64),
        ("ring_overflows", np.int64),
        ("event_overflows", np.int64),
        ("crc_errors", np.int64),
        ("drops", np.int64),
        ("sequence_gaps", np.int64),
        ("reconnects", np.int64),
        ("rtt_us", np.float64),
        ("screen_on", np.uint8),
        ("screen", np.float64, (2,)),
        ("error", "S240"),
        ("reason", "S48"),
    ]
)

#: how :func:`rehabdata.loop.stop_on_signals` words the ``reason`` of a loop a signal stopped
#: (SIGTERM, SIGINT, or its parent's end: the session was cut short, not ended as planned)
SIGNAL_REASON = "signal {}"


def stopped_by_signal(reason: str) -> bool:
    """Whether a loop's status ``reason`` says a signal stopped it."""
    return reason.startswith(SIGNAL_REASON.format(""))


#: control flag bytes
STOP, ESTOP, PAUSE = 0, 1, 2


def _up(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


def _attach_untracked(name: str) -> shared_memory.SharedMemory:
    """Attach to an existing segment without registering it with the resource tracker."""
    register = resource_tracker.register
    resource_tracker.register = lambda *a, **k: None  # type: ignore[assignment]
    try:
        return shared_memory.SharedMemory(name=name)
    finally:
        resource_tracker.register = register  # type: ignore[assignment]


class _Indices:
    """Write index, read index and overflow counter of one ring, each on its own cache line.
    ``a`` is a memoryview of unsigned 64-bit words: its items are Python ints, without the
    NumPy scalars (and NumPy's code paths) an array's would cost the tick."""

    __slots__ = ("a",)

    def __init__(self, buf: memoryview, offset: int) -> None:
        self.a = memoryview(buf)[offset : offset + 3 * _ALIGN].cast("Q")

    @staticmethod
    def nbytes() -> int:
        return 3 * _ALIGN

    def release(self) -> None:
        """Let go of the segment (its mmap will not close while a view of it lives)."""
        self.a.release()


_STRUCT_CODES = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "i8": "q",
                 "u8": "Q", "f4": "f", "f8": "d"}  # fmt: skip


def frame_struct(dtype: np.dtype = FRAME_DTYPE) -> tuple[struct.Struct, dict[str, int]]:
    """A :class:`struct.Struct` that packs one record of ``dtype`` from a flat sequence of its
    elements (fields in offset order, sub-arrays flattened), and each field's first index in
    that sequence: one ``pack_into`` instead of one NumPy item assignment per element."""
    fmt, index, n, pos = ["<"], {}, 0, 0
    for name in sorted(dtype.names, key=lambda k: dtype.fields[k][1]):
        ft, off = dtype.fields[name][:2]
        if off > pos:
            fmt.append(f"{off - pos}x")
        base, shape = ft.subdtype if ft.subdtype else (ft, ())
        count = int(np.prod(shape)) if shape else 1
        key = f"{base.kind}{base.itemsize}"
        if key not in _STRUCT_CODES or base.byteorder == ">":
            raise TypeError(f"field {name}: {ft} has no struct code")
        fmt.append(f"{count}{_STRUCT_CODES[key]}")
        index[name] = n
        n += count
        pos = off + ft.itemsize
    if dtype.itemsize > pos:
        fmt.append(f"{dtype.itemsize - pos}x")
    st = struct.Struct("".join(fmt))
    assert st.size == dtype.itemsize, (st.size, dtype.itemsize)
    return st, index


class FrameRing:
    """Single-producer single-consumer ring of frames (see the module docstring).

    Producer: set fields of :attr:`record` (or use :meth:`view` for a preallocated field view),
    then :meth:`push`. Consumer: :meth:`read`.
    """

    def __init__(self, buf: memoryview, offset: int, n: int) -> None:
        self.n = int(n)
        self.itemsize = FRAME_DTYPE.itemsize
        self._idx = _Indices(buf, offset)
        self._data_off = offset + _Indices.nbytes()
        self._buf = buf
        self.frames = np.ndarray((self.n,), FRAME_DTYPE, buf, self._data_off)
        self._bytes = np.ndarray((self.n * self.itemsize,), np.uint8, buf, self._data_off)
        # the producer's preallocated record and its byte image
        self.record = np.zeros(1, FRAME_DTYPE)
        self._rec_bytes = self.record.view(np.uint8)
        self._views: dict[str, np.ndarray] = {}
        self._w = int(self._idx.a[0])  # producer-local copy of the write index

    @staticmethod
    def nbytes(n: int) -> int:
        return _Indices.nbytes() + _up(n * FRAME_DTYPE.itemsize)

    # --- producer ---------------------------------------------------------------------------
    def view(self, name: str) -> np.ndarray:
        """A preallocated writable view of one field of :attr:`record` (shape () or (k,))."""
        v = self._views.get(name)
        if v is None:
            v = self.record[name][0] if self.record[name].ndim > 1 else self.record[name]
            self._views[name] = v
        return v

    def push(self) -> bool:
        """Copy :attr:`record` into the next slot and publish it; False (and counted) if full."""
        w = self._w
        a = self._idx.a
        if w - int(a[_IDX_STRIDE]) >= self.n:
            a[2 * _IDX_STRIDE] += 1
            return False
        start = (w % self.n) * self.itemsize
        self._bytes[start : start + self.itemsize] = self._rec_bytes
        self._w = w + 1
        a[0] = self._w
        return True

    def push_values(self, values: list, packer: struct.Struct) -> bool:
        """:meth:`push` of a record given as the flat element list of :func:`frame_struct`,
        packed straight into the next slot. ``OverflowError`` (a finite float beyond float32)
        and ``struct.error`` (a wrong type) leave the ring unchanged."""
        w = self._w
        a = self._idx.a
        if w - int(a[_IDX_STRIDE]) >= self.n:
            a[2 * _IDX_STRIDE] += 1
            return False
        packer.pack_into(self._buf, self._data_off + (w % self.n) * self.itemsize, *values)
        self._w = w + 1
        a[0] = self._w
        return True

    @property
    def overflows(self) -> int:
        return int(self._idx.a[2 * _IDX_STRIDE])

    @property
    def written(self) -> int:
        return int(self._idx.a[0])

    # --- consumer ---------------------------------------------------------------------------
    def available(self) -> int:
        a = self._idx.a
        return int(a[0]) - int(a[_IDX_STRIDE])

    def read(self, max_n: int | None = None) -> np.ndarray:
        """Copy out the frames not yet read (oldest first) and release their slots."""
        a = self._idx.a
        r, w = int(a[_IDX_STRIDE]), int(a[0])
        k = w - r if max_n is None else min(w - r, max_n)
        if k <= 0:
            return np.zeros(0, FRAME_DTYPE)
        i = r % self.n
        if i + k <= self.n:
            out = self.frames[i : i + k].copy()
        else:
            out = np.concatenate([self.frames[i:], self.frames[: k - (self.n - i)]])
        a[_IDX_STRIDE] = r + k
        return out


class MessageRing:
    """Single-producer single-consumer ring of byte messages in fixed-size slots."""

    def __init__(self, buf: memoryview, offset: int, n: int, slot_bytes: int) -> None:
        self.n, self.slot = int(n), int(slot_bytes)
        self._idx = _Indices(buf, offset)
        off = offset + _Indices.nbytes()
        self._len = np.ndarray((self.n,), np.uint32, buf, off)
        self._data = np.ndarray((self.n, self.slot), np.uint8, buf, off + _up(4 * self.n))

    @staticmethod
    def nbytes(n: int, slot_bytes: int) -> int:
        return _Indices.nbytes() + _up(4 * n) + _up(n * slot_bytes)

    def push(self, payload: bytes) -> bool:
        """Append one message; False if it is too long or the ring is full (counted)."""
        a = self._idx.a
        w = int(a[0])
        if len(payload) > self.slot or w - int(a[_IDX_STRIDE]) >= self.n:
            a[2 * _IDX_STRIDE] += 1
            return False
        i = w % self.n
        self._data[i, : len(payload)] = np.frombuffer(payload, np.uint8)
        self._len[i] = len(payload)
        a[0] = w + 1
        return True

    def push_json(self, obj: dict[str, Any]) -> bool:
        return self.push(json.dumps(obj, separators=(",", ":"), default=_json_default).encode())

    def pending(self) -> bool:
        """True if a message is waiting (cheap: two integer reads)."""
        a = self._idx.a
        return a[0] != a[_IDX_STRIDE]

    def pop(self) -> bytes | None:
        a = self._idx.a
        r = int(a[_IDX_STRIDE])
        if int(a[0]) == r:
            return None
        i = r % self.n
        out = self._data[i, : int(self._len[i])].tobytes()
        a[_IDX_STRIDE] = r + 1
        return out

    def pop_all(self) -> list[bytes]:
        out = []
        while (m := self.pop()) is not None:
            out.append(m)
        return out

    def pop_json(self) -> list[dict[str, Any]]:
        return [json.loads(m) for m in self.pop_all()]

    @property
    def overflows(self) -> int:
        return int(self._idx.a[2 * _IDX_STRIDE])


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


class LoopShm:
    """The shared segment of one control session. Create it in the parent (the session app),
    pass :attr:`name` to the control process and the recorder, which :meth:`attach`."""

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        self.shm, self.owner = shm, owner
        buf = shm.buf
        self._header = np.ndarray((_HEADER_WORDS,), np.uint64, buf, 0)
        h = self._header
        if int(h[_H_MAGIC]) != MAGIC or int(h[_H_LAYOUT]) != LAYOUT_VERSION:
            raise ValueError(f"shared memory {shm.name!r} is not a rehabdata loop segment")
        if int(h[_H_ITEMSIZE]) != FRAME_DTYPE.itemsize or int(h[_H_SCHEMA]) != SCHEMA_VERSION:
            raise ValueError(f"shared memory {shm.name!r} was made for another frame schema")
        n_frames, n_ev, ev_b = int(h[_H_NFRAMES]), int(h[_H_NEVENTS]), int(h[_H_EVBYTES])
        n_cmd, cmd_b = int(h[_H_NCMDS]), int(h[_H_CMDBYTES])
        off = _up(_HEADER_WORDS * 8)
        self.control = np.ndarray((4,), np.uint8, buf, off)
        self._control_word = buf[off : off + 4].cast("I")  # (a Python int per read)
        off += _ALIGN
        self._status = np.ndarray((1,), STATUS_DTYPE, buf, off)
        self._status_offset = off
        off += _up(STATUS_DTYPE.itemsize)
        self.frames = FrameRing(buf, off, n_frames)
        off += FrameRing.nbytes(n_frames)
        self.events = MessageRing(buf, off, n_ev, ev_b)
        off += MessageRing.nbytes(n_ev, ev_b)
        self.commands = MessageRing(buf, off, n_cmd, cmd_b)

    def status_writer(self, *names: str) -> Callable[..., None]:
        """A function that writes the status fields ``names`` (adjacent, in this order) in one
        ``struct.pack_into``: ``write(v1, v2, ...)``. The tick's four fields as NumPy item
        assignments cost 3.6 us in a tight loop; this call 0.3 us."""
        fields = STATUS_DTYPE.fields
        fmt, pos = ["<"], None
        for name in names:
            ft, off = fields[name][:2]
            if pos is not None and off != pos:
                raise ValueError(f"status field {name!r} does not follow the one before it")
            key = f"{ft.kind}{ft.itemsize}"
            if ft.subdtype or key not in _STRUCT_CODES:
                raise TypeError(f"status field {name}: {ft} has no struct code")
            fmt.append(_STRUCT_CODES[key])
            pos = off + ft.itemsize
        base = self._status_offset + fields[names[0]][1]
        return functools.partial(struct.Struct("".join(fmt)).pack_into, self.shm.buf, base)

    @staticmethod
    def _size(n_frames: int, n_ev: int, ev_b: int, n_cmd: int, cmd_b: int) -> int:
        return (
            _up(_HEADER_WORDS * 8)
            + _ALIGN
            + _up(STATUS_DTYPE.itemsize)
            + FrameRing.nbytes(n_frames)
            + MessageRing.nbytes(n_ev, ev_b)
            + MessageRing.nbytes(n_cmd, cmd_b)
        )

    @classmethod
    def create(
        cls,
        n_frames: int = 8192,
        *,
        n_events: int = 256,
        event_bytes: int = 2048,
        n_commands: int = 64,
        command_bytes: int = 4096,
        name: str | None = None,
    ) -> LoopShm:
        size = cls._size(n_frames, n_events, event_bytes, n_commands, command_bytes)
        shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        shm.buf[:size] = bytes(size)
        h = np.ndarray((_HEADER_WORDS,), np.uint64, shm.buf, 0)
        h[_H_LAYOUT], h[_H_SCHEMA], h[_H_ITEMSIZE] = LAYOUT_VERSION, SCHEMA_VERSION, 0
        h[_H_ITEMSIZE] = FRAME_DTYPE.itemsize
        h[_H_NFRAMES], h[_H_NEVENTS], h[_H_EVBYTES] = n_frames, n_events, event_bytes
        h[_H_NCMDS], h[_H_CMDBYTES] = n_commands, command_bytes
        h[_H_MAGIC] = MAGIC
        del h
        return cls(shm, owner=True)

    @classmethod
    def attach(cls, name: str) -> LoopShm:
        try:
            shm = _attach_untracked(name)
        except FileNotFoundError:
            raise FileNotFoundError(f"no control-loop shared memory named {name!r}") from None
        return cls(shm, owner=False)

    @property
    def name(self) -> str:
        return self.shm.name

    # --- control flags (any process) -----------------------------------------------------------
    def request_stop(self) -> None:
        self.control[STOP] = 1

    def estop(self) -> None:
        """Emergency stop: the loop zeroes torque at once and ends."""
        self.control[ESTOP] = 1

    def set_pause(self, paused: bool) -> None:
        self.control[PAUSE] = 1 if paused else 0

    def control_word(self) -> int:
        """Non-zero when any flag is set (the loop's one-read poll)."""
        return int(self._control_word[0])

    @property
    def stop_requested(self) -> bool:
        return bool(self.control[STOP])

    @property
    def estop_requested(self) -> bool:
        return bool(self.control[ESTOP])

    @property
    def paused(self) -> bool:
        return bool(self.control[PAUSE])

    def send_command(self, obj: dict[str, Any]) -> bool:
        """Queue a parameter/command message for the loop (one writer process)."""
        return self.commands.push_json(obj)

    # --- status -------------------------------------------------------------------------------
    @property
    def status(self) -> np.ndarray:
        """The status record (writable by the loop; a live view)."""
        return self._status[0]

    def status_dict(self) -> dict[str, Any]:
        s = self._status[0].copy()
        out: dict[str, Any] = {}
        for name in STATUS_DTYPE.names:
            v = s[name]
            if isinstance(v, bytes):
                out[name] = v.rstrip(b"\0").decode("utf-8", "replace")
            elif isinstance(v, np.ndarray):
                out[name] = v.tolist()
            else:
                out[name] = v.item()
        out["phase"] = LoopPhase(out["phase"]).name.lower()
        out["rt"] = [f.name.lower() for f in RtGranted if f and out["rt"] & f]
        out["ring_overflows"] = self.frames.overflows
        out["event_overflows"] = self.events.overflows
        return out

    def set_error(self, message: str) -> None:
        self._status[0]["error"] = message.encode("utf-8", "replace")[:240]

    def set_reason(self, reason: str) -> None:
        """Why the loop ended (``LoopResult.reason``), written before its last phase."""
        self._status[0]["reason"] = reason.encode("utf-8", "replace")[:48]

    # --- life -----------------------------------------------------------------------------------
    def close(self) -> None:
        # drop our views first, or the mmap refuses to close; the memoryviews are released, as
        # someone may still hold the ring or the word
        for ring in (self.__dict__.get(k) for k in ("frames", "events", "commands")):
            if ring is not None:
                ring._idx.release()
        word = self.__dict__.get("_control_word")
        if word is not None:
            word.release()
        for attr in ("_header", "control", "_control_word", "_status", "frames", "events"):
            self.__dict__.pop(attr, None)
        self.__dict__.pop("commands", None)
        try:
            self.shm.close()
        except BufferError:
            pass

    def unlink(self) -> None:
        if self.owner:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> LoopShm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
        self.unlink()

    def __reduce__(self):  # pickles as its name: the receiver attaches
        return (LoopShm.attach, (self.name,))


def default_name() -> str:
    return f"rehab-{os.getpid()}-{os.urandom(3).hex()}"
