"""The real-time control loop, in its own process or in-process (docs/realtime.md).

Each tick: read the newest board state -> Kalman per joint (:mod:`rehabdata.estimation`) ->
handle kinematics -> ``controller.step(state, dt)`` -> ``limiter.apply(tau, state)`` -> ramp ->
``board.send_torque`` -> one frame into the shared-memory ring (:mod:`rehabdata.ring`).

Timing (wall clock): absolute deadlines on ``time.monotonic_ns`` (``t_next += period``); sleep
until ``spin_us`` before the deadline, then spin. The spin leaves at least a tenth of the period
(300 us at the least) to sleep, for the kernel's SCHED_FIFO throttling. A long spin is what
keeps the tick fast: a CPU that slept for milliseconds (on a VM: whose host ran something else)
computes the next tick about twice as slowly, from cold caches. The host takes the caches
even from a spinning CPU, within a millisecond: so at 250 Hz and slower, shortly before each
deadline, after its first poll, the spin runs the tick's code once more, on the last tick's
inputs, acting on nothing (:class:`TickWarmer`, ``control.warm``). A tick that
ends after the next deadline is an overrun: the loop resynchronises to the grid
``t0 + k period`` instead of catching up with a burst. The latest deadline passed is still
served, late, when less than ``control.serve_late`` of a period ago (0.5) and the tick that
overran was not itself served late; the older ones (and that one, otherwise) are skipped and
counted. Each frame
holds the measured period, the compute time and an overrun flag (the tick began more than
:data:`LATE_FRACTION` of a period after its deadline, or deadlines were skipped before it).

Virtual time (a lock-step emulator: each torque command advances physics one period): no
sleeping; the loop waits only for the board's next state, and the period it records is the
nominal one, so a virtual-time run is a perfect-timing recording made as fast as the machine
allows.

Start-up: handshake (``board.open``), zeroing (``board.zero``), a rest window with zero torque
in which the accelerometer bias is measured (:func:`rehabdata.estimation.rest_bias`), then a
linear torque ramp over ``control.ramp_s``, again from zero after a pause and from the tick a
fault clears (never before the rest window's end). A fault zeroes the torque while it lasts,
and the run goes on unless it lasts :data:`FAULT_TIMEOUT_S`. Shutdown on the stop or e-stop
flag, SIGTERM/SIGINT (process mode), ``seconds`` elapsed, ``output.done`` (end of plan), a
fault that lasted ``fault_timeout_s``, or an exception: torque is zeroed on every path.

Plug-ins: the controller and the limiter are built inside the loop's process from a
:data:`PluginSpec` (``"module:callable"`` plus keyword arguments, or a module-level callable),
called as ``factory(cfg, **kwargs)``. A controller is any object with ``step(state, dt)``
returning an object with (some of) the attributes of :class:`ControllerOutput`; optional
``set_params(dict)`` receives parameter messages from the command ring and ``command(dict)``
any other message. A limiter has ``apply(tau, state) -> (tau, flags)`` and optionally
``estop()``. Either may have ``warm``, the warming pass's call, which must change nothing:
``controller.warm(state)`` and ``limiter.warm(tau1, tau2, state)`` (the controller's last
torques, as floats).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import math
import multiprocessing as mp
import operator
import os
import signal
import struct
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rehabdata import rt
from rehabdata.config import Config
from rehabdata.errors import RehabError
from rehabdata.estimation import HandleKinematics, JointEstimator, rest_bias, rest_still
from rehabdata.phaselock import PhaseLock
from rehabdata.ring import (
    ESTOP,
    PAUSE,
    SIGNAL_REASON,
    STOP,
    LoopPhase,
    LoopShm,
    RtGranted,
    frame_struct,
)
from rehabdata.schema import EventKind, Fault, Safety

#: a tick that begins later than this fraction of the period after its deadline missed it
LATE_FRACTION = 0.10
#: the least of each period the loop leaves to sleep, whatever ``control.spin_us`` asks
MIN_IDLE_NS = 300_000
#: every tick sleeps at least this share of the period, however long it took (a run of long
#: ticks would otherwise spin the SCHED_FIFO budget away), waking this long before the deadline;
#: a deadline already passed (one served late) is not slept for
MIN_SLEEP_FRACTION, WAKE_MARGIN_NS = 0.08, 100_000
#: while spinning, the loop takes in board input this often, but not in the last stretch
#: before the deadline (a decode there could make the tick start late)
POLL_EVERY_NS, POLL_GUARD_NS, POLL_GUARD_MAX_NS = 100_000, 80_000, 400_000
#: the warming pass starts this long (twice the longest recent pass, within these bounds)
#: before the stretch without polls, and not at all once less than three quarters are left
WARM_GUARD_NS, WARM_GUARD_MAX_NS = 200_000, 1_000_000
#: the last touch (control.warm_touch) starts this long before the deadline (TickWarmer.
#: touch_lead, within these bounds), and runs a piece only if, at twice its recent longest
#: duration (first TOUCH_PIECE_FIRST_NS, never taken as less than TOUCH_PIECE_NS), it ends
#: TOUCH_STOP_NS before the deadline
TOUCH_LEAD_NS, TOUCH_LEAD_MAX_NS, TOUCH_STOP_NS = 120_000, 250_000, 10_000
TOUCH_PIECE_FIRST_NS, TOUCH_PIECE_NS = 20_000, 2_000
#: the warming pass runs only at periods this long or longer (250 Hz and slower): at 500 Hz
#: and 1 kHz it took 0-8 % off the median tick and made more ticks late (docs/realtime.md)
WARM_MIN_PERIOD_NS = 4_000_000
#: samples the estimator twin may fall behind by; beyond, the oldest are dropped (a loop with
#: no time to spare for many periods): the twin then runs off the real estimate for a while, and
#: takes the full filter's path back, as the real one does after a gap
WARM_MAX_PENDING = 8
#: rest window before torque ramps in (accelerometer bias measured here)
REST_S = 0.2
#: a fault that lasts this long (s) ends the run: time for a board to come back after its link
#: dropped (the driver reconnects by itself), not for a session at zero torque without end
FAULT_TIMEOUT_S = 30.0
#: with no new sample the estimate is extrapolated this far (s; three periods at the least) at
#: most, then held: a few missing samples are bridged; a lost link does not run the joint
#: angles away
MAX_AHEAD_S = 0.02

PluginSpec = tuple[str | Callable[..., Any], dict[str, Any]] | str | Callable[..., Any] | None


def _fault_name(faults: int) -> str:
    """Fault bits in words (``DISCONNECTED|STALE_STATE``)."""
    try:
        return Fault(faults).name or str(faults)
    except ValueError:
        return f"0x{faults:x}"


class LoopError(RehabError):
    """The control loop could not start or ended on a fault."""


# the flags the tick sets, as plain ints (an IntFlag `|` costs 1.8 us in a tight loop)
_CONTROLLER_EXCEPTION = int(Fault.CONTROLLER_EXCEPTION)
_ESTIMATE_OUT_OF_BOUNDS = int(Fault.ESTIMATE_OUT_OF_BOUNDS)
_RAMP = int(Safety.RAMP)
_TORQUE_LIMIT = int(Safety.TORQUE_LIMIT)
_ZERO_TORQUE = int(Safety.ZERO_TORQUE)


# --- what the controller sees and returns --------------------------------------------------------
def _filled(slot: str) -> property:
    """A LoopState array, filled from the tick's published estimate at its first read."""
    get = operator.attrgetter(slot)

    def read(self: LoopState) -> np.ndarray:
        if self._pending is not None:
            self._fill()
        return get(self)

    return property(read)


