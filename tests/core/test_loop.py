"""Control loop: virtual-time runs, exit paths with zero torque, SIGTERM, e-stop, timing maths."""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest

from rehabdata.config import Config
from rehabdata.drivers.board import BoardDriver
from rehabdata.drivers.emulator import emulator_for
from rehabdata.loop import (
    ControlLoop,
    FailingController,
    HoldController,
    LoopSpec,
    TickWarmer,
    start_control_process,
    timing_summary,
)
from rehabdata.ring import LoopPhase, LoopShm
from rehabdata.safety import SafetyLimiter
from rehabdata.schema import FRAME_DTYPE, Safety

pytestmark = pytest.mark.timeout(120)


def _rated(rate: float) -> Config:
    import dataclasses

    c = Config()
    return dataclasses.replace(c, control=dataclasses.replace(c.control, rate_hz=rate))


def _virtual(cfg: Config, controller, seconds: float, **kw):
    emu = emulator_for(cfg, transport="direct", time_mode="lockstep")
    url = emu.start()
    board = BoardDriver(url, cfg, clock=emu)
    shm = LoopShm.create(16384)
    loop = ControlLoop(
        cfg, board, shm=shm, controller=controller, seconds=seconds, virtual_time=True, **kw
    )
    return emu, shm, loop


def _run_virtual(cfg: Config, controller, seconds: float, commands=(), board=None, **kw):
    """:func:`_virtual` run to its end (``commands`` wait on the ring from the start; ``board``
    wraps the driver, e.g. a :class:`_BoardWrapper`; ``kw`` go to the loop): the result, the
    frames, the events and the simulator's ground truth."""
    emu, shm, loop = _virtual(cfg, controller, seconds, **kw)
    if board is not None:
        loop.board = board(loop.board)
    for c in commands:
        shm.send_command(c)
    try:
        res = loop.run()
        frames = shm.frames.read()
        events = shm.events.pop_json()
        truth = emu.sim.truth()
    finally:
        shm.close()
        shm.unlink()
        emu.stop()
    return res, frames, events, truth


class _BoardWrapper:
    """The real driver, counting the torques sent (``n``): tests override what it reports."""

    def __init__(self, board):
        self.__dict__.update(board=board, n=0)

    def __getattr__(self, name):
        return getattr(self.board, name)

    def send_torque(self, tau, enable):
        self.__dict__["n"] += 1
        return self.board.send_torque(tau, enable)


def _warmer(cfg: Config, controller=None, limiter=None, board=None):
    """A real estimator and the TickWarmer beside it, over a fresh kinematics and frame."""
    from rehabdata.estimation import HandleKinematics, JointEstimator
    from rehabdata.ring import frame_struct

    real, kin = JointEstimator(cfg, 250.0), HandleKinematics.from_config(cfg)
    packer, _ = frame_struct()
    frame = [0] * len(packer.unpack(bytes(packer.size)))
    return real, TickWarmer(real, kin, controller, limiter, board, packer, frame)


@pytest.mark.parametrize("rate", [250.0, 500.0, 1000.0])
def test_virtual_time_run_records_nominal_timing_and_tracks_the_sim(rate):
    cfg = _rated(rate)
    res, frames, events, truth = _run_virtual(cfg, HoldController(cfg, mode="hold"), 2.0)
    assert res.error == "" and res.reason == "duration reached"
    # every event on the frames' clock, those of the handshake too (a recording's log times)
    t0, t1 = int(frames["t_ns"][0]), int(frames["t_ns"][-1])
    hello = next(e for e in events if e["message"] == "board connected")
    assert t0 - 10e9 < hello["t_ns"] <= t0
    assert all(t0 - 10e9 < e["t_ns"] <= t1 for e in events), events
    n = round(2.0 * rate)
    assert len(frames) == n
    np.testing.assert_array_equal(frames["tick"], np.arange(n))
    np.testing.assert_allclose(np.diff(frames["t_ns"]), round(1e9 / rate))
    np.testing.assert_allclose(frames["period_us"][1:], 1e6 / rate, rtol=1e-6)
    assert not frames["overrun"].any()
    q_step = 2 * math.pi / (cfg.robot.encoder_cpr * cfg.robot.gear_ratio)
    # the last estimate is within a few counts of the simulator's truth (one period earlier)
    assert np.max(np.abs(frames["joint_angle"][-1] - truth["q"])) < 20 * q_step
    # rest window: zero torque; then the ramp
    rest = round(0.2 * rate)
    assert (frames["safety_flags"][:rest] & Safety.ZERO_TORQUE).all()
    assert (frames["safety_flags"][rest + 1] & Safety.RAMP) != 0
    assert res.estimator["joint1"]["fast_steps"] > 0.9 * n


