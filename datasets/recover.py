"""Recover a session folder after a crash (``rehab recover``).

* ``session.mcap``: a file cut off by a crash has no summary and footer (readers that need the
  index refuse it). Every record of the completed chunks is streamed out
  (:func:`rehabdata.recorders.mcap_reader.read_mcap` with ``keep_records``) and rewritten into a
  new, complete, indexed MCAP, which then replaces the original atomically; the damaged original
  is kept as ``session.mcap.damaged``.
* ``lerobot/``: brought back to its last committed episode (orphan files removed).
* ``manifest.json``: status ``recovered`` with what was found and what was lost.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from rehabdata.errors import UserError
from rehabdata.recorders.lerobot_writer import reconcile
from rehabdata.recorders.manifest import finish_manifest, read_manifest, session_info
from rehabdata.recorders.mcap_reader import read_mcap
from rehabdata.recorders.mcap_writer import PROFILE, SESSION_METADATA, session_metadata_record


class RecoverError(UserError):
    """A session cannot be recovered."""


def rewrite_mcap(src: Path, dst: Path, manifest: dict[str, Any] | None = None) -> dict[str, Any]:
    """Stream the readable records of ``src`` into a new complete MCAP ``dst``.

    When ``src`` holds no session metadata (cut off in its first instant) and ``manifest`` is
    given, the metadata record is rebuilt from the manifest, so the new file is a readable
    session with no frames."""
    s = read_mcap(src, keep_records=True)
    with open(dst, "xb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=4 << 20)
        w.start(profile=PROFILE, library="rehabdata recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        schemas = {r.id: r for k, r in s.raw if k == "schema"}
        messages = 0
        rebuilt = SESSION_METADATA not in s.metadata and manifest is not None
        if rebuilt:
            info = {
                **session_info(manifest),
                "schema_version": manifest.get("schema_version"),
                "rebuilt_from": "manifest.json",
            }
            w.add_metadata(SESSION_METADATA, session_metadata_record(info))
        for kind, r in s.raw:
            if kind == "channel" and r.id not in channel_ids:
                sid = 0
                if r.schema_id:
                    if r.schema_id not in schema_ids:
                        sc = schemas[r.schema_id]
                        schema_ids[r.schema_id] = w.register_schema(sc.name, sc.encoding, sc.data)
                    sid = schema_ids[r.schema_id]
                channel_ids[r.id] = w.register_channel(
                    r.topic, r.message_encoding, sid, dict(r.metadata)
                )
            elif kind == "message" and r.channel_id in channel_ids:
                w.add_message(
                    channel_ids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence
                )
                messages += 1
            elif kind == "metadata":
                w.add_metadata(r.name, dict(r.metadata))
            elif kind == "attachment":
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
        w.finish()
        fh.flush()
        os.fsync(fh.fileno())
    return {
        "frames": len(s.frames),
        "messages": messages,
        "events": len(s.events),
        "was_complete": s.complete,
        "metadata_rebuilt": rebuilt,
        "last_t_ns": int(s.frames["t_ns"][-1]) if len(s.frames) else None,
    }


def recover_session(folder: str | Path) -> dict[str, Any]:
    """Make the session folder readable again and mark its manifest ``recovered``."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    mcap = folder / "session.mcap"
    out: dict[str, Any] = {"session": str(folder), "status_before": manifest.get("status")}
    if not mcap.exists():
        raise RecoverError(f"{folder}: no session.mcap to recover")
    before = read_mcap(mcap)
    if before.complete:
        out["mcap"] = {"frames": len(before.frames), "rewritten": False}
    else:
        tmp = folder / ".session.mcap.recovering"
        tmp.unlink(missing_ok=True)
        info = rewrite_mcap(mcap, tmp, manifest)
        damaged = folder / "session.mcap.damaged"
        os.replace(mcap, damaged)
        os.replace(tmp, mcap)
        out["mcap"] = {**info, "rewritten": True, "damaged_copy": damaged.name}
    after = read_mcap(mcap)
    if not after.complete:
        raise RecoverError(f"{mcap}: rewritten file is still incomplete")
    lr = folder / "lerobot"
    out["lerobot"] = reconcile(lr) if lr.exists() else {"episodes": 0, "frames": 0, "removed": 0}
    fr = after.frames
    counts = {
        "frames": len(fr),
        "events": len(after.events),
        "episodes": out["lerobot"]["episodes"],
        "lerobot_frames": out["lerobot"]["frames"],
        "duration_s": float(fr["t_ns"][-1] - fr["t_ns"][0]) / 1e9 if len(fr) > 1 else 0.0,
    }
    if manifest.get("status") == "complete" and not out["mcap"].get("rewritten"):
        out["status"] = "complete"
        return out
    m = finish_manifest(folder, manifest, "recovered", counts, recovery=out)
    out["status"] = m["status"]
    out["counts"] = counts
    return out
