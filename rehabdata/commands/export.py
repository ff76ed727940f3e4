"""``rehab export lerobot SESSION... --out DIR``: one LeRobot dataset from several sessions.

Every input is checked before anything is written (``DIR`` new, each session once and with at
least one trial, one frame rate); a run that fails leaves no ``DIR`` behind."""

from __future__ import annotations

import argparse

from rehabdata.cli import add_json


def _export(args: argparse.Namespace) -> dict:
    from rich.console import Console
    from rich.progress import Progress

    from rehabdata.datasets.export import export_lerobot

    # the bar starts once every input has been checked, so a refusal is one line on stderr
    bar: Progress | None = None
    task = None

    def progress(i: int, n: int) -> None:
        nonlocal bar, task
        if bar is None:
            bar = Progress(console=Console(stderr=True), transient=True)
            bar.start()
            task = bar.add_task("exporting", total=n)
        bar.update(task, completed=i)

    try:
        from rehabdata.recorders.manifest import refuse_inside_session

        refuse_inside_session(args.out, "an export")
        return export_lerobot(args.sessions, args.out, repo_id=args.repo_id, progress=progress)
    finally:
        if bar is not None:
            bar.stop()


def _render(r: dict, args: argparse.Namespace) -> None:
    print(
        f"{r['out']}: {r['episodes']} episodes, {r['frames']} frames from "
        f"{len(r['sessions'])} sessions"
    )
    for s in r["sessions"]:
        if s["cut_off_trials"]:
            print(f"  {s['session']}: its last trial was cut off before its end, left out")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export sessions to other formats")
    es = p.add_subparsers(dest="export_format", metavar="FORMAT", parser_class=type(p))
    es.required = True
    lr = es.add_parser("lerobot", help="one LeRobot v3.0 dataset from sessions' MCAP files")
    lr.add_argument(
        "sessions",
        nargs="+",
        metavar="SESSION",
        help="session folders or MCAP files, each once and each with at least one trial",
    )
    lr.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="new dataset folder (must not exist; not left behind if the export fails)",
    )
    lr.add_argument("--repo-id", default="rehabdata/export")
    add_json(lr)
    lr.set_defaults(func=_export, render=_render)