class LoopState:
    """The estimate handed to the controller and the limiter each tick (updated in place).

    Same attribute names as :class:`rehabdata.control.ControlState`: ``t`` (s since the loop
    started), ``q, qd, qdd, hand_pos, hand_vel, hand_acc, interaction_force`` ((2,) arrays),
    ``tick``, ``t_ns``; plus ``dt`` (the measured period), ``jacobian`` ((2, 2), ``p_dot = J
    q_dot``), ``faults`` (schema.Fault bits), ``paused``, ``fresh`` (a new board sample arrived),
    and ``kin``, the loop's :class:`rehabdata.estimation.HandleKinematics` evaluated at ``q``:
    the same numbers as plain floats (``kin.ok`` False where the estimate left the workspace).

    The loop hands its tick's estimate over as floats (:meth:`publish`); the arrays (the same
    objects throughout a run) are filled from them when a plug-in first reads one of them in
    that tick. The plan runner and the limiter read ``kin`` and never the arrays, so the tick
    does not pay for 16 NumPy item writes it has no reader for (docs/realtime.md).
    """

    __slots__ = (
        "t",
        "t_ns",
        "tick",
        "dt",
        "_q",
        "_qd",
        "_qdd",
        "_hand_pos",
        "_hand_vel",
        "_hand_acc",
        "interaction_force",
        "_jacobian",
        "faults",
        "paused",
        "fresh",
        "kin",
        "_pending",
    )

    def __init__(self) -> None:
        self.t, self.t_ns, self.tick, self.dt = 0.0, 0, 0, 0.0
        self._q, self._qd, self._qdd = np.zeros(2), np.zeros(2), np.zeros(2)
        self._hand_pos, self._hand_vel, self._hand_acc = np.zeros(2), np.zeros(2), np.zeros(2)
        self.interaction_force = np.zeros(2)
        self._jacobian = np.zeros((2, 2))
        self.faults, self.paused, self.fresh = 0, False, False
        self.kin: Any = None
        #: the joint estimate of :meth:`publish` not yet written into the arrays, or None
        self._pending: tuple[float, ...] | None = None

    def publish(self, q1: float, q2: float, w1: float, w2: float, a1: float, a2: float) -> None:
        """This tick's joint estimate; the handle's is ``kin``'s, updated at it. The arrays show
        them from the next read on (until the next :meth:`publish`)."""
        self._pending = (q1, q2, w1, w2, a1, a2)

    def _fill(self) -> None:
        v, self._pending = self._pending, None
        k = self.kin
        q, qd, qdd = self._q, self._qd, self._qdd
        q[0], q[1], qd[0], qd[1], qdd[0], qdd[1] = v
        p, pv, pa, j = self._hand_pos, self._hand_vel, self._hand_acc, self._jacobian
        p[0], p[1], pv[0], pv[1], pa[0], pa[1] = k.x, k.y, k.vx, k.vy, k.ax, k.ay
        j[0, 0], j[0, 1], j[1, 0], j[1, 1] = k.j00, k.j01, k.j10, k.j11

    q = _filled("_q")
    qd = _filled("_qd")
    qdd = _filled("_qdd")
    hand_pos = _filled("_hand_pos")
    hand_vel = _filled("_hand_vel")
    hand_acc = _filled("_hand_acc")
    jacobian = _filled("_jacobian")

    @property
    def time_ns(self) -> int:
        return self.t_ns


@dataclass
class ControllerOutput:
    """What a controller returns each tick (the loop reads these attributes, all optional)."""

    tau: Any = (0.0, 0.0)
    force: Any = (0.0, 0.0)
    target_pos: Any = (math.nan, math.nan)
    target_vel: Any = (0.0, 0.0)
    assist_level: int = 0
    stiffness: float = 0.0
    damping: float = 0.0
    exercise_id: int = 0
    trial_index: int = -1
    phase: int = 0
    flags: int = 0
    events: list[dict[str, Any]] = field(default_factory=list)
    screen: Any = None
    done: bool = False


class HoldController:
    """The default controller: zero torque (``mode="zero"``), or a soft joint-space hold of the
    pose at the first tick (``mode="hold"``, ``tau = -k (q - q0) - b qd``)."""

    def __init__(
        self, cfg: Config | None = None, mode: str = "zero", k: float = 2.0, b: float = 0.1
    ) -> None:
        if mode not in ("zero", "hold"):
            raise ValueError(f"HoldController mode must be 'zero' or 'hold', not {mode!r}")
        self.mode, self.k, self.b = mode, float(k), float(b)
        self.q0: tuple[float, float] | None = None
        self.out = ControllerOutput(tau=np.zeros(2))

    def step(self, state: Any, dt: float) -> ControllerOutput:
        tau = self.out.tau
        if self.mode == "zero":
            tau[0] = tau[1] = 0.0
            return self.out
        q, qd = state.q, state.qd
        if self.q0 is None:
            self.q0 = (float(q[0]), float(q[1]))
        tau[0] = -self.k * (q[0] - self.q0[0]) - self.b * qd[0]
        tau[1] = -self.k * (q[1] - self.q0[1]) - self.b * qd[1]
        return self.out


class FailingController:
    """Raises inside ``step`` after ``after`` ticks (for tests of the exit paths)."""

    def __init__(self, cfg: Config | None = None, after: int = 10, torque: float = 0.5) -> None:
        self.after, self.n = int(after), 0
        self.out = ControllerOutput(tau=np.array([torque, -torque]))

    def step(self, state: Any, dt: float) -> ControllerOutput:
        self.n += 1
        if self.n > self.after:
            raise RuntimeError(f"controller failed on purpose at step {self.n}")
        return self.out


class PassThroughLimiter:
    """A limiter that changes nothing (used when :mod:`rehabdata.safety` is unavailable)."""

    def __init__(self, cfg: Config | None = None) -> None:
        pass

    def apply(self, tau: Any, state: Any) -> tuple[Any, int]:
        return tau, 0


def resolve(spec: PluginSpec, default: PluginSpec) -> tuple[Callable[..., Any], dict[str, Any]]:
    """``"pkg.mod:name"`` / callable / ``(either, kwargs)`` -> (factory, kwargs)."""
    if spec is None:
        spec = default
    kwargs: dict[str, Any] = {}
    if isinstance(spec, tuple):
        spec, kwargs = spec
    if isinstance(spec, str):
        mod, _, name = spec.partition(":")
        if not name:
            raise LoopError(f"plug-in {spec!r} must look like 'package.module:callable'")
        try:
            obj = getattr(importlib.import_module(mod), name)
        except (ImportError, AttributeError) as e:
            raise LoopError(f"cannot load plug-in {spec!r}: {e}") from None
        return obj, dict(kwargs)
    if callable(spec):
        return spec, dict(kwargs)
    raise LoopError(f"not a plug-in spec: {spec!r}")


def default_limiter_spec() -> str:
    """The project's safety limiter when it is installed, else pass-through."""
    try:
        importlib.import_module("rehabdata.safety").SafetyLimiter  # noqa: B018
        return "rehabdata.safety:SafetyLimiter"
    except (ImportError, AttributeError):
        return "rehabdata.loop:PassThroughLimiter"


DEFAULT_CONTROLLER = "rehabdata.loop:HoldController"


