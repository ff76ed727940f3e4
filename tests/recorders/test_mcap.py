"""MCAP writer/reader: round trip (blocks and JSON), truncation, versions, Foxglove-readable."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from rehabdata import schema
from rehabdata.recorders.mcap_reader import McapFileError, read_mcap
from rehabdata.recorders.mcap_writer import (
    BLOCKS_TOPIC,
    EVENTS_TOPIC,
    FRAMES_TOPIC,
    McapSessionWriter,
)
from rehabdata.recorders.synthetic import synthetic_frames


def _write(path, frames, events, batch=37, close=True, **kw):
    w = McapSessionWriter(path, {"patient_id": "P001", "session_id": "s1"}, config={"a": 1}, **kw)
    j = 0
    for i in range(0, len(frames), batch):
        b = frames[i : i + batch]
        while j < len(events) and events[j]["t_ns"] <= b["t_ns"][-1]:
            w.write_event(events[j])
            j += 1
        w.write_frames(b)
    if close:
        w.close({"status": "complete"})
    return w


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    fr, ev = synthetic_frames(n_trials=3, trial_s=1.0, rest_s=0.4, seed=3)
    fr["hand_pos"][5, 0] = np.nan  # viewers get null, the blocks keep NaN
    path = tmp_path_factory.mktemp("m") / "s.mcap"
    _write(path, fr, ev, fsync=False)
    return path, fr, ev


def test_round_trip_blocks_bit_exact(session):
    path, fr, ev = session
    s = read_mcap(path)
    assert s.complete
    assert s.frames.dtype == schema.FRAME_DTYPE
    assert s.frames.tobytes() == fr.tobytes()
    assert [e["kind"] for e in s.events] == [e["kind"] for e in ev]
    assert s.info["patient_id"] == "P001" and s.end["status"] == "complete"
    assert json.loads(s.attachments["config.json"]) == {"a": 1}
    assert s.metadata["rehabdata.session"]["schema_version"] == str(schema.SCHEMA_VERSION)


def test_round_trip_json_channel_matches(session):
    path, fr, _ = session
    s = read_mcap(path, source="json")
    for f in schema.FRAME_FIELDS:
        np.testing.assert_array_equal(s.frames[f.name], fr[f.name], err_msg=f.name)


def test_standard_reader_sees_schemad_channels(session):
    """The official indexed reader (what Foxglove-like tools use) reads every channel."""
    path, fr, _ = session
    with open(path, "rb") as fh:
        r = make_reader(fh)
        summ = r.get_summary()
        topics = {c.topic: c for c in summ.channels.values()}
        assert topics[FRAMES_TOPIC].message_encoding == "json"
        assert summ.schemas[topics[FRAMES_TOPIC].schema_id].encoding == "jsonschema"
        js = json.loads(summ.schemas[topics[FRAMES_TOPIC].schema_id].data)
        assert set(js["properties"]) == {f.name for f in schema.FRAME_FIELDS}
        n = summ.statistics.channel_message_counts[topics[FRAMES_TOPIC].id]
        assert n == len(fr)
        first = next(r.iter_messages(topics=[FRAMES_TOPIC]))[2]
        d = json.loads(first.data)
        assert d["tick"] == 0 and first.log_time == fr["t_ns"][0]
        assert BLOCKS_TOPIC in topics and EVENTS_TOPIC in topics


def test_chunks_closed_every_second_of_data(session):
    path, fr, _ = session
    dur = (fr["t_ns"][-1] - fr["t_ns"][0]) / 1e9
    with open(path, "rb") as fh:
        chunks = list(make_reader(fh).get_summary().chunk_indexes)
    assert len(chunks) >= int(dur)  # at least one chunk per second of data
    spans = [(c.message_end_time - c.message_start_time) / 1e9 for c in chunks]
    assert max(spans) <= 1.05


def test_truncated_file_reads_completed_chunks(tmp_path, session):
    _, fr, ev = session
    path = tmp_path / "t.mcap"
    _write(path, fr, ev, close=False, fsync=False).flush()
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    s = read_mcap(cut)
    assert not s.complete
    n = len(s.frames)
    assert 0 < n < len(fr)
    assert s.frames.tobytes() == fr[:n].tobytes()  # a prefix, bit-exact
    assert (fr["t_ns"][-1] - s.frames["t_ns"][-1]) / 1e9 <= 0.45 * len(fr) / 250 + 1.0


def test_never_overwrites(session):
    path, fr, ev = session
    with pytest.raises(FileExistsError):
        McapSessionWriter(path, {})


def test_foreign_and_unknown_version_files(tmp_path, monkeypatch, session):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"hello world, not mcap")
    with pytest.raises(McapFileError, match="not an MCAP"):
        read_mcap(bad)
    with pytest.raises(McapFileError, match="no such"):
        read_mcap(tmp_path / "missing.mcap")
    path, fr, ev = session
    monkeypatch.setattr(schema, "SCHEMA_VERSION", 99)
    with pytest.raises(schema.SchemaVersionError, match="version 1"):
        read_mcap(path)
