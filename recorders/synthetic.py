"""Synthetic frames and events for tests and benchmarks of the writers.

Every field gets a distinct, non-trivial value (random bits for floats, ramps for counters), so
a round trip that drops, reorders or casts anything is caught. Trials are contiguous runs of
``trial_index >= 0`` separated by rest frames with ``trial_index == -1``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rehabdata import schema


def synthetic_frames(
    n_trials: int = 3,
    trial_s: float = 2.0,
    rest_s: float = 0.5,
    rate_hz: float = 250.0,
    seed: int = 0,
    exercise_id: int = 1,
    t0_ns: int = 1_000_000_000,
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Frames of ``n_trials`` trials with rests between, and the matching events."""
    rng = np.random.default_rng(seed)
    per_trial = int(round(trial_s * rate_hz))
    per_rest = int(round(rest_s * rate_hz))
    n = n_trials * (per_trial + per_rest) + per_rest
    fr = schema.empty_frames(n)
    period_ns = int(round(1e9 / rate_hz))
    fr["tick"] = np.arange(n)
    jitter = rng.integers(-20_000, 20_000, n)
    fr["t_ns"] = t0_ns + fr["tick"] * period_ns + jitter
    fr["board_time_us"] = fr["t_ns"] // 1000 - 17
    for f in schema.FRAME_FIELDS:
        if f.name in ("t_ns", "tick", "board_time_us", "trial_index", "phase", "exercise_id"):
            continue
        shape = (n, *f.shape) if f.shape != (1,) else (n,)
        if f.dtype.startswith("float"):
            fr[f.name] = rng.standard_normal(shape).astype(f.dtype) * 3.0
        elif f.dtype.startswith("uint"):
            fr[f.name] = rng.integers(0, 1 << 12, shape).astype(f.dtype)
        else:
            info = np.iinfo(f.dtype)
            fr[f.name] = rng.integers(max(info.min, -(1 << 20)), min(info.max, 1 << 20), shape)
    fr["exercise_id"] = exercise_id
    fr["trial_index"] = -1
    fr["phase"] = int(schema.Phase.REST)
    fr["assist_level"] = rng.integers(0, 5, n)
    fr["overrun"] = rng.integers(0, 2, n)
    events: list[dict[str, Any]] = [
        _event(fr, 0, schema.EventKind.SESSION_START, -1, "session start")
    ]
    pos = per_rest
    for k in range(n_trials):
        a, b = pos, pos + per_trial
        fr["trial_index"][a:b] = k
        fr["phase"][a:b] = np.linspace(1, 5, b - a).astype(np.int8)
        events.append(_event(fr, a, schema.EventKind.TRIAL_START, k, f"trial {k} start"))
        events.append(_event(fr, b - 1, schema.EventKind.TRIAL_END, k, f"trial {k} end"))
        pos = b + per_rest
    events.append(_event(fr, n - 1, schema.EventKind.SESSION_END, -1, "session end"))
    return fr, events


def _event(fr: np.ndarray, i: int, kind: schema.EventKind, trial: int, msg: str) -> dict:
    return {
        "t_ns": int(fr["t_ns"][i]),
        "tick": int(fr["tick"][i]),
        "kind": kind.name,
        "trial_index": trial,
        "message": msg,
        "data": {},
    }
