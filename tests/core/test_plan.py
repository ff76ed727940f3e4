"""Plans: TOML parsing and validation, the runner's event sequence, summary and AAN."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from rehabdata.aan import error_based_update, success_rate_update
from rehabdata.config import Config, config_from_dict
from rehabdata.control import ControlState
from rehabdata.exercises import DEFAULTS
from rehabdata.plan import (
    PlanError,
    PlanRunner,
    build_plan,
    load_plan,
    plan_from_dict,
    plan_to_dict,
    summary,
)
from rehabdata.schema import EVENT_FIELDS, FRAME_DTYPE, EventKind, Phase, Safety

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", ["home-week1.toml", "assessment.toml"])
def test_shipped_plans_load(name):
    runner = build_plan(Config(), ROOT / "plans" / name)
    assert len(runner.plan.blocks) >= 2 and runner.expected_duration > 30


MIXED_PLAN = """
name = "mixed"
spasm_damping = true
aan = "error"
[[block]]
exercise = "centre_out"
level = 2
repetitions = 4
params = { hold = 0.3 }
[[block]]
exercise = "free"
level = 3
seconds = 12.5
aan = "off"
spasm_damping = false
[[block]]
exercise = "centre_out"
assessment = true
repetitions = 8
"""


@pytest.mark.parametrize("name", ["home-week1.toml", "assessment.toml", "mixed.toml"])
def test_a_plan_handed_on_as_a_dict_reads_back_the_same(name, tmp_path):
    # rehab run validates a plan in its own process and hands it to the control process as
    # the dict of plan_to_dict: every block's level, length, assessment, damping, AAN and params
    # must come back as they were read from the file
    path = ROOT / "plans" / name
    if name == "mixed.toml":
        path = tmp_path / name
        path.write_text(MIXED_PLAN)
    plan = load_plan(path)
    back = plan_from_dict(plan_to_dict(plan), str(path))
    assert back == plan
    assert len(back.blocks) >= 2


@pytest.mark.parametrize(
    "block, match",
    [
        ({"exercise": "spiral", "level": 1, "repetitions": 1}, "exercise"),
        ({"exercise": "square", "level": 5, "repetitions": 1}, "level"),
        ({"exercise": "square", "level": 1}, "exactly one"),
        ({"exercise": "square", "level": 1, "repetitions": 1, "seconds": 3}, "exactly one"),
        ({"exercise": "free", "level": 1, "seconds": 3}, "allows levels"),
        ({"exercise": "square", "level": 1, "repetitions": 1, "colour": 1}, "unknown key"),
        ({"exercise": "square", "level": 1, "repetitions": 1, "assessment": True}, "unassisted"),
        ({"exercise": "square", "level": 1, "repetitions": 100_000_000}, "from 1 to 1000"),
    ],
)
def test_bad_blocks_are_refused(block, match):
    with pytest.raises(PlanError, match=match):
        plan_from_dict({"block": [block]})


def test_a_plan_name_that_is_no_text_is_refused():
    block = {"exercise": "square", "level": 1, "repetitions": 1}
    with pytest.raises(PlanError, match="name = 5 must be text"):
        plan_from_dict({"name": 5, "block": [block]})
    assert plan_from_dict({"name": "Week 1", "block": [block]}).name == "Week 1"


def test_missing_plan_file(tmp_path):
    with pytest.raises(PlanError, match="no such plan"):
        load_plan(tmp_path / "nope.toml")


def test_a_plan_file_that_is_not_text_or_cannot_be_read_is_a_plan_error(tmp_path):
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\x9b\xff\x00\xfe")
    with pytest.raises(PlanError, match=r"binary\.toml: not a text file \(UTF-8\)$"):
        load_plan(binary)
    with pytest.raises(PlanError, match=r"a folder, not a plan file$"):
        load_plan(tmp_path)
    if Path("/proc/self/mem").exists():  # opens, but reading it from offset 0 is EIO
        with pytest.raises(PlanError, match=r"^/proc/self/mem: cannot be read: "):
            load_plan("/proc/self/mem")


@pytest.mark.timeout(20)
@pytest.mark.parametrize("what", ["plan", "config"])
def test_a_device_a_pipe_or_a_huge_file_is_refused_not_read_for_ever(tmp_path, what):
    """/dev/zero never ends and a named pipe with no writer never answers: both are refused
    at once, as is a file bigger than any plan or config (MAX_TEXT_FILE_BYTES)."""
    import os

    from rehabdata.config import load_config
    from rehabdata.errors import MAX_TEXT_FILE_BYTES, ConfigError

    load, err = (load_plan, PlanError) if what == "plan" else (load_config, ConfigError)
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    huge = tmp_path / "huge.toml"
    huge.write_text("# " + "x" * MAX_TEXT_FILE_BYTES + "\n")
    for path, needle in (
        ("/dev/zero", "not a regular file"),
        (fifo, "not a regular file"),
        (huge, "too big"),
    ):
        with pytest.raises(err, match=rf"^{path}: .*{needle}.*{what} file"):
            load(path)
        assert "\n" not in str(pytest.raises(err, load, path).value)


@pytest.mark.parametrize("exercise", ["free", "centre_out"])
def test_an_exercise_without_a_level_gets_one_level_on_every_path(exercise):
    """`rehab run --exercise`, `rehab record --exercise` and a one-block plan file without a
    level all run the exercise at the same level, one that exercise allows."""
    import argparse

    from rehabdata.commands.record import _plan
    from rehabdata.exercises import LEVELS
    from rehabdata.session import plan_dict

    cfg = Config()
    run_level = build_plan(cfg, None, exercise, None, 3.0).plan.blocks[0].level
    args = argparse.Namespace(plan=None, exercise=exercise, level=None, seconds=3.0)
    record_plan = plan_dict(_plan(args))
    file_plan = plan_dict({"exercise": exercise, "seconds": 3.0})
    levels = {run_level, record_plan["block"][0]["level"], file_plan["block"][0]["level"]}
    assert len(levels) == 1 and run_level in LEVELS[exercise], levels
    for p in (record_plan, file_plan):  # and the runner takes them
        assert plan_from_dict(p).blocks[0].level == run_level


def test_runner_sequences_trials_and_events_without_hardware():
    """Drive the runner with a hand that sits exactly on the target (a perfect patient)."""
    runner = build_plan(Config(), exercise="game", level=1, repetitions=3)
    shown = []
    runner.on_screen = shown.append
    x = runner.ws.c.copy()
    events, trials, dt = [], set(), 0.004
    for tick in range(20000):
        s = ControlState(t=tick * dt, q=runner.robot.inverse_kinematics(x), qd=np.zeros(2),
                         hand_pos=x, hand_vel=np.zeros(2), tick=tick)  # fmt: skip
        out = runner.step(s, dt)
        events += out.events
        if out.done:
            break
        trials.add(out.trial_index)
        x = np.array(out.target_pos)
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "SESSION_START" and kinds[-1] == "SESSION_END"
    assert kinds.count("TRIAL_START") == kinds.count("TRIAL_END") == 3
    assert kinds.count("SUCCESS") == 3  # a hand on the target always succeeds
    assert trials == {-1, 0, 1, 2} or trials == {0, 1, 2}
    for e in events:
        assert set(e) == set(EVENT_FIELDS) and e["kind"] in EventKind.__members__
    assert shown and all(s is None or len(s) == 2 for s in shown)


def test_summary_against_synthetic_frames():
    f = np.zeros(100, dtype=FRAME_DTYPE)
    f["trial_index"] = 0
    f["phase"] = int(Phase.MOVEMENT)
    f["exercise_id"] = 3
    f["target_pos"][:, 0] = 0.003  # 3 mm error everywhere
    f["joint_torque_cmd"][10] = [0.5, -2.5]
    f["handle_force_cmd"][20] = [3.0, 4.0]
    f["safety_flags"][30:40] = int(Safety.WORKSPACE_WALL)
    f["safety_flags"][50] = int(Safety.WORKSPACE_WALL | Safety.SPEED_LIMIT)
    ev = [{"kind": "TRIAL_END"}, {"kind": "SUCCESS"}, {"kind": "TRIAL_END"}]
    s = summary(f, ev)
    assert s["tracking_rms_mm"] == pytest.approx(3.0)
    assert s["max_torque_nm"] == pytest.approx(2.5) and s["max_force_n"] == pytest.approx(5.0)
    assert s["safety_interventions"] == 3 and s["trials"] == 2 and s["successes"] == 1


def test_error_based_aan_converges_to_its_fixed_point():
    # K* = g (e - e_dead) / (1 - f) for a constant error
    k = 800.0
    for _ in range(200):
        k = error_based_update(k, 0.008, forgetting=0.9, gain=2000.0, deadband=0.003,
                               k_min=0.0, k_max=1e6)  # fmt: skip
    assert k == pytest.approx(2000.0 * 0.005 / 0.1, rel=1e-6)
    assert success_rate_update(500, 0.9, target=0.7, step=0.5, k_min=50, k_max=1500) < 500
    assert success_rate_update(500, 0.3, target=0.7, step=0.5, k_min=50, k_max=1500) > 500


def _aan_blocks(errors_for_k):
    """Closed loop of the rule with a patient whose error depends on K and on the block."""
    from rehabdata.aan import AssistAsNeeded

    aan = AssistAsNeeded(mode="error", gain=20000.0, deadband=0.003, k_min=50, k_max=1500)
    k, ks = 800.0, []
    for b in range(8):
        e = errors_for_k(k, b)
        k = aan.end_block(("square", 1), k, e, 1.0)
        ks.append(k)
    return ks


def test_aan_lowers_for_improving_and_raises_for_worsening_patient():
    # tracking error of a spring attractor against a patient force F: e = F / (K + k_p)
    improving = _aan_blocks(lambda k, b: 20.0 * math.exp(-0.4 * b) / (k + 300))
    worsening = _aan_blocks(lambda k, b: 8.0 * (1 + 0.4 * b) / (k + 300))
    assert improving[-1] < improving[0] and np.all(np.diff(improving[2:]) <= 1e-9)
    assert worsening[-1] > worsening[1]


@pytest.mark.slow
def test_aan_in_closed_loop_on_the_simulator():
    """Level 2 square blocks on the simulator with error-based AAN. The error signal is the
    mean deviation from the path inside the channel: the patient does the movement (pursuing
    the moving dot) and the channel only acts beyond width/2, so the deviation is the
    patient's own inaccuracy (weakness, tremor, spasticity, spasms). A patient whose
    impairment falls across blocks (RecoveryModel "improving") gets less stiffness block by
    block; one whose impairment grows ("worsening") gets more."""
    from rehabdata.config import config_from_dict
    from rehabdata.drivers.patient import VirtualPatient, preset
    from rehabdata.drivers.recovery import RecoveryModel
    from rehabdata.plan import PlanRunner
    from rehabdata.sim_session import run_plan

    cfg = config_from_dict({
        "aan": {"mode": "error", "deadband": 0.0008, "gain": 100000.0, "k_max": 1500.0},
        "impedance": {"channel_stiffness": 800.0},
    })  # fmt: skip
    out, errs = {}, {}
    for profile, kw in (("improving", dict(tau=1.5, plateau=0.0)),
                        ("worsening", dict(rate=0.25, max_severity=2.5))):  # fmt: skip
        rec = RecoveryModel(preset("moderate"), profile, seed=1, noise=0.0, **kw)
        runner = None
        for b in range(6):
            plan = plan_from_dict({"block": [{"exercise": "square", "level": 2,
                                              "repetitions": 1}]})  # fmt: skip
            new = PlanRunner(cfg, plan, seed=b)
            if runner is not None:
                new.aan = runner.aan
            runner = new
            run_plan(cfg, runner, VirtualPatient(rec.params(b), seed=b))
        out[profile] = [h["k_next"] for h in runner.aan.history]
        errs[profile] = [h["mean_error_m"] for h in runner.aan.history]
        assert [h["k_used"] for h in runner.aan.history[1:]] == out[profile][:-1]
    imp, wor = np.array(out["improving"]), np.array(out["worsening"])
    assert np.all(np.diff(imp) < 0) and imp[-1] < 0.6 * 800, (imp, errs)
    assert wor[-1] > 800 and np.all(wor[1:] > imp[1:]), (wor, errs)
    # the error signal reflects the patient: it falls with recovery and grows with worsening
    assert errs["improving"][-1] < errs["improving"][0] < errs["worsening"][-1]


@pytest.mark.parametrize("level", [1, 2, 4])
def test_the_warming_pass_changes_nothing(level):
    """warm, the control loop's warming pass, runs the impedance law on the last state and
    changes nothing: a runner warmed before every tick (and twice before some) gives the same
    outputs and events as one never warmed, through trials, perturbation pulses and the end."""
    from rehabdata.estimation import HandleKinematics
    from rehabdata.loop import LoopState

    cfg = Config()
    cold = build_plan(cfg, exercise="centre_out", level=level, repetitions=2, seed=3)
    warmed = build_plan(cfg, exercise="centre_out", level=level, repetitions=2, seed=3)
    laws: dict[str, list] = {"cold": [], "warmed": []}
    for name, r in (("cold", cold), ("warmed", warmed)):
        law, calls = r.controller.handle_force_xy, laws[name]
        r.controller.handle_force_xy = lambda *a, law=law, calls=calls: calls.append(a) or law(*a)
    kin = HandleKinematics.from_config(cfg)
    state = LoopState()
    state.kin = kin
    robot, dt = cold.robot, 0.004
    x, q_prev, n = cold.ws.c.copy(), None, 0
    for tick in range(40_000):
        q = robot.inverse_kinematics(x)
        qd = np.zeros(2) if q_prev is None else (q - q_prev) / dt
        q_prev = q
        kin.update(q[0], q[1], qd[0], qd[1], 0.0, 0.0)
        state.q[:], state.qd[:] = q, qd
        state.hand_pos[:], state.hand_vel[:] = (kin.x, kin.y), (kin.vx, kin.vy)
        state.tick, state.t = tick, tick * dt
        warmed.warm(state)
        if tick % 7 == 0:
            warmed.warm(state)
        a, b = cold.step(state, dt), warmed.step(state, dt)
        for name in ("tau", "force", "target_pos", "target_vel", "stiffness", "damping",
                     "trial_index", "phase", "flags", "done"):  # fmt: skip
            assert getattr(a, name) == getattr(b, name), (tick, name)
        assert a.events == b.events
        n += len(a.events)
        if a.done:
            break
        # a hand that lags its target: the law has work to do
        x = (
            x
            + 0.05 * (np.asarray(a.target_pos) - x)
            + 0.002 * np.array([math.sin(tick * 0.05), math.cos(tick * 0.031)])
        )
    assert a.done and n > 10
    assert len(laws["warmed"]) - len(laws["cold"]) > 0.9 * tick  # the warming ran the law


@pytest.mark.parametrize(
    "block, match",
    [
        ({"exercise": "free", "level": 3, "seconds": 3, "params": {"duration": 1e12}}, "out of"),
        ({"exercise": "centre_out", "level": 3, "repetitions": 1, "params": {"hold": 0.0}},
         "positive"),
        ({"exercise": "centre_out", "level": 3, "repetitions": 1, "params": {"move_time": 0.25}},
         "safety limit"),
        ({"exercise": "tracking", "level": 3, "seconds": 5, "params": {"speed": 37.3}},
         "out of"),
    ],
)  # fmt: skip
def test_exercise_parameters_out_of_range_or_too_fast_are_refused(block, match):
    """A parameter out of its range (a 1e12 s block would allocate petabytes), or a reference
    faster than safety.max_speed, is refused before any torque."""
    from rehabdata.plan import PlanRunner

    with pytest.raises(PlanError, match=match):
        PlanRunner(Config(), plan_from_dict({"block": [block]}))


def _drive(runner, hand, ticks, dt=0.004):
    """Step ``runner`` with the hand held still at ``hand``: the outputs, tick by tick."""
    outs = []
    q = runner.robot.inverse_kinematics(hand)
    for tick in range(ticks):
        s = ControlState(t=tick * dt, q=q, qd=np.zeros(2), hand_pos=hand, hand_vel=np.zeros(2),
                         tick=tick)  # fmt: skip
        outs.append(runner.step(s, dt))
        if outs[-1].done:
            break
    return outs


@pytest.mark.parametrize("level", [1, 2])
def test_assistance_after_a_free_block_starts_at_the_hand(level):
    """After a free block the hand is anywhere: the attractor (level 1) or channel (level 2)
    of the next block starts from where the hand is and pulls in gradually, not with its
    stiffness times the distance to the last reference's end at once (160 N for 20 cm)."""
    from rehabdata.plan import MAX_FORCE_STEP_N

    plan = {"block": [{"exercise": "free", "level": 3, "seconds": 2.0, "params": {"duration": 2.0}},
                      {"exercise": "centre_out", "level": level, "repetitions": 1}]}  # fmt: skip
    runner = PlanRunner(Config(), plan_from_dict(plan), seed=0)
    hand = runner.ws.c + np.array([0.2, 0.0])  # a patient who rests the hand 20 cm aside
    outs = _drive(runner, hand, 2000)  # (a 2 s transition to the free block's centre first)
    first = next(i for i, o in enumerate(outs) if o.assist_level == level)
    f = np.array([o.force for o in outs[first : first + 250]])
    assert np.hypot(*f[0]) <= MAX_FORCE_STEP_N
    assert np.allclose(outs[first].target_pos, hand, atol=1e-3)
    assert np.max(np.hypot(*np.diff(f, axis=0).T)) < 1.0  # N a tick
    if level == 1:  # (and it does pull the still hand along, in time; a channel guides only)
        assert np.max(np.hypot(*f.T)) > 20


