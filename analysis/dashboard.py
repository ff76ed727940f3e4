"""The therapist dashboard: a static, self-contained, offline web site built from a data folder.

Three page types, every plot drawn by Plotly (its ``plotly.min.js`` is copied from the installed
``plotly`` package into ``assets/``; nothing is fetched from the network):

- ``index.html``, the clinic overview: patients, adherence against the prescription, alerts,
  last session;
- ``patients/<id>.html``: dose per day and per week, metric trends with MDC95 bands (assisted
  and unassisted apart), assistance level and stiffness, workspace area, the therapist's notes;
- ``sessions/<id>.html``: trial table, hand paths over the workspace and the targets, speed
  profiles, force and assistance, events and safety interventions.

Every table is also written as CSV under ``csv/`` and linked from its page.

Two steps with one narrow seam: :func:`collect` reads the catalog, progress and loaders into a
plain JSON-able model (the only input side), and :func:`write_site` renders a model to files.
Tests and the docs can feed :func:`write_site` any model of the same shape.
"""

from __future__ import annotations

import csv
import datetime as dt
import html
import io
import json
import os
import re
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata.analysis.metrics import finite_or_none as _num  # (a stored value)
from rehabdata.config import PatientConfig
from rehabdata.datasets.catalog import start_time
from rehabdata.errors import UserError

ASSETS = Path(__file__).with_name("dashboard_assets")
#: Plot points per second for hand paths and profiles (the recordings are 250 Hz).
PLOT_RATE_HZ = 50
#: Okabe-Ito colour-blind-safe palette.
PALETTE = {
    "blue": "#0072B2",
    "orange": "#E69F00",
    "green": "#009E73",
    "vermillion": "#D55E00",
    "sky": "#56B4E9",
    "purple": "#CC79A7",
    "yellow": "#F0E442",
    "black": "#000000",
    "grey": "#999999",
}
CYCLE = ["#0072B2", "#E69F00", "#009E73", "#D55E00", "#56B4E9", "#CC79A7", "#000000"]

#: Metrics shown as trends on the patient page: (name, plain label, unit, scale to display).
TREND_METRICS: tuple[tuple[str, str, str, float], ...] = (
    ("score", "Task score (0 is best)", "", 1.0),
    ("movement_time", "Movement time", "s", 1.0),
    ("sparc", "Smoothness (SPARC, closer to -1.4 is smoother)", "", 1.0),
    ("path_length_ratio", "Path length ratio (1 is a straight line)", "", 1.0),
    ("endpoint_error", "Endpoint error", "mm", 1000.0),
    (
        "max_perpendicular_deviation",
        "Largest sideways deviation from a straight line",
        "mm",
        1000.0,
    ),
)
SAFETY_KINDS = ("SAFETY", "ESTOP", "FAULT", "SPASM")


class DashboardError(UserError):
    """The dashboard cannot be built or served (bad data folder, busy port)."""


# --- input side: catalog, progress, loaders -> model ---------------------------------------------


def _date(ts: str | None) -> str:
    return (ts or "")[:10]


def _decimate(n: int, rate_hz: float) -> slice:
    return slice(None, None, max(1, int(round(rate_hz / PLOT_RATE_HZ))))


