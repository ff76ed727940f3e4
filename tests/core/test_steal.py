"""rt.StealMeter: the host's share of the CPUs (steal time, proc(5)), and how the loop kept
time in the intervals the host took none of its CPU."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from rehabdata import rt

STAT = """\
cpu  400 10 200 5000 30 0 7 90 11 0
cpu0 150 5 100 2600 10 0 3 40 5 0
cpu1 250 5 100 2400 20 0 4 50 6 0
intr 12345 0 0 1
ctxt 999
btime 1700000000
cpu2 garbage here
"""


def test_cpu_times_reads_steal_and_total_of_each_cpu_leaving_guest_time_out(tmp_path):
    p = tmp_path / "stat"
    p.write_text(STAT, encoding="ascii")
    t = rt.cpu_times(str(p))
    # total: user + nice + system + idle + iowait + irq + softirq + steal (guest is in user)
    assert t["cpu"] == (90, 400 + 10 + 200 + 5000 + 30 + 0 + 7 + 90)
    assert t["cpu0"] == (40, 150 + 5 + 100 + 2600 + 10 + 3 + 40)
    assert t["cpu1"] == (50, 250 + 5 + 100 + 2400 + 20 + 4 + 50)
    assert "cpu2" not in t and "intr" not in t  # a line not in that form, and not a CPU
    assert rt.cpu_times(str(tmp_path / "missing")) == {}


def test_steal_pct_is_the_share_of_the_time_between_two_readings():
    a = {"cpu": (100, 10_000), "cpu1": (40, 5_000)}
    b = {"cpu": (160, 12_000), "cpu1": (40, 6_000)}
    assert rt.steal_pct(a, b) == pytest.approx(100.0 * 60 / 2000)
    assert rt.steal_pct(a, b, 1) == 0.0
    assert rt.steal_pct(a, b, 3) is None  # no such CPU
    assert rt.steal_pct(a, a) is None  # no time passed
    assert rt.steal_pct({}, b) is None


@pytest.mark.skipif(not os.path.exists(rt.PROC_STAT), reason="needs /proc/stat")
def test_cpu_times_of_this_machine_count_on():
    a = rt.cpu_times()
    t = time.monotonic() + 0.1
    while time.monotonic() < t:
        pass
    b = rt.cpu_times()
    assert "cpu" in a and any(k.startswith("cpu") and k != "cpu" for k in a)
    assert b["cpu"][1] > a["cpu"][1] and b["cpu"][0] >= a["cpu"][0]
    s = rt.steal_pct(a, b)
    assert s is not None and 0.0 <= s <= 100.0


def test_figures_split_the_missed_deadlines_and_compute_by_intervals_with_and_without_steal():
    rate = 100.0
    n = 400  # 4 s of ticks at 100 Hz, readings each second
    t0 = 1_000_000_000
    t = t0 + np.arange(n, dtype=np.int64) * 10_000_000
    period = np.full(n, 10_000.0)
    late = np.zeros(n, np.uint8)
    compute = np.where(np.arange(n) < 200, 50.0, 80.0)  # s 0-1: 50 us, s 2-3: 80 us
    late[[10, 20]] = 1  # second 0: no steal
    late[[250, 260, 270]] = 1  # second 2: steal
    period[350] = 30_000.0  # second 3 (no steal): two deadlines skipped before tick 350
    late[350] = 1
    fr = np.zeros(n, dtype=[("t_ns", "i8"), ("overrun", "u1"), ("period_us", "f4"),
                            ("compute_us", "f4")])  # fmt: skip
    fr["t_ns"], fr["overrun"], fr["period_us"], fr["compute_us"] = t, late, period, compute
    steals = [0, 0, 0, 5, 5]  # loop CPU 1's steal at each reading: only second 2 has any
    m = rt.StealMeter()
    for k, s in enumerate(steals):
        times = {"cpu": (2 * s, 200 * k), "cpu0": (s, 100 * k), "cpu1": (s, 100 * k)}
        m.samples.append((t0 + k * 1_000_000_000, times))
    f = m.figures(fr, rate, 1)
    assert f["intervals"] == 4 and f["intervals_with_steal"] == 1
    assert f["steal_pct"] == pytest.approx(100.0 * 10 / 800)
    assert f["steal_pct_loop_cpu"] == pytest.approx(100.0 * 5 / 400)
    # without steal: seconds 0, 1, 3: 300 ticks + 2 skipped deadlines, 3 late + 2 skipped
    assert f["missed_deadline_pct_no_steal"] == pytest.approx(100.0 * 5 / 302)
    assert f["missed_deadline_pct_with_steal"] == pytest.approx(100.0 * 3 / 100)
    assert f["tick_compute_median_us_no_steal"] == pytest.approx(50.0)  # 200 of 50, 100 of 80
    assert f["tick_compute_median_us_with_steal"] == pytest.approx(80.0)
    # readings around no tick (the loop's start-up, its end) are no interval of it
    late_start = t >= t0 + 1_000_000_000
    f1 = m.figures(fr[late_start], rate, 1)
    assert f1["intervals"] == 3 and f1["intervals_with_steal"] == 1
    assert f1["missed_deadline_pct_no_steal"] == pytest.approx(100.0 * 3 / 202)
    # no loop CPU: all CPUs decide
    g = m.figures(fr, rate, None)
    assert g["steal_pct_loop_cpu"] is None and g["intervals_with_steal"] == 1
    # fewer than two readings: nothing to tell
    one = rt.StealMeter()
    one.samples = m.samples[:1]
    h = one.figures(fr, rate, 1)
    assert h["steal_pct"] is None and h["intervals"] == 0
    assert h["missed_deadline_pct_no_steal"] is None
    # no frames (a loop that never ticked): the steal only
    e = m.figures(np.zeros(0), rate, 1)
    assert e["steal_pct"] == f["steal_pct"] and e["intervals"] == 0
