"""The simulated home programme behind ``rehab demo``.

Virtual patients (improving, stable, worsening: :class:`rehabdata.drivers.recovery.RecoveryModel`
on a ``moderate`` baseline) do a few weeks of home sessions, several a week. Each session is
recorded through the real stack in lock-step virtual time, in one worker process:

    firmware emulator (RobotSim + VirtualPatient, ``direct`` transport, lock-step)
      ⇄ wire protocol (COBS + CRC-16) ⇄ BoardDriver
      → ControlLoop (Kalman, kinematics, PlanRunner, SafetyLimiter, ramp)
      → shared-memory ring → drained once a simulated second by the recorder's ``drain_once``
      → SessionWriter (session.mcap, lerobot/, manifest.json)

The stack is :func:`rehabdata.session.sim_control_loop`, the same one ``rehab record --sim``
runs; the screen the patient sees (the plan runner's target) goes to the virtual patient as in a
recorded session (a moving dot is pursued). Sessions carry their simulated dates
(``started_utc``): three a week on spread-out days ending today; the worsening patient misses
some, so the adherence alert shows. Sessions run in parallel worker processes (``jobs``). Each
worker also analyses the session it recorded
(:func:`rehabdata.analysis.scores.analyze_session`); the parent indexes the catalog, stores the
analyses, computes each patient's progress, builds the dashboard and saves one Rerun replay.

Output folder: ``OUT/<patient>/<session-id>/`` (the data folder), ``OUT/catalog.sqlite``,
``OUT/site/index.html``, ``OUT/replay.rrd`` and ``OUT/demo.json`` (the marker and summary). The
marker is written before the first session is recorded and lists, under ``wrote``, every
session folder the run records (their ids are chosen up front) and the other names it writes
(:data:`DEMO_FILES`), so even an interrupted run says what is its own.

An existing output folder is never overwritten: :func:`prepare_out` refuses it unless ``force`` is
given, and even then only if everything in it is what the earlier demo wrote (by its marker):
a session folder or file it did not write, anything in one of its session folders but what the
recorder writes (:data:`SESSION_FILES`, a hidden file or one in the LeRobot dataset too),
anything in its ``site/`` but the dashboard's own files as the dashboard wrote them (by the
site's mark, :func:`rehabdata.analysis.dashboard.site_record`), any link, or a therapist note
added to its catalog, stops the run with one line naming the first such file, and nothing is
removed. Otherwise exactly what the earlier demo wrote is removed.

``jobs`` is at most the number of CPUs this process may use (:func:`max_jobs`); more is lowered
to that (the command says so).
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import re
import shutil
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata.errors import UserError
from rehabdata.session import SimSessionController

PROFILES = ("improving", "stable", "worsening")
MARKER = "demo.json"
CATALOG = "catalog.sqlite"
#: what a demo writes at the top of its output folder besides the session folders (the catalog
#: with SQLite's side files, the dashboard, the replay and the marker)
DEMO_FILES = (
    MARKER,
    CATALOG,
    CATALOG + "-wal",
    CATALOG + "-shm",
    CATALOG + "-journal",
    "site",
    "replay.rrd",
)
#: what the recorder writes into a session folder, by path inside it: the manifest, the MCAP and
#: the LeRobot dataset (recorders/lerobot_writer.py); beside any of these files also its atomic
#: write's temporary ``.NAME.tmp`` (left by a run cut off while writing it)
SESSION_FILES = re.compile(
    r"manifest\.json|session\.mcap|lerobot/meta/(?:info|stats)\.json|lerobot/meta/tasks\.parquet"
    r"|lerobot/meta/episodes/chunk-\d{3}/file-\d{3}\.parquet"
    r"|lerobot/data/chunk-\d{3}/file-\d{3}\.parquet"
)
#: the folders the recorder makes in a session folder
SESSION_DIRS = re.compile(
    r"lerobot(?:/meta(?:/episodes(?:/chunk-\d{3})?)?|/data(?:/chunk-\d{3})?)?"
)
#: the site the demo builds (:data:`DEMO_FILES`); what is in it is the dashboard's by its mark
SITE = "site"
BASELINE = "moderate"
#: share of a worsening patient's sessions that are missed (every n-th from the second week)
MISS_EVERY = 4
DRAIN_EVERY_TICKS = 250
#: centre-out reaches with a shorter hold and rest than the defaults
REACH = {"hold": 0.3, "rest": 0.2}
#: a small, quick circle for the channel block (level 2)
CIRCLE = {"radius": 0.06, "lap_time": 4.0}


class DemoError(UserError):
    """The demo cannot run as asked (output folder, arguments)."""


# --- the programme -----------------------------------------------------------------------------
def session_plan(index: int, *, tiny: bool = False, sessions_per_week: int = 3) -> dict[str, Any]:
    """One home session: an unassisted assessment block, then therapy across levels 1-4.

    ``tiny`` is a few-second session for tests. The plan carries the prescription (for the
    adherence figures of the progress report and the dashboard)."""
    if tiny:
        blocks = [
            {
                "exercise": "centre_out",
                "level": 3,
                "repetitions": 4,
                "assessment": True,
                "params": REACH,
            },
            {"exercise": "centre_out", "level": 1, "repetitions": 1, "params": REACH},
        ]
    else:
        blocks = [
            {
                "exercise": "centre_out",
                "level": 3,
                "repetitions": 8,
                "assessment": True,
                "params": REACH,
            },
            {"exercise": "centre_out", "level": 1, "repetitions": 1, "params": REACH},
            {"exercise": "circle", "level": 2, "repetitions": 1, "params": CIRCLE},
            {"exercise": "game", "level": 3, "repetitions": 2},
            {"exercise": "tracking", "level": 4, "repetitions": 1, "params": {"duration": 6.0}},
        ]
    return {
        "name": f"Home session {index + 1}" + (" (tiny)" if tiny else ""),
        "spasm_damping": True,
        "aan": "error",
        "block": blocks,
        "prescription": {"sessions_per_week": sessions_per_week, "minutes_per_session": 1.0},
    }


def schedule(
    weeks: int, per_week: int, profile: str, end: dt.datetime, minute: int = 0
) -> list[dt.datetime]:
    """Session start times: ``per_week`` spread-out days a week over ``weeks`` weeks ending on
    ``end``'s day (all at ``end``'s time of day minus ``minute`` minutes, so none lies in the
    future). A worsening patient misses every :data:`MISS_EVERY`-th session from the second
    week on."""
    days = [round(j * 7 / per_week) for j in range(per_week)]
    offsets = [w * 7 + d for w in range(weeks) for d in days]
    last = offsets[-1]
    base = end - dt.timedelta(minutes=minute)
    out = []
    for k, off in enumerate(offsets):
        if profile == "worsening" and k >= per_week and k % MISS_EVERY == MISS_EVERY - 1:
            continue
        out.append(base - dt.timedelta(days=last - off))
    return out


def recovery_model(profile: str, n_sessions: int, seed: int):
    """The patient's recovery across the programme, scaled so the change shows within it."""
    from rehabdata.drivers.patient import preset
    from rehabdata.drivers.recovery import RecoveryModel

    n = max(2, n_sessions)
    return RecoveryModel(
        preset(BASELINE),
        profile,
        seed=seed,
        tau=max(1.0, n / 2.5),
        plateau=0.3,
        rate=0.6 / n,
        max_severity=1.6,
        noise=0.04,
    )


