"""Rerun replay of a recorded session, and the live view the recorder process feeds.

Everything is logged column-wise with ``rr.send_columns`` (one call per entity per batch, never a
per-frame ``rr.log``) on one timeline, ``time`` (seconds since the first frame, from ``t_ns``).
The tick index is a series (``series/time/tick``); a second timeline would add 8 bytes per frame
to every entity (a third of the .rrd).

Entity layout (:func:`frame_entity_paths` lists the per-frame ones):

- ``world/workspace``: the robot's reachable workspace boundary (static line strip).
- ``world/robot/links``: the linkage polyline of every frame (``kinematics.link_points``).
- ``world/hand`` and ``world/hand_track``: the handle position of every frame; the blueprint
  shows ``hand_track`` over the last few seconds so it draws a trail.
- ``world/target``: the target of every frame.
- ``world/channel``: per trial, the target path and the walls of a channel around it.
- ``series/<group>/<field>``: every frame field of :data:`rehabdata.schema.FRAME_FIELDS` except
  ``t_ns`` (the timeline), path from :func:`rehabdata.schema.rerun_path`.
- ``events``: the event stream as a ``TextLog``.

The input side is one adapter, :func:`load_replay_input`, which turns a session folder into a
:class:`ReplayInput` (flat columns named by :func:`rehabdata.schema.column_names`, events,
robot model).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata import schema
from rehabdata.config import Config, config_from_dict
from rehabdata.errors import UserError
from rehabdata.kinematics import FiveBar, Serial2R, robot_from_config

TIMELINE = "time"
#: Frame fields that are not logged as series: ``t_ns`` is the ``time`` timeline.
INDEX_FIELDS = ("t_ns",)
#: Half-width of the level-2 channel [m] drawn around a trial's path when neither its
#: TRIAL_START event nor the session's config tells it (the config's default width, halved).
CHANNEL_HALF_WIDTH_M = 0.01
TRAIL_SECONDS = 3.0

# Okabe-Ito palette (colour-blind safe), RGB
OKABE_ITO = {
    "black": (0, 0, 0),
    "orange": (230, 159, 0),
    "sky": (86, 180, 233),
    "green": (0, 158, 115),
    "yellow": (240, 228, 66),
    "blue": (0, 114, 178),
    "vermillion": (213, 94, 0),
    "purple": (204, 121, 167),
    "grey": (153, 153, 153),
}


class ReplayError(UserError):
    """A session cannot be replayed: missing, unreadable or empty."""


@dataclass
class ReplayInput:
    """What a replay needs: flat frame columns, events, the robot and the session's name."""

    columns: dict[str, np.ndarray]
    events: list[dict[str, Any]] = field(default_factory=list)
    robot: FiveBar | Serial2R = field(default_factory=FiveBar)
    name: str = "session"
    #: the channel's half-width [m] for a level-2 trial whose TRIAL_START event lacks it
    channel_half_width: float = CHANNEL_HALF_WIDTH_M

    @property
    def n_frames(self) -> int:
        return len(self.columns[_col("tick")])

    @classmethod
    def from_frames(
        cls,
        frames: np.ndarray,
        events: Iterable[Mapping[str, Any]] = (),
        cfg: Config | None = None,
        name: str = "session",
    ) -> ReplayInput:
        """From a structured ``FRAME_DTYPE`` array (the recorder's batches, tests)."""
        cfg = cfg or Config()
        return cls(
            columns={
                k: np.ascontiguousarray(v) for k, v in schema.frames_to_columns(frames).items()
            },
            events=[dict(e) for e in events],
            robot=robot_from_config(cfg.robot),
            name=name,
            channel_half_width=cfg.impedance.channel_width / 2,
        )


# --- column helpers -----------------------------------------------------------------------------


def _column_map() -> dict[str, list[str]]:
    """Frame field name -> its flat column names, in :func:`schema.column_names` order."""
    names = iter(schema.column_names())
    return {f.name: [next(names) for _ in range(f.size)] for f in schema.FRAME_FIELDS}


COLUMNS_OF = _column_map()


