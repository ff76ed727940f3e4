"""``rehab recover SESSION``: make a crashed session readable again, mark it ``recovered``."""

from __future__ import annotations

import argparse
from pathlib import Path

from rehabdata.cli import add_json


def _recover(args: argparse.Namespace) -> dict:
    from rehabdata.datasets.recover import recover_session

    return recover_session(Path(args.session))


def _render(r: dict, args: argparse.Namespace) -> None:
    m = r.get("mcap", {})
    print(
        f"{r['session']}: {r['status']} ({m.get('frames', 0)} frames"
        f"{', MCAP rewritten' if m.get('rewritten') else ''}; "
        f"{r['lerobot']['episodes']} LeRobot episodes)"
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("recover", help="repair a session folder after a crash")
    p.add_argument("session", metavar="SESSION")
    add_json(p)
    p.set_defaults(func=_recover, render=_render)
