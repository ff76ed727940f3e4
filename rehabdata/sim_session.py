"""An in-process closed loop on the simulator: RobotSim + virtual patient + state estimate +
plan runner + safety limiter at the control rate, no serial link (virtual time).

It produces frames as a numpy array of :data:`rehabdata.schema.FRAME_DTYPE` and the event list,
for tests and for generating data quickly. The state estimate is ideal (simulator truth sampled
at each tick); the torque command is held for one control period (zero-order hold), as on the
board.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rehabdata.config import Config
from rehabdata.control import ControlState
from rehabdata.plan import PlanRunner, build_plan, frame_fields, summary
from rehabdata.safety import SafetyLimiter
from rehabdata.schema import FRAME_DTYPE

Array = np.ndarray


@dataclass
class SimRun:
    frames: np.ndarray
    events: list[dict[str, Any]]
    runner: PlanRunner
    sim: Any
    truth: dict[str, np.ndarray] = field(default_factory=dict)  # recorded sim truth per frame

    def summary(self) -> dict[str, Any]:
        return summary(self.frames, self.events)


def run_plan(
    cfg: Config,
    runner: PlanRunner | None = None,
    patient=None,
    *,
    seconds: float | None = None,
    seed: int = 0,
    start=None,
    limiter: SafetyLimiter | None = None,
    physics_dt: float = 1e-3,
    screen_step: float = 0.02,
    pursuit_jump: float = 0.005,
    record: tuple[str, ...] = (),
    **plan_kwargs,
) -> SimRun:
    """Run ``runner`` (or ``build_plan(cfg, **plan_kwargs)``) in closed loop until it is done
    (or ``seconds`` of virtual time). ``patient``: a VirtualPatient, a preset name or None (no
    hand on the handle). ``start``: initial handle position (default: workspace centre).
    ``record``: keys of ``RobotSim.truth()`` to keep per frame in ``SimRun.truth`` (e.g.
    ``"patient_in_spasm"``, ``"patient_force"``)."""
    from rehabdata.drivers.patient import VirtualPatient
    from rehabdata.drivers.physics import RobotSim

    if isinstance(patient, str):
        patient = VirtualPatient(patient, seed=seed)
    if runner is None:
        runner = build_plan(cfg, seed=seed, **plan_kwargs)
    robot = runner.robot
    p0 = runner.ws.c if start is None else np.asarray(start, float)
    q0 = robot.inverse_kinematics(p0)
    sim = RobotSim(cfg, patient=patient, seed=seed, dt=physics_dt, q0=q0)
    if patient is not None and hasattr(patient, "show_target"):
        shown: list = [None]
        pursue = hasattr(patient, "track_target")

        def show(xy):
            # a dot that moves a little each tick is pursued (track_target: the intention
            # follows it with a lag); a dot that appears or jumps is a new reach (show_target).
            # A patient without pursuit sees a moving dot in steps of screen_step metres.
            last = shown[0]
            if xy is None or last is None:
                shown[0] = None if xy is None else np.array(xy)
                patient.show_target(xy, t=sim.t)
                return
            d = float(np.linalg.norm(xy - last))
            if pursue and d < pursuit_jump:
                shown[0] = np.array(xy)
                patient.track_target(xy, t=sim.t)
            elif d >= (pursuit_jump if pursue else screen_step):
                shown[0] = np.array(xy)
                patient.show_target(xy, t=sim.t)

        runner.on_screen = show
    limiter = limiter or SafetyLimiter(cfg, robot, runner.ws)
    period = 1.0 / cfg.control.rate_hz
    horizon = seconds if seconds is not None else runner.expected_duration * 1.5 + 10.0
    n_max = int(math.ceil(horizon / period)) + 1
    frames = np.zeros(n_max, dtype=FRAME_DTYPE)
    events: list[dict[str, Any]] = []
    n = 0
    rec: dict[str, list] = {k: [] for k in record}
    for tick in range(n_max):
        tr = sim.truth()
        for k in record:
            rec[k].append(tr.get(k))
        state = ControlState(
            t=sim.t, q=tr["q"], qd=tr["qd"], hand_pos=tr["hand_pos"], hand_vel=tr["hand_vel"],
            tick=tick, qdd=tr["qdd"], hand_acc=tr["hand_acc"],
            interaction_force=tr["interaction_force"],
        )  # fmt: skip
        out = runner.step(state, period)
        events.extend(out.events)
        tau, flags = limiter.apply(out.tau, state)
        flags |= out.flags
        sim.command(tau, True)
        f = frames[n]
        f["t_ns"] = state.time_ns
        f["tick"] = tick
        f["board_time_us"] = int(round(sim.t * 1e6))
        f["joint_angle"], f["joint_velocity"] = tr["q"], tr["qd"]
        f["joint_acceleration"] = tr["qdd"]
        f["hand_pos"], f["hand_vel"], f["hand_acc"] = tr["hand_pos"], tr["hand_vel"], tr["hand_acc"]
        f["interaction_force"] = tr["interaction_force"]
        for k, v in frame_fields(out).items():
            f[k] = v
        f["joint_torque_cmd"] = tau
        f["safety_flags"] = flags
        f["period_us"] = period * 1e6
        n += 1
        if out.done:
            break
        sim.advance(period)
    return SimRun(frames[:n], events, runner, sim, {k: np.asarray(v) for k, v in rec.items()})