def test_the_passivity_clamp_keeps_the_damping():
    """A stiffness above the passivity bound K <= (b + B)/T (here set mid-block, as only a
    bypassed check could) is clamped to the bound with the damping B kept: the force is that
    of the law at the bound, not the whole force scaled down (which lowers B and so the bound
    itself)."""
    from rehabdata.control import LevelParams
    from rehabdata.safety import stiffness_limit

    cfg = Config()
    runner = build_plan(cfg, exercise="centre_out", level=1, repetitions=1)
    hand = runner.ws.c.copy()
    _drive(runner, hand, 5)
    lp = runner.lp
    runner.lp = LevelParams(**{**lp.__dict__, "stiffness": 50_000.0})
    x, v = hand + np.array([0.01, -0.005]), np.array([0.1, 0.05])
    s = ControlState(t=0.1, q=runner.robot.inverse_kinematics(x), qd=np.zeros(2), hand_pos=x,
                     hand_vel=v, tick=25)  # fmt: skip
    out = runner.step(s, 0.004)
    k_lim = stiffness_limit(cfg, lp.damping)
    want = k_lim * (np.array(out.target_pos) - x) + lp.damping * (np.array(out.target_vel) - v)
    np.testing.assert_allclose(out.force, want, rtol=1e-9)
    assert out.stiffness == pytest.approx(k_lim) and out.damping == lp.damping
    assert out.flags & int(Safety.PASSIVITY)


