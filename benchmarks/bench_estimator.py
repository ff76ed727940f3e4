"""Kalman fusion on simulated ground truth against finite differencing of the encoder."""

from __future__ import annotations

import argparse

from rehabdata.commands.bench import score_estimator


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench_estimator")
    ap.add_argument("--seconds", type=float, default=60.0)
    args, _ = ap.parse_known_args(argv)
    r = score_estimator(seconds=args.seconds)
    r.pop("innovation", None)
    print(
        f"velocity RMSE: KF {r['velocity_rmse_kf']:.5f} rad/s vs finite difference "
        f"{r['velocity_rmse_finite_difference']:.5f} rad/s -> ratio {r['velocity_rmse_ratio']:.3f}"
        " (target <= 0.25)"
    )
    print(
        f"angle RMSE: {r['angle_rmse_kf_rad']:.3e} rad = {r['angle_rmse_counts']:.2f} counts "
        "(target <= 1)"
    )
    print(
        f"step: steady state {r['step_us_steady_state']:.2f} us vs filterpy "
        f"{r['step_us_filterpy']:.1f} us -> {r['step_speedup']:.1f}x; the full filter in "
        f"floats {r['step_us_full_floats']:.1f} us -> "
        f"{r['step_us_filterpy'] / r['step_us_full_floats']:.1f}x faster than filterpy"
    )
    return r
