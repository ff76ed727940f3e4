"""Segmentation against profiles whose phase boundaries are known analytically."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from rehabdata.analysis.metrics import MetricError
from rehabdata.analysis.segmentation import segment_reach
from rehabdata.schema import Phase

FS = 1000.0


def mj(dur: float, amp: float = 1.0) -> np.ndarray:
    tau = np.arange(int(round(dur * FS))) / (dur * FS)
    return amp * (30 * tau**4 - 60 * tau**3 + 30 * tau**2) / dur


def tau10() -> float:
    """Normalised time at which minimum-jerk speed reaches 10 % of its peak (1.875)."""
    return brentq(lambda t: 30 * t**4 - 60 * t**3 + 30 * t**2 - 0.1875, 1e-6, 0.5)


def test_reaction_movement_correction_hold():
    main = mj(1.0, 0.14)
    corr = mj(0.3, 0.01)
    v = np.concatenate([np.zeros(300), main, np.zeros(200), corr, np.zeros(500)])
    s = segment_reach(v, FS, target_on=0)
    peak = main.max()
    assert s.threshold == pytest.approx(0.1 * peak)
    assert s.reaction_time == pytest.approx(0.3 + tau10(), abs=2e-3)
    # primary offset symmetric to onset within the main movement
    assert s.offset / FS == pytest.approx(0.3 + 1 - tau10(), abs=2e-3)
    # the correction's peak (0.01*1.875/0.3 = 0.0625) is above threshold (0.026)
    c_peak = corr.max()
    tc = brentq(lambda t: (30 * t**4 - 60 * t**3 + 30 * t**2) / 0.3 * 0.01 - 0.1 * peak, 0.5, 1)
    assert c_peak > s.threshold
    assert s.final_offset / FS == pytest.approx(1.5 + tc * 0.3, abs=2e-3)
    assert s.hold_time == pytest.approx(0.5 + (1 - tc) * 0.3, abs=2e-3)
    assert s.complete
    ph = s.phases()
    assert ph[0] == Phase.REACTION
    assert ph[800] == Phase.MOVEMENT
    assert ph[1400] == Phase.CORRECTION
    assert ph[-1] == Phase.HOLD
    assert set(np.unique(ph)) == {Phase.REACTION, Phase.MOVEMENT, Phase.CORRECTION, Phase.HOLD}


def test_no_correction_means_zero_correction_time():
    v = np.concatenate([np.zeros(100), mj(0.8), np.zeros(400)])
    s = segment_reach(v, FS)
    assert s.correction_time == 0
    assert s.movement_time == pytest.approx(0.8 * (1 - 2 * tau10()), abs=2e-3)


def test_short_dip_below_threshold_is_not_an_offset():
    # two 0.3 s submovements back to back: the dip below 10 % lasts 2 x 0.127 x 0.3 = 76 ms
    v = np.concatenate([np.zeros(100), mj(0.3), mj(0.3), np.zeros(300)])
    s = segment_reach(v, FS)
    assert s.correction_time == 0
    assert s.offset / FS == pytest.approx(0.1 + 0.6 - 0.3 * tau10(), abs=2e-3)


def test_absolute_threshold():
    v = np.concatenate([np.zeros(100), mj(1.0, 0.1), np.zeros(300)])
    s = segment_reach(v, FS, abs_threshold=0.02)
    t = brentq(lambda x: 0.1 * (30 * x**4 - 60 * x**3 + 30 * x**2) - 0.02, 1e-6, 0.5)
    assert s.reaction_time == pytest.approx(0.1 + t, abs=2e-3)


def test_early_start_gives_negative_reaction_time():
    v = np.concatenate([np.zeros(100), mj(1.0), np.zeros(300)])
    s = segment_reach(v, FS, target_on=400)
    assert s.reaction_time == pytest.approx((100 + tau10() * 1000 - 400) / FS, abs=2e-3)
    assert s.reaction_time < 0


def test_no_movement_and_incomplete_and_errors():
    s = segment_reach(np.zeros(100), FS)
    assert not s.moved and math.isnan(s.reaction_time)
    assert (s.phases() == Phase.REACTION).all()
    s = segment_reach(np.concatenate([np.zeros(100), mj(1.0)[:600]]), FS)
    assert s.moved and not s.complete and s.final_offset == s.n
    with pytest.raises(MetricError):
        segment_reach([], FS)
    with pytest.raises(MetricError):
        segment_reach(np.zeros(10), FS, target_on=10)
    v = np.concatenate([np.zeros(100), mj(1.0), np.zeros(300)])
    v[500] = np.nan  # a NaN counts as below threshold, a 1-sample gap is no offset
    assert segment_reach(v, FS).correction_time == 0


def test_a_trial_that_ends_while_moving_again_is_incomplete_to_its_end():
    """A reach, a 300 ms pause (longer than the 100 ms hold), then a second movement still
    under way at the trial's end: the corrections last to the end, nothing is a hold."""
    main = mj(1.0, 0.14)
    v = np.concatenate([np.zeros(200), main, np.zeros(300), mj(0.6, 0.02)[:400]])
    s = segment_reach(v, FS)
    th = 0.1 * main.max()
    # the primary offset: the first sample of the main reach's own end below the threshold
    first_end = 200 + int(np.flatnonzero(main > th)[-1]) + 1
    assert s.offset == first_end
    assert s.final_offset == s.n and not s.complete
    assert s.hold_time == 0 and s.correction_time == pytest.approx((s.n - first_end) / FS)


