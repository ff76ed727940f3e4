"""Host stalls: the VM the tests run on is held up by its host now and then. Measured here
(2026-12-16): 5-36 ms at a time, up to about twice a second. A latency measured across such a
stall says nothing of our code.

:class:`HostStalls` runs a small process at SCHED_FIFO 90 that wakes every millisecond and keeps
each wake-up more than ``min_ms`` late (at that priority nothing of ours can delay it: only the
host, or the kernel; it keeps off the last CPU, the control loop's). A test may repeat a
measurement whose window overlaps one, and must say so::

    with HostStalls() as stalls:
        ...                                     # measure from t0 to t1 (monotonic ns)
    hit = stalls.overlapping(t0, t1)            # [ms, ...]; [] when none, or when not able

Without permission for SCHED_FIFO it sees nothing (``able`` is False): the test then judges every
measurement as it is.

What it sees is its own vCPU's wake-ups, and that vCPU is mostly idle: a halted vCPU is woken by
the host, late when the host is busy. On 2026-12-17 it saw 18-35 late wake-ups a second with
its CPU idle and 3 a second with a spinner keeping that CPU busy. So it overcounts
what a busy CPU (a spinning control loop's) loses; a stall it reports is a host that was busy
then, not always a frozen VM.

Load this file like ``tests/browser.py`` (importlib), it is not a package.
"""

from __future__ import annotations

import json
import subprocess
import sys

_CODE = r"""
import json, os, select, sys, time
cpus = sorted(os.sched_getaffinity(0))
if len(cpus) > 1:  # the stalls freeze every vCPU at once: one is enough to watch
    os.sched_setaffinity(0, cpus[:-1])
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
except (AttributeError, OSError):
    print("unable", flush=True)
    sys.stdin.read()
    print("[]", flush=True)
    raise SystemExit(0)
min_ns = int(sys.argv[1])
print("ready", flush=True)
stalls = []
now = time.monotonic_ns()
while True:
    t0 = now
    r, _, _ = select.select([sys.stdin], [], [], 0.001)
    now = time.monotonic_ns()
    if now - t0 > 1_000_000 + min_ns:
        stalls.append((t0, now))
    if r:
        break
print(json.dumps(stalls), flush=True)
"""


class HostStalls:
    def __init__(self, min_ms: float = 4.0) -> None:
        self.min_ns = int(min_ms * 1e6)
        self.stalls: list[tuple[int, int]] = []
        self.able = False
        self._proc: subprocess.Popen | None = None

    def __enter__(self) -> HostStalls:
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _CODE, str(self.min_ns)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self.able = self._proc.stdout.readline().strip() == "ready"
        return self

    def __exit__(self, *exc: object) -> None:
        p = self._proc
        if p is None:
            return
        try:
            out, _ = p.communicate(input="", timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            out, _ = p.communicate()
        lines = (out or "").strip().splitlines()
        self.stalls = [tuple(s) for s in json.loads(lines[-1])] if lines else []
        self.able = self.able and bool(lines)
        self._proc = None

    def overlapping(self, t0_ns: int, t1_ns: int) -> list[float]:
        """The stalls (ms) that overlap [t0, t1]."""
        return [(b - a) * 1e-6 for a, b in self.stalls if a < t1_ns and b > t0_ns]
