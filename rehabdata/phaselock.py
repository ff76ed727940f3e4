"""Lock the control loop's deadline grid to the phase of the board's state stream.

The board streams a state every period by its own clock; the loop ticks on absolute deadlines
of the host clock. Where a deadline falls relative to the stream is chance: when states arrive
within their jitter of the deadlines, some ticks find no new state and the next finds two (the
estimator then extrapolates, and runs its full filter on the doubled period), and when they
arrive just after the deadlines every tick uses a state one period old. Fieldbus masters solve
this by shifting their cycle against the devices' clock (EtherCAT's distributed clocks "shift
time"); the loop does the same, in software, from the states' own timestamps:

* each new state gives ``o = rx_ns - 1000 * board_time_us``, the host time it was taken in
  minus the board time it was sent at: a constant clock offset plus the transport latency and
  the delay until the loop read it. Over the recent half of a window of states
  (:data:`WINDOW_S`) the smallest ``o`` is the offset plus the least latency; the spread above
  it (its :data:`JITTER_QUANTILE` quantile) is the jitter;
* the next state then arrives at ``1000 * board_time_us + o_min`` plus up to that jitter, one
  board period after the last;
* the deadline should follow the arrival by a margin of twice the jitter plus
  :data:`MARGIN_EXTRA_NS` (at least :data:`MARGIN_MIN_NS`, at most
  :data:`MARGIN_MAX_FRACTION` of a period). When the lead of the deadline over the arrival
  falls below 0.75 margin, the grid shifts later, once, to a lead of 1.5 margins (at most
  :data:`TARGET_MAX_FRACTION` of a period). The grid stays absolute (``t_next += period``)
  between shifts.
* the loop reads the port every 100 us while it spins, but not in the last stretch before the
  deadline, and not during its tick: a state is read after it arrived, sometimes much after.
  A state the tick's own read finds arrived in that last stretch or just after the deadline:
  when 5 % of a window's states (3 at least) are found so, the arrivals straddle the
  deadline, and the grid shifts too, by the same rule from the read times (which puts those
  arrivals at 1.5 margins or more). Missing states alone do not shift it: a board's own late
  states miss 1-3 % of ticks here wherever the deadlines are.

It never shifts earlier: a state that arrives long before the deadline is older when used
(up to a period), but it is there, and every shift costs its size in the run's rate. A
shift is therefore small (the lead was below the margin) and rare: at the start when the
stream's phase fell next to the deadlines, and when the phase drifts there again.

A board whose stream period differs from the loop's by more than :data:`PERIOD_TOLERANCE`
(streaming at another rate: board time per sequence number) is not locked to. A crystal's
drift against the host clock (tens of ppm: a period in a minute or two) moves the phase slowly;
each window re-checks it. A clock further off (an MCU's RC oscillator, 1 %) turns the phase
faster than a window can follow: a window whose arrival offset moved more than
:data:`DRIFT_MAX_NS` between its halves is not acted on. Each shift costs
its size in the run's rate error (a 0.5 ms shift in 60 s: 0.0008 %).
"""

from __future__ import annotations

#: the deadline's margin over the expected arrival: twice the jitter plus this much...
MARGIN_EXTRA_NS = 100_000
#: ... and at least this much (at most MARGIN_MAX_FRACTION of a period)
MARGIN_MIN_NS = 200_000
#: the margin never exceeds this fraction of the period: a shift's target (1.5 margins, at most
#: TARGET_MAX_FRACTION) then stays clear of the zone just after the last deadline, where
#: arrivals may straddle it (a margin wide), so that a shift cannot call for the next one
MARGIN_MAX_FRACTION = 0.4
TARGET_MAX_FRACTION = 0.6
#: the board's stream period (median over the window) must be the loop's within this fraction:
#: 200 ppm, 0.2 ms of phase drift over a one-second window at most (a crystal: tens of ppm)
PERIOD_TOLERANCE = 2e-4
#: length of the window of states one check looks at [s]
WINDOW_S = 1.0
#: a window whose arrival offset moved more than this between its halves is not acted on
DRIFT_MAX_NS = 100_000
#: the quantile of the arrival delays taken for the jitter (a few states a second held up by a
#: host stall must not move the grid)
JITTER_QUANTILE = 0.95


