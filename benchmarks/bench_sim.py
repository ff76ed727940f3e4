"""Simulator speed: simulated seconds per wall second in lock-step virtual time.

250 Hz control ticks, each: command(tau) -> advance(4 ms) at 1 kHz physics -> sensors(), with a
virtual patient reaching between targets. Baseline, in the same process: the same model (the
simulator's own acceleration function, patient included) integrated per tick with
scipy.integrate.solve_ivp (RK45, rtol 1e-6). Prints the ratio.
"""

from __future__ import annotations

import math
import time

import numpy as np
from rehabdata.drivers.patient import VirtualPatient
from rehabdata.drivers.physics import RobotSim
from scipy.integrate import solve_ivp

from rehabdata.config import Config, serial2r_config

RATE = 250.0


def _targets(sim: RobotSim):
    p0 = sim.truth()["hand_pos"]
    return [p0 + 0.1 * np.array([math.cos(a), math.sin(a)]) for a in np.linspace(0, 6, 8)]


def run_sim(cfg: Config, seconds: float) -> float:
    """Simulated seconds per wall second of the lock-step loop."""
    pat = VirtualPatient("moderate", seed=1)
    sim = RobotSim(cfg, patient=pat, seed=1)
    targets = _targets(sim)
    ticks = int(seconds * RATE)
    period = 1.0 / RATE
    t0 = time.perf_counter()
    for i in range(ticks):
        if i % 500 == 0:
            pat.show_target(targets[(i // 500) % len(targets)])
        sim.command((0.05 * math.sin(i * 0.01), 0.0), True)
        sim.advance(period)
        sim.sensors()
    return seconds / (time.perf_counter() - t0)


def run_solve_ivp(cfg: Config, seconds: float) -> float:
    pat = VirtualPatient("moderate", seed=1)
    sim = RobotSim(cfg, patient=pat, seed=1)
    targets = _targets(sim)
    ticks = int(seconds * RATE)
    period = 1.0 / RATE

    def f(t, y):
        a1, a2 = sim._accel(t, y[0], y[1], y[2], y[3])
        return (y[2], y[3], a1, a2)

    y = np.array([sim.q1, sim.q2, sim.v1, sim.v2])
    t = 0.0
    t0 = time.perf_counter()
    for i in range(ticks):
        if i % 500 == 0:
            pat.show_target(targets[(i // 500) % len(targets)])
        sim.command((0.05 * math.sin(i * 0.01), 0.0), True)
        sol = solve_ivp(f, (t, t + period), y, rtol=1e-6, atol=1e-9)
        y = sol.y[:, -1]
        t += period
        sim.q1, sim.q2, sim.v1, sim.v2 = y
        sim.t = t
        sim.sensors()
    return seconds / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> dict:
    seconds = 20.0
    out: dict = {}
    for name, cfg in (("fivebar", Config()), ("serial2r_vertical", serial2r_config("vertical"))):
        rate = run_sim(cfg, seconds)
        out[f"{name}_x_realtime"] = round(rate, 1)
        out[f"{name}_us_per_physics_step"] = round(1e6 / (rate * 1000.0), 2)
        print(f"{name}: {rate:.1f} x real time (250 Hz control, 1 kHz physics, patient)")
    base = run_solve_ivp(Config(), 4.0)
    out["fivebar_solve_ivp_x_realtime"] = round(base, 2)
    out["ratio_vs_solve_ivp"] = round(out["fivebar_x_realtime"] / base, 1)
    print(f"baseline solve_ivp RK45: {base:.2f} x real time")
    print(f"ratio: {out['ratio_vs_solve_ivp']:.1f} x faster (target: >= 50 x real time)")
    sim = RobotSim(Config(), patient=VirtualPatient(seed=0))
    n = 5000
    t0 = time.perf_counter()
    for _ in range(n):
        sim.sensors()
    out["sensors_us"] = round((time.perf_counter() - t0) / n * 1e6, 1)
    print(f"sensors(): {out['sensors_us']} us per call")
    return out


if __name__ == "__main__":
    main()