def test_a_block_with_assist_as_needed_is_refused_when_its_gains_may_exceed_the_bound():
    """The config checks aan.k_min/k_max only for its own aan.mode; a plan that turns the
    adaptation on for a block is checked against that block's damping before any torque."""
    cfg = config_from_dict({"impedance": {"attractor_damping": 2.0},
                            "aan": {"mode": "off", "k_min": 100.0, "k_max": 2000.0}})  # fmt: skip
    plan = {"block": [{"exercise": "centre_out", "level": 1, "repetitions": 2}]}
    PlanRunner(cfg, plan_from_dict(plan))  # no adaptation: the preset alone is checked
    plan["block"][0]["aan"] = "error"
    with pytest.raises(PlanError, match=r"aan\.k_max = 2000 N/m, above the limit 1000"):
        PlanRunner(cfg, plan_from_dict(plan))


def test_a_success_rate_adaptation_that_could_reach_zero_stiffness_is_refused():
    """The success rule multiplies the stiffness by 1 + step (target - rate) each block: from
    k_min = 0 it never rises again; refused before any torque, the usual settings run."""
    plan = {"block": [{"exercise": "centre_out", "level": 2, "repetitions": 2, "aan": "success"}]}
    PlanRunner(Config(), plan_from_dict(plan))
    cfg = config_from_dict({"aan": {"k_min": 0.0}})
    with pytest.raises(PlanError, match=r"aan\.k_min must be above 0"):
        PlanRunner(cfg, plan_from_dict(plan))
    PlanRunner(cfg, plan_from_dict({"block": [dict(plan["block"][0], aan="error")]}))  # additive


