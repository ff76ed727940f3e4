"""Recover: truncated MCAPs become complete again; crash tests with kill -9 (recorder, session)."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rehabdata.config import Config
from rehabdata.datasets.recover import recover_session
from rehabdata.recorders.manifest import (
    finish_manifest,
    read_manifest,
    sha256_file,
    write_manifest,
)
from rehabdata.recorders.mcap_reader import read_mcap
from rehabdata.recorders.synthetic import synthetic_frames
from rehabdata.session import frames_for_plan, session_folder, write_session_from_frames

PLAN = {"exercise": "centre_out", "level": 1, "seconds": 12}
#: long enough that the recorder is still writing when it is killed (it drains ~20k frames/s)
LONG_PLAN = {**PLAN, "seconds": 120}


def _trials(fr):
    ks = sorted({int(k) for k in fr["trial_index"] if k >= 0})
    return {k: fr[fr["trial_index"] == k] for k in ks}


def _check_recovered(folder, expected):
    """Recovered MCAP is a bit-exact prefix; every LeRobot episode is a whole expected trial."""
    s = read_mcap(folder / "session.mcap")
    assert s.complete
    n = len(s.frames)
    assert s.frames.tobytes() == expected[:n].tobytes()
    info_path = folder / "lerobot/meta/info.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {"total_episodes": 0}
    trials = _trials(expected)
    for k in range(info["total_episodes"]):
        tab = pq.read_table(folder / f"lerobot/data/chunk-000/file-{k:03d}.parquet")
        np.testing.assert_array_equal(tab.column("rehab.tick").to_numpy(), trials[k]["tick"])
    ended = [k for k, t in trials.items() if n and t["tick"][-1] < s.frames["tick"][-1]]
    assert info["total_episodes"] >= len(ended) - 1
    assert read_manifest(folder)["status"] == "recovered"
    return s


def _check_recovered_self(folder):
    """For a session from the real control loop (not reproducible bit for bit): the recovered
    MCAP is complete with contiguous ticks from 0, and every LeRobot episode is, bit for bit, a
    whole trial of the recovered frames, except possibly the last one in progress."""
    s = read_mcap(folder / "session.mcap")
    assert s.complete
    n = len(s.frames)
    np.testing.assert_array_equal(s.frames["tick"], np.arange(n))
    info_path = folder / "lerobot/meta/info.json"
    info = json.loads(info_path.read_text()) if info_path.exists() else {"total_episodes": 0}
    trials = _trials(s.frames)
    for k in range(info["total_episodes"]):
        tab = pq.read_table(folder / f"lerobot/data/chunk-000/file-{k:03d}.parquet")
        ticks = tab.column("rehab.tick").to_numpy()
        if k in trials and k < max(trials):
            np.testing.assert_array_equal(ticks, trials[k]["tick"])
        np.testing.assert_array_equal(tab.column("rehab.t_ns").to_numpy(), s.frames["t_ns"][ticks])
    ended = [k for k in trials if k < max(trials, default=-1)]
    assert info["total_episodes"] >= len(ended) - 1
    assert read_manifest(folder)["status"] == "recovered"
    return s


def test_recover_truncated_file(tmp_path):
    fr, ev = synthetic_frames(n_trials=4, trial_s=1.0, rest_s=0.3)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="a")
    m = read_manifest(folder)
    assert m["status"] == "complete" and m["counts"]["frames"] == len(fr)
    data = (folder / "session.mcap").read_bytes()
    (folder / "session.mcap").write_bytes(data[: len(data) // 2])
    finish_manifest(folder, m, "interrupted", {})
    out = recover_session(folder)
    assert out["mcap"]["rewritten"] and out["status"] == "recovered"
    s = _check_recovered(folder, fr)
    assert 0 < len(s.frames) < len(fr)
    assert (folder / "session.mcap.damaged").exists()
    assert s.info["patient_id"] == "P001" and "config.json" in s.attachments


def test_a_crashed_session_recovered_ends_when_its_frames_end_and_has_every_count(tmp_path):
    """A recorder killed mid-session leaves the manifest `recording`, with no end and no
    counts: recovered later, the session ends when its last recovered frame was taken (not
    when it was recovered), and its counts have every key a closed session's have."""
    import datetime as dt

    from rehabdata.recorders.manifest import write_manifest

    fr, ev = synthetic_frames(n_trials=4, trial_s=1.0, rest_s=0.3)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="a")
    closed = read_manifest(folder)
    mcap = folder / "session.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size * 2 // 3])
    write_manifest(folder, {**closed, "status": "recording", "ended_utc": None, "counts": {}})
    recover_session(folder)
    m = read_manifest(folder)
    s = read_mcap(mcap)
    assert 0 < len(s.frames) < len(fr)

    def utc(ts):
        return dt.datetime.fromisoformat(ts.replace("Z", "+00:00"))

    lasted = (s.frames["t_ns"][-1] - s.frames["t_ns"][0]) / 1e9
    took = (utc(m["ended_utc"]) - utc(m["started_utc"])).total_seconds()
    assert took == pytest.approx(lasted, abs=1e-3), (m["started_utc"], m["ended_utc"])
    assert set(m["counts"]) == set(closed["counts"]), m["counts"]
    trials = s.frames["trial_index"]
    assert m["counts"]["trials"] == len(set(trials[trials >= 0].tolist()))
    assert m["counts"]["mcap_flushes"] >= 1 and m["counts"]["ring_overflows"] == 0


