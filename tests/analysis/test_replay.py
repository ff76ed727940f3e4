"""Rerun replay: every entity path holds one row per frame; links agree with the hand."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest
import rerun as rr

from rehabdata import cli, schema
from rehabdata.analysis import replay as R
from rehabdata.analysis.demo_data import demo_events, demo_frames, write_demo_dataset
from rehabdata.config import Config, serial2r_config
from rehabdata.kinematics import robot_from_config
from rehabdata.recorders.mcap_reader import read_mcap


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    (folder,) = write_demo_dataset(root, patients=("P007",), sessions=1, seconds=10.0)
    return folder


def row_counts(rrd) -> dict[str, int]:
    """Non-null rows per entity path (first non-static component column) on the time axis."""
    rec = rr.dataframe.load_recording(rrd)
    out = {}
    for c in rec.schema().component_columns():
        path = c.entity_path.lstrip("/")
        if c.is_static or path in out:
            continue
        tbl = (
            rec.view(index=R.TIMELINE, contents={c.entity_path: [c.component]}).select().read_all()
        )
        col = tbl.column(f"{c.entity_path}:{c.component}")
        out[path] = len(col) - col.null_count
    return out


def read_column(rrd, path: str, component: str) -> tuple[np.ndarray, list]:
    rec = rr.dataframe.load_recording(rrd)
    tbl = rec.view(index=R.TIMELINE, contents={path: [component]}).select().read_all()
    t = pc.cast(tbl.column(R.TIMELINE), "int64").to_numpy() * 1e-9
    return t, tbl.column(f"/{path}:{component}").to_pylist()


def test_replay_rrd_holds_every_entity_with_one_row_per_frame(session, tmp_path, capsys):
    rrd = tmp_path / "s.rrd"
    assert cli.main(["replay", str(session), "--save", str(rrd), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    mc = read_mcap(session / "session.mcap")  # the archive, read independently
    n = len(mc.frames)
    assert out["frames"] == n
    counts = row_counts(rrd)
    for path in R.frame_entity_paths():
        assert counts.get(path) == n, path
    # every schema field but the time index has its series
    for f in schema.FRAME_FIELDS:
        if f.name != "t_ns":
            assert schema.rerun_path(f) in counts
    # the dataframe view keeps one row per time value: events sharing a tick collapse there
    assert counts["events"] == len({e["t_ns"] for e in mc.events})
    n_trials = len(set(mc.frames["trial_index"][mc.frames["trial_index"] >= 0].tolist()))
    assert counts["world/channel"] == n_trials


def test_replay_times_and_values_round_trip(session, tmp_path):
    rrd = tmp_path / "s.rrd"
    data = R.load_replay_input(session)
    R.replay(data, save=rrd)
    fr = read_mcap(session / "session.mcap").frames
    t, vals = read_column(rrd, "series/estimate/hand_pos", "Scalars:scalars")
    np.testing.assert_allclose(t, (fr["t_ns"] - fr["t_ns"][0]) * 1e-9, atol=1e-9)
    np.testing.assert_allclose(np.array(vals), fr["hand_pos"], rtol=0, atol=1e-12)


def test_links_end_at_the_hand(session, tmp_path):
    """The drawn linkage closes at the handle: FK of the recorded joint angles = hand position."""
    rrd = tmp_path / "s.rrd"
    R.replay(R.load_replay_input(session), save=rrd)
    _, strips = read_column(rrd, "world/robot/links", "LineStrips2D:strips")
    fr = read_mcap(session / "session.mcap").frames
    pts = np.array([s[0] for s in strips])  # five-bar polyline: P, E1, O, E2, P
    np.testing.assert_allclose(pts[:, 0], fr["hand_pos"], atol=1e-6)
    np.testing.assert_allclose(pts[:, 4], fr["hand_pos"], atol=1e-6)
    np.testing.assert_allclose(pts[:, 2], 0.0, atol=1e-12)  # base pivot O
    for elbow in (1, 3):  # proximal l1 = 0.3 m from O, distal l2 = 0.3 m to P
        np.testing.assert_allclose(np.linalg.norm(pts[:, elbow], axis=1), 0.3, atol=1e-6)
        np.testing.assert_allclose(
            np.linalg.norm(pts[:, elbow] - pts[:, 0], axis=1), 0.3, atol=1e-6
        )


def test_replay_from_lerobot_counts_its_frames(session, tmp_path):
    rrd = tmp_path / "l.rrd"
    assert cli.main(["replay", str(session), "--save", str(rrd), "--source", "lerobot"]) == 0
    info = json.loads((session / "lerobot" / "meta" / "info.json").read_text())
    counts = row_counts(rrd)
    for path in R.frame_entity_paths():
        assert counts[path] == info["total_frames"], path


def test_live_view_batches(tmp_path):
    fr = demo_frames(1000)
    rrd = tmp_path / "live.rrd"
    with R.LiveView(Config(), spawn=False, save=rrd) as live:
        for a in range(0, 1000, 300):
            live.log_frames(fr[a : a + 300])
        live.log_events(demo_events(fr))
    counts = row_counts(rrd)
    assert all(counts[p] == 1000 for p in R.frame_entity_paths())
    t, _ = read_column(rrd, "series/timing/period_us", "Scalars:scalars")
    np.testing.assert_allclose(t, np.arange(1000) / 250, atol=1e-9)


@pytest.mark.parametrize("cfg", [Config(), serial2r_config()], ids=["fivebar", "serial2r"])
def test_workspace_boundary_encloses_the_reachable_area(cfg):
    """Shoelace area of the sweep polygon vs a Monte Carlo estimate from robot.reachable."""
    robot = robot_from_config(cfg.robot)
    poly = R.workspace_boundary(robot)
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * abs(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))
    rng = np.random.default_rng(1)
    r = robot.l1 + robot.l2
    pts = rng.uniform(-r, r, (200_000, 2))
    mc = np.mean(robot.reachable(pts)) * (2 * r) ** 2
    assert area == pytest.approx(mc, rel=0.03)
    assert np.all(np.hypot(x, y) <= r + 1e-9)


def test_channel_walls_are_parallel_at_half_width():
    path = np.stack([np.linspace(0, 0.1, 20), np.full(20, 0.3)], -1)
    left, right = R.channel_walls(path, 0.02)
    np.testing.assert_allclose(left[:, 1], 0.32)
    np.testing.assert_allclose(right[:, 1], 0.28)
    ang = np.linspace(0, math.pi, 50)
    arc = 0.1 * np.stack([np.cos(ang), np.sin(ang)], -1)
    left, right = R.channel_walls(arc, 0.01)  # counter-clockwise: the left wall is inside
    np.testing.assert_allclose(np.linalg.norm(left, axis=1), 0.09, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(right, axis=1), 0.11, atol=1e-3)


def test_missing_and_corrupt_sessions_are_clear_errors(tmp_path, capsys):
    assert cli.main(["replay", str(tmp_path / "nope"), "--save", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err
    assert "no such session" in err and err.count("\n") == 1
    bad = tmp_path / "P001" / "bad"
    bad.mkdir(parents=True)
    (bad / "session.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    assert cli.main(["replay", str(bad), "--save", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rehab: error:") and err.count("\n") == 1
    empty = tmp_path / "P001" / "empty"
    empty.mkdir()
    assert cli.main(["replay", str(empty), "--save", str(tmp_path / "x.rrd")]) == 2
    assert "not a session folder" in capsys.readouterr().err


def test_a_replay_never_writes_over_a_sessions_files(session, tmp_path, capsys):
    mcap = session / "session.mcap"
    before = mcap.read_bytes()
    for target in (mcap, session / "manifest.json", tmp_path / "out.txt", tmp_path):
        assert cli.main(["replay", str(session), "--save", str(target)]) == 2, target
        err = capsys.readouterr().err
        assert err.startswith("rehab: error:") and err.count("\n") == 1 and str(target) in err
    assert mcap.read_bytes() == before
    assert not (tmp_path / "out.txt").exists()
    # a plain file is named as what is wrong, not its folder
    f = tmp_path / "notes.txt"
    f.write_text("x")
    assert cli.main(["replay", str(f), "--save", str(tmp_path / "x.rrd")]) == 2
    assert f"{f}: a file, not a session folder" in capsys.readouterr().err


def test_a_save_path_that_cannot_be_written_is_refused_before_replaying(session, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    targets = [
        Path("/proc/x.rrd"),  # a folder that takes no new file (even for root)
        afile / "x.rrd",  # a file where the folder goes
        tmp_path / "nodir" / "x.rrd",  # a folder that does not exist
    ]
    if os.geteuid() != 0:  # (root may write anywhere permissions are concerned)
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        targets.append(ro / "x.rrd")
    before = sorted(tmp_path.rglob("*"))
    for target in targets:
        assert cli.main(["replay", str(session), "--save", str(target)]) == 2, target
        err = capsys.readouterr().err  # (one line: refused before "replaying ..." is printed)
        assert err.startswith("rehab: error:") and err.count("\n") == 1 and str(target) in err, err
        assert not target.exists()
    assert sorted(tmp_path.rglob("*")) == before  # nothing made, not even a probe file


def test_an_existing_rrd_survives_every_failed_replay(session, tmp_path, capsys):
    rrd = tmp_path / "keep.rrd"
    rrd.write_bytes(b"an earlier replay")
    bad = tmp_path / "P001" / "bad"
    bad.mkdir(parents=True)
    (bad / "session.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    for sess in (tmp_path / "nope", bad):
        assert cli.main(["replay", str(sess), "--save", str(rrd)]) == 2, sess
        assert capsys.readouterr().err.startswith("rehab: error:")
    assert rrd.read_bytes() == b"an earlier replay"
    # a replay that works replaces it, and leaves nothing else beside it
    assert cli.main(["replay", str(session), "--save", str(rrd)]) == 0
    assert rrd.read_bytes() != b"an earlier replay" and row_counts(rrd)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["P001", "keep.rrd"]


def test_blueprint_builds():
    assert R.build_blueprint() is not None


def _distance_to_polyline(p: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point of ``p`` (N, 2) to the polyline ``path`` (K, 2)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(
        np.einsum("nkj,kj->nk", p[:, None] - a, ab) / np.maximum((ab * ab).sum(1), 1e-18), 0, 1
    )
    near = a + t[..., None] * ab
    return np.linalg.norm(p[:, None] - near, axis=2).min(1)


def _channel_session():
    """Demo frames at level 2 whose second trial had a specialist's 3 cm channel and whose
    third ran at level 3 (no channel); the other trials' events carry no width. A config with
    a 1.4 cm channel. Returns (frames, events, trials, cfg)."""
    fr = demo_frames(int(16 * 250), assist_level=2, trial_s=3.0)
    trials = sorted(set(fr["trial_index"][fr["trial_index"] >= 0].tolist()))
    assert len(trials) >= 3
    events = demo_events(fr)
    for e in events:
        if e["kind"] == "TRIAL_START" and e["trial_index"] == trials[1]:
            e["data"] = {"level": 2, "channel_width": 0.03}
        if e["kind"] == "TRIAL_START" and e["trial_index"] == trials[2]:
            e["data"] = {"level": 3, "channel_width": 0.0}
    fr["assist_level"][fr["trial_index"] == trials[2]] = 3
    c = Config()
    cfg = dataclasses.replace(c, impedance=dataclasses.replace(c.impedance, channel_width=0.014))
    return fr, events, trials, cfg


def test_the_channel_walls_are_each_trials_own_and_only_where_it_had_a_channel(tmp_path):
    # the trials without a width (no event, or a dataset's derived events): the config's
    fr, events, trials, cfg = _channel_session()
    data = R.ReplayInput.from_frames(fr, events, cfg)
    rrd = tmp_path / "walls.rrd"
    R.replay(data, save=rrd)
    _, rows = read_column(rrd, "world/channel", "LineStrips2D:strips")
    assert len(rows) == len(trials)
    for k, strips in zip(trials, rows, strict=True):
        path = np.array(strips[0])
        walls = [np.array(s) for s in strips[1:]]
        want = {trials[1]: 0.015, trials[2]: None}.get(k, 0.007)
        if want is None:
            assert walls == [], k
            continue
        assert len(walls) == 2, k
        for w in walls:  # the walls' points lie at the half-width from the path
            d = _distance_to_polyline(w, path)
            np.testing.assert_allclose(np.median(d), want, rtol=0.05)


def test_a_lerobot_dataset_keeps_each_trials_channel_width(tmp_path):
    """The recorder's dataset and an export carry each trial's recorded channel width
    (``rehab/channel_width``), so replaying either draws the walls the trial had, not the
    config's."""
    from rehabdata.datasets.export import export_lerobot
    from rehabdata.datasets.loaders import load_session_lerobot
    from rehabdata.session import write_session_from_frames

    fr, events, trials, cfg = _channel_session()
    folder = write_session_from_frames(tmp_path, "P001", fr, events, cfg, session_id="s")
    inp = R.load_replay_input(folder, "lerobot")
    paths = R._trial_paths(inp.columns)
    # the trials without a recorded width (demo events) get the default
    want = {k: inp.channel_half_width for k in trials} | {trials[1]: 0.015, trials[2]: 0.0}
    got = R.trial_half_widths(paths, inp.columns, inp.events, inp.channel_half_width)
    assert got == pytest.approx(want)
    # what the dataset itself holds: the recorded widths only (none for the other trials)
    out = tmp_path / "export"
    export_lerobot([folder], out)
    ended = {e["trial_index"] for e in events if e["kind"] == "TRIAL_END"}
    for root, kept in ((folder / "lerobot", trials), (out, [k for k in trials if k in ended])):
        ev = load_session_lerobot(root).events
        starts = {
            int(e.trial_index): e.data.get("channel_width")
            for e in ev.itertuples()
            if e.kind == "TRIAL_START"
        }
        assert starts == {k: {trials[1]: 0.03, trials[2]: 0.0}.get(k) for k in kept}, root