class _ArrayReader(HoldController):
    """Reads the state's arrays every other tick (some ticks none), as a plug-in would."""

    def __init__(self, cfg):
        super().__init__(cfg, mode="hold")
        self.seen: dict[int, dict] = {}

    def step(self, state, dt):
        if state.tick % 2 == 0:
            self.seen[state.tick] = {
                "joint_angle": state.q.copy(),
                "joint_velocity": state.qd.copy(),
                "joint_acceleration": state.qdd.copy(),
                "hand_pos": state.hand_pos.copy(),
                "hand_vel": state.hand_vel.copy(),
                "hand_acc": state.hand_acc.copy(),
                "j": state.jacobian.copy(),
                "kin": (state.kin.j00, state.kin.j01, state.kin.j10, state.kin.j11),
            }
        return super().step(state, dt)


def test_the_states_arrays_show_the_ticks_estimate_when_read():
    """The loop hands its estimate over as floats and the arrays are filled when read: a
    plug-in reading them sees the tick's estimate (the frame's), also after ticks without a
    read, and the Jacobian of the loop's kinematics."""
    cfg = Config()
    reader = _ArrayReader(cfg)
    res, frames, _, _ = _run_virtual(cfg, reader, 2.0)
    assert res.error == ""
    by_tick = {int(t): i for i, t in enumerate(frames["tick"])}
    checked = 0
    for tick, seen in reader.seen.items():
        f = frames[by_tick[tick]]
        for name in ("joint_angle", "joint_velocity", "joint_acceleration", "hand_pos",
                     "hand_vel", "hand_acc"):  # fmt: skip
            # (the frame holds float32)
            np.testing.assert_allclose(seen[name], f[name], rtol=1e-6, atol=1e-9, err_msg=name)
        np.testing.assert_array_equal(seen["j"].ravel(), seen["kin"])
        checked += 1
    assert checked >= 200
    moving = [s["joint_velocity"] for s in reader.seen.values()]
    assert np.ptp(np.array(moving)[:, 0]) > 0  # the values change from tick to tick


def test_exception_in_the_controller_leaves_the_emulator_at_zero_torque():
    cfg = Config()
    emu, shm, loop = _virtual(cfg, FailingController(cfg, after=200, torque=0.4), 5.0)
    cfg_ramp = round(cfg.control.ramp_s * 250)
    try:
        res = loop.run()
        frames = shm.frames.read()
        events = shm.events.pop_json()
        status = shm.status_dict()
    finally:
        shm.close()
        shm.unlink()
        emu.stop()
    assert "failed on purpose" in res.error
    assert status["phase"] == "failed" and "failed on purpose" in status["error"]
    assert any(e["kind"] == "FAULT" for e in events)
    # torque had been flowing before the failure ...
    assert cfg_ramp < 200 and np.abs(frames["joint_torque_cmd"][-1]).max() > 0.3
    # ... and the board holds zero torque, disabled, after it
    assert not emu.enable and np.all(emu.tau == 0)
    assert emu.sim.truth()["tau_cmd"].tolist() == [0.0, 0.0]


def test_estop_flag_ends_the_loop_with_zero_torque():
    cfg = Config()
    emu, shm, loop = _virtual(cfg, FailingController(cfg, after=10**9, torque=0.4), 10.0)

    class Tripwire:
        def apply(self, tau, state):
            if state.tick == 300:
                shm.estop()
            return tau, 0

    loop.limiter = Tripwire()
    try:
        res = loop.run()
        status = shm.status_dict()
        events = shm.events.pop_json()
    finally:
        shm.close()
        shm.unlink()
        emu.stop()
    assert res.reason == "estop" and res.ticks == 301
    assert status["estopped"] == 1 and any(e["kind"] == "ESTOP" for e in events)
    assert not emu.enable and np.all(emu.tau == 0)


def test_pause_zeroes_torque_and_resume_ramps_back():
    cfg = Config()
    emu, shm, loop = _virtual(cfg, FailingController(cfg, after=10**9, torque=0.4), 3.0)

    class Pauser:
        def apply(self, tau, state):
            if state.tick == 250:
                shm.set_pause(True)
            if state.tick == 400:
                shm.set_pause(False)
            return tau, 0

    loop.limiter = Pauser()
    try:
        loop.run()
        frames = shm.frames.read()
    finally:
        shm.close()
        shm.unlink()
        emu.stop()
    tau = np.abs(frames["joint_torque_cmd"][:, 0])
    assert tau[240] == pytest.approx(0.4, rel=1e-6)
    assert np.all(tau[252:400] == 0)
    assert 0 < tau[410] < 0.4 and tau[-1] == pytest.approx(0.4, rel=1e-6)


