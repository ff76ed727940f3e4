"""Read a session MCAP back, complete or truncated by a crash.

:func:`read_mcap` streams the file record by record (it never needs the summary, so a file
cut off by ``kill -9`` reads up to its last complete chunk) and returns the frames as a
:data:`schema.FRAME_DTYPE` array from the packed block channel, the events, the session
information and the attachments. Chunks are decompressed once and scanned with ``struct``;
only block, event and session messages are decoded, so a one-hour 250 Hz session (900k frames)
reads in about a second. ``source="json"`` decodes the per-frame JSON channel instead (slow;
used by tests to prove both copies agree).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader

from rehabdata import schema
from rehabdata.errors import UserError

from .mcap_writer import (
    BLOCKS_TOPIC,
    EVENTS_TOPIC,
    FRAMES_TOPIC,
    PROFILE,
    SESSION_METADATA,
    SESSION_TOPIC,
)

_LE_DTYPE = schema.FRAME_DTYPE.newbyteorder("<")
_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x03, 0x04, 0x05
_HDR = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")


class McapFileError(UserError):
    """The file is not a readable session MCAP."""


@dataclass
class McapSession:
    """What one session MCAP holds."""

    frames: np.ndarray
    events: list[dict[str, Any]]
    info: dict[str, Any]  # the start message of /rehab/session
    end: dict[str, Any] | None  # the end message, None if the session did not close
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    complete: bool = False  # the file has its footer (closed cleanly)
    chunks: int = 0
    raw: list[tuple[str, Any]] = field(default_factory=list)  # records, when keep_records

    @property
    def duration_s(self) -> float:
        if len(self.frames) < 2:
            return 0.0
        return float(self.frames["t_ns"][-1] - self.frames["t_ns"][0]) / 1e9


def _read_chunk_records(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(chunk.data, chunk.uncompressed_size)
    if chunk.compression == "":
        return bytes(chunk.data)
    raise McapFileError(f"unsupported MCAP chunk compression {chunk.compression!r}")


class _State:
    def __init__(self, source: str, keep: bool) -> None:
        self.source = source
        self.keep = keep
        self.topics: dict[int, str] = {}
        self.blocks: list[np.ndarray] = []
        self.json_rows: list[bytes] = []
        self.events: list[dict[str, Any]] = []
        self.session: list[dict[str, Any]] = []
        self.path = ""

    def channel(self, ch: Channel) -> None:
        self.topics[ch.id] = ch.topic
        if ch.topic in (BLOCKS_TOPIC, FRAMES_TOPIC):
            schema.check_schema_version(ch.metadata.get("schema_version"), self.path)

    def message(self, channel_id: int, data: bytes) -> None:
        topic = self.topics.get(channel_id)
        if topic == BLOCKS_TOPIC and self.source == "blocks":
            if len(data) % _LE_DTYPE.itemsize:
                raise McapFileError(f"{self.path}: a frame block has a size that is not whole")
            self.blocks.append(np.frombuffer(data, dtype=_LE_DTYPE))
        elif topic == FRAMES_TOPIC and self.source == "json":
            self.json_rows.append(data)
        elif topic == EVENTS_TOPIC:
            self.events.append(json.loads(data))
        elif topic == SESSION_TOPIC:
            self.session.append(json.loads(data))


def _scan_chunk(buf: bytes, st: _State, keep_out: list | None) -> None:
    """Walk the records of a decompressed chunk (MCAP spec: opcode u8, length u64, body)."""
    pos, n = 0, len(buf)
    mv = memoryview(buf)
    while pos + 9 <= n:
        op, length = _HDR.unpack_from(buf, pos)
        body = pos + 9
        end = body + length
        if op == _OP_MESSAGE:
            ch, seq, log_t, pub_t = _MSG.unpack_from(buf, body)
            topic = st.topics.get(ch)
            if topic != FRAMES_TOPIC or st.source == "json" or keep_out is not None:
                data = bytes(mv[body + 22 : end])
                st.message(ch, data)
                if keep_out is not None:
                    keep_out.append(
                        (
                            "message",
                            Message(
                                channel_id=ch,
                                sequence=seq,
                                log_time=log_t,
                                publish_time=pub_t,
                                data=data,
                            ),
                        )
                    )
        elif op == _OP_CHANNEL:
            rec = Channel.read(ReadDataStream(BytesIO(bytes(mv[body:end]))))
            st.channel(rec)
            if keep_out is not None:
                keep_out.append(("channel", rec))
        elif op == _OP_SCHEMA:
            rec = Schema.read(ReadDataStream(BytesIO(bytes(mv[body:end]))))
            if keep_out is not None:
                keep_out.append(("schema", rec))
        pos = end


def read_mcap(
    path: str | Path, *, source: str = "blocks", keep_records: bool = False
) -> McapSession:
    """Read a session MCAP (complete or truncated) into memory.

    Raises :class:`McapFileError` (one line) for a missing or foreign file and
    :class:`schema.SchemaVersionError` for an unknown frame schema version. A file cut off
    before its session metadata (a recording killed in its first instant: 0 bytes, part of
    the magic, or the magic and part of a rehabdata header) reads as an empty truncated
    session: no frames, ``info == {}``, ``complete`` False.
    ``keep_records`` also returns the schema, channel, message, metadata and attachment
    records in order (for :mod:`rehabdata.datasets.recover`).
    """
    path = Path(path)
    if source not in ("blocks", "json"):
        raise ValueError("source must be 'blocks' or 'json'")
    if not path.is_file():
        what = "not a regular file" if path.exists() else "no such MCAP file"
        raise McapFileError(f"{path}: {what}")  # (a pipe or a device: never read, no hang)
    st = _State(source, keep_records)
    st.path = str(path)
    raw: list[tuple[str, Any]] | None = [] if keep_records else None
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    complete = False
    chunks = 0
    profile: str | None = None  # the header record's, once read
    with open(path, "rb") as fh:
        head = fh.read(8)
        if head != _MAGIC:
            if _MAGIC.startswith(head):  # cut off inside the magic
                return _empty_session(raw)
            raise McapFileError(f"{path}: not an MCAP file (bad magic bytes)")
        cut_in_header = _ends_in_header(fh.read(9), path.stat().st_size)
        fh.seek(0)
        reader = StreamReader(fh, emit_chunks=True, record_size_limit=1 << 30)
        try:
            for rec in reader.records:
                if isinstance(rec, Chunk):
                    _scan_chunk(_read_chunk_records(rec), st, raw)
                    chunks += 1
                elif isinstance(rec, Channel):
                    st.channel(rec)
                    if raw is not None and rec.id not in {c.id for k, c in raw if k == "channel"}:
                        raw.append(("channel", rec))
                elif isinstance(rec, Schema):
                    if raw is not None and rec.id not in {s.id for k, s in raw if k == "schema"}:
                        raw.append(("schema", rec))
                elif isinstance(rec, Message):
                    st.message(rec.channel_id, rec.data)
                    if raw is not None:
                        raw.append(("message", rec))
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
                    if raw is not None:
                        raw.append(("metadata", rec))
                elif isinstance(rec, Attachment):
                    attachments[rec.name] = bytes(rec.data)
                    if raw is not None:
                        raw.append(("attachment", rec))
                elif isinstance(rec, Header):
                    profile = rec.profile
                elif isinstance(rec, Footer):
                    complete = True
        except schema.SchemaVersionError:
            raise
        except (McapError, EOFError, struct.error, ValueError, zstandard.ZstdError, OSError):
            complete = False  # truncated: keep what the completed chunks held
        except Exception:  # noqa: BLE001 - the mcap stream reader raises assorted errors at EOF
            complete = False
    meta = metadata.get(SESSION_METADATA)
    if meta is None and not st.session and not st.blocks:
        if not complete and (profile == PROFILE or (profile is None and cut_in_header)):
            return _empty_session(raw)  # cut off before its metadata reached the disk
        raise McapFileError(f"{path}: not a rehabdata session MCAP (no session metadata)")
    if meta is not None:
        schema.check_schema_version(meta.get("schema_version"), str(path))
    if source == "json":
        frames = _json_to_frames(st.json_rows)
    elif st.blocks:
        frames = np.concatenate(st.blocks).astype(schema.FRAME_DTYPE, copy=False)
    else:
        frames = schema.empty_frames(0)
    start = next((s for s in st.session if s.get("phase") == "start"), None)
    if start is None:
        start = {k: _maybe_json(v) for k, v in (meta or {}).items()}
    end = next((s for s in st.session if s.get("phase") == "end"), None)
    return McapSession(
        frames=frames,
        events=st.events,
        info=start,
        end=end,
        metadata=metadata,
        attachments=attachments,
        complete=complete,
        chunks=chunks,
        raw=raw or [],
    )


def _ends_in_header(rec: bytes, size: int) -> bool:
    """Whether a file of ``size`` bytes whose magic is followed by ``rec`` (up to 9 bytes) ends
    before the end of its first record, the header (MCAP spec: opcode 0x01, length u64)."""
    if not rec:
        return True
    if rec[0] != 0x01:
        return False
    return len(rec) < 9 or size < 8 + 9 + int.from_bytes(rec[1:9], "little")


def _empty_session(raw: list[tuple[str, Any]] | None) -> McapSession:
    """A recording cut off before anything but (part of) its header reached the disk."""
    return McapSession(frames=schema.empty_frames(0), events=[], info={}, end=None, raw=raw or [])


def _json_to_frames(rows: list[bytes]) -> np.ndarray:
    out = schema.empty_frames(len(rows))
    names = [f.name for f in schema.FRAME_FIELDS]
    cols: dict[str, list] = {n: [] for n in names}
    for r in rows:
        d = json.loads(r)
        for n in names:
            v = d[n]
            cols[n].append(np.nan if v is None else v)
    for f in schema.FRAME_FIELDS:
        out[f.name] = np.asarray(cols[f.name], dtype=np.float64 if "float" in f.dtype else None)
    return out


def _maybe_json(v: str) -> Any:
    try:
        return json.loads(v)
    except (TypeError, ValueError):
        return v
