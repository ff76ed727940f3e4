"""MCAP and LeRobot loaders give the same DataFrames for the same session."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from rehabdata import schema
from rehabdata.analysis import reach_sim
from rehabdata.datasets import loaders


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    fr, ev = reach_sim.session_frames(6, impairment=0.4, assist_level=2, seed=3)
    folder = reach_sim.write_session(
        d, "P001", fr, ev, session_id="20260101T100000-aaaaaa", started_utc="2026-01-01T10:00:00Z"
    )
    return folder, fr, ev


def test_mcap_and_lerobot_give_equal_frames_and_trials(session):
    folder, fr, _ = session
    a = loaders.load_session_mcap(folder, trials_only=True)
    b = loaders.load_session_lerobot(folder)
    pd.testing.assert_frame_equal(a.frames.reset_index(drop=True), b.frames)
    pd.testing.assert_frame_equal(a.trials, b.trials)
    assert a.meta["fs"] == b.meta["fs"] == 250.0
    assert list(a.frames.columns) == schema.column_names()


def test_mcap_round_trip_against_the_written_frames(session):
    folder, fr, ev = session
    s = loaders.load_session(folder)
    assert s.meta["source"] == "mcap" and s.complete
    np.testing.assert_array_equal(s.frames["hand_pos_x_m"].to_numpy(), fr["hand_pos"][:, 0])
    assert len(s.events) == len(ev)
    assert list(s.events["kind"]) == [e["kind"] for e in ev]
    assert len(s.trials) == 6
    assert (s.trials["n_frames"] == 750).all()
    assert (s.trials["assist_level"] == 2).all()


def test_lerobot_fallback_and_errors(session, tmp_path):
    folder, _, _ = session
    assert loaders.load_session(folder, source="lerobot").meta["source"] == "lerobot"
    with pytest.raises(loaders.SessionLoadError):
        loaders.load_session(tmp_path / "missing")
    with pytest.raises(loaders.SessionLoadError):
        loaders.load_session_lerobot(tmp_path)


def test_unreadable_files_are_one_clear_error(session, tmp_path):
    import shutil

    folder = tmp_path / "copy"
    shutil.copytree(session[0], folder)
    data = folder / "lerobot/data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[:1000])
    with pytest.raises(loaders.SessionLoadError, match="file-000.parquet: unreadable parquet"):
        loaders.load_session(folder, source="lerobot")
    folder = tmp_path / "copy2"
    shutil.copytree(session[0], folder)
    (folder / "manifest.json").write_text("[1, 2]")  # valid JSON, but not an object
    for source in ("mcap", "lerobot"):
        with pytest.raises(loaders.SessionLoadError, match="manifest.json: not a session manifest"):
            loaders.load_session(folder, source=source)


def test_analyze_cli_names_the_unreadable_file(session, tmp_path, capsys):
    import shutil

    from rehabdata.cli import main

    folder = tmp_path / "copy"
    shutil.copytree(session[0], folder)
    data = folder / "lerobot/data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[:1000])
    assert main(["analyze", "--no-store", "--source", "lerobot", str(folder)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(data) in err[0]


def test_what_is_not_a_session_is_named_so(tmp_path):
    f = tmp_path / "notes.txt"
    f.write_text("x")
    empty = tmp_path / "empty"
    empty.mkdir()
    for p, what in ((f, "a file"), (empty, "a folder")):
        with pytest.raises(loaders.SessionLoadError, match=f"{what}, not a session"):
            loaders.load_session(p)


def test_an_episode_whose_frames_are_lost_is_an_error_and_an_orphan_is_left_out(session, tmp_path):
    """The loader globbed the data files: a missing episode file was skipped in silence (23 of
    24 trials analysed, the wrong trial numbers), and a missing one beside an orphan written
    after the last commit slipped the orphan in for it."""
    import shutil

    folder = tmp_path / "copy"
    shutil.copytree(session[0], folder)
    data = folder / "lerobot" / "data" / "chunk-000"
    orphan = data / "file-006.parquet"  # (an episode written, not committed: a crash)
    shutil.copy(data / "file-005.parquet", orphan)
    assert len(loaders.load_session_lerobot(folder).trials) == 6  # (the orphan left out)
    info = folder / "lerobot" / "meta" / "info.json"
    meta = json.loads(info.read_text())
    # a crash between the episodes table and info.json (the commit): the table names an
    # episode that is not committed, and it is not read
    info.write_text(json.dumps({**meta, "total_episodes": meta["total_episodes"] - 1}))
    assert len(loaders.load_session_lerobot(folder).trials) == 5
    info.write_text(json.dumps(meta))
    (data / "file-002.parquet").unlink()
    with pytest.raises(loaders.SessionLoadError, match=r"file-002\.parquet: missing"):
        loaders.load_session_lerobot(folder)
