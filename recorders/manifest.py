"""The session manifest (``manifest.json``) and pseudonymous patient ids.

The manifest is written atomically (temporary file, fsync, ``os.replace``) at the start of a
session with status ``recording`` and completed at the end (``complete`` or ``interrupted``) or by
``rehab recover`` (``recovered``). See docs/formats.md.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import re
from pathlib import Path
from typing import Any

from rehabdata import __version__, schema
from rehabdata.errors import UserError, read_text_file

from .lerobot_writer import atomic_write_bytes

MANIFEST_NAME = "manifest.json"
FORMAT = "rehabdata.session"
FORMAT_VERSION = 1
STATUSES = ("recording", "complete", "interrupted", "recovered")


class PatientIdError(UserError):
    """A patient id is not pseudonymous (looks like a name or holds personal data)."""


class ManifestError(UserError):
    """A manifest is missing, unreadable or of an unknown format."""


_ALLOWED = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,15}$")
_LETTER_RUN = re.compile(r"[A-Za-z]{5,}")
_DATE_SEP = re.compile(r"\d{1,4}[-_.]\d{1,2}[-_.]\d{2,4}")
_DIGITS = re.compile(r"\d+")


def _looks_like_date(digits: str) -> bool:
    """An 8- or 6-digit run that parses as YYYYMMDD, DDMMYYYY or MMDDYYYY (1900-2099)."""
    cands = []
    if len(digits) == 8:
        cands = [(digits[:4], digits[4:6], digits[6:]), (digits[4:], digits[2:4], digits[:2])]
        cands.append((digits[4:], digits[:2], digits[2:4]))
    for y, m, d in cands:
        try:
            if 1900 <= int(y) <= 2099:
                _dt.date(int(y), int(m), int(d))
                return True
        except ValueError:
            continue
    return False


def validate_patient_id(patient_id: str) -> str:
    """Return ``patient_id`` if it is a pseudonymous code, else raise :class:`PatientIdError`.

    Allowed: 1-16 letters, digits, ``-`` or ``_``, starting with a letter or digit, holding at
    least one digit and no run of five or more letters (P001, PT-0042, ABC123, S2-17). Refused:
    spaces, ``@`` (e-mail), dates (1980-05-12, 12.05.1980, 19800512), long alphabetic words
    (names such as ``JohnSmith1``).
    """
    pid = str(patient_id)
    why = None
    if not pid:
        why = "is empty"
    elif any(c.isspace() for c in pid):
        why = "contains spaces (it looks like a name)"
    elif "@" in pid:
        why = "looks like an e-mail address"
    elif not _ALLOWED.match(pid):
        why = "may only hold 1-16 letters, digits, '-' or '_'"
    elif _DATE_SEP.search(pid) or any(_looks_like_date(d) for d in _DIGITS.findall(pid)):
        why = "looks like it holds a date (of birth?)"
    elif _LETTER_RUN.search(pid):
        why = "holds a long alphabetic word (it looks like a name)"
    elif not any(c.isdigit() for c in pid):
        why = "has no digit (use a code such as P001)"
    if why:
        raise PatientIdError(
            f"patient id {pid!r} {why}; use a pseudonymous code such as P001 or PT-0042"
        )
    return pid


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def parse_utc(text: str) -> _dt.datetime:
    """A manifest's ISO 8601 time (``...Z`` or ``+00:00``; one without a zone is taken as UTC,
    what the recorder writes, so a hand-made ``2026-01-01T10:00:00`` compares with the rest).
    ValueError when it is not one."""
    return as_utc(_dt.datetime.fromisoformat(text.replace("Z", "+00:00")))


def as_utc(t: _dt.datetime) -> _dt.datetime:
    """``t`` with a time zone: one without is taken as UTC."""
    return t.replace(tzinfo=_dt.UTC) if t.tzinfo is None else t


def utc_after(started_utc: str, seconds: float) -> str:
    """``started_utc`` plus ``seconds``, in the manifest's format (UTC, ``...Z``)."""
    t = parse_utc(started_utc) + _dt.timedelta(seconds=float(seconds))
    return t.astimezone(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def new_session_id(now: _dt.datetime | None = None) -> str:
    """``YYYYmmddTHHMMSS-<6 hex>`` in UTC."""
    import secrets

    now = now or _dt.datetime.now(_dt.UTC)
    return f"{now.strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(3)}"


def new_manifest(
    session_id: str,
    patient_id: str,
    cfg: Any,
    plan: dict[str, Any] | None = None,
    started_utc: str | None = None,
) -> dict[str, Any]:
    """The start-of-session manifest (status ``recording``).

    ``started_utc`` (ISO 8601, ``...Z``) overrides the start time, which is otherwise now: a
    simulated programme (``rehab demo``) dates its sessions over the weeks it simulates."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "session_id": session_id,
        "patient_id": validate_patient_id(patient_id),
        "robot": cfg.to_dict()["robot"],
        "config_digest": cfg.digest(),
        "software_version": __version__,
        "schema_version": schema.SCHEMA_VERSION,
        "plan": plan or {},
        "started_utc": started_utc or utc_now(),
        "ended_utc": None,
        "status": "recording",
        "counts": {},
        "files": {},
    }


def session_info(manifest: dict[str, Any]) -> dict[str, Any]:
    """The session information the MCAP carries (``rehabdata.session``), from the manifest."""
    return {
        "session_id": manifest.get("session_id"),
        "patient_id": manifest.get("patient_id"),
        "robot": (manifest.get("robot") or {}).get("model"),
        "config_digest": manifest.get("config_digest"),
        "software_version": manifest.get("software_version"),
        "plan": manifest.get("plan") or {},
        "started_utc": manifest.get("started_utc"),
    }


def write_manifest(folder: str | Path, manifest: dict[str, Any]) -> Path:
    """Write ``manifest.json`` atomically."""
    if manifest.get("status") not in STATUSES:
        raise ValueError(f"manifest status must be one of {STATUSES}")
    path = Path(folder) / MANIFEST_NAME
    atomic_write_bytes(path, (json.dumps(manifest, indent=2, sort_keys=False) + "\n").encode())
    return path


def read_manifest(folder: str | Path) -> dict[str, Any]:
    """Read and check ``manifest.json`` (one-line :class:`ManifestError` otherwise)."""
    path = Path(folder) / MANIFEST_NAME
    if Path(folder).is_file():
        raise ManifestError(f"{folder}: a file; give the session folder that holds it")
    if not path.exists() and not path.is_symlink():
        raise ManifestError(f"{folder}: not a session folder (no {MANIFEST_NAME})")
    # (a named pipe or a device in its place would never end a read: refused in one line)
    text = read_text_file(path, "session manifest", ManifestError)
    try:
        m = json.loads(text)
    except json.JSONDecodeError as e:
        raise ManifestError(f"{path}: unreadable manifest: {e}") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise ManifestError(f"{path}: not a rehabdata session manifest")
    if m.get("format_version") != FORMAT_VERSION:
        raise ManifestError(
            f"{path}: manifest format version {m.get('format_version')!r}; this software reads "
            f"{FORMAT_VERSION}"
        )
    schema.check_schema_version(m.get("schema_version"), str(path))
    for key, kinds, what in _FIELDS:
        if key not in m:
            raise ManifestError(f"{path}: not a valid session manifest (no {key!r})")
        if not isinstance(m[key], kinds):
            raise ManifestError(f"{path}: not a valid session manifest ({key} must be {what})")
    if m["status"] not in STATUSES:
        raise ManifestError(
            f"{path}: not a valid session manifest (status {m['status']!r} is none of "
            f"{', '.join(STATUSES)})"
        )
    for key in ("started_utc", "ended_utc"):  # (times are read: progress, recover, the dashboard)
        try:
            if m[key] is not None:
                parse_utc(m[key])
        except ValueError:
            raise ManifestError(
                f"{path}: not a valid session manifest ({key} {m[key]!r} is not an ISO 8601 "
                "time such as 2026-03-02T09:00:00Z)"
            ) from None
    return m


#: what the readers of a manifest rely on: key, types, the types in words
_FIELDS: tuple[tuple[str, tuple[type, ...], str], ...] = (
    ("session_id", (str,), "a string"),
    ("patient_id", (str,), "a string"),
    ("status", (str,), "a string"),
    ("started_utc", (str, type(None)), "a string or null"),
    ("ended_utc", (str, type(None)), "a string or null"),
    ("plan", (dict,), "an object"),
    ("counts", (dict,), "an object"),
    ("files", (dict,), "an object"),
)


def sha256_file(path: Path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def file_checksums(folder: str | Path) -> dict[str, dict[str, Any]]:
    """Size and SHA-256 of every file in the session folder but the manifest."""
    folder = Path(folder)
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != MANIFEST_NAME and not p.name.endswith(".tmp"):
            out[p.relative_to(folder).as_posix()] = {
                "bytes": p.stat().st_size,
                "sha256": sha256_file(p),
            }
    return out


def finish_manifest(
    folder: str | Path,
    manifest: dict[str, Any],
    status: str,
    counts: dict[str, Any],
    **extra: Any,
) -> dict[str, Any]:
    """Complete the manifest with status, counts and checksums; write it atomically."""
    m = dict(manifest)
    m["status"] = status
    m["ended_utc"] = utc_now()
    m["counts"] = {**m.get("counts", {}), **counts}
    m["files"] = file_checksums(folder)
    m.update(extra)
    write_manifest(folder, m)
    return m


def session_holding(path: str | Path) -> Path | None:
    """The session folder ``path`` is, or is inside (the nearest folder up from it that holds a
    ``manifest.json``), or None."""
    p = Path(path).resolve()
    for d in (p, *p.parents):
        if (d / MANIFEST_NAME).is_file():
            return d
    return None


def refuse_inside_session(path: str | Path, what: str) -> None:
    """A :class:`UserError` (one line) when ``path``, where ``what`` is to be written, is a
    session folder or inside one: nothing is ever written into a recording."""
    s = session_holding(path)
    if s is not None:
        raise UserError(
            f"{path}: inside the session folder {s}; {what} never goes into a recording "
            "(give a folder outside it)"
        )
