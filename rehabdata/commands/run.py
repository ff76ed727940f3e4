"""``rehab run``: the control loop on the simulator (or a board) with its timing figures.

``rehab run --sim [--rate HZ] --seconds S --json`` starts the firmware emulator over a
pseudo-terminal in wall-clock time in this process, the control loop in a spawned real-time
process that opens the pty like a serial device, drains the frame ring here, and prints the
timing figures (keys in :data:`TIMING_KEYS`). ``--virtual`` runs the emulator in lock-step
virtual time instead (as fast as possible; the recorded period is the nominal one).

Extension points (for ``--plan FILE | --exercise E --level N``): :func:`add_controller_options`
adds options, :func:`controller_spec` turns them into the loop's controller plug-in, and
:func:`extra_figures` adds keys computed from the frames and events of the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rehabdata import rt
from rehabdata.cli import add_json, seed_arg
from rehabdata.config import Config, check_rate, load_config
from rehabdata.errors import UserError
from rehabdata.loop import (
    DEFAULT_CONTROLLER,
    LoopSpec,
    PluginSpec,
    start_control_process,
    timing_summary,
)
from rehabdata.ring import LoopShm

#: how often the run reads the host's steal time (its resolution: the kernel's clock tick, 10 ms)
STEAL_EVERY_S = 0.1

#: the longest run ``rehab run`` takes (a day)
MAX_RUN_SECONDS = 86400.0

TIMING_KEYS = (
    "rate_hz_achieved",
    "rate_error_pct",
    "period_error_p99_ms",
    "missed_deadline_pct",
    "tick_compute_median_us",
    "tick_compute_p99_us",
    "ring_overflows",
)


# --- extension points --------------------------------------------------------------------------
def add_controller_options(p: argparse.ArgumentParser) -> None:
    """Options that choose the controller: a plan (file or one exercise block) or a hold."""
    p.add_argument("--plan", metavar="FILE", help="TOML session plan, e.g. plans/home-week1.toml")
    p.add_argument("--exercise", help="one exercise block: centre_out, square, circle, ...")
    p.add_argument(
        "--level", type=int, help="assistance level 1-4 of --exercise (default 3, free movement)"
    )
    p.add_argument(
        "--hold",
        action="store_true",
        help="no plan: softly hold the start pose instead of the default zero torque",
    )


def plan_controller(cfg: Config, plan: dict[str, Any], seed: int = 0) -> Any:
    """Loop plug-in (built in the control process): the plan runner of a plan dict."""
    from rehabdata.plan import PlanRunner, plan_from_dict

    return PlanRunner(cfg, plan_from_dict(plan, "plan"), seed=seed)


def _plan_dict(args: argparse.Namespace, cfg: Config) -> tuple[dict[str, Any] | None, float]:
    """The plan of these options as a plan dict, validated here (before any torque), and its
    expected duration in seconds (0 without a plan)."""
    if args.plan is None and args.exercise is None:
        if args.level is not None:
            raise UserError("--level goes with --exercise")
        return None, 0.0
    from rehabdata.plan import build_plan, plan_to_dict

    # with a plan, --seconds bounds the run; with one exercise it is the block's length
    seconds = None if args.plan else args.seconds
    runner = build_plan(cfg, args.plan, args.exercise, args.level, seconds, seed=args.seed)
    return plan_to_dict(runner.plan), runner.expected_duration


def controller_spec(
    args: argparse.Namespace, cfg: Config, plan: dict[str, Any] | None = None
) -> PluginSpec:
    """The controller plug-in for these options (built inside the control process); ``plan``:
    the options' plan dict when the caller already has it."""
    if plan is None:
        plan, _ = _plan_dict(args, cfg)
    if plan is not None:
        if args.hold:
            raise UserError("--hold and a plan exclude each other")
        return ("rehabdata.commands.run:plan_controller", {"plan": plan, "seed": args.seed})
    return (DEFAULT_CONTROLLER, {"mode": "hold" if args.hold else "zero"})


def extra_figures(
    args: argparse.Namespace, cfg: Config, frames: np.ndarray, events: list[dict[str, Any]]
) -> dict[str, Any]:
    """Keys beyond the timing figures: a plan's tracking error, torques, forces, safety."""
    if args.plan is None and args.exercise is None:
        return {}
    from rehabdata.plan import summary

    return summary(frames, events)