def programme(
    patients: int, weeks: int, per_week: int, *, tiny: bool = False, now: dt.datetime | None = None
) -> list[dict[str, Any]]:
    """Every session to record, as picklable specs (patient, profile, date, plan, seed)."""
    now = now or dt.datetime.now(dt.UTC).replace(microsecond=0)
    end = now - dt.timedelta(hours=1)
    specs = []
    for i in range(patients):
        pid = f"P{i + 1:03d}"
        profile = PROFILES[i % len(PROFILES)]
        dates = schedule(weeks, per_week, profile, end, minute=7 * i)
        for k, when in enumerate(dates):
            specs.append(
                {
                    "patient_id": pid,
                    "profile": profile,
                    "patient_seed": 100 + i,
                    "session_index": k,
                    "n_sessions": len(dates),
                    "started": when,
                    "seed": 1000 * (i + 1) + k,
                    "plan": session_plan(k, tiny=tiny, sessions_per_week=per_week),
                }
            )
    return specs


# --- one session through the real stack (in a worker process) ----------------------------------
class _ScreenAndRecorder(SimSessionController):
    """The loop's controller in a demo worker: the session's plan runner with the patient's eyes
    (:class:`rehabdata.session.SimSessionController`), plus the recorder's work done in
    process: the ring is drained into the writers once a simulated second."""

    def __init__(self, runner: Any, patient: Any, sim: Any, shm: Any, writer: Any) -> None:
        from rehabdata.recorders.process import drain_once

        super().__init__(runner, patient, sim, shm, virtual=False)
        self.writer = writer
        self._drain = drain_once
        self.ticks = [-1, 0]
        self._n = 0

    def drain(self) -> None:
        while self._drain(self.shm, self.writer, None, self.ticks):
            pass

    def step(self, state: Any, dt: float) -> Any:
        self._n += 1
        if self._n % DRAIN_EVERY_TICKS == 0:
            self.drain()
        return self.runner.step(state, dt)


