"""Control-loop timing with the session app's page open against without (issue 10).

Two simulated app sessions in wall-clock time, each ``--seconds`` long (default 20): first with
no page (the baseline), then with a headless Chromium showing the app (connected, drawing at
its refresh rate, receiving the state at 50 Hz). The loop's timing comes from the recorded
MCAP frames (:func:`rehabdata.loop.timing_summary`). Prints ``period_error_p99_ms`` of both and
their ratio (target <= 1.2).

    python -m benchmarks.bench_app [--seconds S] [--lerobot]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from rehabdata.app.backend import SessionBackend
from rehabdata.app.server import AppServer
from rehabdata.config import Config
from rehabdata.datasets.loaders import structured_mcap
from rehabdata.loop import timing_summary

CHROMIUM = os.environ.get("REHAB_CHROMIUM", "/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _chromium_cpu_s() -> float:
    """CPU seconds used so far by the Chromium processes this process started."""
    import psutil

    total = 0.0
    for p in psutil.Process().children(recursive=True):
        try:
            if "chrom" in p.name():
                c = p.cpu_times()
                total += c.user + c.system
        except psutil.Error:
            pass
    return total


def _self_cpu_s() -> float:
    c = os.times()
    return c.user + c.system


def _plan(seconds: float) -> str:
    return f'name = "bench"\n[[block]]\nexercise = "centre_out"\nlevel = 2\nseconds = {seconds}\n'


def run(
    data: Path, seconds: float, page: bool, lerobot: bool, reserve: bool = True
) -> dict[str, Any]:
    plan = data / f"plan-{int(page)}.toml"
    plan.parent.mkdir(parents=True, exist_ok=True)
    plan.write_text(_plan(seconds))
    b = SessionBackend(Config(), data, "P900", plan_file=plan, lerobot=lerobot)
    if reserve:
        b.reserve_control_cpu()  # as `rehab app` does; the browser below inherits it
    server = AppServer(b, port=0)
    url = server.start()
    pw = browser = None
    seen = 0
    chromium_cpu = 0.0
    app_cpu = _self_cpu_s()
    try:
        if page:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            pg = browser.new_page(viewport={"width": 1400, "height": 1000})
            pg.goto(url)
            pg.wait_for_function("window.rehabView && window.rehabView.last !== null")
            pg.click("#start")
        else:
            b.start()
        t_run = time.monotonic()
        last = b.wait_ended(seconds + 120)
        t_run = time.monotonic() - t_run
        if page:
            seen = pg.evaluate("window.rehabView.framesSeen")
            chromium_cpu = _chromium_cpu_s()
    finally:
        b.close()
        server.stop()
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
    if last is None or last["status"] != "complete":
        raise RuntimeError(f"the session did not complete: {last}")
    frames, _, _, _ = structured_mcap(Path(last["folder"]) / "session.mcap")
    res = last["control_result"]
    t = timing_summary(frames, Config().control.rate_hz, res.get("skipped_deadlines", 0))
    t["states_sent"] = server.sent_states
    t["page_states_seen"] = seen
    t["session_s"] = t_run
    t["chromium_cpu_pct"] = 100.0 * chromium_cpu / t_run
    t["app_process_cpu_pct"] = 100.0 * (_self_cpu_s() - app_cpu) / t_run
    return t


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="each run (default 20 s)")
    ap.add_argument("--lerobot", action="store_true", help="also write the LeRobot dataset")
    ap.add_argument(
        "--rounds", type=int, default=1, help="pairs of runs, order alternating (median; 1)"
    )
    a = ap.parse_args(argv)
    if not os.path.isfile(CHROMIUM):
        print(f"skipped: {CHROMIUM} not found")
        return {"skipped": True}
    with tempfile.TemporaryDirectory(prefix="bench-app-") as d:
        t0 = time.perf_counter()
        runs: dict[bool, list[dict[str, Any]]] = {False: [], True: []}
        for r in range(max(1, a.rounds)):
            for page in (False, True) if r % 2 == 0 else (True, False):
                runs[page].append(run(Path(d) / "DATA", a.seconds, page=page, lerobot=a.lerobot))
        wall = time.perf_counter() - t0

    def median_run(rs: list[dict[str, Any]]) -> dict[str, Any]:
        return sorted(rs, key=lambda t: t["period_error_p99_ms"])[len(rs) // 2]

    base, with_page = median_run(runs[False]), median_run(runs[True])
    ratio = with_page["period_error_p99_ms"] / max(base["period_error_p99_ms"], 1e-6)
    keys = ("ticks", "rate_hz_achieved", "period_error_median_ms", "period_error_p99_ms",
            "period_error_max_ms", "missed_deadline_pct", "tick_compute_p99_us")  # fmt: skip
    print(f"{'':28s}{'no page':>12s}{'page open':>12s}")
    for k in keys:
        print(f"{k:28s}{base[k]:12.4f}{with_page[k]:12.4f}")
    print(
        f"CPU of the page (Chromium): {with_page['chromium_cpu_pct']:.0f} % of one CPU; "
        f"of the app process: {base['app_process_cpu_pct']:.0f} % without the page, "
        f"{with_page['app_process_cpu_pct']:.0f} % with it"
    )
    print(f"state messages sent to the page: {with_page['states_sent']} "
          f"({with_page['states_sent'] / a.seconds:.0f}/s), seen by it: "
          f"{with_page['page_states_seen']}")  # fmt: skip
    print(
        f"period_error_p99_ms ratio (page open / no page): {ratio:.3f}  (target <= 1.2); "
        f"page open {with_page['period_error_p99_ms']:.3f} ms against the loop's goal 0.3 ms"
    )
    print(f"load average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(f"wall time {wall:.1f} s")
    return {
        "no_page": base,
        "page_open": with_page,
        "p99_ratio": ratio,
        "target": 1.2,
        "load_average": os.getloadavg()[0],
    }


if __name__ == "__main__":
    main()
