"""Demo frames for the replay and the dashboard: any length, every field the viewers draw.

Centre-out reaching to 8 targets with minimum-jerk paths (Flash & Hogan 1985) and a lagging,
trembling hand; joint angles come from the robot's inverse kinematics so the drawn linkage is
consistent with the hand. Plausible, not physical: the simulator (``rehabdata.drivers``) is the
physical one, and ``rehabdata.analysis.synthetic`` the one for metric validity.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata import schema
from rehabdata.analysis.scores import ASSISTANCE_GRADE, assistance_grade
from rehabdata.config import Config
from rehabdata.kinematics import robot_from_config

FS_HZ = 250


def workspace_centre(cfg: Config) -> np.ndarray:
    """A comfortable centre for reaching [m]: in front of the base, mid-reach."""
    reach = cfg.robot.l1 + cfg.robot.l2
    return np.array([0.0, 0.55 * reach if cfg.robot.model == "fivebar" else 0.5 * reach])


def minimum_jerk(tau: np.ndarray) -> np.ndarray:
    """Normalised minimum-jerk position s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, tau in [0, 1]."""
    t = np.clip(tau, 0.0, 1.0)
    return 10 * t**3 - 15 * t**4 + 6 * t**5


def demo_frames(
    n: int,
    cfg: Config | None = None,
    *,
    seed: int = 0,
    trial_s: float = 3.0,
    radius_m: float = 0.08,
    assist_level: int = 2,
    stiffness: float = 150.0,
    slowness: float = 1.0,
    unassisted_trials: int = 0,
    t0_ns: int = 1_000_000_000,
) -> np.ndarray:
    """``n`` frames at 250 Hz of centre-out reaching: even trials out to one of 8 targets, odd
    trials back to the centre; ``slowness`` >= 1 stretches the patient's movement time; the first
    ``unassisted_trials`` trials are an unassisted assessment block (assistance level 0)."""
    cfg = cfg or Config()
    robot = robot_from_config(cfg.robot)
    rng = np.random.default_rng(seed)
    f = schema.empty_frames(n)
    t = np.arange(n) / FS_HZ
    f["t_ns"] = t0_ns + np.round(t * 1e9).astype(np.int64)
    f["tick"] = np.arange(n)
    f["board_time_us"] = np.round(t * 1e6).astype(np.int64)
    per = int(round(trial_s * FS_HZ))
    k = np.arange(n) // per
    local = (np.arange(n) % per) / FS_HZ
    centre = workspace_centre(cfg)
    angle = ((k // 2) % 8) * (math.pi / 4)
    goal = centre + radius_m * np.stack([np.cos(angle), np.sin(angle)], -1)
    out = (k % 2 == 0)[:, None]
    start = np.where(out, centre, goal)
    end = np.where(out, goal, centre)
    mt = 1.1 * slowness
    s_h = minimum_jerk((local - 0.3) / mt) * 1.03 - 0.03 * minimum_jerk((local - 0.3 - mt) / 0.4)
    target = end
    hand = start + (end - start) * s_h[:, None]
    hand += (
        3e-4 * slowness * np.stack([np.sin(2 * math.pi * 5 * t), np.cos(2 * math.pi * 4 * t)], -1)
    )
    hand += rng.normal(0, 2e-5, (n, 2))
    vel = np.gradient(hand, 1 / FS_HZ, axis=0)
    q = np.nan_to_num(robot.inverse_kinematics(hand, check=False))
    qd = np.gradient(q, 1 / FS_HZ, axis=0)
    f["joint_angle"] = q
    f["joint_velocity"] = qd
    f["joint_acceleration"] = np.gradient(qd, 1 / FS_HZ, axis=0)
    cpr = cfg.robot.encoder_cpr * cfg.robot.gear_ratio
    f["encoder_counts"] = np.round(q / (2 * math.pi) * cpr).astype(np.int32)
    f["hand_pos"] = hand
    f["hand_vel"] = vel
    f["hand_acc"] = np.gradient(vel, 1 / FS_HZ, axis=0)
    f["target_pos"] = target
    f["target_vel"] = np.gradient(target, 1 / FS_HZ, axis=0)
    f["exercise_id"] = 1
    f["trial_index"] = np.where(local < trial_s - 0.25, k, -1)
    f["phase"] = np.select(
        [local < 0.3, local < 0.3 + mt, local < trial_s - 0.25],
        [schema.Phase.REACTION, schema.Phase.MOVEMENT, schema.Phase.HOLD],
        schema.Phase.REST,
    )
    level = np.where(k < unassisted_trials, 0, assist_level)
    helped = np.isin(level, tuple(ASSISTANCE_GRADE))  # levels 1 and 2 guide the hand
    force = stiffness * (target - hand) * helped[:, None]
    f["handle_force_cmd"] = force
    f["interaction_force"] = -0.3 * force + rng.normal(0, 0.05, (n, 2))
    with np.errstate(all="ignore"):
        f["joint_torque_cmd"] = np.nan_to_num(robot.joint_torques(q, force))
    f["motor_current"] = f["joint_torque_cmd"] / 0.2
    f["assist_level"] = level
    f["stiffness"] = np.where(helped, stiffness, 0.0)
    f["damping"] = 5.0
    f["imu_accel"] = rng.normal(0, 0.05, (n, 6))
    f["period_us"] = 4000 + rng.normal(0, 5, n)
    f["compute_us"] = 300 + rng.exponential(40, n)
    f["overrun"] = (rng.random(n) < 1e-4).astype(np.uint8)
    return f


def demo_events(frames: np.ndarray) -> list[dict[str, Any]]:
    """SESSION_START/END and TRIAL_START/TRIAL_END events matching ``frames``' trial index."""

    def ev(i: int, kind: str, trial: int, msg: str) -> dict[str, Any]:
        return {
            "t_ns": int(frames["t_ns"][i]),
            "tick": int(frames["tick"][i]),
            "kind": kind,
            "trial_index": trial,
            "message": msg,
            "data": {},
        }

    trial = frames["trial_index"]
    out = [ev(0, "SESSION_START", -1, "session started")]
    for i in np.flatnonzero(np.diff(trial) != 0) + 1:
        if trial[i] >= 0:
            out.append(ev(int(i), "TRIAL_START", int(trial[i]), f"trial {int(trial[i])} started"))
        else:
            k = int(trial[i - 1])
            out.append(ev(int(i), "TRIAL_END", k, f"trial {k} ended"))
    out.append(ev(len(frames) - 1, "SESSION_END", -1, "session ended"))
    return out


