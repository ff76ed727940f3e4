"""``rehab record``: record one session into ``DATA/<patient>/<session-id>/``.

``--sim`` runs the simulated robot and patient (virtual time by default: as fast as the machine
allows; ``--realtime`` paces it at the control rate). The plan is a TOML file (``--plan``, keys
``exercise``, ``level``, ``seconds``) or given inline with ``--exercise/--level/--seconds``.
"""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

from rehabdata.cli import add_json, seed_arg
from rehabdata.errors import UserError


def _plan(args: argparse.Namespace) -> dict:
    if args.plan:
        from rehabdata.plan import read_plan_file

        path = Path(args.plan)
        text = read_plan_file(path)  # (missing, a folder, unreadable, not UTF-8: one line)
        try:
            plan = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise UserError(f"{path}: not a valid TOML plan: {e}") from None
        if args.exercise is not None or args.seconds is not None or args.level is not None:
            raise UserError("give either --plan FILE or --exercise/--level/--seconds, not both")
        plan.setdefault("file", str(path))
        return plan
    if args.exercise is None or args.seconds is None:
        raise UserError("give --plan FILE, or --exercise E --seconds S (and --level N, default 3)")
    if args.seconds <= 0:
        raise UserError(f"--seconds {args.seconds} must be positive")
    from rehabdata.plan import DEFAULT_LEVEL

    level = DEFAULT_LEVEL if args.level is None else args.level
    return {"exercise": args.exercise, "level": level, "seconds": args.seconds}


def _check_plan(cfg, plan: dict, patient_model: str) -> float:
    """Refuse a bad plan, exercise, gain or patient model before anything starts; returns the
    plan's expected duration in seconds."""
    from rehabdata.drivers.patient import preset
    from rehabdata.plan import PlanRunner, plan_from_dict
    from rehabdata.session import plan_dict

    runner = PlanRunner(cfg, plan_from_dict(plan_dict(plan), plan.get("file", "plan")))
    try:
        preset(patient_model)
    except (KeyError, ValueError):
        raise UserError(
            f"--patient-model {patient_model!r}: not a preset (healthy, mild, moderate, severe, "
            "passive)"
        ) from None
    return float(plan.get("seconds") or runner.expected_duration)


def _record(args: argparse.Namespace) -> dict:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from rehabdata.config import load_config
    from rehabdata.recorders.manifest import validate_patient_id
    from rehabdata.session import run_session, session_folder

    if not args.sim:
        raise UserError("only --sim is available here: hardware recording needs a board URL")
    validate_patient_id(args.patient)
    cfg = load_config(args.config)
    plan = _plan(args)
    expected_s = _check_plan(cfg, plan, args.patient_model)
    from rehabdata.recorders.manifest import refuse_inside_session

    refuse_inside_session(args.data, "a new session")
    if args.session_id is not None:  # (an empty one too: not silently an automatic one)
        session_folder(args.data, args.patient, args.session_id)  # refuse early
    # a folder that cannot be made is said now, not after the recording began
    (Path(args.data) / args.patient).mkdir(parents=True, exist_ok=True)
    total = int(expected_s * cfg.control.rate_hz)
    with Progress(
        TextColumn("recording"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} ticks"),
        TimeElapsedColumn(),
        transient=True,
        console=_stderr_console(),
    ) as bar:
        task = bar.add_task("rec", total=total)
        m = run_session(
            args.data,
            args.patient,
            cfg,
            plan,
            session_id=args.session_id,
            realtime=args.realtime,
            seed=args.seed,
            options={"live": args.live, "lerobot": not args.no_lerobot},
            progress=lambda tick: bar.update(task, completed=min(tick + 1, total)),
            patient=args.patient_model,
        )
    folder = Path(args.data) / args.patient / m["session_id"]
    return {
        "ok": m["status"] == "complete",
        "session": str(folder),
        "status": m["status"],
        "session_id": m["session_id"],
        **m.get("counts", {}),
    }


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record one session (simulated with --sim)")
    p.add_argument("--sim", action="store_true", help="simulated robot and virtual patient")
    p.add_argument("--patient", required=True, help="pseudonymous patient id, e.g. P001")
    p.add_argument("--plan", metavar="FILE", help="TOML session plan (e.g. plans/home-week1.toml)")
    p.add_argument("--exercise", help="exercise name, e.g. centre_out, square, circle")
    p.add_argument("--level", type=int, help="assistance level 1..4 (default 3, free movement)")
    p.add_argument(
        "--seconds",
        type=float,
        help="session length in seconds (a trial under way when it is reached is finished)",
    )
    p.add_argument("--data", required=True, metavar="DIR", help="data folder (DATA)")
    p.add_argument("--session-id", help="session id (default: UTC time + random suffix)")
    p.add_argument("--realtime", action="store_true", help="wall-clock pacing (default virtual)")
    p.add_argument("--live", action="store_true", help="open a live Rerun view")
    p.add_argument("--no-lerobot", action="store_true", help="write only the MCAP")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument(
        "--patient-model",
        default="healthy",
        help="virtual patient preset for --sim: healthy, mild, moderate, severe, passive",
    )
    p.add_argument("--config", metavar="FILE", help="config file (default: built-in defaults)")
    add_json(p)
    p.set_defaults(func=_record)