def test_an_absolute_threshold_the_low_passed_speed_never_reaches():
    """A short burst that crosses 0.03 m/s, smoothed by the 5 Hz onset filter to below it: the
    onset is where the speed itself crosses, not the target's appearance."""
    v = np.concatenate([np.zeros(400), np.full(12, 0.05), np.zeros(400)])
    s = segment_reach(v, FS, abs_threshold=0.03, onset_fc=5.0, target_on=100)
    assert s.onset == 400 and s.reaction_time == pytest.approx(0.3)


# ------------------------------------------------------------- onset robust to tremor (pos)

FS_ROBOT = 250.0
START = np.array([0.0, 0.35])
TARGET = START + 0.14 * np.array([np.cos(0.6), np.sin(0.6)])


def mj_reach(t, t0: float, dur: float, start=START, target=TARGET) -> np.ndarray:
    """Minimum-jerk positions (N, 2) from ``start`` at ``t0`` to ``target`` at ``t0 + dur``."""
    tau = np.clip((t - t0) / dur, 0.0, 1.0)[:, None]
    return start + (target - start) * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)


def tremor(t, amp: float, freq: float, angle: float, phase: float) -> np.ndarray:
    """A linear sinusoidal tremor of displacement amplitude ``amp`` [m], on from t = 0."""
    return (
        amp
        * np.sin(2 * np.pi * freq * t + phase)[:, None]
        * np.array([np.cos(angle), np.sin(angle)])
    )


def speed_of(pos, fs=FS_ROBOT) -> np.ndarray:
    from rehabdata.analysis import metrics as m

    return m.speed(m.velocity(pos, fs))


def seg_pos(pos, target_on=0, fs=FS_ROBOT, **kw):
    from rehabdata.analysis.segmentation import ONSET_FC

    return segment_reach(
        speed_of(pos, fs),
        fs,
        target_on=target_on,
        pos=pos,
        start=START,
        target=TARGET,
        onset_fc=ONSET_FC,
        **kw,
    )


# 5 Hz pathological tremor of 0.9 mm displacement = 0.028 m/s peak speed (what the simulator's
# moderate preset, 0.8 N at 5 Hz, shows before the reach), above the 10 % threshold (0.026 m/s
# for 0.14 m in 1 s); and a 9 Hz physiological-like 0.3 mm tremor. Slower oscillations (2-3 Hz)
# of the same speed pass the 5 Hz filter and shift the onset by up to ~60-130 ms
# (docs/metrics.md): the filter cannot tell them from the reach's own acceleration.
TREMORS = [(0.9e-3, 5.0), (3e-4, 9.0)]


@pytest.mark.parametrize("amp,freq", TREMORS)
@pytest.mark.parametrize("angle", [0.0, 0.6, np.pi / 2, 2.0])
@pytest.mark.parametrize("phase", [0.0, 1.3, 2.9])
def test_onset_with_tremor_within_30_ms(amp, freq, angle, phase):
    t0, dur, on_s = 0.5, 1.0, 0.1
    t = np.arange(int(2.5 * FS_ROBOT)) / FS_ROBOT
    rng = np.random.default_rng(int(freq * 100 + angle * 10 + phase))
    clean = mj_reach(t, t0, dur)
    pos = clean + tremor(t, amp, freq, angle, phase) + rng.normal(0, 2e-5, clean.shape)
    truth = t0 + tau10() * dur  # the 10 %-of-peak crossing of the tremor-free reach
    s = seg_pos(pos, target_on=int(on_s * FS_ROBOT))
    assert s.onset_rule == "start_zone"
    assert s.reaction_time == pytest.approx(truth - on_s, abs=0.030)
    # the tremor-free path reads the same onset within a sample or two
    s0 = seg_pos(clean, target_on=int(on_s * FS_ROBOT))
    assert s0.reaction_time == pytest.approx(truth - on_s, abs=0.012)
    # and the movement's end is still found by the metric (10 Hz) speed
    assert s.moved and s.offset / FS_ROBOT > t0 + 0.5 * dur