def _col(field_name: str) -> str:
    return COLUMNS_OF[field_name][0]


def field_values(columns: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    """The (N, k) float64 values of frame field ``name`` from flat columns."""
    cols = COLUMNS_OF[name]
    first = np.asarray(columns[cols[0]])
    out = np.empty((len(first), len(cols)), dtype=np.float64)
    for i, c in enumerate(cols):
        out[:, i] = columns[c]
    return out


def frame_entity_paths() -> list[str]:
    """Every entity path that holds one row per frame in a replay."""
    paths = ["world/robot/links", "world/hand", "world/hand_track", "world/target"]
    paths += [schema.rerun_path(f) for f in schema.FRAME_FIELDS if f.name not in INDEX_FIELDS]
    return paths


# --- geometry -----------------------------------------------------------------------------------


def workspace_boundary(
    robot: FiveBar | Serial2R, n_angles: int = 361, n_radii: int = 400
) -> np.ndarray:
    """Closed polygon (M, 2) [m] around the reachable workspace, by a polar sweep about the base.

    For each direction phi the smallest and largest reachable radius along the ray (sampled
    with ``robot.reachable``) are kept; the outer arc runs forward, the inner arc back.
    """
    r_max = robot.l1 + robot.l2
    phi = np.linspace(-math.pi, math.pi, n_angles)
    r = np.linspace(r_max / n_radii, r_max, n_radii)
    pp, rr_ = np.meshgrid(phi, r, indexing="ij")
    pts = np.stack([rr_ * np.cos(pp), rr_ * np.sin(pp)], -1).reshape(-1, 2)
    with np.errstate(all="ignore"):
        ok = np.asarray(robot.reachable(pts)).reshape(n_angles, n_radii)
    has = ok.any(axis=1)
    if not has.any():
        return np.zeros((0, 2))
    lo = np.where(has, r[np.argmax(ok, axis=1)], np.nan)
    hi = np.where(has, r[n_radii - 1 - np.argmax(ok[:, ::-1], axis=1)], np.nan)
    ph = phi[has]
    outer = np.stack([hi[has] * np.cos(ph), hi[has] * np.sin(ph)], -1)
    inner = np.stack([lo[has] * np.cos(ph), lo[has] * np.sin(ph)], -1)[::-1]
    return np.concatenate([outer, inner, outer[:1]])


def channel_walls(path: np.ndarray, half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """The two walls (K, 2) of a channel of ``half_width`` [m] either side of a polyline (K, 2)."""
    d = np.gradient(path, axis=0) if len(path) > 1 else np.zeros_like(path)
    n = np.stack([-d[:, 1], d[:, 0]], -1)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 1e-12)
    return path + half_width * n, path - half_width * n


def _trial_paths(columns: Mapping[str, np.ndarray]) -> list[tuple[int, int, np.ndarray]]:
    """(trial, first frame, path) per trial: the hand at the trial's start, then the target's
    positions (decimated to about 200 points); a straight line for a point-to-point reach."""
    trial = np.asarray(columns[_col("trial_index")])
    target = field_values(columns, "target_pos")
    hand = field_values(columns, "hand_pos")
    out = []
    if len(trial) == 0:
        return out
    change = np.flatnonzero(np.diff(trial) != 0) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(trial)]])
    for s, e in zip(starts, ends, strict=True):
        if trial[s] < 0:
            continue
        seg = target[s:e]
        step = max(1, len(seg) // 200)
        seg = np.concatenate([hand[s : s + 1], seg[::step], seg[-1:]])
        keep = np.r_[True, np.any(np.abs(np.diff(seg, axis=0)) > 1e-9, axis=1)]
        seg = seg[keep]
        out.append((int(trial[s]), int(s), seg))
    return out


# --- logging ------------------------------------------------------------------------------------


def _rr():
    import rerun as rr

    return rr


def log_static(rec, robot: FiveBar | Serial2R) -> None:
    """The static scene: workspace boundary and series styles (names with units)."""
    rr = _rr()
    boundary = workspace_boundary(robot)
    rec.log(
        "world/workspace",
        rr.LineStrips2D([boundary], colors=[OKABE_ITO["grey"]], labels=["reachable workspace"]),
        static=True,
    )
    rec.log("world/hand", rr.Points2D.from_fields(colors=[OKABE_ITO["blue"]], radii=[0.008]),
            static=True)  # fmt: skip
    rec.log(
        "world/hand_track",
        rr.Points2D.from_fields(colors=[OKABE_ITO["sky"]], radii=[0.002]),
        static=True,
    )
    rec.log(
        "world/target",
        rr.Points2D.from_fields(colors=[OKABE_ITO["vermillion"]], radii=[0.012]),
        static=True,
    )
    rec.log(
        "world/robot/links",
        rr.LineStrips2D.from_fields(colors=[OKABE_ITO["black"]], radii=[0.004]),
        static=True,
    )
    palette = [OKABE_ITO[k] for k in ("blue", "orange", "green", "vermillion", "purple", "sky")]
    for f in schema.FRAME_FIELDS:
        if f.name in INDEX_FIELDS:
            continue
        unit = f" [{f.unit}]" if f.unit else ""
        names = [f"{n}{unit}" for n in f.element_names]
        colors = [palette[i % len(palette)] for i in range(len(names))]
        rec.log(schema.rerun_path(f), rr.SeriesLines(names=names, colors=colors), static=True)


def log_frames(
    rec,
    columns: Mapping[str, np.ndarray],
    robot: FiveBar | Serial2R,
    t0_ns: int,
) -> int:
    """Log a batch of frames (flat columns) with ``send_columns``; returns the frame count."""
    rr = _rr()
    t_ns = np.asarray(columns[_col("t_ns")], dtype=np.int64)
    n = len(t_ns)
    if n == 0:
        return 0
    idx = [rr.TimeColumn(TIMELINE, duration=(t_ns - t0_ns) * 1e-9)]
    ones = np.ones(n, dtype=np.int64)
    q = field_values(columns, "joint_angle")
    with np.errstate(all="ignore"):
        links = np.asarray(robot.link_points(q), dtype=np.float64)
    links = np.nan_to_num(links, nan=0.0)
    rr.send_columns(
        "world/robot/links", indexes=idx, columns=rr.LineStrips2D.columns(strips=links),
        recording=rec,
    )  # fmt: skip
    hand = field_values(columns, "hand_pos")
    for path in ("world/hand", "world/hand_track"):
        rr.send_columns(
            path, indexes=idx, columns=rr.Points2D.columns(positions=hand).partition(ones),
            recording=rec,
        )  # fmt: skip
    rr.send_columns(
        "world/target",
        indexes=idx,
        columns=rr.Points2D.columns(positions=field_values(columns, "target_pos")).partition(ones),
        recording=rec,
    )
    for f in schema.FRAME_FIELDS:
        if f.name in INDEX_FIELDS:
            continue
        rr.send_columns(
            schema.rerun_path(f),
            indexes=idx,
            columns=rr.Scalars.columns(scalars=field_values(columns, f.name)),
            recording=rec,
        )
    return n


def trial_half_widths(
    trials: list[tuple[int, int, np.ndarray]],
    columns: Mapping[str, np.ndarray],
    events: Iterable[Mapping[str, Any]] = (),
    default: float = CHANNEL_HALF_WIDTH_M,
) -> dict[int, float]:
    """Per trial of ``trials`` (:func:`_trial_paths`), the half-width [m] of the channel the
    controller held it in; 0 where there was none (every level but 2). From the trial's
    TRIAL_START event (``channel_width``, the full width after the specialist's overrides; a
    LeRobot dataset's loader derives it from the episode's ``rehab/channel_width``); for a
    trial without one (a dataset written without it), ``default`` if the trial's first frame
    is at level 2."""
    from rehabdata.recorders.session_writer import channel_widths

    out = {k: w / 2 for k, w in channel_widths(events).items()}
    level = columns.get(_col("assist_level"))
    for k, s, _p in trials:
        if k not in out:
            out[k] = default if level is not None and int(level[s]) == 2 else 0.0
    return out


def log_channels(
    rec,
    columns: Mapping[str, np.ndarray],
    t0_ns: int,
    events: Iterable[Mapping[str, Any]] = (),
    default_half_width: float = CHANNEL_HALF_WIDTH_M,
) -> int:
    """Per trial, the target path and, where the trial had a channel, its two walls (at the
    half-widths of :func:`trial_half_widths`), logged at the trial's first frame."""
    rr = _rr()
    trials = _trial_paths(columns)
    if not trials:
        return 0
    half_widths = trial_half_widths(trials, columns, events, default_half_width)
    t_ns = np.asarray(columns[_col("t_ns")], dtype=np.int64)
    gray, green = OKABE_ITO["grey"], OKABE_ITO["green"]
    strips, labels, colors, lengths = [], [], [], []
    for k, _s, path in trials:
        strips.append(path)
        labels.append(f"trial {k} path")
        colors.append(green)
        hw = half_widths[k]
        if hw > 0:
            left, right = channel_walls(path, hw)
            strips += [left, right]
            labels += [f"trial {k} wall", f"trial {k} wall"]
            colors += [gray, gray]
        lengths.append(3 if hw > 0 else 1)
    first = np.array([s for _k, s, _p in trials])
    rr.send_columns(
        "world/channel",
        indexes=[rr.TimeColumn(TIMELINE, duration=(t_ns[first] - t0_ns) * 1e-9)],
        columns=rr.LineStrips2D.columns(strips=strips, colors=colors, labels=labels).partition(
            lengths
        ),
        recording=rec,
    )
    return len(trials)


_LEVELS = {
    "FAULT": "ERROR",
    "ESTOP": "ERROR",
    "SAFETY": "WARN",
    "SPASM": "WARN",
    "PAUSE": "WARN",
}


def log_events(rec, events: Iterable[Mapping[str, Any]], t0_ns: int) -> int:
    """The event stream as a ``TextLog`` at ``events`` (level from the event kind)."""
    rr = _rr()
    evs = [e for e in events if e.get("t_ns") is not None]
    if not evs:
        return 0
    t = np.array([int(e["t_ns"]) for e in evs], dtype=np.int64)
    texts, levels = [], []
    for e in evs:
        kind = str(e.get("kind", "NOTE"))
        trial = e.get("trial_index", -1)
        where = f" (trial {trial})" if trial is not None and int(trial) >= 0 else ""
        msg = e.get("message") or ""
        texts.append(f"{kind}{where}: {msg}" if msg else f"{kind}{where}")
        levels.append(_LEVELS.get(kind, "INFO"))
    rr.send_columns(
        "events",
        indexes=[rr.TimeColumn(TIMELINE, duration=(t - t0_ns) * 1e-9)],
        columns=rr.TextLog.columns(text=texts, level=levels),
        recording=rec,
    )
    return len(evs)


def build_blueprint(trail_seconds: float = TRAIL_SECONDS):
    """Viewer layout: top view of robot and hand with the event log; time series on the right."""
    import rerun.blueprint as rrb

    rr = _rr()
    trail = rrb.VisibleTimeRanges(
        timeline=TIMELINE,
        start=rr.TimeRangeBoundary.cursor_relative(seconds=-trail_seconds),
        end=rr.TimeRangeBoundary.cursor_relative(),
    )

    def ts(name: str, *paths: str) -> Any:
        return rrb.TimeSeriesView(name=name, origin="/", contents=list(paths))

    series = rrb.Vertical(
        ts("Joint angles [rad]", "series/estimate/joint_angle"),
        ts("Joint velocities [rad/s]", "series/estimate/joint_velocity"),
        ts(
            "Handle force [N]",
            "series/control/interaction_force",
            "series/control/handle_force_cmd",
        ),
        ts("Joint torques [N m]", "series/control/joint_torque_cmd"),
        ts(
            "Assistance level, stiffness [N/m]",
            "series/control/assist_level",
            "series/control/stiffness",
        ),  # fmt: skip
        ts("Loop timing [us]", "series/timing/period_us", "series/timing/compute_us"),
    )
    left = rrb.Vertical(
        rrb.Spatial2DView(
            name="Robot and hand, top view [m]",
            origin="world",
            overrides={"world/hand_track": trail},
        ),
        rrb.Tabs(
            rrb.TextLogView(name="Events", origin="events"),
            rrb.TimeSeriesView(name="All signals", origin="series"),
        ),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(rrb.Horizontal(left, series, column_shares=[3, 2]), collapse_panels=False)


def _t0(columns: Mapping[str, np.ndarray]) -> int:
    t = np.asarray(columns[_col("t_ns")], dtype=np.int64)
    return int(t[0]) if len(t) else 0


def replay(
    data: ReplayInput,
    *,
    save: str | Path | None = None,
    spawn: bool = False,
    recording=None,
) -> dict[str, Any]:
    """Log a whole session into a Rerun recording: saved to ``save``, or a spawned viewer.

    Returns a summary: frames, events, trials, seconds spent, output path.
    """
    rr = _rr()
    if data.n_frames == 0:
        raise ReplayError(f"{data.name}: the session holds no frames")
    t_start = time.perf_counter()
    rec = recording or rr.RecordingStream(f"rehabdata/{data.name}")
    if save is not None:
        save = check_save_path(save)
        rec.save(save, default_blueprint=build_blueprint())
    elif spawn:
        rec.spawn(default_blueprint=build_blueprint())
    t0 = _t0(data.columns)
    log_static(rec, data.robot)
    n = log_frames(rec, data.columns, data.robot, t0)
    n_trials = log_channels(rec, data.columns, t0, data.events, data.channel_half_width)
    n_events = log_events(rec, data.events, t0)
    if save is not None and recording is None:
        rec.flush()
        rec.disconnect()
    return {
        "session": data.name,
        "frames": n,
        "trials": n_trials,
        "events": n_events,
        "seconds": time.perf_counter() - t_start,
        "rrd": str(save) if save is not None else None,
    }


# --- live view (called from the recorder process, never from the control loop) -------------------


class LiveView:
    """A live Rerun view fed with frame batches by the recorder process.

    ``LiveView(cfg, spawn=True)`` opens a viewer; ``save=path`` writes an .rrd instead (tests);
    ``recording=`` uses a stream the caller made. ``log_frames(batch)`` takes a ``FRAME_DTYPE``
    array, ``log_events(events)`` event dicts (``schema.EVENT_FIELDS``). Never call it from the
    control loop: each batch costs a few milliseconds.
    """

    def __init__(
        self,
        cfg: Config | None = None,
        *,
        spawn: bool = True,
        save: str | Path | None = None,
        recording=None,
        name: str = "live",
    ) -> None:
        rr = _rr()
        cfg = cfg or Config()
        self.robot = robot_from_config(cfg.robot)
        self._own = recording is None
        self.rec = recording or rr.RecordingStream(f"rehabdata/{name}")
        if save is not None:
            self.rec.save(Path(save), default_blueprint=build_blueprint())
        elif spawn:
            self.rec.spawn(default_blueprint=build_blueprint())
        log_static(self.rec, self.robot)
        self.t0_ns: int | None = None
        self.frames = 0
        self.events = 0

    def log_frames(self, frames: np.ndarray) -> int:
        """Log one batch of ``FRAME_DTYPE`` frames; returns how many."""
        if len(frames) == 0:
            return 0
        if self.t0_ns is None:
            self.t0_ns = int(frames["t_ns"][0])
        n = log_frames(self.rec, schema.frames_to_columns(frames), self.robot, self.t0_ns)
        self.frames += n
        return n

    def log_events(self, events: Iterable[Mapping[str, Any]]) -> int:
        evs = list(events)
        if not evs:
            return 0
        t0 = self.t0_ns if self.t0_ns is not None else int(evs[0]["t_ns"])
        n = log_events(self.rec, evs, t0)
        self.events += n
        return n

    def close(self) -> None:
        if self._own:
            self.rec.flush()
            self.rec.disconnect()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- input adapter ------------------------------------------------------------------------------


def session_config(meta: Mapping[str, Any]) -> Config:
    """The session's config from its manifest/meta (``config`` or at least ``robot``)."""
    data = meta.get("config")
    if not isinstance(data, Mapping) and isinstance(meta.get("robot"), Mapping):
        data = {"robot": meta["robot"]}
    if isinstance(data, Mapping):
        try:
            return config_from_dict(dict(data))
        except UserError:  # (one a newer version refuses: a rate of 333.3 Hz, say)
            robot = data.get("robot")
            if isinstance(robot, Mapping):
                try:
                    return config_from_dict({"robot": dict(robot)})
                except UserError:
                    pass
    if meta.get("robot_type") == "serial2r":  # (a dataset without its session folder)
        from rehabdata.config import serial2r_config

        return serial2r_config()
    return Config()


def _events_records(events: Any) -> list[dict[str, Any]]:
    if events is None:
        return []
    recs = events.to_dict("records") if hasattr(events, "to_dict") else list(events)
    out = []
    for e in recs:
        e = dict(e)
        if e.get("t_ns") is None:
            continue
        e["t_ns"] = int(e["t_ns"])
        out.append(e)
    return out


def _load(folder: Path, source: str) -> tuple[Any, list[dict[str, Any]], dict]:
    """Frames (DataFrame), events and meta through ``rehabdata.datasets.loaders``."""
    from rehabdata.datasets import loaders

    fn = loaders.load_session_mcap if source == "mcap" else loaders.load_session_lerobot
    s = fn(folder)
    return s.frames, _events_records(s.events), dict(getattr(s, "meta", {}) or {})


def check_save_path(save: str | Path) -> Path:
    """The .rrd file a replay may write: an .rrd (so never a session's own files, such as its
    session.mcap or manifest.json), in a folder that exists; an existing .rrd is replaced."""
    save = Path(save)
    if save.suffix != ".rrd":
        raise ReplayError(f"{save}: a replay is saved as an .rrd file")
    if save.is_dir():
        raise ReplayError(f"{save}: is a folder; give the .rrd file to write")
    if save.parent and not save.parent.exists():
        raise ReplayError(f"{save}: folder {save.parent} does not exist")
    return save


def load_replay_input(session: str | Path, source: str = "mcap") -> ReplayInput:
    """Session folder (or its session.mcap) -> :class:`ReplayInput`.

    ``source="lerobot"`` replays the LeRobot dataset: trials only (the frames between trials live
    only in the MCAP) and the TRIAL_START/TRIAL_END events the loader derives from episodes.
    Raises :class:`ReplayError` (exit 2 in the CLI) when the session is missing or unreadable.
    """
    session = Path(session)
    if source not in ("mcap", "lerobot"):
        raise ReplayError(f"source must be mcap or lerobot, not {source!r}")
    if not session.exists():
        raise ReplayError(f"{session}: no such session folder or file")
    if session.is_file() and session.name != "session.mcap":
        raise ReplayError(f"{session}: a file, not a session folder (or its session.mcap)")
    folder = session.parent if session.is_file() else session
    if not (folder / "session.mcap").exists() and not (folder / "lerobot").exists():
        raise ReplayError(f"{folder}: not a session folder (no session.mcap or lerobot/)")
    try:
        frames, events, meta = _load(folder, source)
    except UserError as e:
        raise ReplayError(str(e)) from None
    except Exception as e:
        raise ReplayError(f"{folder}: cannot read the {source} recording ({e})") from None
    missing = [c for c in (_col("t_ns"), _col("tick")) if c not in frames]
    if missing:
        raise ReplayError(f"{folder}: the frames lack the columns {missing}")
    n = len(frames[_col("t_ns")])
    columns = {
        c: np.ascontiguousarray(np.asarray(frames[c])) if c in frames else np.zeros(n)
        for c in schema.column_names()
    }
    cfg = session_config(meta)
    return ReplayInput(
        columns=columns,
        events=events,
        robot=robot_from_config(cfg.robot),
        name=f"{folder.parent.name}/{folder.name}",
        channel_half_width=cfg.impedance.channel_width / 2,
    )
