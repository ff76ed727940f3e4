"""The patient's own files next to their sessions: ``DATA/<patient>/config.toml`` (the
specialist's impedance presets, a valid config file) and ``DATA/<patient>/plan.toml`` (the
prescribed plan), plus ``DATA/<patient>/config-history.jsonl``: one line per change with who
and when.

``config.toml`` holds only what differs from the base config (``impedance.overrides`` as the app
writes them, and whatever else someone put there); :func:`patient_config` merges it over the
base config and validates the result like any config file. Each override in it carries a
comment saying who set it and when.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import tempfile
import threading
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import tomli_w

from rehabdata.config import Config, config_from_dict
from rehabdata.errors import ConfigError

CONFIG_NAME = "config.toml"
PLAN_NAME = "plan.toml"
HISTORY_NAME = "config-history.jsonl"


def patient_dir(data_dir: str | Path, patient: str) -> Path:
    from rehabdata.recorders.manifest import validate_patient_id

    validate_patient_id(patient)
    return Path(data_dir) / patient


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_patient_file(data_dir: str | Path, patient: str) -> dict[str, Any]:
    path = patient_dir(data_dir, patient) / CONFIG_NAME
    if not path.exists():
        return {}
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def patient_config(base: Config, data_dir: str | Path, patient: str) -> Config:
    """``base`` with the patient's ``config.toml`` merged over it (validated)."""
    extra = read_patient_file(data_dir, patient)
    if not extra:
        return base
    path = patient_dir(data_dir, patient) / CONFIG_NAME
    try:
        return config_from_dict(_merge(base.to_dict(), extra))
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def history(data_dir: str | Path, patient: str) -> list[dict[str, Any]]:
    path = patient_dir(data_dir, patient) / HISTORY_NAME
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


#: one writer at a time of a patient's files (the app's specialist commands run in a pool)
FILES_LOCK = threading.RLock()

#: who set a preset: a name, for the record (letters, digits, spaces, . , ' ( ) -; 1-40)
WHO_RE = re.compile(r"[\w .,'()-]{1,40}")


def check_who(who: str) -> str | None:
    """Why ``who`` cannot be recorded as the one who set a preset, or None."""
    if not isinstance(who, str) or not WHO_RE.fullmatch(who):
        return (
            f"the name {who!r} must be 1-40 letters, digits, spaces or . , ' ( ) - (no line breaks)"
        )
    return None


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_preset(
    data_dir: str | Path,
    patient: str,
    exercise: str,
    level: int,
    stiffness: float,
    damping: float,
    who: str,
    base: Config | None = None,
    check: Callable[[Config], Any] | None = None,
) -> dict[str, Any]:
    """Write one preset into the patient's ``config.toml`` (with who and when) and the history;
    returns the history record. The whole new file is parsed and validated before anything is
    written (:class:`ConfigError` otherwise, nothing changed), and ``check`` called with the
    config it makes (its UserError: nothing changed); ``who`` must pass :func:`check_who`."""
    why = check_who(who)
    if why:
        raise ConfigError(why)
    with FILES_LOCK:
        folder = patient_dir(data_dir, patient)
        folder.mkdir(parents=True, exist_ok=True)
        data = read_patient_file(data_dir, patient)
        over = data.setdefault("impedance", {}).setdefault("overrides", {})
        over.setdefault(exercise, {})[str(level)] = {
            "stiffness": float(stiffness),
            "damping": float(damping),
        }
        when = dt.datetime.now(dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
        rec = {
            "at": when,
            "who": who,
            "key": f"impedance.overrides.{exercise}.{level}",
            "stiffness": float(stiffness),
            "damping": float(damping),
        }
        last = {h["key"]: h for h in [*history(data_dir, patient), rec]}
        head = [f"# Patient {patient}: settings the session app saved (rehab app).",
                "# Each preset was set by:"]  # fmt: skip
        head += [f"#   {k} = {h['stiffness']:g} N/m, {h['damping']:g} N s/m by "
                 f"{' '.join(str(h['who']).split())} at {h['at']}"
                 for k, h in sorted(last.items())]  # fmt: skip
        text = "\n".join(head) + "\n\n" + tomli_w.dumps(data)
        # refuse a file we could not load: what is written is what was checked
        cand = config_from_dict(_merge((base or Config()).to_dict(), tomllib.loads(text)))
        if check is not None:
            check(cand)
        with open(folder / HISTORY_NAME, "a", encoding="utf-8") as f:
            f.write(json.dumps(rec) + "\n")
        _atomic_write(folder / CONFIG_NAME, text)
    return rec


def read_plan_text(data_dir: str | Path, patient: str) -> str | None:
    """The patient's ``plan.toml`` as text (None when there is none); a file that cannot be
    read as text is a one-line PlanError (:func:`rehabdata.plan.read_plan_file`)."""
    from rehabdata.plan import read_plan_file

    path = patient_dir(data_dir, patient) / PLAN_NAME
    return read_plan_file(path) if path.exists() else None


def save_plan_text(data_dir: str | Path, patient: str, text: str, who: str = "specialist") -> Path:
    folder = patient_dir(data_dir, patient)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / PLAN_NAME
    when = dt.datetime.now(dt.UTC).isoformat(timespec="seconds").replace("+00:00", "Z")
    body = "\n".join(ln for ln in text.splitlines() if not ln.startswith("# saved by the app"))
    with FILES_LOCK:
        _atomic_write(path, f"# saved by the app: {' '.join(who.split())} at {when}\n"
                            f"{body.strip()}\n")  # fmt: skip
    return path
