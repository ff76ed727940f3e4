"""Phase lock of the deadline grid to the board's stream: the shift arithmetic on synthetic
streams, and the loop on a board that streams at a known phase."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from rehabdata import phaselock
from rehabdata.config import Config
from rehabdata.drivers.protocol import State
from rehabdata.loop import ControllerOutput, ControlLoop
from rehabdata.phaselock import (
    JITTER_QUANTILE,
    MARGIN_EXTRA_NS,
    MARGIN_MAX_FRACTION,
    MARGIN_MIN_NS,
    PhaseLock,
)
from rehabdata.ring import LoopShm

P = 4_000_000  # 250 Hz
US = 1000


def _feed(lock: PhaseLock, t0: int, phase_ns: int, latency, k0: int = 0) -> int:
    """States sent at board times k * P (us), arriving at host t0 + k P + phase + latency[k];
    returns the host time of the last arrival."""
    arrival = 0
    for k in range(k0, k0 + lock.size):
        arrival = t0 + k * P + phase_ns + int(latency[k - k0])
        lock.observe(arrival, k * (P // US), k)
    return arrival


def _lead_after(t_next: int, t0: int, phase_ns: int, lat_min: int) -> int:
    """Lead of the deadline ``t_next`` over the earliest arrival of the last state before it."""
    return (t_next - (t0 + phase_ns + lat_min)) % P


def _margin(lat: np.ndarray) -> int:
    """The margin the lock should pick for these latencies (its jitter rule, written out)."""
    delays = np.sort(lat.astype(np.int64) - int(lat.min()))
    jitter = int(delays[int(JITTER_QUANTILE * (len(delays) - 1))])
    return max(2 * jitter + MARGIN_EXTRA_NS, MARGIN_MIN_NS)


@pytest.mark.parametrize("phase_us", [-150, -60, 0, 10, 60, 400, 1500, 2500, 3990])
def test_a_stream_next_to_the_deadlines_moves_them_later(phase_us):
    """Arrivals ``phase_us`` after the host's deadlines (negative: before), 30-90 us of
    latency: the grid shifts later exactly when the earliest arrival leads the deadline by
    less than 0.75 margins, to a lead of 1.5 margins; otherwise it stays."""
    rng = np.random.default_rng(abs(phase_us) + 1)
    lock = PhaseLock(P, window=60)
    t0 = 10_000 * P  # the host grid: deadlines at t0 + k P
    lat = rng.uniform(30 * US, 90 * US, lock.size)
    last = _feed(lock, t0, phase_us * US, lat)
    t_next = t0 + (lock.size + 1) * P  # the loop's next deadline, after the window
    assert lock.ready
    d = lock.shift(t_next)
    assert not lock.ready  # the next window starts
    recent = lat[lock.size // 2 :]  # the lock looks at the window's recent half
    margin = _margin(recent)
    assert lock.margin_ns == margin
    lead = _lead_after(t_next, t0, phase_us * US, int(recent.min()))
    assert lock.lead_ns == lead
    if lead >= 0.75 * margin:
        assert d == 0
    else:
        assert d > 0  # later, never earlier
        assert _lead_after(t_next + d, t0, phase_us * US, int(recent.min())) == int(1.5 * margin)
        # the latest arrivals (the jitter above the earliest) are in before the deadline
        assert lead + d - (lat.max() - lat.min()) > 0
    assert last < t_next + d
    # the same stream on the (shifted) grid: no further shift
    _feed(lock, t0, phase_us * US, lat, k0=lock.size)
    assert lock.shift(t_next + d + lock.size * P) == 0
    assert lock.summary()["shifts"] == (1 if d else 0)


def test_a_stream_already_a_margin_ahead_is_left_alone():
    lock = PhaseLock(P, window=40)
    t0 = 50 * P
    _feed(lock, t0, -800 * US, np.full(lock.size, 40 * US))  # arrives 760 us before each deadline
    t_next = t0 + (lock.size + 1) * P
    assert lock.shift(t_next) == 0
    assert lock.lead_ns == 760 * US and lock.margin_ns == MARGIN_MIN_NS


def test_clear_of_tells_arrivals_well_before_the_last_stretch():
    """``clear_of(guard)``: the arrivals after the last check (and its shift), less their
    margin, lead the deadlines by at least ``guard``; never before a check, nor after a
    window that gave no estimate."""
    lock = PhaseLock(P, window=40)
    t0 = 50 * P
    n = lock.size
    assert not lock.clear_of(0)  # no window yet
    lat = np.full(n, 20 * US)
    _feed(lock, t0, -3300 * US, lat)  # 3.28 ms before each deadline
    t_next = t0 + (n + 1) * P
    assert lock.shift(t_next) == 0
    assert not lock.clear_of(0)  # one window: not known to hold still yet
    _feed(lock, t0, -3300 * US, lat, k0=n)
    assert lock.shift(t_next + n * P) == 0
    assert lock.lead_after_ns == 3280 * US and lock.margin_ns == MARGIN_MIN_NS
    assert lock.clear_of(3080 * US) and not lock.clear_of(3081 * US)
    # the stream moved 3.2 ms later between two windows: not clear
    _feed(lock, t0, -100 * US, lat, k0=2 * n)
    lock.shift(t_next + 2 * n * P)
    assert not lock.clear_of(0)
    # 20 us before the deadlines: shifted to a lead of 1.5 margins, which is what counts
    lock = PhaseLock(P, window=40)
    _feed(lock, t0, -40 * US, lat)
    d = lock.shift(t_next)
    _feed(lock, t0, -40 * US, lat, k0=n)  # the same stream, on the shifted grid
    assert lock.shift(t_next + d + n * P) == 0
    assert lock.lead_after_ns == int(1.5 * MARGIN_MIN_NS)
    assert lock.clear_of(int(0.5 * MARGIN_MIN_NS)) and not lock.clear_of(MARGIN_MIN_NS)
    # a window with a board clock running off the host's gives no estimate: not clear
    for k in range(n):
        lock.observe(int(t_next + k * P * 0.995), k * (P // US), k)
    assert lock.shift(t_next + n * P) == 0 and lock.drifting == 1
    assert not lock.clear_of(0)


def test_the_loops_own_floor_raises_the_margin():
    lock = PhaseLock(P, window=40)
    t0 = 50 * P
    _feed(lock, t0, -40 * US, np.full(lock.size, 20 * US))  # 20 us before each deadline
    t_next = t0 + (lock.size + 1) * P
    d = lock.shift(t_next, min_margin_ns=700 * US)
    assert lock.margin_ns == 700 * US
    assert _lead_after(t_next + d, t0, -40 * US, 20 * US) == 1050 * US


def test_a_stream_at_another_rate_is_not_locked_to():
    lock = PhaseLock(P, window=40)  # the loop at 250 Hz, the board streams at 1 kHz
    for j in range(lock.size):  # the loop reads every fourth state, the newest at its tick
        lock.observe(7 * P + j * P + 30 * US, j * (P // US), 4 * j)
    assert lock.shift(7 * P + 50 * P) == 0
    assert not lock.locked and not lock.ready
    lock.observe(0, 0, 0)
    assert not lock.ready  # for good


def test_a_board_clock_half_a_percent_off_is_not_acted_on():
    """The board's clock 0.5 % fast against the host's (its states say 4 ms apart, they come
    3.98 ms apart): the phase turns through more than a period in a window, no lead means
    anything, and the lock shifts nothing; a crystal's 50 ppm it follows."""
    for ppm, acted in ((-5000, False), (50, True)):
        lock = PhaseLock(P, window=250)
        pb = P * (1 + ppm * 1e-6)  # the board's period on the host clock
        for k in range(lock.size):  # arriving 120 us before the host's deadlines, at first
            lock.observe(int(9 * P - 120 * US + k * pb), k * (P // US), k)
        d = lock.shift(9 * P + (lock.size + 1) * P)
        assert lock.locked  # its own period is the loop's
        assert (lock.drifting == 0) is acted
        assert (d > 0) is acted  # 50 ppm: still next to the deadline, so it shifts


def test_missed_states_do_not_look_like_another_rate():
    """Half the states missed (the loop read every other one): the board's period is still
    the loop's, told by the sequence numbers, and the lock acts."""
    lock = PhaseLock(P, window=40)
    t0 = 50 * P
    for j in range(lock.size):
        k = 2 * j + (j % 3 == 0)  # gaps of one and two states
        lock.observe(t0 + k * P - 20 * US, k * (P // US), k)
    t_next = t0 + (2 * lock.size + 3) * P
    assert lock.shift(t_next) > 0
    assert lock.locked and lock.lead_ns == 20 * US


def test_a_board_that_restarts_its_clock_starts_the_window_again():
    lock = PhaseLock(P, window=40)
    t0 = 50 * P
    for k in range(30):  # before the reset: board time k * P, arriving 760 us before deadlines
        lock.observe(t0 + k * P - 760 * US, k * (P // US), k)
    for k in range(lock.size):  # after: board time from 0 again, arriving 50 us before them
        lock.observe(t0 + (30 + k) * P - 50 * US, k * (P // US), k)
    assert lock.ready
    t_next = t0 + (30 + lock.size + 1) * P
    d = lock.shift(t_next)
    # the shift is the one the stream after the reset needs, not a mix of the two clocks
    assert lock.lead_ns == 50 * US
    assert _lead_after(t_next + d, t0, -50 * US, 0) == int(1.5 * MARGIN_MIN_NS)


def test_states_the_tick_reads_itself_mean_the_arrivals_straddle_the_deadline():
    """Arrivals read at the tick look just after the deadline (their read time): with 30 % of
    the states found by the tick's own read the grid shifts later past them; the same read
    times from the spin do not shift it."""
    for at_tick in (False, True):
        lock = PhaseLock(P, window=60)
        t0 = 50 * P
        for k in range(lock.size):
            lock.observe(t0 + k * P + 20 * US, k * (P // US), k, at_tick=at_tick and k % 3 == 0)
        t_next = t0 + (lock.size + 1) * P
        d = lock.shift(t_next)
        assert lock.lead_ns == P - 20 * US
        if not at_tick:
            assert d == 0
        else:
            assert d == int(1.5 * MARGIN_MIN_NS) + 20 * US  # the read arrivals 1.5 margins ahead
            # the next window, read in the spin at the new phase: no further shift
            for k in range(lock.size, 2 * lock.size):
                lock.observe(t0 + d + k * P - 300 * US, k * (P // US), k)
            assert lock.shift(t_next + d + lock.size * P) == 0


def test_tick_reads_of_arrivals_well_clear_of_the_deadline_do_not_shift():
    """Arrivals 2 ms before the deadline, a third of them found by the tick's own read (the
    loop was held up past them): the read times contradict the arrivals, and a shift (nearly a
    period later) would only drop a tick. Arrivals 20 us after the deadline, read the same
    way, are a straddle: those shift (the test above)."""
    lock = PhaseLock(P, window=60)
    t0 = 50 * P
    for k in range(lock.size):
        lock.observe(t0 + k * P - 2000 * US, k * (P // US), k, at_tick=k % 3 == 0)
    assert lock.shift(t0 + (lock.size + 1) * P) == 0
    assert lock.lead_ns == 2000 * US and lock.shifts == 0 and lock.lead_after_ns == -1


def test_no_hunting_at_1khz_with_a_wide_floor():
    """1 kHz, the loop's floor at half a period, states read early in the spin (760 us before
    the deadline) window after window: never a shift (the target of a shift stays out of the
    zone where arrivals could straddle the deadline)."""
    p1k = 1_000_000
    lock = PhaseLock(p1k, window=100)
    t0 = 1000 * p1k
    rng = np.random.default_rng(3)
    for w in range(5):
        for k in range(w * lock.size, (w + 1) * lock.size):
            lock.observe(t0 + k * p1k - 760 * US + int(rng.uniform(0, 40 * US)), k * 1000, k)
        assert lock.shift(t0 + ((w + 1) * lock.size + 1) * p1k, min_margin_ns=500 * US) == 0
    assert lock.margin_ns == int(MARGIN_MAX_FRACTION * p1k) and lock.shifts == 0


# --- the loop on a board streaming at a known phase -----------------------------------------
LEARN_TICKS = 90


def _grid_phase(reads: list[int], p: int) -> int:
    """The time of the loop's read in its ticks, modulo the period ``p``: the middle of the
    densest quarter of the reads' phases (a circular shortest quarter). A host stall only delays
    reads, and a skipped deadline moves the phase by a whole period; a median of the phases
    moved by stalls in a few of the ticks put the stream a hundred microseconds off the reads."""
    ph = sorted(t % p for t in reads)
    n, h = len(ph), len(ph) // 4
    ring = ph + [x + p for x in ph]
    j = min(range(n), key=lambda i: ring[i + h] - ring[i])
    return reads[0] - reads[0] % p + ring[j + h // 2]


class StreamBoard:
    """A board that sends a state every ``period_ns`` by its own clock: state ``k`` arrives at
    ``t0 + phase_ns + k period + jitter_k`` (``jitter_k`` in ``[0, jitter_ns)``, fixed per
    ``k``). ``t0`` is the loop's grid as this board sees it: the usual time of the loop's
    read (:func:`_grid_phase`) in its ticks 10 to 89 (the board sends nothing before), less
    ``k`` periods. With ``phase_ns`` minus half ``jitter_ns`` the arrivals straddle the loop's
    reads."""

    def __init__(
        self, period_ns: int, phase_ns: int, jitter_ns: int, late_every: int = 0, late_ns: int = 0
    ) -> None:
        self.period_ns, self.phase_ns, self.jitter_ns = period_ns, phase_ns, jitter_ns
        self.late_every, self.late_ns = late_every, late_ns  # every n-th state comes late
        self.t0: int | None = None
        self._reads: list[int] = []
        self.port_read_ns: list[int] = []  # when the tick itself read the port (stream running)
        self._state: State | None = None
        self.faults = 0
        self.last_sent = (0, False, 0.0, 0.0)

    def arrival(self, k: int) -> int:
        assert self.t0 is not None
        jitter = (k * 7919) % 97 * self.jitter_ns // 97
        if self.late_every and k % self.late_every == 0:
            jitter += self.late_ns
        return self.t0 + self.phase_ns + k * self.period_ns + jitter

    def open(self) -> dict:
        return {}

    def zero(self) -> tuple[float, float]:
        return (0.0, 0.0)

    def receive(self) -> bool:
        if self.t0 is None:
            return False
        now = time.monotonic_ns()
        k = (now - self.t0 - self.phase_ns) // self.period_ns
        if k >= 0 and self.arrival(k) > now:
            k -= 1
        if k < 0 or (self._state is not None and self._state.seq == k):
            return False
        self._state = State(seq=k, board_time_us=k * self.period_ns // 1000, rx_ns=now)
        return True

    def latest(self, read: bool = True) -> State | None:
        if self.t0 is None:  # one call a tick: learn the loop's grid from ticks 10-89
            self._reads.append(time.monotonic_ns())
            if len(self._reads) == LEARN_TICKS:
                p = self.period_ns
                self.t0 = _grid_phase(self._reads[10:], p) + LEARN_TICKS * p
        elif read:
            self.port_read_ns.append(time.monotonic_ns())
            self.receive()
        return self._state

    def joint_angles(self, s: State) -> tuple[float, float]:
        return (1.0, 2.0)

    def send_torque(self, tau, enable: bool = True) -> int:
        self.last_sent = (self.last_sent[0] + 1, enable, float(tau[0]), float(tau[1]))
        return 0

    def close(self) -> None:
        pass


def _run_loop(board: StreamBoard, seconds: float, **control):
    """The in-process loop (hold controller, no zeroing) over ``board`` with these control
    settings; returns its result, frames and events."""
    c = Config()
    cfg = dataclasses.replace(c, control=dataclasses.replace(c.control, **control))
    shm = LoopShm.create(4096)
    try:
        res = ControlLoop(cfg, board, shm=shm, seconds=seconds, zero=False).run()
        frames = shm.frames.read()
        events = shm.events.pop_json()
    finally:
        shm.close()
        shm.unlink()
    assert res.error == "", res.error
    return res, frames, events


#: a tick of the hold controller takes 50-600 us, even on a slow host; one that took longer
#: was frozen by the host, maybe between its start and its read of the board
HELD_UP_US = 1000.0


def _held_up(frames: np.ndarray) -> np.ndarray:
    """For each tick, whether the host held it up: it started late (the overrun flag), or it
    took longer than :data:`HELD_UP_US`. When such a tick read its state says nothing of the
    loop's grid (the board's arrivals are computed: a stall does not delay them)."""
    return (frames["overrun"] != 0) | (frames["compute_us"] > HELD_UP_US)


#: runs of :func:`_run_stream` before a host that holds up most ticks skips the test
STREAM_TRIES = 3


#: share of a run's ticks the host held up (:func:`_held_up`) from which a run with too few
#: ticks left to judge is the host's doing (a `make test` run: 92 of 356 left to judge)
HOST_SPOILED = 0.3


def _too_few(frames: np.ndarray, n: int, least: int, what: str) -> None:
    """None when the host held up :data:`HOST_SPOILED` of the run's ticks (the run says nothing
    of the loop: run again); else too few ticks to judge is the loop's doing, and fails."""
    share = float(np.mean(_held_up(frames))) if len(frames) else 0.0
    if share >= HOST_SPOILED:
        return None
    raise AssertionError(
        f"{n} ticks to judge ({what}), not more than {least}, with the host holding up only "
        f"{share:.0%} of the run's ticks: the loop's doing, not the host's"
    )


def _judgeable(run):
    """``run()`` until it returns what it measured, not None (too few ticks left to judge, with
    the host holding up much of the run: :func:`_too_few`): such a run says nothing of the
    loop, and after :data:`STREAM_TRIES` of them the test is skipped, saying so. Too few ticks
    with the host not to blame fails at once."""
    for _ in range(STREAM_TRIES):
        out = run()
        if out is not None:
            return out
    pytest.skip(f"the host held up most ticks in {STREAM_TRIES} runs: nothing to judge")


def _run_stream(lock: bool, seconds: float = 3.0):
    """:func:`_stream_once` until it has more than 200 ticks to judge (:func:`_judgeable`)."""
    return _judgeable(lambda: _stream_once(lock, seconds))


def _stream_once(lock: bool, seconds: float):
    """The loop over a stream arriving from 100 us before to 100 us after the loop's read in
    each tick; the ticks after the lock's shift (without it: after the first second) are
    looked at, but not those the host held up, nor the ticks after them. None when no more
    than 200 are left and the host is to blame (:func:`_too_few`)."""
    board = StreamBoard(P, -100 * US, 200 * US)
    res, frames, events = _run_loop(board, seconds, phase_lock=lock)
    shifts = [e for e in events if e["message"].startswith("deadlines shifted")]
    start = shifts[-1]["tick"] + 2 if shifts else 250
    after = frames[frames["tick"] >= start]
    held = _held_up(after)
    # ticks that found no new state (the same board time as the tick before), but not after a
    # tick the host held up: held past the next arrival, it took the next period's state
    same = np.diff(after["board_time_us"].astype(np.int64)) == 0
    judged = ~held[:-1] & ~held[1:]
    n = int(np.count_nonzero(judged))
    if n <= 200:
        return _too_few(frames, n, 200, f"of {len(after)} after the last shift, at tick {start}")
    missed = int(np.count_nonzero(same & judged))
    # how long before each tick its state arrived; not in held-up ticks
    k = after["board_time_us"].astype(np.int64) * 1000 // P
    lead = after["t_ns"].astype(np.int64) - np.array([board.arrival(int(i)) for i in k])
    return res, shifts, missed, lead[~held], n


@pytest.mark.timeout(60)
def test_the_loop_shifts_its_deadlines_later_onto_the_stream():
    # 5 s: room for the windows a host stall spoils (the lock acts on none of them)
    res, shifts, missed, lead, n = _run_stream(lock=True, seconds=5.0)
    pl = res.phase_lock
    # one shift; or two, when the next window's jitter (a slow host's wake-ups) widened the
    # margin past the lead the first gave: later both times, never back, never hunting
    assert pl["locked"] and pl["shifts"] == len(shifts) in (1, 2), shifts
    total = sum(e["data"]["shift_us"] for e in shifts)
    assert all(e["data"]["shift_us"] > 0 for e in shifts) and total < 0.75 * P / US
    assert missed == 0
    # each state in a margin before its tick (the jitter of the loop's wake-up aside)
    assert np.percentile(lead, 1) > 0.5 * pl["margin_us"] * US
    assert np.median(lead) < 0.75 * P


@pytest.mark.timeout(60)
def test_without_the_lock_the_ticks_straddling_the_stream_miss_states():
    res, shifts, missed, lead, n = _run_stream(lock=False)
    assert res.phase_lock == {} and shifts == []
    assert missed > 0.2 * n  # about half the states come just after their tick


@pytest.mark.timeout(60)
def test_a_state_read_at_the_first_poll_does_not_hide_the_next():
    """A short spin (1 ms at 250 Hz: its first poll is in the period's second half), states
    arriving 50 us before each deadline (where the spin no longer polls: the tick reads them),
    and every fifth one 150 us late, during the sleep after the tick. The first poll of the
    next spin reads that late state; the tick must still read the port, or it would miss the
    state of its own period, and from then on every tick would use one a period old."""

    def once():
        board = StreamBoard(P, -50 * US, 0, late_every=5, late_ns=150 * US)
        _, frames, _ = _run_loop(board, 3.0, phase_lock=False, spin_us=1000.0)
        f = frames[frames["board_time_us"] > 0][50:]
        k = f["board_time_us"].astype(np.int64) * 1000 // P
        age = f["t_ns"].astype(np.int64) - np.array([board.arrival(int(i)) for i in k])
        # each on-time state is used first at its own tick, 50 us after it came (plus the
        # wake-up); (the tick whose state comes late uses the one before once more). Not
        # judged: the ticks the host held up
        first = np.r_[True, np.diff(k) != 0]
        on_time = first & (k % 5 != 0) & ~_held_up(f)
        if on_time.sum() <= 200:
            return _too_few(f, int(on_time.sum()), 200, "states first used at their own tick")
        return age, on_time

    age, on_time = _judgeable(once)
    assert np.median(age[on_time]) < P // 4
    assert np.mean(age[on_time] < P // 2) > 0.95


@pytest.mark.timeout(120)  # (up to STREAM_TRIES runs)
def test_with_the_arrivals_clear_of_the_deadline_the_tick_does_not_read_again(monkeypatch):
    """States arriving 3.3 ms before each deadline (0.7 ms after the tick before: the
    emulator's phase here), the spin reads each; once the lock has checked two windows that
    agree, the tick no longer reads the port (a system call, 20-30 us on a slow host), and it
    still finds a new state every period. Without the lock it reads it every tick. Judged in
    the last 1.5 s, and not in the ticks the host held up (a tick that wakes up too late to
    poll reads the port). The lock's windows are 0.4 s of states here: only the states of
    ticks that started on time after a spin that polled feed it (its window of 1 s took 1.2 to
    over 5 s of ticks on a slow host, and two windows of 0.4 s once took over 3.5 s)."""
    monkeypatch.setattr(phaselock, "WINDOW_S", 0.4)

    def once(lock: bool, seconds: float):
        board = StreamBoard(P, -3300 * US, 100 * US)
        res, frames, _ = _run_loop(board, seconds, phase_lock=lock)
        f = frames[frames["board_time_us"] > 0]
        n = len(f)
        assert n > 500
        same = np.diff(f["board_time_us"].astype(np.int64)) == 0
        assert int(np.count_nonzero(same & (f["overrun"][:-1] == 0))) <= 0.01 * n
        t = f["t_ns"].astype(np.int64)
        # the tick of each port read: the last to start before it
        read_at = np.searchsorted(t, np.array(board.port_read_ns, np.int64), side="right") - 1
        read = np.zeros(n, bool)
        read[read_at[read_at >= 0]] = True
        judged = (t >= t[-1] - 1_500_000_000) & ~_held_up(f)
        m, r = int(judged.sum()), int(np.count_nonzero(read & judged))
        return (res, m, r) if m > 150 else _too_few(f, m, 150, "in the last 1.5 s")

    for lock, seconds in ((True, 7.0), (False, 3.0)):
        res, m, r = _judgeable(lambda: once(lock, seconds))  # noqa: B023 - called at once
        if lock:  # (a tick that woke up too late to poll still reads: 2-12 % on a slow host)
            assert res.phase_lock["shifts"] == 0
            assert r < 0.3 * m, (r, m, res.phase_lock)
        else:  # (but for a tick that woke up in the second half of the spin: it got its state)
            assert r >= 0.95 * m, (r, m)


class StallingController:
    """Holds the loop up for ``stall_ns`` every ``every`` ticks (as a host stall does)."""

    def __init__(self, every: int, stall_ns: int) -> None:
        self.every, self.stall_ns, self.n = every, stall_ns, 0
        self.out = ControllerOutput()

    def step(self, state, dt: float) -> ControllerOutput:
        self.n += 1
        if self.n % self.every == 0:
            end = time.monotonic_ns() + self.stall_ns
            while time.monotonic_ns() < end:
                pass
        return self.out


@pytest.mark.timeout(60)
def test_states_read_late_in_held_up_ticks_do_not_move_the_grid():
    """States arriving 3.3 ms before each deadline, and the loop held up 6 ms every tenth
    tick: the tick after each hold-up is late and finds a state that came while it was held,
    by its own read. That says when the loop ran, not when the state came: the lock must not
    take it for a stream straddling the deadline (25 such reads a window, twice the straddle
    rule's) and shift."""
    board = StreamBoard(P, -3300 * US, 100 * US)
    c = Config()
    cfg = dataclasses.replace(c, control=dataclasses.replace(c.control, phase_lock=True))
    shm = LoopShm.create(4096)
    try:
        res = ControlLoop(
            cfg, board, shm=shm, seconds=4.0, zero=False,
            controller=StallingController(10, 6_000_000),
        ).run()  # fmt: skip
    finally:
        shm.close()
        shm.unlink()
    assert res.error == "", res.error
    assert res.overruns >= 50  # the hold-ups happened
    assert res.phase_lock["shifts"] == 0, res.phase_lock


def _serve_late_runs() -> dict:
    """(hold-ups, skipped deadlines, flagged ticks) of 4 s at 250 Hz held up every tenth tick,
    by (hold-up ms, control.serve_late)."""
    c = Config()
    got = {}
    for stall_ms, serve_late in ((4.5, 0.5), (6.5, 0.5), (4.5, 0.0)):
        control = dataclasses.replace(c.control, phase_lock=False, serve_late=serve_late)
        cfg = dataclasses.replace(c, control=control)
        shm = LoopShm.create(4096)
        ctl = StallingController(10, int(stall_ms * 1e6))
        try:
            res = ControlLoop(
                cfg, StreamBoard(P, -2000 * US, 100 * US), shm=shm, seconds=4.0, zero=False,
                controller=ctl,
            ).run()  # fmt: skip
            f = shm.frames.read()
        finally:
            shm.close()
            shm.unlink()
        assert res.error == "", res.error
        held = ctl.n // ctl.every
        got[stall_ms, serve_late] = held, res.skipped_deadlines, int(np.count_nonzero(f["overrun"]))
    return got


@pytest.mark.timeout(120)  # (up to STREAM_TRIES runs)
def test_a_tick_that_ends_a_little_past_the_next_deadline_does_not_cost_that_deadline():
    """Held up 4.5 ms every tenth tick at 250 Hz, a tick ends about 0.6 ms past the next
    deadline. That deadline is served late (the tick is flagged), not skipped: skipping it
    would lose a tick of the rate for a delay of a seventh of a period. A hold-up of 6.5 ms
    (2.6 ms past, more than half a period) still skips it, so there is never a burst, and so
    does every overrun with ``control.serve_late`` 0."""
    for _ in range(STREAM_TRIES):  # a host that holds up most ticks (400 flagged in 4 s, seen
        got = _serve_late_runs()  # in a `make test` run) spoils a run: a few goes, the last judged
        held, skipped, flagged = got[4.5, 0.5]
        if skipped <= got[4.5, 0.0][1] - held // 2:
            break
    held, skipped, flagged = got[4.5, 0.5]
    # every hold-up skips its next deadline with serve_late 0; host stalls (about 8 a second
    # on a bad day, up to 7 ms) skip some in both runs: judged against that run
    assert held >= 80 and flagged >= held - 1, got  # (the last hold-up may end the run)
    assert skipped <= got[4.5, 0.0][1] - held // 2, got
    for key in ((6.5, 0.5), (4.5, 0.0)):  # further behind, or control.serve_late 0: skipped
        held, skipped, flagged = got[key]
        assert held >= 80 and skipped >= held - 2, got  # (a last hold-up may end the run)


@pytest.mark.timeout(60)
def test_long_ticks_back_to_back_still_skip_every_other_deadline():
    """Every tick held up 4.2 ms at 250 Hz: serving each passed deadline late would run the
    ticks back to back with no rest (SCHED_FIFO throttling would then freeze the loop). A tick
    that was itself served late skips the next passed deadline, so at least every other one
    is skipped and the loop sleeps between."""
    c = Config()
    cfg = dataclasses.replace(c, control=dataclasses.replace(c.control, phase_lock=False))
    shm = LoopShm.create(4096)
    ctl = StallingController(1, 4_200_000)
    try:
        res = ControlLoop(
            cfg, StreamBoard(P, -2000 * US, 100 * US), shm=shm, seconds=2.0, zero=False,
            controller=ctl,
        ).run()  # fmt: skip
    finally:
        shm.close()
        shm.unlink()
    assert res.error == "", res.error
    assert ctl.n >= 100 and res.skipped_deadlines >= 0.45 * ctl.n, (ctl.n, res.skipped_deadlines)
