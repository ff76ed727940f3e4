"""Generate the shipped healthy reference cohort: ``python -m rehabdata.analysis.make_reference``.

Healthy virtual subjects (the simulator's :class:`rehabdata.drivers.patient.VirtualPatient`,
healthy preset plus per-subject healthy variability of movement time, reaction time, endpoint
scatter and physiological tremor: :func:`rehabdata.analysis.patient_sim.healthy_subject`) reach
centre-out to 8 targets on a 0.14 m radius, out and back (:func:`patient_sim.session_frames`,
250 Hz). Every trial goes through the same pipeline as a patient's (:func:`scores.analyze_trials`);
the mean and SD of each scored metric are written to ``analysis/reference_cohort.json``.
Deterministic: every draw is seeded from the subject number, so reruns give the same file.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rehabdata.analysis import patient_sim
from rehabdata.analysis.metrics import FILTER_DESCRIPTION
from rehabdata.analysis.scores import ReferenceCohort, analyze_trials

OUT = Path(__file__).with_name("reference_cohort.json")


def make_cohort(n_subjects: int = 20, trials_per_subject: int = 32, seed: int = 2026) -> dict:
    rows = []
    flat = ReferenceCohort({k: {"mean": 0.0, "sd": 1.0, "n": 1} for k in ()})
    for s in range(n_subjects):
        params = patient_sim.healthy_subject(seed + s)
        fr, _ = patient_sim.session_frames(params, trials_per_subject, seed=seed + s)
        rows += [t["metrics"] for t in analyze_trials(fr, 250.0, cohort=flat)]
    coh = ReferenceCohort.from_trials(rows)
    return {
        "source": (
            f"healthy virtual cohort: {n_subjects} subjects x {trials_per_subject} centre-out "
            f"trials (rehabdata.drivers.patient.VirtualPatient healthy preset with per-subject "
            f"variability, rehabdata.analysis.patient_sim.healthy_subject, seeds {seed}.."
            f"{seed + n_subjects - 1})"
        ),
        "generator": "python -m rehabdata.analysis.make_reference",
        "filter": FILTER_DESCRIPTION,
        "n_trials": len(rows),
        "metrics": coh.stats,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--subjects", type=int, default=20)
    ap.add_argument("--trials", type=int, default=32)
    a = ap.parse_args(argv)
    data = make_cohort(a.subjects, a.trials)
    a.out.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    print(f"wrote {a.out} ({data['n_trials']} trials)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
