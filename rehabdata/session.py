"""Orchestration of one recorded session and its folder ``DATA/<patient>/<session-id>/``.

:func:`write_session_from_frames` writes a complete session folder from frames produced in
process (a simulator run or synthetic data) through the real writers; :func:`run_session`
(when the control loop is available) runs emulator, control process and recorder process.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from rehabdata.errors import UserError


class SessionExistsError(UserError):
    """The session folder exists already: recordings are never overwritten."""


def session_folder(data_dir: str | Path, patient_id: str, session_id: str) -> Path:
    """``DATA/<patient>/<session-id>``, refusing an existing folder and a bad patient id."""
    from rehabdata.recorders.manifest import validate_patient_id

    validate_patient_id(patient_id)
    if not session_id or "/" in session_id or session_id.startswith("."):
        raise UserError(f"session id {session_id!r} is not a plain folder name")
    folder = Path(data_dir) / patient_id / session_id
    if folder.exists():
        raise SessionExistsError(
            f"{folder}: session exists already; recordings are never overwritten"
        )
    return folder


def write_session_from_frames(
    data_dir: str | Path,
    patient_id: str,
    frames: np.ndarray | Iterable[np.ndarray],
    events: Iterable[dict[str, Any]],
    cfg: Any = None,
    plan_info: dict[str, Any] | None = None,
    *,
    session_id: str | None = None,
    lerobot: bool = True,
    fsync: bool = False,
    batch: int = 250,
) -> Path:
    """Write a complete session folder from in-memory frames and events; return the folder.

    ``frames`` is a :data:`rehabdata.schema.FRAME_DTYPE` array (or an iterable of batches);
    events are dicts with :data:`rehabdata.schema.EVENT_FIELDS` (interleaved by ``t_ns``).
    """
    from rehabdata.config import Config
    from rehabdata.recorders.manifest import new_session_id
    from rehabdata.recorders.session_writer import SessionWriter

    cfg = cfg or Config()
    sid = session_id or new_session_id()
    folder = session_folder(data_dir, patient_id, sid)
    batches = (
        [frames[i : i + batch] for i in range(0, len(frames), batch)]
        if isinstance(frames, np.ndarray)
        else list(frames)
    )
    evs = sorted(events, key=lambda e: int(e.get("t_ns", 0)))
    w = SessionWriter(
        folder,
        session_id=sid,
        patient_id=patient_id,
        cfg=cfg,
        plan=plan_info,
        lerobot=lerobot,
        fsync=fsync,
    )
    j = 0
    for b in batches:
        if len(b) == 0:
            continue
        t_end = int(b["t_ns"][-1])
        while j < len(evs) and int(evs[j].get("t_ns", 0)) <= t_end:
            w.write_event(evs[j])
            j += 1
        w.write_frames(b)
    for ev in evs[j:]:
        w.write_event(ev)
    w.close("complete")
    return folder