def test_a_viewer_that_will_not_start_is_one_line_of_error(session, monkeypatch, capsys):
    """rerun's own message runs to a dozen lines (install advice, the whole PATH)."""

    def no_viewer(data, **kw):
        assert kw.get("spawn") is True
        raise RuntimeError(
            "Failed to find Rerun Viewer executable in PATH.\n\nIn order to spawn a viewer, "
            "install it with pip install rerun-sdk\n...\nPATH=/usr/bin:/bin\n"
        )

    monkeypatch.setattr(R, "replay", no_viewer)
    assert cli.main(["replay", str(session)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == (
        "rehab: error: cannot start the Rerun viewer (Failed to find Rerun Viewer executable in "
        "PATH.); use --save FILE.rrd"
    )
    assert len(err) == 2 and err[0].startswith("replaying ")  # (the progress line before it)


def test_a_serial_arms_dataset_without_its_session_folder_replays_as_the_serial_arm(tmp_path):
    """A LeRobot dataset alone (no manifest beside it) says its robot only in info.json's
    robot_type: the replay draws the serial arm's two links from it, not the five-bar's four."""
    import shutil

    from rehabdata.recorders.synthetic import synthetic_frames
    from rehabdata.session import write_session_from_frames

    cfg = serial2r_config()
    robot = robot_from_config(cfg.robot)
    fr, ev = synthetic_frames(n_trials=2, trial_s=0.4, rest_s=0.1, seed=3)
    a = np.linspace(0, 2 * math.pi, len(fr))
    fr["hand_pos"] = np.stack([-0.18 + 0.03 * np.cos(a), 0.06 + 0.03 * np.sin(a)], -1)
    fr["joint_angle"] = np.array([robot.inverse_kinematics(p) for p in fr["hand_pos"]])
    folder = write_session_from_frames(tmp_path / "data", "P001", fr, ev, cfg, session_id="s")
    alone = tmp_path / "alone"
    shutil.copytree(folder / "lerobot", alone / "lerobot")  # (no manifest.json, no MCAP)
    rrd = tmp_path / "a.rrd"
    assert cli.main(["replay", str(alone), "--save", str(rrd), "--source", "lerobot"]) == 0
    _, strips = read_column(rrd, "world/robot/links", "LineStrips2D:strips")
    pts = np.array([s[0] for s in strips])
    assert pts.shape[1] == 3  # base, elbow, hand
    np.testing.assert_allclose(np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1), 0.2, atol=1e-6)


def test_a_session_whose_config_a_newer_version_refuses_keeps_its_robot():
    """A serial arm recorded at 333.3 Hz (allowed then, refused now: a LeRobot fps is whole)
    was replayed and drawn as the default five-bar: its config no longer parsed."""
    from rehabdata.analysis.replay import session_config
    from rehabdata.config import serial2r_config

    cfg = serial2r_config().to_dict()
    cfg["control"]["rate_hz"] = 333.3
    assert session_config({"config": cfg}).robot.model == "serial2r"
    assert session_config({"config": {"control": {"rate_hz": 333.3}}}).robot.model == "fivebar"