def test_a_second_recovery_keeps_the_first_backup(tmp_path):
    """Recovering a session twice keeps both damaged originals and both recovery records."""
    fr, ev = synthetic_frames(n_trials=4, trial_s=1.0, rest_s=0.3)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="a")
    recorded = read_manifest(folder)
    ended = recorded["ended_utc"]
    mcap = folder / "session.mcap"
    first = mcap.read_bytes()[: mcap.stat().st_size // 2]
    mcap.write_bytes(first)
    # a file recorded complete and cut short since: damage, reported, its record kept
    out = recover_session(folder)
    assert out["mcap"]["damaged_copy"] == "session.mcap.damaged"
    assert out["status"] == "damaged" and out["ok"] is False
    assert out["damaged"][0]["file"] == "session.mcap"
    assert f"of {len(fr)} recorded" in out["damaged"][0]["problem"]
    assert out["files_before"]["session.mcap"] == recorded["files"]["session.mcap"]
    repaired = read_manifest(folder)
    assert repaired["status"] == "recovered"
    assert repaired["recovery"]["files_before"] == out["files_before"]
    second = mcap.read_bytes()[:-100]  # the recovered file, cut off again
    mcap.write_bytes(second)
    out = recover_session(folder)
    assert out["status"] == "damaged" and out["mcap"]["damaged_copy"] == "session.mcap.damaged.2"
    assert repaired["files"]["session.mcap"] == recorded["files"]["session.mcap"]
    assert out["files_before"]["session.mcap"] == recorded["files"]["session.mcap"]
    assert f"of {len(fr)} recorded" in out["damaged"][0]["problem"]
    assert (folder / "session.mcap.damaged").read_bytes() == first
    assert (folder / "session.mcap.damaged.2").read_bytes() == second
    m = read_manifest(folder)
    copies = [r["mcap"]["damaged_copy"] for r in m["recoveries"]]
    assert copies == ["session.mcap.damaged", "session.mcap.damaged.2"]
    assert m["recovery"] == m["recoveries"][-1]
    assert m["recoveries"][0]["counts_before"]["frames"] == len(fr)
    assert m["ended_utc"] == ended


@pytest.mark.parametrize("how", ["complete", "crashed"])
def test_recover_reports_a_corrupt_lerobot_file_and_keeps_it(tmp_path, capsys, how):
    """A LeRobot data file cut to 1000 bytes: not "complete", exit code 1, the file untouched.
    ``complete``: the manifest's checksums tell it; ``crashed``: a session killed while
    recording (no checksums yet), so only reading the parquet file tells it."""
    from rehabdata.cli import main

    fr, ev = synthetic_frames(n_trials=2, trial_s=1.0, rest_s=0.3)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="a")
    data = folder / "lerobot/data/chunk-000/file-000.parquet"
    damaged = data.read_bytes()[:1000]
    data.write_bytes(damaged)
    if how == "crashed":
        mcap = folder / "session.mcap"
        mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
        m = read_manifest(folder)
        write_manifest(folder, {**m, "status": "recording", "counts": {}, "files": {}})
    before = (folder / "manifest.json").read_bytes()
    out = recover_session(folder)
    assert out["status"] == "damaged" and out["ok"] is False
    assert [d["file"] for d in out["damaged"]] == ["lerobot/data/chunk-000/file-000.parquet"]
    assert data.read_bytes() == damaged
    assert main(["recover", str(folder)]) == 1
    text = capsys.readouterr().out
    assert "damaged" in text and "lerobot/data/chunk-000/file-000.parquet" in text
    assert "complete" not in text
    assert data.read_bytes() == damaged
    m = read_manifest(folder)
    if how == "complete":  # nothing was repaired: the manifest is as recorded
        assert (folder / "manifest.json").read_bytes() == before
    else:  # the MCAP was repaired and the damage recorded
        assert m["status"] == "recovered" and m["recovery"]["damaged"] == out["damaged"]


