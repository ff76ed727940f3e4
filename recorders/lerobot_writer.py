"""Fast, crash-safe writer of LeRobot v3.0 datasets for camera-less data (pyarrow only).

The layout is the one lerobot 0.4.4 reads (``lerobot/datasets/utils.py``,
``lerobot_dataset.py``)::

    meta/info.json                          codebase_version "v3.0", fps, features, totals
    meta/stats.json                         aggregated stats per feature
    meta/tasks.parquet                      index = task string, column task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode (+ per-episode stats,
                                              rehab/channel_width: the trial's channel,
                                              rehab/session_id, rehab/patient_id: its session)
    data/chunk-CCC/file-FFF.parquet         one file per episode

Features come from :func:`rehabdata.schema.lerobot_features`, plus lerobot's defaults
``timestamp`` (float32, always ``frame_index / fps``, as lerobot defines it), ``frame_index``,
``episode_index``, ``index`` and ``task_index`` (int64). The measured time is the feature
``rehab.t_ns`` (int64 ns) beside the synthetic ``timestamp``.

Durability: one episode = one trial. :meth:`LeRobotFastWriter.add_episode` writes the episode's
data file, then the episodes table, tasks, stats and finally ``info.json`` (the commit point),
each to a temporary file that is fsynced and then ``os.replace``-d into place. A crash at any
moment leaves a dataset that loads with every earlier episode; a data file written after the
last commit is an orphan that :func:`reconcile` (run on resume and by ``rehab recover``)
removes. Nothing here imports lerobot or torch.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rehabdata import schema

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def dataset_features() -> dict[str, dict[str, Any]]:
    """The full LeRobot feature dict: frame features then lerobot's default features."""
    return {**schema.lerobot_features(), **DEFAULT_FEATURES}


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def read_info(path: Path) -> dict[str, Any]:
    """A dataset's ``meta/info.json``: a one-line UserError for a file that is no regular file
    (a pipe would never end a read), not JSON, not an object, or without a whole number of
    ``total_episodes``."""
    from rehabdata.errors import UserError, read_text_file

    try:
        info = json.loads(read_text_file(path, "LeRobot info.json"))
        n = info["total_episodes"]
        if isinstance(n, bool) or not isinstance(n, int):
            raise TypeError
    except (ValueError, TypeError, KeyError):
        raise UserError(
            f"{path}: not a LeRobot info.json (no whole number total_episodes)"
        ) from None
    return info


def temp_name(name: str) -> str:
    """The name of the temporary file :func:`atomic_write_bytes` writes ``name`` through."""
    return f".{name}.tmp"


def temp_of(name: str) -> str | None:
    """The file whose atomic write's temporary ``name`` is (:func:`temp_name`), else None."""
    if name.startswith(".") and name.endswith(".tmp") and len(name) > len(temp_name("")):
        return name[1:-4]
    return None


def atomic_write_bytes(path: Path, data: bytes, fsync: bool = True) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(temp_name(path.name))
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        if fsync:
            os.fsync(fh.fileno())
    os.replace(tmp, path)
    if fsync:
        fsync_dir(path.parent)


def atomic_write_parquet(path: Path, table: pa.Table, fsync: bool = True) -> None:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink, compression="snappy")
    atomic_write_bytes(path, sink.getvalue().to_pybytes(), fsync)


