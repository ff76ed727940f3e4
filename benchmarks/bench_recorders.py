"""Recorders: LeRobot fast path vs stock lerobot, MCAP read speed, bytes per recorded hour, and
the same crash applied to both LeRobot writers.

Baselines run in the same process: stock ``LeRobotDataset.add_frame`` + ``save_episode`` +
``finalize`` on the same 60 s, 250 Hz frames. Timing is noisy on a shared 2-core machine.

Recording on vs off (:func:`recording_on_off`): the real control process of a session
(``rehabdata.session._sim_control_main``: wall-clock emulator, board driver, control loop, plan
runner, safety limiter) for ``--seconds`` (20), once with the recorder process writing MCAP +
LeRobot (``run_session(..., realtime=True)``), once with the ring drained by a bare reader; the
control loop's ``period_error_p99_ms`` of both and their ratio (target <= 1.2).
``--rt-only`` runs only this part.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_HOME", tempfile.mkdtemp(prefix="rehab-hf-"))
# the stock writer's per-row `datasets.map` progress bar would bury the figures
os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")

RATE = 250
# `python -m benchmarks` puts the repository root on sys.path, where the folder `datasets/` would
# shadow Hugging Face `datasets` (which lerobot imports): drop it, the package is installed.
_ROOT = str(Path(__file__).resolve().parents[1])
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _ROOT]
if getattr(sys.modules.get("datasets"), "__file__", "").startswith(_ROOT):
    del sys.modules["datasets"]
_CRASH = r"""
import os, sys
from rehabdata.recorders.synthetic import synthetic_frames
kind, root = sys.argv[1], sys.argv[2]
fr, _ = synthetic_frames(n_trials=3, trial_s=0.2, rest_s=0.04)
if kind == "stock":
    from rehabdata.recorders.lerobot_stock import StockLeRobotWriter as W
else:
    from rehabdata.recorders.lerobot_writer import LeRobotFastWriter as W
w = W(root, fps=250, robot_type="fivebar")
for k in range(2):
    w.add_episode(fr[fr["trial_index"] == k], "reach")
os.kill(os.getpid(), 9)   # crash before finalize, in the third trial
"""


def _frames(seconds: float):
    from rehabdata.analysis.reach_sim import session_frames

    n = max(1, int(seconds // 3.4))
    return session_frames(n, assist_level=2, seed=1, fs=RATE, trial_s=3.0, rest_s=0.4)


def _crash_case(kind: str, tmp: Path) -> str:
    root = tmp / f"crash-{kind}"
    code = _CRASH
    subprocess.run([sys.executable, "-c", code, kind, str(root)], capture_output=True, cwd=tmp)
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = LeRobotDataset("rehabdata/crash", root=root)
        return f"loads: {ds.num_episodes} episodes, {len(ds)} frames"
    except Exception as e:  # noqa: BLE001
        return f"unreadable ({type(e).__name__}: local files incomplete, falls back to the Hub)"


_PLAN = {"exercise": "centre_out", "level": 2}


def _control_only(cfg, plan: dict, seconds: float):
    """The session's control process with no recorder: the ring drained here, frames kept."""
    import multiprocessing as mp

    import numpy as np

    from rehabdata.ring import LoopShm
    from rehabdata.session import _sim_control_main

    shm = LoopShm.create(int(cfg.control.ring_frames))
    chunks = []
    try:
        ctx = mp.get_context("spawn")
        p = ctx.Process(
            target=_sim_control_main,
            args=(shm.name, cfg.to_dict(), dict(plan, seconds=seconds), 0, True, None),
            name="rehab-control",
        )
        p.start()
        while p.is_alive():
            chunks.append(shm.frames.read())
            shm.events.pop_json()
            time.sleep(0.02)
        p.join()
        chunks.append(shm.frames.read())
        overflows = int(shm.status["ring_overflows"])
    finally:
        shm.close()
        shm.unlink()
    return np.concatenate(chunks), overflows


def recording_on_off(seconds: float = 20.0) -> dict:
    """period_error_p99_ms of the control loop with the recorder process on and off."""
    from rehabdata.config import Config
    from rehabdata.loop import timing_summary
    from rehabdata.recorders.mcap_reader import read_mcap
    from rehabdata.session import run_session

    cfg = Config()
    rate = float(cfg.control.rate_hz)
    tmp = Path(tempfile.mkdtemp(prefix="bench-rec-rt-"))
    try:
        t = time.perf_counter()
        man = run_session(tmp, "P001", cfg, dict(_PLAN, seconds=seconds), realtime=True)
        on_s = time.perf_counter() - t
        folder = tmp / "P001" / man["session_id"]
        fr_on = read_mcap(folder / "session.mcap").frames
        fr_off, off_overflows = _control_only(cfg, _PLAN, seconds)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    on, off = timing_summary(fr_on, rate), timing_summary(fr_off, rate)
    if "period_error_p99_ms" not in on or "period_error_p99_ms" not in off:
        msg = (
            f"recording on/off: too few frames (on {len(fr_on)}, status {man.get('status')}; "
            f"off {len(fr_off)}): the control process failed (its traceback is above)"
        )
        print(msg)
        return {"error": msg}
    out = {
        "seconds": seconds,
        "status_on": man.get("status"),
        "wall_s_on": on_s,
        "recording_on": on,
        "recording_off": off,
        "ring_overflows_off": off_overflows,
        "period_error_p99_ratio": on["period_error_p99_ms"] / off["period_error_p99_ms"],
    }
    print(f"control loop {seconds:g} s at {rate:g} Hz, wall clock (plan centre_out level 2)")
    print(f"  {'figure':26s} {'rec. on':>10s} {'rec. off':>10s} {'ratio':>7s}")
    for k in (
        "ticks",
        "rate_error_pct",
        "period_error_p99_ms",
        "missed_deadline_pct",
        "tick_compute_median_us",
        "tick_compute_p99_us",
    ):
        a, b = float(on.get(k, float("nan"))), float(off.get(k, float("nan")))
        print(f"  {k:26s} {a:10.4f} {b:10.4f} {a / b if b else float('nan'):7.2f}")
    print(f"  period_error_p99 ratio on/off {out['period_error_p99_ratio']:.2f} (target <= 1.2)")
    return out


