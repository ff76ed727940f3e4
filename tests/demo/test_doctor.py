"""``rehab doctor``: one JSON object with the checks, each with a status and a fix."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

_SCRIPT = Path(sys.executable).parent / "rehab"
REHAB = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "rehabdata"]


def test_doctor_json_prints_one_object_with_the_checks():
    res = subprocess.run([*REHAB, "doctor", "--json"], capture_output=True, text=True, timeout=120)
    assert res.returncode in (0, 1), res.stderr
    lines = [ln for ln in res.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1
    r = json.loads(lines[0])
    names = {c["name"] for c in r["checks"]}
    assert {"python", "rehabdata", "modules", "mcap", "rerun-sdk", "lerobot", "serial ports"} <= (
        names
    )
    assert {"SCHED_FIFO", "mlockall", "CPU affinity", "chromium"} <= names
    for c in r["checks"]:
        assert c["status"] in ("ok", "warn", "fail")
        assert c["detail"]
        if c["status"] != "ok":
            assert c["fix"], c
    assert r["ok"] == (r["counts"]["fail"] == 0)
    assert res.returncode == (0 if r["ok"] else 1)
    by = {c["name"]: c for c in r["checks"]}
    assert by["modules"]["status"] == "ok", by["modules"]
    assert by["mcap"]["status"] == "ok" and by["mcap"]["version"]


def test_doctor_does_not_import_torch():
    code = (
        "import sys\n"
        "from rehabdata.commands.doctor import run_checks\n"
        "run_checks()\n"
        "print('torch' in sys.modules, 'lerobot' in sys.modules)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["False", "False"]


def test_doctor_text_says_what_to_fix():
    res = subprocess.run([*REHAB, "doctor"], capture_output=True, text=True, timeout=120)
    assert res.returncode in (0, 1), res.stderr
    assert "ok," in res.stdout.splitlines()[-1]
    for line in res.stdout.splitlines():
        if line.startswith("[warn]") or line.startswith("[FAIL]"):
            nxt = res.stdout.splitlines()[res.stdout.splitlines().index(line) + 1]
            assert "fix:" in nxt