def test_perturbations_that_would_follow_each_other_without_a_pause_are_refused():
    plan = {"block": [{"exercise": "centre_out", "level": 4, "repetitions": 2}]}
    cfg = config_from_dict({"impedance": {"perturbation_rate": 5.0, "perturbation_duration": 0.1}})
    PlanRunner(cfg, plan_from_dict(plan))  # half the time under a pulse: allowed
    cfg = config_from_dict({"impedance": {"perturbation_rate": 5.0, "perturbation_duration": 0.2}})
    with pytest.raises(PlanError, match="without a pause"):
        PlanRunner(cfg, plan_from_dict(plan))
    plan["block"][0]["level"] = 3  # (no pulses below level 4)
    PlanRunner(cfg, plan_from_dict(plan))


def test_a_bad_plan_wide_setting_is_reported_where_it_is_written():
    block = {"exercise": "centre_out", "level": 2, "repetitions": 2}
    with pytest.raises(PlanError, match=r"^p: aan = 'sometimes' must be"):
        plan_from_dict({"aan": "sometimes", "block": [block]}, "p")
    with pytest.raises(PlanError, match=r"^p: spasm_damping = 'yes' must be true or false$"):
        plan_from_dict({"spasm_damping": "yes", "block": [block]}, "p")


def test_a_block_setting_its_level_ignores_is_refused_and_a_plan_wide_one_kept_off_it():
    """Spasm damping runs at levels 1-3 and assist-as-needed at 1-2: a block's own setting for
    another level did nothing, in silence. A plan-wide default just does not apply there (and
    a plan handed on as a dict does not carry it into the block, to be refused on reading)."""
    four = {"exercise": "centre_out", "level": 4, "repetitions": 2}
    with pytest.raises(PlanError, match=r"block\[0\]\.spasm_damping: .*levels 1-3"):
        plan_from_dict({"block": [dict(four, spasm_damping=True)]})
    with pytest.raises(PlanError, match=r"block\[0\]\.aan = 'error': .*not level 4"):
        plan_from_dict({"block": [dict(four, aan="error")]})
    with pytest.raises(PlanError, match=r"not level 3"):
        plan_from_dict({"block": [dict(four, level=3, aan="success")]})
    plan = plan_from_dict({"spasm_damping": True, "aan": "error", "block": [four]})
    assert plan.blocks[0].spasm_damping is None and plan.blocks[0].aan is None
    assert plan_from_dict(plan_to_dict(plan)) == plan
    plan = plan_from_dict({"block": [dict(four, spasm_damping=False, aan="off")]})  # (no-ops)
    assert plan_from_dict(plan_to_dict(plan)) == plan


