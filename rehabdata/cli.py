"""The ``rehab`` command line.

Subcommands live in :mod:`rehabdata.commands`, one module each, discovered at start-up. A module
defines ``register(subparsers)``, which adds its parser(s) and sets ``func`` (``args -> dict |
None``) and optionally ``render`` (``(result, args) -> None``) with ``set_defaults``. With
``--json`` the result is printed as exactly one JSON object on stdout; progress goes to stderr.

Exit codes: 0 success, 2 a user's mistake (one line on stderr, no traceback), 1 a failed check
(``func`` may return ``{"ok": False, ...}``), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import pkgutil
import signal
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata import __version__, commands, rt
from rehabdata.drivers.errors import DriverError
from rehabdata.errors import UserError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one clear line, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def add_json(parser: argparse.ArgumentParser) -> None:
    """Give a subcommand the ``--json`` flag."""
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def seed_arg(text: str) -> int:
    """Argparse ``type`` of a ``--seed``: a whole number >= 0 (what numpy's generators take),
    refused while parsing, before anything is started or made."""
    try:
        seed = int(text)
    except ValueError:
        seed = -1
    if seed < 0:
        raise argparse.ArgumentTypeError(f"{text} must be a whole number >= 0")
    return seed


def _default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(obj: Any) -> str:
    return json.dumps(obj, default=_default, allow_nan=False, indent=None)


def _clean(o: Any) -> Any:
    """Replace non-finite floats with None so the JSON is strict."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _render_default(result: dict[str, Any], args: argparse.Namespace) -> None:
    for k, v in result.items():
        if isinstance(v, float):
            v = f"{v:.6g}"
        print(f"{k}: {v}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="rehab",
        description="Drive, record, analyse and replay home upper-limb rehabilitation robots.",
    )
    parser.add_argument("--version", action="version", version=f"rehabdata {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"rehabdata.commands.{info.name}")
        mod.register(sub)
    return parser


def _in_mkdir(e: BaseException) -> bool:
    """The error came out of making a folder (``Path.mkdir``, ``os.makedirs``, ``os.mkdir``)."""
    tb = e.__traceback__
    last = None
    while tb is not None:
        last, tb = tb.tb_frame.f_code.co_name, tb.tb_next
    return last in ("mkdir", "makedirs")


def _file_in_the_way(path: str) -> str | None:
    """The file that stands where ``path`` or one of its folders goes, if one does."""
    for p in (Path(path), *Path(path).parents):
        if p.is_file():
            return str(p)
        if p.exists():
            return None
    return None


def _sigterm_as_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.parse_args([*(argv or sys.argv[1:]), "--help"])
        return 2
    # SIGTERM (a service manager, `kill`) ends a command as Ctrl-C does: `rehab record` and
    # `rehab run` then stop the loop and close the session instead of leaving them running
    prev = prev_hup = None
    for a in sys.argv[1:] if argv is None else argv:
        try:
            str(a).encode("utf-8")
        except UnicodeEncodeError:  # (a file name's bytes in another encoding: the catalog,
            # the datasets and the JSON output all need text; one line, not a traceback)
            shown = str(a).encode("utf-8", "backslashreplace").decode()
            sys.stderr.write(
                f"rehab: error: {shown}: not valid UTF-8 (a name in another encoding); rename it\n"
            )
            return 2
    if threading.current_thread() is threading.main_thread():
        prev = signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
        # a hang-up (the terminal or the SSH session gone) too: by default it killed the
        # command where it stood (an export's partial folder stayed, a session stayed open);
        # under nohup (ignored) it stays ignored
        if rt.hangup_is_ours():
            prev_hup = signal.signal(signal.SIGHUP, _sigterm_as_interrupt)
    try:
        result = func(args)
    except UserError as e:
        sys.stderr.write(f"rehab: error: {e}\n")
        return 2
    except DriverError as e:  # the board failed a request (no zeroing reply, a latched fault)
        sys.stderr.write(f"rehab: error: {e}\n")
        return 1
    except OSError as e:
        # a path the user gave that cannot be made, read or written (a file where a folder
        # goes, a folder that cannot be created, no permission): one line, as for a UserError;
        # an OSError that names no file is not the user's, and keeps its traceback
        if e.filename is None:
            raise
        where = f"{e.filename}" + (f" -> {e.filename2}" if e.filename2 else "")
        why = e.strerror or str(e)
        if isinstance(e, NotADirectoryError) or (isinstance(e, FileExistsError) and _in_mkdir(e)):
            in_the_way = _file_in_the_way(str(e.filename))  # (a file given for a folder)
            if in_the_way is not None:
                where, why = in_the_way, "is a file, not a folder"
        sys.stderr.write(f"rehab: error: {where}: {why}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("rehab: interrupted\n")
        return 130
    finally:
        if prev is not None:
            signal.signal(signal.SIGTERM, prev)
        if prev_hup is not None:
            signal.signal(signal.SIGHUP, prev_hup)
    code = 0
    if isinstance(result, dict) and result.get("ok") is False:
        code = 1
    if result is None:
        return code
    try:
        if getattr(args, "json", False):
            sys.stdout.write(dumps(_clean(result)) + "\n")
        else:
            render = getattr(args, "render", None) or _render_default
            render(result, args)
        sys.stdout.flush()
    except BrokenPipeError:  # the reader (e.g. `| head`) has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return code


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
