"""The session catalog: patients, sessions, trials, metrics, events and therapist notes.

SQLAlchemy 2.0 over SQLite by default (``<data dir>/catalog.sqlite``), or any SQLAlchemy URL
(``postgresql+psycopg://...``) for a clinic server. :meth:`Catalog.index` walks
``DATA/<patient>/<session-id>/`` folders and (re)indexes only new or changed sessions (by the
size and mtime of ``manifest.json`` and ``session.mcap``): it is incremental and idempotent, and
an interrupted or corrupt session is reported and recorded without stopping the run.
The API is documented at the top of docs/metrics.md.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy import (
    Boolean,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    case,
    create_engine,
    delete,
    event,
    func,
    insert,
    select,
)
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column

from rehabdata.analysis.metrics import finite_or_none as _num  # (a stored value)
from rehabdata.errors import UserError

CATALOG_FILE = "catalog.sqlite"
SAFETY_KINDS = ("SAFETY", "ESTOP", "FAULT", "SPASM")


class CatalogError(UserError):
    """A catalog query or location is invalid."""


class DuplicateSessionError(CatalogError):
    """A session folder carries the id of another session already in the catalog (a copy, or
    a session id given twice): it is refused, and the other session's entry kept."""


class Base(DeclarativeBase):
    pass


class Patient(Base):
    __tablename__ = "patients"
    patient_id: Mapped[str] = mapped_column(String(32), primary_key=True)
    created_at: Mapped[str] = mapped_column(String(40))


class SessionRow(Base):
    __tablename__ = "sessions"
    session_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    patient_id: Mapped[str] = mapped_column(ForeignKey("patients.patient_id"), index=True)
    path: Mapped[str] = mapped_column(Text)
    started_at: Mapped[str | None] = mapped_column(String(40), index=True)
    duration_s: Mapped[float | None] = mapped_column(Float)
    robot: Mapped[str | None] = mapped_column(String(32))
    n_trials: Mapped[int] = mapped_column(Integer, default=0)
    n_events: Mapped[int] = mapped_column(Integer, default=0)
    n_safety_events: Mapped[int] = mapped_column(Integer, default=0)
    status: Mapped[str] = mapped_column(String(16))
    error: Mapped[str | None] = mapped_column(Text)
    fingerprint: Mapped[str] = mapped_column(String(128))
    active_minutes: Mapped[float | None] = mapped_column(Float)
    repetitions: Mapped[int | None] = mapped_column(Integer)
    mean_assist_level: Mapped[float | None] = mapped_column(Float)
    score_unassisted: Mapped[float | None] = mapped_column(Float)
    score_assisted: Mapped[float | None] = mapped_column(Float)
    analysed: Mapped[bool] = mapped_column(Boolean, default=False)
    indexed_at: Mapped[str] = mapped_column(String(40))


class TrialRow(Base):
    __tablename__ = "trials"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.session_id"), index=True)
    trial_index: Mapped[int] = mapped_column(Integer)
    t_start_s: Mapped[float | None] = mapped_column(Float)
    duration_s: Mapped[float | None] = mapped_column(Float)
    assisted: Mapped[bool] = mapped_column(Boolean)
    assist_level: Mapped[int] = mapped_column(Integer)
    success: Mapped[float | None] = mapped_column(Float)
    score: Mapped[float | None] = mapped_column(Float)


class MetricRow(Base):
    __tablename__ = "metrics"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.session_id"), index=True)
    trial_index: Mapped[int] = mapped_column(Integer)  # -1: session summary
    assisted: Mapped[bool] = mapped_column(Boolean)
    name: Mapped[str] = mapped_column(String(64))
    value: Mapped[float | None] = mapped_column(Float)
    unit: Mapped[str] = mapped_column(String(16))


class EventRow(Base):
    __tablename__ = "events"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.session_id"), index=True)
    t_ns: Mapped[int] = mapped_column(Integer)
    tick: Mapped[int] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(32))
    trial_index: Mapped[int] = mapped_column(Integer)
    message: Mapped[str] = mapped_column(Text)
    data: Mapped[str] = mapped_column(Text)


class NoteRow(Base):
    __tablename__ = "notes"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    patient_id: Mapped[str] = mapped_column(ForeignKey("patients.patient_id"), index=True)
    session_id: Mapped[str | None] = mapped_column(String(64))
    author: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[str] = mapped_column(String(40))
    text: Mapped[str] = mapped_column(Text)


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


