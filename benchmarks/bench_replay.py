"""Replay speed: a 1-hour 250 Hz session into an .rrd with ``send_columns`` against per-frame
``rr.log`` (the baseline, timed on a slice and extrapolated), and what ``lerobot-dataset-viz``
would show of the same data.

Target (issue 8): <= 10 s for the hour, >= 20x faster than the baseline.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from rehabdata import schema
from rehabdata.analysis import replay as R
from rehabdata.analysis.demo_data import FS_HZ, demo_events, demo_frames


def per_frame_baseline(data: R.ReplayInput, rrd: Path, n: int) -> float:
    """Seconds to log the first ``n`` frames with one ``rr.log`` per entity per frame."""
    import rerun as rr

    rec = rr.RecordingStream("rehabdata/baseline")
    rec.save(rrd)
    cols = {k: v[:n] for k, v in data.columns.items()}
    t0 = int(cols[R._col("t_ns")][0])
    t_ns = cols[R._col("t_ns")]
    values = {
        f.name: R.field_values(cols, f.name)
        for f in schema.FRAME_FIELDS
        if f.name not in R.INDEX_FIELDS
    }
    hand = R.field_values(cols, "hand_pos")
    target = R.field_values(cols, "target_pos")
    start = time.perf_counter()
    links = np.nan_to_num(data.robot.link_points(R.field_values(cols, "joint_angle")))
    for i in range(n):
        rec.set_time(R.TIMELINE, duration=(int(t_ns[i]) - t0) * 1e-9)
        rec.log("world/robot/links", rr.LineStrips2D([links[i]]))
        rec.log("world/hand", rr.Points2D([hand[i]]))
        rec.log("world/hand_track", rr.Points2D([hand[i]]))
        rec.log("world/target", rr.Points2D([target[i]]))
        for f in schema.FRAME_FIELDS:
            if f.name in R.INDEX_FIELDS:
                continue
            rec.log(schema.rerun_path(f), rr.Scalars(values[f.name][i]))
    rec.flush()
    rec.disconnect()
    return time.perf_counter() - start


def lerobot_viz_entities() -> list[str]:
    """Entity paths ``lerobot-dataset-viz`` (lerobot 0.4.4) logs for our LeRobot features.

    Its ``visualize_dataset`` logs camera keys, ``action/<i>``, ``state/<i>`` (from
    ``observation.state``), ``next.done``, ``next.reward`` and ``next.success`` only
    (lerobot/scripts/lerobot_dataset_viz.py); every other feature is dropped.
    """
    feats = schema.lerobot_features()
    out = []
    for key, spec in feats.items():
        size = int(np.prod(spec["shape"]))
        if key == "action":
            out += [f"action/{i}" for i in range(size)]
        elif key == "observation.state":
            out += [f"state/{i}" for i in range(size)]
        elif key in ("next.done", "next.reward", "next.success"):
            out.append(key)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="bench_replay")
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--baseline-frames", type=int, default=5000)
    args = ap.parse_args(argv or [])
    n = int(args.minutes * 60 * FS_HZ)
    t = time.perf_counter()
    frames = demo_frames(n)
    data = R.ReplayInput.from_frames(frames, demo_events(frames), name="bench")
    gen_s = time.perf_counter() - t
    with tempfile.TemporaryDirectory(prefix="rehab-bench-replay-") as tmp:
        rrd = Path(tmp) / "session.rrd"
        summary = R.replay(data, save=rrd)
        ours_s = summary["seconds"]
        size_mb = rrd.stat().st_size / 1e6
        rrd.unlink()
        nb = min(args.baseline_frames, n)
        base_slice_s = per_frame_baseline(data, Path(tmp) / "baseline.rrd", nb)
    base_s = base_slice_s * n / nb
    ours_entities = len(R.frame_entity_paths())
    viz = lerobot_viz_entities()
    ratio = base_s / ours_s
    print(
        f"session: {args.minutes:g} min at {FS_HZ} Hz = {n} frames (synthesised in {gen_s:.1f} s)"
    )
    print(f"send_columns replay into .rrd: {ours_s:.2f} s  ({size_mb:.0f} MB)  target <= 10 s")
    print(
        f"per-frame rr.log baseline: {base_slice_s:.2f} s for {nb} frames, "
        f"extrapolated to {base_s:.0f} s for {n}"
    )
    print(f"speed-up: {ratio:.0f}x  (target >= 20x)")
    print(
        f"entities per frame: ours {ours_entities}; lerobot-dataset-viz {len(viz)} "
        f"({', '.join(viz) or 'none'}) -- it drops every rehab.* feature"
    )
    return {
        "frames": n,
        "replay_s": ours_s,
        "rrd_mb": size_mb,
        "baseline_frames": nb,
        "baseline_slice_s": base_slice_s,
        "baseline_extrapolated_s": base_s,
        "speedup": ratio,
        "entities_ours": ours_entities,
        "entities_lerobot_viz": len(viz),
        "ok": bool(ours_s <= 10.0 and ratio >= 20.0),
    }


if __name__ == "__main__":
    main()