@pytest.mark.parametrize("clears_at", [310, 12])
def test_a_fault_that_clears_ramps_the_torque_in_from_zero(clears_at):
    """A board fault zeroes the torque; when it clears, the torque ramps in again from zero on
    the very tick it cleared (not one tick of full torque first), and a fault that clears
    inside the rest window leaves the first ramp to start at the window's end."""
    from rehabdata.schema import Fault

    class Faulty(_BoardWrapper):
        """The real driver, reporting a stale state for the ten ticks before ``clears_at``."""

        @property
        def faults(self):
            if clears_at - 10 <= self.n < clears_at:
                return int(Fault.STALE_STATE)
            return self.board.faults

    cfg = Config()
    controller = FailingController(cfg, after=10**9, torque=0.4)
    _, frames, _, _ = _run_virtual(cfg, controller, 2.0, board=Faulty)
    tau = np.abs(frames["joint_torque_cmd"][:, 0])
    faults = frames["fault_flags"]
    rest = round(0.2 * cfg.control.rate_hz)
    ramp = round(cfg.control.ramp_s * cfg.control.rate_hz)
    assert faults[clears_at - 1] != 0 and faults[clears_at] == 0
    assert np.all(tau[faults != 0] == 0)
    start = max(clears_at, rest)  # the tick from which the torque ramps in again
    assert np.all(tau[:rest] == 0) and np.all(tau[clears_at - 10 : start + 1] == 0)
    np.testing.assert_allclose(tau[start : start + 20], 0.4 / ramp * np.arange(20), atol=1e-6)
    assert tau[start + ramp + 5] == pytest.approx(0.4, rel=1e-6)


def test_a_lost_board_is_held_not_extrapolated_and_a_lasting_fault_ends_the_run():
    """The board's states stop coming (its link lost) and it reports DISCONNECTED: the torque
    is zero, the joint estimate is extrapolated a few periods at most and then held (it ran
    away to 140 rad before), and after ``fault_timeout_s`` the run ends, saying why."""
    from rehabdata.loop import MAX_AHEAD_S
    from rehabdata.schema import Fault

    lost_at = 400

    class Lost(_BoardWrapper):
        """The real driver until tick ``lost_at``; then its last state again and again (the
        torques still go to the emulator, whose virtual clock they step)."""

        last = None

        @property
        def faults(self):
            return int(Fault.DISCONNECTED) if self.n >= lost_at else self.board.faults

        def wait_state(self, timeout_s, for_cmd=None):
            if self.n < lost_at:
                self.__dict__["last"] = self.board.wait_state(timeout_s, for_cmd)
            return self.last

    cfg = Config()
    controller = FailingController(cfg, after=10**9, torque=0.4)
    res, frames, _, _ = _run_virtual(cfg, controller, 10.0, board=Lost, fault_timeout_s=1.0)
    assert res.reason == "board fault for 1 s: DISCONNECTED"
    n = len(frames)
    assert lost_at + 240 <= n <= lost_at + 260  # (1 s at 250 Hz after the loss)
    q = frames["joint_angle"]
    lost = frames["tick"] >= lost_at
    assert np.all(frames["fault_flags"][lost] != 0) and np.all(
        frames["joint_torque_cmd"][lost] == 0
    )
    qd_max = np.abs(frames["joint_velocity"][~lost]).max(axis=0)
    drift = np.abs(q[lost] - q[~lost][-1]).max(axis=0)
    assert np.all(drift <= qd_max * (MAX_AHEAD_S + 0.004) + 1e-3), (drift, qd_max)
    held = frames["tick"] >= lost_at + 10
    assert np.all(q[held] == q[held][0]) and res.missed_samples >= 240


@pytest.mark.parametrize("bound", [False, True])
def test_a_run_time_bound_is_no_planned_end(bound):
    """``seconds`` asked for ends the run as "duration reached" (a planned end); ``seconds``
    as a bound on a plan's run (the simulated session's 1.5 x the plan + 10 s) says the plan
    did not end, so the recorder closes the session as interrupted."""
    from rehabdata.recorders.process import PLANNED_ENDS

    cfg = Config()
    res, _, _, _ = _run_virtual(cfg, HoldController(cfg), 0.5, seconds_bound=bound)
    assert (res.reason in PLANNED_ENDS) is not bound, res.reason


def test_a_short_fault_first_seen_by_the_send_does_not_end_the_run():
    """A fault the driver first reports from send_torque (a stale state crossing its limit
    between the tick's read and its send) starts the fault's clock too: a 5-tick blip late in
    a run is not taken for a fault that has lasted since the run began."""
    from rehabdata.schema import Fault

    on, off = 400, 405

    class Blip(_BoardWrapper):
        @property
        def faults(self):
            return int(Fault.STALE_STATE) if on < self.n < off else self.board.faults

        def send_torque(self, tau, enable):
            super().send_torque(tau, enable)
            return int(Fault.STALE_STATE) if on <= self.n - 1 < off else 0

    cfg = Config()
    controller = FailingController(cfg, after=10**9, torque=0.4)
    res, frames, _, _ = _run_virtual(cfg, controller, 4.0, board=Blip, fault_timeout_s=1.0)
    assert res.reason == "duration reached", res.reason
    assert res.faults_seen == 1 and np.count_nonzero(frames["fault_flags"]) == off - on