#: the version of what the analysis computes and stores (rehabdata.analysis.scores): part of
#: every session's fingerprint, so a catalog made by an older analysis analyses its sessions
#: again at the next index instead of keeping old scores beside new ones. Raise it whenever a
#: stored figure changes meaning (2: the speed-peak count scored, interrupted trials, the
#: success rate, moved_fraction; 3: a hand that goes nowhere is at rest, whatever its speed)
ANALYSIS_VERSION = 3


def _fingerprint(folder: Path) -> str:
    parts = [f"analysis:{ANALYSIS_VERSION}"]
    for name in ("manifest.json", "session.mcap", "lerobot/meta/info.json"):
        p = folder / name
        if p.exists():
            st = p.stat()
            parts.append(f"{name}:{st.st_size}:{st.st_mtime_ns}")
    return "|".join(parts)


def session_folders(data_dir: str | Path) -> list[Path]:
    """Every ``DATA/<patient>/<session>/`` folder holding a manifest or a session.mcap."""
    root = Path(data_dir)
    out = []
    for pdir in sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []:
        for sdir in sorted(p for p in pdir.iterdir() if p.is_dir()):
            if (sdir / "manifest.json").exists() or (sdir / "session.mcap").exists():
                out.append(sdir)
    return out


def existing_data_dir(path: str | Path) -> Path:
    """A data folder given on the command line, which must exist (a mistyped one would be
    created empty and reported as holding no sessions)."""
    d = Path(path)
    if not d.exists():
        raise CatalogError(f"{d}: no such data folder")
    from rehabdata.recorders.manifest import refuse_inside_session

    refuse_inside_session(d, "the catalog")  # (it would be made inside the recording)
    if d.is_dir():  # a patient's folder: sessions in it, and no patient folders
        kids = [c for c in d.iterdir() if c.is_dir()]
        sessions = [c for c in kids if _is_session(c)]
        if sessions and not any(_is_session(g) for c in kids for g in _folders(c)):
            raise CatalogError(  # (its sessions would be taken for patients, and none indexed)
                f"{d}: a patient's folder; give the data folder that holds it ({d.parent})"
            )
    return d


def start_time(ts: Any) -> _dt.datetime:
    """A session's start for sorting (UTC; a missing or unreadable one first)."""
    from rehabdata.recorders.manifest import parse_utc

    try:
        return parse_utc(str(ts)) if ts else _EARLIEST
    except ValueError:
        return _EARLIEST


_EARLIEST = _dt.datetime.min.replace(tzinfo=_dt.UTC)


def _utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:  # (a file name's undecodable bytes, kept as surrogates)
        return False
    return True


def _folders(d: Path) -> list[Path]:
    try:
        return [c for c in d.iterdir() if c.is_dir()]
    except OSError:
        return []


def existing_catalog(location: str | Path) -> str | Path:
    """A catalog given on the command line to be read, which must exist when it is a path (a
    mistyped one would be created empty and read as holding nothing); a URL is the database's
    business."""
    s = str(location)
    if "://" not in s and not _sqlite_file(Path(s)).exists():
        raise CatalogError(f"{s}: no such catalog")
    return location


def catalog_file(location: str | Path) -> Path | None:
    """The SQLite file a catalog location names (a folder, a ``.sqlite``/``.db`` file or an
    ``sqlite:///`` URL), or None (another database, or SQLite in memory)."""
    s = str(location)
    if "://" not in s:
        return _sqlite_file(Path(s))
    if not s.startswith("sqlite"):
        return None
    path = s.split("://", 1)[1].split("?", 1)[0]
    if not path.startswith("/") or path in ("/", "/:memory:"):
        return None
    return Path(path[1:])


def _sqlite_file(d: Path) -> Path:
    """The SQLite file of a catalog given as a path: the file itself (``.sqlite``, ``.db``) or
    the catalog file inside a folder."""
    return d if d.suffix in (".sqlite", ".db") else d / CATALOG_FILE