def _prescription(cat, sessions: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Sessions per week and minutes per session from the newest session's plan, else defaults."""
    default = PatientConfig()
    pres = {
        "sessions_per_week": float(default.sessions_per_week),
        "minutes_per_session": float(default.minutes_per_session),
    }
    for s in reversed(sessions):
        try:
            m = json.loads((Path(s["path"]) / "manifest.json").read_text())
        except (OSError, ValueError, KeyError, TypeError):
            continue
        p = (m.get("plan") or {}).get("prescription") or {}
        for k in pres:
            if _num(p.get(k)) is not None:
                pres[k] = float(p[k])
        break
    return pres


def _workspace_of(meta: Mapping[str, Any]) -> list:
    """The outline of the workspace of the robot a session was recorded with (its manifest's
    config: a serial arm's session got the five-bar's outline)."""
    from rehabdata.analysis.replay import session_config, workspace_boundary
    from rehabdata.kinematics import robot_from_config

    cfg = meta.get("config")
    # (the manifest's robot table as the key: parsing a whole config costs 5 ms a session)
    key = json.dumps(
        [cfg.get("robot") if isinstance(cfg, Mapping) else None, meta.get("robot"),
         meta.get("robot_type")],
        sort_keys=True, default=str,
    )  # fmt: skip
    if key not in _WORKSPACES:
        robot = robot_from_config(session_config(meta).robot)
        _WORKSPACES[key] = workspace_boundary(robot).round(4).tolist()
    return _WORKSPACES[key]


_WORKSPACES: dict[str, list] = {}  # what a session says of its robot (JSON) -> the outline


def session_detail(session: Mapping[str, Any], cat) -> dict[str, Any]:
    """The session page's data: trials, decimated hand paths and speed profiles, forces, events."""
    from rehabdata.datasets.loaders import load_session

    s = load_session(session["path"])
    robot_boundary = _workspace_of(s.meta)
    fr = s.frames
    fs = _num(s.meta.get("fs")) or 250.0  # nan for a session cut off before two frames
    t_ns = fr["t_ns_ns"].to_numpy()
    t = (t_ns - t_ns[0]) * 1e-9 if len(t_ns) else t_ns
    trial = fr["trial_index"].to_numpy()
    hx, hy = fr["hand_pos_x_m"].to_numpy(), fr["hand_pos_y_m"].to_numpy()
    sp = np.hypot(fr["hand_vel_x_m_per_s"].to_numpy(), fr["hand_vel_y_m_per_s"].to_numpy())
    dec = _decimate(len(t), fs)
    paths, speeds, targets = [], [], []
    for k in sorted({int(v) for v in trial if v >= 0}):
        idx = np.flatnonzero(trial == k)[dec]
        paths.append({"trial": k, "x": hx[idx].tolist(), "y": hy[idx].tolist()})
        speeds.append(
            {"trial": k, "t": (t[idx] - t[idx[0]]).round(4).tolist(), "v": sp[idx].tolist()}
        )
        last = np.flatnonzero(trial == k)[-1]
        targets.append(
            {
                "trial": k,
                "x": float(fr["target_pos_x_m"].iloc[last]),
                "y": float(fr["target_pos_y_m"].iloc[last]),
            }
        )
    fi = np.hypot(fr["interaction_force_x_N"].to_numpy(), fr["interaction_force_y_N"].to_numpy())
    fc = np.hypot(fr["handle_force_cmd_x_N"].to_numpy(), fr["handle_force_cmd_y_N"].to_numpy())
    from rehabdata.analysis.scores import patient_force_measured

    force = {
        "t": t[dec].round(4).tolist(),
        # (None on a robot without a force sensor: its frames hold 0, not the patient's force)
        "patient": fi[dec].tolist() if patient_force_measured(s.meta) else None,
        "robot": fc[dec].tolist(),
        "assist": fr["assist_level"].to_numpy()[dec].astype(float).tolist(),
        "stiffness": fr["stiffness_N_per_m"].to_numpy()[dec].astype(float).tolist(),
    }
    from rehabdata.analysis.metrics import workspace_area

    in_trial = trial >= 0
    level = fr["assist_level"].to_numpy()
    k = fr["stiffness_N_per_m"].to_numpy()[in_trial & (level > 0)]
    try:
        area = workspace_area(np.c_[hx[in_trial], hy[in_trial]]) * 1e4
    except Exception:  # fewer than three distinct points
        area = None
    events = []
    t0 = int(t_ns[0]) if len(t_ns) else 0
    for e in cat.events(session["session_id"]):
        events.append(
            {
                "time_s": round((int(e["t_ns"]) - t0) * 1e-9, 3),
                "kind": e["kind"],
                "trial": e["trial_index"],
                "message": e.get("message") or "",
                "safety": e["kind"] in SAFETY_KINDS,
            }
        )
    trials = []
    for tr in cat.trials(session["session_id"]):
        m = tr.get("metrics") or {}
        trials.append(
            {
                "trial": tr["trial_index"],
                "start_s": _num(tr.get("t_start_s")),
                "duration_s": _num(tr.get("duration_s")),
                "assisted": bool(tr.get("assisted")),
                "assist_level": tr.get("assist_level"),
                # (None where the session's events gave no result: shown as unknown, not no)
                "success": None if _num(tr.get("success")) is None else bool(tr["success"]),
                "movement_time_s": _num(m.get("movement_time")),
                "peak_speed_m_per_s": _num(m.get("peak_speed")),
                "path_length_ratio": _num(m.get("path_length_ratio")),
                "endpoint_error_mm": None
                if _num(m.get("endpoint_error")) is None
                else 1000 * float(m["endpoint_error"]),
                "sparc": _num(m.get("sparc")),
                "score": _num(tr.get("score")),
            }
        )
    return {
        "session_id": session["session_id"],
        "patient_id": session["patient_id"],
        "started_at": session.get("started_at"),
        "duration_s": _num(session.get("duration_s")),
        "n_frames": int(len(t)),
        "fs": fs,
        "trials": trials,
        "paths": paths,
        "targets": targets,
        "speeds": speeds,
        "force": force,
        "events": events,
        "workspace": robot_boundary,
        "mean_stiffness_N_per_m": float(np.mean(k)) if len(k) else 0.0,
        "workspace_area_cm2": _num(area),
    }


def _trends(cat, patient_id: str, sessions: list[dict], progress: Mapping) -> dict[str, Any]:
    """Session values per metric, unassisted and assisted apart, with the MDC95 (progress)."""
    df = cat.metrics(patient_id=patient_id)
    df = df[df["trial_index"] == -1]
    when = {s["session_id"]: s["started_at"] for s in sessions}
    out = {}
    for name, label, unit, scale in TREND_METRICS:
        sub = df[df["name"] == name]
        series = {}
        for assisted in (False, True):
            part = sub[sub["assisted"].astype(bool) == assisted]
            pts = sorted(  # (in time, not text, order: a start with an offset)
                (
                    (when[sid], float(v) * scale)
                    for sid, v in zip(part["session_id"], part["value"], strict=True)
                    if sid in when and _num(v) is not None
                ),
                key=lambda p: start_time(p[0]),
            )
            series["assisted" if assisted else "unassisted"] = {
                "date": [p[0] for p in pts],
                "value": [p[1] for p in pts],
            }
        tr = (progress.get("trends") or {}).get(name) or {}
        mdc = _num(tr.get("mdc95"))
        out[name] = {
            "label": label,
            "unit": unit,
            "mdc95": None if mdc is None else mdc * scale,
            "significant": bool(tr.get("significant")),
            "better": tr.get("better"),
            **series,
        }
    return out


def _dose(sessions: list[dict], prescription: Mapping[str, float]) -> dict[str, Any]:
    by_day: dict[str, float] = {}
    by_week: dict[str, int] = {}
    for s in sessions:
        d = _date(s["started_at"])
        if not d:
            continue
        by_day[d] = by_day.get(d, 0.0) + float(_num(s.get("active_minutes")) or 0.0)
        y, w, _ = dt.date.fromisoformat(d).isocalendar()
        key = f"{y}-W{w:02d}"
        by_week[key] = by_week.get(key, 0) + 1
    return {
        "days": sorted(by_day),
        "minutes": [by_day[d] for d in sorted(by_day)],
        "weeks": sorted(by_week),
        "sessions": [by_week[w] for w in sorted(by_week)],
        "prescribed_minutes": prescription["minutes_per_session"],
        "prescribed_sessions": prescription["sessions_per_week"],
    }


def collect(
    data_dir: str | Path,
    *,
    catalog: str | Path | None = None,
    today: dt.datetime | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Index ``data_dir`` into the catalog and gather everything the site shows (a JSON model).

    The catalog defaults to ``<data_dir>/catalog.sqlite``; ``today`` (UTC) sets the reference day
    for adherence and missed-day alerts (default: now).
    """
    from rehabdata.analysis.progress import patient_progress
    from rehabdata.datasets.catalog import Catalog

    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DashboardError(f"{data_dir}: no such data folder")
    today = today or dt.datetime.now(dt.UTC)
    cat = Catalog(catalog or data_dir)
    report = cat.index(data_dir, progress=progress)
    patients_out, details = [], []
    for p in cat.patients():
        pid = p["patient_id"]
        sessions = [s for s in cat.sessions(pid) if s["status"] != "corrupt"]
        pres = _prescription(cat, sessions)
        pcfg = PatientConfig(
            patient_id=pid,
            sessions_per_week=int(round(pres["sessions_per_week"])),
            minutes_per_session=pres["minutes_per_session"],
        )
        prog = patient_progress(cat, pid, prescription=pcfg, today=today)
        last = sessions[-1] if sessions else None
        week_ago = (today - dt.timedelta(days=7)).isoformat()
        recent = [s for s in sessions if (s["started_at"] or "") >= week_ago]
        sess_rows = []
        for s in sessions:
            sess_rows.append(
                {
                    "session_id": s["session_id"],
                    "date": s["started_at"],
                    "status": s["status"],
                    "duration_min": (_num(s.get("duration_s")) or 0.0) / 60,
                    "active_minutes": _num(s.get("active_minutes")),
                    "repetitions": s.get("repetitions"),
                    "mean_assistance": _num(s.get("mean_assistance")),
                    "mean_assist_level": _num(s.get("mean_assist_level")),
                    "safety_events": s.get("n_safety_events", 0),
                    "score_unassisted": _num(s.get("score_unassisted")),
                    "score_assisted": _num(s.get("score_assisted")),
                }
            )
            if s["status"] in ("complete", "recovered", "interrupted"):
                details.append(session_detail(s, cat))
        by_id = {d["session_id"]: d for d in details}
        for row in sess_rows:
            d = by_id.get(row["session_id"], {})
            row["mean_stiffness_N_per_m"] = d.get("mean_stiffness_N_per_m")
            row["workspace_area_cm2"] = d.get("workspace_area_cm2")
        patients_out.append(
            {
                "patient_id": pid,
                "n_sessions": len(sessions),
                "last_session": last["started_at"] if last else None,
                "last_session_id": last["session_id"] if last else None,
                "prescription": pres,
                "sessions_last_7_days": len(recent),
                "mean_active_minutes": _num((prog.get("dose") or {}).get("mean_active_minutes")),
                "alerts": [{**a, "patient_id": pid} for a in prog.get("alerts", [])],
                "significant_changes": prog.get("significant_changes", []),
                "sessions": sess_rows,
                "dose": _dose(sessions, pres),
                "trends": _trends(cat, pid, sessions, prog),
                "notes": [
                    {k: n.get(k) for k in ("created_at", "author", "session_id", "text")}
                    for n in cat.notes(pid)
                ],
            }
        )
    cat.close()
    return {
        "generated_utc": today.isoformat(timespec="seconds"),
        "data_dir": str(data_dir),
        "index_report": {
            "failed": report.get("failed", []),
            "interrupted": report.get("interrupted", []),
        },
        "patients": patients_out,
        "sessions": details,
    }


# --- output side: model -> files ----------------------------------------------------------------


def _e(x: Any) -> str:
    return html.escape("" if x is None else str(x))


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(columns)
    for r in rows:
        w.writerow(["" if r.get(c) is None else r.get(c) for c in columns])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(buf.getvalue(), encoding="utf-8")


def _table(
    rows: Sequence[Mapping[str, Any]],
    columns: Sequence[tuple[str, str]],
    *,
    caption: str,
    csv_href: str,
    links: Mapping[str, str] | None = None,
    table_id: str = "",
) -> str:
    """An accessible HTML table (caption, scoped headers) with its CSV link."""
    links = links or {}
    head = "".join(f'<th scope="col">{_e(label)}</th>' for _k, label in columns)
    body = []
    for r in rows:
        cells = []
        for i, (k, _label) in enumerate(columns):
            v = _fmt(r.get(k))
            if k in links and r.get(k) is not None:
                v = f'<a href="{_e(links[k].format(**r))}">{_e(v)}</a>'
            else:
                v = _e(v)
            cells.append(f'<th scope="row">{v}</th>' if i == 0 else f"<td>{v}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    tid = f' id="{table_id}"' if table_id else ""
    return (
        f'<div class="table-wrap"><table{tid}><caption>{_e(caption)} '
        f'<a class="csv" href="{_e(csv_href)}" download>Download CSV</a></caption>'
        f"<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div>"
    )


def _figure(fig_id: str, title: str, description: str, data: list, layout: dict) -> str:
    """A plot container: Plotly draws it from the JSON next to it (assets/dashboard.js)."""
    layout = {
        "title": {"text": title},
        "font": {"size": 16},
        "colorway": CYCLE,
        "margin": {"t": 60, "l": 70, "r": 20, "b": 60},
        **layout,
    }
    spec = json.dumps({"data": data, "layout": layout}, allow_nan=False, default=str)
    spec = spec.replace("</", "<\\/")
    return (
        f'<figure class="plot-figure"><div class="plot" id="{fig_id}" role="img" '
        f'aria-label="{_e(title)}: {_e(description)}" tabindex="0"></div>'
        f"<figcaption>{_e(description)}</figcaption>"
        f'<script type="application/json" data-plot="{fig_id}">{spec}</script></figure>'
    )


def _axis(title: str, **kw: Any) -> dict:
    return {"title": {"text": title}, "automargin": True, **kw}


def _page(title: str, body: str, *, depth: int, crumbs: Sequence[tuple[str, str]] = ()) -> str:
    up = "../" * depth
    nav = " &rsaquo; ".join(
        [f'<a href="{up}index.html">Clinic overview</a>']
        + [f'<a href="{up}{_e(h)}">{_e(t)}</a>' if h else _e(t) for t, h in crumbs]
    )
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(title)} · rehabdata</title>
<link rel="icon" href="data:,">
<link rel="stylesheet" href="{up}assets/dashboard.css">
<script src="{up}assets/plotly.min.js"></script>
<script src="{up}assets/dashboard.js" defer></script>
</head>
<body>
<a class="skip" href="#main">Skip to content</a>
<header><nav aria-label="Breadcrumb">{nav}</nav></header>
<main id="main" tabindex="-1">
<h1>{_e(title)}</h1>
{body}
</main>
<footer>rehabdata dashboard · works offline · all times UTC</footer>
</body>
</html>
"""


def _alert_list(alerts: Sequence[Mapping[str, Any]], depth: int, show_patient: bool) -> str:
    if not alerts:
        return '<p class="ok">No alerts.</p>'
    up = "../" * depth
    items = []
    for a in alerts:
        who = (
            f'<a href="{up}patients/{_e(a["patient_id"])}.html">{_e(a["patient_id"])}</a>: '
            if show_patient
            else ""
        )
        sev = _e(a.get("severity") or "warning")
        items.append(
            f'<li class="alert alert-{sev}" role="listitem"><strong>{sev.upper()}</strong> '
            f"{who}{_e(a.get('message'))}</li>"
        )
    return f'<ul class="alerts" aria-label="Alerts">{"".join(items)}</ul>'


PATIENT_COLUMNS = (
    ("patient_id", "Patient"),
    ("n_sessions", "Sessions"),
    ("sessions_last_7_days", "Sessions in the last 7 days"),
    ("prescribed_sessions_per_week", "Prescribed sessions per week"),
    ("mean_active_minutes", "Mean active minutes per session"),
    ("prescribed_minutes_per_session", "Prescribed minutes per session"),
    ("adherence_pct", "Adherence (%)"),
    ("n_alerts", "Alerts"),
    ("last_session", "Last session"),
)
SESSION_COLUMNS = (
    ("session_id", "Session"),
    ("date", "Date (UTC)"),
    ("status", "Status"),
    ("duration_min", "Duration (min)"),
    ("active_minutes", "Active movement (min)"),
    ("repetitions", "Repetitions"),
    ("mean_assistance", "Mean assistance (0-2)"),
    ("mean_assist_level", "Mean level number"),
    ("mean_stiffness_N_per_m", "Mean stiffness (N/m)"),
    ("workspace_area_cm2", "Workspace area (cm²)"),
    ("safety_events", "Safety events"),
    ("score_unassisted", "Score unassisted (0 best)"),
    ("score_assisted", "Score assisted (0 best)"),
)
TRIAL_COLUMNS = (
    ("trial", "Trial"),
    ("start_s", "Start (s)"),
    ("duration_s", "Duration (s)"),
    ("assisted", "Assisted"),
    ("assist_level", "Assistance level"),
    ("success", "Success"),
    ("movement_time_s", "Movement time (s)"),
    ("peak_speed_m_per_s", "Peak speed (m/s)"),
    ("path_length_ratio", "Path length ratio"),
    ("endpoint_error_mm", "Endpoint error (mm)"),
    ("sparc", "Smoothness (SPARC)"),
    ("score", "Score (0 best)"),
)
EVENT_COLUMNS = (
    ("time_s", "Time (s)"),
    ("kind", "Event"),
    ("trial", "Trial"),
    ("message", "What happened"),
)
NOTE_COLUMNS = (
    ("created_at", "Date"),
    ("author", "Author"),
    ("session_id", "Session"),
    ("text", "Note"),
)


def _patient_row(p: Mapping[str, Any]) -> dict[str, Any]:
    pres = p["prescription"]
    adherence = None
    if pres["sessions_per_week"] > 0:
        adherence = 100.0 * p["sessions_last_7_days"] / pres["sessions_per_week"]
    return {
        "patient_id": p["patient_id"],
        "n_sessions": p["n_sessions"],
        "sessions_last_7_days": p["sessions_last_7_days"],
        "prescribed_sessions_per_week": pres["sessions_per_week"],
        "mean_active_minutes": p.get("mean_active_minutes"),
        "prescribed_minutes_per_session": pres["minutes_per_session"],
        "adherence_pct": adherence,
        "n_alerts": len(p["alerts"]),
        "last_session": p["last_session"],
        "last_session_id": p.get("last_session_id"),
    }


def render_index(model: Mapping[str, Any], out: Path) -> None:
    rows = [_patient_row(p) for p in model["patients"]]
    alerts = [a for p in model["patients"] for a in p["alerts"]]
    write_csv(out / "csv" / "patients.csv", rows, [k for k, _ in PATIENT_COLUMNS])
    write_csv(
        out / "csv" / "alerts.csv",
        alerts,
        ["patient_id", "kind", "severity", "message", "session_id"],
    )
    adherence = {
        "type": "bar",
        "name": "Sessions in the last 7 days",
        "x": [r["patient_id"] for r in rows],
        "y": [r["sessions_last_7_days"] for r in rows],
        "marker": {"color": PALETTE["blue"]},
    }
    prescribed = {
        "type": "scatter",
        "mode": "markers",
        "name": "Prescribed per week",
        "x": [r["patient_id"] for r in rows],
        "y": [r["prescribed_sessions_per_week"] for r in rows],
        "marker": {
            "color": PALETTE["vermillion"],
            "symbol": "line-ew-open",
            "size": 40,
            "line": {"width": 4},
        },
    }
    last_links = "".join(
        f'<li><a href="sessions/{_e(r["last_session_id"])}.html">Last session of '
        f"{_e(r['patient_id'])} ({_e(_date(r['last_session']))})</a></li>"
        for r in rows
        if r.get("last_session_id")
    )
    body = (
        f'<p class="meta">Built {_e(model["generated_utc"])} from {len(rows)} patients.</p>'
        f'<section aria-labelledby="h-alerts"><h2 id="h-alerts">Alerts</h2>'
        f"{_alert_list(alerts, 0, True)}"
        f'<p><a class="csv" href="csv/alerts.csv" download>Download alerts as CSV</a></p></section>'
        f'<section aria-labelledby="h-patients"><h2 id="h-patients">Patients</h2>'
        + _table(
            rows,
            PATIENT_COLUMNS,
            caption="Patients, adherence against the prescription, last session.",
            csv_href="csv/patients.csv",
            links={"patient_id": "patients/{patient_id}.html"},
            table_id="patients",
        )
        + f'<ul class="links">{last_links}</ul></section>'
        + '<section aria-labelledby="h-adh"><h2 id="h-adh">Adherence</h2>'
        + _figure(
            "fig-adherence",
            "Sessions in the last 7 days against the prescription",
            "Bars: sessions done in the last 7 days; dash: sessions prescribed per week.",
            [adherence, prescribed],
            {"xaxis": _axis("Patient"), "yaxis": _axis("Sessions per week", rangemode="tozero")},
        )
        + "</section>"
    )
    (out / "index.html").write_text(_page("Clinic overview", body, depth=0), encoding="utf-8")


def _trend_figure(name: str, tr: Mapping[str, Any]) -> str:
    unit = f" ({tr['unit']})" if tr["unit"] else ""
    data = []
    un, asd = tr["unassisted"], tr["assisted"]
    mdc = tr.get("mdc95")
    if mdc is not None and un["value"]:
        base = un["value"][0]
        x = [un["date"][0], un["date"][-1]]
        data.append(
            {
                "type": "scatter",
                "mode": "lines",
                "x": x,
                "y": [base + mdc] * 2,
                "line": {"width": 0},
                "showlegend": False,
                "hoverinfo": "skip",
                "name": "MDC95 upper",
            }
        )
        data.append(
            {
                "type": "scatter",
                "mode": "lines",
                "x": x,
                "y": [base - mdc] * 2,
                "fill": "tonexty",
                "fillcolor": "rgba(153,153,153,0.3)",
                "line": {"width": 0},
                "name": "No real change (first session ± MDC95)",
            }
        )
    data.append(
        {
            "type": "scatter",
            "mode": "lines+markers",
            "name": "Without assistance",
            "x": un["date"],
            "y": un["value"],
            "line": {"color": PALETTE["blue"], "width": 3},
            "marker": {"size": 10, "symbol": "circle"},
        }
    )
    data.append(
        {
            "type": "scatter",
            "mode": "lines+markers",
            "name": "With assistance",
            "x": asd["date"],
            "y": asd["value"],
            "line": {"color": PALETTE["orange"], "width": 3, "dash": "dash"},
            "marker": {"size": 10, "symbol": "diamond"},
        }
    )
    verdict = "a real change (beyond MDC95)" if tr.get("significant") else "no real change yet"
    return _figure(
        f"fig-trend-{name}",
        tr["label"],
        f"Session values of {tr['label'].lower()}{unit}, without and with assistance; "
        f"grey band: first unassisted session ± minimal detectable change. Verdict: {verdict}.",
        data,
        {"xaxis": _axis("Session date"), "yaxis": _axis(f"{tr['label']}{unit}")},
    )


def render_patient(p: Mapping[str, Any], out: Path) -> None:
    pid = p["patient_id"]
    sess = p["sessions"]
    write_csv(out / "csv" / f"patient-{pid}-sessions.csv", sess, [k for k, _ in SESSION_COLUMNS])
    write_csv(out / "csv" / f"patient-{pid}-notes.csv", p["notes"], [k for k, _ in NOTE_COLUMNS])
    trend_rows = [
        {
            "metric": name,
            "assisted": key == "assisted",
            "date": d,
            "value": v,
            "mdc95": tr.get("mdc95"),
            "unit": tr["unit"],
        }
        for name, tr in p["trends"].items()
        for key in ("unassisted", "assisted")
        for d, v in zip(tr[key]["date"], tr[key]["value"], strict=True)
    ]
    write_csv(
        out / "csv" / f"patient-{pid}-trends.csv",
        trend_rows,
        ["metric", "assisted", "date", "value", "unit", "mdc95"],
    )
    dose = p["dose"]
    pres = p["prescription"]
    fig_day = _figure(
        "fig-dose-day",
        "Active movement per day",
        "Bars: minutes of active movement each day; line: prescribed minutes per session.",
        [
            {
                "type": "bar",
                "name": "Active minutes",
                "x": dose["days"],
                "y": dose["minutes"],
                "marker": {"color": PALETTE["blue"]},
            },
            {
                "type": "scatter",
                "mode": "lines",
                "name": "Prescribed minutes per session",
                "x": dose["days"],
                "y": [pres["minutes_per_session"]] * len(dose["days"]),
                "line": {"color": PALETTE["vermillion"], "dash": "dash", "width": 3},
            },
        ],
        {"xaxis": _axis("Day"), "yaxis": _axis("Active movement (min)", rangemode="tozero")},
    )
    fig_week = _figure(
        "fig-dose-week",
        "Sessions per week",
        "Bars: sessions done each ISO week; line: sessions prescribed per week.",
        [
            {
                "type": "bar",
                "name": "Sessions",
                "x": dose["weeks"],
                "y": dose["sessions"],
                "marker": {"color": PALETTE["green"]},
            },
            {
                "type": "scatter",
                "mode": "lines",
                "name": "Prescribed sessions per week",
                "x": dose["weeks"],
                "y": [pres["sessions_per_week"]] * len(dose["weeks"]),
                "line": {"color": PALETTE["vermillion"], "dash": "dash", "width": 3},
            },
        ],
        {"xaxis": _axis("Week"), "yaxis": _axis("Sessions", rangemode="tozero")},
    )
    dates = [s["date"] for s in sess]
    fig_assist = _figure(
        "fig-assistance",
        "Assistance and stiffness",
        "Mean assistance per session (per trial 2 when the robot moved the hand, level 1; 1 when "
        "virtual walls guided it, level 2; 0 without help, levels 0, 3 and 4) and the mean "
        "virtual stiffness.",
        [
            {
                "type": "scatter",
                "mode": "lines+markers",
                "name": "Assistance (0 none to 2 most)",
                "x": dates,
                "y": [s["mean_assistance"] for s in sess],
                "line": {"color": PALETTE["orange"], "width": 3},
                "marker": {"size": 10},
            },
            {
                "type": "scatter",
                "mode": "lines+markers",
                "name": "Stiffness (N/m)",
                "x": dates,
                "y": [s.get("mean_stiffness_N_per_m") for s in sess],
                "yaxis": "y2",
                "line": {"color": PALETTE["purple"], "width": 3, "dash": "dot"},
                "marker": {"size": 10, "symbol": "square"},
            },
        ],
        {
            "xaxis": _axis("Session date"),
            "yaxis": _axis("Assistance (0 none to 2 most)", range=[-0.1, 2.1]),
            "yaxis2": _axis("Stiffness (N/m)", overlaying="y", side="right", rangemode="tozero"),
            "legend": {"orientation": "h", "y": -0.25},
        },
    )
    fig_area = _figure(
        "fig-workspace",
        "Workspace area covered",
        "Area of the convex hull of the hand's paths in each session, in cm².",
        [
            {
                "type": "bar",
                "name": "Workspace area (cm²)",
                "x": dates,
                "y": [s.get("workspace_area_cm2") for s in sess],
                "marker": {"color": PALETTE["sky"]},
            }
        ],
        {"xaxis": _axis("Session date"), "yaxis": _axis("Area (cm²)", rangemode="tozero")},
    )
    trends = "".join(_trend_figure(n, tr) for n, tr in p["trends"].items())
    notes = (
        _table(
            p["notes"],
            NOTE_COLUMNS,
            caption="Therapist's notes.",
            csv_href=f"../csv/patient-{pid}-notes.csv",
            table_id="notes",
        )
        if p["notes"]
        else "<p>No notes yet. Add one with <code>rehab catalog note DATA "
        f"{_e(pid)} &quot;text&quot;</code>, then build the dashboard again.</p>"
    )
    body = (
        f'<p class="meta">Prescription: {_fmt(pres["sessions_per_week"])} sessions per week, '
        f"{_fmt(pres['minutes_per_session'])} active minutes each.</p>"
        '<section aria-labelledby="h-alerts"><h2 id="h-alerts">Alerts</h2>'
        f"{_alert_list(p['alerts'], 1, False)}</section>"
        '<section aria-labelledby="h-dose"><h2 id="h-dose">Dose</h2>'
        f'<div class="grid">{fig_day}{fig_week}</div></section>'
        '<section aria-labelledby="h-trends"><h2 id="h-trends">Progress</h2>'
        f'<p><a class="csv" href="../csv/patient-{_e(pid)}-trends.csv" download>'
        f'Download the trends as CSV</a></p><div class="grid">{trends}</div></section>'
        '<section aria-labelledby="h-assist"><h2 id="h-assist">Assistance and workspace</h2>'
        f'<div class="grid">{fig_assist}{fig_area}</div></section>'
        '<section aria-labelledby="h-sessions"><h2 id="h-sessions">Sessions</h2>'
        + _table(
            sess,
            SESSION_COLUMNS,
            caption=f"Sessions of {pid}.",
            csv_href=f"../csv/patient-{pid}-sessions.csv",
            links={"session_id": "../sessions/{session_id}.html"},
            table_id="sessions",
        )
        + '</section><section aria-labelledby="h-notes"><h2 id="h-notes">Notes</h2>'
        + notes
        + "</section>"
    )
    (out / "patients").mkdir(parents=True, exist_ok=True)
    (out / "patients" / f"{pid}.html").write_text(
        _page(f"Patient {pid}", body, depth=1), encoding="utf-8"
    )


def render_session(s: Mapping[str, Any], out: Path) -> None:
    sid, pid = s["session_id"], s["patient_id"]
    write_csv(out / "csv" / f"session-{sid}-trials.csv", s["trials"], [k for k, _ in TRIAL_COLUMNS])
    write_csv(
        out / "csv" / f"session-{sid}-events.csv",
        s["events"],
        [k for k, _ in EVENT_COLUMNS] + ["safety"],
    )
    ws = s["workspace"]
    paths = [
        {
            "type": "scatter",
            "mode": "lines",
            "name": "Reachable workspace",
            "x": [p[0] for p in ws],
            "y": [p[1] for p in ws],
            "line": {"color": PALETTE["grey"], "width": 2},
        }
    ]
    for i, p in enumerate(s["paths"]):
        paths.append(
            {
                "type": "scatter",
                "mode": "lines",
                "name": f"Trial {p['trial']}",
                "x": p["x"],
                "y": p["y"],
                "line": {"color": CYCLE[i % len(CYCLE)], "width": 2},
            }
        )
    paths.append(
        {
            "type": "scatter",
            "mode": "markers",
            "name": "Targets",
            "x": [t["x"] for t in s["targets"]],
            "y": [t["y"] for t in s["targets"]],
            "marker": {
                "color": PALETTE["vermillion"],
                "size": 16,
                "symbol": "circle-open",
                "line": {"width": 3},
            },
        }
    )
    fig_paths = _figure(
        "fig-paths",
        "Hand paths over the robot's workspace",
        "Top view: one line per trial, open circles are the targets, grey the reachable area.",
        paths,
        {
            "xaxis": _axis("Left–right (m)"),
            "yaxis": _axis("Away from the patient (m)", scaleanchor="x", scaleratio=1),
            "height": 560,
        },
    )
    speeds = [
        {
            "type": "scatter",
            "mode": "lines",
            "name": f"Trial {v['trial']}",
            "x": v["t"],
            "y": v["v"],
            "line": {"color": CYCLE[i % len(CYCLE)], "width": 2},
        }
        for i, v in enumerate(s["speeds"])
    ]
    fig_speed = _figure(
        "fig-speed",
        "Hand speed in each trial",
        "Speed of the hand from the start of each trial; one smooth bell is an ideal reach.",
        speeds,
        {"xaxis": _axis("Time from trial start (s)"), "yaxis": _axis("Hand speed (m/s)")},
    )
    f = s["force"]
    patient = [] if f.get("patient") is None else [
        {
            "type": "scatter",
            "mode": "lines",
            "name": "Patient force (N)",
            "x": f["t"],
            "y": f["patient"],
            "line": {"color": PALETTE["blue"], "width": 2},
        }
    ]  # fmt: skip
    fig_force = _figure(
        "fig-force",
        "Force and assistance",
        "Force of the patient on the handle and of the robot, with the assistance level."
        if patient
        else "Force of the robot, with the assistance level. This robot has no force sensor: "
        "the patient's own force on the handle is not measured.",
        [
            *patient,
            {
                "type": "scatter",
                "mode": "lines",
                "name": "Robot force (N)",
                "x": f["t"],
                "y": f["robot"],
                "line": {"color": PALETTE["orange"], "width": 2, "dash": "dash"},
            },
            {
                "type": "scatter",
                "mode": "lines",
                "name": "Assistance level (0-4)",
                "x": f["t"],
                "y": f["assist"],
                "yaxis": "y2",
                "line": {"color": PALETTE["green"], "width": 3, "shape": "hv"},
            },
        ],
        {
            "xaxis": _axis("Time in session (s)"),
            "yaxis": _axis("Force (N)", rangemode="tozero"),
            "yaxis2": _axis(
                "Assistance level (0-4)", overlaying="y", side="right", range=[-0.2, 4.2]
            ),
            "legend": {"orientation": "h", "y": -0.25},
        },
    )
    safety = [e for e in s["events"] if e["safety"]]
    safety_html = (
        _alert_list(
            [
                {
                    "severity": "warning",
                    "message": f"{e['time_s']} s: {e['kind']}: {e['message']}",
                    "patient_id": pid,
                }
                for e in safety
            ],
            1,
            False,
        )
        if safety
        else '<p class="ok">No safety interventions in this session.</p>'
    )
    body = (
        f'<p class="meta">Patient <a href="../patients/{_e(pid)}.html">{_e(pid)}</a> · '
        f"{_e(s['started_at'])} · {_fmt((s['duration_s'] or 0) / 60)} min · "
        f"{len(s['trials'])} trials · {s['n_frames']} frames at {_fmt(s['fs'])} Hz</p>"
        '<section aria-labelledby="h-safety"><h2 id="h-safety">Safety interventions</h2>'
        f"{safety_html}</section>"
        '<section aria-labelledby="h-trials"><h2 id="h-trials">Trials</h2>'
        + _table(
            s["trials"],
            TRIAL_COLUMNS,
            caption="Trials of this session.",
            csv_href=f"../csv/session-{sid}-trials.csv",
            table_id="trials",
        )
        + '</section><section aria-labelledby="h-move"><h2 id="h-move">Movements</h2>'
        + f'<div class="grid">{fig_paths}{fig_speed}</div>{fig_force}</section>'
        + '<section aria-labelledby="h-events"><h2 id="h-events">Events</h2>'
        + _table(
            s["events"],
            EVENT_COLUMNS,
            caption="Everything that happened, in order.",
            csv_href=f"../csv/session-{sid}-events.csv",
            table_id="events",
        )
        + "</section>"
    )
    (out / "sessions").mkdir(parents=True, exist_ok=True)
    (out / "sessions" / f"{sid}.html").write_text(
        _page(f"Session {sid}", body, depth=1, crumbs=[(f"Patient {pid}", f"patients/{pid}.html")]),
        encoding="utf-8",
    )


def copy_assets(out: Path) -> None:
    """The stylesheet, the page script and Plotly's own bundle (from the installed package)."""
    import plotly

    dst = out / "assets"
    dst.mkdir(parents=True, exist_ok=True)
    src = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
    if not src.exists():  # pragma: no cover - a broken plotly install
        raise DashboardError(f"{src}: plotly.min.js is missing from the plotly package")
    shutil.copyfile(src, dst / "plotly.min.js")
    for name in ("dashboard.css", "dashboard.js"):
        shutil.copyfile(ASSETS / name, dst / name)


# --- the output folder: a new or empty one, or a site this module wrote ---------------------------

MODEL_NAME = "model.json"
#: ``model.json``'s ``format``: the mark of a site :func:`write_site` wrote. Beside it,
#: ``site_files`` lists every other file of the site with its SHA-256 (``null`` while a build is
#: under way, for the files it is writing)
SITE_FORMAT = "rehabdata-dashboard-site"
SITE_FORMAT_VERSION = 1
#: the keys of the ``model.json`` of a site written before the mark (its files are taken as the
#: site's by their names, :data:`_SITE_NAME`)
_LEGACY_KEYS = frozenset({"generated_utc", "data_dir", "index_report", "patients", "sessions"})
SITE_DIRS = ("assets", "csv", "patients", "sessions")
ASSET_NAMES = ("plotly.min.js", "dashboard.css", "dashboard.js")
#: every name the site writes a file under (for any model)
_SITE_NAME = re.compile(
    r"index\.html|model\.json|assets/(?:plotly\.min\.js|dashboard\.css|dashboard\.js)"
    r"|csv/(?:patients|alerts)\.csv|csv/patient-[^/]+-(?:sessions|notes|trends)\.csv"
    r"|csv/session-[^/]+-(?:trials|events)\.csv|(?:patients|sessions)/[^/]+\.html"
)


def site_files(model: Mapping[str, Any]) -> list[str]:
    """Every file :func:`write_site` writes for ``model`` (paths relative to the site, sorted)."""
    files = ["index.html", MODEL_NAME, "csv/patients.csv", "csv/alerts.csv"]
    files += [f"assets/{name}" for name in ASSET_NAMES]
    for p in model["patients"]:
        pid = str(p["patient_id"])
        files.append(f"patients/{pid}.html")
        files += [f"csv/patient-{pid}-{t}.csv" for t in ("sessions", "notes", "trends")]
    for s in model["sessions"]:
        sid = str(s["session_id"])
        files.append(f"sessions/{sid}.html")
        files += [f"csv/session-{sid}-{t}.csv" for t in ("trials", "events")]
    for rel in files:
        if not _SITE_NAME.fullmatch(rel) or any(x in ("", ".", "..") for x in rel.split("/")):
            raise DashboardError(f"{rel!r}: a patient or session id that cannot name a page")
    return sorted(set(files))


def _sha256(path: Path) -> str:
    from rehabdata.recorders.manifest import sha256_file

    return sha256_file(path)


def walk_tree(root: Path, rel: str = "") -> Iterable[tuple[str, os.DirEntry]]:
    """Everything under ``root`` (relative POSIX path, entry), sorted; links are not followed
    (what may be removed or written over is judged by its own entry, never a link's target)."""
    with os.scandir(root / rel if rel else root) as it:
        entries = sorted(it, key=lambda e: e.name)
    for e in entries:
        r = f"{rel}/{e.name}" if rel else e.name
        yield r, e
        if e.is_dir(follow_symlinks=False):
            yield from walk_tree(root, r)


def site_record(out: str | Path) -> dict[str, str | None] | None:
    """The files an earlier :func:`write_site` wrote into ``out``, each with its SHA-256 (None
    where it is not known); None when ``out`` holds no site of ours (no ``model.json`` with
    :data:`SITE_FORMAT`, nor one of a site written before that mark)."""
    out = Path(out)
    path = out / MODEL_NAME
    if path.is_symlink() or not path.is_file():
        return None
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(m, dict):
        return None
    if m.get("format") == SITE_FORMAT and m.get("format_version") == SITE_FORMAT_VERSION:
        files = m.get("site_files")
        if not isinstance(files, dict) or not all(
            isinstance(k, str) and (v is None or isinstance(v, str)) for k, v in files.items()
        ):
            return None
        record = {k: v for k, v in files.items() if _SITE_NAME.fullmatch(k)}
    elif set(m) == _LEGACY_KEYS:  # an older site: the files its own model names
        try:
            named = site_files(m)
        except (DashboardError, KeyError, TypeError):
            return None
        record = {rel: None for rel in named if (out / rel).is_file()}
    else:
        return None
    record[MODEL_NAME] = None
    return record


def foreign_entries(out: str | Path, record: Mapping[str, str | None] | None) -> list[str]:
    """What in ``out`` is not the site's own as it wrote it (relative paths, sorted): a file it
    did not write or that was changed since, a folder other than its own, any link."""
    from rehabdata.recorders.lerobot_writer import temp_name

    out = Path(out)
    record = record or {}
    foreign = []
    for rel, e in walk_tree(out):
        if rel == temp_name(MODEL_NAME) and e.is_file(follow_symlinks=False):
            continue  # (left by a build cut off while writing its mark; replaced by the next)
        if e.is_symlink():
            foreign.append(rel)
        elif e.is_dir():
            if rel not in SITE_DIRS:
                foreign.append(rel)
        elif not e.is_file() or rel not in record:
            foreign.append(rel)
        elif record[rel] is not None and _sha256(out / rel) != record[rel]:
            foreign.append(rel)
    return foreign


def _in_the_way(rel: str) -> bool:
    """``rel`` stands where the site writes: one of its files (or inside a folder in the place
    of one), or one of its folders (a foreign entry there is a link or a file)."""
    parts = rel.split("/")
    return rel in SITE_DIRS or any(
        _SITE_NAME.fullmatch("/".join(parts[:i])) for i in range(1, len(parts) + 1)
    )


def _data_relation(out: Path, data_dir: str | Path) -> str | None:
    o, d = out.resolve(), Path(data_dir).resolve()
    if o == d:
        return "is the data folder"
    if d in o.parents:
        return f"is inside the data folder {data_dir}"
    if o in d.parents:
        return f"holds the data folder {data_dir}"
    return None


def check_out(
    out: str | Path, data_dir: str | Path | None = None, *, allow_inside_data: bool = False
) -> dict[str, str | None]:
    """Refuse a site folder ``out`` that the site must not be written into; return what an
    earlier site there wrote (``{}`` for a new or empty folder).

    Refused: the data folder itself, a folder inside it (unless ``allow_inside_data``: the demo
    keeps its site in its own output folder; or a site built there before, rebuilt in place)
    or around it; a file; a folder that is not empty
    and holds no site of ours (:func:`site_record`); and, in an earlier site, anything standing
    where the site writes (a file the site did not write, or one changed since it wrote it, a
    link or a folder in its place). Anything else a user put into an earlier site is left as it
    is, and is not counted as the site's.
    """
    out = Path(out)
    record = site_record(out)  # (None for a missing folder, or a file)
    if data_dir is not None:
        why = _data_relation(out, data_dir)
        # inside the data folder: the demo's own site, or one built there before (rebuilt in
        # place: the demo's, say); never a new folder there
        inside_ok = allow_inside_data or record is not None
        if why and not (inside_ok and why.startswith("is inside")):
            raise DashboardError(
                f"--out {out} {why}; choose a new folder for the site, outside the data folder"
            )
    if not out.exists() and not out.is_symlink():
        return {}
    if not out.is_dir():
        raise DashboardError(f"--out {out} exists and is not a folder; choose a new folder")
    if not any(out.iterdir()):
        return {}
    if record is None:
        raise DashboardError(
            f"--out {out} is not empty and holds no dashboard site built by rehab dashboard "
            f"(no {MODEL_NAME} of one), so nothing is written there; choose a new folder"
        )
    for rel in foreign_entries(out, record):
        if _in_the_way(rel):
            what = (
                "was changed since rehab dashboard wrote it"
                if rel in record
                else "was not written by rehab dashboard"
            )
            raise DashboardError(
                f"{out / rel} {what}, and building the site again would replace it, so nothing "
                f"is written; move it out of {out}, or choose a new folder"
            )
    return record


def _write_json(path: Path, obj: Any) -> None:
    """Write JSON through a temporary file, so a site never holds half a ``model.json``."""
    from rehabdata.recorders.lerobot_writer import atomic_write_bytes

    atomic_write_bytes(path, json.dumps(obj, default=str).encode("utf-8"))


def write_site(
    model: Mapping[str, Any], out: str | Path, *, allow_inside_data: bool = False
) -> dict[str, Any]:
    """Render a :func:`collect` model into ``out``; returns the pages and CSV files written.

    ``out`` is new, empty, or a site written here before (:func:`check_out`, which also refuses
    the model's data folder): then its files are replaced, its pages of patients and sessions
    no longer in the model removed, and what else a user put there is left as it is and not
    counted. ``model.json`` marks the site and lists its files with their SHA-256."""
    out = Path(out)
    data_dir = model.get("data_dir")
    record = check_out(out, data_dir, allow_inside_data=allow_inside_data)
    planned = site_files(model)
    stale = sorted(set(record) - set(planned))
    out.mkdir(parents=True, exist_ok=True)
    # the mark first, naming every file this build writes: an interrupted build is still ours
    marker = {"format": SITE_FORMAT, "format_version": SITE_FORMAT_VERSION}
    files: dict[str, str | None] = {rel: None for rel in planned if rel != MODEL_NAME}
    _write_json(
        out / MODEL_NAME, {**marker, "site_files": {**files, **{r: record[r] for r in stale}}}
    )
    copy_assets(out)
    render_index(model, out)
    for p in model["patients"]:
        render_patient(p, out)
    for s in model["sessions"]:
        render_session(s, out)
    for rel in stale:  # pages of patients and sessions gone from the data (checked unchanged)
        (out / rel).unlink(missing_ok=True)
    files = {rel: _sha256(out / rel) for rel in files}
    _write_json(out / MODEL_NAME, {**marker, "site_files": files, **model})
    pages = [rel for rel in planned if rel.endswith(".html")]
    csvs = [rel for rel in planned if rel.endswith(".csv")]
    return {"site": str(out), "pages": pages, "csv": csvs}


def build(
    data_dir: str | Path,
    out: str | Path,
    *,
    catalog: str | Path | None = None,
    today: dt.datetime | None = None,
    allow_inside_data: bool = False,
) -> dict[str, Any]:
    """Collect and write the site; returns a summary (patients, sessions, alerts, files).

    The site folder is checked (:func:`check_out`) before the data are read."""
    check_out(out, data_dir, allow_inside_data=allow_inside_data)
    model = collect(data_dir, catalog=catalog, today=today)
    written = write_site(model, out, allow_inside_data=allow_inside_data)
    return {
        **written,
        "patients": len(model["patients"]),
        "sessions": len(model["sessions"]),
        "alerts": sum(len(p["alerts"]) for p in model["patients"]),
        "index_failed": model["index_report"]["failed"],
    }


def iter_plots(page_html: str) -> Iterable[tuple[str, dict]]:
    """(plot id, figure spec) of every plot in a page (tests compare them with the browser)."""
    import re

    for m in re.finditer(
        r'<script type="application/json" data-plot="([^"]+)">(.*?)</script>', page_html, re.S
    ):
        yield m.group(1), json.loads(m.group(2).replace("<\\/", "</"))
