"""``rehab demo``: PLACEHOLDER until the simulated-session demo exists.

For now it runs the workspace analysis of both robots (``rehab workspace``) and writes its PNG
figures to ``./out/workspace``. The engineer who builds the real demo replaces this module.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rehabdata.cli import add_json
from rehabdata.commands.workspace import (
    render_fivebar,
    render_serial2r,
    run_fivebar,
    run_serial2r,
)


def _demo(args: argparse.Namespace) -> dict:
    out = Path(args.out)
    sys.stderr.write(f"rehab demo (placeholder): workspace analysis, figures in {out}\n")
    fivebar = run_fivebar(out=out)
    serial = {m: run_serial2r(mount=m, out=out) for m in ("tabletop", "vertical")}
    figures = fivebar.get("figures", []) + [f for r in serial.values() for f in r["figures"]]
    return {
        "placeholder": True,
        "out": str(out),
        "figures": figures,
        "fivebar": fivebar,
        "serial2r": serial,
    }


def _render(result: dict, args: argparse.Namespace) -> None:
    render_fivebar({k: v for k, v in result["fivebar"].items() if k != "figures"})
    for r in result["serial2r"].values():
        print()
        render_serial2r({k: v for k, v in r.items() if k != "figures"})
    print()
    for f in result["figures"]:
        print(f"wrote {f}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the demo (placeholder: the workspace analysis)")
    p.add_argument("--out", metavar="DIR", default="out/workspace", help="figure folder")
    add_json(p)
    p.set_defaults(func=_demo, render=_render)
