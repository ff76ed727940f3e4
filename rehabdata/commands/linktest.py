"""``rehab link-test``: run the real board driver against the firmware emulator (or a board).

With ``--sim`` the emulator runs in this process in wall-clock time behind a pseudo-terminal
(the driver opens it like ``/dev/ttyACM0``), optionally with injected faults; a simple loop
with absolute deadlines holds the robot where it started with a joint-space PD (or sends zero
torque) and the command reports what the driver and the emulated board counted.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import math
import os
import sys
import time
from typing import Any

from rehabdata.cli import add_json, seed_arg
from rehabdata.config import load_config
from rehabdata.errors import UserError
from rehabdata.schema import Fault


def _hold_loop(
    board: Any,
    seconds: float,
    rate: float,
    kp: float,
    kd: float,
    bias: float,
    max_tau: float = math.inf,
) -> dict[str, Any]:
    """Absolute-deadline loop (sleep only: the emulator thread needs the GIL).

    Holds the start pose with a joint PD plus a constant ``bias`` torque, so the torque is never
    exactly zero and the watchdog measurement means something; each joint's torque is clipped
    to ``max_tau`` (the config's ``safety.max_joint_torque``).
    """
    from rehabdata.drivers.protocol import Status

    period_ns = round(1e9 / rate)
    now = time.monotonic_ns
    t_end = now() + round(seconds * 1e9)
    t_next = now()
    q_hold = None
    q_prev = None
    t_prev = 0
    overruns = 0
    rezeros = 0
    late_max = 0
    ticks = 0
    while True:
        t = now()
        if t >= t_end:
            break
        s = board.latest()
        tau = (0.0, 0.0)
        if board.faults & Fault.BOARD_FAULT and board.offsets is None and board.link.connected:
            try:
                board.zero(timeout_s=0.2)
                rezeros += 1
                q_hold = q_prev = None
            except Exception:  # noqa: BLE001 - try again next tick
                pass
        if s is not None and board.offsets is not None and s.status & Status.ZEROED:
            q = board.joint_angles(s)
            if q_hold is None:
                q_hold = q
            qd = (0.0, 0.0)
            if q_prev is not None and s.rx_ns > t_prev:
                dt = (s.rx_ns - t_prev) * 1e-9
                qd = ((q[0] - q_prev[0]) / dt, (q[1] - q_prev[1]) / dt)
            if s.rx_ns != t_prev:
                q_prev, t_prev = q, s.rx_ns
            t0 = bias + kp * (q_hold[0] - q[0]) - kd * qd[0]
            t1 = bias + kp * (q_hold[1] - q[1]) - kd * qd[1]
            tau = (min(max(t0, -max_tau), max_tau), min(max(t1, -max_tau), max_tau))
        board.send_torque(tau, True)
        ticks += 1
        t_next += period_ns
        t = now()
        late = t - t_next
        if late > 0:
            overruns += 1
            late_max = max(late_max, late)
            if late > period_ns:
                t_next = t  # resynchronise rather than catch up
        else:
            time.sleep((t_next - t) * 1e-9)
    return {"ticks": ticks, "overruns": overruns, "late_max_ms": late_max / 1e6, "rezeros": rezeros}


def _realtime() -> tuple[int, int] | None:
    """Ask for SCHED_FIFO (inherited by the emulator started later); the old policy, or None."""
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        return old
    except (AttributeError, PermissionError, OSError):
        return None


def _restore(old: tuple[int, int] | None) -> None:
    if old is not None:
        try:
            os.sched_setscheduler(0, old[0], os.sched_param(old[1]))
        except OSError:
            pass


def _run(args: argparse.Namespace) -> dict[str, Any]:
    from rehabdata.drivers.emulator import parse_faults

    if args.seconds <= 0 or not math.isfinite(args.seconds):
        raise UserError(f"--seconds {args.seconds}: must be a positive number")
    if not 10 <= args.rate <= 2000:
        raise UserError(f"--rate {args.rate}: must be in [10, 2000] Hz")
    if args.sim and args.port:  # (one of the two would be ignored)
        raise UserError("--sim and --port: give one (--sim runs the emulator, --port a board)")
    if not args.sim:
        given = [
            o
            for o, v in (
                ("--inject", args.inject),
                ("--process", args.process),
                ("--transport", args.transport),
                ("--seed", args.seed),
            )
            if v is not None and v is not False
        ]
        if given:  # (options of the emulator, which a board run would ignore)
            verb = "needs" if len(given) == 1 else "need"
            raise UserError(f"{' and '.join(given)} {verb} --sim (options of the emulator)")
    args.transport = args.transport or "pty"
    args.seed = 0 if args.seed is None else args.seed
    cfg = load_config(args.config)
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, rate_hz=args.rate))
    limit = cfg.safety.max_joint_torque
    for name, v, hi in (("--kp", args.kp, 50.0), ("--kd", args.kd, 5.0)):
        if not 0.0 <= v <= hi:  # (NaN fails too)
            raise UserError(f"{name} {v:g}: must be in [0, {hi:g}]")
    if not abs(args.bias) <= limit:
        raise UserError(f"--bias {args.bias:g}: must be within +-{limit:g} N m (safety limit)")
    faults = parse_faults(args.inject)
    faults.check_within(args.seconds, f"--inject {args.inject}")
    old_policy = _realtime() if cfg.control.realtime and not args.no_realtime else None
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)  # the emulator thread must not hold the GIL for 5 ms
    gc.collect()
    gc.freeze()
    try:
        return _run_with(args, cfg, faults, old_policy is not None)
    finally:
        gc.unfreeze()
        sys.setswitchinterval(old_switch)
        _restore(old_policy)


def _run_with(args: argparse.Namespace, cfg: Any, faults: Any, realtime: bool) -> dict[str, Any]:
    from rehabdata.drivers.board import BoardDriver
    from rehabdata.drivers.emulator import EmulatorProcess, emulator_for

    if not args.sim:
        url = args.port or cfg.link.port
        emu = None
    elif args.process:
        emu = EmulatorProcess(
            cfg, seed=args.seed, transport=args.transport, time_mode="wall", faults=args.inject
        )
        url = emu.start()
    else:
        emu = emulator_for(
            cfg, seed=args.seed, transport=args.transport, time_mode="wall", faults=faults
        )
        url = emu.start()
    board = BoardDriver(url, cfg)
    try:
        info = board.open()
        board.zero()
        kp, kd, bias = (0.0, 0.0, 0.0) if args.zero_torque else (args.kp, args.kd, args.bias)
        loop = _hold_loop(board, args.seconds, args.rate, kp, kd, bias, cfg.safety.max_joint_torque)
        rep = emu.pause() if emu is not None else None  # no more states; drain the wire
        # until nothing has come for 50 ms (at least 0.1 s, at most 2 s: a host that stalls
        # this process must not leave a state counted as lost in the pipe)
        t0 = time.monotonic()
        t_last = t0
        while True:
            if board.receive():
                t_last = time.monotonic()
            t = time.monotonic()
            if (t - t0 >= 0.1 and t - t_last >= 0.05) or t - t0 >= 2.0:
                break
            time.sleep(0.002)
        st = board.stats_dict()  # (no latest(): the quiet board would count as a fault)
    finally:
        board.close()
        if emu is not None:
            emu.stop()
    if rep is None and emu is not None:
        rep = emu.report()
    out: dict[str, Any] = {
        "port": url,
        "seconds": args.seconds,
        "rate_hz": args.rate,
        "inject": args.inject or "",
        "realtime": realtime,
        "firmware": info.firmware,
        "robot_type": info.robot_type,
        "emulator": ("process" if args.process else "thread") if emu else None,
        "frames_sent": rep["states_sent"] if rep else None,
        "frames_received": st["states"],
        "emulator_write_failures": rep.get("write_failures", 0) if rep else None,
        "lost_frames": (rep["states_sent"] - st["states"]) if rep else st["drops"],
        "crc_errors": st["crc_errors"],
        "bad_frames": st["bad_frames"],
        "sequence_gaps": st["sequence_gaps"],
        "drops": st["drops"],
        "reconnects": st["reconnects"],
        "disconnects": st["disconnects"],
        "rtt_ms_mean": st["rtt_ms_mean"],
        "rtt_ms_max": st["rtt_ms_max"],
        "commands_sent": st["commands_sent"],
        "blocked_commands": st["blocked_commands"],
        "fault_events": st["fault_events"],
        "board_resets": st["board_resets"],
        **{f"loop_{k}": v for k, v in loop.items()},
        "fault_reasons": sorted({r for _, f, r in board.fault_log if f and r})[:12],
    }
    if rep is not None:
        out.update(
            watchdog_trips=rep["watchdog_trips"],
            max_torque_after_link_loss_ms=rep["max_torque_after_link_loss_ms"],
            link_loss_episodes=rep["link_loss_episodes"],
            watchdog_trips_at_s=rep["watchdog_trips_at_s"],
            board_commands_received=rep["commands"],
            board_bad_frames_in=rep["bad_frames_in"],
            injected={
                k: rep[k]
                for k in (
                    "bits_flipped",
                    "frames_dropped_out",
                    "frames_dropped_in",
                    "frames_delayed",
                    "disconnects",
                    "resets",
                )
            },
        )
    else:
        out.update(watchdog_trips=None, max_torque_after_link_loss_ms=None)
    return out


def _render(result: dict[str, Any], args: argparse.Namespace) -> None:
    keys = (
        "frames_sent",
        "frames_received",
        "lost_frames",
        "crc_errors",
        "sequence_gaps",
        "reconnects",
        "watchdog_trips",
        "max_torque_after_link_loss_ms",
        "rtt_ms_mean",
    )
    print(f"link test on {result['port']} ({result['seconds']:g} s at {result['rate_hz']:g} Hz)")
    for k in keys:
        v = result.get(k)
        print(f"  {k}: {v:.3g}" if isinstance(v, float) else f"  {k}: {v}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "link-test",
        help="run the board driver against the firmware emulator (or a board) and count faults",
    )
    p.add_argument("--sim", action="store_true", help="use the firmware emulator over a pty")
    p.add_argument("--port", metavar="URL", help="real board port (default: link.port)")
    p.add_argument("--seconds", type=float, default=5.0, help="how long to run (s)")
    p.add_argument("--inject", metavar="SPEC", help="faults, e.g. bitflip=1e-3,disconnect@3")
    p.add_argument("--rate", type=float, default=250.0, help="control rate (Hz)")
    p.add_argument("--transport", choices=("pty", "socket"), help="with --sim (default pty)")
    p.add_argument("--process", action="store_true", help="run the emulator in its own process")
    p.add_argument("--config", metavar="FILE", help="config file (default: built-in defaults)")
    p.add_argument("--seed", type=seed_arg, help="with --sim: the emulator's seed (default 0)")
    p.add_argument("--kp", type=float, default=2.0, help="hold-position stiffness (N m/rad)")
    p.add_argument("--kd", type=float, default=0.05, help="hold-position damping (N m s/rad)")
    p.add_argument("--bias", type=float, default=0.05, help="constant joint torque (N m)")
    p.add_argument("--no-realtime", action="store_true", help="do not ask for SCHED_FIFO")
    p.add_argument("--zero-torque", action="store_true", help="send zero torque only")
    add_json(p)
    p.set_defaults(func=_run, render=_render)
