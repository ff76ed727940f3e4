"""``rehab info SESSION``: frames, trials, duration, status and file sizes of a session."""

from __future__ import annotations

import argparse
from pathlib import Path

from rehabdata.cli import add_json


def session_info(folder: Path) -> dict:
    from rehabdata.recorders.manifest import read_manifest
    from rehabdata.recorders.mcap_reader import read_mcap
    from rehabdata.recorders.mcap_writer import being_recorded

    m = read_manifest(folder)
    s = read_mcap(folder / "session.mcap")
    fr = s.frames
    trials = sorted({int(t) for t in fr["trial_index"] if t >= 0}) if len(fr) else []
    status = m["status"]
    live = status == "recording" and being_recorded(folder / "session.mcap")
    if status == "recording" and not live:
        status = "interrupted"  # nobody closed it, and no recorder holds it
    sizes = {}
    for p in sorted(folder.rglob("*")):
        if p.name.endswith(".tmp"):  # (a writer's file about to be renamed: not the session's)
            continue
        try:
            if p.is_file():
                sizes[p.relative_to(folder).as_posix()] = p.stat().st_size
        except FileNotFoundError:  # (renamed or removed since it was listed: a live writer)
            pass
    lr = folder / "lerobot" / "meta" / "info.json"
    episodes = None
    if lr.exists() or lr.is_symlink():
        from rehabdata.recorders.lerobot_writer import read_info

        episodes = read_info(lr)["total_episodes"]
    return {
        "session": str(folder),
        "session_id": m["session_id"],
        "patient_id": m["patient_id"],
        "robot": m["robot"]["model"],
        "status": status,
        "manifest_status": m["status"],
        "mcap_complete": s.complete,
        "being_recorded": live,
        "frames": len(fr),
        "expected_frames": _expected_frames(m),
        "trials": len(trials),
        "episodes": episodes,
        "events": len(s.events),
        "duration_s": s.duration_s,
        "plan": m.get("plan", {}),
        "bytes": {
            "mcap": sizes.get("session.mcap", 0),
            "lerobot": sum(v for k, v in sizes.items() if k.startswith("lerobot/")),
            "total": sum(sizes.values()),
        },
        "files": sizes,
    }


def _expected_frames(manifest: dict) -> int | None:
    """The frame count the manifest recorded at the end (None while none was recorded)."""
    counts = manifest.get("counts")
    n = counts.get("frames") if isinstance(counts, dict) else None
    return n if isinstance(n, int) and not isinstance(n, bool) else None


def _info(args: argparse.Namespace) -> dict:
    return session_info(Path(args.session))


def _render(r: dict, args: argparse.Namespace) -> None:
    frames = f"{r['frames']} frames"
    if r.get("being_recorded"):  # (its file ends where the recorder has got to: no damage)
        print(
            f"{r['session']}: being recorded now, {r['frames']} frames so far, {r['trials']} "
            f"trials, {r['duration_s']:.1f} s, {r['bytes']['total'] / 1e6:.2f} MB"
        )
        return
    if not r["mcap_complete"]:
        expected = r.get("expected_frames")
        of = f" of the {expected} the manifest recorded" if expected is not None else ""
        frames = f"session.mcap TRUNCATED or damaged, only {r['frames']} frames readable{of}"
    print(
        f"{r['session']}: {r['status']}, {frames}, {r['trials']} trials, "
        f"{r['duration_s']:.1f} s, {r['bytes']['total'] / 1e6:.2f} MB"
        + ("" if r["mcap_complete"] else f"; run `rehab recover {r['session']}`")
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="describe a recorded session folder")
    p.add_argument("session", metavar="SESSION", help="session folder DATA/<patient>/<id>")
    add_json(p)
    p.set_defaults(func=_info, render=_render)