@pytest.mark.parametrize("exercise", ["free", "tracking"])
def test_a_seconds_block_of_long_trials_ends_with_its_seconds(exercise):
    """A free or tracking trial runs whole (20-30 s by default): a 20 s block ran one 30 s
    trial and a 45 s block two. The default duration now splits the block into equal trials;
    a duration given that is longer than the block is refused."""
    default = DEFAULTS[exercise]["duration"]
    for secs in (20.0, 45.0, 2 * default, 0.5):
        trials = max(math.ceil(secs / default), 1)
        plan = {"block": [{"exercise": exercise, "level": 3, "seconds": secs}]}
        r = PlanRunner(Config(), plan_from_dict(plan))
        assert r.params[0]["duration"] == pytest.approx(max(secs / trials, 1.0))
        assert r.params[0]["duration"] <= default
    block = {"exercise": exercise, "level": 3, "seconds": 10, "params": {"duration": 12}}
    with pytest.raises(PlanError, match=r"params\.duration = 12 s is longer than the block"):
        PlanRunner(Config(), plan_from_dict({"block": [block]}))
    block["params"]["duration"] = 4  # (given, fits: kept)
    assert PlanRunner(Config(), plan_from_dict({"block": [block]})).params[0]["duration"] == 4


@pytest.mark.parametrize("secs", [20.0, 45.0])
def test_a_free_block_runs_for_its_seconds(secs):
    plan = {"block": [{"exercise": "free", "level": 3, "seconds": secs}]}
    r = PlanRunner(Config(), plan_from_dict(plan))
    outs = _drive(r, r.ws.c.copy(), int(90 / 0.004))
    assert outs[-1].done
    assert len(outs) * 0.004 == pytest.approx(secs, abs=1.5)  # (30 and 60 s before)


