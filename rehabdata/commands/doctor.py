"""``rehab doctor [--json]``: check the installation and the machine, and say what to fix.

Checks: the package and Python version, the project's modules import, the versions of the
libraries the recorders and the replay need (mcap, rerun-sdk, pyserial, ...) and of the optional
lerobot extra (read from the installed metadata: nothing imports torch), the serial ports this
user can see and open, the real-time permissions the control loop asks for (SCHED_FIFO,
mlockall, CPU affinity: tried in a child process with :func:`rehabdata.rt.acquire`, so this
process is left alone), the Rerun viewer and Chromium for the browser tests.

Each check is ``ok``, ``warn`` (works, but something is missing or slower) or ``fail`` (a part of
the software will not work); every non-ok check carries a ``fix``. Exit code 1 when one fails.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata as md
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from rehabdata.cli import add_json

#: modules of the project that must import (none of them imports lerobot or torch)
MODULES = (
    "rehabdata.config",
    "rehabdata.schema",
    "rehabdata.kinematics",
    "rehabdata.estimation",
    "rehabdata.control",
    "rehabdata.safety",
    "rehabdata.plan",
    "rehabdata.loop",
    "rehabdata.session",
    "rehabdata.drivers.protocol",
    "rehabdata.drivers.link",
    "rehabdata.drivers.board",
    "rehabdata.drivers.emulator",
    "rehabdata.drivers.physics",
    "rehabdata.drivers.patient",
    "rehabdata.recorders.mcap_writer",
    "rehabdata.recorders.lerobot_writer",
    "rehabdata.recorders.session_writer",
    "rehabdata.recorders.process",
    "rehabdata.datasets.catalog",
    "rehabdata.datasets.loaders",
    "rehabdata.datasets.export",
    "rehabdata.analysis.metrics",
    "rehabdata.analysis.scores",
    "rehabdata.analysis.progress",
    "rehabdata.analysis.dashboard",
    "rehabdata.analysis.replay",
)
#: (distribution, required, what needs it)
PACKAGES = (
    ("numpy", True, "everything"),
    ("scipy", True, "estimation and analysis"),
    ("pandas", True, "loaders and analysis"),
    ("pyserial", True, "the serial link to the board"),
    ("mcap", True, "the MCAP recordings"),
    ("pyarrow", True, "the LeRobot datasets"),
    ("rerun-sdk", True, "rehab replay"),
    ("plotly", True, "the dashboard"),
    ("lerobot", False, "loading the datasets with lerobot itself (optional extra)"),
    ("torch", False, "lerobot (optional extra)"),
)
FIX_INSTALL = "reinstall the project: .venv/bin/pip install -e . (or make venv)"
FIX_LEROBOT = "optional: .venv/bin/pip install -e '.[lerobot]' (or make venv-test)"
FIX_RT = (
    "run the control process as root, or allow your user real-time scheduling and locked "
    "memory: add '@audio - rtprio 95' and '@audio - memlock unlimited' to "
    "/etc/security/limits.d/rehab.conf, add yourself to the audio group, and log in again"
)
FIX_PORT = (
    "add yourself to the group owning the port (Debian/Ubuntu: sudo usermod -aG dialout $USER), "
    "then log in again"
)


def _check(name: str, status: str, detail: str, fix: str = "", **extra: Any) -> dict[str, Any]:
    return {"name": name, "status": status, "detail": detail, "fix": fix, **extra}


def check_package() -> list[dict[str, Any]]:
    from rehabdata import __version__

    out = []
    py = sys.version_info
    out.append(
        _check(
            "python",
            "ok" if py >= (3, 11) else "fail",
            f"Python {py.major}.{py.minor}.{py.micro} at {sys.executable}",
            "" if py >= (3, 11) else "use Python 3.11 or newer",
        )
    )
    try:
        dist = md.version("rehabdata")
    except md.PackageNotFoundError:
        dist = None
    out.append(
        _check(
            "rehabdata",
            "ok" if dist else "warn",
            f"rehabdata {__version__} from {Path(__file__).resolve().parents[1]}"
            + ("" if dist else " (not installed as a distribution)"),
            "" if dist else FIX_INSTALL,
            version=__version__,
        )
    )
    bad = {}
    for mod in MODULES:
        try:
            importlib.import_module(mod)
        except Exception as e:  # noqa: BLE001 - report every failing import
            bad[mod] = f"{type(e).__name__}: {e}".splitlines()[0]
    out.append(
        _check(
            "modules",
            "fail" if bad else "ok",
            f"{len(MODULES) - len(bad)}/{len(MODULES)} modules import"
            + ("".join(f"; {m}: {why}" for m, why in bad.items())),
            FIX_INSTALL if bad else "",
            failed=bad,
        )
    )
    return out


def check_versions() -> list[dict[str, Any]]:
    out = []
    for dist, required, why in PACKAGES:
        try:
            v = md.version(dist)
        except md.PackageNotFoundError:
            v = None
        if v:
            out.append(_check(dist, "ok", f"{dist} {v} ({why})", version=v))
        elif required:
            out.append(_check(dist, "fail", f"{dist} is not installed ({why})", FIX_INSTALL))
        else:
            out.append(_check(dist, "warn", f"{dist} is not installed ({why})", FIX_LEROBOT))
    return out


def check_serial() -> dict[str, Any]:
    try:
        from serial.tools import list_ports
    except ImportError:
        return _check("serial ports", "fail", "pyserial is not installed", FIX_INSTALL, ports=[])
    ports = []
    for p in sorted(list_ports.comports(), key=lambda p: p.device):
        ports.append(
            {
                "device": p.device,
                "description": p.description,
                "hwid": p.hwid,
                "access": os.access(p.device, os.R_OK | os.W_OK),
                "usb": p.vid is not None,
            }
        )
    usb = [p for p in ports if p["usb"]]
    if not usb:
        seen = ", ".join(p["device"] for p in ports)
        return _check(
            "serial ports",
            "warn",
            "no USB serial device (the board is not connected; fine for the simulator: "
            "rehab demo, rehab record --sim)" + (f"; built-in ports only: {seen}" if seen else ""),
            "connect the board by USB and check `dmesg | tail` shows a ttyACM/ttyUSB device",
            ports=ports,
        )
    ports = usb
    if not ports:
        return _check(
            "serial ports",
            "warn",
            "no serial ports found (fine for the simulator: rehab demo, rehab record --sim)",
            "connect the board by USB and check `dmesg | tail` shows a ttyACM/ttyUSB device",
            ports=[],
        )
    denied = [p["device"] for p in ports if not p["access"]]
    listing = ", ".join(f"{p['device']} ({p['description']})" for p in ports)
    if denied:
        return _check(
            "serial ports",
            "warn",
            f"{listing}; no read/write access to {', '.join(denied)}",
            FIX_PORT,
            ports=ports,
        )
    return _check("serial ports", "ok", listing, ports=ports)


_RT_PROBE = (
    "import json\n"
    "from rehabdata import rt\n"
    "r = rt.acquire(cpu=-1)\n"
    "d = r.to_dict()\n"
    "rt.release(r)\n"
    "print(json.dumps(d))\n"
)


def check_realtime() -> list[dict[str, Any]]:
    try:
        p = subprocess.run(
            [sys.executable, "-c", _RT_PROBE], capture_output=True, text=True, timeout=30
        )
        rep = json.loads(p.stdout.strip().splitlines()[-1])
    except Exception as e:  # noqa: BLE001
        return [_check("real-time", "warn", f"could not probe real-time permissions: {e}", FIX_RT)]
    refused = rep.get("refused") or {}
    out = []
    for key, name, detail_ok in (
        ("sched_fifo", "SCHED_FIFO", f"granted (priority {rep.get('priority')})"),
        ("mlockall", "mlockall", "granted (memory locked, no page faults in a tick)"),
        ("affinity", "CPU affinity", f"granted (pinned to CPU {rep.get('affinity')})"),
    ):
        got = rep.get(key)
        if got:
            out.append(_check(name, "ok", detail_ok))
        else:
            why = refused.get(key, "not granted")
            fix = FIX_RT
            if key == "affinity":
                fix = "use a machine with 2 or more CPUs for a dedicated control core"
            out.append(
                _check(
                    name,
                    "warn",
                    f"refused: {why} (the loop still runs, with more timing jitter)",
                    fix,
                )
            )
    return out


def check_tools() -> list[dict[str, Any]]:
    out = []
    viewer = shutil.which("rerun") or (
        str(Path(sys.executable).with_name("rerun"))
        if Path(sys.executable).with_name("rerun").exists()
        else None
    )
    out.append(
        _check(
            "rerun viewer",
            "ok" if viewer else "warn",
            f"rerun viewer at {viewer}" if viewer else "no rerun viewer on PATH",
            "" if viewer else "use `rehab replay SESSION --save FILE.rrd`, or reinstall rerun-sdk",
        )
    )
    chromium = next(
        (
            w
            for n in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
            if (w := shutil.which(n))
        ),
        None,
    )
    out.append(
        _check(
            "chromium",
            "ok" if chromium else "warn",
            f"{chromium} (dashboard browser tests)"
            if chromium
            else "no Chromium: the dashboard browser tests will be skipped",
            "" if chromium else "make browser (Debian: apt-get install chromium)",
        )
    )
    return out


def run_checks() -> dict[str, Any]:
    checks = [
        *check_package(),
        *check_versions(),
        check_serial(),
        *check_realtime(),
        *check_tools(),
    ]
    counts = {s: sum(c["status"] == s for c in checks) for s in ("ok", "warn", "fail")}
    return {"ok": counts["fail"] == 0, "counts": counts, "checks": checks}


def _doctor(args: argparse.Namespace) -> dict[str, Any]:
    return run_checks()


_MARK = {"ok": "ok  ", "warn": "warn", "fail": "FAIL"}


def _render(r: dict[str, Any], args: argparse.Namespace) -> None:
    for c in r["checks"]:
        print(f"[{_MARK[c['status']]}] {c['name']:14s} {c['detail']}")
        if c["status"] != "ok" and c["fix"]:
            print(f"{'':22s}fix: {c['fix']}")
    n = r["counts"]
    verdict = "ready" if r["ok"] else "not ready: fix the FAIL lines"
    print(f"\n{n['ok']} ok, {n['warn']} warnings, {n['fail']} failed: {verdict}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "doctor", help="check the installation, serial ports and real-time permissions"
    )
    add_json(p)
    p.set_defaults(func=_doctor, render=_render)
