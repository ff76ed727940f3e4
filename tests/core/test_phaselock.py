"""Phase lock of the deadline grid to the board's stream: the shift arithmetic on synthetic
streams, and the loop on a board that streams at a known phase."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from rehabdata.config import Config
from rehabdata.drivers.protocol import State
from rehabdata.loop import ControlLoop
from rehabdata.phaselock import MARGIN_EXTRA_NS, MARGIN_MIN_NS, PhaseLock
from rehabdata.ring import LoopShm

P = 4_000_000  # 250 Hz
US = 1000


def _feed(lock: PhaseLock, t0: int, phase_ns: int, latency, k0: int = 0) -> int:
    """States sent at board times k * P (us), arriving at host t0 + k P + phase + latency[k];
    returns the host time of the last arrival."""
    arrival = 0
    for k in range(k0, k0 + lock.size):
        arrival = t0 + k * P + phase_ns + int(latency[k - k0])
        lock.observe(arrival, k * (P // US))
    return arrival


def _lead_after(t_next: int, t0: int, phase_ns: int, lat_min: int) -> int:
    """Lead of the deadline ``t_next`` over the earliest arrival of the last state before it."""
    return (t_next - (t0 + phase_ns + lat_min)) % P


@pytest.mark.parametrize("phase_us", [10, 400, 1500, 2500, 3990])
def test_a_shift_puts_the_arrivals_a_margin_before_the_deadlines(phase_us):
    rng = np.random.default_rng(phase_us)
    lock = PhaseLock(P, window=60)
    t0 = 10_000 * P  # the host grid: deadlines at t0 + k P
    lat = rng.uniform(30 * US, 90 * US, lock.size)  # transport latency, jitter 60 us
    last = _feed(lock, t0, phase_us * US, lat)
    t_next = t0 + (lock.size + 1) * P  # the loop's next deadline, after the window
    now = t_next - P + 150 * US  # the tick just ended
    assert lock.ready
    d = lock.shift(t_next, now)
    assert not lock.ready  # the next window starts
    jitter = int(np.percentile(lat - lat.min(), 95))
    margin = max(2 * jitter + MARGIN_EXTRA_NS, MARGIN_MIN_NS)
    lead = _lead_after(t_next + d, t0, phase_us * US, int(lat.min()))
    assert 0.75 * margin - 2 * US <= lead <= margin + P // 4 + 2 * US
    assert -P // 2 < d <= P // 2  # at most half a period either way
    assert t_next + d >= now + P // 4  # never a deadline too soon to make
    assert last < t_next + d
    # a second window of the same stream on the shifted grid: no further shift
    _feed(lock, t0, phase_us * US, lat, k0=lock.size)
    assert lock.shift(t_next + d + lock.size * P, now + lock.size * P) == 0
    assert lock.summary()["shifts"] == (1 if d else 0)


def test_a_stream_already_a_margin_ahead_is_left_alone():
    lock = PhaseLock(P, window=40)
    t0 = 50 * P
    _feed(lock, t0, -800 * US, np.full(lock.size, 40 * US))  # arrives 760 us before each deadline
    t_next = t0 + (lock.size + 1) * P
    assert lock.shift(t_next, t_next - P + 100 * US) == 0
    assert lock.lead_ns == 760 * US and lock.margin_ns == MARGIN_MIN_NS


def test_the_loops_own_floor_raises_the_margin():
    lock = PhaseLock(P, window=40)
    t0 = 50 * P
    _feed(lock, t0, 5 * US, np.full(lock.size, 20 * US))
    t_next = t0 + (lock.size + 1) * P
    d = lock.shift(t_next, t_next - P + 100 * US, min_margin_ns=700 * US)
    assert lock.margin_ns == 700 * US
    assert _lead_after(t_next + d, t0, 5 * US, 20 * US) == 700 * US


def test_a_stream_at_another_rate_is_not_locked_to():
    lock = PhaseLock(P, window=40)  # the loop at 250 Hz, the board streams at 1 kHz
    for k in range(lock.size):
        lock.observe(7 * P + k * 1_000_000 + 30 * US, k * 1000)
    assert lock.shift(7 * P + 50 * P, 7 * P + 49 * P) == 0
    assert not lock.locked and not lock.ready
    lock.observe(0, 0)
    assert not lock.ready  # for good


def test_a_board_that_restarts_its_clock_starts_the_window_again():
    lock = PhaseLock(P, window=40)
    t0 = 50 * P
    for k in range(30):  # before the reset: board time k * P, arriving 760 us before deadlines
        lock.observe(t0 + k * P - 760 * US, k * (P // US))
    for k in range(lock.size):  # after: board time from 0 again, arriving 50 us after them
        lock.observe(t0 + (30 + k) * P + 50 * US, k * (P // US))
    assert lock.ready
    t_next = t0 + (30 + lock.size + 1) * P
    d = lock.shift(t_next, t_next - P + 100 * US)
    # the shift is the one the stream after the reset needs, not a mix of the two clocks
    assert lock.lead_ns == P - 50 * US
    assert _lead_after(t_next + d, t0, 50 * US, 0) == MARGIN_MIN_NS


# --- the loop on a board streaming at a known phase -----------------------------------------
class StreamBoard:
    """A board that sends a state every ``period_ns`` by its own clock, the first ``phase_ns``
    after the loop's first look (its first tick): the loop's deadlines and the arrivals are
    ``phase_ns`` apart, give or take the loop's own microseconds."""

    def __init__(self, period_ns: int, phase_ns: int) -> None:
        self.period_ns, self.phase_ns = period_ns, phase_ns
        self.t0: int | None = None
        self._state: State | None = None
        self.faults = 0
        self.last_sent = (0, False, 0.0, 0.0)

    def open(self) -> dict:
        return {}

    def zero(self) -> tuple[float, float]:
        return (0.0, 0.0)

    def receive(self) -> bool:
        now = time.monotonic_ns()
        if self.t0 is None:
            self.t0 = now
        k = (now - self.t0 - self.phase_ns) // self.period_ns
        if k < 0 or (self._state is not None and self._state.seq == k):
            return False
        self._state = State(seq=k, board_time_us=k * self.period_ns // 1000, rx_ns=now)
        return True

    def latest(self, read: bool = True) -> State | None:
        if read or self.t0 is None:
            self.receive()
        return self._state

    def joint_angles(self, s: State) -> tuple[float, float]:
        return (1.0, 2.0)

    def send_torque(self, tau, enable: bool = True) -> int:
        self.last_sent = (self.last_sent[0] + 1, enable, float(tau[0]), float(tau[1]))
        return 0

    def close(self) -> None:
        pass


def _run_stream(lock: bool, seconds: float = 1.5):
    c = Config()
    cfg = dataclasses.replace(c, control=dataclasses.replace(c.control, phase_lock=lock))
    board = StreamBoard(P, 30 * US)  # each state arrives just after a deadline
    shm = LoopShm.create(4096)
    try:
        loop = ControlLoop(cfg, board, shm=shm, seconds=seconds, zero=False)
        res = loop.run()
        frames = shm.frames.read()
    finally:
        shm.close()
        shm.unlink()
    assert res.error == "", res.error
    # the age of the state each tick used, from its nominal arrival
    arrival = board.t0 + board.phase_ns + frames["board_time_us"].astype(np.int64) * 1000
    age = frames["t_ns"].astype(np.int64) - arrival
    return res, age[len(age) // 2 :]  # the second half: after the lock's first window


@pytest.mark.timeout(60)
def test_the_loop_shifts_its_deadlines_onto_the_stream():
    res, age = _run_stream(lock=True)
    pl = res.phase_lock
    assert pl["locked"] and 1 <= pl["shifts"] <= 3
    # each state is used a margin after it arrived, not a period later
    assert np.median(age) < pl["margin_us"] * US + P // 4
    assert np.percentile(age, 90) < P // 2
    assert (age > 0).all()


@pytest.mark.timeout(60)
def test_without_the_lock_each_state_waits_almost_a_period():
    res, age = _run_stream(lock=False)
    assert res.phase_lock == {}
    assert np.median(age) > 0.9 * P
