"""Export sessions (``rehab export lerobot``): one LeRobot v3.0 dataset from several sessions'
MCAP files, an episode per trial, with the fast writer."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from rehabdata.errors import UserError
from rehabdata.recorders.lerobot_writer import LeRobotFastWriter
from rehabdata.recorders.manifest import read_manifest
from rehabdata.recorders.mcap_reader import read_mcap
from rehabdata.recorders.session_writer import TrialSplitter, trial_task


class ExportError(UserError):
    """Sessions cannot be exported together."""


def export_lerobot(
    sessions: list[str | Path],
    out: str | Path,
    *,
    repo_id: str = "rehabdata/export",
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Build one LeRobot dataset at ``out`` (must not exist) from the sessions' MCAP files."""
    out = Path(out)
    if out.exists():
        raise ExportError(f"{out}: exists already; choose a new output folder")
    if not sessions:
        raise ExportError("no sessions given")
    loaded = []
    for s in sessions:
        folder = Path(s)
        mcap = folder / "session.mcap" if folder.is_dir() else folder
        manifest = read_manifest(mcap.parent) if (mcap.parent / "manifest.json").exists() else {}
        loaded.append((mcap, manifest))
    writer: LeRobotFastWriter | None = None
    fps = robot = None
    per_session = []
    for i, (mcap, manifest) in enumerate(loaded):
        sess = read_mcap(mcap)
        rate = int(round(float(sess.info.get("rate_hz", 250.0))))
        rtype = str(sess.info.get("robot", manifest.get("robot", {}).get("model", "unknown")))
        if writer is None:
            fps, robot = rate, rtype
            writer = LeRobotFastWriter(out, fps=fps, robot_type=robot, repo_id=repo_id)
        elif rate != fps:
            raise ExportError(f"{mcap}: recorded at {rate} Hz, the others at {fps} Hz")
        plan = sess.info.get("plan") or manifest.get("plan") or {}
        split = TrialSplitter()
        trials = split.feed(sess.frames)
        last = split.flush()
        if last is not None:
            trials.append(last)
        for t in trials:
            writer.add_episode(t, trial_task(t, plan))
        per_session.append(
            {
                "session": str(mcap.parent),
                "frames": len(sess.frames),
                "episodes": len(trials),
                "complete": sess.complete,
                "robot": rtype,
            }
        )
        if progress is not None:
            progress(i + 1, len(loaded))
    assert writer is not None
    return {
        "out": str(out),
        "episodes": writer.total_episodes,
        "frames": writer.total_frames,
        "fps": fps,
        "robot_type": robot,
        "sessions": per_session,
    }