def test_a_game_whose_farthest_targets_would_be_too_fast_is_refused():
    """The game's targets are random: its check is the farthest two targets can lie apart
    (across 0.8 of the workspace ellipse), not the first 16 drawn. A time_limit shorter than
    the move_time (a target gone before the reference reaches it) is refused too."""
    from rehabdata.exercises import GAME_AREA, MINJERK_PEAK, user_workspace
    from rehabdata.kinematics import robot_from_config

    cfg = Config()
    ws = user_workspace(robot_from_config(cfg.robot), cfg.safety.min_dexterity)
    d = 2 * GAME_AREA * max(ws.semi_axes)
    slowest_refused = MINJERK_PEAK * d / cfg.safety.max_speed * 0.98
    block = {"exercise": "game", "level": 3, "repetitions": 2,
             "params": {"move_time": slowest_refused, "time_limit": 5.0}}  # fmt: skip
    with pytest.raises(PlanError, match="faster than the safety limit"):
        PlanRunner(cfg, plan_from_dict({"block": [block]}))
    block["params"]["move_time"] = slowest_refused / 0.96
    PlanRunner(cfg, plan_from_dict({"block": [block]}))
    block["params"]["time_limit"] = block["params"]["move_time"] * 0.9
    with pytest.raises(PlanError, match="time_limit = .* is shorter than move_time"):
        PlanRunner(cfg, plan_from_dict({"block": [block]}))


def test_perturbations_after_a_transition_are_applied_as_logged():
    """Level 4 pulses run on the block's trial time: after a long transition to the first
    trial, no burst of catch-up onsets (each logged, none applied); every NOTE is a pulse of
    the configured length in the commanded force."""
    amp, dur = 5.0, 0.1
    cfg = config_from_dict({"impedance": {"perturbation_amplitude": amp,
                                          "perturbation_duration": dur,
                                          "perturbation_rate": 3.0}})  # fmt: skip
    plan = {"block": [{"exercise": "centre_out", "level": 4, "repetitions": 2}]}
    runner = PlanRunner(cfg, plan_from_dict(plan), seed=0)
    hand = runner.ws.c + np.array([0.25, 0.0])  # 25 cm from the start: a 2.5 s transition
    outs = _drive(runner, hand, 3000)
    assert outs[0].trial_index == -1  # (the transition)
    notes = [i for i, o in enumerate(outs) for e in o.events
             if e["kind"] == "NOTE" and "perturbation" in e["data"]]  # fmt: skip
    on = np.array([np.hypot(*o.force) > amp / 2 for o in outs])
    edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
    starts, lens = edges[::2], edges[1::2] - edges[::2]
    assert len(notes) >= 5 and notes == starts.tolist()
    assert np.all(np.abs(lens - dur / 0.004) <= 1)


@pytest.mark.parametrize("why", ["faults", "paused"])
def test_after_a_fault_or_a_pause_the_reference_leads_the_hand_back(why):
    """While a fault or a pause holds the plan (no torque), the hand is free and may move away;
    when torque comes back the attractor does not pull at once with stiffness times that
    distance (91 N for 12 cm at 800 N/m): a reference from the hand leads it back to where the
    trial stopped, and the trial goes on from there."""
    from rehabdata.plan import MAX_FORCE_STEP_N

    runner = build_plan(Config(), exercise="centre_out", level=1, repetitions=2)
    dt = 0.004
    hand = runner.ws.c.copy()
    q = runner.robot.inverse_kinematics(hand)
    outs, held_from, held_to = [], 300, 1550
    for tick in range(4000):
        held = held_from <= tick < held_to
        if tick == held_from + 10:
            hand = hand + np.array([0.12, 0.0])  # (moved while free)
        s = ControlState(t=tick * dt, q=q, qd=np.zeros(2), hand_pos=hand, hand_vel=np.zeros(2),
                         tick=tick)  # fmt: skip
        setattr(s, why, 1 if why == "faults" else True)
        if not held:
            setattr(s, why, 0 if why == "faults" else False)
        out = runner.step(s, dt)
        outs.append(out)
        if not held:
            hand = np.array(out.target_pos)  # (a hand that follows, when it is led)
    f = np.array([o.force for o in outs[held_to : held_to + 300]])
    assert np.hypot(*f[0]) <= MAX_FORCE_STEP_N
    assert np.max(np.hypot(*np.diff(f, axis=0).T)) < 1.0
    led = np.array([o.target_pos for o in outs[held_to - 1 : held_to + 400]])
    moved = np.array(outs[held_from].target_pos) + [0.12, 0.0]  # (the hand, when held)
    np.testing.assert_allclose(led[1], moved, atol=1e-3)  # from the hand
    assert np.max(np.hypot(*np.diff(led[1:], axis=0).T)) < 2e-3  # back, smoothly
    ends = [e for o in outs[held_to:] for e in o.events if e["kind"] == "TRIAL_END"]
    assert ends  # (the trial goes on to its end)