def record_session(out: str | Path, spec: dict[str, Any], cfg_dict: dict | None = None) -> dict:
    """Record one session of ``spec`` into ``out`` and analyse it; returns a summary."""
    from rehabdata.config import Config, config_from_dict
    from rehabdata.drivers.patient import VirtualPatient
    from rehabdata.plan import PlanRunner, plan_from_dict
    from rehabdata.recorders.manifest import new_session_id
    from rehabdata.recorders.session_writer import SessionWriter
    from rehabdata.ring import LoopShm
    from rehabdata.session import session_folder, sim_control_loop

    t0, c0 = time.perf_counter(), time.process_time()
    cfg = config_from_dict(cfg_dict) if cfg_dict else Config()
    started: dt.datetime = spec["started"]
    sid = spec.get("session_id") or new_session_id(started)
    folder = session_folder(out, spec["patient_id"], sid)
    folder.parent.mkdir(parents=True, exist_ok=True)
    model = recovery_model(spec["profile"], spec["n_sessions"], spec["patient_seed"])
    params = model.params(spec["session_index"])
    plan = dict(spec["plan"])
    plan["patient"] = {
        "profile": spec["profile"],
        "session_index": spec["session_index"],
        "severity": round(model.severity(spec["session_index"]), 4),
        "simulated": True,
    }
    plan_keys = {k: v for k, v in spec["plan"].items() if k != "prescription"}
    runner = PlanRunner(cfg, plan_from_dict(plan_keys, plan["name"]), seed=spec["seed"])
    patient = VirtualPatient(params, seed=spec["seed"])
    shm = LoopShm.create(int(cfg.control.ring_frames))
    writer = SessionWriter(
        folder,
        session_id=sid,
        patient_id=spec["patient_id"],
        cfg=cfg,
        plan=plan,
        fsync=False,
        started_utc=started.strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
    )
    ctl: _ScreenAndRecorder | None = None
    emu = None

    def wrap(sim: Any) -> _ScreenAndRecorder:
        nonlocal ctl
        ctl = _ScreenAndRecorder(runner, patient, sim, shm, writer)
        return ctl

    try:
        loop, emu = sim_control_loop(cfg, runner, patient, shm, seed=spec["seed"], controller=wrap)
        res = loop.run()
        ctl.drain()
        writer.ring_overflows = shm.frames.overflows
        from rehabdata.recorders.process import PLANNED_ENDS

        planned = not res.error and res.reason in PLANNED_ENDS  # (as the recorder's rule)
        status = "complete" if planned else "interrupted"
        extra = {} if planned else {"interruption": {"reason": res.error or res.reason}}
        manifest = writer.close(
            status,
            **extra,
            ring={"overflows": shm.frames.overflows, "tick_gaps": ctl.ticks[1]},
            loop_error=res.error,
            loop={"reason": res.reason, "ticks": res.ticks, "link": res.link},
            emulator=emu.report(),
        )
    finally:
        if not writer.closed:
            writer.close("interrupted")
        if emu is not None:
            emu.stop()
        shm.close()
        shm.unlink()
    t_rec = time.perf_counter() - t0
    from rehabdata.analysis.scores import analyze_session
    from rehabdata.datasets.loaders import load_session

    analysis = analyze_session(load_session(folder))
    return {
        "patient_id": spec["patient_id"],
        "profile": spec["profile"],
        "session_id": sid,
        "folder": str(folder),
        "status": manifest["status"],
        "started_utc": manifest["started_utc"],
        "counts": manifest.get("counts", {}),
        "loop_reason": res.reason,
        "loop_error": res.error,
        "sim_seconds": res.ticks / float(cfg.control.rate_hz),
        "record_s": t_rec,
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,
        "analysis": analysis,
    }


