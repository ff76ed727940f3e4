"""Export sessions (``rehab export lerobot``): one LeRobot v3.0 dataset from several sessions'
MCAP files, an episode per trial, with the fast writer.

Every input is checked before anything is written: the output folder must be new and creatable,
each session must exist, be given once and hold at least one trial, and all must share one frame
rate. A session's last trial that has no TRIAL_END event (cut off by a crash, a stop or the
end of the recording) is left out, and counted (``cut_off_trials``): an episode is a whole
trial. The dataset is then written into a hidden sibling folder (``.<name>.partial-...``) that is
renamed to ``out`` at the end; a run that fails midway removes that folder (and any parent
folders it made), so nothing half-written blocks a rerun. Each MCAP is read twice, to check it
and to write it, so that memory holds one session at a time.
"""

from __future__ import annotations

import math
import os
import secrets
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rehabdata.errors import UserError
from rehabdata.recorders.lerobot_writer import LeRobotFastWriter
from rehabdata.recorders.manifest import read_manifest
from rehabdata.recorders.mcap_reader import read_mcap
from rehabdata.recorders.mcap_writer import being_recorded
from rehabdata.recorders.session_writer import TrialSplitter, channel_widths, trial_task


class ExportError(UserError):
    """Sessions cannot be exported together."""


def _trials(frames: Any, events: list[dict[str, Any]]) -> tuple[list, int]:
    """The session's whole trials, and how many were left out (0 or 1: the last one, when it
    has no TRIAL_END event at the tick after its last frame; every earlier trial ended where
    the next began). The recorder writes events as they come and frames in batches, so a file
    cut by a crash (or still being written) can hold a trial's TRIAL_END but not all of its
    frames: that trial is not whole."""
    split = TrialSplitter()
    trials = split.feed(frames)
    last = split.flush()
    if last is None:
        return trials, 0
    k, end = int(last["trial_index"][0]), int(last["tick"][-1])
    for e in events:
        if e.get("kind") == "TRIAL_END" and e.get("trial_index") == k:
            tick = e.get("tick")
            if tick is None or int(tick) <= end + 1:
                return [*trials, last], 0
    return trials, 1


