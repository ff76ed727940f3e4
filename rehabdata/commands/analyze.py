"""``rehab analyze SESSION``: per-trial metrics and the session summary, stored in the catalog."""

from __future__ import annotations

import argparse
from pathlib import Path

from rehabdata.cli import add_json


def _analyze(args: argparse.Namespace) -> dict:
    from rehabdata.analysis.scores import analyze_session
    from rehabdata.datasets.catalog import Catalog
    from rehabdata.datasets.loaders import load_session

    path = Path(args.session)
    s = load_session(path, source=args.source)
    result = analyze_session(s)
    folder = (path.parent if path.is_file() else path).resolve()
    data = Path(args.data) if args.data else folder.parent.parent  # DATA/<patient>/<session>
    if not args.no_store:
        cat = Catalog(data)
        cat.index(data, analyse=False) if not _known(cat, result["session_id"]) else None
        if _known(cat, result["session_id"]):
            cat.store_analysis(result["session_id"], result)
            result["stored_in"] = cat.url
    return result


def _known(cat, sid: str) -> bool:
    try:
        cat.session(sid)
        return True
    except Exception:  # noqa: BLE001
        return False


def _render(result: dict, args: argparse.Namespace) -> None:
    print(f"session {result['session_id']} (patient {result['patient_id']}), {result['filter']}")
    for t in result["trials"]:
        mt = t["metrics"]
        print(
            f"  trial {t['trial_index']:3d} {'A' if t['assisted'] else 'U'} score {t['score']:.2f}"
            f"  sparc {mt.get('sparc', float('nan')):.3f}  plr "
            f"{mt.get('path_length_ratio', float('nan')):.3f}"
        )
    d = result["summary"]["dose"]
    print(f"dose: {d['active_minutes']:.1f} active min, {d['repetitions']} repetitions")
    for k in ("unassisted", "assisted"):
        s = result["summary"][k]
        print(f"{k}: {s['n_trials']} trials, score {s['score']:.2f}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("analyze", help="metrics and scores of one session (stored in the catalog)")
    p.add_argument("session", metavar="SESSION", help="session folder or session.mcap")
    p.add_argument(
        "--data",
        metavar="DIR",
        help="data folder of the catalog (default: DATA/ of DATA/<patient>/<session>)",
    )
    p.add_argument("--source", choices=("auto", "mcap", "lerobot"), default="auto")
    p.add_argument("--no-store", action="store_true", help="do not write to the catalog")
    add_json(p)
    p.set_defaults(func=_analyze, render=_render)
