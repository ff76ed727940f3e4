"""Fast LeRobot writer: parquet bit-exact, loads in LeRobotDataset offline, durable per episode."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rehabdata import schema
from rehabdata.recorders.lerobot_writer import (
    LeRobotFastWriter,
    aggregate_stats,
    feature_stats,
    reconcile,
)
from rehabdata.recorders.synthetic import synthetic_frames

FPS = 250


def _trials(fr):
    return [fr[fr["trial_index"] == k] for k in range(int(fr["trial_index"].max()) + 1)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    fr, _ = synthetic_frames(n_trials=3, trial_s=0.8, rest_s=0.2, seed=5)
    root = tmp_path_factory.mktemp("ds") / "lerobot"
    w = LeRobotFastWriter(root, fps=FPS, robot_type="fivebar", fsync=False)
    tasks = ["reach, level 1", "reach, level 2", "reach, level 1"]
    for t, task in zip(_trials(fr), tasks, strict=True):
        w.add_episode(t, task)
    return root, fr, tasks


def test_parquet_bit_exact_and_boundaries(dataset):
    root, fr, tasks = dataset
    trials = _trials(fr)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS
    assert info["total_episodes"] == 3 and info["total_frames"] == sum(map(len, trials))
    for k, t in enumerate(trials):
        tab = pq.read_table(root / f"data/chunk-000/file-{k:03d}.parquet")
        for f in schema.FRAME_FIELDS:
            col = tab.column(schema.lerobot_key(f)).combine_chunks()
            vals = col.flatten().to_numpy() if f.shape != (1,) else col.to_numpy()
            assert vals.dtype == np.dtype(f.dtype), f.name
            np.testing.assert_array_equal(vals.reshape(t[f.name].shape), t[f.name], f.name)
        fi = tab.column("frame_index").to_numpy()
        np.testing.assert_array_equal(fi, np.arange(len(t)))
        np.testing.assert_array_equal(
            tab.column("timestamp").to_numpy(), (np.arange(len(t)) / FPS).astype(np.float32)
        )
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    lengths = [len(t) for t in trials]
    assert [e["length"] for e in eps] == lengths
    assert [e["dataset_from_index"] for e in eps] == list(np.cumsum([0, *lengths[:-1]]))
    assert [e["tasks"] for e in eps] == [[t] for t in tasks]


def test_stats_match_numpy_and_pooling(dataset):
    root, fr, _ = dataset
    st = json.loads((root / "meta/stats.json").read_text())
    inside = fr[fr["trial_index"] >= 0]
    hp = inside["hand_pos"]
    np.testing.assert_allclose(st["rehab.hand_pos"]["mean"], hp.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(st["rehab.hand_pos"]["std"], hp.std(axis=0), rtol=1e-10)
    assert st["rehab.hand_pos"]["min"] == hp.min(axis=0).tolist()
    assert st["rehab.tick"]["count"] == [len(inside)]
    # pooled variance of two halves equals the variance of the whole
    x = np.random.default_rng(1).standard_normal((101, 2))
    agg = aggregate_stats([{"a": feature_stats(x[:40])}, {"a": feature_stats(x[40:])}])["a"]
    np.testing.assert_allclose(agg["std"], x.std(axis=0), rtol=1e-12)


def test_crash_between_data_file_and_commit(dataset, tmp_path):
    """An orphan data file (crash before info.json) is removed; the writer resumes."""
    root, fr, _ = dataset
    copy = tmp_path / "ds"
    shutil.copytree(root, copy)
    orphan = copy / "data/chunk-000/file-003.parquet"
    shutil.copy(copy / "data/chunk-000/file-000.parquet", orphan)
    (copy / "meta/.info.json.tmp").write_text("{half")
    out = reconcile(copy)
    assert out["episodes"] == 3 and not orphan.exists()
    assert not (copy / "meta/.info.json.tmp").exists()
    w = LeRobotFastWriter(copy, fps=FPS, robot_type="fivebar", fsync=False)
    assert w.add_episode(_trials(fr)[0], "reach, level 3") == 3
    assert w.total_episodes == 4 and set(w.tasks) >= {"reach, level 3"}


@pytest.mark.slow
@pytest.mark.lerobot
def test_loads_in_lerobot_dataset_offline(dataset):
    assert os.environ.get("HF_HUB_OFFLINE") == "1"
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    root, fr, tasks = dataset
    ds = lerobot_dataset.LeRobotDataset("rehabdata/test", root=root)
    trials = _trials(fr)
    assert ds.num_episodes == 3 and len(ds) == sum(map(len, trials))
    flat = np.concatenate(trials)
    for idx in (0, len(trials[0]) - 1, len(trials[0]), len(ds) - 1):
        item = ds[idx]
        for f in schema.FRAME_FIELDS:
            got = item[schema.lerobot_key(f)].numpy()
            ref = np.asarray(flat[idx][f.name]).reshape(got.shape)
            # documented casts through torch: float64 -> float32, ints -> int64
            np.testing.assert_array_equal(got, ref.astype(got.dtype), f.name)
        assert item["task"] == tasks[int(item["episode_index"])]
    assert int(ds[len(trials[0])]["episode_index"]) == 1
    assert int(ds[len(trials[0])]["frame_index"]) == 0


def test_a_trials_task_names_its_exercise_and_its_level():
    from rehabdata.recorders.session_writer import default_task, trial_task

    assert default_task(2) == "circle"  # the registry: 2 is circle (rehabdata.exercises)
    assert default_task(2, level=4) == "circle, level 4"
    assert default_task(0, level=2) == "exercise 0, level 2"  # 0: no exercise, no name
    assert default_task(77) == "exercise 77"
    assert default_task(77, {"exercise_names": {"77": "reach"}}, 1) == "reach, level 1"
    assert default_task(1, level=9) == "centre_out"  # not a level: left out
    fr = np.zeros(10, dtype=[("exercise_id", "i2"), ("assist_level", "i1")])
    fr["exercise_id"] = 1
    fr["assist_level"] = [2, 2, 3, 3, 3, 3, 3, 3, 2, 2]  # mostly 3 (6 of 10)
    assert trial_task(fr) == "centre_out, level 3"
    fr["assist_level"] = -1
    assert trial_task(fr) == "centre_out"


def test_a_crash_before_the_commit_point_leaves_the_committed_stats_and_tasks(
    tmp_path, monkeypatch
):
    """info.json is the commit point: a crash while writing it, after the episodes table,
    tasks and stats of a third episode (with a task of its own) were written, is reconciled
    to the dataset the first two episodes make, its stats and tasks those of a dataset
    written with only those two."""
    import rehabdata.recorders.lerobot_writer as lw
    from rehabdata.recorders.lerobot_writer import reconcile

    fr, _ = synthetic_frames(n_trials=3, trial_s=0.6, rest_s=0.2, seed=8)
    trials, tasks = _trials(fr), ["reach, level 1", "reach, level 2", "circle, level 3"]
    two = tmp_path / "two"
    w = LeRobotFastWriter(two, fps=FPS, robot_type="fivebar", fsync=False)
    for t, task in zip(trials[:2], tasks[:2], strict=True):
        w.add_episode(t, task)
    crashed = tmp_path / "crashed"
    w = LeRobotFastWriter(crashed, fps=FPS, robot_type="fivebar", fsync=False)
    for t, task in zip(trials[:2], tasks[:2], strict=True):
        w.add_episode(t, task)
    real = lw.atomic_write_bytes

    def power_cut(path, data, *a, **k):
        if Path(path).name == "info.json":
            raise OSError(5, "Input/output error", str(path))
        return real(path, data, *a, **k)

    monkeypatch.setattr(lw, "atomic_write_bytes", power_cut)
    with pytest.raises(OSError):
        w.add_episode(trials[2], tasks[2])
    monkeypatch.setattr(lw, "atomic_write_bytes", real)
    first = tmp_path / "first"  # the same, in the first episode: nothing was committed
    w0 = LeRobotFastWriter(first, fps=FPS, robot_type="fivebar", fsync=False)
    monkeypatch.setattr(lw, "atomic_write_bytes", power_cut)
    with pytest.raises(OSError):
        w0.add_episode(trials[0], tasks[0])
    monkeypatch.setattr(lw, "atomic_write_bytes", real)
    assert (first / "meta/stats.json").exists()
    reconcile(first)
    assert not (first / "meta/stats.json").exists()  # (as a new dataset: no stats)
    assert len(pq.read_table(first / "meta/tasks.parquet")) == 0
    stale = json.loads((crashed / "meta/stats.json").read_text())
    assert (
        stale["index"]["count"]
        != json.loads((two / "meta/stats.json").read_text())["index"]["count"]
    )
    reconcile(crashed)
    for rel in ("meta/stats.json", "meta/info.json"):
        assert json.loads((crashed / rel).read_text()) == json.loads((two / rel).read_text()), rel
    got, want = (pq.read_table(r / "meta/tasks.parquet").to_pandas() for r in (crashed, two))
    assert list(got.index) == list(want.index) == tasks[:2]
    assert list(got["task_index"]) == list(want["task_index"])
    # and a writer that resumes it numbers the next new task as the two-episode one would
    w = LeRobotFastWriter(crashed, fps=FPS, robot_type="fivebar", fsync=False)
    assert w.add_episode(trials[2], tasks[2]) == 2 and w.tasks[tasks[2]] == 2


def test_a_trial_committed_to_the_dataset_is_already_whole_in_the_mcap(tmp_path):
    """A trial goes into the LeRobot dataset (fsynced) as soon as the next one begins; its last
    frames were still in the MCAP's open chunk (up to 0.75 s), so a crash then left the
    dataset with more of the trial than the archive. The MCAP is flushed first now: whatever
    the dataset holds, the MCAP holds, read here as a killed recorder leaves it (unclosed)."""
    from rehabdata.config import Config
    from rehabdata.recorders.mcap_reader import read_mcap
    from rehabdata.recorders.session_writer import SessionWriter

    fr, _ = synthetic_frames(n_trials=3, trial_s=1.0, rest_s=0.2)
    w = SessionWriter(
        tmp_path / "s1", session_id="s1", patient_id="P001", cfg=Config(), fsync=False,
        flush_period_s=60.0,  # (no timed flush: only what the commit itself forces)
    )  # fmt: skip
    second = int(np.flatnonzero(fr["trial_index"] == 1)[0])
    w.write_frames(fr[: second + 1])  # the first frame of trial 1 commits trial 0
    assert w.lerobot.total_episodes == 1
    got = read_mcap(tmp_path / "s1" / "session.mcap")
    assert not got.complete
    t0 = fr["tick"][fr["trial_index"] == 0]
    assert np.isin(t0, got.frames["tick"]).all(), (len(t0), len(got.frames))
    w.close()


def test_events_that_come_while_frames_are_read_go_in_before_those_frames():
    """The loop pushes a tick's events, then its frame; the recorder reads events, then
    frames. A tick that fell between the two reads had its frame written (and its trial
    committed to the dataset, after a flush of the MCAP) before its TRIAL_END event."""
    from types import SimpleNamespace

    from rehabdata.recorders.process import drain_once

    fr, _ = synthetic_frames(n_trials=1, trial_s=0.1, rest_s=0.0)
    order = []
    pending = [[], [{"kind": "TRIAL_END"}]]  # the event arrives during the frames' read
    shm = SimpleNamespace(
        events=SimpleNamespace(pop_json=lambda: pending.pop(0) if pending else []),
        frames=SimpleNamespace(read=lambda n: fr),
    )
    writer = SimpleNamespace(
        write_event=lambda e: order.append(e["kind"]),
        write_frames=lambda f: order.append("frames"),
        mcap=SimpleNamespace(maybe_flush=lambda: None),
    )
    assert drain_once(shm, writer) == len(fr)
    assert order == ["TRIAL_END", "frames"]
