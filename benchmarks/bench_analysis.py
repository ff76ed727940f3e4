"""Analysis benchmarks: metrics of a 1-hour session; catalog index + progress over many sessions.

Baseline for the metrics: a naive per-trial loop that selects each trial with a boolean mask
over the whole session and uses monalysa's SPARC/LDLJ. Figures are wall-clock and noisy when
other work shares the machine.
"""

from __future__ import annotations

import shutil
import tempfile
import time

import numpy as np


def _naive(frames, fs):
    from monalysa.quality import smoothness as mq

    from rehabdata.analysis import metrics as m

    out = []
    for k in np.unique(frames["trial_index"][frames["trial_index"] >= 0]):
        sel = frames[frames["trial_index"] == k]
        v = m.speed(m.velocity(sel["hand_pos"], fs))
        out.append((mq.sparc(v, fs)[0], mq.log_dimensionless_jerk(v, fs)))
    return out


def main(argv: list[str]) -> dict:
    from rehabdata.analysis import reach_sim
    from rehabdata.analysis.progress import patient_progress
    from rehabdata.analysis.scores import analyze_trials
    from rehabdata.datasets.catalog import Catalog

    n_sessions = int(argv[0]) if argv else 1000
    fs = 250.0
    n_trials = int(3600 / 3.4)  # 1 hour of 3 s trials with 0.4 s rests
    fr, _ = reach_sim.session_frames(n_trials, impairment=0.4, seed=0)
    t0 = time.perf_counter()
    trials = analyze_trials(fr, fs)
    t_metrics = time.perf_counter() - t0
    t0 = time.perf_counter()
    _naive(fr, fs)
    t_naive = time.perf_counter() - t0
    print(
        f"1-hour session ({len(fr)} frames, {len(trials)} trials): all metrics {t_metrics:.2f} s"
        f" (target <= 2 s); naive per-trial baseline (SPARC+LDLJ only) {t_naive:.2f} s;"
        f" ratio {t_naive / t_metrics:.2f}"
    )
    d = tempfile.mkdtemp(prefix="rehab-bench-")
    try:
        t0 = time.perf_counter()
        for i in range(n_sessions):
            p = f"P{i % 20:03d}"
            f2, ev = reach_sim.session_frames(4, impairment=0.5, seed=i, trial_s=2.0)
            day = i // 20
            reach_sim.write_session(
                d,
                p,
                f2,
                ev,
                session_id=f"S{i:05d}",
                lerobot=False,
                started_utc=f"2026-{1 + day // 28:02d}-{1 + day % 28:02d}T10:00:00Z",
            )
        t_gen = time.perf_counter() - t0
        cat = Catalog(d)
        t0 = time.perf_counter()
        cat.index(d)
        t_index = time.perf_counter() - t0
        t0 = time.perf_counter()
        for p in cat.patients():
            patient_progress(cat, p["patient_id"])
        t_prog = time.perf_counter() - t0
        t0 = time.perf_counter()
        cat.index(d)
        t_re = time.perf_counter() - t0
    finally:
        shutil.rmtree(d, ignore_errors=True)
    total = t_index + t_prog
    print(
        f"{n_sessions} sessions: generate {t_gen:.1f} s; index {t_index:.1f} s + progress "
        f"{t_prog:.1f} s = {total:.1f} s (target <= 60 s); re-index unchanged {t_re:.2f} s "
        f"(ratio first/re-index {t_index / max(t_re, 1e-9):.0f})"
    )
    return {
        "metrics_1h_s": t_metrics,
        "naive_1h_s": t_naive,
        "ratio": t_naive / t_metrics,
        "sessions": n_sessions,
        "index_s": t_index,
        "progress_s": t_prog,
        "index_plus_progress_s": total,
        "reindex_s": t_re,
    }