def _worker(job: tuple[str, dict[str, Any]]) -> dict[str, Any]:
    out, spec = job
    try:
        return record_session(out, spec)
    except Exception as e:  # noqa: BLE001 - one failed session is reported, not fatal
        return {
            "patient_id": spec["patient_id"],
            "profile": spec["profile"],
            "error": f"{type(e).__name__}: {e}",
        }


# --- the output folder ---------------------------------------------------------------------------
def _demo_record(out: Path) -> dict[str, Any]:
    """What the earlier demo in ``out`` wrote, from its marker; refuses a marker without it."""
    try:
        marker = json.loads((out / MARKER).read_text(encoding="utf-8"))
        wrote = marker["wrote"]
        sessions = {str(x) for x in wrote["sessions"]}
        files = {str(x) for x in wrote["files"]}
        for rel in sessions:  # <patient>/<session-id>, nothing outside the folder
            parts = rel.split("/")
            if len(parts) != 2 or any(x in ("", ".", "..") or "\\" in x for x in parts):
                raise ValueError(rel)
    except (OSError, ValueError, KeyError, TypeError):
        raise DemoError(
            f"{out / MARKER} does not list what the earlier demo wrote (an older or damaged "
            "marker), so --force removes nothing; delete the folder yourself or use --out DIR"
        ) from None
    return {"sessions": sessions, "files": files}


def _recorder_wrote(rel: str, entry: os.DirEntry) -> bool:
    """``rel`` (a path in a session folder) is a file or folder the recorder writes."""
    if entry.is_symlink():
        return False
    if entry.is_dir():
        return bool(SESSION_DIRS.fullmatch(rel))
    if not entry.is_file():
        return False
    from rehabdata.recorders.lerobot_writer import temp_of

    head, _, name = rel.rpartition("/")
    of = temp_of(name)
    if of is not None:  # an atomic write's temporary
        rel = f"{head}/{of}" if head else of
    return bool(SESSION_FILES.fullmatch(rel))


def _not_demo(out: Path, record: dict[str, Any]) -> list[str]:
    """What in ``out`` the earlier demo did not write (relative paths, sorted): anything but its
    session folders holding only what the recorder writes (:data:`SESSION_FILES`), its files
    (:data:`DEMO_FILES`) and its dashboard site holding only the site's own files, unchanged
    (by the site's mark, ``site/model.json``). Links are never the demo's."""
    from rehabdata.analysis.dashboard import foreign_entries, site_record, walk_tree

    sessions: set[str] = record["sessions"]
    patients = {s.split("/", 1)[0] for s in sessions}
    foreign = []
    for top in sorted(out.iterdir()):
        name = top.name
        if top.is_symlink():
            foreign.append(name)
        elif name == SITE and name in record["files"] and top.is_dir():
            foreign += [f"{name}/{rel}" for rel in foreign_entries(top, site_record(top))]
        elif name in record["files"] and name in DEMO_FILES and name != SITE and top.is_file():
            continue
        elif name in patients and top.is_dir():
            for sub in sorted(top.iterdir()):
                rel = f"{name}/{sub.name}"
                if rel not in sessions or sub.is_symlink() or not sub.is_dir():
                    foreign.append(rel)
                    continue
                # in a session folder: what the recorder writes; a recovery's backup, a replay,
                # a note (hidden or not) put there, in the LeRobot dataset too, is not the demo's
                foreign += [f"{rel}/{r}" for r, e in walk_tree(sub) if not _recorder_wrote(r, e)]
        else:
            foreign.append(name)
    return foreign


