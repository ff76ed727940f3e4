"""Crash-safe streaming writer of one session into MCAP (https://mcap.dev/spec).

Channels (all derived from :mod:`rehabdata.schema`):

``/rehab/frames``
    one JSON message per control tick, ``jsonschema`` schema from :func:`schema.json_schema`,
    so Foxglove/Lichtblick plot every field by path (``/rehab/frames.hand_pos[0]``).
``/rehab/frame_blocks``
    the same frames as packed little-endian :data:`schema.FRAME_DTYPE` records, one message per
    flushed block (at most about one second). This is the fast, bit-exact copy that the loaders,
    replay and export read (a 1-hour session decodes in about a second; JSON would take ~10 s).
``/rehab/events``
    sparse JSON events with the :data:`schema.EVENT_FIELDS`.
``/rehab/session``
    JSON session information, once at the start and once at the end.

Config and calibration are attachments (``config.json``, ``calibration.json``); the session
information is also a metadata record ``rehabdata.session`` with the schema version.

Crash safety: the mcap writer only writes a chunk when it is closed; :meth:`maybe_flush` closes
the chunk whenever one second of data time or of wall time has passed, writes it and (by
default) fsyncs, so a crash loses at most about one second. A truncated file is read back with
:func:`rehabdata.recorders.mcap_reader.read_mcap` and rewritten by ``rehab recover``.
"""

from __future__ import annotations

import fcntl
import json
import os
import stat
import time
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from rehabdata import __version__, schema

FRAMES_TOPIC = "/rehab/frames"
BLOCKS_TOPIC = "/rehab/frame_blocks"
EVENTS_TOPIC = "/rehab/events"
SESSION_TOPIC = "/rehab/session"
BLOCK_SCHEMA_NAME = "rehabdata.FrameBlock"
BLOCK_SCHEMA_ENCODING = "rehabdata.numpy"  # schema data: JSON {"descr", "schema_version"}
BLOCK_MESSAGE_ENCODING = "rehabdata.frames"  # message data: FRAME_DTYPE records, little-endian
PROFILE = "rehabdata"
SESSION_METADATA = "rehabdata.session"
MAX_BLOCK_FRAMES = 4096


def event_json_schema() -> dict[str, Any]:
    """JSON Schema of an event message (fields of :data:`schema.EVENT_FIELDS`)."""
    types = {"t_ns": "integer", "tick": "integer", "trial_index": "integer", "data": "object"}
    props = {
        k: {"type": types.get(k, "string"), "description": d}
        for k, d in schema.EVENT_FIELDS.items()
    }
    return {"title": schema.EVENT_SCHEMA_NAME, "type": "object", "properties": props}


def block_schema_data() -> bytes:
    """Schema data of the packed block channel: the NumPy dtype description and version."""
    descr = schema.FRAME_DTYPE.newbyteorder("<").descr
    return json.dumps({"descr": descr, "schema_version": schema.SCHEMA_VERSION}).encode()


_LE_DTYPE = schema.FRAME_DTYPE.newbyteorder("<")
_SCALARS = [f.name for f in schema.FRAME_FIELDS]


def _json_template() -> tuple[str, list[tuple[str, int | None]], list[str]]:
    """A %-format template of one frame's JSON object, the element columns that fill it, and
    the float fields (checked for non-finite values)."""
    parts, cols, floats = [], [], []
    for f in schema.FRAME_FIELDS:
        conv = "%d" if f.dtype.startswith(("int", "uint")) else "%r"
        if not f.dtype.startswith(("int", "uint")):
            floats.append(f.name)
        if f.shape == (1,):
            parts.append(f'"{f.name}":{conv}')
            cols.append((f.name, None))
        else:
            parts.append(f'"{f.name}":[' + ",".join([conv] * f.size) + "]")
            cols += [(f.name, i) for i in range(f.size)]
    return "{" + ",".join(parts) + "}", cols, floats


_TEMPLATE, _COLUMNS, _FLOATS = _json_template()


def _frames_to_json_slow(frames: np.ndarray) -> list[bytes]:
    cols = [frames[n].tolist() for n in _SCALARS]
    out = []
    dumps = json.JSONEncoder(separators=(",", ":")).encode
    for row in zip(*cols, strict=True):
        s = dumps(dict(zip(_SCALARS, row, strict=True)))
        if "N" in s or "I" in s:  # NaN / Infinity are not JSON
            s = s.replace("-Infinity", "null").replace("Infinity", "null").replace("NaN", "null")
        out.append(s.encode())
    return out


