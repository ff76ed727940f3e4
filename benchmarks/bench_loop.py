"""Control-loop timing over the pty on the simulator: absolute deadlines against the relative
sleep(period - work) loop (lerobot's), at 250 Hz and 1 kHz, in the same process.

The whole tick by default (``--scenario plan``): the plan runner on ``centre_out`` level 2 (the
channel, the costliest law) and the real :class:`rehabdata.safety.SafetyLimiter`;
``--scenario hold`` runs the zero-torque controller with ``--limiter`` (pass-through by default).
``--exercise``/``--level`` pick another plan block.

Noisy on a shared machine: run it when nothing else is busy. ``--seconds S`` runs it short.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from rehabdata import rt
from rehabdata.commands.run import TIMING_KEYS, run_sim
from rehabdata.config import Config
from rehabdata.loop import timing_summary

KEYS = tuple(k for k in TIMING_KEYS if k != "ring_overflows")  # printed beside the baseline


def relative_sleep_baseline(rate_hz: float, seconds: float, work) -> dict:
    """The baseline: ``sleep(period - work)`` after each tick's work (lerobot-record style)."""
    period = 1.0 / rate_hz
    n = round(seconds * rate_hz)
    t = np.zeros(n, dtype=np.int64)
    comp = np.zeros(n)
    for k in range(n):
        t0 = time.perf_counter()
        t[k] = time.monotonic_ns()
        work()
        w = time.perf_counter() - t0
        comp[k] = w * 1e6
        if period - w > 0:
            time.sleep(period - w)
    frames = np.zeros(
        n, dtype=[("t_ns", "i8"), ("period_us", "f4"), ("compute_us", "f4"), ("overrun", "u1")]
    )
    frames["t_ns"] = t
    frames["period_us"][1:] = np.diff(t) * 1e-3
    frames["compute_us"] = comp
    late = np.diff(t) > 1.1 * period * 1e9
    frames["overrun"][1:] = late
    return timing_summary(frames, rate_hz)


def _board_work(url_cfg):
    """One tick of board I/O for the baseline: read the newest state, send zero torque."""
    board = url_cfg

    def work():
        board.latest()
        board.send_torque((0.0, 0.0), True)

    return work


def run_rate(rate: float, seconds: float, limiter: str, controller=None) -> dict:
    cfg = Config()
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, rate_hz=rate))
    frames, _, info = run_sim(cfg, seconds, controller=controller, limiter=limiter)
    res = info["result"]
    s = timing_summary(frames, rate, res.get("skipped_deadlines", 0))
    s["ring_overflows"] = info["status"].get("ring_overflows", 0)
    s["realtime"] = res.get("rt", {})
    s["error"] = res.get("error", "")
    s["host"] = info["host"]
    return s


def run_baseline(rate: float, seconds: float) -> dict:
    from rehabdata.drivers.board import BoardDriver
    from rehabdata.drivers.emulator import emulator_for

    cfg = Config()
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, rate_hz=rate))
    emu = emulator_for(cfg, transport="pty", time_mode="wall")
    url = emu.start()
    board = BoardDriver(url, cfg)
    try:
        board.open()
        board.zero()
        before = rt.cpu_times()  # over the whole run only (nothing else runs here meanwhile)
        s = relative_sleep_baseline(rate, seconds, _board_work(board))
        s["host"] = {"steal_pct": rt.steal_pct(before, rt.cpu_times())}
        return s
    finally:
        board.close()
        emu.stop()


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench_loop")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rates", default="250,1000")
    ap.add_argument("--scenario", choices=("plan", "hold"), default="plan")
    ap.add_argument("--exercise", default="centre_out")
    ap.add_argument("--level", type=int, default=2)
    ap.add_argument(
        "--limiter",
        default=None,
        help="limiter plug-in (default: SafetyLimiter for plan, PassThroughLimiter for hold)",
    )
    args, _ = ap.parse_known_args(argv)
    if args.scenario == "plan":
        limiter = args.limiter or "rehabdata.safety:SafetyLimiter"
        # the plan outlasts the run (the loop ends at --seconds)
        plan = {"exercise": args.exercise, "level": args.level, "seconds": args.seconds + 30}
        controller = ("rehabdata.plan:build_plan", plan)
        label = f"plan {args.exercise} level {args.level} + {limiter.split(':')[-1]}"
    else:
        limiter = args.limiter or "rehabdata.loop:PassThroughLimiter"
        controller, label = None, f"zero torque + {limiter.split(':')[-1]}"
    out: dict = {"scenario": label}
    for rate in (float(r) for r in args.rates.split(",")):
        loop = run_rate(rate, args.seconds, limiter, controller)
        base = run_baseline(rate, args.seconds)
        out[f"{rate:g}Hz"] = {"absolute_deadline": loop, "relative_sleep": base}
        print(f"{rate:g} Hz, {args.seconds:g} s over the pty ({label})")
        if loop.get("error"):
            print(f"  loop error: {loop['error']}")
        print(f"  {'figure':26s} {'absolute':>12s} {'relative':>12s} {'ratio':>8s}")
        for k in KEYS:
            a, b = loop.get(k, float("nan")), base.get(k, float("nan"))
            ratio = b / a if a else float("inf")
            print(f"  {k:26s} {a:12.4f} {b:12.4f} {ratio:8.1f}")
        a, b = loop["host"].get("steal_pct"), base["host"].get("steal_pct")
        if a is not None and b is not None:  # the host's share of the CPUs (Linux guests)
            print(f"  {'host_steal_pct':26s} {a:12.4f} {b:12.4f}")
            h = loop["host"]
            q, w = h.get("missed_deadline_pct_no_steal"), h.get("missed_deadline_pct_with_steal")
            if q is not None:
                print(
                    f"  the loop's {h['intervals'] - h['intervals_with_steal']} of "
                    f"{h['intervals']} tenths of a second without steal on its CPU: "
                    f"missed_deadline_pct {q:.4f}, tick_compute_median_us "
                    f"{h['tick_compute_median_us_no_steal']:.1f}"
                    + (
                        f" (with steal: {w:.4f}, {h['tick_compute_median_us_with_steal']:.1f})"
                        if w is not None
                        else ""
                    )
                )
        print(f"  ring_overflows {loop['ring_overflows']}; real-time {loop['realtime']}")
    return out