# --- the command ------------------------------------------------------------------------------
def with_rate(cfg: Config, rate_hz: float | None) -> Config:
    if rate_hz is None:
        return cfg
    if not 50.0 <= rate_hz <= 2000.0:
        raise UserError(f"--rate {rate_hz:g} is out of range [50, 2000] Hz")
    check_rate(rate_hz, "--rate")
    return dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, rate_hz=rate_hz))


def run_sim(
    cfg: Config,
    seconds: float,
    *,
    controller: PluginSpec = None,
    limiter: PluginSpec = None,
    realtime: bool | None = None,
    virtual: bool = False,
    faults: str | None = None,
    seed: int = 0,
    cpu: int | None = -1,
    progress: bool = False,
    sections: bool = False,
    each_second: Callable[[LoopShm, int], None] | None = None,
) -> tuple[np.ndarray, list[dict[str, Any]], dict[str, Any]]:
    """Run the loop process against the emulator over a pty; returns (frames, events, info).
    ``sections``: time each section of the tick too (``info["result"]["sections"]``).
    ``each_second(shm, k)``: called about once a second while the loop runs (k = 1, 2, ...),
    to send it commands (``shm.commands``)."""
    from rehabdata.drivers.emulator import emulator_for

    if seconds <= 0:
        raise UserError(f"--seconds must be positive, not {seconds:g}")
    emu = emulator_for(
        cfg,
        seed=seed,
        transport="pty",
        time_mode="lockstep" if virtual else "wall",
        faults=faults,
    )
    url = emu.start()
    shm = LoopShm.create(cfg.control.ring_frames)
    steal = rt.StealMeter()  # the host's share of the CPUs, read here every STEAL_EVERY_S
    chunks: list[np.ndarray] = []
    events: list[dict[str, Any]] = []
    proc = None
    try:
        spec = LoopSpec(
            cfg=cfg,
            url=url,
            shm_name=shm.name,
            seconds=seconds,
            controller=controller,
            limiter=limiter,
            realtime=cfg.control.realtime if realtime is None else realtime,
            rt_kwargs={"cpu": cpu},
            virtual_time=virtual,
            sections=sections,
        )
        st = shm.status
        if virtual:  # the screen in the loop's time: read as the board ticks, not polled here
            emu.screen_source = lambda: (
                (float(st["screen"][0]), float(st["screen"][1])) if st["screen_on"] else None
            )
        proc = start_control_process(spec, shm)
        steal.sample()
        screen_on = False
        t_report = t_second = time.monotonic() + 1.0
        t_steal = time.monotonic() + STEAL_EVERY_S
        second = 0
        while True:
            try:
                alive = proc.alive
                if time.monotonic() > t_steal:
                    t_steal += STEAL_EVERY_S
                    steal.sample()
                chunks.append(shm.frames.read())
                events += shm.events.pop_json()
                on = bool(st["screen_on"])
                if not virtual and (on or screen_on):
                    emu.show_target(np.array(st["screen"]) if on else None)
                    screen_on = on
                if each_second is not None and time.monotonic() > t_second:
                    t_second += 1.0
                    second += 1
                    each_second(shm, second)
                if progress and time.monotonic() > t_report:
                    t_report += 1.0
                    sys.stderr.write(f"\rtick {int(st['tick'])}  ")
                    sys.stderr.flush()
                if not alive:
                    break
                time.sleep(0.02)
            except KeyboardInterrupt:
                shm.request_stop()
        result = proc.join(5.0) or {}
        steal.sample()
        chunks.append(shm.frames.read())
        events += shm.events.pop_json()
        status = shm.status_dict()
    finally:
        if proc is not None and proc.alive:
            proc.stop()
        if progress:
            sys.stderr.write("\n")
        emu.stop()
        shm.close()
        shm.unlink()
    frames = np.concatenate(chunks) if chunks else np.zeros(0)
    loop_cpu = ((result.get("rt") or {}).get("affinity") or [None])[0]
    info = {
        "host": steal.figures(frames, cfg.control.rate_hz, loop_cpu),
        "result": result,
        "status": status,
        "emulator": emu.report(),
        "exitcode": proc.exitcode if proc is not None else None,
        "last_torque": list(getattr(emu, "tau", [0.0, 0.0])),
        "torque_enabled_at_end": bool(getattr(emu, "enable", False)),
    }
    return frames, events, info


