"""Run every benchmark (``make bench``), or those named: ``python -m benchmarks NAME...
[--option ...]`` (options after the names go to each benchmark's ``main``)."""

from __future__ import annotations

import importlib
import json
import pkgutil
import sys
import time
from pathlib import Path

import benchmarks


def host_speed() -> float:
    """Seconds for ``sum(range(10**7))``, the best of three: the host's speed when the figures
    were taken (0.27 s one morning on this VM, 0.54-0.62 s at noon the same day), printed before and
    after the benchmarks so that absolute figures of different runs can be compared."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        sum(range(10**7))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str]) -> int:
    names = sorted(
        m.name for m in pkgutil.iter_modules(benchmarks.__path__) if m.name.startswith("bench_")
    )
    # names first, then options passed on to each benchmark (``loop --seconds 20``)
    first_opt = next((i for i, a in enumerate(argv) if a.startswith("-")), len(argv))
    wanted, options = argv[:first_opt], argv[first_opt:]
    if wanted:
        names = [n for n in names if any(w in n for w in wanted)]
    results: dict = {"host_sum_range_s": {"before": host_speed()}}
    print(f"host: sum(range(10**7)) {results['host_sum_range_s']['before']:.3f} s", flush=True)
    for name in names:
        print(f"\n=== {name} ===", flush=True)
        t0 = time.perf_counter()
        mod = importlib.import_module(f"benchmarks.{name}")
        results[name] = mod.main(list(options))
        print(f"--- {name}: {time.perf_counter() - t0:.1f} s", flush=True)
    results["host_sum_range_s"]["after"] = after = host_speed()
    print(f"\nhost: sum(range(10**7)) {after:.3f} s (after)")
    out = Path("build") / "bench.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=str))
    print(f"\nall figures in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