def test_speed_only_rule_is_fooled_by_the_tremor_and_the_start_zone_is_not():
    t = np.arange(int(2.5 * FS_ROBOT)) / FS_ROBOT
    pos = mj_reach(t, 0.5, 1.0) + tremor(t, 1.2e-3, 5.0, np.pi / 2, 0.0)
    v = speed_of(pos)
    old = segment_reach(v, FS_ROBOT)
    assert old.reaction_time < 0.1  # 0.035 m/s of tremor crosses the threshold at once
    new = seg_pos(pos)
    assert new.reaction_time == pytest.approx(0.5 + tau10(), abs=0.030)
    assert new.onset_threshold == pytest.approx(0.1 * 0.14 * 1.875, rel=0.1)


@pytest.mark.parametrize("amp,freq", [(0.0, 5.0), *TREMORS])
def test_early_start_with_positions_still_reads_negative(amp, freq):
    # the reach starts at 0.2 s, the target appears at 0.5 s (mid-acceleration)
    t0, dur, on_s = 0.2, 1.0, 0.5
    t = np.arange(int(2.2 * FS_ROBOT)) / FS_ROBOT
    pos = mj_reach(t, t0, dur) + tremor(t, amp, freq, 1.0, 0.4)
    s = seg_pos(pos, target_on=int(on_s * FS_ROBOT))
    truth = t0 + tau10() * dur - on_s  # -0.173 s
    assert s.reaction_time < 0
    assert s.reaction_time == pytest.approx(truth, abs=0.030)


def test_absolute_threshold_with_positions():
    t = np.arange(int(2.5 * FS_ROBOT)) / FS_ROBOT
    pos = mj_reach(t, 0.5, 1.0) + tremor(t, 0.9e-3, 5.0, 0.3, 0.0)
    s = seg_pos(pos, abs_threshold=0.03)
    tc = brentq(lambda x: 0.14 * (30 * x**4 - 60 * x**3 + 30 * x**2) - 0.03, 1e-6, 0.5)
    assert s.onset_threshold == 0.03 and s.threshold == 0.03
    assert s.reaction_time == pytest.approx(0.5 + tc, abs=0.030)


@pytest.mark.parametrize(
    "what",
    ["still", "noise", "tremor", "drift"],
)
def test_a_hand_that_never_goes_the_start_zone_size_made_no_reach(what):
    """Held still (encoder quantisation), with 0.3 mm of sensor noise, a 2 mm 6 Hz tremor
    (0.075 m/s peak speed, above any relative threshold) or a 10 mm drift, all under the
    14 mm start zone: no movement, not an onset in the noise."""
    t = np.arange(int(3.0 * FS_ROBOT)) / FS_ROBOT
    rng = np.random.default_rng(7)
    pos = np.tile(START, (t.size, 1))
    if what == "still":
        pos = np.round(pos / 5e-5) * 5e-5  # one count of a fine encoder: constant
        pos[::97] += 5e-5
    elif what == "noise":
        pos = pos + rng.normal(0, 3e-4, pos.shape)
    elif what == "tremor":
        pos = pos + tremor(t, 2e-3, 6.0, 0.4, 0.0)
    else:
        pos = pos + np.outer(np.clip(t - 1.0, 0, 1), (TARGET - START) / 0.14 * 0.010)
    s = seg_pos(pos, target_on=25)
    assert not s.moved and s.onset_rule == "in_zone"
    assert np.isnan(s.reaction_time) and np.isnan(s.movement_time)
    # while the speed-only rule, without positions, finds an "onset" in it
    assert segment_reach(speed_of(pos), FS_ROBOT, target_on=25).moved
    # the same hand going 15 mm (past the zone, toward the target) moved
    reach = pos + np.outer(np.clip(t - 1.0, 0, 1), (TARGET - START) / 0.14 * 0.015)
    assert seg_pos(reach, target_on=25).moved


