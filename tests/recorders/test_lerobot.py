"""Fast LeRobot writer: parquet bit-exact, loads in LeRobotDataset offline, durable per episode."""

from __future__ import annotations

import json
import os
import shutil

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
