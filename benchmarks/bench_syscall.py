"""What a system call costs the tick: a 24-byte write to a pty (the torque command's size, a
reader process on another CPU, as the emulator) and ``getpid``, after a pause like the loop's
against back to back (the baseline, in the same process), at SCHED_FIFO on the loop's CPU.

The pauses: 4 ms asleep; 3.6 ms of the loop's kind of spin (a non-blocking read of the port every
100 us up to 200 us before the write); and that spin with an idle delimiter (a lone 0x00, which
the board skips) written ``--idle-lead-us`` (300) before. Back to back is 50 us after the last
write (the reader keeps up). On the VM of 2026-12-19 a write took 46-51 us after 4 ms asleep
and 1.6-6.3 us back to back; ``getpid`` 15-17 us after 4 ms asleep and 0.34-0.38 us back to
back (docs/realtime.md). Linux only (ptys, CPU affinity); about 20 s.
"""

from __future__ import annotations

import argparse
import fcntl
import multiprocessing as mp
import os
import pty
import time
import tty

import numpy as np

from rehabdata import rt

FRAME = bytes(24)


def _drain(fd: int, cpu: int | None) -> None:
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    while True:
        try:
            if not os.read(fd, 4096):
                return
        except OSError:
            return


def _spin_until(t_ns: int, fd: int | None = None, last_poll_ns: int = 0) -> None:
    pc = time.perf_counter_ns
    next_poll = 0
    while (now := pc()) < t_ns:
        if fd is not None and next_poll <= now < last_poll_ns:
            try:
                os.read(fd, 4096)
            except BlockingIOError:
                pass
            next_poll = now + 100_000


def _stats(x: list[int]) -> dict[str, float]:
    a = np.asarray(x, float) * 1e-3
    return {"median_us": float(np.median(a)), "p90_us": float(np.percentile(a, 90))}


def measure(n: int, idle_lead_us: float) -> dict:
    cpus = rt.usable_cpus()
    loop_cpu = rt.default_cpu()
    other = next((c for c in cpus if c != loop_cpu), None)
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    fcntl.fcntl(slave, fcntl.F_SETFL, fcntl.fcntl(slave, fcntl.F_GETFL) | os.O_NONBLOCK)
    wfd = os.open(os.ttyname(slave), os.O_WRONLY | os.O_NOCTTY)  # blocking, for the writes
    reader = mp.get_context("fork").Process(target=_drain, args=(master, other), daemon=True)
    reader.start()
    rep = rt.acquire(cpu=-1, keep_awake=False, lock_memory=False, freeze_gc=True)
    pc = time.perf_counter_ns
    out: dict = {"realtime": rep.to_dict()}
    try:
        runs: dict[str, list[int]] = {}
        for mode in ("back_to_back", "after_sleep", "after_spin", "after_spin_idle_write"):
            w: list[int] = []
            for _ in range(n):
                if mode == "back_to_back":  # 50 us after the last (the reader keeps up)
                    _spin_until(pc() + 50_000)
                elif mode == "after_sleep":
                    time.sleep(0.004)
                else:
                    t = pc() + 3_600_000
                    last = t - 200_000
                    if mode == "after_spin_idle_write":
                        idle_at = t - int(idle_lead_us * 1e3)
                        _spin_until(idle_at, slave, last)
                        os.write(wfd, b"\x00")
                    _spin_until(t, slave, last)
                t0 = pc()
                os.write(wfd, FRAME)
                w.append(pc() - t0)
            runs[mode] = w
        g_b2b, g_sleep = [], []
        for _ in range(n):
            t0 = pc()
            os.getpid()
            g_b2b.append(pc() - t0)
        for _ in range(n):
            time.sleep(0.004)
            t0 = pc()
            os.getpid()
            g_sleep.append(pc() - t0)
        out["pty_write"] = {k: _stats(v) for k, v in runs.items()}
        out["getpid"] = {"back_to_back": _stats(g_b2b), "after_sleep": _stats(g_sleep)}
    finally:
        rt.release(rep)
        os.close(wfd)
        os.close(slave)
        reader.join(2.0)
        if reader.is_alive():
            reader.terminate()
        os.close(master)
    return out


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench_syscall")
    ap.add_argument("--writes", type=int, default=1000, help="writes per case")
    ap.add_argument("--idle-lead-us", type=float, default=300.0)
    args, _ = ap.parse_known_args(argv)
    if not hasattr(os, "sched_setaffinity"):
        print("  needs Linux (ptys and CPU affinity): skipped")
        return {"skipped": "not Linux"}
    r = measure(args.writes, args.idle_lead_us)
    print(f"  real-time: {r['realtime']}")
    base = r["pty_write"]["back_to_back"]["median_us"]
    print(f"  {'24-byte pty write':34s} {'median us':>10s} {'p90 us':>8s} {'ratio':>7s}")
    for k, v in r["pty_write"].items():
        label = (
            k
            if k != "after_spin_idle_write"
            else f"after_spin, idle {args.idle_lead_us:g} us before"
        )
        print(
            f"  {label:34s} {v['median_us']:10.1f} {v['p90_us']:8.1f} {v['median_us'] / base:7.1f}"
        )
    g = r["getpid"]
    gb = g["back_to_back"]["median_us"]
    for k, v in g.items():
        print(
            f"  getpid {k:27s} {v['median_us']:10.2f} {v['p90_us']:8.2f} {v['median_us'] / gb:7.1f}"
        )
    return r