class Catalog:
    """The session catalog (see module doc and docs/metrics.md)."""

    def __init__(self, url_or_dir: str | Path) -> None:
        from rehabdata.recorders.manifest import refuse_inside_session

        s = str(url_or_dir)
        f = catalog_file(s)
        if f is not None:  # (its file: never in a recording)
            refuse_inside_session(f.parent, "the catalog")
        if "://" in s:
            url = s
        else:
            f.parent.mkdir(parents=True, exist_ok=True)
            url = f"sqlite:///{f}"
        self.url = url
        try:
            self.engine = create_engine(url, future=True)
        except SQLAlchemyError as e:  # an unknown scheme
            raise CatalogError(f"{url}: cannot open this catalog ({e})") from None
        except ImportError as e:  # a scheme whose database driver is not installed
            raise CatalogError(f"{url}: its database driver is not installed ({e})") from None
        if url.startswith("sqlite"):

            @event.listens_for(self.engine, "connect")
            def _pragmas(dbapi_conn, _rec):  # pragma: no cover - trivial
                cur = dbapi_conn.cursor()
                cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA synchronous=NORMAL")
                cur.close()

        try:
            Base.metadata.create_all(self.engine)
        except SQLAlchemyError as e:  # not a database, a folder where the file goes, ...
            self.engine.dispose()
            why = getattr(e, "orig", None) or e
            raise CatalogError(f"{url}: not a catalog this can open ({why})") from None

    def close(self) -> None:
        self.engine.dispose()

    # ------------------------------------------------------------------------------ indexing

    def index(self, data_dir: str | Path, *, progress: bool = False, analyse: bool = True) -> dict:
        """Index new or changed sessions under ``data_dir`` (incremental, idempotent)."""
        from rehabdata.analysis.scores import analyze_session
        from rehabdata.datasets.loaders import load_session_mcap

        folders = session_folders(data_dir)
        with Session(self.engine) as db:
            known = {r.path: r.fingerprint for r in db.execute(select(SessionRow)).scalars()}
        report: dict[str, Any] = {"indexed": [], "unchanged": 0, "failed": [], "interrupted": []}
        bar = _progress(progress, len(folders), "indexing sessions")
        for folder in folders:
            if not _utf8(str(folder)):  # (the catalog stores paths as text: it could not)
                report["failed"].append({
                    "path": str(folder).encode("utf-8", "backslashreplace").decode(),
                    "error": "its path is not valid UTF-8 (a name in another encoding): rename "
                    "the folder to index it",
                })  # fmt: skip
                bar.advance()
                continue
            fp = _fingerprint(folder)
            if known.get(str(folder)) == fp:
                report["unchanged"] += 1
                bar.advance()
                continue
            patient = folder.parent.name
            sid = folder.name
            try:
                s = load_session_mcap(folder)
                patient = str(s.meta.get("patient_id") or patient)
                sid = str(s.meta.get("session_id") or sid)
                status = str(s.meta.get("status") or "complete")
                if status == "recording" or not s.complete:
                    status = "interrupted"
                    report["interrupted"].append(sid)
                analysis = analyze_session(s) if analyse else None
                self._store(folder, fp, patient, sid, status, s, analysis, None)
                report["indexed"].append(sid)
            except DuplicateSessionError as e:  # the other session stays as it is
                report["failed"].append({"path": str(folder), "error": str(e)})
            except Exception as e:  # noqa: BLE001 - a corrupt session never stops the index
                msg = f"{type(e).__name__}: {e}".splitlines()[0][:300]
                report["failed"].append({"path": str(folder), "error": msg})
                try:
                    self._store(folder, fp, patient, sid, "corrupt", None, None, msg)
                except DuplicateSessionError as d:
                    report["failed"][-1]["error"] = str(d)
            bar.advance()
        bar.close()
        return report

    def _store(self, folder, fp, patient, sid, status, s, analysis, error) -> None:
        with Session(self.engine) as db, db.begin():
            if db.get(Patient, patient) is None:
                db.add(Patient(patient_id=patient, created_at=_now()))
            same = db.get(SessionRow, sid)
            if same is not None and not same_folder(same.path, folder) and _is_session(same.path):
                raise DuplicateSessionError(
                    f"session id {sid!r} of {folder} is already in the catalog for {same.path}"
                )
            old = db.execute(select(SessionRow).where(SessionRow.path == str(folder))).scalar()
            if old is not None and old.session_id != sid:
                self._delete_children(db, old.session_id)
                db.delete(old)
            self._delete_children(db, sid)
            row = db.get(SessionRow, sid) or SessionRow(session_id=sid)
            row.patient_id, row.path, row.status, row.error = patient, str(folder), status, error
            row.fingerprint, row.indexed_at = fp, _now()
            if s is not None:
                meta = s.meta
                robot = meta.get("robot")
                row.robot = robot.get("model") if isinstance(robot, dict) else robot
                row.started_at = meta.get("started_utc") or meta.get("started_at")
                row.duration_s = (meta.get("counts") or {}).get("duration_s")
                if row.duration_s is None and len(s.frames):
                    t = s.frames.iloc[:, 0].to_numpy()
                    row.duration_s = float((t[-1] - t[0]) / 1e9)
                row.n_trials = len(s.trials)
                row.n_events = len(s.events)
                kinds = s.events["kind"].tolist() if len(s.events) else []
                row.n_safety_events = sum(k in SAFETY_KINDS for k in kinds)
                ev = [
                    {
                        "session_id": sid,
                        "t_ns": int(e["t_ns"] or 0),
                        "tick": int(e["tick"] or 0),
                        "kind": str(e["kind"]),
                        "trial_index": int(
                            e["trial_index"] if e["trial_index"] is not None else -1
                        ),
                        "message": str(e["message"] or ""),
                        "data": json.dumps(e["data"] or {}, default=str),
                    }
                    for e in s.events.to_dict("records")
                ]
                db.add(row)
                db.flush()
                if ev:
                    db.execute(insert(EventRow), ev)
            else:
                row.started_at = row.started_at or None
                db.add(row)
                db.flush()
            if analysis is not None:
                self._store_analysis(db, row, analysis)

    @staticmethod
    def _delete_children(db: Session, sid: str) -> None:
        for tbl in (TrialRow, MetricRow, EventRow):
            db.execute(delete(tbl).where(tbl.session_id == sid))

    def store_analysis(self, session_id: str, analysis: dict) -> None:
        """Store (replace) the trials and metrics of :func:`scores.analyze_session`."""
        with Session(self.engine) as db, db.begin():
            row = db.get(SessionRow, session_id)
            if row is None:
                raise CatalogError(f"session {session_id!r} is not in the catalog")
            for tbl in (TrialRow, MetricRow):
                db.execute(delete(tbl).where(tbl.session_id == session_id))
            self._store_analysis(db, row, analysis)

    @staticmethod
    def _store_analysis(db: Session, row: SessionRow, analysis: dict) -> None:
        from rehabdata.analysis.scores import UNITS

        sid = row.session_id
        trials, metrics = [], []
        for t in analysis["trials"]:
            trials.append(
                {
                    "session_id": sid,
                    "trial_index": t["trial_index"],
                    "t_start_s": _num(t.get("t_start_s")),
                    "duration_s": _num(t.get("duration_s")),
                    "assisted": bool(t["assisted"]),
                    "assist_level": int(t["assist_level"]),
                    "success": _num(t["metrics"].get("success")),
                    "score": _num(t["score"]),
                }
            )
            for k, v in t["metrics"].items():
                metrics.append(
                    {
                        "session_id": sid,
                        "trial_index": t["trial_index"],
                        "assisted": bool(t["assisted"]),
                        "name": k,
                        "value": _num(v),
                        "unit": UNITS.get(k, ""),
                    }
                )
        summ = analysis["summary"]
        for cls, assisted in (("unassisted", False), ("assisted", True)):
            part = summ[cls]
            for k, v in part["metrics"].items():
                metrics.append(
                    {
                        "session_id": sid,
                        "trial_index": -1,
                        "assisted": assisted,
                        "name": k,
                        "value": _num(v),
                        "unit": UNITS.get(k, ""),
                    }
                )
            for name in ("score", "moved_fraction"):
                metrics.append(
                    {
                        "session_id": sid,
                        "trial_index": -1,
                        "assisted": assisted,
                        "name": name,
                        "value": _num(part.get(name)),
                        "unit": "",
                    }
                )
        for k, v in (summ.get("split_half") or {}).items():
            for half, val in (("a", v[0]), ("b", v[1])):
                metrics.append(
                    {
                        "session_id": sid,
                        "trial_index": -2 if half == "a" else -3,
                        "assisted": False,
                        "name": k,
                        "value": _num(val),
                        "unit": UNITS.get(k, ""),
                    }
                )
        for k, v in (summ.get("bootstrap_se") or {}).items():
            metrics.append(
                {
                    "session_id": sid,
                    "trial_index": -4,  # bootstrap SE of the unassisted session value
                    "assisted": False,
                    "name": k,
                    "value": _num(v),
                    "unit": UNITS.get(k, ""),
                }
            )
        if trials:
            db.execute(insert(TrialRow), trials)
        if metrics:
            db.execute(insert(MetricRow), metrics)
        d = summ["dose"]
        row.active_minutes = _num(d["active_minutes"])
        row.repetitions = int(d["repetitions"])
        levels = [t["assist_level"] for t in analysis["trials"]]
        row.mean_assist_level = sum(levels) / len(levels) if levels else None
        row.score_unassisted = _num(summ["unassisted"]["score"])
        row.score_assisted = _num(summ["assisted"]["score"])
        row.analysed = True

    # ------------------------------------------------------------------------------- queries

    def patients(self) -> list[dict]:
        with Session(self.engine) as db:
            out = []
            for p in db.execute(select(Patient).order_by(Patient.patient_id)).scalars():
                starts = [
                    s
                    for s in db.execute(
                        select(SessionRow.started_at).where(SessionRow.patient_id == p.patient_id)
                    ).scalars()
                    if s
                ]
                n = db.query(SessionRow).filter(SessionRow.patient_id == p.patient_id).count()
                out.append(
                    {
                        "patient_id": p.patient_id,
                        "n_sessions": n,
                        "first_session": min(starts) if starts else None,
                        "last_session": max(starts) if starts else None,
                    }
                )
            return out

    def sessions(self, patient_id: str | None = None) -> list[dict]:
        with Session(self.engine) as db:
            q = select(SessionRow)
            if patient_id is not None:
                q = q.where(SessionRow.patient_id == patient_id)
            rows = db.execute(q).scalars().all()
            grades = _assistance(db, patient_id=patient_id)
            out = [_session_dict(r, grades.get(r.session_id)) for r in rows]
        # in time order, not text order: a start written with an offset (+09:00) sorted by its
        # local hour among the others' UTC ones, and progress took the wrong session for last
        out.sort(key=lambda r: (start_time(r["started_at"]), r["session_id"]))
        return out

    def session(self, session_id: str) -> dict:
        with Session(self.engine) as db:
            r = db.get(SessionRow, session_id)
            if r is None:
                raise CatalogError(f"session {session_id!r} is not in the catalog")
            return _session_dict(r, _assistance(db, session_id=session_id).get(session_id))

    def trials(self, session_id: str) -> list[dict]:
        with Session(self.engine) as db:
            trows = db.execute(
                select(TrialRow)
                .where(TrialRow.session_id == session_id)
                .order_by(TrialRow.trial_index)
            ).scalars()
            out = {
                t.trial_index: {
                    "trial_index": t.trial_index,
                    "t_start_s": t.t_start_s,
                    "duration_s": t.duration_s,
                    "assisted": t.assisted,
                    "assist_level": t.assist_level,
                    "success": t.success,
                    "score": _nan(t.score),
                    "metrics": {},
                }
                for t in trows
            }
            for mrow in db.execute(
                select(MetricRow).where(
                    MetricRow.session_id == session_id, MetricRow.trial_index >= 0
                )
            ).scalars():
                if mrow.trial_index in out:
                    out[mrow.trial_index]["metrics"][mrow.name] = _nan(mrow.value)
        return list(out.values())

    def metrics(self, patient_id: str | None = None, session_id: str | None = None) -> pd.DataFrame:
        q = select(
            MetricRow.session_id,
            SessionRow.patient_id,
            SessionRow.started_at,
            MetricRow.trial_index,
            MetricRow.assisted,
            MetricRow.name,
            MetricRow.value,
            MetricRow.unit,
        ).join(SessionRow, SessionRow.session_id == MetricRow.session_id)
        if patient_id is not None:
            q = q.where(SessionRow.patient_id == patient_id)
        if session_id is not None:
            q = q.where(MetricRow.session_id == session_id)
        with self.engine.connect() as c:
            df = pd.DataFrame(c.execute(q).all(), columns=[
                "session_id", "patient_id", "started_at", "trial_index", "assisted", "name",
                "value", "unit",
            ])  # fmt: skip
        df["value"] = df["value"].astype(float)
        return df

    def events(self, session_id: str, kinds: list[str] | None = None) -> list[dict]:
        q = select(EventRow).where(EventRow.session_id == session_id).order_by(EventRow.t_ns)
        if kinds:
            q = q.where(EventRow.kind.in_(list(kinds)))
        with Session(self.engine) as db:
            return [
                {
                    "session_id": e.session_id,
                    "t_ns": e.t_ns,
                    "tick": e.tick,
                    "kind": e.kind,
                    "trial_index": e.trial_index,
                    "message": e.message,
                    "data": json.loads(e.data or "{}"),
                }
                for e in db.execute(q).scalars()
            ]

    def notes(self, patient_id: str, session_id: str | None = None) -> list[dict]:
        q = select(NoteRow).where(NoteRow.patient_id == patient_id).order_by(NoteRow.id)
        if session_id is not None:
            q = q.where(NoteRow.session_id == session_id)
        with Session(self.engine) as db:
            return [
                {
                    "id": n.id,
                    "patient_id": n.patient_id,
                    "session_id": n.session_id,
                    "author": n.author,
                    "created_at": n.created_at,
                    "text": n.text,
                }
                for n in db.execute(q).scalars()
            ]

    def add_note(
        self, patient_id: str, text: str, author: str = "", session_id: str | None = None
    ) -> int:
        if not text.strip():
            raise CatalogError("a note needs some text")
        with Session(self.engine) as db, db.begin():
            if db.get(Patient, patient_id) is None:
                raise CatalogError(f"patient {patient_id!r} is not in the catalog")
            n = NoteRow(
                patient_id=patient_id,
                session_id=session_id,
                author=author,
                created_at=_now(),
                text=text,
            )
            db.add(n)
            db.flush()
            return int(n.id)

    def split_halves(self, patient_id: str) -> pd.DataFrame:
        """Odd/even-trial split-half session values (rows trial_index -2 and -3)."""
        df = self.metrics(patient_id=patient_id)
        return df[df["trial_index"].isin([-2, -3])]


