"""Session plans from TOML and the plan runner: the controller the control loop calls.

A plan is a list of exercise blocks (exercise, level, repetitions or seconds), some of which may
be short unassisted assessment blocks (level 3, no adaptation)::

    name = "Home week 1"
    spasm_damping = true          # plan-wide defaults (else from the config)
    aan = "error"                 # off | error | success
    [[block]]
    exercise = "centre_out"
    level = 3
    repetitions = 8
    assessment = true
    [[block]]
    exercise = "square"
    level = 1
    repetitions = 3
    params = { side = 0.10 }

:class:`PlanRunner` is the controller: ``out = runner.step(state, dt)`` sequences blocks and
trials, picks the target, sets phase and trial index, emits events (dicts of
``schema.EVENT_FIELDS``), tells the screen (``on_screen`` callback, e.g. the virtual patient's
``show_target``) what to show, and returns the joint torques of the impedance law, to be passed
through :class:`rehabdata.safety.SafetyLimiter` last. Everything a plan asks for is checked when
the runner is built (out-of-workspace targets, unsafe gains, unknown keys): a
:class:`PlanError` before any torque is sent.
"""

from __future__ import annotations

import functools
import math
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata.aan import AssistAsNeeded, aan_error
from rehabdata.config import Config
from rehabdata.control import (
    ControlOutput,
    ControlState,
    ImpedanceController,
    LevelParams,
    PerturbationGenerator,
    SpasmDamper,
    clamp_gain,
    level_params,
)
from rehabdata.errors import UserError, read_text_file
from rehabdata.exercises import (
    EXERCISES,
    GAME_AREA,
    LEVELS,
    MINJERK_PEAK,
    TASKS,
    Trial,
    TrialScore,
    check_trial_in_workspace,
    exercise_params,
    generate,
    minimum_jerk,
    user_workspace,
)
from rehabdata.kinematics import robot_from_config
from rehabdata.safety import check_gains, stiffness_limit
from rehabdata.schema import EventKind, Phase, Safety

Array = np.ndarray


class PlanError(UserError):
    """A session plan is invalid (file, key, value)."""


@dataclass(frozen=True)
class Block:
    """One block of a plan."""

    exercise: str
    level: int
    repetitions: int | None = None
    seconds: float | None = None
    assessment: bool = False
    spasm_damping: bool | None = None
    aan: str | None = None
    params: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Plan:
    name: str
    blocks: tuple[Block, ...]
    source: str = ""


#: a block whose attractor or channel would, on its first tick, pull harder than the block before
#: it did on its last by more than this (N) starts its first reference at the hand instead of at
#: the last reference's end: after a free block or a free assessment the hand is anywhere
MAX_FORCE_STEP_N = 2.0

#: the most repetitions a block may ask for (as its seconds, at most 7200: a block is a part of
#: one session, not a programme)
MAX_REPETITIONS = 1000

#: the assistance level of an exercise given without one (``rehab run/record --exercise``, a
#: one-block plan file): free movement, which every exercise allows
DEFAULT_LEVEL = 3

_BLOCK_KEYS = {
    "exercise", "level", "repetitions", "seconds", "assessment", "spasm_damping", "aan", "params"
}  # fmt: skip
_PLAN_KEYS = {"name", "description", "spasm_damping", "aan", "block"}


def _unknown(where: str, key: str, known: set[str]) -> PlanError:
    hint = " (a plan's blocks are [[block]] tables)" if key == "blocks" else ""
    return PlanError(f"{where}{key}: unknown key{hint}; known: {', '.join(sorted(known))}")