@pytest.mark.parametrize("where", ["controller", "limiter"])
def test_an_infinite_or_nan_torque_from_a_plug_in_is_not_sent(where):
    """A controller's infinite torque (a plug-in's limiter letting it through), or a limiter's
    NaN, is sent as zero with ZERO_TORQUE set, not clipped to the torque limit or sent as NaN."""
    from rehabdata.loop import ControllerOutput, PassThroughLimiter
    from rehabdata.schema import Safety

    class Bad:
        def step(self, state, dt):
            bad = state.tick % 50 == 0
            return ControllerOutput(tau=(math.inf if bad else 0.2, -0.2))

    class NanLimiter:
        def apply(self, tau, state):
            return (math.nan, float(tau[1])) if state.tick % 50 == 0 else tau, 0

    cfg = Config()
    controller = Bad() if where == "controller" else FailingController(cfg, 10**9, 0.2)
    limiter = PassThroughLimiter() if where == "controller" else NanLimiter()
    _, frames, _, _ = _run_virtual(cfg, controller, 1.5, limiter=limiter)
    tau, flags, ticks = frames["joint_torque_cmd"], frames["safety_flags"], frames["tick"]
    assert np.all(np.isfinite(tau))
    hit = (ticks % 50 == 0) & (ticks >= round(0.2 * cfg.control.rate_hz))
    assert hit.sum() >= 5
    assert np.all(tau[hit] == 0) and np.all(flags[hit] & int(Safety.ZERO_TORQUE))
    assert np.abs(tau[~hit][-1]).max() == pytest.approx(0.2, rel=1e-6)


@pytest.mark.slow
def test_sigterm_mid_run_ends_cleanly_with_zero_torque():
    cfg = Config()
    emu = emulator_for(cfg, transport="pty", time_mode="lockstep")
    url = emu.start()
    shm = LoopShm.create(8192)
    spec = LoopSpec(
        cfg=cfg,
        url=url,
        shm_name=shm.name,
        seconds=None,
        controller=("rehabdata.loop:FailingController", {"after": 10**9, "torque": 0.4}),
        limiter="rehabdata.loop:PassThroughLimiter",
        realtime=False,
        virtual_time=True,
    )
    proc = start_control_process(spec, shm)
    try:
        deadline = time.monotonic() + 60

        def running() -> bool:  # (a host stall can fault the link and restart the ramp)
            return shm.status["tick"] >= 300 and emu.enable and np.abs(emu.tau).max() > 0.3

        while not running() and time.monotonic() < deadline and proc.alive:
            shm.frames.read()
            time.sleep(0.01)
        assert running()
        os.kill(proc.process.pid, signal.SIGTERM)
        result = proc.join(30)
    finally:
        if proc.alive:
            proc.stop()
        status = shm.status_dict()
        shm.close()
        shm.unlink()
        emu.stop()
    assert proc.exitcode == 0
    assert result["reason"] == "signal SIGTERM" and result["error"] == ""
    assert status["phase"] == "stopped"
    assert not emu.enable and np.all(emu.tau == 0)


def test_timing_summary_on_known_frames():
    rate = 250.0
    f = np.zeros(1001, FRAME_DTYPE)
    period = 4_000_000
    t = np.arange(1001, dtype=np.int64) * period
    t[500:] += 1_000_000  # one tick 1 ms late, the rest back on the grid is not: all shifted
    f["t_ns"] = t
    f["period_us"][1:] = np.diff(t) * 1e-3
    f["compute_us"] = 50.0
    f["overrun"][500] = 1
    s = timing_summary(f, rate, skipped=0)
    assert s["rate_hz_achieved"] == pytest.approx(1000 / (1000 * 0.004 + 0.001))
    assert s["period_error_max_ms"] == pytest.approx(1.0)
    assert s["missed_deadline_pct"] == pytest.approx(100 / 1001)
    assert s["tick_compute_median_us"] == 50.0
    assert LoopPhase.RUNNING.name == "RUNNING"


@pytest.mark.parametrize("level", [1, 2])
def test_stiff_assistance_keeps_the_estimator_on_the_fast_path(level):
    # a stiff attractor/channel makes the motor chatter inside the gearbox backlash while the
    # link stands still; the encoder noise model includes the dead band, so this is not gated
    from rehabdata.plan import build_plan
    from rehabdata.safety import SafetyLimiter

    cfg = Config()
    runner = build_plan(cfg, exercise="centre_out", level=level, seconds=40.0)
    emu, shm, loop = _virtual(cfg, runner, 10.0, limiter=SafetyLimiter(cfg))
    try:
        res = loop.run()
    finally:
        shm.close()
        shm.unlink()
        emu.stop()
    assert res.error == "" and res.reason == "duration reached"
    for name, st in res.estimator.items():
        assert st["fast_steps"] >= 0.90 * st["steps"], (name, st)
        rejected = st["rejected_angle"] + st["rejected_accel"]
        assert rejected < 0.01 * st["steps"], (name, st)
        assert st["recoveries"] == 0, (name, st)


