"""Safety limiter cost per call on one state: the scalar fast path (``apply``, what the loop
calls each tick) beside the NumPy batch path on the same state (``apply_batch``).

States: a LoopState-like object with (2,) arrays at random points of the user workspace (a few
beyond it, so the walls act sometimes), joint speeds ~ N(0, 1) rad/s, torques ~ N(0, 2) N m.
"""

from __future__ import annotations

import argparse
import time
import types

import numpy as np

from rehabdata.config import Config, serial2r_config
from rehabdata.safety import SafetyLimiter

ROBOTS = {
    "fivebar": Config,
    "serial2r_tabletop": lambda: serial2r_config("tabletop"),
    "serial2r_vertical": lambda: serial2r_config("vertical"),
}


def _states(lim: SafetyLimiter, n: int, seed: int):
    r = lim.robot
    rng = np.random.default_rng(seed)
    a, b = lim.ws.semi_axes
    p = lim.ws.c + rng.uniform(-1.1, 1.1, (n, 2)) * [a, b] / np.sqrt(2)
    q = r.inverse_kinematics(p, check=False)
    q = np.where(np.isfinite(q), q, r.inverse_kinematics(lim.ws.c))
    qd = rng.normal(0, 1, (n, 2))
    out = []
    for i in range(n):
        jx = np.nan_to_num(r.jacobian(q[i]))
        x = np.asarray(r.forward_kinematics(q[i]), float)
        out.append(
            types.SimpleNamespace(q=q[i].copy(), qd=qd[i].copy(), hand_pos=x, hand_vel=jx @ qd[i])
        )
    return out, rng.normal(0, 2, (n, 2))


def _per_call_us(fn, states, taus, repeat: int) -> dict:
    per = []
    for _ in range(repeat):
        for s, t in zip(states, taus, strict=True):
            t0 = time.perf_counter_ns()
            fn(t, s)
            per.append(time.perf_counter_ns() - t0)
    a = np.asarray(per) * 1e-3
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99))}


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench_safety")
    ap.add_argument("--states", type=int, default=500)
    ap.add_argument("--repeat", type=int, default=4)
    args, _ = ap.parse_known_args(argv)
    out: dict = {}
    print(f"SafetyLimiter per call on one state ({args.states} states x {args.repeat})")
    print(f"  {'robot':20s} {'fast med':>9s} {'fast p99':>9s} {'batch med':>10s} {'ratio':>7s}")
    for name, make in ROBOTS.items():
        lim = SafetyLimiter(make())
        states, taus = _states(lim, args.states, seed=1)
        fast = _per_call_us(lim.apply, states, list(taus), args.repeat)
        batch = _per_call_us(lim.apply_batch, states, list(taus), max(1, args.repeat // 2))
        ratio = batch["median_us"] / fast["median_us"]
        out[name] = {"fast": fast, "batch": batch, "speedup": ratio}
        print(
            f"  {name:20s} {fast['median_us']:9.1f} {fast['p99_us']:9.1f} "
            f"{batch['median_us']:10.1f} {ratio:7.1f}x"
        )
    return out


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