def _block(d: dict[str, Any], where: str, defaults: dict[str, Any]) -> Block:
    if not isinstance(d, dict):
        raise PlanError(f"{where} must be a table")
    for k in d:
        if k not in _BLOCK_KEYS:
            raise _unknown(f"{where}.", k, _BLOCK_KEYS)
    ex = d.get("exercise")
    if ex not in TASKS:
        raise PlanError(f"{where}.exercise = {ex!r}: choose one of {', '.join(TASKS)}")
    assessment = d.get("assessment", False)
    if not isinstance(assessment, bool):
        raise PlanError(f"{where}.assessment = {assessment!r} must be true or false")
    level = d.get("level", 3 if assessment else None)
    if isinstance(level, bool) or level not in (1, 2, 3, 4):
        raise PlanError(f"{where}.level = {level!r} must be 1, 2, 3 or 4")
    if level not in LEVELS[ex]:
        raise PlanError(f"{where}: exercise {ex} allows levels {LEVELS[ex]}, not {level}")
    if assessment and level != 3:
        raise PlanError(f"{where}: an assessment block is unassisted (level 3), not level {level}")
    reps, secs = d.get("repetitions"), d.get("seconds")
    if (reps is None) == (secs is None):
        raise PlanError(f"{where}: give exactly one of repetitions or seconds")
    if reps is not None and (
        isinstance(reps, bool) or not isinstance(reps, int) or not 1 <= reps <= MAX_REPETITIONS
    ):
        raise PlanError(
            f"{where}.repetitions = {reps!r} must be a whole number from 1 to {MAX_REPETITIONS}"
        )
    if secs is not None and (
        isinstance(secs, bool) or not isinstance(secs, (int, float)) or not 0 < secs <= 7200
    ):
        raise PlanError(f"{where}.seconds = {secs!r} must be in (0, 7200]")
    sd = d.get("spasm_damping", defaults.get("spasm_damping"))
    if sd is not None and not isinstance(sd, bool):
        raise PlanError(f"{where}.spasm_damping = {sd!r} must be true or false")
    aan = d.get("aan", defaults.get("aan"))
    if aan is not None and aan not in ("off", "error", "success"):
        raise PlanError(f"{where}.aan = {aan!r} must be 'off', 'error' or 'success'")
    # a block's own setting that its level would ignore is refused (a plan-wide default just
    # does not apply there, and is not kept on the block)
    if level == 4:
        if d.get("spasm_damping") is True:
            raise PlanError(
                f"{where}.spasm_damping: spasm damping runs at levels 1-3, not level 4 (whose "
                "pulses are the exercise)"
            )
        sd = None if "spasm_damping" not in d else sd
    if level not in (1, 2) and not assessment:
        if d.get("aan") not in (None, "off"):
            raise PlanError(
                f"{where}.aan = {d['aan']!r}: assist-as-needed adapts levels 1 and 2, not "
                f"level {level}"
            )
        aan = None if "aan" not in d else aan
    params = d.get("params", {})
    if not isinstance(params, dict):
        raise PlanError(f"{where}.params must be a table")
    return Block(
        ex, int(level), reps, None if secs is None else float(secs), assessment, sd,
        "off" if assessment else aan, dict(params),
    )  # fmt: skip


def plan_to_dict(plan: Plan) -> dict[str, Any]:
    """The plan dict that :func:`plan_from_dict` reads back as ``plan`` (how a plan validated
    in one process is handed to another)."""
    blocks = []
    for b in plan.blocks:
        d: dict[str, Any] = {"exercise": b.exercise, "level": b.level}
        if b.seconds is not None:
            d["seconds"] = b.seconds
        else:
            d["repetitions"] = b.repetitions
        if b.assessment:
            d["assessment"] = True
        if b.spasm_damping is not None:
            d["spasm_damping"] = b.spasm_damping
        if b.aan is not None:
            d["aan"] = b.aan
        if b.params:
            d["params"] = dict(b.params)
        blocks.append(d)
    return {"name": plan.name, "block": blocks}


def plan_from_dict(data: dict[str, Any], source: str = "plan") -> Plan:
    for k in data:
        if k not in _PLAN_KEYS:
            raise _unknown(f"{source}: ", k, _PLAN_KEYS)
    blocks = data.get("block")
    if not isinstance(blocks, list) or not blocks:
        raise PlanError(f"{source}: a plan needs at least one [[block]]")
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise PlanError(f"{source}: {key} = {data[key]!r} must be text (in quotes)")
    defaults = {k: data[k] for k in ("spasm_damping", "aan") if k in data}
    # (checked here, where they are written: a bad one was reported at block[0])
    if "spasm_damping" in data and not isinstance(data["spasm_damping"], bool):
        raise PlanError(
            f"{source}: spasm_damping = {data['spasm_damping']!r} must be true or false"
        )
    if "aan" in data and data["aan"] not in ("off", "error", "success"):
        raise PlanError(f"{source}: aan = {data['aan']!r} must be 'off', 'error' or 'success'")
    out = tuple(_block(b, f"{source}: block[{i}]", defaults) for i, b in enumerate(blocks))
    return Plan(str(data.get("name", Path(source).stem)), out, source)


def read_plan_file(path: str | Path) -> str:
    """The text of a plan file; a file that is missing, a folder, a device or pipe, too big,
    unreadable or not UTF-8 text is a PlanError of one line naming the file and what is wrong
    (:func:`rehabdata.errors.read_text_file`)."""
    return read_text_file(path, "plan file", PlanError)


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan TOML file (PlanError names the file and key)."""
    path = Path(path)
    text = read_plan_file(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise PlanError(f"{path}: not valid TOML: {e}") from None
    return plan_from_dict(data, str(path))


# --- the runner --------------------------------------------------------------------------------


@dataclass
class _Segment:
    kind: str  # "transition" or "trial"
    trial: Trial
    score: TrialScore | None = None


def _event(state: ControlState, kind: EventKind, trial: int, message: str, **data) -> dict:
    return {
        "t_ns": state.time_ns,
        "tick": int(state.tick),
        "kind": kind.name,
        "trial_index": int(trial),
        "message": message,
        "data": data,
    }


def _first_pull(lp: LevelParams, d: float) -> float:
    """The force (N) of an attractor (level 1) or a channel's wall (level 2) of ``lp`` on a
    hand ``d`` metres from the reference's start, on the first tick."""
    return lp.stiffness * (d - lp.channel_width / 2 if lp.level == 2 else d)


