"""``rehab replay SESSION [--save FILE.rrd] [--source mcap|lerobot]``: a session in Rerun."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from rehabdata.cli import add_json
from rehabdata.errors import first_line


def _check_writable(save: Path) -> None:
    """Refuse (ReplayError, one line) an .rrd that could not be written, before the session is
    read or anything is made: its folder must be a folder this process can create a file in,
    an existing ``save`` a regular file it may write. Nothing is left behind."""
    from rehabdata.analysis.replay import ReplayError

    folder = save.parent
    if not folder.is_dir():
        raise ReplayError(f"{save}: {folder} is not a folder")
    if save.exists():
        if not save.is_file():
            raise ReplayError(f"{save}: not a regular file")
        if not os.access(save, os.W_OK):
            raise ReplayError(f"{save}: cannot be written (no permission)")
        return
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ReplayError(f"{save}: cannot write in folder {folder} (no permission)")
    try:  # the folder may still refuse a new file (e.g. /proc, a read-only mount): try one
        fd, probe = tempfile.mkstemp(prefix=".rehab-replay-", suffix=".probe", dir=folder)
    except OSError as e:
        raise ReplayError(f"{save}: cannot write in folder {folder}: {e.strerror or e}") from None
    os.close(fd)
    os.unlink(probe)


def _replay(args: argparse.Namespace) -> dict:
    from rehabdata.analysis.replay import (
        ReplayError,
        check_save_path,
        load_replay_input,
        replay,
    )

    if args.save is not None:
        from rehabdata.recorders.manifest import refuse_inside_session

        refuse_inside_session(args.save, "a replay")
        _check_writable(check_save_path(args.save))
    data = load_replay_input(args.session, source=args.source)
    print(f"replaying {data.name}: {data.n_frames} frames from {args.source}", file=sys.stderr)
    if args.save is None:
        try:
            return replay(data, spawn=True)
        except Exception as e:  # the viewer binary missing or failing to start
            raise ReplayError(
                f"cannot start the Rerun viewer ({first_line(e)}); use --save FILE.rrd"
            ) from None
    return replay(data, save=args.save)


def _render(result: dict, args: argparse.Namespace) -> None:
    where = result["rrd"] or "the Rerun viewer"
    print(
        f"{result['session']}: {result['frames']} frames, {result['trials']} trials, "
        f"{result['events']} events -> {where} in {result['seconds']:.2f} s"
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="replay a recorded session in the Rerun viewer or an .rrd")
    p.add_argument("session", metavar="SESSION", help="session folder (DATA/<patient>/<session>)")
    p.add_argument(
        "--save",
        metavar="FILE.rrd",
        help="write an .rrd file instead of opening a viewer (an existing .rrd is replaced)",
    )
    p.add_argument(
        "--source",
        choices=("mcap", "lerobot"),
        default="mcap",
        help="read the MCAP archive (default) or the LeRobot dataset",
    )
    add_json(p)
    p.set_defaults(func=_replay, render=_render)
