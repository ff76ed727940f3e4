"""rehab export lerobot: several sessions' MCAP files into one dataset, trials as episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rehabdata.cli import main
from rehabdata.datasets.export import ExportError, export_lerobot
from rehabdata.recorders.synthetic import synthetic_frames
from rehabdata.session import write_session_from_frames


def test_export_two_sessions(tmp_path, capsys):
    a, ev_a = synthetic_frames(n_trials=2, trial_s=0.4, rest_s=0.1, seed=1)
    b, ev_b = synthetic_frames(n_trials=3, trial_s=0.3, rest_s=0.1, seed=2, exercise_id=2)
    fa = write_session_from_frames(tmp_path, "P001", a, ev_a, session_id="a", lerobot=False)
    fb = write_session_from_frames(tmp_path, "P002", b, ev_b, session_id="b", lerobot=False)
    out = tmp_path / "out"
    assert main(["export", "lerobot", str(fa), str(fb), "--out", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["episodes"] == 5
    info = json.loads((out / "meta/info.json").read_text())
    assert info["total_episodes"] == 5 and info["total_frames"] == int(
        (a["trial_index"] >= 0).sum() + (b["trial_index"] >= 0).sum()
    )
    expected = [a[a["trial_index"] == k] for k in range(2)] + [
        b[b["trial_index"] == k] for k in range(3)
    ]
    for k, t in enumerate(expected):
        tab = pq.read_table(out / f"data/chunk-000/file-{k:03d}.parquet")
        np.testing.assert_array_equal(tab.column("rehab.t_ns").to_numpy(), t["t_ns"])
        hp = tab.column("rehab.hand_pos").combine_chunks().flatten().to_numpy().reshape(-1, 2)
        np.testing.assert_array_equal(hp, t["hand_pos"])
        assert tab.column("index").to_numpy()[0] == sum(len(x) for x in expected[:k])
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pandas()
    # one task per exercise (1 centre_out, 2 circle) and the level most of a trial's frames had
    names = {1: "centre_out", 2: "circle"}
    want = set()
    for t in expected:
        level = int(np.bincount(t["assist_level"].astype(int)).argmax())
        want.add(f"{names[int(t['exercise_id'][0])]}, level {level}")
    assert set(tasks.index) == want
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pandas()
    assert [list(x) for x in eps["tasks"]] == [
        [f"{names[int(t['exercise_id'][0])]}, level {np.bincount(t['assist_level']).argmax()}"]
        for t in expected
    ]
    # each episode says the session it came from
    assert list(eps["rehab/session_id"]) == ["a"] * 2 + ["b"] * 3
    assert list(eps["rehab/patient_id"]) == ["P001"] * 2 + ["P002"] * 3
    with pytest.raises(ExportError, match="exists"):
        export_lerobot([fa], out)
    assert main(["export", "lerobot", str(fa), "--out", str(out)]) == 2
    # the project's one-session loader refuses the export in one line (it read the trials of
    # both sessions as one, interleaved, and raised an IndexError)
    from rehabdata.datasets.loaders import SessionLoadError, load_session_lerobot

    with pytest.raises(SessionLoadError, match="more than one session") as e:
        load_session_lerobot(out)
    assert "\n" not in str(e.value)
    # so is one whose sessions' ticks never meet: the episodes name their sessions
    late = b.copy()
    late["tick"] += 10**6
    fc = write_session_from_frames(tmp_path, "P002", late, ev_b, session_id="c", lerobot=False)
    apart = tmp_path / "apart"
    export_lerobot([fa, fc], apart)
    with pytest.raises(SessionLoadError, match="more than one session"):
        load_session_lerobot(apart)
    # an export of one session loads as that session, named by its episodes (no manifest)
    one = tmp_path / "one"
    export_lerobot([fb], one)
    s = load_session_lerobot(one)
    assert (s.meta["session_id"], s.meta["patient_id"]) == ("b", "P002")
    assert len(s.trials) == 3 and len(s.frames) == int((b["trial_index"] >= 0).sum())


def test_sessions_of_two_robots_are_not_exported_together(tmp_path):
    """The five-bar's and the serial arm's joint angles are not one set of features."""
    from rehabdata.config import serial2r_config

    a, ev_a = synthetic_frames(n_trials=2, trial_s=0.2, rest_s=0.1, seed=1)
    fa = write_session_from_frames(tmp_path, "P001", a, ev_a, session_id="a", lerobot=False)
    fb = write_session_from_frames(
        tmp_path, "P002", a, ev_a, serial2r_config(), session_id="b", lerobot=False
    )
    out = tmp_path / "out"
    with pytest.raises(ExportError, match="serial2r, the others on the fivebar") as e:
        export_lerobot([fa, fb], out)
    assert "\n" not in str(e.value) and not out.exists()


def _two_sessions(tmp_path):
    a, ev_a = synthetic_frames(n_trials=2, trial_s=0.2, rest_s=0.1, seed=1)
    b, ev_b = synthetic_frames(n_trials=1, trial_s=0.2, rest_s=0.1, seed=2)
    fa = write_session_from_frames(tmp_path, "P001", a, ev_a, session_id="a", lerobot=False)
    fb = write_session_from_frames(tmp_path, "P002", b, ev_b, session_id="b", lerobot=False)
    return fa, fb


def _left(tmp_path):
    return sorted(p.name for p in tmp_path.iterdir() if p.name not in ("P001", "P002"))


def test_a_bad_session_writes_nothing_and_a_rerun_works(tmp_path, capsys):
    fa, _ = _two_sessions(tmp_path)
    out = tmp_path / "out"
    assert main(["export", "lerobot", str(fa), str(tmp_path / "nope"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0]
    assert _left(tmp_path) == []  # no out, no temporary folder
    assert main(["export", "lerobot", str(fa), "--out", str(out)]) == 0
    assert json.loads((out / "meta/info.json").read_text())["total_episodes"] == 2


def test_a_failure_midway_leaves_no_half_written_dataset(tmp_path, monkeypatch):
    from rehabdata.recorders.lerobot_writer import LeRobotFastWriter

    fa, fb = _two_sessions(tmp_path)
    real = LeRobotFastWriter.add_episode
    calls = []

    def failing(self, frames, task, *more, **kw):
        calls.append(1)
        if len(calls) == 3:  # the first episode of the second session
            raise OSError(28, "No space left on device", str(self.root / "data"))
        return real(self, frames, task, *more, **kw)

    monkeypatch.setattr(LeRobotFastWriter, "add_episode", failing)
    out = tmp_path / "deep" / "er" / "out"
    with pytest.raises(ExportError, match="No space left"):
        export_lerobot([fa, fb], out)
    assert len(calls) == 3
    assert _left(tmp_path) == []  # nor the parent folders it made
    monkeypatch.setattr(LeRobotFastWriter, "add_episode", real)
    assert export_lerobot([fa, fb], out)["episodes"] == 3


def test_the_same_session_twice_is_refused(tmp_path):
    fa, fb = _two_sessions(tmp_path)
    out = tmp_path / "out"
    with pytest.raises(ExportError, match="given twice"):
        export_lerobot([fa, fb, fa], out)
    with pytest.raises(ExportError, match="given twice"):  # the folder and its MCAP file
        export_lerobot([fa, fa / "session.mcap"], out)
    import shutil

    copy = tmp_path / "P003" / "a"
    shutil.copytree(fa, copy)  # a copy of a session is still the same session
    with pytest.raises(ExportError, match="session a is given twice"):
        export_lerobot([fa, copy], out)
    assert not out.exists()


def test_a_session_without_trials_is_refused(tmp_path, capsys):
    fa, _ = _two_sessions(tmp_path)
    rest, _ = synthetic_frames(n_trials=1, trial_s=0.2, rest_s=0.1, seed=3)
    rest["trial_index"] = -1
    fe = write_session_from_frames(tmp_path, "P002", rest, [], session_id="e", lerobot=False)
    out = tmp_path / "out"
    assert main(["export", "lerobot", str(fa), str(fe), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no trials" in err[0] and str(fe) in err[0]
    assert not out.exists()


def test_an_output_folder_that_cannot_be_made_is_one_line(tmp_path, capsys):
    fa, _ = _two_sessions(tmp_path)
    (tmp_path / "afile").write_text("x")
    for out in (tmp_path / "afile" / "o9", tmp_path / "afile" / "x" / "o9"):
        with pytest.raises(ExportError, match="not a folder"):
            export_lerobot([fa], out)
        assert main(["export", "lerobot", str(fa), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "not a folder" in err[0]
    assert (tmp_path / "afile").read_text() == "x"
    if Path("/proc/self").is_dir():  # a folder no one can make a folder in
        with pytest.raises(ExportError, match="/proc/o8: cannot be made"):
            export_lerobot([fa], "/proc/o8")


def test_a_trial_cut_off_before_its_end_is_not_an_episode(tmp_path, capsys):
    """A session stopped mid-trial, and one whose MCAP a crash cut short: only whole trials
    (those with their TRIAL_END) become episodes, and each equals the trial as recorded."""
    from rehabdata.recorders.mcap_reader import read_mcap

    fr, ev = synthetic_frames(n_trials=4, trial_s=0.6, rest_s=0.1, seed=4)
    idx = np.flatnonzero(fr["trial_index"] == 2)
    stop = int(idx[len(idx) // 2])  # in the middle of trial 2
    t_stop = int(fr["t_ns"][stop])
    stopped = write_session_from_frames(
        tmp_path, "P001", fr[:stop], [e for e in ev if e["t_ns"] < t_stop],
        session_id="stopped", lerobot=False,
    )  # fmt: skip
    whole = write_session_from_frames(tmp_path, "P002", fr, ev, session_id="w", lerobot=False)
    crashed = tmp_path / "P002" / "crashed"
    crashed.mkdir()
    data = (whole / "session.mcap").read_bytes()
    (crashed / "session.mcap").write_bytes(data[: int(len(data) * 0.6)])
    got = read_mcap(crashed / "session.mcap")
    assert not got.complete and len(got.frames) > 0
    ended = {e["trial_index"] for e in got.events if e["kind"] == "TRIAL_END"}
    in_file = set(np.unique(got.frames["trial_index"][got.frames["trial_index"] >= 0]).tolist())
    want = {"stopped": [0, 1], "crashed": sorted(in_file & ended)}
    assert len(in_file - ended) <= 1  # (the cut may fall between trials)
    for name, folder in (("stopped", stopped), ("crashed", crashed)):
        out = tmp_path / f"out-{name}"
        assert main(["export", "lerobot", str(folder), "--out", str(out)]) == 0
        text = capsys.readouterr().out
        cut = int(name == "stopped" or bool(in_file - ended))
        assert ("cut off before its end" in text) == bool(cut), text
        eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pandas()
        assert len(eps) == len(want[name])
        for e, k in enumerate(want[name]):
            tab = pq.read_table(out / f"data/chunk-000/file-{e:03d}.parquet")
            np.testing.assert_array_equal(
                tab.column("rehab.t_ns").to_numpy(), fr["t_ns"][fr["trial_index"] == k]
            )
    r = export_lerobot([stopped, whole], tmp_path / "both")
    assert [s["cut_off_trials"] for s in r["sessions"]] == [1, 0] and r["episodes"] == 6
    one = fr[fr["trial_index"] <= 0][: int(np.flatnonzero(fr["trial_index"] == 0)[5])]
    fo = write_session_from_frames(
        tmp_path, "P003", one, [e for e in ev if e["kind"] != "TRIAL_END"][:1],
        session_id="o", lerobot=False,
    )  # fmt: skip
    with pytest.raises(ExportError, match="cut off before its end"):
        export_lerobot([fo], tmp_path / "none")


def test_a_trial_whose_end_was_written_before_its_frames_is_not_whole(tmp_path, capsys):
    """The recorder writes events as they come and frames in batches: a file cut by a crash can
    hold a trial's TRIAL_END (and later trials' events) but only part of its frames. That part
    was exported as a whole trial (584 of 1075 frames), with no trial counted as cut off."""
    fr, ev = synthetic_frames(n_trials=3, trial_s=1.0, rest_s=0.3)
    rows = np.flatnonzero(fr["trial_index"] == 1)
    cut = int(rows[len(rows) // 2])  # (half of trial 1's frames; all the events)
    folder = write_session_from_frames(tmp_path, "P001", fr[:cut], ev, session_id="c",
                                       lerobot=False)  # fmt: skip
    r = export_lerobot([folder], tmp_path / "out")
    assert r["sessions"][0]["cut_off_trials"] == 1 and r["episodes"] == 1


def test_a_session_still_being_recorded_is_not_exported(tmp_path, capsys):
    """Its last trials are still being written (an export took 2 frames of one for a trial);
    `rehab info` says it is being recorded, not "interrupted, damaged: run rehab recover"."""
    import fcntl

    from rehabdata.recorders.manifest import read_manifest, write_manifest

    fr, ev = synthetic_frames(n_trials=2, trial_s=0.5, rest_s=0.2)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, session_id="live",
                                       lerobot=False)  # fmt: skip
    write_manifest(folder, {**read_manifest(folder), "status": "recording"})
    with open(folder / "session.mcap", "ab") as live:  # (as its recorder holds it)
        fcntl.flock(live.fileno(), fcntl.LOCK_EX)
        with pytest.raises(ExportError, match="is being recorded now"):
            export_lerobot([folder], tmp_path / "out")
        assert main(["info", str(folder)]) == 0
        assert "being recorded now" in capsys.readouterr().out
    assert not (tmp_path / "out").exists()
    assert main(["info", str(folder)]) == 0  # (no recorder holds it now: nobody closed it)
    assert ": interrupted," in capsys.readouterr().out