class PlanRunner:
    """Runs a :class:`Plan`: the controller the loop calls each tick (see module docstring)."""

    def __init__(
        self,
        cfg: Config,
        plan: Plan,
        robot=None,
        seed: int = 0,
        on_screen: Callable[[Array | None], None] | None = None,
    ) -> None:
        self.cfg, self.plan, self.seed = cfg, plan, seed
        self.robot = robot or robot_from_config(cfg.robot)
        self.ws = user_workspace(self.robot, cfg.safety.min_dexterity)
        self.dt_ref = 1.0 / cfg.control.rate_hz
        self.controller = ImpedanceController(cfg, self.robot)
        self.aan = AssistAsNeeded.from_config(cfg.aan)
        self.on_screen = on_screen
        self.screen: Array | None = None
        check_gains(cfg)
        self.params = [self._validate(i, b) for i, b in enumerate(plan.blocks)]
        self.block_i = -1
        self.t = 0.0
        self.block_t = 0.0
        self.seg: _Segment | None = None
        self.seg_t = 0.0
        self.trial_count = 0  # session trial index of the next trial
        self.trial_index = -1
        self.done = False
        self.started = False
        self.pending: list[dict] = []
        self.results: list[dict] = []
        self._screen_xy: tuple[float, float] | None = None  # self.screen as floats
        self._k_lim_cache = [math.nan, math.nan]  # damping, stiffness_limit(damping)
        self._f_last = (0.0, 0.0)  # the handle force of the last step (N)
        self._was_held = False  # the last step was paused or faulted
        #: the reference back to the trial after a pause or a fault: (positions, velocities,
        #: the channel's path, next row), or None
        self._ret: tuple[list, list, Array, int] | None = None
        self._clamped: tuple[Any, float, LevelParams] | None = None  # (lp, bound, clamped lp)

    # --- validation (before any torque) --------------------------------------------------------
    def _validate(self, i: int, b: Block) -> dict[str, float]:
        where = f"{self.plan.source or 'plan'}: block[{i}] ({b.exercise})"
        try:
            p = exercise_params(b.exercise, b.params, self.ws)
            if b.seconds is not None and b.exercise in ("free", "tracking"):
                # long trials, run whole (a 20 s block ran its 30 s trial whole, a 45 s block
                # two): by default the block is split into equal trials of at most the default
                # duration; a duration given that is longer than the block is refused
                if "duration" not in b.params:
                    n = max(math.ceil(b.seconds / p["duration"] - 1e-9), 1)
                    p["duration"] = max(b.seconds / n, 1.0)
                elif p["duration"] > b.seconds + 1e-9:
                    raise UserError(
                        f"params.duration = {p['duration']:g} s is longer than the block "
                        f"(seconds = {b.seconds:g}), and a trial runs whole: give one that fits"
                    )
            gen = generate(b.exercise, p, self.ws, self.dt_ref, self._rng(i))
            n = min(b.repetitions or 16, 16)
            v_max = self.cfg.safety.max_speed
            if b.exercise == "game":  # (random targets: the worst pair, not the first 16)
                d = 2 * GAME_AREA * max(self.ws.semi_axes)
                v = MINJERK_PEAK * d / p["move_time"]
                if v > v_max:
                    raise UserError(
                        f"its targets may lie {d:.2f} m apart, which the reference covers in "
                        f"move_time {p['move_time']:g} s at up to {v:.2f} m/s, faster than the "
                        f"safety limit {v_max:g} m/s (safety.max_speed): give it more time"
                    )
            for _ in range(n):
                trial = next(gen)
                check_trial_in_workspace(trial, self.ws)
                v = float(np.max(np.hypot(trial.vel[:, 0], trial.vel[:, 1]), initial=0.0))
                if v > v_max:
                    raise UserError(
                        f"its reference moves at up to {v:.2f} m/s, faster than the safety "
                        f"limit {v_max:g} m/s (safety.max_speed): give it more time"
                    )
        except UserError as e:
            raise PlanError(f"{where}: {e}") from None
        lp = self._level(b)
        lim = stiffness_limit(self.cfg, lp.damping)
        if lp.stiffness > lim + 1e-9:
            raise PlanError(f"{where}: stiffness {lp.stiffness:g} N/m exceeds the limit {lim:g}")
        mode = self._aan_mode(b)
        if mode != "off":  # (the config's own check covers its aan.mode only)
            a = self.cfg.aan
            for key, k in (("aan.k_min", a.k_min), ("aan.k_max", a.k_max)):
                if k > lim + 1e-9:
                    raise PlanError(
                        f"{where}: assist-as-needed ({mode}) may set the stiffness up to {key} "
                        f"= {k:g} N/m, above the limit {lim:g} N/m for its damping "
                        f"{lp.damping:g} N s/m"
                    )
            if mode == "success" and a.k_min <= 0:
                raise PlanError(
                    f"{where}: assist-as-needed (success) multiplies the stiffness each block, "
                    "so aan.k_min must be above 0 N/m (from 0 it would never rise again)"
                )
        if b.level == 4 and lp.perturbation_rate * lp.perturbation_duration >= 1.0:
            raise PlanError(
                f"{where}: perturbation_rate {lp.perturbation_rate:g}/s x perturbation_duration "
                f"{lp.perturbation_duration:g} s is at least 1: the pulses would follow each "
                "other without a pause (a force that never stops)"
            )
        return p

    def _rng(self, i: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, i])

    def _level(self, b: Block) -> LevelParams:
        return level_params(self.cfg, b.exercise, b.level)

    # --- block and trial sequencing ----------------------------------------------------------
    @property
    def block(self) -> Block:
        return self.plan.blocks[self.block_i]

    def _aan_mode(self, b: Block) -> str:
        if b.assessment or b.level not in (1, 2):
            return "off"
        return b.aan if b.aan is not None else self.cfg.aan.mode

    def _start_block(self, state: ControlState, from_pos: Array, hand: Any = None) -> None:
        prev_level = self.block.level if self.block_i >= 0 else None
        self.block_i += 1
        b = self.block
        lp = self._level(b)
        self.aan.mode = self._aan_mode(b)
        k = self.aan.current((b.exercise, b.level), lp.stiffness) if b.level in (1, 2) else 0.0
        self.aan.mode = self.cfg.aan.mode
        self.lp = LevelParams(**{**lp.__dict__, "stiffness": k})
        self.gen: Iterator[Trial] = generate(
            b.exercise, self.params[self.block_i], self.ws, self.dt_ref, self._rng(self.block_i)
        )
        imp = self.cfg.impedance
        seed = imp.perturbation_seed + 1000 * self.seed + self.block_i
        self.pert = PerturbationGenerator(
            self.lp.perturbation_amplitude, self.lp.perturbation_duration,
            self.lp.perturbation_rate, seed,
        )  # fmt: skip
        sd = b.spasm_damping if b.spasm_damping is not None else imp.spasm_damping
        self.spasm = (
            SpasmDamper(
                imp.spasm_speed,
                imp.spasm_jerk,
                imp.spasm_extra_damping,
                imp.spasm_hold,
                imp.spasm_accel,
            )  # fmt: skip
            if sd and b.level in (1, 2, 3)
            else None
        )
        self.block_t = 0.0
        self.block_trials = 0
        self.block_scores: list[dict] = []
        self.pending.append(
            _event(
                state, EventKind.BLOCK_START, -1,
                f"block {self.block_i + 1}/{len(self.plan.blocks)}: {b.exercise}, level "
                f"{b.level}" + (" (assessment)" if b.assessment else ""),
                block=self.block_i, exercise=b.exercise, level=b.level,
                assessment=b.assessment, stiffness=k, damping=self.lp.damping,
                task=TASKS[b.exercise], params=self.params[self.block_i],
            )
        )  # fmt: skip
        if prev_level != b.level:
            self.pending.append(
                _event(state, EventKind.LEVEL_CHANGE, -1, f"assistance level {b.level}",
                       level=b.level, previous=prev_level)
            )  # fmt: skip
        self.pert_t = 0.0  # the perturbations' clock: trial time of the block
        if self._from_hand(from_pos, hand):
            from_pos = np.array([float(hand[0]), float(hand[1])])
        self._next_trial(state, from_pos)

    def _from_hand(self, ref: Array, hand: Any) -> bool:
        """Whether the new block's first reference must start at the hand rather than at
        ``ref`` (the last block's last reference end): its attractor or channel would pull
        harder at once than the force of the last tick by more than :data:`MAX_FORCE_STEP_N`
        (its stiffness times how far the hand is from ``ref``, beyond the channel's half
        width). Between the trials of a block the force goes on as it was: no step."""
        lp = self.lp
        if hand is None or lp.level not in (1, 2) or lp.stiffness <= 0.0:
            return False
        h0, h1 = float(hand[0]), float(hand[1])
        if not (h0 - h0 == 0.0 and h1 - h1 == 0.0):  # (no finite estimate of the hand)
            return False
        pull = _first_pull(lp, math.hypot(h0 - float(ref[0]), h1 - float(ref[1])))
        return pull > MAX_FORCE_STEP_N + math.hypot(*self._f_last)

    def _lead_back(self, x0: float, x1: float, xd0: float, xd1: float) -> None:
        """After a pause or a fault (the plan stood still, the hand was free), when the
        attractor or channel would pull at once with more than :data:`MAX_FORCE_STEP_N`: a
        minimum-jerk reference from the hand back to where the trial stopped (as a transition,
        at least 1 s), the trial's clock standing still until it is there."""
        lp = self.lp
        if lp.level not in (1, 2) or lp.stiffness <= 0.0 or not (x0 - x0 == 0.0 == x1 - x1):
            return
        d = math.hypot(xd0 - x0, xd1 - x1)
        if _first_pull(lp, d) <= MAX_FORCE_STEP_N:
            return
        a, b = np.array([x0, x1]), np.array([xd0, xd1])
        T = max(1.0, d / 0.1)
        t = (np.arange(max(int(round(T / self.dt_ref)), 1)) + 1) * self.dt_ref
        pos, vel, _ = minimum_jerk(a, b, T, t)
        self._ret = ([tuple(p) for p in pos.tolist()], [tuple(v) for v in vel.tolist()],
                     np.stack([a, b]), 0)  # fmt: skip

    def _next_trial(self, state: ControlState, from_pos: Array) -> None:
        trial = next(self.gen)
        self.next_trial = trial
        dist = float(np.linalg.norm(trial.start - from_pos))
        if dist > 1e-3:
            T = max(1.0, dist / 0.1)
            n = max(int(round(T / self.dt_ref)), 1)
            t = (np.arange(n) + 1) * self.dt_ref
            pos, vel, acc = minimum_jerk(from_pos, trial.start, T, t)
            tr = Trial(
                trial.exercise, -1, "transition", self.dt_ref, pos, vel, acc,
                np.full(n, int(Phase.IDLE), np.int8), np.repeat(trial.start[None], n, 0),
                np.stack([from_pos, trial.start]),
            )  # fmt: skip
            self.seg = _Segment("transition", tr)
            self.trial_index = -1
        else:
            self._begin_trial(state, trial)
        self.seg_t = 0.0

    def _begin_trial(self, state: ControlState, trial: Trial) -> None:
        self.seg = _Segment("trial", trial, TrialScore(trial))
        self.trial_index = self.trial_count
        self.trial_count += 1
        self.seg_t = 0.0
        b = self.block
        self.pending.append(
            _event(
                state, EventKind.TRIAL_START, self.trial_index,
                f"trial {self.trial_index}: {b.exercise}", exercise=b.exercise,
                exercise_id=EXERCISES[b.exercise], level=b.level, block=self.block_i,
                stiffness=self.lp.stiffness, damping=self.lp.damping,
                channel_width=self.lp.channel_width, assessment=b.assessment,
                goal=None if trial.goal is None else trial.goal.tolist(), task=trial.task,
            )
        )  # fmt: skip

    def _end_trial(self, state: ControlState, hand: Any = None) -> None:
        seg = self.seg
        assert seg is not None and seg.score is not None
        res = seg.score.result(self.ws)
        b = self.block
        res.update(
            trial_index=self.trial_index, block=self.block_i, exercise=b.exercise,
            level=b.level, stiffness=self.lp.stiffness, damping=self.lp.damping,
            assessment=b.assessment,
        )  # fmt: skip
        self.results.append(res)
        self.block_scores.append(res)
        self.block_trials += 1
        self.pending.append(
            _event(state, EventKind.TRIAL_END, self.trial_index,
                   f"trial {self.trial_index} ended", **res)
        )  # fmt: skip
        if res["success"]:
            self.pending.append(
                _event(state, EventKind.SUCCESS, self.trial_index, "target reached", **res)
            )
        last = seg.trial.end
        b_done = (b.repetitions is not None and self.block_trials >= b.repetitions) or (
            b.seconds is not None and self.block_t >= b.seconds - 1e-9
        )
        self.trial_index = -1
        if b_done:
            self._end_block(state)
            if self.block_i + 1 < len(self.plan.blocks):
                self._start_block(state, last, hand)
            else:
                self.done = True
                self.pending.append(
                    _event(state, EventKind.SESSION_END, -1, "plan complete",
                           trials=self.trial_count)
                )  # fmt: skip
                self.seg = None
        else:
            self._next_trial(state, last)

    def _end_block(self, state: ControlState) -> None:
        b = self.block
        sc = self.block_scores
        err = float(np.mean([aan_error(s, b.level) for s in sc])) if sc else 0.0
        rate = float(np.mean([s["success"] for s in sc])) if sc else 0.0
        data = {"block": self.block_i, "mean_error_m": err, "success_rate": rate,
                "trials": len(sc), "stiffness": self.lp.stiffness}  # fmt: skip
        mode = self._aan_mode(b)
        if mode != "off":
            self.aan.mode = mode
            k_next = self.aan.end_block((b.exercise, b.level), self.lp.stiffness, err, rate)
            self.aan.mode = self.cfg.aan.mode
            k_next = min(k_next, stiffness_limit(self.cfg, self.lp.damping))
            self.aan.stiffness[(b.exercise, b.level)] = k_next
            data["stiffness_next"] = k_next
            self.pending.append(
                _event(state, EventKind.PARAMETER_CHANGE, -1,
                       f"assist-as-needed ({mode}): stiffness {self.lp.stiffness:.0f} -> "
                       f"{k_next:.0f} N/m", rule=mode, **data)
            )  # fmt: skip
        self._end_spasm(state, "block ended")
        self.pending.append(_event(state, EventKind.BLOCK_END, -1, "block ended", **data))

    def _end_spasm(self, state: ControlState, why: str) -> None:
        """A spasm's damping still on at the end of its block: its SPASM event of the end (each
        spasm has two), as the block's damper goes with the block."""
        sp = self.spasm
        if sp is not None and sp.active:
            sp.active = False
            self.pending.append(
                _event(state, EventKind.SPASM, -1, f"spasm damping off: {why}",
                       peak_speed=sp.peak_speed, duration_s=self.t - sp.started_at)
            )  # fmt: skip

    # --- the controller interface --------------------------------------------------------------
    def step(self, state: ControlState, dt: float) -> ControlOutput:
        """One control tick: the joint torques of the impedance law and the task fields."""
        kin = getattr(state, "kin", None)
        if kin is not None and kin.ok:  # the loop's kinematics: the same numbers, as floats
            x0, x1, v0, v1 = kin.x, kin.y, kin.vx, kin.vy
            x: Any = (x0, x1)
        else:
            x = np.asarray(state.hand_pos, float)
            hv = state.hand_vel
            x0, x1, v0, v1 = float(x[0]), float(x[1]), float(hv[0]), float(hv[1])
        # a board fault (no state, no torque): the plan waits, as in a pause; no score, no
        # spasm detection, on an estimate no sample backs
        faulted = getattr(state, "faults", 0)
        held = faulted or getattr(state, "paused", False)  # (no torque: the loop zeroes it)
        if held or self._ret is not None:  # (and while the hand is led back, see _lead_back)
            dt = 0.0
        if not self.started:
            x = np.array([x0, x1])
            self.started = True
            self.pending.append(
                _event(state, EventKind.SESSION_START, -1, f"plan {self.plan.name}",
                       plan=self.plan.name, blocks=len(self.plan.blocks))
            )  # fmt: skip
            self._start_block(state, x if np.all(np.isfinite(x)) else self.ws.c)
        else:
            self.t += dt
            self.block_t += dt
            self.seg_t += dt
        if self.seg is not None and self.seg_t >= self.seg.trial.rows.duration - 1e-9:
            if self.seg.kind == "transition":
                self._begin_trial(state, self.next_trial)
            else:
                self._end_trial(state, (x0, x1))
        events, self.pending = self.pending, []
        if self.done or self.seg is None:
            self._show(None)
            return ControlOutput(
                (0.0, 0.0), (0.0, 0.0), (x0, x1), (0.0, 0.0), events=events, done=True
            )
        seg, b, lp = self.seg, self.block, self.lp
        tr = seg.trial
        rows = tr.rows
        i = self._row(tr)
        # the impedance law in plain floats: no per-tick NumPy (docs/realtime.md)
        xd0, xd1 = rows.pos[i]
        vd0, vd1 = rows.vel[i]
        path = rows.path_at(i)
        if held:
            self._was_held = True
        elif self._was_held:  # torque comes back: from where the hand went meanwhile
            self._was_held = False
            self._lead_back(x0, x1, xd0, xd1)
            if self.spasm is not None:
                self.spasm.restart()  # (its filters from before the pause tell nothing now)
        ret = self._ret
        if ret is not None:  # the reference leads the hand back to where the trial stopped
            pos, vel, path, n = ret
            xd0, xd1 = pos[n]
            vd0, vd1 = vel[n]
            self._ret = None if n + 1 >= len(pos) else (pos, vel, path, n + 1)
        elif seg.score is not None and not held:  # (a pause scores nothing, as a fault)
            seg.score.update(i, x)
        f0, f1, k, bd = self.controller.handle_force_xy(
            lp, x0, x1, v0, v1, xd0, xd1, vd0, vd1, path
        )
        flags = 0
        k_lim = self._stiffness_limit(bd)
        if k > k_lim:  # adaptation or overrides never exceed the passivity bound
            k, flags = clamp_gain(k, bd, k_lim)
            # the law again at the bound, its damping kept (the bound is the damping's); the
            # clamped parameters made once for these (no object a tick)
            c = self._clamped
            if c is None or c[0] is not lp or c[1] != k:
                c = self._clamped = (lp, k, replace(lp, stiffness=k))
            f0, f1, k, bd = self.controller.handle_force_xy(
                c[2], x0, x1, v0, v1, xd0, xd1, vd0, vd1, path
            )
        if self.spasm is not None and not held:  # (no torque, and the plan's clock stands)
            v = np.array([v0, v1])
            what = self.spasm.update(
                self.t, v, state.hand_acc, dt, rows.peak_speed, self._peak_acc(tr)
            )
            if self.spasm.active:
                ex = self.spasm.extra
                if b.level in (1, 2):
                    f0, f1 = f0 - ex * (v0 - vd0), f1 - ex * (v1 - vd1)
                else:
                    f0, f1 = f0 - ex * (v0 - 0.0), f1 - ex * (v1 - 0.0)
                bd = bd + ex
                flags |= int(Safety.SPASM_DAMPING)
            if what == "start":
                events.append(
                    _event(
                        state,
                        EventKind.SPASM,
                        self.trial_index,
                        "spasm detected: damping on",
                        speed=float(np.hypot(*v)),
                    )
                )
            elif what == "end":
                events.append(_event(state, EventKind.SPASM, self.trial_index,
                                     "spasm subsided: damping off",
                                     peak_speed=self.spasm.peak_speed,
                                     duration_s=self.t - self.spasm.started_at))  # fmt: skip
        if b.level == 4 and seg.kind == "trial" and not held:
            # the pulses' clock runs in the block's trials only: a transition neither holds a
            # pulse back nor makes the next trial catch up with the onsets it passed
            self.pert_t += dt
            fp, started = self.pert.force(self.pert_t)
            f0, f1 = f0 + float(fp[0]), f1 + float(fp[1])
            if started:
                events.append(
                    _event(state, EventKind.NOTE, self.trial_index, "perturbation pulse",
                           perturbation=self.pert.count, amplitude_n=self.pert.amplitude,
                           duration_s=self.pert.duration, direction=fp.tolist())
                )  # fmt: skip
        self._f_last = force = (f0, f1)
        t0, t1 = self.controller.joint_torques_xy(state, f0, f1)
        scr = rows.screen[i]
        s0, s1 = scr
        if s0 - s0 == 0.0 and s1 - s1 == 0.0:  # finite: the screen shows a target
            if self._screen_xy != scr:
                self._show(scr)
                self._screen_xy = scr
        elif self.screen is not None:
            self._show(None)
        return ControlOutput(
            tau=(t0, t1), force=force, target_pos=(xd0, xd1),
            target_vel=(vd0, vd1), assist_level=b.level, stiffness=float(k),
            damping=float(bd), exercise_id=EXERCISES[b.exercise], trial_index=self.trial_index,
            phase=rows.phase[i], flags=flags, events=events, screen=self.screen,
        )  # fmt: skip

    def _row(self, tr) -> int:
        """The row of trial ``tr`` at the segment's time (``tr.index_at``, in floats)."""
        return min(max(int(round(self.seg_t / tr.dt)), 0), tr.rows.n - 1)

    def warm(self, state: ControlState) -> None:
        """The impedance law of the last :meth:`step` once more, changing nothing: the control
        loop's warming pass (:class:`rehabdata.loop.TickWarmer`), which keeps the law's code and
        data in the CPU's caches for the next tick. No score, spasm or perturbation update, no
        time step, no event."""
        seg, kin = self.seg, getattr(state, "kin", None)
        if seg is None or self.done or not self.started or kin is None or not kin.ok:
            return
        tr = seg.trial
        rows = tr.rows
        i = self._row(tr)
        xd0, xd1 = rows.pos[i]
        vd0, vd1 = rows.vel[i]
        f0, f1, _, bd = self.controller.handle_force_xy(
            self.lp, kin.x, kin.y, kin.vx, kin.vy, xd0, xd1, vd0, vd1, rows.path_at(i)
        )
        self._stiffness_limit(bd)
        self.controller.joint_torques_xy(state, f0, f1)

    def _stiffness_limit(self, damping: float) -> float:
        """:func:`rehabdata.safety.stiffness_limit` for this config, cached per damping."""
        c = self._k_lim_cache
        if c[0] != damping:
            c[0], c[1] = damping, stiffness_limit(self.cfg, damping)
        return c[1]

    def _peak_acc(self, tr: Trial) -> float:
        """The trial's peak reference acceleration (cached per trial)."""
        if getattr(self, "_acc_cache", (None,))[0] is not tr:
            a = float(np.max(np.linalg.norm(tr.acc, axis=1))) if tr.n else 0.0
            self._acc_cache = (tr, a)
        return self._acc_cache[1]

    def _show(self, xy: Array | None) -> None:
        same = (xy is None and self.screen is None) or (
            xy is not None and self.screen is not None and np.array_equal(xy, self.screen)
        )
        if same:
            return
        self.screen = None if xy is None else np.array(xy, float)
        self._screen_xy = None if xy is None else (float(xy[0]), float(xy[1]))
        if self.on_screen is not None:
            self.on_screen(self.screen)

    @functools.cached_property
    def expected_duration(self) -> float:
        """Rough plan duration in seconds (for progress bars and run time limits). Computed once:
        it generates every block's first trial (the app's page asks for it 50 times a second)."""
        total = 0.0
        for i, b in enumerate(self.plan.blocks):
            g = generate(b.exercise, self.params[i], self.ws, self.dt_ref, self._rng(i))
            d = next(g).duration + 1.0
            total += b.seconds + d if b.seconds is not None else (b.repetitions or 1) * d
        return total


