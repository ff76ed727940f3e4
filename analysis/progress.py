"""Progress across sessions: trends, minimal detectable change and alerts.

- Trend per metric (unassisted session medians, in session order): Theil-Sen slope per session
  (``scipy.stats.theilslopes``) and Spearman rank correlation with the session number
  (``scipy.stats.spearmanr``).
- Minimal detectable change (test-retest): MDC95 = z * sqrt(2) * SEM (Weir, J Strength Cond
  Res 19(1) 2005 for the SEM; Lexell & Downham, Am J Phys Med Rehabil 84(9) 2005 and Haley &
  Fragala-Pinkham, Phys Ther 86(5) 2006 for the MDC). The SEM is that of the *session value*
  (the median over the session's unassisted trials) between sessions, in two parts combined in
  quadrature: the within-session sampling error, the RMS over sessions of the bootstrap SE of
  the session median (``summary.bootstrap_se``; the older split-half SEM when absent), and the
  day-to-day variability, from the successive differences d of the session values:
  SEM_succ = sqrt(mean(d^2)) / sqrt(2) (von Neumann's MSSD; a steady trend of b per session adds
  only b^2/2 to SEM^2, so real progress barely widens it). SEM^2 = SE_within^2 +
  max(0, SEM_succ^2 - SE_within^2). The session being judged (the last) is left out of the
  estimate when 3 sessions precede it. With few sessions the SEM is itself uncertain, so z is
  the two-sided 95 % Student t quantile with the MSSD's equivalent degrees of freedom
  nu = 2 (n - 1)^2 / (3 n - 4) (Hopkins, Sports Med 30(1) 2000: t, not 1.96, for small
  samples). Fewer than 3 sessions with a value give no day-to-day estimate: no MDC95 then (nan),
  and no change is called significant. A change between two sessions is "significant" only
  when it exceeds MDC95.
- Alerts: ``missed_days`` (fewer sessions than prescribed since the first session),
  ``decline_beyond_mdc`` (the last session worse than the mean of the previous three by more than
  the MDC), ``rising_assistance`` (the help trending up: the sessions' mean
  ``scores.ASSISTANCE_GRADE`` of their trials, 0 none to 2 the robot moves the hand, with
  Spearman rho > 0.5, p < 0.05, and a positive Theil-Sen slope), ``no_movement`` (a session
  in which the hand made no reach in half or more of its unassisted point-to-point trials:
  those have no score, so the session's score alone would not show it), ``safety_events``
  (safety, e-stop, fault or spasm events).
"""

from __future__ import annotations

import datetime as _dt
import math
import warnings
from typing import Any

import numpy as np
from scipy import stats

from rehabdata.analysis.metrics import finite_or_none
from rehabdata.analysis.scores import SCORED
from rehabdata.config import PatientConfig
from rehabdata.recorders.manifest import as_utc, parse_utc

MDC_Z = 1.96
#: a session in which the hand made a reach in this share of its unassisted point-to-point
#: trials or fewer gets a ``no_movement`` alert (such trials have no score: the session's score is
#: the median of the others, or none, and would hide that the patient could not reach)
NO_MOVEMENT_FRACTION = 0.5
TREND_METRICS = (*SCORED, "score")
#: +1 if a larger value is worse
WORSE = {**{k: s for k, (_, s) in SCORED.items()}, "score": +1}


#: up to this many points the p-value of Spearman's rho is exact (all n! orderings)
EXACT_SPEARMAN_N = 7


def _spearman(x, y, p_value: bool = True) -> tuple[float, float]:
    """Spearman's rho and its two-sided p-value; NaN for a constant series (no trend to rank),
    without scipy's ConstantInputWarning on stderr (the figures say it: NaN, no trend).

    Up to :data:`EXACT_SPEARMAN_N` points the p-value is exact: the share of the n!
    orderings of ``y``'s ranks whose |rho| is at least the one seen. scipy's is the
    t approximation, which for a perfect ranking of 3 or 4 sessions says p = 0, where the
    exact p is 1/3 and 1/12 (2 of the 3! and of the 4! orderings rank perfectly)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", stats.ConstantInputWarning)
        r = stats.spearmanr(x, y)
    rho, p = float(r[0]), float(r[1])
    n = len(x)
    if p_value and math.isfinite(rho) and n <= EXACT_SPEARMAN_N:  # (else scipy's, or unused)
        rx = stats.rankdata(x) - (n + 1) / 2
        ry = stats.rankdata(y) - (n + 1) / 2
        den = math.sqrt(float(rx @ rx) * float(ry @ ry))

        def rho_of(r, axis=-1):  # (ranks in, Pearson's r of the ranks out)
            return np.moveaxis(r, axis, -1) @ rx / den

        res = stats.permutation_test(
            (ry,), rho_of, permutation_type="pairings", vectorized=True,
            n_resamples=math.factorial(n),  # (as many as there are orderings: exact)
        )  # fmt: skip
        p = float(res.pvalue)
    return rho, p


def theil_sen(y) -> tuple[float, float]:
    """Theil-Sen slope per step and Spearman rho of ``y`` against 0..n-1 (nan below 3 points)."""
    y = np.asarray(y, float)
    x = np.arange(y.size, dtype=float)
    ok = np.isfinite(y)
    if ok.sum() < 3:
        return float("nan"), float("nan")
    slope = stats.theilslopes(y[ok], x[ok])[0]
    return float(slope), _spearman(x[ok], y[ok], p_value=False)[0]


def sem_split_half(a, b) -> float:
    """Test-retest SEM of a full-session value from per-session half values (module doc)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    d = d[np.isfinite(d)]
    if d.size < 2:
        return float("nan")
    return float(np.std(d, ddof=1) / 2.0)


