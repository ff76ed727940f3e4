"""``rehab catalog index DATA``, ``rehab catalog list [--patient P]`` and ``rehab catalog note
DATA PATIENT TEXT`` (a therapist's note; the dashboard shows it on the patient's page)."""

from __future__ import annotations

import argparse

from rehabdata.cli import add_json


def _index(args: argparse.Namespace) -> dict:
    from rehabdata.datasets.catalog import Catalog, existing_data_dir
    from rehabdata.recorders.manifest import refuse_inside_session

    existing_data_dir(args.data)
    refuse_inside_session(args.catalog or args.data, "the catalog")
    cat = Catalog(args.catalog or args.data)
    r = cat.index(args.data, progress=not args.json)
    return {**r, "ok": not r["failed"]}  # (a session that could not be indexed: exit 1)


def _render_index(r: dict, args: argparse.Namespace) -> None:
    print(f"indexed {len(r['indexed'])}, unchanged {r['unchanged']}, failed {len(r['failed'])}")
    for f in r["failed"]:
        print(f"  corrupt: {f['path']}: {f['error']}")
    for s in r["interrupted"]:
        print(f"  interrupted: {s}")


def _existing(args: argparse.Namespace):
    """The catalog of ``--catalog`` or of the data folder, which must exist (a mistyped one is
    one line, and no empty catalog is made)."""
    from rehabdata.datasets.catalog import Catalog, existing_catalog, existing_data_dir

    if args.catalog is None:
        existing_data_dir(args.data)
    else:
        existing_catalog(args.catalog)
    return Catalog(args.catalog or args.data)


def _list(args: argparse.Namespace) -> dict:
    from rehabdata.datasets.catalog import CatalogError

    cat = _existing(args)
    patients = cat.patients()
    if args.patient is not None and all(p["patient_id"] != args.patient for p in patients):
        raise CatalogError(f"patient {args.patient!r} is not in the catalog")
    return {"patients": patients, "sessions": cat.sessions(args.patient)}


def _render_list(r: dict, args: argparse.Namespace) -> None:
    for s in r["sessions"]:
        print(
            f"{s['patient_id']:8s} {s['session_id']:26s} {s['started_at'] or '-':22s} "
            f"{s['status']:11s} trials {s['n_trials']:3d} score {s['score_unassisted']}"
        )


def _note(args: argparse.Namespace) -> dict:
    from rehabdata.datasets.catalog import CatalogError

    cat = _existing(args)
    if args.session is not None:
        s = cat.session(args.session)  # CatalogError when it is not in the catalog
        if s["patient_id"] != args.patient:
            raise CatalogError(
                f"session {args.session!r} belongs to patient {s['patient_id']!r}, "
                f"not {args.patient!r}"
            )
    nid = cat.add_note(args.patient, args.text, author=args.author, session_id=args.session)
    return {"id": nid, "patient_id": args.patient, "session_id": args.session}


def _render_note(r: dict, args: argparse.Namespace) -> None:
    on = f", session {r['session_id']}" if r["session_id"] else ""
    print(f"note {r['id']} added for {r['patient_id']}{on}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("catalog", help="index and list recorded sessions")
    cs = p.add_subparsers(dest="catalog_command", metavar="ACTION", parser_class=type(p))
    cs.required = True
    ix = cs.add_parser("index", help="index new or changed sessions of a data folder")
    ix.add_argument("data", metavar="DATA")
    ix.add_argument("--catalog", metavar="URL_OR_DIR", help="catalog location (default: DATA)")
    add_json(ix)
    ix.set_defaults(func=_index, render=_render_index)
    ls = cs.add_parser("list", help="list patients and sessions")
    ls.add_argument("--patient", metavar="P")
    ls.add_argument("--data", default="DATA", metavar="DIR", help="data folder (default: DATA)")
    ls.add_argument("--catalog", metavar="URL_OR_DIR")
    add_json(ls)
    ls.set_defaults(func=_list, render=_render_list)
    nt = cs.add_parser("note", help="add a therapist's note for a patient (the dashboard shows it)")
    nt.add_argument("data", metavar="DATA", help="data folder")
    nt.add_argument("patient", metavar="PATIENT")
    nt.add_argument("text", metavar="TEXT")
    nt.add_argument("--author", default="", metavar="NAME")
    nt.add_argument("--session", metavar="SESSION_ID", help="the session it is about")
    nt.add_argument("--catalog", metavar="URL_OR_DIR", help="catalog location (default: DATA)")
    add_json(nt)
    nt.set_defaults(func=_note, render=_render_note)