class _WarmedController(HoldController):
    """The hold controller with a warming hook that records when it runs (and may raise)."""

    def __init__(self, cfg: Config, raise_after: int = -1) -> None:
        super().__init__(cfg, mode="hold")
        self.calls: list[tuple[str, int]] = []
        self.raise_after = raise_after

    def step(self, state, dt):
        self.calls.append(("step", state.tick))
        return super().step(state, dt)

    def warm(self, state) -> None:
        self.calls.append(("warm", state.tick))
        if 0 <= self.raise_after < sum(c[0] == "warm" for c in self.calls):
            raise RuntimeError("warming broke")


#: wall-clock runs a test that counts what a run did may take before it judges the last one
#: (the host holds up a run now and then: seen in `make test` runs, 177 of 500 ticks late)
WALL_TRIES = 3


def test_the_first_wall_clock_tick_waits_for_the_boards_first_state():
    """A board whose first state has not come yet when the loop starts (the session app starts
    the loop right after the emulator): the loop waits for it (``wait_state``) before its
    first tick, so no frame is estimated from no state (q = 0, the hand at the base) and no
    fault of an estimate out of bounds is raised."""
    from rehabdata.schema import Fault

    cfg = Config()
    emu = emulator_for(cfg, transport="pty", time_mode="wall")
    real = BoardDriver(emu.start(), cfg)

    class Late(_BoardWrapper):
        """The real driver, as if it had no state yet until someone waits for one."""

        waited = False

        def latest(self, read=True):
            return self.board.latest(read) if self.waited else None

        def wait_state(self, timeout_s, for_cmd=None):
            self.__dict__["waited"] = True
            return self.board.wait_state(timeout_s, for_cmd)

    shm = LoopShm.create(8192)
    try:
        res = ControlLoop(
            cfg, Late(real), shm=shm, controller=FailingController(cfg, 10**9, 0.0),
            seconds=0.5,
        ).run()  # fmt: skip
        frames = shm.frames.read()
        events = shm.events.pop_json()
    finally:
        shm.close()
        shm.unlink()
        emu.stop()
    assert res.error == "", res.error
    assert len(frames) > 50 and frames["tick"][0] == 0
    assert np.all(np.hypot(*frames["hand_pos"].T) > 0.1)  # (the workspace is 0.2-0.5 m out)
    # (a stale state on a loaded host may fault a wall-clock run; an estimate from no state may
    # not)
    est = int(Fault.ESTIMATE_OUT_OF_BOUNDS)
    bad = [e for e in events if e["kind"] == "FAULT" and e["data"].get("faults", 0) & est]
    assert not bad, bad


def _wall_run(controller, seconds: float, commands=(), **control):
    """An in-process wall-clock run over the pty emulator (no real-time requests); ``commands``
    wait on the command ring from the start."""
    import dataclasses

    c = Config()
    control.setdefault("rate_hz", 250.0)
    cfg = dataclasses.replace(c, control=dataclasses.replace(c.control, **control))
    emu = emulator_for(cfg, transport="pty", time_mode="wall")
    board = BoardDriver(emu.start(), cfg)
    shm = LoopShm.create(8192)
    for c in commands:
        shm.send_command(c)
    try:
        res = ControlLoop(
            cfg, board, shm=shm, controller=controller,
            limiter=SafetyLimiter(cfg), seconds=seconds,
        ).run()  # fmt: skip
        events = shm.events.pop_json()
    finally:
        shm.close()
        shm.unlink()
        emu.stop()
    return res, events


@pytest.mark.parametrize(
    ("rate", "touch"), [(250.0, False), (250.0, True), (500.0, True), (1000.0, True)]
)
def test_the_warming_pass_runs_once_a_period_between_ticks(rate, touch):
    """Where the passes run is checked on every run; how many ran, on up to
    :data:`WALL_TRIES` runs: a host stall inside one timed piece of a touch makes the touch
    skip that piece and the ones after it for a few tenths of a second (the fit rule), and a
    spin that begins late gets no pass. A loop that never warmed fails every run."""
    cfg = _rated(rate)
    for _ in range(WALL_TRIES):
        ctl = _WarmedController(cfg)
        res, _ = _wall_run(ctl, 2.0, rate_hz=rate, warm_touch=touch)
        assert res.error == "" and res.reason == "duration reached"
        assert res.warm_error == ""
        if rate > 250:  # no warming above 250 Hz (WARM_MIN_PERIOD_NS)
            assert res.warm_passes == res.warm_touches == 0
            assert all(kind == "step" for kind, _ in ctl.calls)
            return
        warms = [t for kind, t in ctl.calls if kind == "warm"]
        steps = [t for kind, t in ctl.calls if kind == "step"]
        per_tick = [warms.count(t) for t in set(warms)]
        # on the last tick's state, each right after the tick whose state it has, never inside
        # a tick; with the touch at most twice a tick (the pass, and the touch once more)
        for j, (kind, t) in enumerate(ctl.calls):
            if kind == "warm":
                assert ctl.calls[j - 1] in (("step", t), ("warm", t)), (j, t)
        assert len(warms) >= res.warm_passes
        assert max(per_tick, default=0) <= (2 if touch else 1)
        if not touch:
            assert res.warm_passes == len(warms)
            assert res.warm_touches == res.warm_touch_pieces == 0
        # (a touch runs only the pieces that fit before the deadline: on a loaded host, with
        # many ticks late, fewer than one a touch on average, but never more than five)
        assert res.warm_touch_pieces <= 5 * res.warm_touches
        counts = [res.warm_passes >= 0.2 * len(steps)]  # once a period after the rest window
        if touch:
            counts += [
                res.warm_touches >= 0.5 * res.warm_passes,
                res.warm_touch_pieces > 0,
                sum(n == 2 for n in per_tick) >= 0.05 * res.warm_touches,  # (the law ran in it)
            ]
        if all(counts):
            break
    assert all(counts), (counts, res.warm_passes, len(steps), res.warm_touches)