def _trial_events(frames: np.ndarray, cfg: Config, radius_m: float, seed: int) -> list[dict]:
    """Events with the targets (TRIAL_START data), successes and a few safety interventions."""
    rng = np.random.default_rng(seed)
    centre = workspace_centre(cfg)
    out = []
    for e in demo_events(frames):
        k = e["trial_index"]
        if e["kind"] == "TRIAL_START":
            ang = ((k // 2) % 8) * (math.pi / 4)
            goal = centre + radius_m * np.array([math.cos(ang), math.sin(ang)])
            a, b = (centre, goal) if k % 2 == 0 else (goal, centre)
            e["data"] = {"target": [float(b[0]), float(b[1])], "start": [float(a[0]), float(a[1])]}
        reached = e["kind"] == "TRIAL_END" and rng.random() < 0.8
        if e["kind"] == "TRIAL_END":  # (the result, as the plan runner's TRIAL_END gives it)
            e["data"] = {"success": reached}
        out.append(e)
        if reached:
            out.append({**e, "kind": "SUCCESS", "message": "target reached", "data": {}})
    return out


def write_demo_dataset(
    root: str | Path,
    *,
    patients: tuple[str, ...] = ("P001", "P002"),
    sessions: int = 3,
    seconds: float = 40.0,
    start_utc: str = "2026-03-02T09:00:00+00:00",
    seed: int = 0,
    lerobot: bool = True,
) -> list[Path]:
    """Write a small data set of session folders ``root/<patient>/<session>/`` for tests, docs and
    the demo: each patient improves across sessions while assistance goes down (P001) or up
    (P002, with safety interventions and a missed week, so the dashboard has alerts to show)."""
    import dataclasses
    import datetime as dt

    from rehabdata.recorders.manifest import read_manifest, write_manifest
    from rehabdata.recorders.session_writer import SessionWriter

    root = Path(root)
    base = Config()  # (with a force sensor: the frames give the patient's force, made up here)
    cfg = dataclasses.replace(base, robot=dataclasses.replace(base.robot, has_force_sensor=True))
    t_start = dt.datetime.fromisoformat(start_utc)
    n = int(seconds * FS_HZ)
    folders = []
    for pi, pid in enumerate(patients):
        for si in range(sessions):
            improving = pi == 0
            # the improving patient moves on from the robot moving the hand (level 1) to free
            # movement (3); the other needs more help session by session
            level = min(3, 1 + si) if improving else max(1, 3 - si)
            slowness = 1.6 - 0.25 * si if improving else 1.2 + 0.1 * si
            day = si * 2 if improving else si * 2 + (7 if si == sessions - 1 else 0)
            started = t_start + dt.timedelta(days=day, hours=pi)
            sid = f"{started.strftime('%Y%m%dT%H%M%S')}-{pi:02d}{si:04d}"
            fr = demo_frames(
                n, cfg, seed=seed + 10 * pi + si, assist_level=level,
                stiffness=60.0 + 70.0 * assistance_grade(level), slowness=slowness,
                unassisted_trials=4,
            )  # fmt: skip
            events = _trial_events(fr, cfg, 0.08, seed + si)
            if not improving and si > 0:
                i = n // 2
                fr["safety_flags"][i : i + 50] = int(schema.Safety.SPEED_LIMIT)
                events.append(
                    {
                        "t_ns": int(fr["t_ns"][i]),
                        "tick": int(fr["tick"][i]),
                        "kind": "SAFETY",
                        "trial_index": int(fr["trial_index"][i]),
                        "message": "speed limit: the handle moved too fast",
                        "data": {},
                    }
                )
            events.sort(key=lambda e: e["t_ns"])
            folder = root / pid / sid
            w = SessionWriter(
                folder, session_id=sid, patient_id=pid, cfg=cfg, lerobot=lerobot,
                json_frames=False, fsync=False,
                plan={"exercise": "centre_out", "assist_level": level,
                      "prescription": {"sessions_per_week": cfg.patient.sessions_per_week,
                                       "minutes_per_session": cfg.patient.minutes_per_session}},
            )  # fmt: skip
            for a in range(0, n, FS_HZ):
                w.write_frames(fr[a : a + FS_HZ])
                for e in events:
                    if fr["t_ns"][a] <= e["t_ns"] <= fr["t_ns"][min(a + FS_HZ, n) - 1]:
                        w.write_event(e)
            w.close()
            m = read_manifest(folder)
            m["started_utc"] = started.isoformat()
            m["ended_utc"] = (started + dt.timedelta(seconds=seconds)).isoformat()
            write_manifest(folder, m)
            folders.append(folder)
    return folders