def _run_plan(plan, seconds, hand, paused=lambda t: False, cfg=None, dt=0.004):
    """Step a runner of ``plan`` for ``seconds`` with ``hand(t, runner, out) -> (pos, vel)``
    and ``paused(t)``: the outputs and the events, each with its time ``t``."""
    runner = PlanRunner(cfg or Config(), plan_from_dict(plan), seed=0)
    outs, events, out = [], [], None
    for tick in range(int(round(seconds / dt))):
        t = tick * dt
        pos, vel = hand(t, runner, out)
        s = ControlState(t=t, q=runner.robot.inverse_kinematics(pos), qd=np.zeros(2),
                         hand_pos=np.asarray(pos, float), hand_vel=np.asarray(vel, float),
                         tick=tick)  # fmt: skip
        s.paused = bool(paused(t))
        out = runner.step(s, dt)
        outs.append((t, out))
        events += [{**e, "t": t} for e in out.events]
        if out.done:
            break
    return runner, outs, events


def _follow(t, runner, out):
    """A hand on the reference (at the workspace centre before the first tick)."""
    if out is None:
        return runner.ws.c.copy(), np.zeros(2)
    return np.array(out.target_pos), np.array(out.target_vel)


@pytest.mark.parametrize("exercise", ["circle", "square", "figure_eight"])
def test_a_shape_succeeds_only_when_traced_around(exercise):
    """A shape's success was its mean distance to the nearest point of the whole shape: a hand
    that stayed on the start point scored 0 mm and succeeded every trial (and at level 2 the
    assistance came down). Now the hand must also have gone around it: traced, within twice the
    tolerance, along 90 % of its length. A hand on the reference succeeds; one parked on the
    start or tracing only the first half fails; and at level 2 the parked hand's error for
    assist-as-needed is its distance to the moving dot, which raises the stiffness."""
    plan = {"aan": "error", "block": [{"exercise": exercise, "level": 2, "repetitions": 2}]}

    def parked(t, runner, out):
        tr = runner.seg.trial if runner.seg is not None else None
        return (np.array(tr.start) if tr is not None else runner.ws.c.copy()), np.zeros(2)

    def half(t, runner, out):
        pos, vel = _follow(t, runner, out)
        seg = runner.seg
        if seg is not None and seg.kind == "trial" and runner.seg_t > seg.trial.duration / 2:
            return np.array(seg.trial.start), np.zeros(2)  # (gave up half way: back to start)
        return pos, vel

    for hand, success in ((_follow, True), (parked, False), (half, False)):
        _, _, ev = _run_plan(plan, 60, hand)
        ends = [e["data"] for e in ev if e["kind"] == "TRIAL_END"]
        assert len(ends) == 2 and all(d["success"] is success for d in ends), (hand, ends)
        cov = [d["path_coverage"] for d in ends]
        assert all(c == 1.0 for c in cov) if success else all(c < 0.9 for c in cov), cov
        if hand is parked:
            assert all(d["mean_deviation_m"] < 1e-9 for d in ends)  # (no path deviated from)
            ch = [e["data"] for e in ev if e["kind"] == "PARAMETER_CHANGE"]
            assert ch and ch[0]["stiffness_next"] >= ch[0]["stiffness"], ch
            assert ch[0]["mean_error_m"] == pytest.approx(np.mean([d["rms_error_m"] for d in ends]))


def test_a_pause_scores_nothing_of_the_trial():
    """While paused the hand is free: a hand moved onto the goal during a pause, and still at
    the centre otherwise, did not reach it (the pause's ticks were scored at the frozen row,
    a success)."""
    plan = {"block": [{"exercise": "centre_out", "level": 3, "repetitions": 1}]}
    pause = (1.0, 3.0)  # (reaction 0.5 s, then the movement)

    def hand(t, runner, out):
        seg = runner.seg
        if pause[0] <= t < pause[1] and seg is not None and seg.trial.goal is not None:
            return np.array(seg.trial.goal), np.zeros(2)
        return runner.ws.c.copy(), np.zeros(2)

    _, _, ev = _run_plan(plan, 12, hand, paused=lambda t: pause[0] <= t < pause[1])
    (end,) = [e["data"] for e in ev if e["kind"] == "TRIAL_END"]
    assert end["success"] is False and end["min_goal_distance_m"] > 0.1, end
    # (the same hand on the goal at the same times, not paused: a success)
    _, _, ev = _run_plan(plan, 12, hand)
    assert [e["data"]["success"] for e in ev if e["kind"] == "TRIAL_END"] == [True]