def test_a_failing_warming_pass_only_stops_warming_and_warming_can_be_switched_off():
    cfg = Config()
    # a warming hook that raises: the run goes on, unwarmed, and says why
    ctl = _WarmedController(cfg, raise_after=20)
    res, events = _wall_run(ctl, 1.5, warm_touch=False)
    assert res.error == "" and res.reason == "duration reached"
    assert res.warm_passes == 20 and res.warm_error == "RuntimeError: warming broke"
    assert any(e["message"] == "warming off: RuntimeError: warming broke" for e in events)
    # the same in a last touch, or a pass, whichever calls it the 21st time
    ctl = _WarmedController(cfg, raise_after=20)
    res, events = _wall_run(ctl, 1.5)
    assert res.error == "" and res.reason == "duration reached"
    assert res.warm_error == "RuntimeError: warming broke"
    assert sum(kind == "warm" for kind, _ in ctl.calls) == 21
    # the 20 calls before were passes or touches (a touch may run in a period whose pass
    # came too late), and the raising one is counted as neither
    assert res.warm_passes <= 20 <= res.warm_passes + res.warm_touches
    assert any(e["message"] == "warming off: RuntimeError: warming broke" for e in events)
    # and control.warm off, or a warm command off: none
    ctl = _WarmedController(cfg)
    res, _ = _wall_run(ctl, 1.0, warm=False)
    assert res.warm_passes == 0 and all(kind == "step" for kind, _ in ctl.calls)
    ctl = _WarmedController(cfg)
    res, events = _wall_run(ctl, 1.0, commands=[{"cmd": "warm", "on": False}])
    assert res.warm_passes == 0 and all(kind == "step" for kind, _ in ctl.calls)
    assert any(e["message"] == "warming off" and e["data"]["warm"] is False for e in events)


def test_the_last_touch_runs_a_piece_only_where_it_fits_before_the_deadline():
    """Each piece of the last touch runs only if, at twice its recent longest duration, it
    ends TOUCH_STOP_NS before the deadline; an estimate a slow piece raised comes down again
    in touches that skip it, and the lead it asks for follows the pieces. (Its pieces are
    timed on the wall clock: a host that holds one up makes it look slow, so the check gets
    WALL_TRIES goes; it must hold in one.)"""
    for attempt in range(WALL_TRIES):
        try:
            _last_touch_once()
            return
        except AssertionError:
            if attempt == WALL_TRIES - 1:
                raise


def _last_touch_once():
    from rehabdata.loop import TOUCH_LEAD_MAX_NS, TOUCH_PIECE_NS

    def busy(ns: int) -> None:
        end = time.monotonic_ns() + ns
        while time.monotonic_ns() < end:
            pass

    law_ns = [2_000_000]
    calls: list[str] = []
    ctl = type("C", (), {"warm": lambda self, s: calls.append("law") or busy(law_ns[0])})()
    lim = type("L", (), {"warm": lambda self, t0, t1, s: calls.append("limiter")})()
    _, warmer = _warmer(Config(), ctl, lim)
    now = time.monotonic_ns
    # ample time: all five run, and the law's 2 ms is what the touch now expects of it
    assert warmer.touch(None, 0.0, 0.0, now() + 10**9) == 5
    assert calls == ["law", "limiter"] and warmer._dur[2] >= 2_000_000
    assert warmer.touch_lead() >= 3_000_000 > TOUCH_LEAD_MAX_NS  # (the loop caps it)
    # 3 ms left: twice 2 ms does not fit, so neither the law nor what follows it runs
    calls.clear()
    second = warmer.touch(None, 0.0, 0.0, now() + 3_000_000)
    assert second <= 2 and calls == []
    # the law got quick; skipped, its estimate comes down until it fits again
    law_ns[0] = 0
    runs = [warmer.touch(None, 0.0, 0.0, now() + 1_000_000) for _ in range(60)]
    assert runs[0] <= 2 and runs[-1] == 5
    assert calls.count("law") == sum(n >= 3 for n in runs) > 0
    assert TOUCH_PIECE_NS <= warmer._dur[2] < 1_000_000
    assert warmer.touches == 62 and warmer.touch_pieces == 5 + second + sum(runs)


