"""rehab export lerobot: several sessions' MCAP files into one dataset, trials as episodes."""

from __future__ import annotations

import json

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
    with pytest.raises(ExportError, match="exists"):
        export_lerobot([fa], out)
    assert main(["export", "lerobot", str(fa), "--out", str(out)]) == 2