def test_tracking_at_level_2_guides_to_the_target_s_stretch_of_its_path():
    """A moving target's channel was the whole 20 s curve: a still hand near any part of it
    felt no force while the target was far (85 % of the ticks, in the hunt), and each tick
    searched 5000 segments (about 0.4 ms). Now the channel is the stretch of the path a
    quarter of a second either side of the target, at most 15 points."""
    from rehabdata.exercises.library import TRACK_WINDOW_S

    plan = {"block": [{"exercise": "tracking", "level": 2, "seconds": 20}]}
    runner, outs, _ = _run_plan(plan, 22, lambda t, r, o: (r.ws.c.copy(), np.zeros(2)))
    far = [
        (np.hypot(*o.force), o)
        for _, o in outs
        if o.trial_index >= 0 and np.hypot(*(np.array(o.target_pos) - runner.ws.c)) > 0.05
    ]
    assert len(far) > 1000
    pulled = [f > 0 for f, _ in far]
    assert np.mean(pulled) > 0.95
    rows = runner.seg.trial.rows if runner.seg is not None else None
    if rows is not None and rows.window:
        for i in (0, 1, rows.n // 2, rows.n - 1):
            pts = rows.path_at(i)
            assert 2 <= len(pts) <= 15 and rows.pos[i] in pts
            span = max(abs(rows.pos.index(p) - i) for p in pts) * runner.seg.trial.dt
            assert span <= TRACK_WINDOW_S + 1e-9


def test_a_spasm_at_a_block_s_end_ends_with_it_and_a_pause_damps_nothing():
    """Each spasm logs two SPASM events: one whose damping was still on when its block ended
    had no second (the next block's damper is a new one). And while paused (no torque, the
    plan's clock standing) a free hand's burst switched damping on for the whole pause."""
    plan = {"spasm_damping": True, "block": [
        {"exercise": "centre_out", "level": 3, "repetitions": 1},
        {"exercise": "free", "level": 3, "seconds": 3, "params": {"duration": 3}}]}  # fmt: skip
    _, _, ev = _run_plan(plan, 1.0, _follow)  # (to find the block's end)
    runner0, outs0, ev0 = _run_plan(plan, 10, lambda t, r, o: (r.ws.c.copy(), np.zeros(2)))
    t_end = next(e["t"] for e in ev0 if e["kind"] == "BLOCK_END")

    def burst(t, runner, out):  # a 50 ms burst at 0.8 m/s just before the block's end
        v = [0.8, 0.0] if t_end - 0.1 <= t < t_end - 0.05 else [0.0, 0.0]
        return runner.ws.c.copy(), np.array(v)

    _, _, ev = _run_plan(plan, 10, burst)
    sp = [e for e in ev if e["kind"] == "SPASM"]
    assert len(sp) == 2 and sp[1]["t"] == pytest.approx(t_end, abs=0.01), sp
    assert "block ended" in sp[1]["message"] and sp[1]["data"]["duration_s"] > 0
    pause = (1.0, 4.0)

    def burst_paused(t, runner, out):
        v = [0.8, 0.0] if 1.5 <= t < 1.55 else [0.0, 0.0]
        return runner.ws.c.copy(), np.array(v)

    _, outs, ev = _run_plan(plan, 6, burst_paused, paused=lambda t: pause[0] <= t < pause[1])
    assert not [e for e in ev if e["kind"] == "SPASM"]
    assert not any(o.flags & int(Safety.SPASM_DAMPING) for _, o in outs)


def test_a_perturbation_pulse_is_no_force_while_paused():
    """A level-4 pulse under way when a pause begins was kept in the commanded force (and the
    frames' handle_force_cmd) for the whole pause; the pulse clock stands still in a pause,
    and so does the pulse."""
    cfg = config_from_dict({"impedance": {"perturbation_amplitude": 4.0,
                                          "perturbation_duration": 0.15,
                                          "perturbation_rate": 2.0}})  # fmt: skip
    plan = {"block": [{"exercise": "centre_out", "level": 4, "repetitions": 3}]}
    _, outs, _ = _run_plan(plan, 8, _follow, cfg=cfg)
    on = [t for t, o in outs if np.hypot(*o.force) > 2.0]
    assert on, "no pulse to pause in"
    t0 = on[0] + 0.02
    pause = (t0, t0 + 2.0)
    _, outs, _ = _run_plan(plan, 8, _follow, cfg=cfg, paused=lambda t: pause[0] <= t < pause[1])
    during = [np.hypot(*o.force) for t, o in outs if pause[0] <= t < pause[1]]
    assert len(during) > 400 and max(during) < 2.0
    after = [np.hypot(*o.force) for t, o in outs if pause[1] <= t < pause[1] + 0.2]
    assert max(after) > 2.0  # (the rest of the pulse, after the pause)
