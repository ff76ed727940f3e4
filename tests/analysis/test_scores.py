"""Scores: z-scores, one-sided task score, assisted/unassisted split, dose."""

from __future__ import annotations

import math

import pytest

from rehabdata.analysis import reach_sim
from rehabdata.analysis.scores import SCORED, ReferenceCohort, analyze_trials, dose, score_trial


def test_one_sided_task_score():
    coh = ReferenceCohort({k: {"mean": 1.0, "sd": 0.5, "n": 10} for k in SCORED})
    at_mean = dict.fromkeys(SCORED, 1.0)
    assert score_trial(at_mean, coh)[1] == 0.0
    worse = dict(at_mean, path_length_ratio=2.0)  # z = +2 on one of 10 metrics
    assert score_trial(worse, coh)[1] == pytest.approx(math.sqrt(4 / 10))
    better = dict(at_mean, path_length_ratio=0.0)  # better than the cohort: clipped to 0
    assert score_trial(better, coh)[1] == 0.0
    assert coh.z("sparc", 0.5) == pytest.approx(1.0)  # lower SPARC is worse


def test_healthy_cohort_scores_near_zero_and_split_by_assistance():
    fr, _ = reach_sim.session_frames(16, impairment=0.0, seed=999)
    healthy = analyze_trials(fr, 250.0)
    assert all(not t["assisted"] for t in healthy)
    fr, _ = reach_sim.session_frames(8, impairment=0.5, assist_level=2, seed=5)
    assisted = analyze_trials(fr, 250.0)
    assert all(t["assisted"] and t["assist_level"] == 2 for t in assisted)
    med = sorted(t["score"] for t in healthy)[8]
    assert med < sorted(t["score"] for t in assisted)[4]
    assert med < 1.5
    d = dose(healthy)
    assert d["repetitions"] == 16 and d["active_minutes"] == pytest.approx(16 * 3 / 60)
