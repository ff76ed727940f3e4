"""Recovery of a virtual patient across sessions (docs/simulation.md).

The impairment of a baseline :class:`~rehabdata.drivers.patient.PatientParams` is summarised by
a severity factor ``I`` (1 at baseline, 0 healthy). Each impairment parameter moves on the line
between the healthy preset and the baseline::

    p(session) = p_healthy + I(session) * (p_baseline - p_healthy)     (1/rom_radius for ROM)

with, for session s = 0, 1, 2, ... (session 0 is the baseline):

- ``improving``: I(s) = I_inf + (1 - I_inf) exp(-s / tau)   (exponential recovery toward a
  plateau, the usual shape of motor recovery curves after stroke, e.g. Krakauer 2006);
- ``stable``:    I(s) = 1;
- ``worsening``: I(s) = 1 + rate s  (capped at ``max_severity``).

Day-to-day variability multiplies I by a seeded log-normal factor exp(N(0, noise)) drawn from a
generator keyed on (seed, session), so any session's parameters can be asked for in any order.
"""

from __future__ import annotations

import dataclasses
import math
import random
from dataclasses import dataclass

from rehabdata.drivers.patient import PatientParams

PROFILES = ("improving", "stable", "worsening")

# parameters that carry impairment (interpolated); the others are kept from the baseline
IMPAIRMENT_FIELDS = (
    "weakness",
    "spasticity",
    "spasm_rate",
    "spasm_force",
    "tremor_amplitude",
    "submovements",
    "direction_noise",
    "endpoint_noise",
    "movement_time",
    "reaction_time",
    "fatigue",
)


@dataclass(frozen=True)
class RecoveryModel:
    """Impairment over sessions: ``RecoveryModel(baseline, "improving", seed=1).params(5)``."""

    baseline: PatientParams
    profile: str = "improving"
    seed: int = 0
    tau: float = 8.0  # sessions, improving time constant
    plateau: float = 0.3  # I_inf: residual share of the baseline impairment
    rate: float = 0.03  # per session, worsening slope
    max_severity: float = 1.6
    noise: float = 0.08  # log-normal sd of day-to-day variability

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"unknown recovery profile {self.profile!r}; known: {PROFILES}")

    def trend(self, session: int) -> float:
        """The noise-free severity I(session)."""
        s = max(0, int(session))
        if self.profile == "improving":
            return self.plateau + (1.0 - self.plateau) * math.exp(-s / self.tau)
        if self.profile == "stable":
            return 1.0
        return min(self.max_severity, 1.0 + self.rate * s)

    def severity(self, session: int) -> float:
        """I(session) with day-to-day noise (session 0 is exactly the baseline)."""
        if session <= 0 or self.noise == 0.0:
            return self.trend(session)
        rng = random.Random(f"{self.seed}:{session}")
        return self.trend(session) * math.exp(rng.gauss(0.0, self.noise))

    def params(self, session: int) -> PatientParams:
        """Patient parameters for ``session``, clipped to their valid ranges."""
        sev = self.severity(session)
        h = PatientParams()
        b = self.baseline
        ch: dict[str, float] = {}
        for name in IMPAIRMENT_FIELDS:
            hv, bv = getattr(h, name), getattr(b, name)
            ch[name] = max(0.0, hv + sev * (bv - hv))
        ch["weakness"] = min(ch["weakness"], 0.95)
        ch["fatigue"] = min(ch["fatigue"], 0.95)
        ch["submovements"] = max(1.0, ch["submovements"])
        ch["movement_time"] = max(h.min_movement_time, ch["movement_time"])
        ch["reaction_time"] = max(0.1, ch["reaction_time"])
        if math.isfinite(b.rom_radius):
            inv = sev / b.rom_radius  # healthy: 1/inf = 0
            ch["rom_radius"] = 1.0 / inv if inv > 0 else math.inf
        return dataclasses.replace(b, **ch)

    def sessions(self, n: int) -> list[PatientParams]:
        """Parameters of sessions 0 .. n-1."""
        return [self.params(i) for i in range(n)]