def _run(args: argparse.Namespace) -> dict[str, Any]:
    if not args.sim:
        raise UserError("only --sim is supported so far: add --sim to run on the simulator")
    if args.seconds is not None and not 0 < args.seconds <= MAX_RUN_SECONDS:
        raise UserError(f"--seconds {args.seconds:g} is out of range (0, {MAX_RUN_SECONDS:g}]")
    if args.cpu is not None and args.cpu not in (-1, -2):
        cpus = rt.usable_cpus()
        if args.cpu < 0 or (cpus and args.cpu not in cpus):
            raise UserError(
                f"--cpu {args.cpu}: not a CPU this process may use ({cpus}; -1: the last, -2: "
                "no pinning)"
            )
    cfg = with_rate(load_config(args.config), args.rate)
    plan, expected_s = _plan_dict(args, cfg)
    controller = controller_spec(args, cfg, plan)
    if args.seconds is None:
        args.seconds = expected_s * 1.2 + 5.0 if args.plan is not None else 10.0
    if args.faults:
        from rehabdata.drivers.emulator import parse_faults

        # (a plan ends the run at its end, before --seconds' bound)
        ends = min(args.seconds, expected_s) if plan is not None and expected_s else args.seconds
        parse_faults(args.faults).check_within(ends, f"--faults {args.faults}")
    frames, events, info = run_sim(
        cfg,
        args.seconds,
        controller=controller,
        realtime=False if args.no_realtime else None,
        virtual=args.virtual,
        faults=args.faults,
        seed=args.seed,
        cpu=None if args.cpu is None or args.cpu == -2 else args.cpu,
        progress=not args.json,
        sections=args.sections,
    )
    res = info["result"]
    out: dict[str, Any] = {
        # (a run a lasting board fault ended did not run: not ok)
        "ok": not res.get("error") and not str(res.get("reason", "")).startswith("board fault"),
        "mode": "virtual" if args.virtual else "wall",
    }
    timing = timing_summary(frames, cfg.control.rate_hz, res.get("skipped_deadlines", 0))
    out.update({k: timing.get(k) for k in TIMING_KEYS if k != "ring_overflows"})
    out["ring_overflows"] = int(info["status"].get("ring_overflows", 0))
    out.update(
        {
            "rate_hz": cfg.control.rate_hz,
            "seconds": args.seconds,
            "ticks": int(len(frames)),
            "period_error_median_ms": timing.get("period_error_median_ms"),
            "period_error_max_ms": timing.get("period_error_max_ms"),
            "tick_compute_max_us": timing.get("tick_compute_max_us"),
            "skipped_deadlines": res.get("skipped_deadlines", 0),
            "missed_samples": res.get("missed_samples", 0),
            "phase_lock": res.get("phase_lock", {}),
            "warm_passes": res.get("warm_passes", 0),
            "warm_late_passes": res.get("warm_late_passes", 0),
            "warm_touches": res.get("warm_touches", 0),
            "warm_touch_pieces": res.get("warm_touch_pieces", 0),
            "warm_twin_dropped": res.get("warm_twin_dropped", 0),
            "warm_error": res.get("warm_error", ""),
            "reason": res.get("reason", ""),
            "error": res.get("error", ""),
            "realtime": res.get("rt", {}),
            "host": info["host"],
            "events": len(events),
            "torque_zero_at_end": not info["torque_enabled_at_end"],
            "link": {
                k: res.get("link", {}).get(k)
                for k in ("crc_errors", "drops", "sequence_gaps", "reconnects", "rtt_ms_mean")
            },
        }
    )
    if args.sections:
        out["sections"] = res.get("sections", {})
    est = res.get("estimator", {})
    if est:
        out["estimator"] = {
            j: {k: d[k] for k in ("fast_steps", "full_steps", "gated", "nis_mean")}
            for j, d in est.items()
        }
    out.update(extra_figures(args, cfg, frames, events))
    return out


