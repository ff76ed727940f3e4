"""Assist-as-needed: adapt the level 1/2 stiffness per block of trials (shared/METRICS.md).

Two rules, chosen by ``aan.mode``:

- ``error`` (Emken & Reinkensmeyer, IEEE TNSRE 2005/2007, error-based learning with a forgetting
  factor): ``K <- clamp(f K + g max(0, e_mean - e_dead), K_min, K_max)``. At steady state
  ``K* = g (e - e_dead) / (1 - f)``: the robot keeps only the assistance the errors ask for.
- ``success`` (success-rate targeting, Metzger et al. 2014, around 70 %):
  ``K <- clamp(K (1 + step (target - rate)), K_min, K_max)``: more successes than the target
  lower the stiffness, fewer raise it.
"""

from __future__ import annotations

from dataclasses import dataclass, field


def aan_error(trial: dict, level: int) -> float:
    """The error a trial's result (:meth:`rehabdata.exercises.TrialScore.result`) gives the
    ``error`` rule: the RMS distance to the reference at level 1 (the attractor imposes the
    motion), the mean deviation from the path at level 2 (the patient makes it), unless the
    trial failed: then the RMS distance to the reference if larger. A hand that stayed where
    it was deviates from no path, and must not read as the most accurate of patients."""
    rms = float(trial["rms_error_m"])
    if level == 1:
        return rms
    dev = float(trial["mean_deviation_m"])
    return dev if trial.get("success") else max(dev, rms)


def error_based_update(
    k: float,
    mean_error: float,
    *,
    forgetting: float,
    gain: float,
    deadband: float,
    k_min: float,
    k_max: float,
) -> float:
    """One Emken-Reinkensmeyer step: clamp(f k + g max(0, e - e_dead), k_min, k_max)."""
    return min(max(forgetting * k + gain * max(0.0, mean_error - deadband), k_min), k_max)


def success_rate_update(
    k: float, success_rate: float, *, target: float, step: float, k_min: float, k_max: float
) -> float:
    """One success-rate targeting step: clamp(k (1 + step (target - rate)), k_min, k_max)."""
    return min(max(k * (1.0 + step * (target - success_rate)), k_min), k_max)


@dataclass
class AssistAsNeeded:
    """Adapted stiffness per (exercise, level), updated at the end of each block."""

    mode: str = "off"
    forgetting: float = 0.9
    gain: float = 20000.0
    deadband: float = 0.003
    k_min: float = 50.0
    k_max: float = 1500.0
    success_target: float = 0.7
    success_step: float = 0.5
    stiffness: dict[tuple[str, int], float] = field(default_factory=dict)
    history: list[dict] = field(default_factory=list)

    @classmethod
    def from_config(cls, aan) -> AssistAsNeeded:
        return cls(
            aan.mode, aan.forgetting, aan.gain, aan.deadband, aan.k_min, aan.k_max,
            aan.success_target, aan.success_step,
        )  # fmt: skip

    def current(self, key: tuple[str, int], default: float) -> float:
        """The stiffness to use for the next block of ``key`` (the preset until adapted)."""
        if self.mode == "off":
            return default
        return self.stiffness.get(key, min(max(default, self.k_min), self.k_max))

    def end_block(
        self, key: tuple[str, int], k_used: float, mean_error: float, success_rate: float
    ) -> float:
        """Update after a block that ran at ``k_used``; returns the next block's stiffness."""
        if self.mode == "off":
            return k_used
        if self.mode == "error":
            new = error_based_update(
                k_used, mean_error, forgetting=self.forgetting, gain=self.gain,
                deadband=self.deadband, k_min=self.k_min, k_max=self.k_max,
            )  # fmt: skip
        else:
            new = success_rate_update(
                k_used, success_rate, target=self.success_target, step=self.success_step,
                k_min=self.k_min, k_max=self.k_max,
            )  # fmt: skip
        self.stiffness[key] = new
        self.history.append(
            {"key": list(key), "k_used": k_used, "mean_error_m": mean_error,
             "success_rate": success_rate, "k_next": new}
        )  # fmt: skip
        return new
