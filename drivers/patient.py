"""Virtual patient: a spring-damper hand driven by minimum-jerk intentions (docs/simulation.md).

The hand holds the robot's handle. Its active force follows the equilibrium-point idea
(Flash 1987; Flash & Hogan 1985): an intended hand trajectory x_d(t), made of one or more
overlapping minimum-jerk submovements toward the currently shown target, pulls the hand through
a spring-damper, with a feed-forward term for the patient's own arm mass and passive damping::

    F_active = s(t) [ m a_d + b_p v_d + K (x_d - x) + B (v_d - v) ],  |F_active| <= s(t) F_max
    s(t) = (1 - weakness) * fatigue_factor(t)

so that a healthy free hand reproduces its intention exactly. Impairments add, each seeded:

- spasticity: velocity-dependent resistance ``-b_sp (|v| - v_catch)+ v/|v|`` (Lance 1980);
- spasm events: a Poisson process of smooth (sin^2) involuntary force bursts;
- tremor: a sinusoidal force at ``tremor_freq`` (about 5 Hz);
- submovements: a reach split into overlapping minimum-jerk pieces that each cover part of the
  remaining distance (Krebs et al. 1999; Rohrer et al. 2002);
- limited range of motion: targets beyond ``rom_radius`` from home are aimed at the boundary;
- fatigue: strength decays and movements slow with active time;
- a surface-EMG-like activity envelope (uV) from the active muscle force.

Minimum-jerk position profile (Flash & Hogan 1985): with tau = (t - t0)/T,
``x = x0 + D (10 tau^3 - 15 tau^4 + 6 tau^5)``; peak speed ``1.875 |D| / T`` at tau = 1/2.

The hot path (:meth:`VirtualPatient.force`) uses plain Python floats; every random draw is made
at events (target shown, spasm onset), never per step, so the force is the same function of time
whatever the integration step.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import random
from dataclasses import dataclass

import numpy as np

REFERENCE_DISTANCE = 0.14  # m, the centre-out radius movement_time is stated for


@dataclass(frozen=True)
class PatientParams:
    """Parameters of the virtual patient. Defaults are a healthy adult (no impairment)."""

    mass: float = 1.2  # kg, effective hand + forearm mass at the handle
    stiffness: float = 400.0  # N/m, hand impedance during reaching (K)
    damping: float = 25.0  # N s/m, active damping (B)
    passive_damping: float = 3.0  # N s/m, tissue damping b_p, also in the limp (passive) mode
    max_force: float = 40.0  # N, largest active planar force of a healthy arm
    movement_time: float = 0.9  # s, for a 0.14 m reach; T(D) = movement_time sqrt(D / 0.14)
    min_movement_time: float = 0.25  # s
    reaction_time: float = 0.25  # s, from target shown to movement onset (mean)
    reaction_jitter: float = 0.03  # s, standard deviation of the reaction time
    weakness: float = 0.0  # [0, 1): fraction of strength (force and stiffness) lost
    spasticity: float = 0.0  # N s/m, velocity-dependent resistance above v_catch
    spasticity_catch: float = 0.05  # m/s, speed where the resistance starts
    spasm_rate: float = 0.0  # spasms per minute (Poisson)
    spasm_force: float = 0.0  # N, peak force of a spasm burst (mean)
    spasm_duration: float = 0.5  # s, mean duration of a burst
    tremor_amplitude: float = 0.0  # N
    tremor_freq: float = 5.0  # Hz
    submovements: float = 1.0  # mean number of submovements per reach (1: one smooth reach)
    submovement_overlap: float = 0.5  # next submovement starts at this fraction of the previous
    submovement_fraction: float = 0.6  # share of the remaining distance a non-final piece covers
    direction_noise: float = 0.0  # rad, aiming error of non-final submovements (sd)
    endpoint_noise: float = 0.0  # m, endpoint scatter (sd per axis)
    rom_radius: float = math.inf  # m, largest distance from home the hand can reach
    fatigue: float = 0.0  # [0, 1): fraction of strength lost after long activity
    fatigue_time: float = 1200.0  # s, time constant of fatigue (active time)
    emg_gain: float = 8.0  # uV per N of active muscle force
    passive: bool = False  # limp hand: only mass and passive damping (robot-led tests)
    pursuit_lag: float = 0.3  # pursuit of a moving target: lag as a fraction of reaction_time

    def replace(self, **changes) -> PatientParams:
        return dataclasses.replace(self, **changes)

    @property
    def impaired(self) -> bool:
        h = PatientParams()
        keys = ("weakness", "spasticity", "spasm_rate", "tremor_amplitude", "fatigue")
        return any(getattr(self, k) != getattr(h, k) for k in keys) or self.submovements > 1.0


PRESETS: dict[str, dict[str, float | bool]] = {
    "healthy": {},
    "mild": dict(
        weakness=0.2,
        spasticity=4.0,
        tremor_amplitude=0.3,
        submovements=2.0,
        direction_noise=0.08,
        endpoint_noise=0.003,
        movement_time=1.2,
        reaction_time=0.35,
        fatigue=0.15,
        spasm_rate=0.5,
        spasm_force=3.0,
        rom_radius=0.25,
    ),
    "moderate": dict(
        weakness=0.45,
        spasticity=10.0,
        tremor_amplitude=0.8,
        submovements=3.5,
        direction_noise=0.18,
        endpoint_noise=0.006,
        movement_time=1.6,
        reaction_time=0.45,
        fatigue=0.3,
        spasm_rate=2.0,
        spasm_force=6.0,
        rom_radius=0.18,
    ),
    "severe": dict(
        weakness=0.7,
        spasticity=20.0,
        tremor_amplitude=1.5,
        submovements=5.0,
        direction_noise=0.3,
        endpoint_noise=0.01,
        movement_time=2.2,
        reaction_time=0.6,
        fatigue=0.45,
        spasm_rate=4.0,
        spasm_force=10.0,
        rom_radius=0.12,
    ),
    "passive": dict(passive=True),
}


def preset(name: str) -> PatientParams:
    """A named parameter set: healthy, mild, moderate, severe, passive."""
    try:
        return PatientParams(**PRESETS[name])  # type: ignore[arg-type]
    except KeyError:
        raise ValueError(f"unknown patient preset {name!r}; known: {', '.join(PRESETS)}") from None


def min_jerk(tau: float) -> tuple[float, float, float]:
    """Normalised minimum-jerk profile s, ds/dtau, d2s/dtau2 at tau in [0, 1] (clamped)."""
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t2 = tau * tau
    t3 = t2 * tau
    return (
        t3 * (10.0 - 15.0 * tau + 6.0 * t2),
        30.0 * t2 * (1.0 - 2.0 * tau + t2),
        60.0 * tau - 180.0 * t2 + 120.0 * t3,
    )


def movement_time(params: PatientParams, distance: float) -> float:
    """Duration of a single-piece reach of ``distance`` m: T = movement_time sqrt(D / 0.14)."""
    return max(params.min_movement_time, params.movement_time * math.sqrt(distance / 0.14))


@dataclass
class Submovement:
    """One minimum-jerk piece: displacement (dx, dy) over [t0, t0 + T]."""

    t0: float
    T: float
    dx: float
    dy: float


class VirtualPatient:
    """A seeded virtual patient holding the handle (or moving freely: :meth:`simulate_reach`).

    The simulator calls :meth:`force` once per physics step with the handle state and adds
    :attr:`mass` to the handle. :meth:`show_target` is what the screen shows.
    """

    def __init__(self, params: PatientParams | str | None = None, seed: int = 0):
        if isinstance(params, str):
            params = preset(params)
        self.params: PatientParams = params or PatientParams()
        self.seed = seed
        self._rng = random.Random(seed)  # plans (reaction time, submovements)
        self._spasm_rng = random.Random(seed * 7919 + 17)  # spasm schedule
        p = self.params
        ang = random.Random(seed * 31 + 5).uniform(0.0, math.pi)
        self._tremor_dir = (math.cos(ang), math.sin(ang))
        self._tremor_phase = random.Random(seed * 13 + 3).uniform(0.0, 2 * math.pi)
        self.t = 0.0
        self.home: tuple[float, float] | None = None
        self.target: tuple[float, float] | None = None
        self.target_shown_at: float | None = None
        self.onset_time: float | None = None
        self._x = 0.0
        self._y = 0.0
        self._have_hand = False
        self._x0 = 0.0  # intention start
        self._y0 = 0.0
        self._subs: list[Submovement] = []
        self._plan_pending = False
        self._active = False  # an intention is held (target shown)
        self._active_time = 0.0
        self._spasms: list[tuple[float, float, float, float, float]] = []  # t0, d, A, ux, uy
        rate = p.spasm_rate / 60.0
        self._next_spasm = self._spasm_rng.expovariate(rate) if rate > 0 else math.inf
        self._emg1 = 0.0
        self._emg2 = 0.0
        self.last_force = (0.0, 0.0)
        self.last_active_force = (0.0, 0.0)
        self.in_spasm = False
        self._hot_for: PatientParams | None = None  # force()'s cached parameter tuple
        self._hot: tuple = ()
        self._pursuit: tuple[list[float], list[float], list[float]] | None = None
        self._p_off = (0.0, 0.0)
        self._p_t0 = 0.0

    # --- what the screen shows ---------------------------------------------------------------
    @property
    def mass(self) -> float:
        return self.params.mass

    def show_target(self, xy=None, t: float | None = None) -> None:
        """Show a target (x, y) in metres, or hide it (None: the patient relaxes)."""
        if t is not None:
            self.t = float(t)
        self._pursuit = None
        if xy is None:
            self.target = None
            self.target_shown_at = None
            self._active = False
            self._subs = []
            self._plan_pending = False
            return
        xy = (float(xy[0]), float(xy[1]))
        if self.target == xy and self._active:
            return
        self.target = xy
        self.target_shown_at = self.t
        self._plan_pending = True

    def track_target(self, xy, t: float | None = None) -> None:
        """The shown target moved continuously to (x, y): pursue it instead of re-planning.

        In pursuit the intention follows the target delayed by ``pursuit_lag * reaction_time``
        (smooth pursuit of a predictable target), and whatever separated the intention from
        the delayed target when the pursuit began (a reach still in progress) decays with a
        time constant of a quarter of ``movement_time``. :meth:`show_target` (a new target
        that jumped) ends the pursuit."""
        if t is not None:
            self.t = float(t)
        x, y = float(xy[0]), float(xy[1])
        if self._pursuit is None:
            if self._plan_pending:
                self._plan()
            if self._active and self._subs:
                ix, iy = self.intention(self.t)[:2]
            else:
                ix, iy = self._x, self._y
            if self.home is None:
                self.home = (self._x, self._y)
            self._pursuit = ([self.t], [x], [y])
            self._p_off = (ix - x, iy - y)
            self._p_t0 = self.t
            self.target_shown_at = self.t if self.target_shown_at is None else self.target_shown_at
            self._subs = []
            self._plan_pending = False
            self._active = True
        else:
            ts, xs, ys = self._pursuit
            if self.t > ts[-1]:
                ts.append(self.t)
                xs.append(x)
                ys.append(y)
            lag = self.params.pursuit_lag * self.params.reaction_time
            k = bisect.bisect_left(ts, self.t - lag - 1.0)
            if k > 8:
                del ts[:k], xs[:k], ys[:k]
        self.target = (x, y)

    def _pursuit_intention(self, t: float) -> tuple[float, float, float, float, float, float]:
        ts, xs, ys = self._pursuit  # type: ignore[misc]
        p = self.params
        tq = t - p.pursuit_lag * p.reaction_time
        i = bisect.bisect_right(ts, tq)
        if i <= 0:
            x, y, vx, vy = xs[0], ys[0], 0.0, 0.0
        elif i >= len(ts):
            x, y, vx, vy = xs[-1], ys[-1], 0.0, 0.0
            if len(ts) >= 2 and tq - ts[-1] < 2 * (ts[-1] - ts[-2]):  # extrapolate one sample
                h = ts[-1] - ts[-2]
                vx, vy = (xs[-1] - xs[-2]) / h, (ys[-1] - ys[-2]) / h
                x, y = x + vx * (tq - ts[-1]), y + vy * (tq - ts[-1])
        else:
            h = ts[i] - ts[i - 1]
            vx, vy = (xs[i] - xs[i - 1]) / h, (ys[i] - ys[i - 1]) / h
            u = tq - ts[i - 1]
            x, y = xs[i - 1] + vx * u, ys[i - 1] + vy * u
        tc = 0.25 * p.movement_time
        e = math.exp(-max(0.0, t - self._p_t0) / tc)
        ox, oy = self._p_off
        return (x + ox * e, y + oy * e, vx - ox * e / tc, vy - oy * e / tc,
                ox * e / tc**2, oy * e / tc**2)  # fmt: skip

    def _plan(self) -> None:
        """Plan the reach from the current intention to the target (one seeded draw set)."""
        p = self.params
        rng = self._rng
        if self._active and self._subs:
            x0, y0, *_ = self.intention(self.t)
        else:
            x0, y0 = self._x, self._y
        if self.home is None:
            self.home = (self._x, self._y)
        tx, ty = self.target  # type: ignore[misc]
        # range of motion: aim at the boundary of the reachable disc around home
        hx, hy = self.home
        rx, ry = tx - hx, ty - hy
        r = math.hypot(rx, ry)
        if r > p.rom_radius:
            tx, ty = hx + rx * p.rom_radius / r, hy + ry * p.rom_radius / r
        if p.endpoint_noise > 0:
            tx += rng.gauss(0.0, p.endpoint_noise)
            ty += rng.gauss(0.0, p.endpoint_noise)
        rt = max(0.08, rng.gauss(p.reaction_time, p.reaction_jitter))
        shown = self.t if self.target_shown_at is None else self.target_shown_at
        onset = shown + rt
        slow = 1.0 + 0.5 * self._fatigue_level()
        n = 1
        if p.submovements > 1.0:
            n = max(1, int(round(rng.gauss(p.submovements, 0.5))))
        subs: list[Submovement] = []
        cx, cy = x0, y0
        t0 = onset
        D = math.hypot(tx - x0, ty - y0)
        for k in range(n):
            ex, ey = tx - cx, ty - cy
            frac = 1.0 if k == n - 1 else p.submovement_fraction
            dx, dy = ex * frac, ey * frac
            if k < n - 1 and p.direction_noise > 0:
                a = rng.gauss(0.0, p.direction_noise)
                ca, sa = math.cos(a), math.sin(a)
                dx, dy = ca * dx - sa * dy, sa * dx + ca * dy
            d = math.hypot(dx, dy)
            if n == 1:
                T = movement_time(p, D) * slow
            else:
                # submovements last roughly alike (Krebs 1999); shorter ones slightly faster
                base = movement_time(p, max(D, 1e-3)) * slow
                T = max(p.min_movement_time, base * (0.45 + 0.25 * math.sqrt(d / max(D, 1e-9))))
                T *= rng.uniform(0.85, 1.15)
            subs.append(Submovement(t0, T, dx, dy))
            cx, cy = cx + dx, cy + dy
            t0 += p.submovement_overlap * T
        self._x0, self._y0 = x0, y0
        self._subs = subs
        self.onset_time = onset
        self._active = True
        self._plan_pending = False

    # --- intention ---------------------------------------------------------------------------
    def intention(self, t: float) -> tuple[float, float, float, float, float, float]:
        """Intended hand position, velocity, acceleration (x, y, vx, vy, ax, ay) at time t."""
        if self._pursuit is not None:
            return self._pursuit_intention(t)
        x, y, vx, vy, ax, ay = self._x0, self._y0, 0.0, 0.0, 0.0, 0.0
        for s in self._subs:
            T = s.T
            tau = (t - s.t0) / T
            if tau <= 0.0:
                break  # the pieces start in order (t0 increasing): none of the rest has begun
            if tau >= 1.0:
                x += s.dx
                y += s.dy
                continue
            # min_jerk(tau), inlined (the hot path)
            t2 = tau * tau
            t3 = t2 * tau
            p0 = t3 * (10.0 - 15.0 * tau + 6.0 * t2)
            p1 = 30.0 * t2 * (1.0 - 2.0 * tau + t2)
            p2 = 60.0 * tau - 180.0 * t2 + 120.0 * t3
            iT = 1.0 / T
            dx, dy = s.dx, s.dy
            x += dx * p0
            y += dy * p0
            vx += dx * p1 * iT
            vy += dy * p1 * iT
            ax += dx * p2 * iT * iT
            ay += dy * p2 * iT * iT
        return x, y, vx, vy, ax, ay

    @property
    def plan(self) -> list[Submovement]:
        return list(self._subs)

    def _fatigue_level(self) -> float:
        p = self.params
        if p.fatigue <= 0:
            return 0.0
        return p.fatigue * (1.0 - math.exp(-self._active_time / p.fatigue_time))

    def strength(self) -> float:
        """Current strength factor s(t) = (1 - weakness)(1 - fatigue level)."""
        return (1.0 - self.params.weakness) * (1.0 - self._fatigue_level())

    # --- the hot path ------------------------------------------------------------------------
    def force(self, t: float, x: float, y: float, vx: float, vy: float) -> tuple[float, float]:
        """Force (N) the patient applies to the handle at hand state (x, y, vx, vy), time t.

        Call in increasing time; updates fatigue, spasm and EMG state.
        """
        dt = t - self.t
        if dt < 0.0:
            dt = 0.0
        self.t = t
        self._x, self._y = x, y
        if not self._have_hand:
            self._have_hand = True
            if self.home is None:
                self.home = (x, y)
        p = self.params
        if p is not self._hot_for:  # the parameters as one tuple (rebuilt if replaced)
            self._hot = (p.passive_damping, p.passive, p.weakness, p.fatigue, p.fatigue_time,
                         p.mass, p.stiffness, p.damping, p.max_force, p.tremor_amplitude,
                         2 * math.pi * p.tremor_freq, p.spasticity, p.spasticity_catch,
                         p.spasm_rate)  # fmt: skip
            self._hot_for = p
        (bp, passive, weak, fat, fat_t, m, k, b, fmax, trem, trem_w, spast, catch,
         spasm_rate) = self._hot  # fmt: skip
        fx = -bp * vx
        fy = -bp * vy
        if passive:
            self.last_force = (fx, fy)
            self.last_active_force = (0.0, 0.0)
            self._emg(dt, 0.0, 0.0, 0.0)
            return fx, fy
        if self._plan_pending:
            self._plan()
        ax_ = ay_ = 0.0
        if self._active:
            self._active_time += dt
            s = 1.0 - weak
            if fat > 0.0:
                s *= 1.0 - fat * (1.0 - math.exp(-self._active_time / fat_t))
            xd, yd, vxd, vyd, axd, ayd = self.intention(t)
            ax_ = s * (m * axd + bp * vxd + k * (xd - x) + b * (vxd - vx))
            ay_ = s * (m * ayd + bp * vyd + k * (yd - y) + b * (vyd - vy))
            lim = s * fmax
            mag = math.hypot(ax_, ay_)
            if mag > lim > 0.0:
                ax_ *= lim / mag
                ay_ *= lim / mag
            if trem > 0.0:
                tr = trem * math.sin(trem_w * t + self._tremor_phase)
                ax_ += tr * self._tremor_dir[0]
                ay_ += tr * self._tremor_dir[1]
        fx += ax_
        fy += ay_
        if spast > 0.0:
            sp = math.hypot(vx, vy)
            if sp > catch:
                r = spast * (sp - catch) / sp
                fx -= r * vx
                fy -= r * vy
        sx = sy = 0.0
        if spasm_rate > 0.0:
            if self._spasms or t >= self._next_spasm:
                sx, sy = self._spasm_force(t)
                fx += sx
                fy += sy
            else:
                self.in_spasm = False
        self.last_force = (fx, fy)
        self.last_active_force = (ax_, ay_)
        if dt > 0.0:  # self._emg(dt, ax_, ay_, |spasm|), inlined
            g = p.emg_gain
            co = 0.3 * abs(ax_) + 0.5 * (math.hypot(sx, sy) if sx or sy else 0.0)
            al = dt / (0.05 + dt)
            self._emg1 += al * (g * ((ay_ if ay_ > 0.0 else 0.0) + co) - self._emg1)
            self._emg2 += al * (g * ((-ay_ if ay_ < 0.0 else 0.0) + co) - self._emg2)
        return fx, fy

    def _spasm_force(self, t: float) -> tuple[float, float]:
        if not self._spasms and t < self._next_spasm:
            self.in_spasm = False
            return 0.0, 0.0
        p = self.params
        rng = self._spasm_rng
        while t >= self._next_spasm:
            d = max(0.1, rng.gauss(p.spasm_duration, 0.3 * p.spasm_duration))
            a = max(0.0, rng.gauss(p.spasm_force, 0.3 * p.spasm_force))
            ang = rng.uniform(0.0, 2 * math.pi)
            self._spasms.append((self._next_spasm, d, a, math.cos(ang), math.sin(ang)))
            self._next_spasm += rng.expovariate(p.spasm_rate / 60.0)
        fx = fy = 0.0
        keep = []
        for sp in self._spasms:
            t0, d, a, ux, uy = sp
            u = (t - t0) / d
            if u >= 1.0:
                continue
            keep.append(sp)
            if u > 0.0:
                w = a * math.sin(math.pi * u) ** 2
                fx += w * ux
                fy += w * uy
        self._spasms = keep
        self.in_spasm = bool(keep) and any(t >= s[0] for s in keep)
        return fx, fy

    def _emg(self, dt: float, fx: float, fy: float, spasm: float) -> None:
        """Envelope (uV, before sensor noise): agonist for +y and antagonist for -y with
        co-contraction, low-passed with a 50 ms time constant."""
        g = self.params.emg_gain
        co = 0.3 * abs(fx) + 0.5 * spasm
        a1 = g * (max(0.0, fy) + co)
        a2 = g * (max(0.0, -fy) + co)
        if dt <= 0.0:
            return
        al = dt / (0.05 + dt)
        self._emg1 += al * (a1 - self._emg1)
        self._emg2 += al * (a2 - self._emg2)

    @property
    def emg(self) -> tuple[float, float]:
        """Muscle activity envelope (uV) of the two channels, without sensor noise."""
        return self._emg1, self._emg2

    # --- standalone use ----------------------------------------------------------------------
    def simulate_reach(
        self,
        start,
        target,
        fs: float = 100.0,
        duration: float | None = None,
        dt: float = 1e-3,
    ) -> dict[str, np.ndarray]:
        """Move the free hand (no robot) from ``start`` toward ``target`` shown at t = 0.

        Integrates m a = F_patient(t, x, v) with velocity Verlet at ``dt`` and samples at
        ``fs``. Returns arrays ``t`` (N,), ``pos`` (N, 2), ``vel`` (N, 2), ``speed`` (N,),
        ``force`` (N, 2), ``intended`` (N, 2), ``emg`` (N, 2) and scalars ``onset`` (planned
        movement onset, s), ``target`` (2,), ``start`` (2,).
        """
        x, y = float(start[0]), float(start[1])
        vx = vy = 0.0
        self.t = 0.0
        self._x, self._y = x, y
        self._have_hand = True
        if self.home is None:
            self.home = (x, y)
        self.show_target(target, t=0.0)
        self._plan()
        if duration is None:
            end = max(s.t0 + s.T for s in self._subs)
            duration = end + 0.5
        m = self.params.mass
        n_steps = int(round(duration / dt))
        every = max(1, int(round(1.0 / (fs * dt))))
        out_n = n_steps // every + 1
        T = np.empty(out_n)
        P = np.empty((out_n, 2))
        V = np.empty((out_n, 2))
        F = np.empty((out_n, 2))
        I = np.empty((out_n, 2))
        E = np.empty((out_n, 2))
        t = 0.0
        fx, fy = self.force(t, x, y, vx, vy)
        ax, ay = fx / m, fy / m
        j = 0
        for i in range(n_steps + 1):
            if i % every == 0 and j < out_n:
                T[j] = t
                P[j] = x, y
                V[j] = vx, vy
                F[j] = fx, fy
                I[j] = self.intention(t)[:2]
                E[j] = self._emg1, self._emg2
                j += 1
            if i == n_steps:
                break
            hvx, hvy = vx + 0.5 * dt * ax, vy + 0.5 * dt * ay
            x += dt * hvx
            y += dt * hvy
            t = (i + 1) * dt
            fx, fy = self.force(t, x, y, vx + dt * ax, vy + dt * ay)
            ax, ay = fx / m, fy / m
            vx, vy = hvx + 0.5 * dt * ax, hvy + 0.5 * dt * ay
        return {
            "t": T[:j],
            "pos": P[:j],
            "vel": V[:j],
            "speed": np.hypot(V[:j, 0], V[:j, 1]),
            "force": F[:j],
            "intended": I[:j],
            "emg": E[:j],
            "onset": float(self.onset_time or 0.0),
            "target": np.asarray(target, dtype=float),
            "start": np.asarray(start, dtype=float),
        }
