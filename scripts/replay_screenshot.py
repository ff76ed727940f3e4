"""Screenshot of a session replay in Rerun's web viewer, for the README (docs/images/replay.png).

It makes a short demo session (``analysis.demo_data.demo_frames``: centre-out reaching at
250 Hz), writes it to an .rrd with ``analysis.replay.replay`` (the project's default blueprint),
serves it with the web viewer bundled in rerun-sdk (``rerun --web-viewer``, on 127.0.0.1 only),
opens it in headless Chromium through Playwright (software WebGL through ANGLE/SwiftShader),
collapses the side panels, puts the time cursor at ``--at`` seconds (mid-reach) and saves a
screenshot.

    .venv/bin/python scripts/replay_screenshot.py            # -> docs/images/replay.png

Needs the Playwright Python package and a Chromium (default: Debian's /usr/bin/chromium); no
network.
"""

from __future__ import annotations

import argparse
import io
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_recording(path: Path, seconds: float) -> None:
    """A demo session of ``seconds`` seconds written to ``path`` with the project's blueprint."""
    from analysis.demo_data import FS_HZ, demo_events, demo_frames
    from analysis.replay import ReplayInput, replay

    frames = demo_frames(int(round(seconds * FS_HZ)))
    replay(ReplayInput.from_frames(frames, demo_events(frames), name="demo"), save=path)


def wait_http(url: str, timeout: float = 30.0) -> None:
    t_end = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.3)


def _pixel(page, x: int, y: int) -> tuple[int, int, int]:
    from PIL import Image

    img = Image.open(io.BytesIO(page.screenshot())).convert("RGB")
    return img.getpixel((x, y))


def _selection_panel_open(page, width: int) -> bool:
    """The selection panel's header row is highlighted blue once the recording is selected."""
    r, g, b = _pixel(page, width - 170, 64)
    return b > 180 and r < 80


def screenshot(
    url: str,
    out: Path,
    *,
    chromium: str,
    width: int,
    height: int,
    at_fraction: float,
    zoom: float,
    timeout_s: float = 120.0,
) -> None:
    """Open the viewer; once the recording is loaded (the viewer selects it, which opens the
    selection panel), collapse the blueprint, time and selection panels (the three toggles at the
    top right), put the time cursor at ``at_fraction`` of the recording (a click on the collapsed
    time bar), zoom the top view by ``zoom`` wheel clicks and save a screenshot. The click
    positions are those of the 0.26 viewer, whose layout is fixed in pixels from the edges."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url)
            page.wait_for_selector("canvas", timeout=30_000)
            t_end = time.monotonic() + timeout_s
            while not _selection_panel_open(page, width):
                if time.monotonic() > t_end:
                    raise RuntimeError("the viewer did not load the recording")
                time.sleep(1.0)
            time.sleep(5.0)  # let the rest of the recording stream in
            for dx in (77, 48):  # blueprint and time panel toggles
                page.mouse.click(width - dx, 14)
                time.sleep(1.0)
            for _ in range(3):  # selection panel toggle
                if not _selection_panel_open(page, width):
                    break
                page.mouse.click(width - 20, 14)
                time.sleep(1.5)
            bar_x0, bar_x1 = 301, width - 209  # the collapsed time panel's scrub bar
            page.mouse.click(bar_x0 + at_fraction * (bar_x1 - bar_x0), height - 15)
            time.sleep(1.0)
            if zoom:
                page.mouse.move(width * 0.30, height * 0.38)  # over the robot in the top view
                page.keyboard.down("Control")  # ctrl + wheel zooms a 2D view about the pointer
                for _ in range(int(zoom)):
                    page.mouse.wheel(0, -100)
                    time.sleep(0.3)
                page.keyboard.up("Control")
            page.mouse.move(width // 2, 14)  # no hover tooltip
            time.sleep(3.0)
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out))
        finally:
            browser.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs/images/replay.png")
    ap.add_argument("--seconds", type=float, default=24.0, help="session length [s]")
    ap.add_argument("--at", type=float, default=19.0, help="time cursor [s]")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--zoom", type=int, default=0, help="wheel clicks of zoom on the top view")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    ap.add_argument("--keep", type=Path, help="also keep the .rrd here")
    args = ap.parse_args(argv)

    rerun_bin = Path(sys.executable).with_name("rerun")
    with tempfile.TemporaryDirectory(prefix="replay_shot_") as tmp:
        rrd = Path(tmp) / "session.rrd"
        make_recording(rrd, args.seconds)
        if args.keep:
            args.keep.write_bytes(rrd.read_bytes())
        web_port, grpc_port = free_port(), free_port()
        cmd = [
            str(rerun_bin), "--web-viewer", "--bind", "127.0.0.1",
            "--web-viewer-port", str(web_port), "--port", str(grpc_port),
            "--hide-welcome-screen", str(rrd),
        ]  # fmt: skip
        log = open(Path(tmp) / "rerun.log", "w")
        server = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            base = f"http://127.0.0.1:{web_port}/"
            wait_http(base)
            proxy = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            url = f"{base}?url={urllib.parse.quote(proxy, safe='')}"
            screenshot(
                url,
                args.out,
                chromium=args.chromium,
                width=args.width,
                height=args.height,
                zoom=args.zoom,
                at_fraction=args.at / args.seconds,
            )
        finally:
            # bin/rerun is a Python wrapper around the viewer binary: stop its process group
            os.killpg(server.pid, signal.SIGTERM)
            try:
                server.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(server.pid, signal.SIGKILL)
            log.close()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
