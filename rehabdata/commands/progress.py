"""``rehab progress --patient P --data DIR``: trends, significant changes and alerts."""

from __future__ import annotations

import argparse

from rehabdata.cli import add_json
from rehabdata.errors import UserError


def _progress(args: argparse.Namespace) -> dict:
    from rehabdata.analysis.progress import patient_progress
    from rehabdata.config import load_config
    from rehabdata.datasets.catalog import Catalog, existing_data_dir

    existing_data_dir(args.data)
    cat = Catalog(args.catalog or args.data)
    report = cat.index(args.data, progress=not args.json)
    if not any(p["patient_id"] == args.patient for p in cat.patients()):
        raise UserError(f"patient {args.patient!r} has no sessions in {args.data}")
    presc = load_config(args.config).patient if args.config else None
    out = patient_progress(cat, args.patient, prescription=presc)
    out["index"] = {k: (v if isinstance(v, int) else len(v)) for k, v in report.items()}
    return out


def _render(result: dict, args: argparse.Namespace) -> None:
    print(f"patient {result['patient_id']}: {result['n_sessions']} sessions")
    for k, t in result["trends"].items():
        flag = ("better" if t["better"] else "worse") if t["significant"] else ""
        print(
            f"  {k:30s} slope {t['slope_per_session']:+.3g}/session rho {t['spearman_rho']:+.2f}"
            f"  MDC95 {t['mdc95']:.3g} {flag}"
        )
    for a in result["alerts"]:
        print(f"  ALERT {a['kind']}: {a['message']}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("progress", help="a patient's trends, significant changes and alerts")
    p.add_argument("--patient", required=True, metavar="P")
    p.add_argument("--data", required=True, metavar="DIR", help="data folder")
    p.add_argument("--catalog", metavar="URL_OR_DIR", help="catalog location (default: DIR)")
    p.add_argument("--config", metavar="FILE", help="config with the patient's prescription")
    add_json(p)
    p.set_defaults(func=_progress, render=_render)
