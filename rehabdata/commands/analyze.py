"""``rehab analyze SESSION``: per-trial metrics and the session summary, stored in the catalog."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rehabdata.cli import add_json


def _analyze(args: argparse.Namespace) -> dict:
    from rehabdata.analysis.scores import analyze_session
    from rehabdata.datasets.catalog import (
        Catalog,
        CatalogError,
        existing_data_dir,
        same_folder,
    )
    from rehabdata.datasets.loaders import load_session

    path = Path(args.session)
    if args.data and not args.no_store:
        existing_data_dir(args.data)  # a mistyped --data makes no new catalog
    s = load_session(path, source=args.source)
    folder = (path.parent if path.is_file() else path).resolve()
    session = (folder / "manifest.json").is_file()
    if not session and not len(s.frames):
        raise CatalogError(f"{path}: no frames could be read, and it is in no session folder")
    if not s.complete and not args.no_store and s.meta.get("status") in ("complete", "recovered"):
        # closed whole, cut short since: what the catalog holds of it was read from the whole
        # file, and is not replaced by what is left
        raise CatalogError(
            f"{path}: its recording is cut short or damaged since it was closed "
            f"({s.meta.get('status')}, {len(s.frames)} frames readable): not stored, the "
            "catalog keeps what it has; `rehab recover` reports the damage (--no-store "
            "analyses what is left)"
        )
    if not s.complete:  # analysed all the same (a session killed at once has no trials)
        what = (
            f"analysed the {len(s.frames)} frames that could be read"
            if len(s.frames)
            else "no frames could be read"
        )
        sys.stderr.write(
            f"rehab: warning: {path}: the recording is truncated or damaged; {what} "
            "(`rehab recover` repairs the session)\n"
        )
    result = analyze_session(s)
    result["complete"] = bool(s.complete)
    data = Path(args.data) if args.data else folder.parent.parent  # DATA/<patient>/<session>
    store = not args.no_store
    if store and not session and not args.data:
        # a stray file, a session's lerobot/: no catalog is made two folders above it (with
        # --data, one without its manifest is stored if it is that data folder's, as `catalog
        # index` takes it)
        sys.stderr.write(
            f"rehab: warning: {folder} is not a session folder (no manifest.json): analysed, "
            "not stored in a catalog\n"
        )
        store = False
    if store:
        cat = Catalog(data)
        sid = result["session_id"]
        where = _known(cat, sid)
        if where is None or not same_folder(where, folder):  # new, or its row is elsewhere
            cat.index(data, analyse=False)  # (a row of a folder since moved or gone follows)
            where = _known(cat, sid)
        if where is not None and not same_folder(where, folder):
            raise CatalogError(
                f"session id {sid!r} of {folder} is already in the catalog for {where}: "
                "not stored (--no-store analyses without storing)"
            )
        if where is not None:
            cat.store_analysis(sid, result)
            result["stored_in"] = cat.url
        elif args.data:
            raise CatalogError(
                f"{folder} is not a session of the data folder {args.data}: not stored "
                "(give the data folder that holds it, or --no-store)"
            )
    return result


def _known(cat, sid: str) -> str | None:
    """The folder of session ``sid`` in the catalog (None when it is not there)."""
    try:
        return str(cat.session(sid)["path"])
    except Exception:  # noqa: BLE001
        return None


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