def test_the_last_touch_steps_the_twin_by_the_oldest_sample_only():
    """After a stall several samples wait; the last touch takes only the oldest (it must stay
    short), in order, and the next pass the rest."""
    from rehabdata.estimation import JointEstimator

    cfg = Config()
    real, warmer = _warmer(cfg)
    one = JointEstimator(cfg, 250.0)
    for e in (real, one):
        e.reset((2.0, 1.0))
    warmer.follow("reset", (2.0, 1.0))
    samples = [(0.004, 2.0 + 1e-4 * k, 1.0 - 1e-4 * k, 0.01 * k, 0.0) for k in range(1, 4)]
    for s_ in samples:
        real.step(*s_)
        warmer.take(*s_)
    one.step(*samples[0])
    assert warmer.touch(None, 0.0, 0.0, time.monotonic_ns() + 10**9) == 5
    assert warmer.pending == samples[1:]
    assert (warmer.est.q1, warmer.est.qd1) == (one.q1, one.qd1) != (real.q1, real.qd1)
    warmer(None, 0.0, 0.0)
    assert not warmer.pending and (warmer.est.q1, warmer.est.qd1) == (real.q1, real.qd1)


@pytest.mark.parametrize("robot", ["fivebar", "serial2r"])
def test_the_estimator_twin_of_the_warming_pass_follows_the_real_one(robot):
    """TickWarmer's estimator twin, reset, settled and given each sample as the loop does
    (queued in the tick, taken by the next pass or, in a period without one, by catch_up;
    none in periods the loop has no time for), holds the real estimator's estimate after each,
    through the rest window, a dropped sample, an outlier and skipped periods, and takes the
    same paths; the real estimator beside it equals one alone."""
    from rehabdata.config import serial2r_config
    from rehabdata.estimation import JointEstimator

    cfg = Config() if robot == "fivebar" else serial2r_config("tabletop")
    alone = JointEstimator(cfg, 250.0)  # the same samples, and no warmer beside it
    hooks: list[str] = []
    ctl = type("C", (), {"warm": lambda self, s: hooks.append("controller")})()
    lim = type("L", (), {"warm": lambda self, t0, t1, s: hooks.append("limiter")})()
    brd = type("B", (), {"warm": lambda self: hooks.append("board")})()
    real, warmer = _warmer(cfg, ctl, lim, brd)
    dt, rng = 0.004, np.random.default_rng(5)
    for e in (real, alone):
        e.reset((2.0, 1.0))
    warmer.follow("reset", (2.0, 1.0))
    before = (real.q1, real.q2)
    passes = touches = 0

    def same() -> bool:
        tw = warmer.est
        return (tw.q1, tw.q2, tw.qd1, tw.qd2, tw.qdd1, tw.qdd2) == (
            real.q1, real.q2, real.qd1, real.qd2, real.qdd1, real.qdd2
        )  # fmt: skip

    for k in range(1, 400):
        if k == 50:  # the rest window ends
            for e in (real, alone):
                e.settle((0.01, -0.02))
            warmer.follow("settle", (0.01, -0.02))
            assert same()
        if k != 120:  # 120: a dropped sample, the next one comes two periods later
            t = k * dt
            a1 = 2.0 + 0.3 * math.sin(t) + rng.normal(0, 1e-4)
            a2 = 1.0 + 0.2 * math.sin(1.3 * t) + rng.normal(0, 1e-4)
            tan1 = -0.03 * math.sin(t) + (5.0 if k == 200 else 0.0)  # one outlier
            tan2 = -0.0338 * math.sin(1.3 * t)
            step_dt = 2 * dt if k == 121 else dt
            for e in (real, alone):
                e.step(step_dt, a1, a2, tan1, tan2)
            warmer.take(step_dt, a1, a2, tan1, tan2)
        if k % 9 in (3, 4):
            continue  # no time this period: the samples wait
        if k < 50 or k % 13 == 0:
            warmer.catch_up()  # the rest window, or warming off: no pass
        elif k % 5 == 0:
            warmer(None, 0.0, 0.0)  # a pass, and no last touch
            passes += 1
            assert (warmer.hand.x, warmer.hand.y) != (0.0, 0.0)
        else:  # a pass that leaves the newest sample to the last touch
            n0 = len(hooks)
            warmer(None, 0.0, 0.0, keep=1)
            passes += 1
            assert len(warmer.pending) == 1 and hooks[n0:] == ["controller", "limiter", "board"]
            if k % 7 == 0:  # a touch with no time left: no piece, the sample waits
                assert warmer.touch(None, 0.0, 0.0, time.monotonic_ns()) == 0
                assert len(warmer.pending) == 1
                continue
            assert warmer.touch(None, 0.0, 0.0, time.monotonic_ns() + 10**9) == 5
            assert hooks[n0:] == ["controller", "limiter", "board"] * 2
            touches += 1
        assert not warmer.pending and same(), k
    warmer.catch_up()  # the samples of the last periods, which had no time
    assert same()
    assert (real.q1, real.q2) != before
    assert (real.q1, real.q2, real.qd1, real.qd2) == (alone.q1, alone.q2, alone.qd1, alone.qd2)
    assert real.stats() == alone.stats()  # the real one was left alone
    assert warmer.est.stats() == real.stats()  # the same paths: fast, full, gated alike
    j1 = real.stats()["joint1"]
    assert j1["full_steps"] > 20 and j1["fast_steps"] > 20 and j1["gated"] > 0  # both paths
    assert passes > 200 and warmer.passes == passes
    assert touches > 100 and warmer.touches > touches
    assert hooks == ["controller", "limiter", "board"] * (passes + touches)
    assert warmer.dropped == 0
    # a loop with no time to spare for many periods: the twin keeps the newest samples only
    for k in range(11):
        warmer.take(dt, 2.0, 1.0, 0.0, k)
    assert warmer.dropped == 3 and [p[4] for p in warmer.pending] == list(range(3, 11))