def _catalog_notes(path: Path) -> int:
    """How many therapist notes the catalog at ``path`` holds (the demo writes none)."""
    if not path.exists():
        return 0
    try:
        # read only; without a write-ahead log all is in the file, and "immutable" keeps
        # SQLite from making its side files (which would be left behind)
        wal = Path(f"{path}-wal").exists()
        uri = path.absolute().as_uri() + "?mode=ro" + ("" if wal else "&immutable=1")
        con = sqlite3.connect(uri, uri=True)
        try:
            tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master")}
            if "notes" not in tables:
                return 0
            return int(con.execute("SELECT COUNT(*) FROM notes").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error as e:
        raise DemoError(
            f"{path}: cannot be checked for therapist notes ({e}), so --force removes nothing; "
            "delete the folder yourself or use --out DIR"
        ) from None


def prepare_out(out: Path, force: bool) -> None:
    """Refuse an existing non-empty ``out`` unless ``force`` and it holds only what a previous
    demo wrote; then remove exactly that."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DemoError(f"{out} exists and is not a folder; choose another with --out DIR")
    if out.is_dir() and any(out.iterdir()):
        if not (out / MARKER).exists():
            raise DemoError(
                f"{out} is not empty and was not written by rehab demo; "
                "choose a new folder with --out DIR"
            )
        if not force:
            raise DemoError(
                f"{out} holds an earlier demo run, kept as it is; to replace it add --force "
                "(make demo FORCE=1), or write elsewhere with --out DIR"
            )
        record = _demo_record(out)
        foreign = _not_demo(out, record)
        if foreign:
            more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
            raise DemoError(
                f"{out} holds {foreign[0]}{more}, not written by the earlier demo, so "
                "--force removes nothing; move it out of the folder, or use --out DIR"
            )
        notes = _catalog_notes(out / CATALOG)
        if notes:
            raise DemoError(
                f"{out / CATALOG} holds {notes} therapist note(s) the earlier demo did not "
                "write, so --force removes nothing; use --out DIR"
            )
        # only what the earlier demo wrote (checked above); its marker last
        for rel in sorted(record["sessions"]):
            if (out / rel).is_dir():
                shutil.rmtree(out / rel)
        for pid in sorted({s.split("/", 1)[0] for s in record["sessions"]}):
            if (out / pid).is_dir() and not any((out / pid).iterdir()):
                (out / pid).rmdir()
        for name in DEMO_FILES[::-1]:
            if name not in record["files"]:
                continue
            p = out / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)


def max_jobs() -> int:
    """The most worker processes the demo starts: the CPUs this process may run on."""
    from rehabdata import rt

    return max(1, len(rt.usable_cpus()) or os.cpu_count() or 1)


def check_args(patients: int, weeks: int, per_week: int, jobs: int) -> None:
    """One-line errors for arguments out of range."""
    if not 1 <= patients <= 30:
        raise DemoError(f"--patients {patients} must be between 1 and 30")
    if not 1 <= weeks <= 52:
        raise DemoError(f"--weeks {weeks} must be between 1 and 52")
    if not 1 <= per_week <= 7:
        raise DemoError(f"--sessions-per-week {per_week} must be between 1 and 7")
    if jobs < 1:
        raise DemoError(f"--jobs {jobs} must be at least 1")


# --- the whole demo ----------------------------------------------------------------------------
def _trend_word(tr: dict[str, Any] | None) -> str:
    if not tr or tr.get("n", 0) < 3 or not math.isfinite(tr.get("slope_per_session", math.nan)):
        return "not enough sessions"
    if tr.get("significant"):
        return "improving" if tr.get("better") else "worsening"
    slope = tr["slope_per_session"]
    if slope == 0:
        return "no significant change"
    # the score is lower-is-better
    return f"no significant change (trending {'better' if slope < 0 else 'worse'}, within MDC95)"


def patient_summary(prog: dict[str, Any], profile: str) -> dict[str, Any]:
    """What the demo reports per patient: the score trend (lower is better) and the alerts."""
    tr = prog.get("trends", {}).get("score") or {}
    return {
        "patient_id": prog["patient_id"],
        "profile": profile,
        "sessions": prog["n_sessions"],
        "trend": _trend_word(tr),
        "score_first": tr.get("first"),
        "score_last": tr.get("last"),
        "score_slope_per_session": tr.get("slope_per_session"),
        "score_mdc95": tr.get("mdc95"),
        "significant_changes": prog.get("significant_changes", []),
        "alerts": [
            {"kind": a["kind"], "message": a["message"], "session_id": a.get("session_id")}
            for a in prog.get("alerts", [])
        ],
        "alerts_by_kind": alerts_by_kind(prog.get("alerts", []), prog["n_sessions"]),
    }


def alerts_by_kind(alerts: list[dict[str, Any]], n_sessions: int) -> dict[str, str]:
    """One line per kind of alert (a safety alert comes per session: they are counted)."""
    out: dict[str, str] = {}
    for kind in dict.fromkeys(a["kind"] for a in alerts):
        these = [a for a in alerts if a["kind"] == kind]
        if kind == "safety_events":
            n_ev = 0
            for a in these:
                words = a["message"].split()
                n_ev += int(words[0]) if words and words[0].isdigit() else 1
            out[kind] = (
                f"{n_ev} safety event(s) (spasm, fault, e-stop, limiter) in {len(these)} of "
                f"{n_sessions} sessions"
            )
        elif len(these) == 1:
            out[kind] = these[0]["message"]
        else:
            out[kind] = f"{len(these)} times; last: {these[-1]['message']}"
    return out


def run_demo(
    out: str | Path,
    *,
    patients: int = 3,
    weeks: int = 4,
    per_week: int = 3,
    jobs: int = 2,
    force: bool = False,
    tiny: bool = False,
    replay: bool = True,
    dashboard: bool = True,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Simulate, record, index, analyse, score, build the dashboard and save one replay.

    ``progress(stage, done, total)`` is called as the work goes."""
    import multiprocessing as mp

    check_args(patients, weeks, per_week, jobs)
    jobs = min(jobs, max_jobs())
    out = Path(out)
    prepare_out(out, force)
    t_start = time.perf_counter()
    note = progress or (lambda stage, done, total: None)
    from rehabdata.recorders.manifest import new_session_id

    specs = programme(patients, weeks, per_week, tiny=tiny)
    for spec in specs:  # chosen up front, so the marker lists every folder the run may write
        spec["session_id"] = new_session_id(spec["started"])
    marker = {
        "demo": True,
        "status": "running",
        "created_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "patients": patients,
        "weeks": weeks,
        "sessions_per_week": per_week,
        "sessions_planned": len(specs),
        "wrote": {
            "sessions": [f"{sp['patient_id']}/{sp['session_id']}" for sp in specs],
            # (what this run may write: no replay.rrd without a replay, so a user's own one
            # there is not the demo's to remove)
            "files": [f for f in DEMO_FILES if replay or f != "replay.rrd"],
        },
    }
    (out / MARKER).write_text(json.dumps(marker, indent=2) + "\n", encoding="utf-8")
    # 1. record (and analyse) every session, in parallel worker processes
    results: list[dict[str, Any]] = []
    note("recording sessions", 0, len(specs))
    jobs_list = [(str(out), s) for s in specs]
    if jobs == 1:
        for j in jobs_list:
            results.append(_worker(j))
            note("recording sessions", len(results), len(specs))
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(jobs, len(specs))) as pool:
            for r in pool.imap_unordered(_worker, jobs_list):
                results.append(r)
                note("recording sessions", len(results), len(specs))
    t_record = time.perf_counter() - t_start
    failed = [r for r in results if "error" in r]
    done = [r for r in results if "error" not in r]
    # 2. catalog: index, then store each session's analysis
    from rehabdata.analysis.progress import patient_progress
    from rehabdata.datasets.catalog import Catalog

    note("indexing and storing analyses", 0, 1)
    cat = Catalog(out)
    index = cat.index(out, analyse=False)
    for r in done:
        cat.store_analysis(r["session_id"], r["analysis"])
    note("indexing and storing analyses", 1, 1)
    # 3. progress per patient
    profile_of = {s["patient_id"]: s["profile"] for s in specs}
    summaries = []
    for pid in sorted(profile_of):
        if not any(r["patient_id"] == pid for r in done):
            continue
        prog = patient_progress(cat, pid)
        summaries.append(patient_summary(prog, profile_of[pid]))
    cat.close()
    t_analysis = time.perf_counter() - t_start - t_record
    # 4. dashboard
    site = out / "site"
    dash: dict[str, Any] = {}
    if dashboard:
        from rehabdata.analysis.dashboard import build

        note("building the dashboard", 0, 1)
        dash = build(out, site, allow_inside_data=True)  # (its own site, in its own folder)
        note("building the dashboard", 1, 1)
    # 5. one replay: the last session of the first patient
    rrd = out / "replay.rrd"
    replayed = None
    if replay and done:
        from rehabdata.analysis.replay import load_replay_input
        from rehabdata.analysis.replay import replay as save_replay

        note("saving a replay", 0, 1)
        first = sorted(
            (r for r in done if r["patient_id"] == min(x["patient_id"] for x in done)),
            key=lambda r: r["session_id"],
        )[-1]
        save_replay(load_replay_input(first["folder"]), save=rrd)
        replayed = first["folder"]
        note("saving a replay", 1, 1)
    total = time.perf_counter() - t_start
    sim_s = sum(r["sim_seconds"] for r in done)
    done.sort(key=lambda r: (r["patient_id"], r["session_id"]))
    example = next((r for r in done if r["profile"] == "improving"), done[0] if done else None)
    result = {
        "ok": not failed and len(done) == len(specs),
        "out": str(out),
        "catalog": str(out / "catalog.sqlite"),
        "site": str(site / "index.html") if dashboard else None,
        "replay": str(rrd) if replayed else None,
        "replayed_session": replayed,
        "sessions": len(done),
        "sessions_failed": failed,
        "interrupted": [r["session_id"] for r in done if r["status"] != "complete"],
        "indexed": len(index["indexed"]),
        "simulated_seconds": sim_s,
        "timing_s": {
            "total": total,
            "record_and_analyse": t_record,
            "catalog_and_progress": t_analysis,
            "per_session_mean": float(np.mean([r["wall_s"] for r in done])) if done else None,
            # CPU seconds the sessions took: on an idle machine, recording lasts about
            # sessions_cpu / jobs (the wall figures include what other programs took)
            "sessions_cpu": float(sum(r["cpu_s"] for r in done)),
            "realtime_factor": sim_s / t_record if t_record > 0 else None,
            "jobs": jobs,
        },
        "dashboard": {k: dash.get(k) for k in ("patients", "sessions", "alerts")} if dash else {},
        "patients": summaries,
        "next": next_commands(out, example, dashboard),
    }
    marker.update(
        status="complete" if result["ok"] else "failed",
        finished_utc=dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        summary={k: v for k, v in result.items() if k != "next"},
    )
    (out / MARKER).write_text(json.dumps(marker, indent=2, default=str) + "\n", encoding="utf-8")
    return result


def next_commands(out: Path, example: dict[str, Any] | None, dashboard: bool = True) -> list[str]:
    """The commands to try next on the demo's data."""
    cmds = []
    if dashboard:
        cmds.append(f"rehab dashboard --data {out} --serve")
    if example is not None:
        rel = Path(example["folder"])
        cmds += [
            f"rehab replay {rel}",
            f"rehab analyze {rel}",
            f"rehab progress --patient {example['patient_id']} --data {out}",
            f"rehab export lerobot {out / example['patient_id']}/* "
            f"--out {out.parent / (out.name + '-lerobot-' + example['patient_id'])}",
        ]
    cmds.append(f"rehab catalog list --data {out}")
    return cmds


__all__ = [
    "DemoError",
    "max_jobs",
    "patient_summary",
    "prepare_out",
    "programme",
    "record_session",
    "run_demo",
    "schedule",
    "session_plan",
]
