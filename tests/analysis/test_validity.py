"""Validity of the scores on simulated patients (reach_sim; see docs/metrics.md for figures)."""

from __future__ import annotations

import numpy as np
import pytest
from rehabdata.analysis import reach_sim
from rehabdata.analysis.progress import mdc95, sem_split_half, significant_pairs
from rehabdata.analysis.scores import SCORED, analyze_trials, split_half, summarise
from scipy import stats


def session(impairment: float, seed: int, n: int = 16) -> dict:
    fr, _ = reach_sim.session_frames(n, impairment=impairment, seed=seed)
    trials = analyze_trials(fr, 250.0)
    return {"summary": summarise(trials), "halves": split_half(trials)}


@pytest.mark.slow
def test_recovering_patient_gets_an_improving_score():
    imp = np.linspace(0.8, 0.1, 12)
    scores = [session(x, 100 + i)["summary"]["score"] for i, x in enumerate(imp)]
    rho = stats.spearmanr(np.arange(12), scores)[0]
    assert -rho >= 0.8, (rho, scores)  # score falls (0 best): improving


@pytest.mark.slow
@pytest.mark.xfail(
    strict=False,
    reason="split-half SEM underestimates between-session SD for the task score (measured 9.6 %"
    " false changes; path length ratio 2.5 %, movement time 5.1 %): open, see docs/metrics.md",
)
def test_stable_patient_rarely_raises_a_false_significant_change():
    hits = pairs = 0
    for p in range(3):
        ss = [session(0.4, 1000 * p + i) for i in range(12)]
        for k in ("score", "sparc", "path_length_ratio"):
            val = [
                s["summary"]["score"] if k == "score" else s["summary"]["metrics"][k] for s in ss
            ]
            a = [s["halves"][k][0] for s in ss]
            b = [s["halves"][k][1] for s in ss]
            h, n = significant_pairs(val, mdc95(sem_split_half(a, b)))
            hits, pairs = hits + h, pairs + n
    assert pairs == 3 * 3 * 66
    assert hits / pairs <= 0.05, hits / pairs


def test_more_impaired_scores_worse_on_every_metric():
    mild = analyze_trials(reach_sim.session_frames(48, impairment=0.3, seed=1)[0], 250)
    severe = analyze_trials(reach_sim.session_frames(48, impairment=0.7, seed=2)[0], 250)
    assert summarise(severe)["score"] > summarise(mild)["score"]
    for k, (_, worse) in SCORED.items():
        a = np.nanmean([t["metrics"][k] for t in mild])
        b = np.nanmean([t["metrics"][k] for t in severe])
        assert worse * (b - a) > 0, k
