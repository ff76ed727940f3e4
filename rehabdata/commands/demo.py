"""``rehab demo``: a simulated home programme, recorded, analysed, scored and shown.

``rehab demo [--patients N] [--weeks W] [--sessions-per-week K] [--out DIR] [--force]
[--jobs J]`` records N virtual patients (improving, stable, worsening, ...) over W weeks of K
home sessions through the real driver, firmware emulator, control loop and recorders in virtual
time (:mod:`rehabdata.demo`), then indexes the catalog, analyses every session, scores each
patient's progress, builds the dashboard into ``DIR/site`` and saves ``DIR/replay.rrd``.

An existing ``DIR`` is never overwritten: a second run stops with a message, unless ``--force``
or another ``--out``. ``--force`` removes exactly what the earlier demo wrote (its ``demo.json``
lists it) and refuses, removing nothing, if ``DIR`` holds anything else (a session folder or
file the demo did not write, a file put into one of its session folders or its ``site/``, a
therapist note in its catalog), naming the first such file.

``--jobs`` is at most the number of CPUs; a larger value is lowered to it, with a note.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from rehabdata.cli import add_json


def _demo(args: argparse.Namespace) -> dict[str, Any]:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from rehabdata.demo import check_args, max_jobs, prepare_out, run_demo

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from rehabdata.recorders.manifest import refuse_inside_session

    out = Path(args.out)
    refuse_inside_session(out, "the demo")
    check_args(args.patients, args.weeks, args.sessions_per_week, args.jobs)
    jobs = min(args.jobs, max_jobs())
    prepare_out(out, args.force)  # refuse an earlier run before any work
    if jobs < args.jobs:
        sys.stderr.write(
            f"rehab demo: --jobs {args.jobs} is more than the {jobs} CPU(s) here; "
            f"using {jobs} worker(s)\n"
        )
    console = Console(stderr=True)
    if not args.json:
        sys.stderr.write(
            f"rehab demo: {args.patients} virtual patient(s), {args.weeks} week(s) of "
            f"{args.sessions_per_week} session(s) a week, {jobs} worker(s), into {out}\n"
        )
    with Progress(
        TextColumn("{task.description:32s}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        disable=args.json,
    ) as bar:
        tasks: dict[str, Any] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        return run_demo(
            args.out,
            patients=args.patients,
            weeks=args.weeks,
            per_week=args.sessions_per_week,
            jobs=jobs,
            force=args.force,
            tiny=args.tiny,
            replay=not args.no_replay,
            progress=progress,
        )


def _fmt(v: Any, spec: str = ".3g") -> str:
    return "n/a" if v is None else format(v, spec)


def _render(r: dict[str, Any], args: argparse.Namespace) -> None:
    t = r["timing_s"]
    print(
        f"\nrecorded {r['sessions']} sessions ({r['simulated_seconds']:.0f} s simulated at 250 Hz, "
        f"{_fmt(t['realtime_factor'], '.1f')}x real time on {t['jobs']} worker(s)) "
        f"in {t['total']:.0f} s"
    )
    for f in r["sessions_failed"]:
        print(f"  FAILED {f['patient_id']}: {f['error']}")
    for s in r["interrupted"]:
        print(f"  interrupted: {s}")
    print("\nwhere everything is:")
    print(f"  data (one folder per session)  {r['out']}/<patient>/<session>/")
    print(f"  catalog                        {r['catalog']}")
    if r["site"]:
        print(f"  dashboard                      {r['site']}")
    if r["replay"]:
        print(f"  replay of {r['replayed_session']}")
        print(f"                                 {r['replay']}")
    print("\nnext, try:")
    for c in r["next"]:
        print(f"  {c}")
    print("\nwhat it found (unassisted score, lower is better):")
    for p in r["patients"]:
        print(
            f"  {p['patient_id']} ({p['profile']}): {p['sessions']} sessions, score "
            f"{_fmt(p['score_first'])} -> {_fmt(p['score_last'])} "
            f"(slope {_fmt(p['score_slope_per_session'], '+.3g')}/session, MDC95 "
            f"{_fmt(p['score_mdc95'])}): {p['trend']}"
        )
        for kind, text in p["alerts_by_kind"].items():
            print(f"      alert {kind}: {text}")
        if not p["alerts"]:
            print("      no alerts")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="simulate a home programme: record, analyse, dashboard, replay",
        description="Simulate weeks of home sessions of virtual patients through the real "
        "driver, emulator, control loop and recorders; index, analyse, build the dashboard "
        "and save a replay. Never overwrites an earlier run unless --force, and --force "
        "removes only what an earlier demo wrote: it refuses a folder holding anything else.",
    )
    p.add_argument("--patients", type=int, default=3, metavar="N", help="virtual patients (3)")
    p.add_argument("--weeks", type=int, default=4, metavar="W", help="weeks of programme (4)")
    p.add_argument(
        "--sessions-per-week", type=int, default=3, metavar="K", help="sessions a week (3)"
    )
    p.add_argument("--out", default="demo-data", metavar="DIR", help="output folder (demo-data)")
    p.add_argument(
        "--force",
        action="store_true",
        help="replace an earlier demo run in the output folder (refused, nothing removed, if "
        "the folder holds anything that demo did not write)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=2,
        metavar="J",
        help="worker processes (2; at most the number of CPUs: a larger J is lowered to it)",
    )
    p.add_argument("--no-replay", action="store_true", help="do not save the .rrd replay")
    p.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # tests: short sessions
    add_json(p)
    p.set_defaults(func=_demo, render=_render)
