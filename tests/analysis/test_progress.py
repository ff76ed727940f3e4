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


def test_test_retest_sem_and_mdc():
    rng = np.random.default_rng(0)
    y = rng.normal(0.0, 1.0, 4000)  # stable patient, session SD 1 -> SEM 1
    assert pg.sem_day_to_day(y) == pytest.approx(1.0, rel=0.05)
    assert pg.sem_day_to_day(y, "mad") == pytest.approx(1.0, rel=0.08)
    # a steady trend barely inflates the successive-difference SEM
    assert pg.sem_day_to_day(y + 0.1 * np.arange(y.size)) == pytest.approx(1.0, rel=0.05)
    assert math.isnan(pg.sem_day_to_day([1.0, 2.0]))
    # quadrature: the within-session bootstrap SE is a floor, the day-to-day part adds
    assert pg.sem_test_retest(y, within_se=[0.5] * y.size) == pytest.approx(pg.sem_day_to_day(y))
    assert pg.sem_test_retest([0.0, 0.0, 0.0], within_se=[0.3] * 3) == pytest.approx(0.3)
    assert pg.sem_test_retest([1.0, 2.0], within_se=[0.3, 0.3]) == pytest.approx(0.3)
    assert pg.successive_df(12) == pytest.approx(2 * 11**2 / 32)
    assert pg.mdc95(1.0, pg.successive_df(12)) > pg.mdc95(1.0)
    # the session judged is left out of its own MDC
    sem, mdc = pg.session_mdc([1.0, 1.0, 1.0, 1.0, 5.0], within_se=[0.1] * 5)
    assert sem == pytest.approx(0.1)


def test_bootstrap_se_of_the_session_median():
    from rehabdata.analysis.scores import SCORED, bootstrap_se

    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 1.0, 400)
    trials = [{"score": v, "metrics": dict.fromkeys(SCORED, v)} for v in x]
    se = bootstrap_se(trials)
    # SE of a normal median ~ 1.2533 sd / sqrt(n)
    assert se["score"] == pytest.approx(1.2533 / 20, rel=0.2)
    assert se == bootstrap_se(trials)  # seeded
    assert math.isnan(bootstrap_se(trials[:2])["sparc"])