def _nan(v):
    return float("nan") if v is None else v


def _assistance(
    db: Session, *, patient_id: str | None = None, session_id: str | None = None
) -> dict[str, float]:
    """Per session, the mean :data:`rehabdata.analysis.scores.ASSISTANCE_GRADE` of its trials
    (0 no help .. 2 the robot moves the hand), from the trials table: computed when asked, so
    a catalog indexed before this measure existed has it too."""
    from rehabdata.analysis.scores import ASSISTANCE_GRADE

    grade = case(*((TrialRow.assist_level == lv, g) for lv, g in ASSISTANCE_GRADE.items()), else_=0)
    q = select(TrialRow.session_id, func.avg(grade)).group_by(TrialRow.session_id)
    if session_id is not None:
        q = q.where(TrialRow.session_id == session_id)
    elif patient_id is not None:
        q = q.join(SessionRow, SessionRow.session_id == TrialRow.session_id).where(
            SessionRow.patient_id == patient_id
        )
    return {sid: float(v) for sid, v in db.execute(q) if v is not None}


def same_folder(a: str | Path, b: str | Path) -> bool:
    """``a`` and ``b`` name one folder (spelt relative or absolute, through a link or not)."""
    try:
        return os.path.samefile(a, b)
    except OSError:  # (one is gone)
        return Path(a).resolve() == Path(b).resolve()