def main(argv: list[str] | None = None) -> dict:
    import argparse

    ap = argparse.ArgumentParser(prog="bench_recorders")
    ap.add_argument("--seconds", type=float, default=20.0, help="recording on/off run time")
    ap.add_argument("--rt-only", action="store_true", help="only the recording on/off figures")
    args, _ = ap.parse_known_args(argv or [])
    if args.rt_only:
        return {"recording_on_off": recording_on_off(args.seconds)}
    from rehabdata.config import Config
    from rehabdata.recorders.lerobot_stock import StockLeRobotWriter
    from rehabdata.recorders.lerobot_writer import LeRobotFastWriter
    from rehabdata.recorders.mcap_reader import read_mcap
    from rehabdata.session import write_session_from_frames

    quick = "--quick" in (argv or [])
    tmp = Path(tempfile.mkdtemp(prefix="bench-rec-"))
    out: dict = {}
    # 1. LeRobot: one 60 s episode at 250 Hz
    fr, _ = _frames(70)
    ep = fr[:15000].copy()
    ep["trial_index"] = 0
    t = time.perf_counter()
    w = LeRobotFastWriter(tmp / "fast", fps=RATE, robot_type="fivebar")
    w.add_episode(ep, "reach")
    w.close()
    fast = time.perf_counter() - t
    t = time.perf_counter()
    s = StockLeRobotWriter(tmp / "stock", fps=RATE, robot_type="fivebar")
    s.add_episode(ep, "reach")
    s.close()
    stock = time.perf_counter() - t
    out["lerobot_fast_s_per_60s"] = fast
    out["lerobot_stock_s_per_60s"] = stock
    out["lerobot_speedup"] = stock / fast
    print(f"LeRobot 60 s @250 Hz: fast {fast:.3f} s, stock {stock:.2f} s -> {stock / fast:.0f}x")

    # 2. a recorded session: bytes per hour and MCAP read speed
    seconds = 120 if quick else 600
    fr, ev = _frames(seconds)
    t = time.perf_counter()
    folder = write_session_from_frames(tmp / "data", "P001", fr, ev, Config(), {}, session_id="b")
    wr = time.perf_counter() - t
    dur_h = len(fr) / RATE / 3600
    mcap_b = (folder / "session.mcap").stat().st_size
    lr_b = sum(p.stat().st_size for p in (folder / "lerobot").rglob("*") if p.is_file())
    t = time.perf_counter()
    sess = read_mcap(folder / "session.mcap")
    rd = time.perf_counter() - t
    assert len(sess.frames) == len(fr)
    out.update(
        {
            "session_frames": len(fr),
            "session_write_frames_per_s": len(fr) / wr,
            "mcap_mb_per_hour": mcap_b / dur_h / 1e6,
            "lerobot_mb_per_hour": lr_b / dur_h / 1e6,
            "mcap_read_frames_per_s": len(fr) / rd,
            "mcap_read_s_per_hour_extrapolated": 900_000 * rd / len(fr),
        }
    )
    print(
        f"session {len(fr)} frames: write {len(fr) / wr:.0f} frames/s; "
        f"MCAP {mcap_b / dur_h / 1e6:.0f} MB/h, LeRobot {lr_b / dur_h / 1e6:.0f} MB/h; "
        f"read {len(fr) / rd:.0f} frames/s -> {900_000 * rd / len(fr):.1f} s per 1-hour session"
    )
    # 3. the same crash (kill -9 during trial 3, before finalize) on both writers
    out["crash_stock"] = _crash_case("stock", tmp)
    out["crash_fast"] = _crash_case("fast", tmp)
    print(f"crash after 2 trials: stock lerobot {out['crash_stock']}")
    print(f"crash after 2 trials: fast writer   {out['crash_fast']}")
    shutil.rmtree(tmp, ignore_errors=True)
    # 4. the control loop's timing with the recorder process on and off
    out["recording_on_off"] = recording_on_off(args.seconds)
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