def test_start_zone_fallbacks():
    t = np.arange(int(2.0 * FS_ROBOT)) / FS_ROBOT
    # the wrong way: the hand leaves the zone (14 mm) but never toward the target, the
    # speed-only rule applies
    away = START - (mj_reach(t, 0.4, 1.0) - START) * 0.3  # 42 mm back from the start
    s = seg_pos(away)
    assert s.onset_rule == "speed" and s.moved
    assert s.reaction_time == pytest.approx(0.4 + tau10(), abs=0.030)
    # an explicit zone, radial (no target): 5 mm
    pos = mj_reach(t, 0.4, 1.0)
    s = segment_reach(speed_of(pos), FS_ROBOT, pos=pos, start_zone=0.005)
    assert s.onset_rule == "start_zone"
    assert s.reaction_time == pytest.approx(0.4 + tau10(), abs=0.012)
    # no target and no zone: no direction to measure, the speed-only rule
    assert segment_reach(speed_of(pos), FS_ROBOT, pos=pos).onset_rule == "speed"
    # positions holding NaN: the speed-only rule
    bad = pos.copy()
    bad[10] = np.nan
    assert segment_reach(speed_of(pos), FS_ROBOT, pos=bad, target=TARGET).onset_rule == "speed"
    with pytest.raises(MetricError):
        segment_reach(speed_of(pos), FS_ROBOT, pos=pos[:-1])


def test_trial_metrics_reaction_time_is_robust_to_tremor():
    from rehabdata.analysis.scores import trial_metrics

    t = np.arange(int(2.5 * FS_ROBOT)) / FS_ROBOT
    clean = mj_reach(t, 0.5, 1.0)
    pos = clean + tremor(t, 0.9e-3, 5.0, 2.0, 0.7)
    rt = trial_metrics(t, pos, TARGET, start=START, fs=FS_ROBOT)["reaction_time"]
    rt0 = trial_metrics(t, clean, TARGET, start=START, fs=FS_ROBOT)["reaction_time"]
    assert rt == pytest.approx(0.5 + tau10(), abs=0.030)
    assert rt0 == pytest.approx(0.5 + tau10(), abs=0.012)


def _reach_path(angle: float, fs: float = 250.0, tremor_m: float = 0.0, creep: float = 0.0):
    """0.3 s still, a 0.9 s minimum-jerk reach of 0.14 m at ``angle``, then 1.2 s at the target
    (with a 5 Hz tremor of ``tremor_m`` across the reach, or creeping on at ``creep`` m/s);
    positions and their speed."""
    t = np.arange(0, 2.4, 1 / fs)
    s = np.clip((t - 0.3) / 0.9, 0, 1)
    d = 0.14 * (10 * s**3 - 15 * s**4 + 6 * s**5) + creep * np.clip(t - 1.2, 0, None)
    u = np.array([math.cos(angle), math.sin(angle)])
    pos = d[:, None] * u + tremor_m * np.sin(2 * np.pi * 5 * t)[:, None] * np.array([-u[1], u[0]])
    v = np.linalg.norm(np.gradient(pos, 1 / fs, axis=0), axis=1)
    return pos, v


def test_the_rest_rule_is_the_same_in_every_direction():
    """The hand's extent is the diagonal of the box its path fills: a reach at 45 degrees was
    at rest 4 samples early with each coordinate's range alone."""
    offsets = set()
    for deg in (0, 30, 45, 90, 135, 200):
        a = math.radians(deg)
        pos, v = _reach_path(a)
        seg = segment_reach(v, 250.0, pos=pos, target=0.14 * np.array([math.cos(a), math.sin(a)]))
        offsets.add((seg.onset, seg.offset, seg.final_offset))
    assert len(offsets) == 1, offsets


def test_a_tremor_at_the_target_is_a_hold_not_movement():
    """The speed rule alone never found the hand at rest: a 5 Hz, 1 mm tremor keeps its speed
    above 10 % of the peak, and the movement ran on through the hold."""
    target = np.array([0.14, 0.0])
    pos, v = _reach_path(0.0)
    still = segment_reach(v, 250.0, pos=pos, target=target)
    pos, v = _reach_path(0.0, tremor_m=0.001)
    blind = segment_reach(v, 250.0)  # the speed rule alone: no 100 ms below the threshold
    assert blind.final_offset == len(v) and not blind.complete
    shaky = segment_reach(v, 250.0, pos=pos, target=target)
    assert shaky.complete and shaky.hold_time > 1.0
    assert abs(shaky.final_offset - still.final_offset) <= 0.05 * 250


def test_a_hand_still_creeping_at_the_end_is_not_at_rest():
    """At the trial's end the window is cut: its limit is for the samples really in it, not
    the whole window's (a hand creeping at 1.25 x the threshold read as at rest there)."""
    target = np.array([0.14, 0.0])
    pos, v = _reach_path(0.0)
    creep = 1.25 * 0.1 * v.max()
    pos, v = _reach_path(0.0, creep=creep)
    seg = segment_reach(v, 250.0, pos=pos, target=target)
    assert seg.final_offset == len(v) and not seg.complete