def _damage(folder, kind):
    """Damage a closed session folder after it was recorded (as a disk or a person might)."""
    mcap = folder / "session.mcap"
    data_file = folder / "lerobot/data/chunk-000/file-000.parquet"
    if kind == "mcap_empty":  # `: > session.mcap`
        mcap.write_bytes(b"")
    elif kind == "mcap_truncated":
        mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    elif kind in ("mcap_flipped", "mcap_flipped_unreadable"):
        data = bytearray(mcap.read_bytes())
        # a bit in the middle (a chunk's data: still reads), or in the top byte of the length
        # of the record after the header (the file reads as cut off there)
        at = len(data) // 2 if kind == "mcap_flipped" else _header_end(bytes(data)) + 8
        data[at] ^= 0x01
        mcap.write_bytes(bytes(data))
    elif kind == "lerobot_missing":
        data_file.unlink()
    elif kind == "lerobot_changed":
        data = bytearray(data_file.read_bytes())
        data[len(data) // 2] ^= 0x10
        data_file.write_bytes(bytes(data))
    else:
        raise AssertionError(kind)


@pytest.mark.parametrize(
    "kind",
    [
        "mcap_empty",
        "mcap_truncated",
        "mcap_flipped",
        "mcap_flipped_unreadable",
        "lerobot_missing",
        "lerobot_changed",
    ],
)
def test_damage_is_reported_by_every_later_recovery(tmp_path, capsys, kind):
    """A file changed or lost after a complete session was recorded is damage that recover
    cannot repair: the first run reports it (exit code 1), and so do the second and third, as
    the manifest keeps the file's recorded checksum (also when the first run rewrote a cut
    session.mcap into a readable one from what was left: that one holds fewer frames than
    were recorded, so `rehab recover` never calls it intact)."""
    from rehabdata.cli import main

    fr, ev = synthetic_frames(n_trials=2, trial_s=1.0, rest_s=0.3)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="a")
    recorded = read_manifest(folder)
    _damage(folder, kind)
    damaged_file = (
        "session.mcap" if kind.startswith("mcap") else "lerobot/data/chunk-000/file-000.parquet"
    )
    rewritten = kind in ("mcap_empty", "mcap_truncated", "mcap_flipped_unreadable")
    for run in range(3):
        assert main(["recover", str(folder), "--json"]) == 1, run
        out = json.loads(capsys.readouterr().out)
        assert out["status"] == "damaged" and out["ok"] is False, (run, out)
        assert [d["file"] for d in out["damaged"]] == [damaged_file], (run, out["damaged"])
        assert out["mcap"]["rewritten"] == (rewritten and run == 0), run
        m = read_manifest(folder)
        for name, rec in recorded["files"].items():  # nothing recorded is lost or replaced
            assert m["files"][name] == rec, (run, name)
        assert m["status"] == ("recovered" if rewritten else "complete"), run
        if rewritten:
            first = m["recoveries"][0]
            assert len(m["recoveries"]) == 1, run  # a later run repairs nothing, writes nothing
            assert first["files_before"]["session.mcap"] == recorded["files"]["session.mcap"]
            assert first["counts_before"] == recorded["counts"]
            assert first["mcap"]["file"]["sha256"] == sha256_file(folder / "session.mcap")
            if run:
                problem = out["damaged"][0]["problem"]
                assert f"of {len(fr)} recorded" in problem and "session.mcap.damaged" in problem
        assert main(["recover", str(folder)]) == 1, run
        text = capsys.readouterr().out
        assert f"damaged, not repaired (left as found): {damaged_file}" in text, text
        if kind.startswith("mcap"):
            assert "is intact" not in text, text