def _is_session(path: str | Path) -> bool:
    """``path`` is a session folder (one holding a manifest or a session.mcap): still there, for
    a catalog row's path of a folder since moved."""
    p = Path(path)
    return (p / "manifest.json").is_file() or (p / "session.mcap").is_file()


def _session_dict(r: SessionRow, mean_assistance: float | None = None) -> dict:
    return {
        "session_id": r.session_id,
        "patient_id": r.patient_id,
        "path": r.path,
        "started_at": r.started_at,
        "duration_s": r.duration_s,
        "robot": r.robot,
        "n_trials": r.n_trials,
        "n_events": r.n_events,
        "n_safety_events": r.n_safety_events,
        "status": r.status,
        "error": r.error,
        "active_minutes": r.active_minutes,
        "repetitions": r.repetitions,
        "mean_assist_level": r.mean_assist_level,
        "mean_assistance": mean_assistance,
        "score_unassisted": _nan(r.score_unassisted),
        "score_assisted": _nan(r.score_assisted),
        "analysed": r.analysed,
    }


class _NoBar:
    def advance(self) -> None:
        pass

    def close(self) -> None:
        pass


class _RichBar:
    def __init__(self, total: int, label: str) -> None:
        from rich.console import Console
        from rich.progress import Progress

        self.p = Progress(console=Console(stderr=True), transient=True)
        self.p.start()
        self.task = self.p.add_task(label, total=total)

    def advance(self) -> None:
        self.p.advance(self.task)

    def close(self) -> None:
        self.p.stop()


def _progress(enabled: bool, total: int, label: str):
    return _RichBar(total, label) if enabled and total > 1 else _NoBar()
