"""``rehab bench estimator``: score the encoder + IMU fusion on simulated ground truth.

The simulator (:class:`rehabdata.drivers.physics.RobotSim`) runs with a virtual patient reaching
between targets on a free (zero-torque) robot; every control period the quantised encoders and the
noisy, biased accelerometers are fed to :class:`rehabdata.estimation.JointEstimator` (after the
start-up procedure of the loop: bias from a rest window), and the estimates are compared with the
simulator's truth at the same instant. The baseline is the backward finite difference of the
encoder angle, the causal velocity a loop without fusion would use.

Angles are scored against the motor-side angle the encoder measures (the filter cannot see
gearbox backlash); velocities against the link velocity.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from rehabdata.cli import add_json, seed_arg
from rehabdata.config import Config, load_config
from rehabdata.errors import UserError
from rehabdata.estimation import JointKalman, JointNoise, rest_bias


def simulate(cfg: Config, seconds: float, seed: int = 0) -> dict[str, np.ndarray]:
    """Sensor samples and truth at the control rate from the simulator with a moving patient."""
    from rehabdata.drivers.patient import VirtualPatient
    from rehabdata.drivers.physics import RobotSim

    rate = cfg.control.rate_hz
    dt = 1.0 / rate
    patient = VirtualPatient(seed=seed)
    sim = RobotSim(cfg, patient=patient, seed=seed)
    sim.command(np.zeros(2), False)
    home = np.asarray(sim.truth()["hand_pos"], float)
    rng = np.random.default_rng(seed)
    n = round(seconds * rate)
    out = {k: np.zeros((n, 2)) for k in ("counts", "tan", "q", "motor", "qd", "qdd")}
    axis = cfg.estimator.imu_axis
    next_target, shown = 0.5, False
    for k in range(n):
        t = k * dt
        if t >= next_target:
            if shown:
                patient.show_target(None)
                next_target = t + rng.uniform(0.3, 0.8)
            else:
                d = rng.uniform(0.05, 0.10)
                a = rng.uniform(0, 2 * math.pi)
                patient.show_target(home + d * np.array([math.cos(a), 0.6 * math.sin(a)]))
                next_target = t + rng.uniform(1.2, 2.0)
            shown = not shown
        sim.advance(dt)
        s = sim.sensors()
        tr = sim.truth()
        out["counts"][k] = s.encoder_counts
        out["tan"][k] = s.imu_accel[axis], s.imu_accel[3 + axis]
        out["q"][k], out["motor"][k] = tr["q"], tr["motor_angle"]
        out["qd"][k], out["qdd"][k] = tr["qd"], tr["qdd"]
    return out


def score_estimator(
    cfg: Config | None = None, seconds: float = 60.0, seed: int = 0
) -> dict[str, Any]:
    """The figures of ``rehab bench estimator`` (see the module docstring)."""
    cfg = cfg or Config()
    dt = 1.0 / cfg.control.rate_hz
    data = simulate(cfg, seconds, seed)
    noise = JointNoise.from_config(cfg)
    q_step = noise.encoder_step
    angle = data["counts"] * q_step
    rest = max(2, round(0.2 / dt))
    e = cfg.estimator
    filters = [
        JointKalman(
            noise,
            dt,
            gate_probability=e.gate_probability,
            dt_tolerance=e.dt_tolerance,
            use_steady_state=e.steady_state,
        )
        for _ in range(2)
    ]
    n = len(angle)
    est = np.zeros((n, 2, 3))
    for i, f in enumerate(filters):
        f.reset(angle[0, i], rest_bias(data["tan"][:rest, i]))
        for k in range(1, n):
            f.step(dt, angle[k, i], data["tan"][k, i])
            est[k, i] = f.theta, f.omega, f.alpha
    s = slice(max(rest, round(1.0 / dt)), None)  # score after one second
    fd = np.zeros_like(angle)
    fd[1:] = np.diff(angle, axis=0) / dt
    vel_kf = float(np.sqrt(np.mean((est[s, :, 1] - data["qd"][s]) ** 2)))
    vel_fd = float(np.sqrt(np.mean((fd[s] - data["qd"][s]) ** 2)))
    ang_kf = float(np.sqrt(np.mean((est[s, :, 0] - data["motor"][s]) ** 2)))
    ang_link = float(np.sqrt(np.mean((est[s, :, 0] - data["q"][s]) ** 2)))
    acc_kf = float(np.sqrt(np.mean((est[s, :, 2] - data["qdd"][s]) ** 2)))
    step_fast, step_full, step_floats = step_costs(noise, dt, angle[:, 0], data["tan"][:, 0])
    stats = {f"joint{i + 1}": f.stats.to_dict() for i, f in enumerate(filters)}
    return {
        "velocity_rmse_kf": vel_kf,
        "velocity_rmse_finite_difference": vel_fd,
        "velocity_rmse_ratio": vel_kf / vel_fd if vel_fd > 0 else math.nan,
        "angle_rmse_kf_rad": ang_kf,
        "angle_rmse_counts": ang_kf / q_step,
        "encoder_count_rad": q_step,
        "angle_rmse_vs_link_rad": ang_link,
        "acceleration_rmse_kf": acc_kf,
        "speed_rms_true": float(np.sqrt(np.mean(data["qd"][s] ** 2))),
        "step_us_steady_state": step_fast,
        "step_us_filterpy": step_full,
        "step_us_full_floats": step_floats,
        "step_speedup": step_full / step_fast if step_fast > 0 else math.nan,
        "seconds": seconds,
        "rate_hz": cfg.control.rate_hz,
        "jerk_psd": cfg.estimator.jerk_psd,
        "innovation": stats,
    }


def step_costs(noise: JointNoise, dt: float, angle: np.ndarray, tan: np.ndarray) -> tuple:
    """Microseconds per step: the steady-state fast path, filterpy's predict + update, and the
    full filter in plain floats (the loop's engine)."""
    from filterpy.kalman import KalmanFilter

    from rehabdata.estimation import (
        measurement_matrix,
        measurement_noise,
        process_noise,
        transition,
    )

    m = min(len(angle), 5000)
    f = JointKalman(noise, dt)
    f.start_steady(np.array([angle[0], 0.0, 0.0, 0.0]))
    ang, acc = angle[:m].tolist(), tan[:m].tolist()
    best_fast = math.inf
    for _ in range(3):
        f.start_steady(np.array([ang[0], 0.0, 0.0, 0.0]))
        t0 = time.perf_counter()
        for a, b in zip(ang, acc, strict=True):
            f.step(dt, a, b)
        best_fast = min(best_fast, (time.perf_counter() - t0) / m * 1e6)
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F, kf.Q = transition(dt), process_noise(dt, noise)
    kf.H, kf.R = measurement_matrix(noise.imu_radius), measurement_noise(noise)
    kf.x = np.array([[ang[0]], [0.0], [0.0], [0.0]])
    kf.P = f.ss.P_post.copy()
    z = np.column_stack([angle[:m], tan[:m]])
    mm = min(m, 2000)
    t0 = time.perf_counter()
    for k in range(mm):
        kf.predict()
        kf.update(z[k])
    full = (time.perf_counter() - t0) / mm * 1e6
    g = JointKalman(noise, dt, use_steady_state=False)  # the full filter on every step
    g.start_steady(np.array([ang[0], 0.0, 0.0, 0.0]))
    t0 = time.perf_counter()
    for a, b in zip(ang[:mm], acc[:mm], strict=True):
        g.step(dt, a, b)
    floats = (time.perf_counter() - t0) / mm * 1e6
    return best_fast, full, floats


def _estimator(args: argparse.Namespace) -> dict[str, Any]:
    if not 2.0 <= args.seconds <= 3600.0:  # (NaN fails too; the score starts after 1 s)
        raise UserError(f"--seconds {args.seconds:g}: must be in [2, 3600]")
    return score_estimator(load_config(args.config), seconds=args.seconds, seed=args.seed)


def _render_estimator(r: dict[str, Any], args: argparse.Namespace) -> None:
    print(f"estimator on {r['seconds']:g} s of simulated patient movement at {r['rate_hz']:g} Hz")
    print(
        f"  velocity RMSE   KF {r['velocity_rmse_kf']:.5f} rad/s, finite difference "
        f"{r['velocity_rmse_finite_difference']:.5f} rad/s, ratio {r['velocity_rmse_ratio']:.3f}"
    )
    print(
        f"  angle RMSE      KF {r['angle_rmse_kf_rad']:.3e} rad = {r['angle_rmse_counts']:.2f} "
        f"encoder counts"
    )
    print(
        f"  step cost       steady state {r['step_us_steady_state']:.2f} us, filterpy "
        f"{r['step_us_filterpy']:.1f} us ({r['step_speedup']:.0f}x), full filter in floats "
        f"{r['step_us_full_floats']:.1f} us"
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks of the core (estimator)")
    bs = p.add_subparsers(dest="bench_command", metavar="WHAT", parser_class=type(p))
    bs.required = True
    e = bs.add_parser("estimator", help="score the Kalman fusion on simulated ground truth")
    e.add_argument("--seconds", type=float, default=60.0, help="simulated time (60)")
    e.add_argument("--seed", type=seed_arg, default=0)
    e.add_argument("--config", metavar="FILE", help="config file (default: built-in defaults)")
    add_json(e)
    e.set_defaults(func=_estimator, render=_render_estimator)