def test_info_says_a_truncated_mcap_is_damaged(tmp_path, capsys):
    from rehabdata.cli import main

    fr, ev = synthetic_frames(n_trials=2, trial_s=1.0, rest_s=0.3)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="a")
    assert main(["info", str(folder)]) == 0
    assert "TRUNCATED" not in capsys.readouterr().out
    mcap = folder / "session.mcap"
    for size in (mcap.stat().st_size // 2, 0):
        mcap.write_bytes(mcap.read_bytes()[:size])
        assert main(["info", str(folder)]) == 0
        text = capsys.readouterr().out
        readable = len(read_mcap(mcap).frames)
        assert readable < len(fr)
        assert "TRUNCATED" in text and "rehab recover" in text
        assert f"{readable} frames readable of the {len(fr)} the manifest recorded" in text


def _header_end(data: bytes) -> int:
    """Where the MCAP header record ends (magic, then opcode u8, length u64, body)."""
    assert data[8] == 0x01  # the header's opcode (MCAP spec)
    return 8 + 9 + int.from_bytes(data[9:17], "little")


@pytest.mark.parametrize("cut", ["empty", "part_of_magic", "magic", "part_of_header", "header"])
def test_a_recording_killed_before_its_metadata_reads_as_empty_and_recovers(tmp_path, cut):
    """A kill just after `rehab record` created session.mcap leaves it with at most its header.
    `rehab info` says interrupted with no frames; recover makes it a complete empty session."""
    fr, ev = synthetic_frames(n_trials=1, trial_s=0.2, rest_s=0.1)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="k")
    data = (folder / "session.mcap").read_bytes()
    end = _header_end(data)
    n = {"empty": 0, "part_of_magic": 5, "magic": 8, "part_of_header": end - 3, "header": end}
    (folder / "session.mcap").write_bytes(data[: n[cut]])
    import shutil

    shutil.rmtree(folder / "lerobot")
    m = read_manifest(folder)
    write_manifest(folder, {**m, "status": "recording", "counts": {}, "files": {}})
    rehab = [sys.executable, "-m", "rehabdata"]
    r = subprocess.run([*rehab, "info", str(folder), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert (got["status"], got["frames"], got["events"], got["mcap_complete"]) == (
        "interrupted",
        0,
        0,
        False,
    )
    out = recover_session(folder)
    assert out["status"] == "recovered" and out["mcap"]["metadata_rebuilt"]
    s = read_mcap(folder / "session.mcap")
    assert s.complete and len(s.frames) == 0
    assert s.info["session_id"] == "k" and s.info["patient_id"] == "P001"
    assert (folder / "session.mcap.damaged").read_bytes() == data[: n[cut]]
    after = read_manifest(folder)
    assert after["status"] == "recovered" and after["counts"]["frames"] == 0


def test_a_foreign_file_cut_off_early_is_still_refused(tmp_path):
    from mcap.writer import Writer

    from rehabdata.recorders.mcap_reader import McapFileError

    path = tmp_path / "other.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="someone else")
        fh.flush()  # killed here: magic and a header of another profile, nothing more
    with pytest.raises(McapFileError, match="no session metadata"):
        read_mcap(path)
    path.write_bytes(b"\x89MCAP0\r\n garbage")  # not a header record after the magic
    with pytest.raises(McapFileError, match="no session metadata"):
        read_mcap(path)
    path.write_bytes(b"\x89MCAX")
    with pytest.raises(McapFileError, match="bad magic"):
        read_mcap(path)


def test_existing_session_refused(tmp_path):
    fr, ev = synthetic_frames(n_trials=1, trial_s=0.2, rest_s=0.1)
    write_session_from_frames(tmp_path, "P001", fr, ev, session_id="a")
    from rehabdata.session import SessionExistsError

    with pytest.raises(SessionExistsError):
        session_folder(tmp_path, "P001", "a")
    # nor another patient's session of the same id: the catalog and exports know a session
    # by its id (P002's "a" was refused as corrupt by the catalog, and by an export of both)
    with pytest.raises(SessionExistsError, match=r"'a' is taken already, by .*P001"):
        session_folder(tmp_path, "P002", "a")
    assert not (tmp_path / "P002").exists()
    assert session_folder(tmp_path, "P002", "b") == tmp_path / "P002" / "b"


def test_a_dangling_link_in_a_session_s_place_is_refused_in_one_line(tmp_path):
    from rehabdata.session import SessionExistsError

    (tmp_path / "P001").mkdir()
    (tmp_path / "P001" / "a").symlink_to(tmp_path / "gone")
    with pytest.raises(SessionExistsError, match="exists already"):
        session_folder(tmp_path, "P001", "a")


def test_two_runs_given_one_session_id_at_once_leave_the_first_one_s_session_alone(
    tmp_path, monkeypatch
):
    # the race: both runs passed the check before either made the folder. The first one's
    # session is live (its manifest says recording); the second must be refused, and neither
    # write into it nor mark it interrupted (its recorder failed, and was taken for its own)
    import rehabdata.session as session_mod
    from rehabdata.recorders.manifest import new_manifest, read_manifest, write_manifest
    from rehabdata.session import SessionExistsError, run_session

    folder = tmp_path / "P001" / "same"
    folder.mkdir(parents=True)
    write_manifest(folder, new_manifest("same", "P001", Config(), {}))
    before = (folder / "manifest.json").read_bytes()
    monkeypatch.setattr(session_mod, "session_folder", lambda d, p, s: Path(d) / p / s)
    plan = {"blocks": [{"exercise": "centre_out", "level": 1, "repetitions": 1}]}
    with pytest.raises(SessionExistsError, match="exists already"):
        run_session(tmp_path, "P001", plan=plan, session_id="same")
    assert (folder / "manifest.json").read_bytes() == before
    assert read_manifest(folder)["status"] == "recording"
    assert sorted(p.name for p in folder.iterdir()) == ["manifest.json"]


def test_a_reserved_folder_in_which_no_session_began_is_removed(tmp_path):
    from rehabdata.session import release_session_folder, reserve_session_folder

    folder = reserve_session_folder(tmp_path, "P001", "r1")
    assert folder.is_dir() and not any(folder.iterdir())
    assert release_session_folder(folder) and not folder.exists()
    folder = reserve_session_folder(tmp_path, "P001", "r2")
    (folder / "manifest.json").write_text("{}")
    assert not release_session_folder(folder)  # (a folder holding anything stays)
    assert (folder / "manifest.json").exists()


def _recorder_crash_run(tmp_path, seed, delay):
    from rehabdata.recorders.process import recorder_main
    from rehabdata.ring import LoopShm
    from rehabdata.session import _feeder_main

    cfg = Config()
    ctx = mp.get_context("spawn")
    shm = LoopShm.create(1024)
    folder = tmp_path / "P001" / f"r{seed}"
    folder.parent.mkdir(parents=True, exist_ok=True)
    rec = ctx.Process(
        target=recorder_main,
        args=(shm.name, str(folder), f"r{seed}", "P001", cfg.to_dict(), PLAN, {"fsync": False}),
    )
    rec.start()
    while not (folder / "manifest.json").exists():
        time.sleep(0.01)
    first = ctx.Event()  # set by the producer once its first frame is in the ring
    feed = ctx.Process(
        target=_feeder_main, args=(shm.name, cfg.to_dict(), LONG_PLAN, seed, False, first)
    )
    feed.start()
    assert first.wait(60)
    time.sleep(delay)
    os.kill(rec.pid, signal.SIGKILL)
    rec.join()
    consumed = shm.frames.written - shm.frames.available()  # the read index
    shm.request_stop()
    feed.join()
    shm.close()
    shm.unlink()
    return folder, consumed, rec.exitcode


@pytest.mark.slow
def test_crash_kill_recorder(tmp_path):
    """kill -9 the recorder at random moments (10 runs): at most ~1 s of frames lost."""
    rng = np.random.default_rng(6)
    losses = []
    for run in range(10):
        folder, consumed, code = _recorder_crash_run(tmp_path, run, float(rng.uniform(0.05, 0.6)))
        assert code == -signal.SIGKILL
        assert read_manifest(folder)["status"] == "recording"
        recover_session(folder)
        exp, _ = frames_for_plan(Config(), LONG_PLAN, seed=run)
        s = _check_recovered(folder, exp)
        n = len(s.frames)
        if consumed and n:
            lost_s = (exp["t_ns"][consumed - 1] - exp["t_ns"][n - 1]) / 1e9
            losses.append(lost_s)
            assert lost_s <= 1.02  # 0.75 s chunk + 64-frame drain batch
    sys.stderr.write(f"recorder kill: lost {np.round(losses, 3).tolist()} s\n")


@pytest.mark.slow
def test_crash_kill_whole_session(tmp_path):
    """kill -9 the whole `rehab record` process group at random moments (10 runs)."""
    rng = np.random.default_rng(7)
    rehab = [sys.executable, "-m", "rehabdata"]
    for run in range(10):
        sid = f"w{run}"
        p = subprocess.Popen(
            [
                *rehab,
                "record",
                "--sim",
                "--patient",
                "P001",
                "--exercise",
                "centre_out",
                "--level",
                "1",
                "--seconds",
                "12",
                "--data",
                str(tmp_path),
                "--session-id",
                sid,
                "--seed",
                str(run),
            ],
            start_new_session=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        folder = tmp_path / "P001" / sid
        t0 = time.monotonic()
        while not (folder / "session.mcap").exists() and time.monotonic() - t0 < 30:
            time.sleep(0.01)
        time.sleep(float(rng.uniform(0.0, 0.6)))
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        m = read_manifest(folder)
        if m["status"] == "complete":  # finished before the kill
            continue
        assert m["status"] == "recording"
        info = subprocess.run(
            [*rehab, "info", str(folder), "--json"], capture_output=True, text=True, check=True
        )
        assert json.loads(info.stdout)["status"] == "interrupted"
        recover_session(folder)
        _check_recovered_self(folder)


def test_a_backup_copy_that_fails_leaves_no_partial_backup(tmp_path, monkeypatch):
    """Where hard links are refused (a FAT drive), the backup is a copy; a copy that fails
    (a full disk) leaves neither a partial backup nor its temporary file, and a second try
    takes the same name."""
    import errno

    from rehabdata.datasets import recover as R

    f = tmp_path / "session.mcap"
    f.write_bytes(b"x" * 3_000_000)

    def no_link(*a):
        raise OSError(errno.EPERM, "no hard links here")

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(R.os, "link", no_link)
    monkeypatch.setattr(R.os, "fsync", full)
    with pytest.raises(OSError, match="No space"):
        R.keep_backup(f)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["session.mcap"]
    monkeypatch.undo()
    monkeypatch.setattr(R.os, "link", no_link)
    assert R.keep_backup(f).name == "session.mcap.damaged"
    assert (tmp_path / "session.mcap.damaged").read_bytes() == f.read_bytes()


@pytest.mark.parametrize("what", ["manifest.json", "lerobot/meta/info.json", "session.mcap"])
@pytest.mark.parametrize("command", ["info", "recover"])
def test_a_named_pipe_or_bad_json_in_a_session_is_one_line_not_a_hang(
    tmp_path, capsys, what, command
):
    """A named pipe where a session's manifest or LeRobot info.json goes would never end a read
    (rehab info and recover hung), and a bad info.json gave rehab info a traceback: each is
    reported in one line, with a non-zero exit code."""
    import os

    from rehabdata.cli import main

    fr, ev = synthetic_frames(n_trials=1, trial_s=0.5, rest_s=0.2)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="a")
    target = folder / what
    target.unlink()
    os.mkfifo(target)
    assert main([command, str(folder)]) != 0
    out, err = capsys.readouterr()
    if command == "recover" and what.endswith("info.json"):  # (reported as damage)
        assert "damaged" in out and "info.json" in out, out
    else:
        assert err.count("\n") == 1 and what.rsplit("/", 1)[-1] in err, err
    if what == "session.mcap":  # (not "no such MCAP file": it is there, and is no file)
        assert "not a regular file" in err, err
    if what.endswith("info.json") and command == "info":
        for bad in (b"{not json", b"\xff\xfe", b"[1, 2]", b"{}"):
            target.unlink()
            target.write_bytes(bad)
            assert main(["info", str(folder)]) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and "info.json" in err, err


def test_a_session_still_being_recorded_is_not_recovered(tmp_path):
    """``rehab recover`` on a session while it recorded rewrote the MCAP from what it held then
    and set the file aside as damaged; the recorder went on writing into the file set aside,
    and the session read as complete with a quarter of its frames. The recorder holds a lock
    on its MCAP while it writes (gone with its process): a recovery is refused while it is
    held, and nothing is touched."""
    import fcntl

    from rehabdata.datasets.recover import RecoverError
    from rehabdata.recorders.manifest import write_manifest
    from rehabdata.recorders.mcap_writer import McapSessionWriter, being_recorded

    w = McapSessionWriter(tmp_path / "live.mcap", {"session_id": "x", "patient_id": "P001"})
    assert being_recorded(tmp_path / "live.mcap")
    w.close()
    assert not being_recorded(tmp_path / "live.mcap")
    w = McapSessionWriter(tmp_path / "kept.mcap", {"session_id": "y", "patient_id": "P001"})
    w.close(keep_lock=True)  # (held on while the session writer completes the manifest)
    assert being_recorded(tmp_path / "kept.mcap")
    w.unlock()
    assert not being_recorded(tmp_path / "kept.mcap")
    fr, ev = synthetic_frames(n_trials=4, trial_s=1.0, rest_s=0.3)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="a")
    closed = read_manifest(folder)
    mcap = folder / "session.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size * 2 // 3])
    live_manifest = {**closed, "status": "recording", "ended_utc": None, "counts": {}}
    live_manifest["files"] = {}  # (checksums come at the close)
    write_manifest(folder, live_manifest)
    data = mcap.read_bytes()
    with open(mcap, "ab") as live:  # (as the recorder holds it)
        fcntl.flock(live.fileno(), fcntl.LOCK_EX)
        with pytest.raises(RecoverError, match="being recorded now"):
            recover_session(folder)
    assert mcap.read_bytes() == data and not (folder / "session.mcap.damaged").exists()
    assert read_manifest(folder)["status"] == "recording"
    assert recover_session(folder)["status"] == "recovered"  # (once it is let go)


def test_a_session_is_being_recorded_until_its_manifest_is_complete(tmp_path, monkeypatch):
    """The MCAP closes first and the manifest is completed after (the checksums of every file):
    a recovery in between took a session whose manifest still said recording, unlocked, for a
    crashed one, and raced the recorder's write of its manifest."""
    from rehabdata.recorders import session_writer as sw
    from rehabdata.recorders.mcap_writer import being_recorded

    seen = []
    real = sw.finish_manifest

    def finish(folder, *a, **kw):
        seen.append(being_recorded(Path(folder) / "session.mcap"))
        return real(folder, *a, **kw)

    monkeypatch.setattr(sw, "finish_manifest", finish)
    fr, ev = synthetic_frames(n_trials=1, trial_s=0.3, rest_s=0.1)
    folder = write_session_from_frames(tmp_path, "P001", fr, ev, Config(), {}, session_id="a")
    assert seen == [True]
    assert not being_recorded(folder / "session.mcap")
    assert read_manifest(folder)["status"] == "complete"
