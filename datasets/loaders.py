"""Load a recorded session into pandas DataFrames, from its MCAP or its LeRobot dataset.

Both loaders return a :class:`LoadedSession` with the same layout (docs/formats.md):

- ``frames``: one row per tick, columns :func:`rehabdata.schema.column_names` (units in the
  names, e.g. ``hand_pos_x_m``), dtypes as recorded;
- ``events``: columns of :data:`rehabdata.schema.EVENT_FIELDS` (``data`` a dict);
- ``trials``: trial_index, t_start_ns, t_end_ns, n_frames, exercise_id, assist_level (median);
- ``meta``: the manifest (when present) plus ``fs`` [Hz] and ``source``.

The LeRobot dataset holds only trial frames (one episode per trial) and no event stream, so
``load_session_lerobot`` gives the trial frames and TRIAL_START/TRIAL_END events derived from
the episodes; ``load_session_mcap(path, trials_only=True)`` gives exactly the same frames and
trials. :func:`load_session` uses the MCAP (the archive) unless asked otherwise.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from rehabdata import schema
from rehabdata.errors import UserError

EVENT_COLUMNS = list(schema.EVENT_FIELDS)
TRIAL_COLUMNS = ["trial_index", "t_start_ns", "t_end_ns", "n_frames", "exercise_id", "assist_level"]


class SessionLoadError(UserError):
    """A session folder or file cannot be loaded."""


@dataclass
class LoadedSession:
    frames: pd.DataFrame
    events: pd.DataFrame
    trials: pd.DataFrame
    meta: dict[str, Any] = field(default_factory=dict)
    complete: bool = True


def frames_dataframe(frames: np.ndarray) -> pd.DataFrame:
    """Structured :data:`schema.FRAME_DTYPE` frames -> the flat, unit-named DataFrame."""
    cols = schema.frames_to_columns(frames)
    return pd.DataFrame({k: np.ascontiguousarray(v) for k, v in cols.items()})


def trials_table(frames: np.ndarray) -> pd.DataFrame:
    """One row per contiguous run of ``trial_index >= 0``."""
    ti = np.asarray(frames["trial_index"])
    rows = []
    if ti.size:
        change = np.flatnonzero(np.diff(ti) != 0) + 1
        bounds = np.concatenate(([0], change, [ti.size]))
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            if ti[a] < 0:
                continue
            rows.append(
                {
                    "trial_index": int(ti[a]),
                    "t_start_ns": int(frames["t_ns"][a]),
                    "t_end_ns": int(frames["t_ns"][b - 1]),
                    "n_frames": int(b - a),
                    "exercise_id": int(frames["exercise_id"][a]),
                    "assist_level": float(np.median(frames["assist_level"][a:b])),
                }
            )
    return pd.DataFrame(rows, columns=TRIAL_COLUMNS)


def _events_dataframe(events: list[dict[str, Any]]) -> pd.DataFrame:
    return pd.DataFrame(
        [{k: e.get(k) for k in EVENT_COLUMNS} for e in events], columns=EVENT_COLUMNS
    )


def _fs(frames: np.ndarray, meta: dict[str, Any]) -> float:
    for key in ("fs", "rate_hz"):
        if meta.get(key):
            return float(meta[key])
    t = np.asarray(frames["t_ns"], dtype=np.int64)
    d = np.diff(t)
    d = d[d > 0]
    return float(1e9 / np.median(d)) if d.size else float("nan")


def _folder_and_manifest(path: Path) -> tuple[Path, dict[str, Any]]:
    folder = path.parent if path.is_file() else path
    man = folder / "manifest.json"
    if man.is_file():
        try:
            m = json.loads(man.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise SessionLoadError(f"{man}: unreadable manifest: {e}") from None
        if not isinstance(m, dict):
            raise SessionLoadError(
                f"{man}: not a session manifest (a JSON {type(m).__name__}, not an object)"
            )
        return folder, m
    return folder, {}


def _read_parquet(path: Path) -> Any:
    """``pyarrow.parquet.read_table``, an unreadable file being one :class:`SessionLoadError`."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as e:
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        why = why.replace(f"Could not open Parquet input source '{path}': ", "")
        raise SessionLoadError(f"{path}: unreadable parquet file ({why})") from None


def _build(fr: np.ndarray, events: list[dict], meta: dict, complete: bool) -> LoadedSession:
    meta = dict(meta)
    meta["fs"] = _fs(fr, meta)
    return LoadedSession(
        frames_dataframe(fr), _events_dataframe(events), trials_table(fr), meta, complete
    )