def _check_out(out: Path) -> list[Path]:
    """Refuse an ``out`` that exists or cannot be made; returns its missing parent folders
    (nearest last), which the export creates."""
    if out.exists() or out.is_symlink():
        raise ExportError(f"{out}: exists already; choose a new output folder")
    missing: list[Path] = []
    parent = out.absolute().parent
    while not parent.exists():
        missing.append(parent)
        parent = parent.parent
    if not parent.is_dir():
        raise ExportError(f"{out}: cannot be made, {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ExportError(f"{out}: cannot be made, {parent} is not writable")
    return missing[::-1]


def _session_key(manifest: dict[str, Any], info: dict[str, Any]) -> str | None:
    sid = manifest.get("session_id") or info.get("session_id")
    return str(sid) if sid else None


def _load(s: str | Path) -> tuple[Path, dict[str, Any]]:
    folder = Path(s)
    if not folder.exists():
        raise ExportError(f"{folder}: no such session folder or MCAP file")
    mcap = folder / "session.mcap" if folder.is_dir() else folder
    if not mcap.is_file():
        raise ExportError(f"{folder}: no session.mcap in this folder")
    if being_recorded(mcap):  # (its last trials are still being written)
        raise ExportError(f"{folder}: is being recorded now; export it once the recording ends")
    manifest = read_manifest(mcap.parent) if (mcap.parent / "manifest.json").exists() else {}
    return mcap, manifest


def check_export(sessions: list[str | Path], out: str | Path) -> list[dict[str, Any]]:
    """Check everything :func:`export_lerobot` needs, writing nothing; one-line
    :class:`ExportError` for the first problem. Returns one summary per session."""
    out = Path(out)
    _check_out(out)
    if not sessions:
        raise ExportError("no sessions given")
    checked: list[dict[str, Any]] = []
    seen_path: dict[Path, str] = {}
    seen_id: dict[str, str] = {}
    fps = None
    for s in sessions:
        mcap, manifest = _load(s)
        real = mcap.resolve()
        if real in seen_path:
            raise ExportError(
                f"{s}: given twice (also as {seen_path[real]}); each session may be exported once"
            )
        seen_path[real] = str(s)
        sess = read_mcap(mcap)
        sid = _session_key(manifest, sess.info)
        if sid is not None and sid in seen_id:
            raise ExportError(
                f"{s}: session {sid} is given twice (also as {seen_id[sid]}); "
                "each session may be exported once"
            )
        if sid is not None:
            seen_id[sid] = str(s)
        rate = int(round(float(sess.info.get("rate_hz", 250.0))))
        if fps is None:
            fps = rate
        elif rate != fps:
            raise ExportError(f"{mcap}: recorded at {rate} Hz, the others at {fps} Hz")
        trials, cut_off = _trials(sess.frames, sess.events)
        n_trials = len(trials)
        if n_trials == 0:
            what = "one trial, cut off before its end" if cut_off else "no trials"
            raise ExportError(
                f"{s}: {what} ({len(sess.frames)} frames), nothing to export; "
                "leave this session out"
            )
        rtype = str(sess.info.get("robot", manifest.get("robot", {}).get("model", "unknown")))
        if checked and rtype != checked[0]["robot"]:  # (joint angles of two robots: not one set)
            raise ExportError(
                f"{mcap}: recorded on the {rtype}, the others on the {checked[0]['robot']}; "
                "export each robot's sessions to a dataset of its own"
            )
        checked.append(
            {
                "mcap": mcap,
                "manifest": manifest,
                "rate": rate,
                "robot": rtype,
                "trials": n_trials,
                "cut_off": cut_off,
            }
        )
    return checked


def export_lerobot(
    sessions: list[str | Path],
    out: str | Path,
    *,
    repo_id: str = "rehabdata/export",
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Build one LeRobot dataset at ``out`` (must not exist) from the sessions' MCAP files.

    All inputs are checked first (:func:`check_export`); the dataset is written into a
    temporary sibling folder renamed to ``out`` when complete, and removed if the run fails."""
    out = Path(out)
    checked = check_export(sessions, out)
    missing = _check_out(out)
    fps, robot = checked[0]["rate"], checked[0]["robot"]
    made: list[Path] = []
    tmp = out.absolute().parent / f".{out.name}.partial-{os.getpid()}-{secrets.token_hex(3)}"
    tmp_made = done = False
    try:
        try:
            for p in missing:
                p.mkdir()
                made.append(p)
            tmp.mkdir()
            tmp_made = True
        except OSError as e:
            raise ExportError(f"{out}: cannot be made ({e.strerror or e})") from None
        writer = LeRobotFastWriter(tmp, fps=fps, robot_type=robot, repo_id=repo_id)
        per_session = []
        if progress is not None:
            progress(0, len(checked))
        for i, c in enumerate(checked):
            mcap, manifest = c["mcap"], c["manifest"]
            sess = read_mcap(mcap)
            plan = sess.info.get("plan") or manifest.get("plan") or {}
            trials, cut_off = _trials(sess.frames, sess.events)
            widths = channel_widths(sess.events)
            sid = _session_key(manifest, sess.info) or ""
            pid = str(manifest.get("patient_id") or sess.info.get("patient_id") or "")
            for t in trials:
                width = widths.get(int(t["trial_index"][0]), math.nan)
                writer.add_episode(
                    t, trial_task(t, plan), width, session_id=sid, patient_id=pid
                )  # fmt: skip
            per_session.append(
                {
                    "session": str(mcap.parent),
                    "frames": len(sess.frames),
                    "episodes": len(trials),
                    "cut_off_trials": cut_off,
                    "complete": sess.complete,
                    "robot": c["robot"],
                }
            )
            if progress is not None:
                progress(i + 1, len(checked))
        if out.exists() or out.is_symlink():
            raise ExportError(f"{out}: appeared while exporting; this export was not kept")
        try:
            tmp.rename(out)
        except OSError as e:
            raise ExportError(f"{out}: cannot be made ({e.strerror or e})") from None
        done = True
    except OSError as e:
        raise ExportError(
            f"{e.filename or out}: {e.strerror or e}; nothing was exported to {out}"
        ) from None
    finally:
        if not done:  # remove only what this run created: its temporary folder, its parents
            if tmp_made:
                shutil.rmtree(tmp, ignore_errors=True)
            for p in reversed(made):
                try:
                    p.rmdir()
                except OSError:
                    break
    return {
        "out": str(out),
        "episodes": writer.total_episodes,
        "frames": writer.total_frames,
        "fps": fps,
        "robot_type": robot,
        "sessions": per_session,
    }
