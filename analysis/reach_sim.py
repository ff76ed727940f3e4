"""Synthetic reaching sessions for the reference cohort, validity tests and benchmarks.

A reach is a sum of minimum-jerk submovements (Flash & Hogan, J Neurosci 5(7) 1985; the
submovement model of stroke recovery: Rohrer et al., J Neurosci 22(18) 2002): a primary
submovement aimed with a direction error and an amplitude error, then corrective
submovements towards the remaining error, a curved path (a lateral via-point bump) and a tremor.
One ``impairment`` number in [0, 1] scales all of them (0: healthy variability only).

This is the stand-in until the simulator's virtual patient (``rehabdata.drivers.patient``)
offers a standalone reach simulation; :func:`reach` has the same role and units (SI).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rehabdata import schema

CENTER = np.array([0.0, 0.35])
RADIUS = 0.14  # InMotion centre-out radius


def _mj(t: np.ndarray, t0: float, d: float) -> np.ndarray:
    """Minimum-jerk position profile 0..1 starting at t0 with duration d."""
    tau = np.clip((t - t0) / d, 0.0, 1.0)
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5


def reach(
    rng: np.random.Generator,
    start: np.ndarray,
    target: np.ndarray,
    *,
    impairment: float = 0.0,
    fs: float = 250.0,
    trial_s: float = 3.0,
    noise_m: float = 2e-5,
) -> dict[str, np.ndarray]:
    """One simulated point-to-point reach: ``t`` [s], ``pos`` (N, 2) [m], ``target_on`` = 0.

    Parameters grow with ``impairment`` (0 healthy .. 1 severe): reaction time, slowness,
    direction and amplitude errors, curvature, corrective submovements and tremor.
    """
    imp = float(np.clip(impairment, 0.0, 1.0))
    n = int(round(trial_s * fs))
    t = np.arange(n) / fs
    d_vec = target - start
    dist = float(np.linalg.norm(d_vec))
    u = d_vec / dist
    perp = np.array([-u[1], u[0]])
    rt = rng.normal(0.30 + 0.25 * imp, 0.04 + 0.04 * imp)
    dur = rng.normal(0.85 + 0.9 * imp, 0.08 + 0.1 * imp)
    dur = max(dur, 0.4)
    rt = max(rt, 0.12)
    ang = rng.normal(0.0, math.radians(2.0 + 15.0 * imp))
    amp = rng.normal(1.0 - 0.15 * imp, 0.03 + 0.1 * imp)
    c, s = math.cos(ang), math.sin(ang)
    aim = np.array([c * d_vec[0] - s * d_vec[1], s * d_vec[0] + c * d_vec[1]]) * amp
    pos = start + _mj(t, rt, dur)[:, None] * aim
    # curvature: a lateral bump of the primary movement
    bump = rng.normal(0.0, 0.004 + 0.03 * imp) * np.sin(np.pi * _mj(t, rt, dur))
    pos = pos + bump[:, None] * perp
    # corrective submovements towards the remaining error
    t_next = rt + dur * rng.uniform(0.7, 0.9)
    n_corr = rng.poisson(0.1 + 2.5 * imp)
    end = start + aim
    for _ in range(int(n_corr)):
        if t_next > trial_s - 0.5:
            break
        err = target - end
        gain = rng.uniform(0.6, 1.0) * (1.0 - 0.3 * imp)
        dc = rng.uniform(0.25, 0.45) * (1 + imp)
        step = err * gain + rng.normal(0, 0.002 + 0.004 * imp, 2)
        pos = pos + _mj(t, t_next, dc)[:, None] * step
        end = end + step
        t_next += dc * rng.uniform(0.8, 1.3)
    # physiological / pathological tremor
    f_tr = rng.uniform(4.0, 8.0)
    a_tr = 0.00005 + 0.0002 * imp
    phase = rng.uniform(0, 2 * np.pi, 2)
    wt = 2 * np.pi * f_tr * t
    pos = pos + a_tr * np.c_[np.sin(wt + phase[0]), np.sin(wt + phase[1])]
    pos = pos + rng.normal(0, noise_m, pos.shape)
    return {"t": t, "pos": pos, "target_on": 0}


def centre_out_targets(n: int = 8) -> np.ndarray:
    ang = np.arange(n) * 2 * np.pi / n
    return CENTER + RADIUS * np.c_[np.cos(ang), np.sin(ang)]


def session_frames(
    n_trials: int = 16,
    *,
    impairment: float = 0.0,
    assist_level: int = 0,
    seed: int = 0,
    fs: float = 250.0,
    trial_s: float = 3.0,
    rest_s: float = 0.4,
    t0_ns: int = 1_000_000_000,
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """A centre-out session as :data:`schema.FRAME_DTYPE` frames plus its events.

    Trials alternate out (centre -> target k) and back; hand position, velocity, target, trial
    index, assist level and forces are filled (a weak assisting force when ``assist_level`` > 0).
    """
    rng = np.random.default_rng(seed)
    targets = centre_out_targets()
    per = int(round(trial_s * fs))
    rest = int(round(rest_s * fs))
    n = rest + n_trials * (per + rest)
    fr = schema.empty_frames(n)
    period = 1e9 / fs
    fr["tick"] = np.arange(n)
    fr["t_ns"] = t0_ns + np.round(np.arange(n) * period).astype(np.int64)
    fr["trial_index"] = -1
    fr["phase"] = int(schema.Phase.REST)
    fr["exercise_id"] = 1
    fr["period_us"] = period / 1000
    hand = np.tile(CENTER, (n, 1))
    events = [_ev(fr, 0, schema.EventKind.SESSION_START, -1, "session start", {})]
    cur = CENTER.copy()
    pos_i = rest
    for k in range(n_trials):
        tgt = targets[(k // 2) % len(targets)] if k % 2 == 0 else CENTER
        r = reach(rng, cur, tgt, impairment=impairment, fs=fs, trial_s=trial_s)
        a, b = pos_i, pos_i + per
        hand[a:b] = r["pos"]
        hand[b : b + rest] = r["pos"][-1]
        fr["trial_index"][a:b] = k
        fr["phase"][a:b] = int(schema.Phase.MOVEMENT)
        fr["target_pos"][a:b] = tgt
        fr["assist_level"][a:b] = assist_level
        data = {"target": [float(tgt[0]), float(tgt[1])], "start": [float(cur[0]), float(cur[1])]}
        events.append(_ev(fr, a, schema.EventKind.TRIAL_START, k, f"trial {k} start", data))
        ok = bool(np.linalg.norm(r["pos"][-1] - tgt) < 0.01)
        events.append(_ev(fr, b - 1, schema.EventKind.TRIAL_END, k, f"trial {k} end", {}))
        if ok:
            events.append(_ev(fr, b - 1, schema.EventKind.SUCCESS, k, "target reached", {}))
        cur = r["pos"][-1].copy()
        pos_i = b + rest
    fr["hand_pos"] = hand
    vel = np.gradient(hand, 1 / fs, axis=0)
    fr["hand_vel"] = vel
    fr["hand_acc"] = np.gradient(vel, 1 / fs, axis=0)
    if assist_level > 0:
        fr["handle_force_cmd"] = (2.0 * assist_level * vel / 0.3).astype(np.float32)
    fr["interaction_force"] = (8.0 * vel + rng.normal(0, 0.1, (n, 2))).astype(np.float32)
    events.append(_ev(fr, n - 1, schema.EventKind.SESSION_END, -1, "session end", {}))
    return fr, events


def _ev(fr, i, kind, trial, msg, data) -> dict[str, Any]:
    return {
        "t_ns": int(fr["t_ns"][i]),
        "tick": int(fr["tick"][i]),
        "kind": kind.name,
        "trial_index": int(trial),
        "message": msg,
        "data": data,
    }


def write_session(
    data_dir,
    patient_id: str,
    frames: np.ndarray,
    events: list[dict[str, Any]],
    *,
    session_id: str,
    started_utc: str,
    lerobot: bool = True,
    fs: float = 250.0,
    fsync: bool = False,
):
    """Write a complete session folder DATA/<patient>/<session-id>/ (manifest, session.mcap,
    optionally lerobot/) from frames and events, with the recorders' own writers."""
    from pathlib import Path

    from rehabdata.config import Config
    from rehabdata.recorders import manifest as mf
    from rehabdata.recorders.mcap_writer import McapSessionWriter

    folder = Path(data_dir) / patient_id / session_id
    folder.mkdir(parents=True)
    cfg = Config()
    man = mf.new_manifest(session_id, patient_id, cfg)
    man["started_utc"] = started_utc
    mf.write_manifest(folder, man)
    info = {
        "session_id": session_id,
        "patient_id": patient_id,
        "rate_hz": fs,
        "t0_ns": int(frames["t_ns"][0]),
    }
    w = McapSessionWriter(folder / "session.mcap", info, json_frames=False, fsync=fsync)
    w.write_frames(frames)
    for e in events:
        w.write_event(e)
    w.close({"status": "complete"})
    n_ep = 0
    if lerobot:
        from rehabdata.recorders.lerobot_writer import LeRobotFastWriter

        lw = LeRobotFastWriter(folder / "lerobot", fps=int(fs), robot_type="fivebar", fsync=fsync)
        ti = frames["trial_index"]
        for k in np.unique(ti[ti >= 0]):
            lw.add_episode(frames[ti == k], "exercise 1")
            n_ep += 1
    counts = {
        "frames": len(frames),
        "events": len(events),
        "trials": int(len(np.unique(frames["trial_index"][frames["trial_index"] >= 0]))),
        "episodes": n_ep,
        "duration_s": float((frames["t_ns"][-1] - frames["t_ns"][0]) / 1e9),
    }
    man = mf.finish_manifest(folder, man, "complete", counts)
    return folder
