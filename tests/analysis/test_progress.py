"""Progress maths on analytic cases."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest
from rehabdata.analysis import progress as pg

from rehabdata.config import PatientConfig


def test_theil_sen_line_and_outlier():
    y = 2.0 + 0.5 * np.arange(10)
    y[3] = 100  # one outlier does not move the Theil-Sen slope
    slope, rho = pg.theil_sen(y)
    assert slope == pytest.approx(0.5)
    assert rho > 0.5
    assert math.isnan(pg.theil_sen([1, 2])[0])


def test_sem_mdc_and_pairs():
    a = np.array([1.0, 2.0, 3.0, 4.0])
    b = a + np.array([0.1, -0.1, 0.1, -0.1])
    sem = pg.sem_split_half(a, b)
    assert sem == pytest.approx(np.std([-0.1, 0.1, -0.1, 0.1], ddof=1) / 2)
    assert pg.mdc95(1.0) == pytest.approx(1.96 * math.sqrt(2))
    assert pg.significant_pairs([0, 1, 3], 1.5) == (2, 3)


def test_alerts():
    day = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    sessions = [
        {
            "session_id": f"S{i}",
            "started_at": (day + dt.timedelta(days=7 * i)).isoformat(),
            "active_minutes": 20.0,
            "repetitions": 10,
            "mean_assist_level": float(i),
            "n_safety_events": 2 if i == 3 else 0,
        }
        for i in range(6)
    ]
    score = [1.0, 1.0, 1.0, 1.0, 1.0, 5.0]  # sudden decline
    halves = {"score": ([1.0] * 6, [1.1, 0.9] * 3)}
    out = pg.progress_from_tables(
        sessions,
        {"score": score},
        halves,
        prescription=PatientConfig(sessions_per_week=3),
        today=day + dt.timedelta(days=36),
    )
    kinds = {a["kind"] for a in out["alerts"]}
    assert kinds == {"missed_days", "decline_beyond_mdc", "rising_assistance", "safety_events"}
    assert out["trends"]["score"]["significant"] and out["trends"]["score"]["better"] is False
