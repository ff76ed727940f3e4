"""Centre-out sessions of the simulator's virtual patient, for the reference cohort and validity.

Each reach is :meth:`rehabdata.drivers.patient.VirtualPatient.simulate_reach` (a free hand
driven by minimum-jerk intentions through a spring-damper, with the patient's impairments), so
the analysis is validated on the same patient model the robot simulator uses. Sessions across
days come from :class:`rehabdata.drivers.recovery.RecoveryModel` (improving, stable, worsening,
with day-to-day variability). A session is laid out like a recording: 8 targets on a 0.14 m
radius (InMotion), out and back, sampled at 250 Hz with encoder-like position noise, as
:data:`rehabdata.schema.FRAME_DTYPE` frames plus TRIAL_START / TRIAL_END / SUCCESS events.

The healthy preset is noise-free (every reach is the same straight minimum-jerk path), so a
healthy *subject* here adds the variability healthy adults show between and within subjects:
movement time (about 0.9 +- 0.08 s for 0.14 m), reaction time (0.25 +- 0.03 s, jitter 0.03 s),
endpoint scatter (2-4 mm SD per axis), a small physiological tremor (0.05-0.15 N at
8-12 Hz) and an occasional small corrective submovement (the primary one covers 80-90 % of the
distance with a 0.02-0.05 rad aiming error; 1.1-1.3 submovements per reach on average, rounded
per reach). Everything is seeded: the same arguments give the same frames.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np

from rehabdata import schema
from rehabdata.drivers.patient import PatientParams, VirtualPatient, preset
from rehabdata.drivers.recovery import RecoveryModel

CENTER = np.array([0.0, 0.35])
RADIUS = 0.14  # InMotion centre-out radius
FS = 250.0


def centre_out_targets(n: int = 8) -> np.ndarray:
    ang = np.arange(n) * 2 * np.pi / n
    return CENTER + RADIUS * np.c_[np.cos(ang), np.sin(ang)]


def healthy_subject(subject: int) -> PatientParams:
    """Parameters of healthy virtual subject ``subject`` (seeded; see module doc)."""
    r = random.Random(f"healthy-subject:{subject}")
    return preset("healthy").replace(
        movement_time=max(0.6, r.gauss(0.9, 0.08)),
        reaction_time=max(0.15, r.gauss(0.25, 0.03)),
        reaction_jitter=0.03,
        endpoint_noise=r.uniform(0.002, 0.004),
        tremor_amplitude=r.uniform(0.05, 0.15),
        tremor_freq=r.uniform(8.0, 12.0),
        submovements=r.uniform(1.1, 1.3),
        submovement_fraction=r.uniform(0.8, 0.9),
        direction_noise=r.uniform(0.02, 0.05),
    )


def with_healthy_variability(params: PatientParams, subject: int = 0) -> PatientParams:
    """``params`` with at least a healthy subject's endpoint scatter and tremor."""
    h = healthy_subject(subject)
    return params.replace(
        endpoint_noise=max(params.endpoint_noise, h.endpoint_noise),
        tremor_amplitude=max(params.tremor_amplitude, h.tremor_amplitude),
    )


def session_frames(
    params: PatientParams | str,
    n_trials: int = 16,
    *,
    seed: int = 0,
    fs: float = FS,
    rest_s: float = 0.4,
    noise_m: float = 2e-5,
    t0_ns: int = 1_000_000_000,
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """A centre-out session of one virtual patient: frames and events (module doc).

    Trials alternate out (centre -> target k) and back; each lasts until 0.5 s after the
    patient's planned movement ends (:meth:`VirtualPatient.simulate_reach`).
    """
    vp = VirtualPatient(params, seed=seed)
    rng = np.random.default_rng(seed)
    targets = centre_out_targets()
    rest = int(round(rest_s * fs))
    cur = CENTER.copy()
    reaches = []
    for k in range(n_trials):
        tgt = targets[(k // 2) % len(targets)] if k % 2 == 0 else CENTER
        # hide the previous target first: otherwise the new plan starts from the previous
        # intention (its start at t = 0), not from the hand
        vp.show_target(None)
        r = vp.simulate_reach(cur, tgt, fs=fs)
        reaches.append((cur.copy(), tgt, r))
        cur = r["pos"][-1].copy()
    n = rest + sum(len(r["t"]) + rest for *_, r in reaches)
    fr = schema.empty_frames(n)
    period = 1e9 / fs
    fr["tick"] = np.arange(n)
    fr["t_ns"] = t0_ns + np.round(np.arange(n) * period).astype(np.int64)
    fr["trial_index"] = -1
    fr["phase"] = int(schema.Phase.REST)
    fr["exercise_id"] = 1
    fr["period_us"] = period / 1000
    hand = np.tile(CENTER, (n, 1))
    force = np.zeros((n, 2))
    events = [_ev(fr, 0, schema.EventKind.SESSION_START, -1, "session start", {})]
    a = rest
    for k, (start, tgt, r) in enumerate(reaches):
        b = a + len(r["t"])
        hand[a:b] = r["pos"]
        hand[b : b + rest] = r["pos"][-1]
        force[a:b] = r["force"]
        fr["trial_index"][a:b] = k
        fr["phase"][a:b] = int(schema.Phase.MOVEMENT)
        fr["target_pos"][a:b] = tgt
        data = {
            "target": [float(tgt[0]), float(tgt[1])],
            "start": [float(start[0]), float(start[1])],
        }
        events.append(_ev(fr, a, schema.EventKind.TRIAL_START, k, f"trial {k} start", data))
        events.append(_ev(fr, b - 1, schema.EventKind.TRIAL_END, k, f"trial {k} end", {}))
        if float(np.linalg.norm(r["pos"][-1] - tgt)) < 0.01:
            events.append(_ev(fr, b - 1, schema.EventKind.SUCCESS, k, "target reached", {}))
        a = b + rest
    hand = hand + rng.normal(0.0, noise_m, hand.shape)
    fr["hand_pos"] = hand
    vel = np.gradient(hand, 1 / fs, axis=0)
    fr["hand_vel"] = vel
    fr["hand_acc"] = np.gradient(vel, 1 / fs, axis=0)
    fr["interaction_force"] = force.astype(np.float32)
    events.append(_ev(fr, n - 1, schema.EventKind.SESSION_END, -1, "session end", {}))
    return fr, events


def recovery_sessions(
    baseline: PatientParams | str,
    profile: str,
    n_sessions: int = 12,
    *,
    seed: int = 0,
    n_trials: int = 16,
    **model,
) -> list[tuple[np.ndarray, list[dict[str, Any]]]]:
    """Sessions 0 .. n-1 of a patient following ``RecoveryModel(baseline, profile, seed)``."""
    if isinstance(baseline, str):
        baseline = preset(baseline)
    rm = RecoveryModel(with_healthy_variability(baseline, seed), profile, seed=seed, **model)
    return [
        session_frames(rm.params(s), n_trials, seed=_session_seed(seed, s))
        for s in range(n_sessions)
    ]


def _session_seed(seed: int, session: int) -> int:
    return (seed * 1_000_003 + session * 7919 + 1) % (2**31)


def _ev(fr, i, kind, trial, msg, data) -> dict[str, Any]:
    return {
        "t_ns": int(fr["t_ns"][i]),
        "tick": int(fr["tick"][i]),
        "kind": kind.name,
        "trial_index": int(trial),
        "message": msg,
        "data": data,
    }