def _column(values: np.ndarray, shape: list[int]) -> pa.Array:
    values = np.ascontiguousarray(values)
    if list(shape) == [1]:
        return pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), int(shape[0]))


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Per-element min, max, mean, std, count and quantiles over the frames (axis 0).

    The same statistics as lerobot's ``compute_stats.get_feature_stats`` for vectors (its
    quantiles come from histograms, these are exact ``np.quantile`` values).
    """
    a = values.reshape(len(values), -1)
    is_int = np.issubdtype(a.dtype, np.integer) or a.dtype == np.bool_
    af = a.astype(np.float64)
    out = {
        "min": a.min(axis=0).astype(np.int64 if is_int else np.float64),
        "max": a.max(axis=0).astype(np.int64 if is_int else np.float64),
        "mean": af.mean(axis=0),
        "std": af.std(axis=0),
        "count": np.array([len(a)], dtype=np.int64),
    }
    qs = np.quantile(af, QUANTILES, axis=0)
    for q, v in zip(QUANTILES, qs, strict=True):
        out[f"q{round(q * 100):02d}"] = v
    return out


def aggregate_stats(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict:
    """Combine per-episode stats (lerobot ``aggregate_feature_stats``: pooled mean/variance,
    count-weighted quantiles)."""
    out: dict[str, dict[str, np.ndarray]] = {}
    if not per_episode:
        return out
    for key in per_episode[0]:
        sts = [e[key] for e in per_episode]
        counts = np.array([s["count"][0] for s in sts], dtype=np.float64)
        total = counts.sum()
        w = counts[:, None]
        means = np.stack([s["mean"] for s in sts])
        var = np.stack([s["std"] ** 2 for s in sts])
        mean = (means * w).sum(axis=0) / total
        variance = ((var + (means - mean) ** 2) * w).sum(axis=0) / total
        agg = {
            "min": np.min(np.stack([s["min"] for s in sts]), axis=0),
            "max": np.max(np.stack([s["max"] for s in sts]), axis=0),
            "mean": mean,
            "std": np.sqrt(variance),
            "count": np.array([int(total)], dtype=np.int64),
        }
        for q in sts[0]:
            if q.startswith("q"):
                agg[q] = (np.stack([s[q] for s in sts]) * w).sum(axis=0) / total
        out[key] = agg
    return out


def _stats_to_json(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def _stats_from_row(row: dict[str, Any], keys: list[str]) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    for k in keys:
        d = {}
        for s in (
            "min",
            "max",
            "mean",
            "std",
            "count",
            *[f"q{round(q * 100):02d}" for q in QUANTILES],
        ):
            v = row.get(f"stats/{k}/{s}")
            if v is not None:
                d[s] = np.asarray(v)
        out[k] = d
    return out


class LeRobotFastWriter:
    """Append episodes (one per trial) to a LeRobot v3.0 dataset at ``root``, durably.

    A new ``root`` is created; an existing dataset written by this class is resumed (after
    :func:`reconcile`). Episodes are committed one at a time; there is no ``finalize``.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        fps: int,
        robot_type: str,
        repo_id: str = "rehabdata/session",
        fsync: bool = True,
    ) -> None:
        self.root = Path(root)
        self.repo_id = repo_id
        self.fsync = fsync
        self.features = dataset_features()
        self._frame_keys = [
            (f.name, schema.lerobot_key(f), list(f.shape)) for f in schema.FRAME_FIELDS
        ]
        info_path = self.root / "meta" / "info.json"
        if info_path.exists():
            reconcile(self.root)
            self.info = json.loads(info_path.read_text())
            if int(self.info["fps"]) != int(fps):
                raise ValueError(f"{self.root}: dataset fps {self.info['fps']} != {fps}")
            tasks_path = self.root / "meta" / "tasks.parquet"
            tasks = pq.read_table(tasks_path).to_pandas() if tasks_path.exists() else None
            self.tasks = (
                {}
                if tasks is None
                else {str(t): int(i) for t, i in zip(tasks.index, tasks["task_index"], strict=True)}
            )
            ep_path = self.root / EPISODES_PATH
            self._episode_rows = pq.read_table(ep_path).to_pylist() if ep_path.exists() else []
            for r in self._episode_rows:  # (rows of a dataset written before these columns)
                r.setdefault("rehab/session_id", "")
                r.setdefault("rehab/patient_id", "")
            keys = list(self.features)
            self._episode_stats = [_stats_from_row(r, keys) for r in self._episode_rows]
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            if any(self.root.iterdir()):
                raise FileExistsError(f"{self.root}: exists and is not a LeRobot dataset")
            self.info = {
                "codebase_version": CODEBASE_VERSION,
                "robot_type": robot_type,
                "total_episodes": 0,
                "total_frames": 0,
                "total_tasks": 0,
                "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200,
                "fps": int(fps),
                "splits": {},
                "data_path": DATA_PATH,
                "video_path": None,
                "features": self.features,
                "rehabdata": {"schema_version": schema.SCHEMA_VERSION, "writer": "fast"},
            }
            self.tasks = {}
            self._episode_rows = []
            self._episode_stats = []
            # an empty, committed dataset: the folder is well-formed before the first episode
            atomic_write_bytes(info_path, json.dumps(self.info, indent=4).encode(), fsync)

    @property
    def total_episodes(self) -> int:
        return int(self.info["total_episodes"])

    @property
    def total_frames(self) -> int:
        return int(self.info["total_frames"])

    def add_episode(
        self,
        frames: np.ndarray,
        task: str,
        channel_width: float = math.nan,
        *,
        session_id: str = "",
        patient_id: str = "",
    ) -> int:
        """Write one episode (all frames of one trial) and commit it; returns its index.
        ``channel_width``: the full width [m] of the channel the trial was held in (its
        TRIAL_START event's; 0 for none, NaN when not known). ``session_id``, ``patient_id``:
        the session the trial was recorded in (an export holds the episodes of many)."""
        n = len(frames)
        if n == 0:
            raise ValueError("an episode needs at least one frame")
        if frames.dtype != schema.FRAME_DTYPE:
            raise TypeError(f"frames must have schema.FRAME_DTYPE, not {frames.dtype}")
        ep = self.total_episodes
        start = self.total_frames
        if task not in self.tasks:
            self.tasks[task] = len(self.tasks)
        task_index = self.tasks[task]
        fps = int(self.info["fps"])
        frame_index = np.arange(n, dtype=np.int64)
        cols: dict[str, np.ndarray] = {key: frames[name] for name, key, _ in self._frame_keys}
        cols["timestamp"] = (frame_index / fps).astype(np.float32)
        cols["frame_index"] = frame_index
        cols["episode_index"] = np.full(n, ep, dtype=np.int64)
        cols["index"] = np.arange(start, start + n, dtype=np.int64)
        cols["task_index"] = np.full(n, task_index, dtype=np.int64)
        table = pa.table({k: _column(cols[k], ft["shape"]) for k, ft in self.features.items()})
        chunk, file = divmod(ep, CHUNKS_SIZE)
        data_rel = DATA_PATH.format(chunk_index=chunk, file_index=file)
        atomic_write_parquet(self.root / data_rel, table, self.fsync)

        stats = {k: feature_stats(np.asarray(cols[k])) for k in self.features}
        row: dict[str, Any] = {
            "episode_index": ep,
            "tasks": [task],
            "length": n,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": start,
            "dataset_to_index": start + n,
            "rehab/channel_width": float(channel_width),
            "rehab/session_id": str(session_id),
            "rehab/patient_id": str(patient_id),
        }
        for k, st in stats.items():
            for s, v in st.items():
                row[f"stats/{k}/{s}"] = np.asarray(v).tolist()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        rows = [*self._episode_rows, row]
        all_stats = [*self._episode_stats, stats]
        # pooled statistics are count-weighted, so the running aggregate merges with one more
        # episode exactly as a fresh aggregate over all of them (no O(episodes) work per commit)
        prev = getattr(self, "_agg", None)
        agg = aggregate_stats([prev, stats] if prev else all_stats)
        self._commit(rows, all_stats, total_frames=start + n, agg=agg)
        return ep

    def _commit(
        self, rows: list[dict], all_stats: list[dict], total_frames: int, agg: dict | None = None
    ) -> None:
        atomic_write_parquet(self.root / EPISODES_PATH, pa.Table.from_pylist(rows), self.fsync)
        if len(self.tasks) != getattr(self, "_tasks_written", -1):
            write_tasks(self.root, self.tasks, self.fsync)
            self._tasks_written = len(self.tasks)
        stats = agg if agg is not None else aggregate_stats(all_stats)
        self._agg = stats
        atomic_write_bytes(
            self.root / "meta" / "stats.json",
            json.dumps(_stats_to_json(stats), indent=1).encode(),
            self.fsync,
        )
        info = dict(self.info)
        info["total_episodes"] = len(rows)
        info["total_frames"] = total_frames
        info["total_tasks"] = len(self.tasks)
        info["splits"] = {"train": f"0:{len(rows)}"}
        atomic_write_bytes(
            self.root / "meta" / "info.json", json.dumps(info, indent=4).encode(), self.fsync
        )
        self.info = info
        self._episode_rows = rows
        self._episode_stats = all_stats

    def close(self) -> dict[str, int]:
        """Nothing is buffered: every committed episode is already on disk."""
        return {"episodes": self.total_episodes, "frames": self.total_frames}


