"""The controller the session app runs in the control process: the plan runner plus the parameter
mailbox.

:func:`app_controller` is the loop plug-in (``"rehabdata.app.controller:app_controller"``,
built inside the control process). It wraps :class:`rehabdata.plan.PlanRunner` and adds
``set_params``, which the loop calls for each ``{"cmd": "params", ...}`` message of the command
ring (the loop then logs a PARAMETER_CHANGE event with the message, unless it was refused). A
preset change ``{"exercise", "level", "stiffness", "damping"}`` is checked again here against
the passivity and safety bound (:func:`rehabdata.safety.stiffness_limit`): an unsafe one is
refused with a NOTE event and changes nothing. A safe one becomes the specialist override of
that exercise and level, and if the running block is that exercise and level, it takes effect
at once.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from rehabdata.config import Config, override_meta
from rehabdata.control import ControlOutput, LevelParams
from rehabdata.plan import PlanRunner, plan_from_dict
from rehabdata.safety import stiffness_limit
from rehabdata.schema import EventKind


def check_preset(cfg: Config, level: int, stiffness: float, damping: float) -> str | None:
    """None if (stiffness, damping) is allowed at ``level``, else the reason in plain words."""
    if level not in (1, 2, 3, 4):
        return f"level {level} must be 1, 2, 3 or 4"
    if not (math.isfinite(stiffness) and math.isfinite(damping)):
        return "stiffness and damping must be numbers"
    if stiffness < 0 or damping < 0:
        return "stiffness and damping cannot be negative"
    hi = override_meta("damping", level)["hi"]
    if damping > hi:
        return f"damping {damping:g} N s/m is above the allowed {hi:g} N s/m at level {level}"
    if level in (3, 4) and stiffness != 0:
        return f"level {level} is free movement: its stiffness must be 0"
    lim = stiffness_limit(cfg, damping)
    if stiffness > lim + 1e-9:
        return (
            f"stiffness {stiffness:g} N/m is unsafe: with damping {damping:g} N s/m at "
            f"{cfg.control.rate_hz:g} Hz the limit is {lim:.0f} N/m (safety and passivity bound)"
        )
    return None


def with_override(cfg: Config, exercise: str, level: int, stiffness: float, damping: float):
    """``cfg`` with the specialist override of (exercise, level) set."""
    imp = cfg.impedance
    over = {ex: {lv: dict(t) for lv, t in lvls.items()} for ex, lvls in imp.overrides.items()}
    entry = over.setdefault(exercise, {}).setdefault(str(level), {})
    entry["stiffness"], entry["damping"] = float(stiffness), float(damping)
    return dataclasses.replace(cfg, impedance=dataclasses.replace(imp, overrides=over))


class AppController:
    """PlanRunner + ``set_params`` (see the module docstring)."""

    def __init__(self, cfg: Config, runner: PlanRunner) -> None:
        self.cfg, self.runner = cfg, runner
        self.notes: list[dict[str, Any]] = []

    def set_params(self, params: dict[str, Any]) -> bool:
        """Take a preset change; False (and a NOTE event) when it is refused."""
        r = self.runner
        try:
            ex, lvl = str(params["exercise"]), int(params["level"])
            k, b = float(params["stiffness"]) + 0.0, float(params["damping"]) + 0.0
        except (KeyError, TypeError, ValueError) as e:
            self._note(f"parameters refused: {e}")
            return False
        why = check_preset(r.cfg, lvl, k, b)
        if why:
            self._note(f"parameters refused: {why}")
            return False
        r.cfg = with_override(r.cfg, ex, lvl, k, b)
        r.aan.stiffness.pop((ex, lvl), None)
        if r.block_i >= 0 and r.block.exercise == ex and r.block.level == lvl:
            r.lp = LevelParams(**{**r.lp.__dict__, "stiffness": k, "damping": b})
            self._note(f"{ex} level {lvl}: stiffness {k:g} N/m, damping {b:g} N s/m now")
        return True

    def _note(self, message: str) -> None:
        # (no time: the loop stamps it with the tick it goes out with, the first tick of the
        # change; set_params runs between ticks, and the last tick's time was one before it)
        self.notes.append(
            {"kind": EventKind.NOTE.name, "trial_index": -1, "message": message, "data": {}}
        )

    def step(self, state: Any, dt: float) -> ControlOutput:
        """One tick of the plan (while the loop is paused the runner's clock stands still: a
        pause does not eat into the patient's trial)."""
        out = self.runner.step(state, dt)
        if self.notes:
            out.events.extend(self.notes)
            self.notes = []
        return out

    def warm(self, state: Any) -> None:
        """The runner's part of the loop's warming pass (:meth:`PlanRunner.warm`): changes
        nothing."""
        self.runner.warm(state)


def app_controller(cfg: Config, plan: dict[str, Any], seed: int = 0) -> AppController:
    """Loop plug-in factory: the plan (a plan dict, validated again here) and its runner."""
    return AppController(cfg, PlanRunner(cfg, plan_from_dict(plan, "app plan"), seed=seed))