# --- results ----------------------------------------------------------------------------------
@dataclass
class LoopResult:
    """How a run ended and its counters (timing figures come from the frames)."""

    ticks: int = 0
    reason: str = ""
    error: str = ""
    overruns: int = 0
    skipped_deadlines: int = 0
    missed_samples: int = 0
    #: deadline-grid shifts onto the board's stream (rehabdata.phaselock) and the last check
    phase_lock: dict[str, Any] = field(default_factory=dict)
    ring_overflows: int = 0
    faults_seen: int = 0
    rt: dict[str, Any] = field(default_factory=dict)
    sections: dict[str, Any] = field(default_factory=dict)
    estimator: dict[str, Any] = field(default_factory=dict)
    link: dict[str, Any] = field(default_factory=dict)
    final_torque: tuple[float, float] = (0.0, 0.0)
    #: warming passes run (control.warm), those that ran into the stretch before the deadline
    #: without polls (or past the deadline), and why warming stopped, if it did
    warm_passes: int = 0
    warm_late_passes: int = 0
    #: last touches run (control.warm_touch) and the pieces of them run, of five each
    warm_touches: int = 0
    warm_touch_pieces: int = 0
    warm_twin_dropped: int = 0
    warm_error: str = ""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class TickWarmer:
    """The warming pass: the tick's code once more, shortly before the deadline, on the last
    tick's inputs, acting on nothing. The host evicts the tick's code and data from the CPU's
    caches within a millisecond, even while the loop spins; a pass 0.3-1.4 ms before the deadline
    brings part of them back (docs/realtime.md). It takes no CPU time the spin would not burn
    anyway; it holds up the spin's polls while it runs.

    What it runs: a twin of the estimator (a copy made before the first tick, then reset,
    settled and fed every sample the real one takes, in order, a period or more later: it
    takes the same paths), a copy of the handle kinematics, the controller's and the limiter's
    ``warm`` hooks (which change nothing), the board's ``warm`` (the last command encoded
    again into the encoder's buffer, not sent) and the tick's frame list packed into a scratch
    buffer. Everything it needs is made here, before the first tick.

    The last touch (:meth:`touch`, ``control.warm_touch``) runs the same pieces once more, as
    late as leaves room for them, in the stretch before the deadline without polls: the pass
    leaves it the newest sample, so that it runs the estimator's step too."""

    def __init__(
        self,
        estimator: JointEstimator,
        hand: HandleKinematics,
        controller: Any,
        limiter: Any,
        board: Any,
        packer: struct.Struct,
        frame: list,
    ) -> None:
        self.est = copy.deepcopy(estimator)
        self.hand = copy.deepcopy(hand)
        self.controller = getattr(controller, "warm", None)
        self.limiter = getattr(limiter, "warm", None)
        self.board = getattr(board, "warm", None)
        self._pack, self._buf, self._frame = packer.pack_into, bytearray(packer.size), frame
        #: the samples the real estimator took, (dt, angle1, angle2, tan1, tan2), that the twin
        #: has not yet (normally one: a pass or :meth:`catch_up` takes them each period)
        self.pending: list[tuple[float, float, float, float, float]] = []
        self.passes = self.late_passes = 0
        self.touches = self.touch_pieces = 0
        self._pieces = (self._step, self._hand, self._law, self._limit, self._out)
        self._dur = [TOUCH_PIECE_FIRST_NS] * len(self._pieces)  # their decaying maxima, ns
        self.dropped = 0  # samples the twin never took (WARM_MAX_PENDING)

    def take(self, dt: float, angle1: float, angle2: float, tan1: float, tan2: float) -> None:
        """A sample the real estimator just took, for the twin (the oldest of
        :data:`WARM_MAX_PENDING` waiting is dropped)."""
        p = self.pending
        if len(p) >= WARM_MAX_PENDING:
            del p[0]
            self.dropped += 1
        p.append((dt, angle1, angle2, tan1, tan2))

    def catch_up(self, keep: int = 0) -> None:
        """The twin takes the samples pending, in order (all but the last ``keep``)."""
        p = self.pending
        if len(p) > keep:
            step = self.est.step
            n = len(p) - keep
            for s in p[:n]:
                step(s[0], s[1], s[2], s[3], s[4])
            del p[:n]

    def follow(self, method: str, *args: Any) -> None:
        """What the real estimator just did (``reset``, ``settle``), done to the twin, in order."""
        self.catch_up()
        getattr(self.est, method)(*args)

    def touch(self, state: Any, tau1: float, tau2: float, deadline_ns: int) -> int:
        """The pass once more, piece by piece (the sample the pass left for it, the twin
        kinematics, the law, the limiter, the encoder and frame), each only if it ends, at
        twice its recent duration, :data:`TOUCH_STOP_NS` before ``deadline_ns``: the last
        touch, in the stretch without polls. Returns the pieces run."""
        now = time.monotonic_ns
        dur = self._dur
        t = now()
        n = 0
        for piece in self._pieces:
            d = dur[n]
            if t + 2 * d + TOUCH_STOP_NS > deadline_ns:
                for i in range(n, len(dur)):  # (an estimate once high must come down)
                    dur[i] = max(dur[i] - dur[i] // 16, TOUCH_PIECE_NS)
                break
            piece(state, tau1, tau2)
            t2 = now()
            dur[n] = max(d - d // 16, t2 - t, TOUCH_PIECE_NS)
            t = t2
            n += 1
        self.touches += 1
        self.touch_pieces += n
        return n

    def touch_lead(self) -> int:
        """How long before the deadline the last touch should start: its pieces' recent
        durations, half as much again, and the stop margin."""
        return sum(self._dur) * 3 // 2 + TOUCH_STOP_NS

    def _step(self, state: Any, tau1: float, tau2: float) -> None:
        # the oldest sample only: after a stall many may wait, and the touch must stay short
        # (the next pass takes the rest)
        n = len(self.pending)
        if n:
            self.catch_up(n - 1)

    def _hand(self, state: Any, tau1: float, tau2: float) -> None:
        e = self.est
        self.hand.update(e.q1, e.q2, e.qd1, e.qd2, e.qdd1, e.qdd2)

    def _law(self, state: Any, tau1: float, tau2: float) -> None:
        if self.controller is not None:
            self.controller(state)

    def _limit(self, state: Any, tau1: float, tau2: float) -> None:
        if self.limiter is not None:
            self.limiter(tau1, tau2, state)

    def _out(self, state: Any, tau1: float, tau2: float) -> None:
        if self.board is not None:
            self.board()
        self._pack(self._buf, 0, *self._frame)

    def __call__(self, state: Any, tau1: float, tau2: float, keep: int = 0) -> None:
        """The pass; ``keep=1`` leaves the newest sample to the last touch (:meth:`touch`)."""
        self.catch_up(keep)
        self._hand(state, tau1, tau2)
        self._law(state, tau1, tau2)
        self._limit(state, tau1, tau2)
        self._out(state, tau1, tau2)
        self.passes += 1


def timing_summary(frames: np.ndarray, rate_hz: float, skipped: int = 0) -> dict[str, float]:
    """Timing figures of a run from its frames (``t_ns``, ``period_us``, ``compute_us``,
    ``overrun``): achieved rate over the whole run, period error percentiles, missed deadlines
    (late ticks plus skipped deadlines, as a percentage of deadlines) and compute time."""
    n = len(frames)
    if n < 3:
        return {"ticks": n}
    t = frames["t_ns"].astype(np.int64)
    span = (t[-1] - t[0]) * 1e-9
    achieved = (n - 1) / span if span > 0 else math.nan
    period = frames["period_us"][1:].astype(float)
    err_ms = np.abs(period - 1e6 / rate_hz) * 1e-3
    comp = frames["compute_us"].astype(float)
    late = int(np.count_nonzero(frames["overrun"]))
    return {
        "ticks": n,
        "rate_hz": float(rate_hz),
        "rate_hz_achieved": float(achieved),
        "rate_error_pct": float(abs(achieved - rate_hz) / rate_hz * 100.0),
        "period_error_median_ms": float(np.median(err_ms)),
        "period_error_p99_ms": float(np.percentile(err_ms, 99)),
        "period_error_max_ms": float(err_ms.max()),
        "missed_deadline_pct": float((late + skipped) / (n + skipped) * 100.0),
        "tick_compute_median_us": float(np.median(comp)),
        "tick_compute_p99_us": float(np.percentile(comp, 99)),
        "tick_compute_max_us": float(comp.max()),
    }


SECTIONS = ("read", "estimate", "controller", "limiter", "send", "frame", "post")


def section_summary(marks: np.ndarray) -> dict[str, dict[str, float]]:
    """Median, p99 and mean (us) of each tick section from (N, 8) perf_counter_ns marks (the
    tick's start after the wait, then the end of each of :data:`SECTIONS`)."""
    d = np.diff(marks, axis=1) * 1e-3
    out = {}
    for i, name in enumerate((*SECTIONS, "total")):
        x = d[:, i] if i < len(SECTIONS) else (marks[:, -1] - marks[:, 0]) * 1e-3
        out[name] = {
            "median_us": float(np.median(x)),
            "p99_us": float(np.percentile(x, 99)),
            "mean_us": float(np.mean(x)),
        }
    return out


# --- the loop -------------------------------------------------------------------------------
class ControlLoop:
    """The control loop over one board (see the module docstring).

    ``board`` follows the BoardDriver contract (open, zero, latest, wait_state, send_torque,
    joint_angles, stats, close). ``shm`` is the shared segment (created here when None).
    ``seconds=None`` runs until stopped. ``virtual_time`` for a lock-step emulator.
    """

    def __init__(
        self,
        cfg: Config,
        board: Any,
        *,
        shm: LoopShm | None = None,
        controller: Any = None,
        limiter: Any = None,
        rate_hz: float | None = None,
        seconds: float | None = None,
        virtual_time: bool = False,
        zero: bool = True,
        rest_s: float = REST_S,
        wait_timeout_s: float = 0.5,
        sections: bool = False,
        fault_timeout_s: float = FAULT_TIMEOUT_S,
        seconds_bound: bool = False,
    ) -> None:
        self.cfg = cfg
        #: time the tick's sections (perf_counter_ns; result.sections: median/p99 us each)
        self.sections = sections
        self.board = board
        self.rate_hz = float(rate_hz or cfg.control.rate_hz)
        if self.rate_hz <= 0:
            raise LoopError(f"rate must be positive, not {self.rate_hz}")
        self.period_ns = round(1e9 / self.rate_hz)
        # the spin keeps the CPU (and its caches) ours; the sleep left after it must stay long
        # enough for the kernel's real-time throttling (SCHED_FIFO may use 95 % of each second)
        idle_ns = max(self.period_ns // 10, MIN_IDLE_NS)
        self.spin_ns = max(0, min(int(cfg.control.spin_us * 1e3), self.period_ns - idle_ns))
        self.seconds = seconds
        self.virtual_time = virtual_time
        self.zero = zero
        self.rest_ticks = max(1, round(rest_s * self.rate_hz))
        self.ramp_ticks = max(1, round(cfg.control.ramp_s * self.rate_hz))
        self.wait_timeout_s = wait_timeout_s
        #: a fault that lasts this long ends the run (reason "board fault for ..."): the
        #: session is then closed as interrupted, not left running at zero torque for ever
        self.fault_timeout_s = float(fault_timeout_s)
        #: ``seconds`` is a bound on a plan's run, not the run time asked for: reaching it is
        #: not the session's planned end (reason "time bound reached before the plan's end")
        self.seconds_bound = seconds_bound
        self._own_shm = shm is None
        self.shm = shm if shm is not None else LoopShm.create(cfg.control.ring_frames)
        self.controller = controller if controller is not None else HoldController(cfg)
        self.limiter = limiter if limiter is not None else PassThroughLimiter(cfg)
        self.estimator = JointEstimator(cfg, self.rate_hz)
        self.hand = HandleKinematics.from_config(cfg)
        self.state = LoopState()
        self.result = LoopResult()
        self.rt_report: rt.RtReport | None = None
        self._stop_reason = ""
        self.axis = cfg.estimator.imu_axis
        # a saturated reading is the full scale as float32 on the wire, which may round below
        # the configured float (156.9 arrives as 156.89999): 1 ppm under it is saturated too
        self.accel_range = float(np.float32(cfg.sensors.accel_range)) * (1.0 - 1e-6)
        self.max_tau = cfg.robot.motor_torque_max * cfg.robot.gear_ratio
        self.phase_lock = cfg.control.phase_lock
        #: run the warming pass (TickWarmer) in wall-clock time; a ``warm`` command sets it
        self.warm = cfg.control.warm
        self.warm_touch = cfg.control.warm_touch
        self._warmer: TickWarmer | None = None  # the run's, kept for its counts

    # -- control from outside --------------------------------------------------------------
    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to end after the current tick (safe from a signal handler)."""
        if not self._stop_reason:
            self._stop_reason = reason
        self.shm.control[STOP] = 1

    # -- helpers ------------------------------------------------------------------------------
    def _event(self, kind: EventKind, message: str, trial: int = -1, **data: Any) -> None:
        # the tick's time; before the first tick (the handshake's events), the clock's now
        self.shm.events.push_json(
            {
                "t_ns": self.state.t_ns or time.monotonic_ns(),
                "tick": self.state.tick,
                "kind": kind.name,
                "trial_index": trial,
                "message": message,
                "data": data,
            }
        )

    def _warming_off(self, warmer: TickWarmer, e: Exception) -> None:
        """A warming hook raised: no more warming this run (the loop goes on); says why."""
        warmer.pending.clear()
        self.result.warm_error = f"{type(e).__name__}: {e}"
        self._event(EventKind.NOTE, f"warming off: {self.result.warm_error}")

    def _phase(self, p: LoopPhase) -> None:
        self.shm.status["phase"] = int(p)

    def _zero_torque(self) -> None:
        for _ in range(2):
            try:
                self.board.send_torque((0.0, 0.0), False)
            except Exception:  # noqa: BLE001 - best effort on the way out
                break

    def _commands(self) -> None:
        for msg in self.shm.commands.pop_json():
            c = self.controller
            kind = msg.get("cmd", "params")
            if kind == "params" and hasattr(c, "set_params"):
                # (a controller that refuses says why itself; one that returns nothing took it)
                if c.set_params(msg.get("params", {})) is not False:
                    self._event(EventKind.PARAMETER_CHANGE, "parameters changed", **msg)
            elif kind == "stop":
                self.request_stop("stop command")
            elif kind == "warm_touch":  # diagnostics: the last touch on or off (bench_warm)
                w = self.warm_touch = bool(msg.get("on", True))
                self._event(EventKind.NOTE, f"last touch {'on' if w else 'off'}", warm=w)
            elif kind == "warm":  # diagnostics: warming on or off (benchmarks/bench_warm.py)
                w = self.warm = bool(msg.get("on", True))
                err = self.result.warm_error
                how = (
                    f" (no pass: it stopped, {err})" if err
                    else "" if self._warmer is not None
                    else " (none at this rate or in virtual time)"
                )  # fmt: skip
                self._event(EventKind.NOTE, f"warming {'on' if w else 'off'}{how}", warm=w)
            elif hasattr(c, "command"):
                c.command(msg)
            else:
                self._event(EventKind.NOTE, f"command ignored: {kind}", **msg)

    def _link_status(self) -> None:
        st, s = self.shm.status, getattr(self.board, "stats", None)
        if s is None:
            return
        st["crc_errors"] = getattr(s, "crc_errors", 0)
        st["drops"] = getattr(s, "drops", 0)
        st["sequence_gaps"] = getattr(s, "sequence_gaps", 0)
        st["reconnects"] = getattr(s, "reconnects", 0)
        rtt = getattr(s, "rtt_ms", math.nan)
        st["rtt_us"] = rtt * 1e3 if rtt == rtt else -1.0

    # -- run -----------------------------------------------------------------------------------
    def run(self, *, realtime: bool = False, rt_kwargs: dict[str, Any] | None = None) -> LoopResult:
        """Run to the end; torque is zero on every way out. Exceptions from the controller or
        the board are recorded in the result (``error``) after the torque is zeroed."""
        st = self.shm.status
        st["pid"] = os.getpid()
        st["rate_hz"] = self.rate_hz
        self._phase(LoopPhase.STARTING)
        try:
            if realtime:
                kw = {"keep_awake": self.cfg.control.keep_awake, **(rt_kwargs or {})}
                self.rt_report = rt.acquire(**kw)
                g = RtGranted.NONE
                r = self.rt_report
                g |= RtGranted.SCHED_FIFO if r.sched_fifo else 0
                g |= RtGranted.AFFINITY if r.affinity else 0
                g |= RtGranted.MLOCKALL if r.mlockall else 0
                g |= RtGranted.GC_FROZEN if r.gc_frozen else 0
                g |= RtGranted.KEEP_AWAKE if r.keep_awake else 0
                st["rt"] = int(g)
                self.result.rt = r.to_dict()
            self._phase(LoopPhase.HANDSHAKE)
            info = self.board.open()
            st["connected"] = 1
            self._event(EventKind.NOTE, "board connected", info=_todict(info))
            if self.zero:
                self._phase(LoopPhase.ZEROING)
                self.board.zero()
                st["zeroed"] = 1
            self._ticks()
            if self.result.reason == "":
                self.result.reason = self._stop_reason or "stopped"
            self.shm.set_reason(self.result.reason)  # (before the phase the recorder waits for)
            self._phase(LoopPhase.STOPPED)
        except BaseException as e:  # noqa: BLE001 - zero torque first, then report
            self._zero_torque()
            self.result.error = f"{type(e).__name__}: {e}"
            self.result.reason = self.result.reason or (
                "interrupted" if isinstance(e, KeyboardInterrupt) else "error"
            )
            self.shm.set_error(self.result.error)
            self.shm.set_reason(self.result.reason)
            self._phase(LoopPhase.FAILED)
            if not isinstance(e, Exception):
                raise
        finally:
            self._zero_torque()
            self.result.final_torque = (0.0, 0.0)
            try:
                self.result.link = _todict(getattr(self.board, "stats", {}))
            except Exception:  # noqa: BLE001
                pass
            try:
                self.board.close()
            except Exception:  # noqa: BLE001
                pass
            st["connected"] = 0
            self.result.estimator = self.estimator.stats()
            if self._warmer is not None:
                self.result.warm_passes = self._warmer.passes
                self.result.warm_late_passes = self._warmer.late_passes
                self.result.warm_touches = self._warmer.touches
                self.result.warm_touch_pieces = self._warmer.touch_pieces
                self.result.warm_twin_dropped = self._warmer.dropped
            self.result.ring_overflows = self.shm.frames.overflows
            if self.rt_report is not None:
                rt.release(self.rt_report)
        return self.result

    def _ticks(self) -> None:  # noqa: C901 - one tick, in order, on purpose
        board, shm, est, hand, state = self.board, self.shm, self.estimator, self.hand, self.state
        st = shm.status
        ring = shm.frames
        ctl = shm.control
        ctl_word = shm._control_word
        commands = shm.commands
        write_status = shm.status_writer("tick", "t_ns", "fault_flags", "safety_flags")
        controller, limiter = self.controller, self.limiter
        limit_xy = getattr(limiter, "apply_xy", None)  # plain floats in and out, if it has it
        receive = getattr(board, "receive", None)  # decodes input while the loop spins
        poll_guard_ns = POLL_GUARD_NS
        min_sleep_ns = int(MIN_SLEEP_FRACTION * self.period_ns)
        state.kin = hand
        virtual = self.virtual_time
        # the grid follows the phase of the board's stream (wall clock, a board that is polled)
        lock = (
            PhaseLock(self.period_ns)
            if self.phase_lock and not virtual and receive is not None
            else None
        )
        period_ns = self.period_ns
        nominal_dt = period_ns * 1e-9
        late_ns = int(LATE_FRACTION * period_ns)
        serve_late_ns = int(self.cfg.control.serve_late * period_ns)
        half_period_ns = period_ns // 2
        spin_ns = self.spin_ns
        warm_guard_ns = WARM_GUARD_NS
        touch_lead_ns = TOUCH_LEAD_NS
        c1 = c2 = 0.0  # the controller's last torques, for the limiter's warming
        axis = self.axis
        max_tau = self.max_tau
        rest_ticks, ramp_ticks = self.rest_ticks, self.ramp_ticks
        n_ticks = None if self.seconds is None else max(1, round(self.seconds * self.rate_hz))
        res = self.result

        # the frame: one flat list of its elements, packed into the ring slot once per tick
        # (ring.frame_struct); f_* are the indices of the fields in it
        packer, ix = frame_struct(ring.record.dtype)
        fr: list[Any] = [0] * len(packer.unpack(bytes(packer.size)))
        f_t, f_tick, f_btime = ix["t_ns"], ix["tick"], ix["board_time_us"]
        f_enc, f_acc, f_gyr = ix["encoder_counts"], ix["imu_accel"], ix["imu_gyro"]
        f_cur, f_force, f_emg = ix["motor_current"], ix["force_sensor"], ix["emg"]
        f_q, f_qd, f_qdd = ix["joint_angle"], ix["joint_velocity"], ix["joint_acceleration"]
        f_bias, f_nis = ix["accel_bias"], ix["kf_innovation"]
        f_p, f_v, f_a = ix["hand_pos"], ix["hand_vel"], ix["hand_acc"]
        f_tp, f_tv = ix["target_pos"], ix["target_vel"]
        f_ex, f_trial, f_phase = ix["exercise_id"], ix["trial_index"], ix["phase"]
        f_tau, f_hf, f_if = ix["joint_torque_cmd"], ix["handle_force_cmd"], ix["interaction_force"]
        f_lvl, f_k, f_b = ix["assist_level"], ix["stiffness"], ix["damping"]
        f_safe, f_fault = ix["safety_flags"], ix["fault_flags"]
        f_per, f_comp, f_over = ix["period_us"], ix["compute_us"], ix["overrun"]
        fr[f_tp] = fr[f_tp + 1] = math.nan  # no target yet
        fr[f_trial] = -1
        push_values = ring.push_values
        # the rest window's tangential readings, as the filters take them (gravity off on
        # the vertical mount), and the joint angles, which tell whether the robot stood still
        rest = np.full((rest_ticks, 4), np.nan)
        tau = np.zeros(2)
        q1 = q2 = w1 = w2 = al1 = al2 = 0.0  # the joint estimate of the tick, as floats
        publish = state.publish

        monotonic_ns = time.monotonic_ns
        sleep = time.sleep
        prof = self.sections
        pc = time.perf_counter_ns
        marks: list[tuple[int, ...]] = []
        p0 = p1 = p2 = p3 = p4 = p5 = p6 = 0
        wait_state = getattr(board, "wait_state", None)
        if not virtual and wait_state is not None and board.latest() is None:
            # the first tick estimates from the board's first state, not from none (q = 0)
            wait_state(max(1.0, self.wait_timeout_s))
        max_ahead = max(MAX_AHEAD_S, 3.0 / self.rate_hz)  # (three periods at the least)
        fault_since = 0  # the tick the faults of the moment began
        fault_ticks = max(1, round(self.fault_timeout_s * self.rate_hz))
        t_start = monotonic_ns()
        t_next = t_start
        t_prev = t_start
        last_seq: int | None = None
        last_btime = -1
        last_sample_ns = t_start
        ramp_start = rest_ticks
        prev_faults = 0
        pending_skip = 0
        serving_late = False  # the next tick serves a deadline already passed
        paused = False
        shown: Any = None  # the controller's last screen object written to the status
        st["screen_on"] = 0
        tick = 0
        got = False  # this period's state came while the loop spun before the deadline
        clear = False  # the phase lock has the states arriving well before the last stretch
        timed = False  # the tick began on time after a spin that polled up to its last stretch
        # the warming pass (wall clock only), run once the rest window has ended
        warmer: TickWarmer | None = None
        if not virtual and period_ns >= WARM_MIN_PERIOD_NS:
            try:
                warmer = TickWarmer(est, hand, controller, limiter, board, packer, fr)
            except Exception as e:  # noqa: BLE001 - the loop runs without it
                res.warm_error = f"{type(e).__name__}: {e}"
                self._event(EventKind.NOTE, f"no warming: {res.warm_error}")
        self._warmer = warmer
        self._phase(LoopPhase.ZEROING if self.zero else LoopPhase.RAMP)
        while True:
            # ---- wait for the deadline --------------------------------------------------------
            if virtual:
                now = monotonic_ns()
                t_ns = t_start + tick * period_ns
                period_meas = period_ns
                lateness = 0
            else:
                now = monotonic_ns()
                if lock is not None and lock.ready:  # once a window: off the tick, before the wait
                    d = lock.shift(t_next, poll_guard_ns + POLL_EVERY_NS)
                    clear = lock.clear_of(POLL_GUARD_MAX_NS)
                    if d:
                        t_next += d
                        self._event(
                            EventKind.NOTE,
                            "deadlines shifted onto the board's state stream",
                            shift_us=d * 1e-3,
                            lead_us=lock.lead_ns * 1e-3,
                            margin_us=lock.margin_ns * 1e-3,
                            jitter_us=lock.jitter_ns * 1e-3,
                        )
                # (from the end of the rest window on: the tick to come is after it)
                will_warm = warmer is not None and self.warm and tick > rest_ticks
                if warmer is not None and warmer.pending and not will_warm:  # no pass: the twin
                    if t_next - now > poll_guard_ns + warm_guard_ns:  # (a pass's own lead)
                        warmer.catch_up()
                        now = monotonic_ns()
                rest_ns = t_next - spin_ns - now
                if rest_ns < min_sleep_ns:  # however long the tick took, sleep a little
                    rest_ns = min(min_sleep_ns, t_next - now - WAKE_MARGIN_NS)
                if rest_ns > 0:
                    sleep(rest_ns * 1e-9)
                now = monotonic_ns()
                # while spinning, take in what the board sends, so that the tick finds the
                # newest state decoded; never in the last stretch before the deadline (twice
                # the longest recent receive, 80 to 400 us). After a state came, go on: a state
                # read late (it arrived during the last tick) must not hide this period's.
                last_poll = t_next - poll_guard_ns if receive is not None else 0
                poll_guard_ns = max(POLL_GUARD_NS, poll_guard_ns - poll_guard_ns // 64)
                next_poll = spin_from = now
                got_ns = polled_ns = 0
                # the warming pass, once, as late as leaves room for it before the last stretch;
                # a state it kept the polls from reading is read late, and its time must not
                # reach the phase lock (warm_hid)
                warm_guard_ns = max(WARM_GUARD_NS, warm_guard_ns - warm_guard_ns // 256)
                warm_at = t_next - poll_guard_ns - warm_guard_ns if will_warm else 0
                # the last touch, as late as leaves room for it, but not before the poll before
                # the last (the phase lock's reads stay timed, see timed below)
                touch_at = (
                    max(t_next - touch_lead_ns, last_poll - POLL_EVERY_NS)
                    if will_warm and self.warm_touch
                    else 0
                )
                warm_end = 0
                warm_hid = False
                while now < t_next:
                    if now >= next_poll and now < last_poll:
                        polled_ns = now
                        if receive():
                            got_ns = now
                            if warm_end and now - warm_end < POLL_EVERY_NS:
                                warm_hid = True  # the first poll after a pass
                        took = monotonic_ns() - now
                        if 2 * took > poll_guard_ns:
                            poll_guard_ns = min(2 * took, POLL_GUARD_MAX_NS)
                        next_poll = now + POLL_EVERY_NS
                    # (after the spin's first poll: a state it reads may be the last period's,
                    # and only the first poll may tell that, see got below)
                    if warm_at and now >= warm_at:
                        now = monotonic_ns()  # (a poll may have just run)
                        if now < warm_at + warm_guard_ns // 4:  # else: too late for it
                            try:
                                warmer(state, c1, c2, 1 if touch_at else 0)
                            except Exception as e:  # noqa: BLE001 - never the tick's business
                                self._warming_off(warmer, e)
                                warmer = None
                            warm_end = monotonic_ns()
                            took = warm_end - now
                            if 2 * took > warm_guard_ns:
                                warm_guard_ns = min(2 * took, WARM_GUARD_MAX_NS)
                            if warmer is not None and warm_end > t_next - poll_guard_ns:
                                warmer.late_passes += 1
                            now = warm_end
                        warm_at = 0
                    elif touch_at and now >= touch_at and warmer is not None:
                        touch_at = 0
                        try:
                            warmer.touch(state, c1, c2, t_next)
                            touch_lead_ns = min(
                                max(warmer.touch_lead(), TOUCH_LEAD_NS), TOUCH_LEAD_MAX_NS
                            )
                        except Exception as e:  # noqa: BLE001 - as the pass's
                            self._warming_off(warmer, e)
                            warmer = None
                        warm_end = now = monotonic_ns()  # (a state the touch hid, as a pass's)
                    now = monotonic_ns()
                lateness = now - t_next
                # only then does the time a state was read tell when it arrived: one the loop
                # read late because it was not running (a host stall, a busy CPU, a late
                # wake-up) tells of nothing but that, and must not move the grid
                timed = (
                    lateness <= late_ns
                    and not warm_hid
                    and (
                        polled_ns >= last_poll - 2 * POLL_EVERY_NS
                        or last_poll - POLL_EVERY_NS <= t_next - spin_ns  # no room to poll
                    )
                )
                t_ns = now
                period_meas = now - t_prev
                # a state read in the spin's later polls, in the period's second half, is this
                # period's: the tick need not read again. One read by the first poll (it came
                # during the last tick or the sleep) or early may be the last period's: then
                # this period's may be arriving in the last stretch, and the tick reads;
                # unless the phase lock has the arrivals well clear of that stretch, where any
                # state that came since the last tick is this period's
                got = got_ns > 0 and (
                    clear or (got_ns > spin_from and got_ns > t_next - half_period_ns)
                )
            t_prev = now
            if prof:
                p0 = pc()
            state.tick, state.t_ns = tick, t_ns
            state.t = (t_ns - t_start) * 1e-9
            # ---- flags and commands -----------------------------------------------------------
            if ctl_word[0]:
                if ctl[ESTOP]:
                    self._zero_torque()
                    st["estopped"] = 1
                    if hasattr(limiter, "estop"):
                        limiter.estop()
                    self._event(EventKind.ESTOP, "emergency stop")
                    res.reason = "estop"
                    break
                if ctl[STOP]:
                    res.reason = self._stop_reason or "stop requested"
                    break
                p = bool(ctl[PAUSE])
                if p != paused:
                    paused = p
                    self._event(
                        EventKind.PAUSE if p else EventKind.RESUME, "paused" if p else "resumed"
                    )
                    self._phase(LoopPhase.PAUSED if p else LoopPhase.RUNNING)
                    if not p:
                        ramp_start = max(tick, rest_ticks)
            elif paused:
                paused = False
                self._event(EventKind.RESUME, "resumed")
                self._phase(LoopPhase.RUNNING)
                ramp_start = max(tick, rest_ticks)
            if commands.pending():
                self._commands()
            # ---- newest board state -----------------------------------------------------------
            if virtual and tick > 0:
                s = board.wait_state(timeout_s=self.wait_timeout_s, for_cmd=board.last_sent[0])
            elif got:  # this period's state came while spinning: no second read
                s = board.latest(read=False)
            else:
                s = board.latest()
            if prof:
                p1 = pc()
            fresh = s is not None and s.seq != last_seq
            if s is None:
                if tick * period_ns > 1e9 * max(1.0, self.wait_timeout_s) or virtual and tick:
                    raise LoopError("no state from the board")
            elif fresh:
                a1, a2 = board.joint_angles(s)
                acc = s.imu_accel
                tan1, tan2 = float(acc[axis]), float(acc[3 + axis])
                bt = s.board_time_us
                if last_seq is None:
                    est.reset((a1, a2))
                    if warmer is not None:
                        warmer.follow("reset", (a1, a2))
                else:
                    dt = (bt - last_btime) * 1e-6 if bt > last_btime else nominal_dt
                    if abs(tan1) >= self.accel_range:
                        tan1 = math.nan
                    if abs(tan2) >= self.accel_range:
                        tan2 = math.nan
                    est.step(dt, a1, a2, tan1, tan2)
                    if warmer is not None:
                        warmer.take(dt, a1, a2, tan1, tan2)
                if tick < rest_ticks:
                    _, _, c1, c2 = est.compensate(a1, a2, tan1, tan2)
                    rest[tick] = c1, c2, a1, a2
                last_seq, last_btime = s.seq, bt
                last_sample_ns = t_ns  # (the tick's time: virtual in virtual time)
                if lock is not None and timed:  # (read at the tick: decoded after the wake-up)
                    lock.observe(s.rx_ns, bt, s.seq, s.rx_ns >= t_ns)
                q1, q2, w1, w2, al1, al2 = est.q1, est.q2, est.qd1, est.qd2, est.qdd1, est.qdd2
                # raw sensors into the frame
                fr[f_btime] = bt
                fr[f_enc : f_enc + 2] = s.encoder_counts
                fr[f_acc : f_acc + 6] = acc
                fr[f_gyr : f_gyr + 6] = s.imu_gyro
                fr[f_cur : f_cur + 2] = s.motor_current
                if s.force:
                    fo = s.force
                    fr[f_force], fr[f_force + 1] = fo[0], fo[1] if len(fo) > 1 else fo[0]
                    state.interaction_force[:] = fo[:2]
                if s.emg:
                    em = s.emg
                    fr[f_emg], fr[f_emg + 1] = em[0], em[1] if len(em) > 1 else em[0]
            else:
                res.missed_samples += 1
                # (extrapolated for a few missing samples; then held where the last one left it)
                ahead = min((t_ns - last_sample_ns) * 1e-9, max_ahead)
                q1, q2, w1, w2, al1, al2 = est.predicted(ahead)
            state.fresh = fresh
            ok = hand.update(q1, q2, w1, w2, al1, al2)
            # the state's arrays, for plug-ins, from these floats when one is read (LoopState);
            # the loop itself goes on in plain floats (NumPy scalars out of the arrays would
            # make every later sum a NumPy call)
            publish(q1, q2, w1, w2, al1, al2)
            faults = int(getattr(board, "faults", 0))
            if not ok:
                faults |= _ESTIMATE_OUT_OF_BOUNDS
            state.faults, state.dt, state.paused = faults, period_meas * 1e-9, paused
            if prof:
                p2 = p3 = p4 = pc()
            # ---- control ----------------------------------------------------------------------
            if prev_faults and not faults:
                # a fault cleared: the torque ramps in again from zero, from this tick's on (and
                # not before the rest window's end, where the first ramp begins)
                ramp_start = max(tick, rest_ticks)
            elif faults and prev_faults and tick - fault_since >= fault_ticks:
                # (fault_since: the tick its first bits were seen, here or in the send below)
                res.reason = f"board fault for {self.fault_timeout_s:g} s: {_fault_name(faults)}"
                break
            safety = 0
            out = None
            if tick >= rest_ticks:
                if tick == rest_ticks:
                    b1 = rest_bias(rest[:, 0])
                    b2 = rest_bias(rest[:, 1])
                    still = rest_still(rest[:, 2:])
                    est.settle((b1, b2), still)
                    self._phase(LoopPhase.RAMP)
                    self._event(
                        EventKind.NOTE, "zeroed; torque ramps in", accel_bias=[b1, b2],
                        still=still,
                    )  # fmt: skip
                    if warmer is not None:
                        warmer.follow("settle", (b1, b2), still)
                try:
                    out = controller.step(state, state.dt)
                except Exception as e:
                    faults |= _CONTROLLER_EXCEPTION
                    self._zero_torque()
                    self._event(EventKind.FAULT, f"controller raised {type(e).__name__}: {e}")
                    raise
                if prof:
                    p3 = pc()
                ct = out.tau
                c1, c2 = float(ct[0]), float(ct[1])
                if not (c1 - c1 == 0.0 and c2 - c2 == 0.0):  # NaN or infinite: none
                    c1 = c2 = 0.0
                    safety |= _ZERO_TORQUE
                safety |= int(getattr(out, "flags", 0))
                if limit_xy is not None:
                    t1, t2, lf = limit_xy(c1, c2, state)
                else:
                    tau[0], tau[1] = c1, c2
                    tau_l, lf = limiter.apply(tau, state)
                    t1, t2 = float(tau_l[0]), float(tau_l[1])
                if prof:
                    p4 = pc()
                safety |= int(lf)
                if not (t1 - t1 == 0.0 and t2 - t2 == 0.0):  # (a plug-in limiter's NaN or inf)
                    t1 = t2 = 0.0
                    safety |= _ZERO_TORQUE
                if t1 > max_tau:
                    t1, safety = max_tau, safety | _TORQUE_LIMIT
                elif t1 < -max_tau:
                    t1, safety = -max_tau, safety | _TORQUE_LIMIT
                if t2 > max_tau:
                    t2, safety = max_tau, safety | _TORQUE_LIMIT
                elif t2 < -max_tau:
                    t2, safety = -max_tau, safety | _TORQUE_LIMIT
                k = tick - ramp_start
                if k < ramp_ticks:
                    g = max(0.0, k / ramp_ticks)
                    t1, t2 = t1 * g, t2 * g
                    safety |= _RAMP
                elif k == ramp_ticks:
                    self._phase(LoopPhase.RUNNING)
                if paused or faults:
                    t1 = t2 = 0.0
                    safety |= _ZERO_TORQUE
                enable = not paused
            else:
                t1 = t2 = 0.0
                safety |= _ZERO_TORQUE
                enable = False
            # ---- torques out ------------------------------------------------------------------
            sent_faults = board.send_torque((t1, t2), enable)
            if prof:
                p5 = pc()
            if sent_faults:
                faults |= int(sent_faults)
            if faults and not prev_faults:
                fault_since = tick
                res.faults_seen += 1
                self._event(
                    EventKind.FAULT,
                    getattr(board, "fault_reason", "") or f"fault {_fault_name(faults)}",
                    -1 if out is None else int(out.trial_index),  # (the trial it hit)
                    faults=faults,
                )
            prev_faults = faults
            # ---- the frame ----------------------------------------------------------------------
            fr[f_t] = t_ns
            fr[f_tick] = tick
            fr[f_q], fr[f_q + 1] = q1, q2  # (the extrapolation when no sample came)
            fr[f_qd], fr[f_qd + 1] = w1, w2
            fr[f_qdd], fr[f_qdd + 1] = al1, al2
            fr[f_bias : f_bias + 2] = est.bias1, est.bias2
            fr[f_nis : f_nis + 2] = est.nis1, est.nis2
            fr[f_p : f_p + 2] = hand.x, hand.y
            fr[f_v : f_v + 2] = hand.vx, hand.vy
            fr[f_a : f_a + 2] = hand.ax, hand.ay
            fr[f_tau], fr[f_tau + 1] = t1, t2
            if out is not None:
                tp, tv, hf = out.target_pos, out.target_vel, out.force
                fr[f_tp : f_tp + 2] = tp[0], tp[1]
                fr[f_tv : f_tv + 2] = tv[0], tv[1]
                fr[f_hf : f_hf + 2] = hf[0], hf[1]
                fr[f_ex], fr[f_trial], fr[f_phase] = out.exercise_id, out.trial_index, out.phase
                fr[f_lvl], fr[f_k], fr[f_b] = out.assist_level, out.stiffness, out.damping
                fi = state.interaction_force
                fr[f_if : f_if + 2] = fi[0], fi[1]
                if out.events:
                    for e in out.events:
                        e.setdefault("t_ns", t_ns)
                        e.setdefault("tick", tick)
                        e.setdefault("trial_index", int(out.trial_index))
                        shm.events.push_json(e)
                    out.events.clear()
                scr = out.screen
                if scr is not shown:  # a new object when what the screen shows changes
                    shown = scr
                    if scr is None:
                        st["screen_on"] = 0
                    else:
                        st["screen"] = scr
                        st["screen_on"] = 1
            else:
                fr[f_tp] = fr[f_tp + 1] = math.nan
                fr[f_trial] = -1
            fr[f_safe], fr[f_fault] = safety, faults
            late = lateness > late_ns or pending_skip > 0
            fr[f_per] = period_meas * 1e-3
            fr[f_over] = 1 if late else 0
            if late:
                res.overruns += 1
            pending_skip = 0
            fr[f_comp] = (monotonic_ns() - now) * 1e-3
            if prof:
                p6 = pc()
            try:
                pushed = push_values(fr, packer)
            except (OverflowError, struct.error, TypeError):
                # a value struct will not take (beyond float32, a float or None where an int
                # goes, from a plug-in): NumPy's casts, field by field, as before the packing
                pushed = _push_cast(ring, ix, fr)
            if not pushed:
                st["ring_overflows"] = ring.overflows
            write_status(tick, t_ns, faults, safety)
            if tick % 250 == 0:
                self._link_status()
                st["overruns"], st["missed_samples"] = res.overruns, res.missed_samples
            tick += 1
            res.ticks = tick
            if out is not None and out.done:
                res.reason = "end of plan"
                break
            if n_ticks is not None and tick >= n_ticks:
                res.reason = (
                    "time bound reached before the plan's end"
                    if self.seconds_bound
                    else "duration reached"
                )
                break
            # ---- next deadline ----------------------------------------------------------------
            if not virtual:
                t_next += period_ns
                end = monotonic_ns()
                if end > t_next:  # an overrun: resynchronise, never a burst to catch up
                    behind = end - t_next
                    skip = behind // period_ns  # the deadlines a whole period ago or more
                    # and the last one too, unless it passed only just, and the tick that
                    # overran was not itself served late: a run of long ticks back to back
                    # would leave the CPU no rest (SCHED_FIFO throttling freezes the loop)
                    if serving_late or behind - skip * period_ns > serve_late_ns:
                        skip += 1
                        serving_late = False
                    else:
                        serving_late = True
                    if skip:
                        t_next += skip * period_ns
                        res.skipped_deadlines += skip
                        pending_skip = skip
                else:
                    serving_late = False
            if prof:
                marks.append((p0, p1, p2, p3, p4, p5, p6, pc()))
        self._phase(LoopPhase.STOPPING)
        st["overruns"], st["missed_samples"] = res.overruns, res.missed_samples
        if lock is not None:
            res.phase_lock = lock.summary()
        self._link_status()
        if prof and marks:
            res.sections = section_summary(np.array(marks, dtype=np.int64))


def _push_cast(ring: Any, index: dict[str, int], values: list) -> bool:
    """Push the frame ``values`` (the flat list of ``ring.frame_struct``) through the ring's
    record with NumPy's casts, field by field: a value struct refused becomes what NumPy makes
    of it (beyond float32: infinity; None in a float: NaN); one NumPy refuses too is left 0.
    Returns what :meth:`FrameRing.push` returns."""
    rec = ring.record
    rec[0] = np.zeros((), rec.dtype)
    with np.errstate(all="ignore"):
        for name in rec.dtype.names:
            ft = rec.dtype.fields[name][0]
            n = int(np.prod(ft.shape)) if ft.shape else 1
            i = index[name]
            v = values[i : i + n]
            try:
                vv = [math.nan if x is None and ft.base.kind == "f" else x for x in v]
                rec[name] = np.asarray(vv if ft.shape else vv[0]).astype(ft.base).reshape(ft.shape)
            except (TypeError, ValueError, OverflowError):
                pass
    return ring.push()


def _todict(obj: Any) -> dict[str, Any]:
    if obj is None:
        return {}
    if isinstance(obj, dict):
        return dict(obj)
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    return {"value": str(obj)}


# --- the control process ---------------------------------------------------------------------
@dataclass
class LoopSpec:
    """Everything the control process needs, picklable (spawn)."""

    cfg: Config
    url: str
    shm_name: str
    seconds: float | None = None
    rate_hz: float | None = None
    controller: PluginSpec = None
    limiter: PluginSpec = None
    realtime: bool = True
    rt_kwargs: dict[str, Any] = field(default_factory=dict)
    virtual_time: bool = False
    zero: bool = True
    board_kwargs: dict[str, Any] = field(default_factory=dict)
    sections: bool = False


def build_loop(spec: LoopSpec, shm: LoopShm, board: Any = None) -> ControlLoop:
    """The loop of ``spec`` with its board, controller and limiter built here (in the child)."""
    cfg = spec.cfg
    if board is None:
        from rehabdata.drivers.board import BoardDriver

        board = BoardDriver(spec.url, cfg, **spec.board_kwargs)
    cf, ck = resolve(spec.controller, DEFAULT_CONTROLLER)
    lf, lk = resolve(spec.limiter, default_limiter_spec())
    return ControlLoop(
        cfg,
        board,
        shm=shm,
        controller=cf(cfg, **ck),
        limiter=lf(cfg, **lk),
        rate_hz=spec.rate_hz,
        seconds=spec.seconds,
        virtual_time=spec.virtual_time,
        zero=spec.zero,
        sections=spec.sections,
    )


def stop_on_signals(loop: ControlLoop) -> None:
    """SIGTERM, SIGINT and the end of the process that started this one (killed, say:
    :func:`rehabdata.rt.watch_parent`) stop ``loop`` after its current tick, with zero torque:
    a control process's handlers (call from its main thread)."""

    def on_signal(signum: int, frame: Any) -> None:
        loop.request_stop(SIGNAL_REASON.format(signal.Signals(signum).name))

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if rt.hangup_is_ours():  # (a terminal or SSH session gone: its default kills; not under nohup)
        signal.signal(signal.SIGHUP, on_signal)
    rt.watch_parent(rt.sigterm_self)


def _child_main(spec: LoopSpec, conn: Any) -> None:
    """Entry point of the control process."""
    shm = LoopShm.attach(spec.shm_name)
    loop: ControlLoop | None = None
    code = 0
    try:
        loop = build_loop(spec, shm)
        stop_on_signals(loop)
        res = loop.run(realtime=spec.realtime, rt_kwargs=spec.rt_kwargs)
        code = 1 if res.error else 0
        if res.error:
            sys.stderr.write(f"rehab control loop: {res.error}\n")
        conn.send(res.to_dict())
    except BaseException as e:  # noqa: BLE001 - report, never a silent death
        msg = f"{type(e).__name__}: {e}"
        shm.set_error(msg)
        shm.status["phase"] = int(LoopPhase.FAILED)
        sys.stderr.write(f"rehab control loop: {msg}\n")
        if not isinstance(e, RehabError):
            traceback.print_exc(file=sys.stderr)
        try:
            conn.send({"error": msg, "reason": "error"})
        except Exception:  # noqa: BLE001
            pass
        code = 1
    finally:
        conn.close()
        shm.close()
    sys.exit(code)


class ControlProcess:
    """Handle of the control process started by :func:`start_control_process`."""

    def __init__(
        self,
        proc: Any,
        conn: Any,
        shm: LoopShm,
        moved: dict[int, set[int]] | None = None,
        cpu: int | None = None,
    ) -> None:
        self.process, self._conn, self.shm = proc, conn, shm
        self.result: dict[str, Any] | None = None
        #: this process's threads kept off the loop's CPU while it runs (rt.keep_off)
        self._moved = moved or {}
        self.cpu = cpu  #: the loop's CPU, when it is pinned to one

    @property
    def alive(self) -> bool:
        return self.process.is_alive()

    def keep_off(self, pids: list[int | None]) -> None:
        """Keep the processes ``pids`` (the recorder, a simulated board: ours, started before
        the loop) off the loop's CPU too, until it ends."""
        cpu = self.cpu
        if cpu is None:
            return
        for pid in pids:
            if pid is not None:
                self._moved.update(rt.keep_off(cpu, rt.threads_of(pid)))

    def stop(self, timeout: float = 5.0) -> dict[str, Any]:
        """Ask the loop to stop (control flag, then SIGTERM, then kill) and collect its result."""
        self.shm.request_stop()
        self.join(timeout)
        if self.process.is_alive():
            self.process.terminate()
            self.join(timeout)
        if self.process.is_alive():
            self.process.kill()
            self.join(timeout)
        rt.restore_affinity(self._moved, self.cpu)  # however it ended
        return self.result or {}

    def join(self, timeout: float | None = None) -> dict[str, Any] | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.result is None:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if self._conn.poll(left if left is not None else 0.1):
                try:
                    self.result = self._conn.recv()
                except EOFError:
                    self.result = {"error": "control process ended without a result"}
            elif not self.process.is_alive():
                if not self._conn.poll(0.05):
                    self.result = {"error": f"control process exit code {self.process.exitcode}"}
            if deadline is not None and time.monotonic() >= deadline:
                break
        self.process.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        if not self.process.is_alive():
            rt.restore_affinity(self._moved, self.cpu)
        return self.result

    @property
    def exitcode(self) -> int | None:
        return self.process.exitcode


def start_control_process(spec: LoopSpec, shm: LoopShm) -> ControlProcess:
    """Start the control loop in a ``spawn`` child; ``shm`` must exist (the parent owns it)."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    cpu = None
    if spec.realtime and not spec.virtual_time:
        # name the CPU here: a thread of ours narrowed by an earlier loop's keep_off would
        # hand the child a mask without it
        cpu = rt.control_cpu(spec.rt_kwargs.get("cpu", -1))
        if cpu is not None:
            spec = dataclasses.replace(spec, rt_kwargs={**spec.rt_kwargs, "cpu": cpu})
    spec = dataclasses.replace(spec, shm_name=shm.name)
    proc = ctx.Process(target=_child_main, args=(spec, child), name="rehab-control", daemon=True)
    proc.start()
    child.close()
    # the child pins itself to that CPU; everything of ours in this process keeps off it until
    # the loop ends
    moved = rt.keep_off(cpu) if cpu is not None else {}
    return ControlProcess(proc, parent, shm, moved, cpu)