def frame_fields(out: ControlOutput) -> dict[str, Any]:
    """Frame field values (rehabdata.schema.FRAME_FIELDS names) the controller provides."""
    return {
        "target_pos": out.target_pos,
        "target_vel": out.target_vel,
        "exercise_id": out.exercise_id,
        "trial_index": out.trial_index,
        "phase": out.phase,
        "handle_force_cmd": out.force,
        "assist_level": out.assist_level,
        "stiffness": out.stiffness,
        "damping": out.damping,
    }


def build_plan(
    cfg: Config,
    plan_file: str | Path | None = None,
    exercise: str | None = None,
    level: int | None = None,
    seconds: float | None = None,
    *,
    repetitions: int | None = None,
    seed: int = 0,
    robot=None,
    on_screen: Callable[[Array | None], None] | None = None,
) -> PlanRunner:
    """The plan runner for ``rehab run/record``: a plan file, or one exercise block
    (``exercise``, ``level`` (default :data:`DEFAULT_LEVEL`), ``seconds`` or ``repetitions``;
    default one pass of 8 trials / 30 s). Raises :class:`PlanError`/ConfigError before any
    torque is sent."""
    if plan_file is not None:
        if exercise is not None:
            raise PlanError("give either a plan file or an exercise, not both")
        plan = load_plan(plan_file)
    else:
        ex = exercise or "centre_out"
        d: dict[str, Any] = {"exercise": ex, "level": DEFAULT_LEVEL if level is None else level}
        if seconds is not None:
            d["seconds"] = seconds
        elif repetitions is not None:
            d["repetitions"] = repetitions
        elif ex in ("free", "tracking"):
            d["seconds"] = 30.0
        else:
            d["repetitions"] = 8 if ex in ("centre_out", "game") else 3
        plan = plan_from_dict({"name": f"{ex}-level{d['level']}", "block": [d]}, "command line")
    return PlanRunner(cfg, plan, robot=robot, seed=seed, on_screen=on_screen)