def structured_mcap(path: str | Path) -> tuple[np.ndarray, list[dict], dict, bool]:
    """Frames (FRAME_DTYPE), events, merged metadata and completeness of a session MCAP."""
    from rehabdata.recorders.mcap_reader import read_mcap

    p = Path(path)
    folder, manifest = _folder_and_manifest(p)
    mcap = p if p.is_file() else folder / "session.mcap"
    if not mcap.is_file():
        raise SessionLoadError(f"{folder}: no session.mcap")
    s = read_mcap(mcap)
    meta = {**{k: v for k, v in s.info.items() if k != "phase"}, **manifest, "source": "mcap"}
    return s.frames, list(s.events), meta, bool(s.complete)


def load_session_mcap(path: str | Path, *, trials_only: bool = False) -> LoadedSession:
    """Load ``session.mcap`` of a session folder (or the file itself), complete or truncated."""
    fr, events, meta, complete = structured_mcap(path)
    if trials_only:
        fr = fr[fr["trial_index"] >= 0]
    return _build(fr, events, meta, complete)


def structured_lerobot(path: str | Path) -> tuple[np.ndarray, dict]:
    """Frames (FRAME_DTYPE, trial frames only) and metadata of a session's LeRobot dataset."""
    p = Path(path)
    root = p if (p / "meta" / "info.json").is_file() else p / "lerobot"
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise SessionLoadError(f"{p}: no LeRobot dataset (meta/info.json missing)")
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise SessionLoadError(f"{info_path}: unreadable LeRobot info: {e}") from None
    if not isinstance(info, dict):
        raise SessionLoadError(f"{info_path}: not a LeRobot info.json (not a JSON object)")
    version = (info.get("rehabdata") or {}).get("schema_version", schema.SCHEMA_VERSION)
    schema.check_schema_version(version, str(info_path))
    files = _data_files(root, info)
    if files:
        tables = [_read_parquet(f) for f in files]
        n = sum(t.num_rows for t in tables)
    else:
        tables, n = [], 0
    fr = schema.empty_frames(n)
    for f in schema.FRAME_FIELDS:
        key = schema.lerobot_key(f)
        if not tables:
            break
        parts = []
        for t, fpath in zip(tables, files, strict=True):
            if key not in t.column_names:
                raise SessionLoadError(f"{fpath}: not a rehabdata LeRobot file (no column {key})")
            col = t.column(key).combine_chunks()
            if f.shape == (1,):
                parts.append(col.to_numpy(zero_copy_only=False))
            else:
                flat = col.flatten().to_numpy(zero_copy_only=False)
                parts.append(flat.reshape(-1, *f.shape))
        fr[f.name] = np.concatenate(parts).astype(f.dtype, copy=False)
    ids, patients = _episode_columns(root, ["rehab/session_id", "rehab/patient_id"])
    sessions = {str(v) for v in ids if v}
    if n:
        order = np.argsort(fr["tick"], kind="stable")
        fr = fr[order]
    # the episodes of many sessions (an export): named so, or, in a dataset from before the
    # episodes named their session, one tick twice
    if len(sessions) > 1 or (n and np.any(np.diff(fr["tick"]) == 0)):
        raise SessionLoadError(
            f"{root}: holds the episodes of more than one session (an export, say), not "
            "one session's; load it with lerobot's LeRobotDataset, or load each session "
            "from its own folder"
        )
    _, manifest = _folder_and_manifest(root.parent)
    meta = {**manifest, "fs": float(info.get("fps")), "source": "lerobot"}
    # a dataset without its session folder (an export of one session): named by its episodes
    pats = {str(v) for v in patients if v}
    for key, named in (("session_id", sessions), ("patient_id", pats)):
        if not meta.get(key) and len(named) == 1:
            meta[key] = next(iter(named))
    if isinstance(info.get("robot_type"), str):  # (the robot's kind, when no manifest says more)
        meta.setdefault("robot_type", info["robot_type"])
    return fr, meta