def frames_to_json(frames: np.ndarray) -> list[bytes]:
    """One compact JSON object per frame (non-finite numbers become ``null`` for viewers).

    Byte-identical to ``json.dumps`` of the frame as a dict, but filled into a precompiled
    %-template column by column (about 5x faster): the recorder encodes every tick."""
    if len(frames) == 0:
        return []
    finite = np.ones(len(frames), dtype=bool)
    for name in _FLOATS:
        a = frames[name]
        finite &= np.isfinite(a) if a.ndim == 1 else np.isfinite(a).all(axis=1)
    cols = [frames[n].tolist() if i is None else frames[n][:, i].tolist() for n, i in _COLUMNS]
    tmpl = _TEMPLATE
    out = [(tmpl % row).encode() for row in zip(*cols, strict=True)]
    if not finite.all():
        bad = np.flatnonzero(~finite)
        for k, msg in zip(bad, _frames_to_json_slow(frames[bad]), strict=True):
            out[k] = msg
    return out


def _jsonable(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def session_metadata_record(info: dict[str, Any]) -> dict[str, str]:
    """The ``rehabdata.session`` metadata record of ``info``: strings as they are, other
    values as JSON (MCAP metadata holds strings only)."""
    return {
        k: v if isinstance(v, str) else json.dumps(v, default=_jsonable) for k, v in info.items()
    }


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, default=_jsonable, separators=(",", ":")).encode()


def being_recorded(path: str | Path) -> bool:
    """Whether a recorder has the MCAP at ``path`` open for writing now (its lock is held)."""
    try:  # (a named pipe or a device is no recording; never opened, never waited on)
        if not stat.S_ISREG(os.stat(path).st_mode):
            return False
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # (and with it the shared lock, if taken)
    return False


