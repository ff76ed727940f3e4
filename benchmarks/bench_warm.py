"""The warming pass (``control.warm``, :class:`rehabdata.loop.TickWarmer`) against none, in one
run: the loop over the pty on the simulator (the plan of ``benchmarks loop``), with warming
switched off and on every other second by a ``warm`` command. The host's speed drifts by a
quarter within seconds, so runs one after the other compare the host more than the code; seconds
side by side in one run compare the code. The first two seconds (rest window and ramp) and
the tick each switch took effect in are left out.

``--what warm`` (the default) switches the whole warming, the pass and its last touch;
``--what warm_touch`` only the last touch (``control.warm_touch``), the pass running throughout.

Prints, for each side, the compute time's median and p99, the p99 of the period's error (a
pass that held up the start of a tick shows there) and the late ticks (begun more than a tenth
of a period late), their ratios, and in how many pairs of neighbouring seconds (each second is
in two pairs) the warmed one had the strictly lower median.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from rehabdata.commands.run import run_sim
from rehabdata.config import Config


def _switcher(what: str):
    def switch(shm, second: int) -> None:
        shm.send_command({"cmd": what, "on": second % 2 == 0})

    return switch


def run(rate: float, seconds: float, exercise: str, level: int, what: str = "warm") -> dict:
    cfg = Config()
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, rate_hz=rate))
    plan = {"exercise": exercise, "level": level, "seconds": seconds + 30}
    frames, events, info = run_sim(
        cfg,
        seconds,
        controller=("rehabdata.plan:build_plan", plan),
        limiter="rehabdata.safety:SafetyLimiter",
        each_second=_switcher(what),
    )
    res = info["result"]
    if res.get("error"):
        return {"error": res["error"]}
    # each tick's side, from the loop's own notes of the switches (the tick they took effect)
    ticks = frames["tick"]
    on = np.ones(len(frames), bool)  # control.warm is on from the start
    first = np.zeros(len(frames), bool)
    for e in events:
        if e.get("kind") == "NOTE" and "warm" in e.get("data", {}):
            k = np.searchsorted(ticks, e["tick"])
            on[k:] = bool(e["data"]["warm"])
            first[k : k + 1] = True
    keep = (ticks >= round(2 * rate)) & ~first
    # the seconds, as blocks of one side between switches
    block = np.cumsum(first)
    out: dict = {
        "rate_hz": rate,
        "warm_passes": res.get("warm_passes", 0),
        "warm_late_passes": res.get("warm_late_passes", 0),
        "warm_touches": res.get("warm_touches", 0),
        "warm_touch_pieces": res.get("warm_touch_pieces", 0),
        "warm_error": res.get("warm_error", ""),
    }
    comp, late = frames["compute_us"], frames["overrun"].astype(bool)
    perr = np.abs(frames["period_us"] * 1e-3 - 1e3 / rate)
    for name, m in (("warm", keep & on), ("no_warm", keep & ~on)):
        c = comp[m]
        nan = float("nan")
        out[name] = {
            "ticks": int(m.sum()),
            "compute_median_us": float(np.median(c)) if len(c) else nan,
            "compute_p99_us": float(np.percentile(c, 99)) if len(c) else nan,
            "period_error_p99_ms": float(np.percentile(perr[m], 99)) if len(c) else nan,
            "late_pct": 100.0 * float(late[m].mean()) if len(c) else nan,
        }
    meds = [
        (bool(on[keep & (block == b)][0]), float(np.median(comp[keep & (block == b)])))
        for b in np.unique(block[keep])
    ]
    pairs = [(a, b) for a, b in zip(meds, meds[1:], strict=False) if a[0] != b[0]]
    # the warmed second of the pair had the strictly lower median
    wins = sum((a[1] < b[1]) if a[0] else (b[1] < a[1]) for a, b in pairs)
    out["pairs"], out["warm_lower_in"] = len(pairs), wins
    out["median_ratio"] = out["warm"]["compute_median_us"] / out["no_warm"]["compute_median_us"]
    out["p99_ratio"] = out["warm"]["compute_p99_us"] / out["no_warm"]["compute_p99_us"]
    return out


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench_warm")
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--rates", default="250")  # (none above 250 Hz: WARM_MIN_PERIOD_NS)
    ap.add_argument("--exercise", default="centre_out")
    ap.add_argument("--level", type=int, default=2)
    ap.add_argument("--what", default="warm", choices=["warm", "warm_touch"])
    args, _ = ap.parse_known_args(argv)
    out: dict = {}
    for rate in (float(r) for r in args.rates.split(",")):
        r = run(rate, args.seconds, args.exercise, args.level, args.what)
        out[f"{rate:g}Hz"] = r
        what = "warming" if args.what == "warm" else "the last touch"
        print(f"{rate:g} Hz, {args.seconds:g} s, {what} off and on every other second")
        if r.get("error"):
            print(f"  loop error: {r['error']}")
            continue
        if r["warm_error"]:
            print(f"  warming stopped: {r['warm_error']} (later 'warm' seconds were not warmed)")
        print(f"  {'figure':22s} {'warm':>10s} {'no warm':>10s} {'ratio':>7s}")
        for k in ("compute_median_us", "compute_p99_us", "period_error_p99_ms", "late_pct"):
            a, b = r["warm"][k], r["no_warm"][k]
            print(f"  {k:22s} {a:10.4g} {b:10.4g} {a / b if b else float('nan'):7.2f}")
        print(
            f"  warmed second lower in {r['warm_lower_in']} of {r['pairs']} neighbouring pairs;"
            f" {r['warm_passes']} warming passes, {r['warm_late_passes']} into the last stretch"
        )
        if r["warm_touches"]:
            print(
                f"  {r['warm_touches']} last touches, "
                f"{r['warm_touch_pieces'] / r['warm_touches']:.2f} of their 5 pieces on average"
            )
    return out
