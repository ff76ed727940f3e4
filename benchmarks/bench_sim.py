"""Simulator speed: simulated seconds per wall second in lock-step virtual time.

1. Physics alone: 250 Hz control ticks, each command(tau) -> advance(4 ms) at 1 kHz physics ->
   sensors(), with a moderate virtual patient reaching between targets. Baseline, in the same
   process: the same model (the simulator's own acceleration function, patient included)
   integrated per tick with scipy.integrate.solve_ivp (RK45, rtol 1e-6).
2. Emulator + driver in lock-step (virtual time, emulator in process): the real BoardDriver's
   step() (torque frame -> firmware -> 4 ms of physics -> state frame) at 250 Hz, over the
   ``direct`` transport and over a pseudo-terminal. Baseline, in the same process and rounds:
   the same loop on the reference (un-fused) path, ``RobotSim._accel_ref`` (separate
   kinematics, stops and patient calls) and array ``sensors()`` in the firmware instead of
   ``sensor_values()``.

Rounds alternate baseline and candidate; medians are printed (2 shared cores: noisy).
Target (issue 3): >= 50 x real time.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np
from scipy.integrate import solve_ivp

from rehabdata.config import Config, serial2r_config
from rehabdata.drivers.patient import VirtualPatient
from rehabdata.drivers.physics import RobotSim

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


def _targets_xy(i: int) -> tuple[float, float]:
    a = 0.75 * (i // 500)
    return (0.0 + 0.1 * math.cos(a), 0.35 + 0.1 * math.sin(a))


def run_lockstep(
    cfg: Config, seconds: float, transport: str, reference: bool = False
) -> tuple[float, float]:
    """BoardDriver.step() against the in-process emulator: simulated seconds per wall second,
    and per CPU second of this process (both threads with the pty; less hurt by other load)."""
    from rehabdata.drivers.board import BoardDriver
    from rehabdata.drivers.emulator import FirmwareEmulator

    sim = RobotSim(cfg, patient=VirtualPatient("moderate", seed=1), seed=1)
    if reference:
        sim._accel = sim._accel_ref
    emu = FirmwareEmulator(sim, cfg, transport=transport, seed=1)
    if reference:
        emu._sensor_values = None  # the firmware reads sensors() (numpy arrays)
    board = BoardDriver(emu.start(), cfg, clock=emu)
    try:
        board.open()
        board.zero()
        ticks = int(seconds * cfg.control.rate_hz)
        c0 = time.process_time()
        t0 = time.perf_counter()
        for i in range(ticks):
            if i % 500 == 0:
                emu.show_target(_targets_xy(i))
            board.step((0.05 * math.sin(i * 0.01), 0.0))
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
    finally:
        board.close()
        emu.stop()
    return seconds / wall, seconds / max(cpu, 1e-9)


def bench_lockstep(rounds: int = 3, seconds: float = 10.0) -> dict:
    cfg = Config()
    runs: dict[str, list[float]] = {}
    for _ in range(rounds):
        for transport in ("direct", "pty"):
            for ref in (True, False):
                key = f"{transport}_{'reference' if ref else 'fast'}"
                wall, cpu = run_lockstep(cfg, seconds, transport, ref)
                runs.setdefault(key, []).append(wall)
                runs.setdefault(key + "_cpu", []).append(cpu)
        runs.setdefault("physics", []).append(run_sim(cfg, seconds))
    out: dict = {}
    phys = statistics.median(runs["physics"])
    out["lockstep_physics_alone_x_realtime"] = round(phys, 1)
    print(f"physics alone (fivebar, moderate patient): {phys:.1f} x real time")
    for transport in ("direct", "pty"):
        fast = runs[f"{transport}_fast"]
        ref = runs[f"{transport}_reference"]
        ratio = statistics.median(f / r for f, r in zip(fast, ref, strict=True))
        med = statistics.median(fast)
        out[f"lockstep_{transport}_x_realtime"] = round(med, 1)
        out[f"lockstep_{transport}_x_realtime_min"] = round(min(fast), 1)
        out[f"lockstep_{transport}_reference_x_realtime"] = round(statistics.median(ref), 1)
        out[f"lockstep_{transport}_ratio_vs_reference"] = round(ratio, 2)
        out[f"lockstep_{transport}_meets_50x"] = med >= 50.0
        cpu = statistics.median(runs[f"{transport}_fast_cpu"])
        cpu_ref = statistics.median(runs[f"{transport}_reference_cpu"])
        out[f"lockstep_{transport}_sim_s_per_cpu_s"] = round(cpu, 1)
        out[f"lockstep_{transport}_reference_sim_s_per_cpu_s"] = round(cpu_ref, 1)
        print(
            f"emulator+driver lock-step ({transport}): {med:.1f} x real time "
            f"(min {min(fast):.1f}; reference path {statistics.median(ref):.1f} x, "
            f"ratio {ratio:.2f}; >= 50 x: {'yes' if med >= 50 else 'NO'}); "
            f"per CPU second {cpu:.1f} x (reference {cpu_ref:.1f} x)"
        )
    return out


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
    t0 = time.perf_counter()
    for _ in range(n):
        sim.sensor_values()
    out["sensor_values_us"] = round((time.perf_counter() - t0) / n * 1e6, 1)
    print(f"sensor_values(): {out['sensor_values_us']} us per call (the firmware's path)")
    out.update(bench_lockstep())
    return out


if __name__ == "__main__":
    main()