def sem_day_to_day(values, method: str = "mssd") -> float:
    """Between-session test-retest SEM of a session value from successive sessions.

    With d_i = y_{i+1} - y_i the differences of consecutive sessions, a stable patient has
    Var(d) = 2 SEM^2 (Weir 2005: SEM = SD(d)/sqrt(2) for a test-retest pair), so
    SEM = SD(d)/sqrt(2) with SD(d) from ``method``:

    - ``"mssd"`` (default): sqrt(mean(d^2)), the von Neumann mean square successive difference
      (von Neumann et al., Ann Math Stat 12, 1941); a steady trend of b per session adds only
      b^2/2 to SEM^2, so real progress barely inflates it;
    - ``"mad"``: 1.4826 * median(|d - median(d)|), robust to an outlying session, but with
      about a third of the efficiency (a much wider MDC for 10-20 sessions).

    nan below 3 finite sessions (2 differences).
    """
    y = np.asarray(values, float)
    y = y[np.isfinite(y)]
    if y.size < 3:
        return float("nan")
    d = np.diff(y)
    if method == "mssd":
        sd = math.sqrt(float(np.mean(d**2)))
    elif method == "mad":
        sd = 1.4826 * float(np.median(np.abs(d - np.median(d))))
    else:
        raise ValueError(f"unknown method {method!r}")
    return sd / math.sqrt(2.0)


def sem_test_retest(values, within_se=None, halves=None, method: str = "mssd") -> float:
    """Test-retest SEM of a session value (module doc): the within-session sampling error
    (RMS over sessions of the bootstrap SE of the session median, or the split-half SEM when no
    bootstrap SE is stored) combined in quadrature with the day-to-day component,
    SEM^2 = SE_within^2 + max(0, SEM_succ^2 - SE_within^2) = max(SE_within, SEM_succ)^2,
    SEM_succ from :func:`sem_day_to_day`. nan if neither part can be estimated."""
    within = float("nan")
    if within_se is not None:
        w = np.asarray(within_se, float)
        w = w[np.isfinite(w)]
        if w.size:
            within = math.sqrt(float(np.mean(w**2)))
    if not math.isfinite(within) and halves is not None:
        within = sem_split_half(*halves)
    succ = sem_day_to_day(values, method)
    parts = [x for x in (within, succ) if math.isfinite(x)]
    if not parts:
        return float("nan")
    day2 = max(0.0, succ**2 - within**2) if len(parts) == 2 else 0.0
    w = within if math.isfinite(within) else 0.0
    return math.sqrt(w**2 + day2) if math.isfinite(within) else succ


def successive_df(n_sessions: int) -> float:
    """Equivalent chi-square degrees of freedom of the MSSD variance estimate from n sessions:
    nu = 2 (n - 1)^2 / (3 n - 4) (from Var(sum d^2) = (12 n - 16) sigma^4 for independent
    normal session values); inf below 3 sessions (no day-to-day estimate: there
    :func:`session_mdc` gives no MDC)."""
    n = int(n_sessions)
    return 2.0 * (n - 1) ** 2 / (3 * n - 4) if n >= 3 else math.inf


def mdc95(sem: float, df: float = math.inf) -> float:
    """MDC95 = z * sqrt(2) * SEM, z = 1.96, or the two-sided 95 % Student t quantile with
    ``df`` degrees of freedom when the SEM comes from few sessions (the MDC is then a 95 %
    prediction bound for the difference of two new sessions; Hopkins, Sports Med 30(1) 2000)."""
    z = MDC_Z if not math.isfinite(df) else float(stats.t.ppf(0.975, df))
    return z * math.sqrt(2.0) * sem