class McapSessionWriter:
    """Stream frames, events and session information of one session into an MCAP file.

    The file must not exist (never overwrite). Feed frames in batches with
    :meth:`write_frames`; call :meth:`maybe_flush` regularly (it is also called by
    :meth:`write_frames`) and :meth:`close` at the end.
    """

    def __init__(
        self,
        path: str | Path,
        session_info: dict[str, Any],
        *,
        config: dict[str, Any] | None = None,
        calibration: dict[str, Any] | None = None,
        json_frames: bool = True,
        flush_period_s: float = 1.0,
        fsync: bool = True,
        chunk_size: int = 16 << 20,
    ) -> None:
        self.path = Path(path)
        self._fh = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        # held while the file is open (and by the kernel no longer once the process is gone):
        # what tells a live recording from one a crash left (being_recorded)
        fcntl.flock(self._fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._lock_fd: int | None = None
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library=f"rehabdata {__version__}")
        self.json_frames = json_frames
        self.flush_period_ns = int(flush_period_s * 1e9)
        self.fsync = fsync
        version = {"schema_version": str(schema.SCHEMA_VERSION)}
        if json_frames:
            sid = self._w.register_schema(
                schema.SCHEMA_NAME, "jsonschema", json.dumps(schema.json_schema()).encode()
            )
            self._ch_frames = self._w.register_channel(FRAMES_TOPIC, "json", sid, version)
        bid = self._w.register_schema(BLOCK_SCHEMA_NAME, BLOCK_SCHEMA_ENCODING, block_schema_data())
        self._ch_blocks = self._w.register_channel(
            BLOCKS_TOPIC, BLOCK_MESSAGE_ENCODING, bid, version
        )
        eid = self._w.register_schema(
            schema.EVENT_SCHEMA_NAME, "jsonschema", json.dumps(event_json_schema()).encode()
        )
        self._ch_events = self._w.register_channel(EVENTS_TOPIC, "json", eid, version)
        sess_schema = {"title": "rehabdata.Session", "type": "object"}
        ssid = self._w.register_schema(
            "rehabdata.Session", "jsonschema", json.dumps(sess_schema).encode()
        )
        self._ch_session = self._w.register_channel(SESSION_TOPIC, "json", ssid, version)
        now = time.time_ns()
        info = {**session_info, "schema_version": schema.SCHEMA_VERSION}
        self._w.add_metadata(SESSION_METADATA, session_metadata_record(info))
        if config is not None:
            self._w.add_attachment(now, now, "config.json", "application/json", _dumps(config))
        if calibration is not None:
            self._w.add_attachment(
                now, now, "calibration.json", "application/json", _dumps(calibration)
            )
        self._info = info
        self._started = False
        if "t0_ns" in session_info:
            self._start_message(int(session_info["t0_ns"]))
        # header, metadata and attachments reach the disk before the first frame
        self._w.flush()
        if fsync:
            os.fsync(self._fh.fileno())
        self._pending: list[np.ndarray] = []
        self._pending_n = 0
        self._seq = 0
        self._block_seq = 0
        self._event_seq = 0
        self.frames_written = 0
        self.events_written = 0
        self.flushes = 0
        self._last_flush_wall = time.monotonic_ns()
        self._last_flush_data: int | None = None
        self._last_t = int(session_info.get("t0_ns", 0))
        self.closed = False

    def _start_message(self, t: int) -> None:
        msg = _dumps({"phase": "start", **self._info})
        self._w.add_message(self._ch_session, t, msg, t, 0)
        self._started = True

    # -- frames and events -------------------------------------------------------------------
    def write_frames(self, frames: np.ndarray) -> None:
        """Append a batch of :data:`schema.FRAME_DTYPE` frames (copied).

        A batch is split where one second of data time has passed since the last flush, so
        no chunk holds more than one second of frames whatever the batch size.
        """
        if len(frames) == 0:
            self.maybe_flush()
            return
        if frames.dtype != schema.FRAME_DTYPE:
            raise TypeError(f"frames must have schema.FRAME_DTYPE, not {frames.dtype}")
        if not self._started:
            self._start_message(int(frames["t_ns"][0]))
        while len(frames):
            if self._last_flush_data is None:
                self._last_flush_data = int(frames["t_ns"][0])
            deadline = self._last_flush_data + self.flush_period_ns
            k = int(np.searchsorted(frames["t_ns"], deadline, side="left"))
            if k == 0:
                self.flush()
                continue
            self._append(frames[:k])
            frames = frames[k:]
            if len(frames):
                self.flush()
        self.maybe_flush()

    def _append(self, frames: np.ndarray) -> None:
        t = frames["t_ns"]
        if self.json_frames:
            for i, msg in enumerate(frames_to_json(frames)):
                ti = int(t[i])
                self._w.add_message(self._ch_frames, ti, msg, ti, self._seq)
                self._seq += 1
        self._pending.append(np.array(frames, dtype=_LE_DTYPE, copy=True))
        self._pending_n += len(frames)
        self.frames_written += len(frames)
        self._last_t = int(t[-1])
        if self._pending_n >= MAX_BLOCK_FRAMES:
            self._write_block()

    def write_event(self, event: dict[str, Any]) -> None:
        """Append one event (keys of :data:`schema.EVENT_FIELDS`; ``kind`` may be an enum)."""
        ev = dict(event)
        kind = ev.get("kind")
        if isinstance(kind, schema.EventKind):
            ev["kind"] = kind.name
        ev.setdefault("trial_index", -1)
        ev.setdefault("message", "")
        ev.setdefault("data", {})
        t = int(ev.get("t_ns", self._last_t))
        ev["t_ns"] = t
        ev.setdefault("tick", -1)
        self._w.add_message(self._ch_events, t, _dumps(ev), t, self._event_seq)
        self._event_seq += 1
        self.events_written += 1

    def _write_block(self) -> None:
        if not self._pending:
            return
        block = np.concatenate(self._pending) if len(self._pending) > 1 else self._pending[0]
        t = int(block["t_ns"][0])
        self._w.add_message(self._ch_blocks, t, block.tobytes(), t, self._block_seq)
        self._block_seq += 1
        self._pending = []
        self._pending_n = 0

    # -- durability --------------------------------------------------------------------------
    def maybe_flush(self) -> bool:
        """Close the chunk if 1 s of data time or wall time passed since the last flush."""
        wall = time.monotonic_ns()
        due = wall - self._last_flush_wall >= self.flush_period_ns
        if self._last_flush_data is not None:
            due = due or self._last_t - self._last_flush_data >= self.flush_period_ns - 1
        if due:
            self.flush()
        return due

    def flush(self) -> None:
        """Write the pending block, close the chunk, push it to the OS (and fsync)."""
        self._write_block()
        self._w.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self.flushes += 1
        self._last_flush_wall = time.monotonic_ns()
        self._last_flush_data = None

    def close(
        self, final_info: dict[str, Any] | None = None, *, keep_lock: bool = False
    ) -> dict[str, int]:
        """Write the end-of-session message, the summary and the footer; close the file.

        ``keep_lock``: the file's lock (:func:`being_recorded`) is held on until :meth:`unlock`
        (the session writer completes the manifest first: until then it is being recorded)."""
        if self.closed:
            return self.stats()
        if keep_lock and self._lock_fd is None:
            self._lock_fd = os.dup(self._fh.fileno())  # (the same open file: the same lock)
        self._write_block()
        t = self._last_t
        if not self._started:
            self._start_message(t)
        end = {"phase": "end", **(final_info or {})}
        self._w.add_message(self._ch_session, t, _dumps(end), t, 1)
        self._w.finish()
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self._fh.close()
        self.closed = True
        return self.stats()

    def unlock(self) -> None:
        """Let go of the lock :meth:`close` kept (``keep_lock``)."""
        fd, self._lock_fd = self._lock_fd, None
        if fd is not None:
            os.close(fd)

    def abort(self) -> None:
        """Close the file without a summary (as a crash would, but flushing what is pending)."""
        if not self.closed:
            self.flush()
            self._fh.close()
            self.closed = True

    def stats(self) -> dict[str, int]:
        return {
            "frames": self.frames_written,
            "events": self.events_written,
            "flushes": self.flushes,
        }
