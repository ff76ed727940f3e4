"""The analysis on sessions recorded through the real stack (run_session: emulator, board driver,
control loop, plan runner, recorder), not on the synthetic reach generators: a healthy virtual
patient's centre-out reaches must give physiological metrics, and a moderate patient must score
worse than a healthy one on the same plan and seed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rehabdata.analysis.scores import analyze_session
from rehabdata.datasets.loaders import load_session
from rehabdata.drivers.patient import preset

pytestmark = pytest.mark.slow

PLAN = {"exercise": "centre_out", "level": 3, "seconds": 15.0}
SEED = 3


def _record(tmp_path_factory, patient: str):
    from rehabdata.session import run_session

    data = tmp_path_factory.mktemp(f"real-{patient}")
    m = run_session(data, "P001", plan=dict(PLAN), seed=SEED, patient=patient)
    assert m["status"] == "complete"
    return analyze_session(load_session(data / "P001" / m["session_id"]))


@pytest.fixture(scope="module")
def healthy(tmp_path_factory):
    return _record(tmp_path_factory, "healthy")


@pytest.fixture(scope="module")
def moderate(tmp_path_factory):
    return _record(tmp_path_factory, "moderate")


def test_healthy_centre_out_metrics_are_physiological(healthy):
    trials = healthy["trials"]
    assert len(trials) >= 3
    mt_preset = preset("healthy").movement_time
    for t in trials:
        m = t["metrics"]
        where = f"trial {t['trial_index']}: {m}"
        assert t["kind"] == "reach" and t["exercise"] == "centre_out" and not t["assisted"]
        assert m["reach_distance"] == pytest.approx(0.14, abs=0.005), where
        assert 1.0 <= m["path_length_ratio"] <= 1.3, where
        assert -2.0 <= m["sparc"] <= -1.3, where
        assert m["n_speed_peaks"] == 1, where
        assert m["endpoint_error"] < 0.02, where
        assert 0.15 <= m["reaction_time"] <= 0.6, where
        assert mt_preset / 2 <= m["movement_time"] <= 2 * mt_preset, where
        assert m["success"] == 1.0
        # the window ends with the hold: the way back and the rest are not analysed
        assert t["analysed_s"] < t["duration_s"] - 1.0
        assert math.isfinite(t["score"])
    s = healthy["summary"]
    assert s["unassisted"]["n_trials"] == len(trials)
    assert s["assisted"]["n_trials"] == 0
    assert s["unassisted"]["score"] < 1.5  # about healthy cohort variability


def test_moderate_scores_worse_than_healthy(healthy, moderate):
    h, mo = healthy["summary"]["unassisted"], moderate["summary"]["unassisted"]
    assert mo["n_trials"] >= 3
    assert mo["score"] > h["score"] + 1.0
    assert mo["metrics"]["sparc"] < h["metrics"]["sparc"]
    assert mo["metrics"]["movement_time"] > h["metrics"]["movement_time"]
    scores = [t["score"] for t in moderate["trials"]]
    assert np.all(np.isfinite(scores))