def session_mdc(values, within_se=None, halves=None) -> tuple[float, float]:
    """(SEM, MDC95) of a patient's session values in time order (module doc).

    The last session with a value is left out of the estimate when at least 3 sessions with
    one precede it, so a real sudden change does not widen its own threshold; the MDC uses
    the t quantile for the sessions used (:func:`successive_df`)."""
    y = np.asarray(values, float)
    se = None if within_se is None else np.asarray(within_se, float)
    # the session judged is the last with a value (a last session with none, say of assisted
    # trials only, judges nothing: left out, it would leave the one judged in its own MDC)
    fin = np.flatnonzero(np.isfinite(y))
    if fin.size > 3:
        keep = np.ones(y.size, bool)
        keep[fin[-1]] = False
        y = y[keep]
        se = None if se is None or se.size != keep.size else se[keep]
        if halves is not None and all(len(h) == keep.size for h in halves):
            halves = tuple(np.asarray(h, float)[keep] for h in halves)
    sem = sem_test_retest(y, se, halves)
    n = int(np.isfinite(y).sum())
    if n < 3:  # no day-to-day estimate yet: the within-session error alone called 15-21 %
        return sem, float("nan")  # of a stable patient's changes real
    return sem, mdc95(sem, successive_df(n))


def significant_pairs(values, mdc: float) -> tuple[int, int]:
    """(number of session pairs whose difference exceeds the MDC, number of pairs)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if v.size < 2 or not math.isfinite(mdc):
        return 0, 0
    d = np.abs(v[:, None] - v[None, :])[np.triu_indices(v.size, 1)]
    return int(np.sum(d > mdc)), int(d.size)


def _parse(ts: str | None) -> _dt.datetime | None:
    if not ts:
        return None
    try:
        return parse_utc(ts)
    except ValueError:
        return None


def progress_from_tables(
    sessions: list[dict],
    values: dict[str, list[float]],
    halves: dict[str, tuple[list[float], list[float]]],
    *,
    within_se: dict[str, list[float]] | None = None,
    prescription: PatientConfig | None = None,
    today: _dt.datetime | None = None,
) -> dict[str, Any]:
    """Trends, MDC and alerts from per-session values (sessions in time order)."""
    p = prescription or PatientConfig()
    trends: dict[str, Any] = {}
    alerts: list[dict[str, Any]] = []
    for k in TREND_METRICS:
        y = np.asarray(values.get(k, []), float)
        if y.size == 0:
            continue
        slope, rho = theil_sen(y)
        pv = float("nan")
        if np.isfinite(y).sum() >= 3:
            ok = np.isfinite(y)
            pv = _spearman(np.arange(y.size)[ok], y[ok])[1]
        sem, mdc = session_mdc(y, (within_se or {}).get(k), halves.get(k))
        fin = y[np.isfinite(y)]
        first = float(fin[0]) if fin.size else float("nan")
        last = float(fin[-1]) if fin.size else float("nan")
        change = last - first
        sig = bool(math.isfinite(mdc) and abs(change) > mdc)
        better = None if not sig else bool(WORSE[k] * change < 0)
        trends[k] = {
            "n": int(fin.size),
            "slope_per_session": slope,
            "spearman_rho": rho,
            "p_value": pv,
            "sem": sem,
            "mdc95": mdc,
            "first": first,
            "last": last,
            "change": change,
            "significant": sig,
            "better": better,
        }
        if fin.size >= 2 and math.isfinite(mdc):
            prev = float(np.mean(fin[-4:-1]))
            if WORSE[k] * (fin[-1] - prev) > mdc:
                alerts.append(
                    {
                        "kind": "decline_beyond_mdc",
                        "severity": "warning",
                        "metric": k,
                        "message": f"{k} worse by {abs(fin[-1] - prev):.3g} (MDC95 {mdc:.3g}) "
                        "than the mean of the previous sessions",
                        # the session judged: the last with a value of this metric
                        "session_id": (
                            sessions[int(np.flatnonzero(np.isfinite(y))[-1])]["session_id"]
                            if len(sessions) == y.size
                            else None
                        ),
                    }
                )
    # dose
    starts = [_parse(s.get("started_at")) for s in sessions]
    starts = [s for s in starts if s is not None]
    today = as_utc(today) if today is not None else _dt.datetime.now(_dt.UTC)
    dose: dict[str, Any] = {
        "sessions": len(sessions),
        "prescribed_sessions_per_week": p.sessions_per_week,
        "prescribed_minutes_per_session": p.minutes_per_session,
    }
    mins = [s.get("active_minutes") for s in sessions if s.get("active_minutes") is not None]
    dose["mean_active_minutes"] = float(np.mean(mins)) if mins else float("nan")
    dose["total_repetitions"] = int(sum(s.get("repetitions") or 0 for s in sessions))
    if starts:
        weeks = max((today - min(starts)).total_seconds() / (7 * 86400), 1 / 7)
        expected = weeks * p.sessions_per_week
        dose["expected_sessions"] = expected
        dose["days_since_last"] = (today - max(starts)).total_seconds() / 86400
        missed = int(math.floor(expected - len(starts)))
        dose["missed_sessions"] = max(0, missed)
        if missed >= 1:
            alerts.append(
                {
                    "kind": "missed_days",
                    "severity": "info" if missed < 3 else "warning",
                    "message": f"{missed} prescribed session(s) missed "
                    f"({len(starts)} done of {expected:.1f} expected; last "
                    f"{dose['days_since_last']:.1f} days ago)",
                    "session_id": None,
                }
            )
    # assistance: the mean grade of help (scores.ASSISTANCE_GRADE), not the level number, which
    # rises as a patient moves on from guided to free movement
    lv = np.array([s.get("mean_assistance") for s in sessions], float)  # (None: NaN)
    if np.isfinite(lv).sum() >= 3 and np.nanstd(lv) > 0:
        slope, rho = theil_sen(lv)
        ok = np.isfinite(lv)
        pv = _spearman(np.arange(lv.size)[ok], lv[ok])[1]
        if slope > 0 and rho > 0.5 and pv < 0.05:
            alerts.append(
                {
                    "kind": "rising_assistance",
                    "severity": "warning",
                    "message": f"assistance rising ({slope:+.2f} grade/session on 0 none to "
                    f"2 the robot moves the hand, rho {rho:.2f})",
                    "session_id": sessions[-1]["session_id"],
                }
            )
    for s in sessions:
        mf = s.get("moved_fraction")
        if mf is not None and math.isfinite(mf) and mf <= NO_MOVEMENT_FRACTION:
            alerts.append(
                {
                    "kind": "no_movement",
                    "severity": "warning",
                    "message": f"the hand made no reach in {1 - mf:.0%} of the unassisted "
                    "point-to-point trials",
                    "session_id": s["session_id"],
                }
            )
        if s.get("n_safety_events"):
            alerts.append(
                {
                    "kind": "safety_events",
                    "severity": "warning",
                    "message": f"{s['n_safety_events']} safety event(s) in session",
                    "session_id": s["session_id"],
                }
            )
    return {
        "n_sessions": len(sessions),
        "dose": dose,
        "trends": trends,
        "significant_changes": [k for k, t in trends.items() if t["significant"]],
        "alerts": alerts,
    }


def patient_progress(
    catalog,
    patient_id: str,
    *,
    prescription: PatientConfig | None = None,
    today: _dt.datetime | None = None,
) -> dict[str, Any]:
    """Progress of one patient from the catalog (see module doc and docs/metrics.md)."""
    sessions = [
        s for s in catalog.sessions(patient_id) if s["status"] != "corrupt" and s["analysed"]
    ]
    df = catalog.metrics(patient_id=patient_id)
    df = df[~df["assisted"].astype(bool)]
    order = {s["session_id"]: i for i, s in enumerate(sessions)}
    n = len(sessions)
    values: dict[str, list[float]] = {}
    halves: dict[str, tuple[list[float], list[float]]] = {}
    ses: dict[str, list[float]] = {}
    moved = df[(df["name"] == "moved_fraction") & (df["trial_index"] == -1)]
    moved_of = {sid: v for sid, v in zip(moved["session_id"], moved["value"], strict=True)}
    sessions = [
        dict(s, moved_fraction=finite_or_none(moved_of.get(s["session_id"]))) for s in sessions
    ]
    for k in TREND_METRICS:
        sub = df[df["name"] == k]
        v = np.full(n, np.nan)
        ha, hb, se = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
        for sid, ti, val in zip(sub["session_id"], sub["trial_index"], sub["value"], strict=True):
            i = order.get(sid)
            if i is None:
                continue
            if ti == -1:
                v[i] = val
            elif ti == -2:
                ha[i] = val
            elif ti == -3:
                hb[i] = val
            elif ti == -4:
                se[i] = val
        values[k] = list(v)
        halves[k] = (list(ha), list(hb))
        ses[k] = list(se)
    out = progress_from_tables(
        sessions, values, halves, within_se=ses, prescription=prescription, today=today
    )
    out["patient_id"] = patient_id
    out["sessions"] = [
        {
            k: s.get(k)
            for k in (
                "session_id",
                "started_at",
                "score_unassisted",
                "mean_assist_level",
                "mean_assistance",
                "moved_fraction",
            )
        }  # fmt: skip
        for s in sessions
    ]
    return out
