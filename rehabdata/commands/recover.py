"""``rehab recover SESSION``: make a crashed session readable again, mark it ``recovered``.

Exit code 1 (status ``damaged``) when it finds damage it cannot repair (see
:func:`rehabdata.datasets.recover.recover_session`)."""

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
        f"{', MCAP rewritten' if m.get('rewritten') else ''}"
        f"{', damaged original kept as ' + m['damaged_copy'] if m.get('damaged_copy') else ''}; "
        f"{r['lerobot']['episodes']} LeRobot episodes"
        f"{', LeRobot dataset damaged' if r['lerobot'].get('damaged') else ''})"
    )
    damaged = r.get("damaged") or []
    for d in damaged:
        print(f"  damaged, not repaired (left as found): {d['file']}: {d['problem']}")
    if any(d["file"].startswith("lerobot/") for d in damaged) and not any(
        d["file"] == "session.mcap" for d in damaged
    ):
        print(
            f"  the MCAP (the archive) is intact: `rehab export lerobot {r['session']} --out DIR`"
            " rebuilds a LeRobot dataset from it"
        )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("recover", help="repair a session folder after a crash")
    p.add_argument("session", metavar="SESSION")
    add_json(p)
    p.set_defaults(func=_recover, render=_render)
