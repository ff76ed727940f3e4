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
  the delay until the loop read it. Over a window of states the smallest ``o`` is the offset
  plus the least latency; the spread above it (its 95th percentile) is the jitter;
* the next state then arrives at ``1000 * board_time_us + o_min`` plus up to that jitter, one
  board period after the last;
* the deadline should follow the arrival by a margin of twice the jitter plus
  :data:`MARGIN_EXTRA_NS` (at least :data:`MARGIN_MIN_NS`, at most half a period). When the
  lead of the deadline over the arrival leaves ``[0.75 margin, margin + period / 4]``, the grid
  shifts once by the difference, at most half a period either way (never to a deadline less
  than a quarter period away). The grid stays absolute (``t_next += period``) between shifts.

A board whose stream period differs from the loop's by more than :data:`PERIOD_TOLERANCE`
(streaming at another rate) is not locked to. A crystal's drift against the host clock (tens
of ppm: a period in minutes) moves the phase slowly; each window re-checks it. Each shift costs
its size in the run's rate error (a 2 ms shift in 60 s: 0.003 %).
"""

from __future__ import annotations

#: the deadline's margin over the expected arrival: twice the jitter plus this much...
MARGIN_EXTRA_NS = 100_000
#: ... and at least this much (at most half a period)
MARGIN_MIN_NS = 200_000
#: the board's stream period (median over the window) must be the loop's within this fraction
PERIOD_TOLERANCE = 0.01
#: length of the window of states one check looks at [s]
WINDOW_S = 0.25


class PhaseLock:
    """Deadline shifts that keep the board's states arriving a margin before the deadlines.

    ``observe(rx_ns, board_time_us)`` takes each new state (cheap: two list stores); once a
    window is full, ``ready`` is true and :meth:`shift` (called while the loop waits, not in the
    tick) returns the nanoseconds to move the next deadline by (0: keep it) and starts the
    next window. ``lead_ns``, ``margin_ns``, ``jitter_ns`` describe the last check.
    """

    def __init__(self, period_ns: int, window: int | None = None) -> None:
        self.period_ns = int(period_ns)
        n = window if window is not None else round(WINDOW_S * 1e9 / self.period_ns)
        self.size = max(8, int(n))
        self._off = [0] * self.size
        self._bt = [0] * self.size
        self.n = 0
        self.shifts = 0
        self.shifted_ns = 0  # the sum of |shift|: what the shifts cost the run's rate
        self.lead_ns = self.margin_ns = self.jitter_ns = -1
        self.locked = True  # False once the stream turned out to run at another period

    @property
    def ready(self) -> bool:
        return self.n >= self.size and self.locked

    def observe(self, rx_ns: int, board_time_us: int) -> None:
        i = self.n
        if i and board_time_us < self._bt[i - 1]:  # the board restarted its clock: start over
            i = 0
        if i < self.size:
            self._off[i] = rx_ns - board_time_us * 1000
            self._bt[i] = board_time_us
            self.n = i + 1

    def summary(self) -> dict[str, float | int | bool]:
        return {
            "locked": self.locked,
            "shifts": self.shifts,
            "shifted_us": self.shifted_ns * 1e-3,
            "lead_us": self.lead_ns * 1e-3,
            "margin_us": self.margin_ns * 1e-3,
            "jitter_us": self.jitter_ns * 1e-3,
        }

    def shift(self, t_next: int, now: int, min_margin_ns: int = 0) -> int:
        """How far to move the deadline ``t_next`` (host ns; ``now`` is the time) so that the
        board's next state arrives a margin before it; 0 when it already does.

        ``min_margin_ns``: the loop's own floor, the stretch before the deadline in which it no
        longer polls the port (a state arriving there is read by the tick, so its arrival
        time would look late)."""
        n, self.n = self.n, 0
        if n < 2:
            return 0
        period = self.period_ns
        bt = self._bt[:n]
        steps = sorted(b - a for a, b in zip(bt, bt[1:], strict=False) if b > a)
        if not steps:
            return 0
        board_period = steps[len(steps) // 2] * 1000
        if abs(board_period - period) > PERIOD_TOLERANCE * period:
            self.locked = False  # another rate: arrivals have no fixed phase to the grid
            return 0
        off = sorted(self._off[:n])
        o_min = off[0]
        jitter = off[int(0.95 * (n - 1))] - o_min
        margin = min(max(2 * jitter + MARGIN_EXTRA_NS, MARGIN_MIN_NS, min_margin_ns), period // 2)
        arrival = bt[-1] * 1000 + o_min  # the last state's earliest arrival; then every period
        lead = (t_next - arrival) % period
        self.lead_ns, self.margin_ns, self.jitter_ns = lead, margin, jitter
        if 0.75 * margin <= lead <= margin + period // 4:
            return 0
        d = margin - lead
        if d > period // 2:
            d -= period
        elif d <= -(period // 2):
            d += period
        if t_next + d < now + period // 4:  # too soon to make it: the later choice
            d += period
        self.shifts += 1
        self.shifted_ns += abs(d)
        return d
