"""Recover a session folder after a crash (``rehab recover``).

* ``session.mcap``: a file cut off by a crash has no summary and footer (readers that need the
  index refuse it). Every record of the completed chunks is streamed out
  (:func:`rehabdata.recorders.mcap_reader.read_mcap` with ``keep_records``) and rewritten into a
  new, complete, indexed MCAP, which then replaces the original atomically; the damaged original
  is kept as ``session.mcap.damaged`` (an existing backup is never replaced: a later one is
  ``session.mcap.damaged.2``, ``.3``, ...).
* ``lerobot/``: brought back to its last committed episode (orphan files removed).
* Checks: every file the manifest lists (``files``: bytes and SHA-256) and every committed
  LeRobot parquet file (readable). Damage that cannot be repaired here (a changed or unreadable
  file) is reported, never deleted: status ``damaged`` and ``ok: false`` (exit code 1).
* ``manifest.json``: status ``recovered`` with what was found and what was lost (``recovery``,
  the latest; ``recoveries``, every one in order). The recorded checksum of a damaged file stays
  in ``files`` (also of a ``session.mcap`` rewritten from its damaged original), so every later
  recovery still reports the damage.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from rehabdata.errors import UserError
from rehabdata.recorders.lerobot_writer import (
    CHUNKS_SIZE,
    DATA_PATH,
    EPISODES_PATH,
    fsync_dir,
    read_info,
    reconcile,
)
from rehabdata.recorders.manifest import (
    finish_manifest,
    read_manifest,
    session_info,
    sha256_file,
    utc_after,
    utc_now,
    write_manifest,
)
from rehabdata.recorders.mcap_reader import read_mcap
from rehabdata.recorders.mcap_writer import (
    PROFILE,
    SESSION_METADATA,
    being_recorded,
    session_metadata_record,
)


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


def backup_path(path: Path) -> Path:
    """The first free backup name of ``path``: ``<name>.damaged``, ``<name>.damaged.2``, ..."""
    base = path.with_name(f"{path.name}.damaged")
    cand, n = base, 2
    while cand.exists() or cand.is_symlink():
        cand = path.with_name(f"{base.name}.{n}")
        n += 1
    return cand


def keep_backup(path: Path) -> Path:
    """Keep the current content of ``path`` under :func:`backup_path`, never replacing a file.

    ``path`` itself stays in place (a hard link, or a copy where the file system has none), so
    the caller can then ``os.replace`` it with its repaired version atomically."""
    while True:
        dst = backup_path(path)
        try:
            os.link(path, dst)  # refuses an existing dst: a backup that appeared meanwhile stays
        except FileExistsError:
            continue
        except OSError:  # no hard links here: copy, again refusing an existing dst
            try:
                open(dst, "xb").close()  # the name, reserved (an existing one is refused)
            except FileExistsError:
                continue
            tmp = dst.with_name(f".{dst.name}.copying")
            try:  # copied whole, then put in place: a failed copy leaves no partial backup
                with open(path, "rb") as src, open(tmp, "wb") as fh:
                    while block := src.read(1 << 20):
                        fh.write(block)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, dst)
            except BaseException:
                tmp.unlink(missing_ok=True)
                dst.unlink(missing_ok=True)
                raise
        fsync_dir(path.parent)
        return dst


def check_files(folder: Path, manifest: dict[str, Any], skip: set[str]) -> list[dict[str, str]]:
    """The files the manifest lists (``files``: bytes, sha256) that are missing or changed."""
    files = manifest.get("files")
    problems = []
    for rel, rec in (files if isinstance(files, dict) else {}).items():
        if rel in skip or not isinstance(rec, dict):
            continue
        p = folder / rel
        if not p.is_file():
            problems.append({"file": rel, "problem": "missing (the manifest lists it)"})
            continue
        size = p.stat().st_size
        if isinstance(rec.get("bytes"), int) and size != rec["bytes"]:
            problems.append(
                {"file": rel, "problem": f"{size} bytes, the manifest recorded {rec['bytes']}"}
            )
        elif rec.get("sha256") and sha256_file(p) != rec["sha256"]:
            problems.append({"file": rel, "problem": "SHA-256 differs from the manifest's"})
    return problems


def check_lerobot(root: Path) -> list[dict[str, str]]:
    """The committed files of a LeRobot dataset (``meta/info.json``, the episodes table, tasks,
    each committed episode's data file) that are missing or unreadable."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    info_path = root / "meta" / "info.json"
    if not info_path.exists():
        return []  # nothing committed (reconcile keeps an empty dataset)
    rel = f"{root.name}/meta/info.json"
    try:
        total = read_info(info_path)["total_episodes"]  # (a pipe: no endless read)
    except UserError as e:
        return [{"file": rel, "problem": f"unreadable: {str(e).split(': ', 1)[-1]}"}]
    names = [
        DATA_PATH.format(chunk_index=k // CHUNKS_SIZE, file_index=k % CHUNKS_SIZE)
        for k in range(total)
    ]
    if total:
        names = [EPISODES_PATH, "meta/tasks.parquet", *names]
    problems = []
    for name in names:
        p = root / name
        rel = f"{root.name}/{name}"
        if not p.is_file():
            problems.append({"file": rel, "problem": "missing (committed in meta/info.json)"})
            continue
        try:
            pq.read_table(p)
        except (pa.ArrowException, OSError) as e:
            why = str(e).splitlines()[0] if str(e) else type(e).__name__
            why = why.replace(f"Could not open Parquet input source '{p}': ", "")
            problems.append({"file": rel, "problem": f"unreadable parquet: {why}"})
    return problems


def _mcap_damage(manifest: dict[str, Any]) -> dict[str, Any] | None:
    """The first recovery record that found ``session.mcap`` changed after it was recorded and
    rewrote it (``files_before`` holds the checksum recorded before), or None."""
    recoveries = manifest.get("recoveries")
    if not isinstance(recoveries, list):
        recoveries = [manifest["recovery"]] if isinstance(manifest.get("recovery"), dict) else []
    for r in recoveries:
        before = r.get("files_before") if isinstance(r, dict) else None
        if isinstance(before, dict) and isinstance(before.get("session.mcap"), dict):
            return r
    return None


def recover_session(folder: str | Path) -> dict[str, Any]:
    """Make the session folder readable again and mark its manifest ``recovered``.

    Damage that cannot be repaired (a file the manifest lists that changed or went missing, an
    unreadable committed LeRobot file) is reported in ``damaged`` with status ``damaged`` and
    ``ok: false``; nothing damaged is deleted or replaced."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    mcap = folder / "session.mcap"
    out: dict[str, Any] = {"session": str(folder), "status_before": manifest.get("status")}
    if not mcap.exists():
        raise RecoverError(f"{folder}: no session.mcap to recover")
    if being_recorded(mcap):  # (its recorder would go on writing into the file kept aside)
        raise RecoverError(f"{folder}: is being recorded now; recover it once the recording ends")
    before = read_mcap(mcap)
    # an MCAP the manifest recorded (bytes, SHA-256) that has changed since: damage done after
    # the recording, not a crash (a crash leaves no record, or one of the file as it was cut)
    recorded = dict(manifest["files"]) if isinstance(manifest.get("files"), dict) else {}
    # an earlier recovery that rewrote a changed MCAP: the damage stays (the rewritten file
    # holds only what was readable), so the file is still checked against the record it kept
    # (a manifest written before that record was kept in `files` lists the rewritten file)
    earlier_damage = _mcap_damage(manifest)
    if earlier_damage is not None:
        recorded["session.mcap"] = earlier_damage["files_before"]["session.mcap"]
    changed = (
        check_files(folder, {"files": {"session.mcap": recorded["session.mcap"]}}, set())
        if isinstance(recorded.get("session.mcap"), dict)
        else []
    )
    # the frames the recorded MCAP held: counted before the first recovery that found it
    # changed (the counts since are of the rewritten file), else the manifest's
    counts_recorded = (
        earlier_damage.get("counts_before") if earlier_damage is not None else None
    ) or manifest.get("counts")
    n_rec = counts_recorded.get("frames") if isinstance(counts_recorded, dict) else None
    if before.complete:
        out["mcap"] = {"frames": len(before.frames), "rewritten": False}
    else:
        tmp = folder / ".session.mcap.recovering"
        tmp.unlink(missing_ok=True)
        info = rewrite_mcap(mcap, tmp, manifest)
        damaged = keep_backup(mcap)
        os.replace(tmp, mcap)
        fsync_dir(folder)
        out["mcap"] = {
            **info,
            "rewritten": True,
            "damaged_copy": damaged.name,
            # the rewritten file (the manifest's `files` keeps the recorded one if it changed)
            "file": {"bytes": mcap.stat().st_size, "sha256": sha256_file(mcap)},
        }
    after = read_mcap(mcap)
    if not after.complete:
        raise RecoverError(f"{mcap}: rewritten file is still incomplete")
    # session.mcap is checked against its record above (`changed`)
    problems = check_files(folder, manifest, {"session.mcap"})
    if changed and out["mcap"]["rewritten"]:
        problems.insert(0, {
            "file": "session.mcap",
            "problem": f"changed after it was recorded ({changed[0]['problem']}); "
            f"{len(after.frames)} frames recovered of {n_rec} recorded, the damaged file kept "
            f"as {out['mcap']['damaged_copy']}",
        })  # fmt: skip
        out["files_before"] = {"session.mcap": recorded["session.mcap"]}  # kept, never lost
    elif changed and earlier_damage is not None:
        copy = (earlier_damage.get("mcap") or {}).get("damaged_copy")
        problems.insert(0, {
            "file": "session.mcap",
            "problem": f"changed after it was recorded ({changed[0]['problem']}); rewritten by "
            f"rehab recover on {earlier_damage.get('recovered_utc')} with {len(after.frames)} "
            f"frames of {n_rec} recorded, the damaged file kept as {copy}",
        })  # fmt: skip
    elif changed:
        problems.insert(0, changed[0])
    lr = folder / "lerobot"
    lr_problems = check_lerobot(lr) if lr.exists() else []
    seen = {p["file"] for p in problems}
    problems += [p for p in lr_problems if p["file"] not in seen]
    if any(p["file"].startswith("lerobot/") for p in problems):
        # left as found (no orphan removal either): nothing damaged is deleted
        out["lerobot"] = {"episodes": 0, "frames": 0, "removed": 0, "damaged": True}
        try:
            meta = read_info(lr / "meta" / "info.json")
            out["lerobot"].update(
                episodes=int(meta["total_episodes"]), frames=int(meta["total_frames"])
            )
        except (UserError, ValueError, KeyError, TypeError):
            pass
    elif lr.exists():
        out["lerobot"] = reconcile(lr)
    else:
        out["lerobot"] = {"episodes": 0, "frames": 0, "removed": 0}
    fr = after.frames
    before_counts = manifest.get("counts") if isinstance(manifest.get("counts"), dict) else {}
    counts = {
        "frames": len(fr),
        "events": len(after.events),
        "trials": int(np.unique(fr["trial_index"][fr["trial_index"] >= 0]).size),
        "episodes": out["lerobot"]["episodes"],
        "lerobot_frames": out["lerobot"]["frames"],
        # (what the recorder counted before it died; a crash leaves none: 0)
        "ring_overflows": int(before_counts.get("ring_overflows") or 0),
        "mcap_flushes": int(after.chunks),
        "duration_s": float(fr["t_ns"][-1] - fr["t_ns"][0]) / 1e9 if len(fr) > 1 else 0.0,
    }
    if problems:
        out["damaged"] = problems
        out["ok"] = False
    status = manifest.get("status")
    removed = out["lerobot"].get("removed", 0) > 0
    if not out["mcap"]["rewritten"] and (
        status == "complete" or (status == "recovered" and not removed)
    ):
        # nothing repaired: the manifest stays as recorded (its checksums still tell the damage)
        out["status"] = "damaged" if problems else manifest["status"]
        return out
    out["recovered_utc"] = utc_now()
    out["counts_before"] = manifest.get("counts") or {}
    earlier = manifest.get("recoveries")
    if not isinstance(earlier, list):
        earlier = [manifest["recovery"]] if isinstance(manifest.get("recovery"), dict) else []
    extra: dict[str, Any] = {"recovery": out, "recoveries": [*earlier, out]}
    # when it ended, not when it was recovered: as recorded, or (a crash records none) the
    # start plus the frames recovered
    if manifest.get("ended_utc"):
        extra["ended_utc"] = manifest["ended_utc"]
    elif manifest.get("started_utc"):
        extra["ended_utc"] = utc_after(manifest["started_utc"], counts["duration_s"])
    m = finish_manifest(folder, manifest, "recovered", counts, **extra)
    if problems:
        # keep the recorded checksums of the damaged files, so the damage stays visible to every
        # later check (also of a session.mcap rewritten here: the rewritten file's checksum is
        # in the recovery record, mcap.file; a recorded one never gives way to it)
        kept = {p["file"]: recorded[p["file"]] for p in problems if p["file"] in recorded}
        if kept:
            m["files"] = {**m["files"], **kept}
            write_manifest(folder, m)
    out["status"] = "damaged" if problems else m["status"]
    out["counts"] = counts
    return out