def summary(frames: np.ndarray, events: list[dict]) -> dict[str, Any]:
    """Session figures for ``rehab run --json``.

    ``tracking_rms_mm``: RMS of |target - hand| over frames inside trials in the MOVEMENT phase
    (free exploration excluded); ``max_torque_nm``: largest |joint_torque_cmd|; ``max_force_n``:
    largest |handle_force_cmd|; ``safety_interventions``: number of interventions (rising edges
    of any safety bit other than RAMP); ``trials``/``successes``: TRIAL_END/SUCCESS events.
    """
    n = len(frames)
    out: dict[str, Any] = {
        "tracking_rms_mm": None,
        "max_torque_nm": 0.0,
        "max_force_n": 0.0,
        "safety_interventions": 0,
        "trials": sum(1 for e in events if e["kind"] == "TRIAL_END"),
        "successes": sum(1 for e in events if e["kind"] == "SUCCESS"),
    }
    if n == 0:
        return out
    sel = (
        (frames["trial_index"] >= 0)
        & (frames["phase"] == int(Phase.MOVEMENT))
        & (frames["exercise_id"] != EXERCISES["free"])
    )
    if sel.any():
        e = frames["target_pos"][sel] - frames["hand_pos"][sel]
        out["tracking_rms_mm"] = 1000.0 * math.sqrt(float(np.mean(np.sum(e * e, axis=1))))
    out["max_torque_nm"] = float(np.max(np.abs(frames["joint_torque_cmd"])))
    out["max_force_n"] = float(np.max(np.linalg.norm(frames["handle_force_cmd"], axis=1)))
    f = frames["safety_flags"].astype(np.uint32) & np.uint32(~int(Safety.RAMP) & 0xFFFFFFFF)
    prev = np.concatenate([[0], f[:-1]]).astype(np.uint32)
    rising = f & ~prev
    out["safety_interventions"] = int(sum(bin(int(r)).count("1") for r in rising[rising != 0]))
    return out