def write_tasks(root: Path, tasks: dict[str, int], fsync: bool = True) -> None:
    """``meta/tasks.parquet`` as lerobot writes it: a pandas frame indexed by task string."""
    import pandas as pd

    names = sorted(tasks, key=tasks.get)
    df = pd.DataFrame({"task_index": np.array([tasks[t] for t in names], dtype=np.int64)})
    df.index = pd.Index(names)
    atomic_write_parquet(root / "meta" / "tasks.parquet", pa.Table.from_pandas(df), fsync)


def reconcile(root: str | Path) -> dict[str, int]:
    """Bring a dataset back to its last committed episode (after a crash).

    ``info.json`` is the commit point: data files of episodes at or beyond
    ``total_episodes``, extra rows of the episodes table and temporary files are removed.
    Returns the counts of what was kept and removed.
    """
    root = Path(root)
    info_path = root / "meta" / "info.json"
    removed = 0
    for tmp in root.rglob(".*.tmp"):
        tmp.unlink(missing_ok=True)
        removed += 1
    if not info_path.exists():
        return {"episodes": 0, "frames": 0, "removed": removed}
    info = json.loads(info_path.read_text())
    total = int(info["total_episodes"])
    for p in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        chunk = int(p.parent.name.split("-")[1])
        file = int(p.stem.split("-")[1])
        if chunk * CHUNKS_SIZE + file >= total:
            p.unlink()
            removed += 1
    ep_path = root / EPISODES_PATH
    if ep_path.exists():
        t = pq.read_table(ep_path)
        if t.num_rows > total:
            removed += t.num_rows - total
            t = t.slice(0, total)
            atomic_write_parquet(ep_path, t)
        # the stats and tasks a commit writes before info.json: those of the committed episodes
        # (a crash between them and info.json left the uncommitted episode's in them)
        _restore_stats(root, info, t.to_pylist())
        _restore_tasks(root, int(info.get("total_tasks", 0)))
    return {"episodes": total, "frames": int(info["total_frames"]), "removed": removed}


def _restore_stats(root: Path, info: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    """``meta/stats.json`` from the committed episodes' rows, where it counts other frames."""
    path = root / "meta" / "stats.json"
    try:
        counted = json.loads(path.read_text())["index"]["count"]
        counted = int(np.asarray(counted).ravel()[0])
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        counted = -1
    if not rows:  # (no episode committed: a new dataset has no stats)
        path.unlink(missing_ok=True)
        return
    if counted == int(info["total_frames"]):
        return
    keys = list(info.get("features") or {})
    stats = aggregate_stats([_stats_from_row(r, keys) for r in rows])
    atomic_write_bytes(path, json.dumps(_stats_to_json(stats), indent=1).encode())


def _restore_tasks(root: Path, total_tasks: int) -> None:
    """``meta/tasks.parquet`` cut to the ``total_tasks`` committed (a task is numbered when
    first used, so an uncommitted episode's new task is the last)."""
    path = root / "meta" / "tasks.parquet"
    if not path.exists():
        return
    tasks = pq.read_table(path).to_pandas()
    if len(tasks) > total_tasks:
        kept = tasks[tasks["task_index"] < total_tasks]
        write_tasks(
            root, {str(t): int(i) for t, i in zip(kept.index, kept["task_index"], strict=True)}
        )