class _Mailbox(HoldController):
    """Takes a preset change only when it says ``"ok": True``."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.seen = []

    def set_params(self, params):
        self.seen.append(params)
        return bool(params.get("ok"))


def test_a_parameter_change_is_logged_only_when_the_controller_takes_it():
    cfg = Config()
    ctl = _Mailbox(cfg)
    cmds = [{"cmd": "params", "params": {"ok": ok, "stiffness": 1.0}, "who": "x"}
            for ok in (False, True)]  # fmt: skip
    res, _, events, _ = _run_virtual(cfg, ctl, 0.5, cmds)
    assert res.error == "" and len(ctl.seen) == 2
    changes = [e for e in events if e["kind"] == "PARAMETER_CHANGE"]
    assert [e["data"]["params"]["ok"] for e in changes] == [True]


def test_a_fault_in_a_trial_is_an_event_of_that_trial():
    """The IMU saturates 4 s into a centre-out session (virtual time): the FAULT event names
    the trial the frames of that tick are in, as every other event of a trial does."""
    from rehabdata.commands.run import run_sim

    plan = {"block": [{"exercise": "centre_out", "level": 3, "seconds": 8.0}]}
    ctl = ("rehabdata.commands.run:plan_controller", {"plan": plan, "seed": 0})
    frames, events, _ = run_sim(Config(), 8.0, controller=ctl, virtual=True,
                                faults="imu_saturation@4:0.1")  # fmt: skip
    faults = [e for e in events if e["kind"] == "FAULT"]
    assert faults, [e["kind"] for e in events]
    for e in faults:
        (at,) = np.flatnonzero(frames["tick"] == e["tick"])
        assert frames["trial_index"][at] >= 0  # (4 s in: inside a trial)
        assert e["trial_index"] == frames["trial_index"][at], e


def test_a_saturated_imu_is_no_reading_whatever_the_full_scale():
    """The loop takes a reading at the accelerometer's full scale for none (NaN). The wire
    carries float32: a full scale of 156.9 m/s^2 arrives as 156.89999, which the compare with
    the float 156.9 let through as a reading; the gate then took it after a run of rejections
    and the joint velocity of a robot at rest read 86 rad/s."""
    import dataclasses

    from rehabdata.commands.run import run_sim

    base = Config()
    for full_scale in (16 * 9.80665, 156.9):
        cfg = dataclasses.replace(
            base, sensors=dataclasses.replace(base.sensors, accel_range=full_scale)
        )
        frames, _, _ = run_sim(cfg, 2.0, virtual=True, faults="imu_saturation@1.0:0.2")
        qd = frames["joint_velocity"]
        assert np.abs(qd[50:]).max() < 0.05, (full_scale, np.abs(qd[50:]).max())


def test_the_rest_window_on_the_vertical_arm_takes_gravity_out_and_sees_it_move():
    """The serial arm mounted vertically sags at zero torque during the rest window. Its
    readings were stored with gravity in them (a bias 5-8 m/s^2 off) and the end of the window
    set the velocity to zero while the arm fell: at rest afterwards the joint velocity still
    read -0.14 rad/s. Now the readings are stored as the filters take them, and a window in
    which the joints moved keeps the filters' own estimates (said in the NOTE event)."""
    from rehabdata.commands.run import run_sim
    from rehabdata.config import serial2r_config

    frames, events, _ = run_sim(serial2r_config("vertical"), 3.0, virtual=True)
    (note,) = [e for e in events if e["message"].startswith("zeroed; torque ramps in")]
    assert note["data"]["still"] is False
    assert np.abs(frames["accel_bias"][-1]).max() < 0.5, frames["accel_bias"][-1]
    assert np.abs(frames["joint_velocity"][-100:]).max() < 0.02
    frames, events, _ = run_sim(Config(), 1.0, virtual=True)  # the five-bar rests still
    (note,) = [e for e in events if e["message"].startswith("zeroed; torque ramps in")]
    assert note["data"]["still"] is True