def test_alerts():
    day = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    sessions = [
        {
            "session_id": f"S{i}",
            "started_at": (day + dt.timedelta(days=7 * i)).isoformat(),
            "active_minutes": 20.0,
            "repetitions": 10,
            "mean_assistance": i / 2.5,  # 0 none .. 2 the robot moves the hand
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


def test_a_last_session_without_a_value_neither_hides_a_decline_nor_takes_its_blame():
    """A last session with no unassisted value (assisted trials only, or no movement): the
    session judged is the last with one. It stays out of its own MDC, as it would have with no
    empty session after it, so its decline is still seen, and the alert names it."""
    day = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    score = [2.0, 2.2, 1.8, 2.1, 1.9, 3.2]
    se = [0.05] * 6
    for extra in (0, 1, 2):  # no empty session after the decline, one, two
        y = score + [math.nan] * extra
        sessions = [
            {"session_id": f"S{i}", "started_at": (day + dt.timedelta(days=i)).isoformat()}
            for i in range(len(y))
        ]
        # by hand: the MSSD of the five sessions before the decline, z from nu = 2*16/11
        d = np.diff(score[:5])
        sem = math.sqrt(max(np.mean(d**2) / 2, 0.05**2))
        t = pg.stats.t.ppf(0.975, 2 * 4**2 / (3 * 5 - 4))
        assert pg.session_mdc(y, se + [0.05] * extra) == pytest.approx(
            (sem, t * math.sqrt(2) * sem)
        )
        out = pg.progress_from_tables(
            sessions, {"score": y}, {}, within_se={"score": se + [0.05] * extra},
            today=day + dt.timedelta(days=7),
        )  # fmt: skip
        alerts = [a for a in out["alerts"] if a["kind"] == "decline_beyond_mdc"]
        assert len(alerts) == 1 and alerts[0]["session_id"] == "S5", (extra, out["alerts"])


def test_a_time_without_a_zone_is_taken_as_utc():
    """A manifest edited by hand (or written by another tool) may give 2026-01-01T10:00:00:
    the dose figures come out as for ...Z, where they raised a TypeError before."""
    day = dt.datetime(2026, 1, 1, 10, tzinfo=dt.UTC)
    got = []
    for fmt in ("%Y-%m-%dT%H:%M:%SZ", "%Y-%m-%dT%H:%M:%S"):
        sessions = [
            {"session_id": f"S{i}", "started_at": (day + dt.timedelta(days=2 * i)).strftime(fmt)}
            for i in range(3)
        ]
        for today in (
            day + dt.timedelta(days=7),
            (day + dt.timedelta(days=7)).replace(tzinfo=None),
        ):
            out = pg.progress_from_tables(sessions, {"score": [1.0, 1.1, 1.2]}, {}, today=today)
            got.append((out["dose"]["days_since_last"], out["dose"]["expected_sessions"]))
    assert got[0][0] == pytest.approx(3.0) and all(g == pytest.approx(got[0]) for g in got)


def test_rising_assistance_follows_the_help_not_the_level_number(tmp_path):
    """Through the catalog: P001 moves on from level 1 (the robot moves the hand) to level 3
    (free movement), so the level number rises while the help falls. P002 goes from level 3
    to 1: the help rises. Each session starts with 4 unassisted trials at level 0 (no help).
    The sessions' mean help is what the alert follows (it fires on 5 such sessions, below);
    three sessions are too few for it (the exact p of a perfect ranking of 3 is 1/3)."""
    from rehabdata.analysis.demo_data import write_demo_dataset
    from rehabdata.datasets.catalog import Catalog

    write_demo_dataset(tmp_path, sessions=3, seconds=24.0, lerobot=False)
    cat = Catalog(tmp_path)
    cat.index(tmp_path)
    today = dt.datetime(2026, 3, 8, tzinfo=dt.UTC)
    for pid, levels, alert in (("P001", (1, 2, 3), False), ("P002", (3, 2, 1), True)):
        sessions = cat.sessions(pid)
        assert len(sessions) == 3
        help_of = {1: 2, 2: 1, 3: 0}  # moves the hand, walls guide, free
        for s, lv in zip(sessions, levels, strict=True):
            grade = help_of[lv]
            trials = cat.trials(s["session_id"])
            n = len(trials)
            assert n > 4 and [t["assist_level"] for t in trials[:4]] == [0] * 4
            assert {t["assist_level"] for t in trials[4:]} == {lv}
            assert s["mean_assistance"] == pytest.approx(grade * (n - 4) / n)
        prog = pg.patient_progress(cat, pid, today=today)
        kinds = {a["kind"] for a in prog["alerts"]}
        assert "rising_assistance" not in kinds, (pid, kinds)
        # (the share of reaches made, stored per session: every demo trial has one)
        assert [s["moved_fraction"] for s in prog["sessions"]] == [1.0] * 3
        # five sessions going on as these did: the alert fires for the help that rises
        help_ = [s["mean_assistance"] for s in sessions]
        step = help_[-1] - help_[-2]
        more = [dict(sessions[-1], session_id=f"X{i}") for i in range(2)]
        for i, s in enumerate(more):
            s["mean_assistance"] = help_[-1] + (i + 1) * step
        out = pg.progress_from_tables(sessions + more, {}, {}, today=today)
        kinds = {a["kind"] for a in out["alerts"]}
        assert ("rising_assistance" in kinds) is alert, (pid, kinds)
        # the level number moves the other way
        lvl = [s["mean_assist_level"] for s in sessions]
        assert (lvl[0] < lvl[-1]) is not alert


def test_few_sessions_claim_no_significance():
    """Spearman's p from the t approximation is 0 for a perfect ranking of 3 or 4 sessions:
    the exact p is 1/3 and 1/12, so help rising over 3 or 4 sessions is no alert, over 5 it
    is (p = 1/60). Two sessions give no day-to-day variability: no MDC, nothing significant
    (the within-session error alone called 15-21 % of a stable patient's changes real)."""
    from itertools import permutations

    for n, p_exact in ((3, 1 / 3), (4, 1 / 12), (5, 1 / 60)):
        x = np.arange(n)
        assert pg._spearman(x, x) == pytest.approx((1.0, p_exact))
        assert pg._spearman(x, -x) == pytest.approx((-1.0, p_exact))
    # with ties: against a count over every ordering, by hand
    x, y = np.arange(6), np.array([1.0, 2.0, 3.0, 3.0, 5.0, 4.0])
    rho = pg.stats.spearmanr(x, y)[0]
    hits = [
        abs(pg.stats.spearmanr(x, y[list(o)])[0]) >= abs(rho) - 1e-12
        for o in permutations(range(6))
    ]
    assert pg._spearman(x, y) == pytest.approx((rho, np.mean(hits)))
    day = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    for n, fires in ((3, False), (4, False), (5, True)):
        sessions = [
            {"session_id": f"S{i}", "started_at": (day + dt.timedelta(days=i)).isoformat(),
             "mean_assistance": 0.2 * i}
            for i in range(n)
        ]  # fmt: skip
        out = pg.progress_from_tables(sessions, {}, {}, today=day + dt.timedelta(days=n))
        assert ("rising_assistance" in {a["kind"] for a in out["alerts"]}) is fires, n
    out = pg.progress_from_tables(
        sessions[:2], {"score": [1.0, 3.0]}, {}, within_se={"score": [0.1, 0.1]},
        today=day + dt.timedelta(days=2),
    )  # fmt: skip
    tr = out["trends"]["score"]
    assert math.isnan(tr["mdc95"]) and not tr["significant"] and out["significant_changes"] == []
    assert not [a for a in out["alerts"] if a["kind"] == "decline_beyond_mdc"]


def test_a_session_without_reaches_raises_an_alert():
    """No-movement trials have no score, so the session score is the median of the others (or
    none) and showed nothing when a patient went from 16 reaches in 16 to 0."""
    day = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    frac = [1.0, 1.0, 0.75, 0.5, math.nan, 0.0]
    sessions = [
        {"session_id": f"S{i}", "started_at": (day + dt.timedelta(days=i)).isoformat(),
         "moved_fraction": f}
        for i, f in enumerate(frac)
    ]  # fmt: skip
    out = pg.progress_from_tables(sessions, {}, {}, today=day + dt.timedelta(days=6))
    got = [(a["session_id"], a["message"]) for a in out["alerts"] if a["kind"] == "no_movement"]
    assert [g[0] for g in got] == ["S3", "S5"]  # (half the reaches or fewer)
    assert "50%" in got[0][1] and "100%" in got[1][1]


def test_a_constant_measure_is_no_trend_and_no_warning_on_stderr():
    import warnings

    from scipy import stats

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        slope, rho = pg.theil_sen([2.0, 2.0, 2.0, 2.0])
    assert slope == 0.0 and math.isnan(rho)
    assert not [w for w in caught if issubclass(w.category, stats.ConstantInputWarning)]