def _render(result: dict[str, Any], args: argparse.Namespace) -> None:
    def g(k: str, fmt: str) -> str:
        v = result.get(k)
        return "n/a" if v is None else format(v, fmt)

    print(
        f"{result['mode']} clock, {result['ticks']} ticks at {result['rate_hz']:g} Hz "
        f"({result['reason'] or 'ended'})"
    )
    print(
        f"  rate achieved      {g('rate_hz_achieved', '.4f')} Hz "
        f"(error {g('rate_error_pct', '.4f')} %)"
    )
    print(
        f"  period error       p99 {g('period_error_p99_ms', '.3f')} ms, "
        f"max {g('period_error_max_ms', '.3f')} ms"
    )
    print(f"  missed deadlines   {g('missed_deadline_pct', '.3f')} %")
    print(
        f"  tick compute       median {g('tick_compute_median_us', '.1f')} us, "
        f"p99 {g('tick_compute_p99_us', '.1f')} us"
    )
    for name, d in (result.get("sections") or {}).items():
        print(f"    {name:<16} median {d['median_us']:6.1f} us, p99 {d['p99_us']:6.1f} us")
    print(f"  ring overflows     {result['ring_overflows']}")
    print(f"  missed samples     {result.get('missed_samples', 0)} ticks without a new state")
    if result.get("warm_passes") or result.get("warm_error"):
        why = f" (stopped: {result['warm_error']})" if result.get("warm_error") else ""
        print(
            f"  warming            {result['warm_passes']} passes before the deadline, "
            f"{result.get('warm_late_passes', 0)} of them into the last stretch{why}"
        )
        n = result.get("warm_touches", 0)
        if n:
            pieces = result.get("warm_touch_pieces", 0) / n
            print(f"  last touch         {n} touches, {pieces:.2f} of their 5 pieces on average")
    pl = result.get("phase_lock") or {}
    if pl and not pl.get("locked", True):
        print("  phase lock         off: the board streams at another rate than the loop")
    elif pl and pl.get("lead_us", -1) >= 0:
        print(
            f"  phase lock         {pl['shifts']} shift(s) of {pl['shifted_us']:.0f} us in all; "
            f"states arrive {pl['lead_us']:.0f} us before the deadline (margin "
            f"{pl['margin_us']:.0f} us, jitter {pl['jitter_us']:.0f} us)"
        )
    elif pl:
        print("  phase lock         no check yet (it looks at one second of states)")
    rtd = result.get("realtime") or {}
    if rtd:
        refused = rtd.get("refused") or {}
        print(
            f"  real-time          fifo={rtd.get('sched_fifo')} cpu={rtd.get('affinity')} "
            f"mlock={rtd.get('mlockall')} gc={rtd.get('gc_frozen')} "
            f"awake={rtd.get('keep_awake')}" + (f"  not granted: {refused}" if refused else "")
        )
    host = result.get("host") or {}
    if host.get("steal_pct") is not None:
        loop = host.get("steal_pct_loop_cpu")
        quiet = host.get("missed_deadline_pct_no_steal")
        print(
            f"  host steal         {host['steal_pct']:.2f} % of all CPUs"
            + (f", {loop:.2f} % of the loop's" if loop is not None else "")
            + f"; {host['intervals_with_steal']} of {host['intervals']} tenths of a second "
            + ("with steal on its CPU" if loop is not None else "with steal")
            + (f", {quiet:.3f} % missed deadlines in the rest" if quiet is not None else "")
        )
    if result.get("error"):
        print(f"  error: {result['error']}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the real-time control loop (on the simulator: --sim)")
    p.add_argument("--sim", action="store_true", help="the simulator over a pseudo-terminal")
    p.add_argument("--rate", type=float, metavar="HZ", help="control rate (default: config)")
    p.add_argument(
        "--seconds",
        type=float,
        metavar="S",
        help="run time (default 10 s, or the whole plan); with --exercise, the block's length",
    )
    p.add_argument("--config", metavar="FILE", help="config file (default: built-in defaults)")
    p.add_argument(
        "--virtual", action="store_true", help="lock-step virtual time (as fast as possible)"
    )
    p.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO etc.")
    p.add_argument(
        "--cpu", type=int, default=-1, metavar="N", help="pin the loop to CPU N (-1: last, -2: no)"
    )
    p.add_argument("--faults", metavar="SPEC", help="emulator fault injection, e.g. drop=1e-3")
    p.add_argument("--seed", type=seed_arg, default=0, help="simulator and patient seed")
    p.add_argument(
        "--sections",
        action="store_true",
        help="time each section of the tick too (read, estimate, controller, limiter, send, "
        "frame, post; the timing itself adds to the tick's compute time)",
    )
    add_controller_options(p)
    add_json(p)
    p.set_defaults(func=_run, render=_render)
