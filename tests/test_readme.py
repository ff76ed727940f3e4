"""Every quick shell command README.md shows runs as shown.

The convention (write the README to match it):

- Commands are taken from fenced blocks whose info string is ``sh``, ``bash``, ``shell`` or
  ``console``. In a ``console`` block only lines starting with ``$ `` are commands (the rest is
  output); in the others every line is a command except blank lines and ``#`` comments. A line
  ending in ``\\`` continues on the next line.
- A command is **not run** (it is shown for people, not for this test) when it:

  - ends with the comment ``# not tested`` or ``# slow``;
  - contains a placeholder in angle brackets (``DATA/<patient>/<session>``);
  - mentions a slow or interactive or system-changing step: ``make`` (any target), ``rehab demo``
    (tested in tests/demo, and the folder it writes is provided, see below), ``--serve``,
    ``rehab app``, ``git clone``, ``pip install``, ``python3 -m venv``, ``sudo``, ``apt``,
    ``usermod``, ``/dev/tty``, ``--realtime``, ``cd``;
  - needs hardware or a screen: ``rehab record`` or ``rehab run`` without ``--sim``,
    ``rehab replay`` without ``--save`` (it opens the Rerun viewer).

- The other commands run in that order, each in ``bash`` with ``set -e -o pipefail``, in one
  fresh temporary folder (the same for all, so a later command sees what an earlier one wrote),
  with ``.venv/bin`` first on ``PATH``, ``HF_HUB_OFFLINE=1``, a timeout of 120 s each, and must
  exit 0. That folder holds ``plans/`` (a link to the repository's plans) and ``demo-data/``,
  a small ``rehab demo`` run (1 patient, 1 week, short sessions), so README commands may use
  ``demo-data``, e.g. ``rehab replay $(ls -d demo-data/P001/* | tail -1) --save replay.rrd``.
- With no such block in README.md (or no README.md), the test is skipped. ``REHAB_README=FILE``
  checks another file (a draft) the same way.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = Path(os.environ.get("REHAB_README") or ROOT / "README.md")
LANGS = ("sh", "bash", "shell", "console")
SKIP_WORDS = (
    "make ",
    "rehab demo",
    "--serve",
    "rehab app",
    "git clone",
    "pip install",
    "python3 -m venv",
    "sudo ",
    "apt ",
    "apt-get",
    "usermod",
    "/dev/tty",
    "--realtime",
)
SKIP_COMMENTS = ("# not tested", "# slow")
_FENCE = re.compile(r"^```\s*([A-Za-z0-9_-]*)[^\n]*\n(.*?)^```\s*$", re.M | re.S)


def shell_blocks(text: str) -> list[tuple[str, str]]:
    """(language, body) of every fenced block in a shell language."""
    return [(m.group(1), m.group(2)) for m in _FENCE.finditer(text) if m.group(1) in LANGS]


def commands(lang: str, body: str) -> list[str]:
    """The commands of one block (continuations joined)."""
    out: list[str] = []
    cur = ""
    for raw in body.splitlines():
        line = raw.rstrip()
        if cur:
            line = line.strip()
        else:
            if lang == "console":
                if not line.startswith("$ "):
                    continue
                line = line[2:]
            if not line.strip() or line.lstrip().startswith("#"):
                continue
        if line.endswith("\\"):
            cur += line[:-1].rstrip() + " "
            continue
        out.append((cur + line).strip())
        cur = ""
    if cur:
        out.append(cur.strip())
    return out


def skip_reason(cmd: str) -> str | None:
    """Why ``cmd`` is not run (see the module docstring), or None to run it."""
    if any(cmd.endswith(c) for c in SKIP_COMMENTS):
        return "marked"
    if re.search(r"<[A-Za-z][^>]*>", cmd):
        return "placeholder"
    for w in SKIP_WORDS:
        if w in cmd or cmd.startswith(w.strip()):
            return w.strip()
    if cmd == "cd" or cmd.startswith("cd ") or " && cd " in cmd or "; cd " in cmd:
        return "cd"
    if re.search(r"\brehab (record|run)\b", cmd) and "--sim" not in cmd:
        return "hardware"
    if re.search(r"\brehab replay\b", cmd) and "--save" not in cmd:
        return "viewer"
    return None


def readme_commands() -> list[str]:
    if not README.exists():
        return []
    text = README.read_text(encoding="utf-8")
    return [c for lang, body in shell_blocks(text) for c in commands(lang, body)]


ALL = readme_commands()
QUICK = [c for c in ALL if skip_reason(c) is None]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("readme")
    (d / "plans").symlink_to(ROOT / "plans")
    env = _env()
    res = subprocess.run(
        ["rehab", "demo", "--patients", "1", "--weeks", "1", "--tiny", "--out", "demo-data"],
        cwd=d,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return d


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["HF_HUB_OFFLINE"] = "1"
    return env


def test_convention_parsing():
    text = (
        "```sh\nrehab doctor\nmake demo\n# a comment\nrehab catalog list \\\n  --data demo-data\n"
        "```\n\n```console\n$ rehab --version\nrehabdata 0.1.0\n```\n\n```python\nx = 1\n```\n"
    )
    cmds = [c for lang, body in shell_blocks(text) for c in commands(lang, body)]
    assert cmds == [
        "rehab doctor",
        "make demo",
        "rehab catalog list --data demo-data",
        "rehab --version",
    ]
    assert [skip_reason(c) for c in cmds] == [None, "make", None, None]
    assert skip_reason("rehab replay demo-data/P001/x") == "viewer"
    assert skip_reason("rehab replay demo-data/P001/x --save r.rrd") is None
    assert skip_reason("rehab record --patient P001 --data DATA") == "hardware"
    assert skip_reason("rehab dashboard --data demo-data --serve") == "--serve"
    assert skip_reason("rehab analyze DATA/<patient>/<session>") == "placeholder"
    assert skip_reason("rehab export lerobot demo-data/P001/* --out x  # slow") == "marked"


@pytest.mark.slow
@pytest.mark.skipif(not QUICK, reason="README.md has no quick shell commands yet")
@pytest.mark.parametrize("cmd", QUICK)
def test_readme_command_runs(cmd, workdir):
    res = subprocess.run(
        ["bash", "-c", f"set -e -o pipefail\n{cmd}"],
        cwd=workdir,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, f"{cmd!r} exited {res.returncode}:\n{res.stderr[-2000:]}"
