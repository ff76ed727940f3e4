"""Segmentation against profiles whose phase boundaries are known analytically."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rehabdata.analysis.metrics import MetricError
from rehabdata.analysis.segmentation import segment_reach
from scipy.optimize import brentq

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