class PhaseLock:
    """Deadline shifts that keep the board's states arriving a margin before the deadlines.

    ``observe(rx_ns, board_time_us, seq)`` takes each new state (three list stores); once a
    window is full, ``ready`` is true and :meth:`shift` (called while the loop waits, not in the
    tick) returns the nanoseconds to move the next deadline later by (0: keep it) and starts
    the next window. ``lead_ns``, ``margin_ns``, ``jitter_ns`` describe the last check.
    """

    def __init__(self, period_ns: int, window: int | None = None) -> None:
        self.period_ns = int(period_ns)
        n = window if window is not None else round(WINDOW_S * 1e9 / self.period_ns)
        self.size = max(8, int(n))
        self._off = [0] * self.size
        self._bt = [0] * self.size
        self._seq = [0] * self.size
        self.n = 0
        self.tick_reads = 0  # states of this window read by the tick itself, not the spin
        self.shifts = 0
        self.shifted_ns = 0  # the sum of the shifts: what they cost the run's rate
        self.lead_ns = self.margin_ns = self.jitter_ns = -1
        #: the lead the deadlines have over the arrivals after the last check's shift (-1: the
        #: last window gave no estimate)
        self.lead_after_ns = -1
        self._o_min_before: int | None = None  # the last window's earliest offset
        self.locked = True  # False once the stream turned out to run at another period
        self.drifting = 0  # windows not acted on: the board's clock ran off the host's

    @property
    def ready(self) -> bool:
        return self.n >= self.size and self.locked

    def observe(self, rx_ns: int, board_time_us: int, seq: int, at_tick: bool = False) -> None:
        """One new state: the host time it was read, its board time and sequence number, and
        whether the tick's own read found it (it arrived in the last stretch before the
        deadline, where the spin no longer polls, or just after)."""
        i = self.n
        if i and board_time_us < self._bt[i - 1]:  # the board restarted its clock: start over
            i = 0
            self.tick_reads = 0
        if i < self.size:
            if at_tick:
                self.tick_reads += 1
            self._off[i] = rx_ns - board_time_us * 1000
            self._bt[i] = board_time_us
            self._seq[i] = seq
            self.n = i + 1

    def summary(self) -> dict[str, float | int | bool]:
        return {
            "locked": self.locked,
            "drifting_windows": self.drifting,
            "shifts": self.shifts,
            "shifted_us": self.shifted_ns * 1e-3,
            "lead_us": self.lead_ns * 1e-3,
            "margin_us": self.margin_ns * 1e-3,
            "jitter_us": self.jitter_ns * 1e-3,
        }

    def clear_of(self, guard_ns: int) -> bool:
        """True when the last window put the arrivals, their margin included, more than
        ``guard_ns`` before the deadlines: a period's state is then in, and read by the loop's
        polls, before the last stretch in which it stops polling (``guard_ns``), and the tick
        need not read the port again. (A state later than its margin, rare, is read a
        period late, as one arriving in that stretch always is.) Only when that window's
        earliest arrival offset is the one before's, within :data:`DRIFT_MAX_NS`: a stream
        that moved next to the deadlines is read late, at the spin's first poll, and its read
        times alone would look clear."""
        a = self.lead_after_ns
        return a >= 0 and a - self.margin_ns >= guard_ns

    def shift(self, t_next: int, min_margin_ns: int = 0) -> int:
        """How far to move the deadline ``t_next`` (host ns) later so that the board's next
        state arrives a margin before it; 0 when it already does.

        ``min_margin_ns``: the loop's own floor, the stretch before the deadline in which it no
        longer polls the port (a state arriving there is read by the tick, so its arrival
        time would look late)."""
        n, self.n = self.n, 0
        tick_reads, self.tick_reads = self.tick_reads, 0
        self.lead_after_ns = -1
        if n < 2:
            return 0
        period = self.period_ns
        bt, sq = self._bt[:n], self._seq[:n]
        # the board's period: board time per sequence number between states read one after
        # the other (a state the loop did not see in between counts in both)
        steps = []
        for i in range(1, n):
            ds = (sq[i] - sq[i - 1]) & 0xFFFFFFFF
            if 0 < ds < 1000 and bt[i] > bt[i - 1]:
                steps.append((bt[i] - bt[i - 1]) / ds)
        if not steps:
            return 0
        steps.sort()
        board_period = steps[len(steps) // 2] * 1000
        if abs(board_period - period) > PERIOD_TOLERANCE * period:
            self.locked = False  # another rate: arrivals have no fixed phase to the grid
            return 0
        # offset and jitter from the window's second half, the recent arrivals. A board clock
        # that runs at another rate than the host's moves the offset across the window: by
        # more than DRIFT_MAX_NS between the halves, the phase turns too fast to lock to (a
        # crystal's 50 ppm move it 25 us in half a second)
        off = sorted(self._off[n // 2 : n])
        o_min = off[0]
        if abs(o_min - min(self._off[: n // 2])) > DRIFT_MAX_NS:
            self.drifting += 1
            return 0
        jitter = off[int(JITTER_QUANTILE * (len(off) - 1))] - o_min
        # the stream moved since the last window (or this is the first): its states may now be
        # read late, at the spin's first poll, and look early; not clear until it holds still
        steady = self._o_min_before is not None and abs(o_min - self._o_min_before) <= DRIFT_MAX_NS
        self._o_min_before = o_min
        margin = min(
            max(2 * jitter + MARGIN_EXTRA_NS, MARGIN_MIN_NS, min_margin_ns),
            int(MARGIN_MAX_FRACTION * period),
        )
        arrival = bt[-1] * 1000 + o_min  # the last state's earliest arrival; then every period
        lead = (t_next - arrival) % period
        self.lead_ns, self.margin_ns, self.jitter_ns = lead, margin, jitter
        # the arrivals are read, not seen: one read by the tick itself arrived in the last
        # stretch before the deadline or just after it, and its read time says no more than
        # that. When many are, the arrivals straddle the deadline: ticks miss states.
        straddle = tick_reads >= max(3, n // 20)
        if lead >= 0.75 * margin and not straddle:
            self.lead_after_ns = lead if steady else -1
            return 0  # the state is in by the deadline (however early: no shift for that)
        # later, never earlier: to a lead of 1.5 margins over the (earliest read) arrival
        target = min(int(1.5 * margin), int(TARGET_MAX_FRACTION * period))
        if target <= lead < period - margin:
            # the tick's reads say the arrivals straddle the deadline, their earliest times say
            # they come well clear of it on both sides: the reads were late (the loop was not
            # running); a shift, nearly a period later, would only drop a tick
            return 0  # (lead_after_ns stays -1: no estimate)
        d = (target - lead) % period  # (a lead near a period: arrivals just after the deadline)
        self.lead_after_ns = (lead + d) % period if steady else -1
        if d == 0:
            return 0
        self.shifts += 1
        self.shifted_ns += d
        return d
