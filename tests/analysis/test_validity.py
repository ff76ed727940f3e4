"""Validity of scores and MDC on the simulator's virtual patient (figures: docs/metrics.md).

Patients are :class:`rehabdata.drivers.patient.VirtualPatient` presets moved across sessions by
:class:`rehabdata.drivers.recovery.RecoveryModel` (:mod:`rehabdata.analysis.patient_sim`).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from rehabdata.analysis import patient_sim as ps
from rehabdata.analysis.progress import session_mdc, significant_pairs
from rehabdata.analysis.scores import SCORED, analyze_trials, bootstrap_se, summarise

KEYS = ("score", *SCORED)
N_SESSIONS = 12


def series(preset: str, profile: str, seed: int, n_trials: int = 16) -> list[dict]:
    out = []
    for fr, _ in ps.recovery_sessions(preset, profile, N_SESSIONS, seed=seed, n_trials=n_trials):
        trials = analyze_trials(fr, ps.FS)
        out.append({"summary": summarise(trials), "se": bootstrap_se(trials)})
    return out


def value(s: dict, k: str) -> float:
    return s["summary"]["score"] if k == "score" else s["summary"]["metrics"][k]


def mdc_of(ss: list[dict], k: str) -> float:
    """The MDC95 patient_progress uses (sessions before the last)."""
    return session_mdc([value(s, k) for s in ss], [s["se"][k] for s in ss])[1]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_recovering_patient_gets_an_improving_score(seed):
    ss = series("moderate", "improving", seed)
    scores = [value(s, "score") for s in ss]
    rho = stats.spearmanr(np.arange(N_SESSIONS), scores)[0]
    assert -rho >= 0.8, (rho, scores)  # score falls (0 best): improving
    # and the first-to-last change is detected as real
    assert scores[0] - scores[-1] > mdc_of(ss, "score")


@pytest.mark.slow
def test_stable_patient_rarely_raises_a_false_significant_change():
    """All 66 session pairs of 12 sessions, 4 patients (seeds), every scored metric."""
    hits = dict.fromkeys(KEYS, 0)
    pairs = dict.fromkeys(KEYS, 0)
    for seed in range(4):
        ss = series("mild", "stable", 100 + seed)
        for k in KEYS:
            h, n = significant_pairs([value(s, k) for s in ss], mdc_of(ss, k))
            hits[k] += h
            pairs[k] += n
    assert set(pairs.values()) == {4 * 66}
    rates = {k: hits[k] / pairs[k] for k in KEYS}
    assert max(rates.values()) <= 0.05, rates


def _mean_metrics(preset: str, seed: int) -> tuple[float, dict[str, float]]:
    p = ps.with_healthy_variability(ps.preset(preset), seed)
    trials = analyze_trials(ps.session_frames(p, 48, seed=seed)[0], ps.FS)
    means = {k: float(np.nanmean([t["metrics"][k] for t in trials])) for k in SCORED}
    return summarise(trials)["score"], means


SMOOTHNESS_ACCURACY = [k for k in SCORED if k != "reaction_time"]


@pytest.mark.slow
def test_more_impaired_scores_worse_on_every_smoothness_and_accuracy_metric():
    s_mild, mild = _mean_metrics("mild", 1)
    s_mod, mod = _mean_metrics("moderate", 2)
    assert s_mod > s_mild
    for k in SMOOTHNESS_ACCURACY:
        assert SCORED[k][1] * (mod[k] - mild[k]) > 0, (k, mild[k], mod[k])


@pytest.mark.slow
def test_more_impaired_has_longer_reaction_time():
    """The moderate preset's 0.8 N, 5 Hz tremor used to cross the speed threshold before the
    reach (reaction time ~0.05 s); the start-zone onset rule (segmentation.py) ignores it."""
    _, mild = _mean_metrics("mild", 1)
    _, mod = _mean_metrics("moderate", 2)
    assert mod["reaction_time"] > mild["reaction_time"]