def _data_files(root: Path, info: dict) -> list[Path]:
    """The data files of the dataset's committed episodes: those its episodes table names (a
    missing one is an error: an episode lost, which a glob skipped in silence), else, for a
    table without file columns, the first ``total_episodes`` files found (an orphan written
    after the last commit left out)."""
    from rehabdata.recorders.lerobot_writer import DATA_PATH

    n_ep = int(info.get("total_episodes", 0))
    eps, chunks, numbers = _episode_columns(
        root, ["episode_index", "data/chunk_index", "data/file_index"]
    )
    if eps and len(eps) == len(chunks) == len(numbers):
        # (only committed episodes: the table is written before info.json, the commit)
        named = sorted({
            (int(c), int(f))
            for e, c, f in zip(eps, chunks, numbers, strict=True)
            if int(e) < n_ep
        })  # fmt: skip
        path = str(info.get("data_path") or DATA_PATH)
        files = [root / path.format(chunk_index=c, file_index=f) for c, f in named]
        for f in files:
            if not f.is_file():
                raise SessionLoadError(
                    f"{f}: missing, though the episodes table names it (an episode's frames "
                    "are lost)"
                )
        return files
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    n_ep = int(info.get("total_episodes", len(files)))
    return files[:n_ep] if len(files) > n_ep else files


def _episode_columns(root: Path, columns: list[str]) -> list[list[Any]]:
    """``columns`` of the episodes table, each a list over its rows; empty lists where the
    table lacks one (a dataset written before it, or by lerobot's own writer)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out: list[list[Any]] = [[] for _ in columns]
    for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        try:
            tab = pq.read_table(f, columns=columns)
        except (OSError, ValueError, KeyError, pa.ArrowException):
            continue  # (no such column: nothing recorded; the frames were read already)
        for o, c in zip(out, columns, strict=True):
            o.extend(tab.column(c).to_pylist())
    return out


def _episode_channel_widths(path: str | Path) -> dict[int, float]:
    """Trial index -> channel width [m] from the episodes table (``rehab/channel_width``, NaN
    or absent when not recorded)."""
    p = Path(path)
    root = p if (p / "meta" / "info.json").is_file() else p / "lerobot"
    trials, widths = _episode_columns(root, ["stats/rehab.trial_index/min", "rehab/channel_width"])
    out: dict[int, float] = {}
    for k, w in zip(trials, widths, strict=True):
        k = k[0] if isinstance(k, list) else k
        if k is not None and w is not None and math.isfinite(w):
            out[int(k)] = float(w)
    return out


def load_session_lerobot(path: str | Path) -> LoadedSession:
    """Load the ``lerobot/`` dataset of a session folder (or the dataset root itself)."""
    fr, meta = structured_lerobot(path)
    tr = trials_table(fr)
    widths = _episode_channel_widths(path)
    events = []
    for r in tr.itertuples():
        for kind, t in (("TRIAL_START", r.t_start_ns), ("TRIAL_END", r.t_end_ns)):
            w = widths.get(int(r.trial_index)) if kind == "TRIAL_START" else None
            tick = int(fr["tick"][np.searchsorted(fr["t_ns"], t)]) if len(fr) else 0
            events.append(
                {
                    "t_ns": int(t),
                    "tick": tick,
                    "kind": kind,
                    "trial_index": int(r.trial_index),
                    "message": f"trial {r.trial_index} {kind.split('_')[1].lower()} (derived)",
                    "data": {} if w is None else {"channel_width": w},
                }
            )
    s = _build(fr, events, meta, True)
    s.meta["fs"] = meta["fs"]
    return s


def load_session(path: str | Path, source: str = "auto") -> LoadedSession:
    """Load a session: ``source`` "mcap", "lerobot" or "auto" (MCAP, else LeRobot)."""
    p = Path(path)
    if not p.exists():
        raise SessionLoadError(f"{p}: no such session folder or file")
    if source == "mcap":
        return load_session_mcap(p)
    if source == "lerobot":
        return load_session_lerobot(p)
    if source != "auto":
        raise SessionLoadError(f"unknown source {source!r}: use mcap, lerobot or auto")
    folder = p.parent if p.is_file() else p
    if p.suffix == ".mcap" or (folder / "session.mcap").is_file():
        return load_session_mcap(p)
    if p.is_file() or not (
        (p / "lerobot").is_dir() or (p / "meta" / "info.json").is_file()
    ):  # neither an MCAP nor a LeRobot dataset: say what it is not, not what it lacks
        what = "a file" if p.is_file() else "a folder"
        raise SessionLoadError(f"{p}: {what}, not a session (no session.mcap, no lerobot/ dataset)")
    return load_session_lerobot(p)
