"""Progress across sessions: trends, minimal detectable change and alerts.

- Trend per metric (unassisted session medians, in session order): Theil-Sen slope per session
  (``scipy.stats.theilslopes``) and Spearman rank correlation with the session number
  (``scipy.stats.spearmanr``).
- Minimal detectable change: MDC95 = 1.96 * sqrt(2) * SEM (Weir, J Strength Cond Res 19(1) 2005;
  Haley & Fragala-Pinkham, Phys Ther 86(5) 2006). The SEM is estimated from test-retest
  repeatability *within* sessions, so real progress between sessions does not inflate it: each
  session gives two repeated measurements of the same state, the medians of its even and of its
  odd trials (``summary.split_half``); with d the differences of the two halves over all of the
  patient's sessions, SD(d)/sqrt(2) is the SEM of a half-session value and the full session
  (twice the trials) has SEM = SD(d)/2. A change between two sessions is "significant" only
  when it exceeds MDC95.
- Alerts: ``missed_days`` (fewer sessions than prescribed since the first session),
  ``decline_beyond_mdc`` (the last session worse than the mean of the previous three by more than
  the MDC), ``rising_assistance`` (assist level trending up: Spearman rho > 0.5, p < 0.05, and a
  positive Theil-Sen slope), ``safety_events`` (safety, e-stop, fault or spasm events).
"""

from __future__ import annotations

import datetime as _dt
import math
from typing import Any

import numpy as np
from rehabdata.analysis.scores import SCORED
from scipy import stats

from rehabdata.config import PatientConfig

MDC_Z = 1.96
TREND_METRICS = (*SCORED, "score")
#: +1 if a larger value is worse
WORSE = {**{k: s for k, (_, s) in SCORED.items()}, "score": +1}


def theil_sen(y) -> tuple[float, float]:
    """Theil-Sen slope per step and Spearman rho of ``y`` against 0..n-1 (nan below 3 points)."""
    y = np.asarray(y, float)
    x = np.arange(y.size, dtype=float)
    ok = np.isfinite(y)
    if ok.sum() < 3:
        return float("nan"), float("nan")
    slope = stats.theilslopes(y[ok], x[ok])[0]
    return float(slope), float(stats.spearmanr(x[ok], y[ok])[0])


def sem_split_half(a, b) -> float:
    """Test-retest SEM of a full-session value from per-session half values (module doc)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    d = d[np.isfinite(d)]
    if d.size < 2:
        return float("nan")
    return float(np.std(d, ddof=1) / 2.0)


def mdc95(sem: float) -> float:
    """MDC95 = 1.96 * sqrt(2) * SEM."""
    return MDC_Z * math.sqrt(2.0) * sem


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
        return _dt.datetime.fromisoformat(ts.replace("Z", "+00:00"))
    except ValueError:
        return None


def progress_from_tables(
    sessions: list[dict],
    values: dict[str, list[float]],
    halves: dict[str, tuple[list[float], list[float]]],
    *,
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
            pv = float(stats.spearmanr(np.arange(y.size)[ok], y[ok])[1])
        a, b = halves.get(k, ([], []))
        sem = sem_split_half(a, b)
        mdc = mdc95(sem)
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
                        "session_id": sessions[-1]["session_id"] if sessions else None,
                    }
                )
    # dose
    starts = [_parse(s.get("started_at")) for s in sessions]
    starts = [s for s in starts if s is not None]
    today = today or _dt.datetime.now(_dt.UTC)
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
    # assistance
    lv = np.array([s.get("mean_assist_level") for s in sessions], float)
    if np.isfinite(lv).sum() >= 3 and np.nanstd(lv) > 0:
        slope, rho = theil_sen(lv)
        ok = np.isfinite(lv)
        pv = float(stats.spearmanr(np.arange(lv.size)[ok], lv[ok])[1])
        if slope > 0 and rho > 0.5 and pv < 0.05:
            alerts.append(
                {
                    "kind": "rising_assistance",
                    "severity": "warning",
                    "message": f"assistance rising ({slope:+.2f} level/session, rho {rho:.2f})",
                    "session_id": sessions[-1]["session_id"],
                }
            )
    for s in sessions:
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
    for k in TREND_METRICS:
        sub = df[df["name"] == k]
        v = np.full(n, np.nan)
        ha, hb = np.full(n, np.nan), np.full(n, np.nan)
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
        values[k] = list(v)
        halves[k] = (list(ha), list(hb))
    out = progress_from_tables(sessions, values, halves, prescription=prescription, today=today)
    out["patient_id"] = patient_id
    out["sessions"] = [
        {k: s[k] for k in ("session_id", "started_at", "score_unassisted", "mean_assist_level")}
        for s in sessions
    ]
    return out
