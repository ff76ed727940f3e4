"""The dashboard build without a browser: offline site, CSV for every table, clear errors."""

from __future__ import annotations

import csv
import hashlib
import json
import re
import socket
import threading
import urllib.request
from pathlib import Path

import plotly
import pytest

from rehabdata import cli
from rehabdata.analysis import dashboard as D
from rehabdata.analysis.demo_data import write_demo_dataset
from rehabdata.commands.dashboard import make_server


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("dash") / "DATA"
    write_demo_dataset(root, patients=("P001", "P002"), sessions=2, seconds=12.0, lerobot=False)
    return root


@pytest.fixture(scope="module")
def built(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    rc = cli.main(["dashboard", "--data", str(data), "--out", str(out), "--today", "2026-03-14"])
    assert rc == 0
    return out


def test_site_is_self_contained_and_offline(built):
    js = (built / "assets" / "plotly.min.js").read_bytes()
    shipped = (Path(plotly.__file__).parent / "package_data" / "plotly.min.js").read_bytes()
    assert js == shipped
    for page in built.rglob("*.html"):
        text = page.read_text()
        for ref in re.findall(r'(?:src|href)="([^"]+)"', text):
            assert not re.match(r"^(https?:)?//", ref), (page, ref)  # no CDN, no network
            if ref.startswith(("data:", "#")):
                continue
            assert (page.parent / ref).resolve().exists(), (page, ref)


def test_every_table_has_its_csv(built):
    for page in built.rglob("*.html"):
        text = page.read_text()
        n_tables = text.count("<table")
        links = re.findall(r'<caption>.*?<a class="csv" href="([^"]+)"', text)
        assert len(links) == n_tables, page
        for href, rows in zip(links, re.findall(r"<tbody>(.*?)</tbody>", text, re.S), strict=True):
            with open(page.parent / href, newline="") as fh:
                table = list(csv.reader(fh))
            assert len(table) - 1 == rows.count("<tr>"), (page, href)


def test_plots_name_their_axes_with_units(built):
    for page in built.rglob("*.html"):
        for fig_id, fig in D.iter_plots(page.read_text()):
            lay = fig["layout"]
            for ax in ("xaxis", "yaxis"):
                assert lay[ax]["title"]["text"], (page.name, fig_id, ax)
            assert lay["font"]["size"] >= 14


def test_sessions_and_patients_pages_exist(data, built):
    for pdir in sorted(p for p in data.iterdir() if p.is_dir()):
        assert (built / "patients" / f"{pdir.name}.html").exists()
        for sdir in pdir.iterdir():
            assert (built / "sessions" / f"{sdir.name}.html").exists()


def test_json_summary(data, tmp_path, capsys):
    out = tmp_path / "site"
    assert cli.main(["dashboard", "--data", str(data), "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["patients"] == 2 and res["sessions"] == 4
    assert "index.html" in res["pages"]


def test_missing_data_folder_is_a_clear_error(tmp_path, capsys):
    assert cli.main(["dashboard", "--data", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no such data folder" in err and err.count("\n") == 1


def test_a_catalog_inside_the_site_is_refused(data, tmp_path, capsys):
    """The site is for publishing: a catalog inside it (every score of every patient) would go
    with it."""
    out = tmp_path / "site"
    argv = ["dashboard", "--data", str(data), "--out", str(out)]
    for cat in (str(out / "cat.sqlite"), f"sqlite:///{out}/sub/cat.sqlite", str(out)):
        assert cli.main([*argv, "--catalog", cat]) == 2
        err = capsys.readouterr().err
        assert "is inside --out" in err and err.count("\n") == 1
    assert not out.exists()


def test_the_temporary_site_of_serve_goes_with_the_server(data, monkeypatch, capsys):
    from rehabdata.commands import dashboard as cmd

    class Server:  # stopped at once, as by Ctrl-C
        server_address = ("127.0.0.1", 1)

        def serve_forever(self):
            raise KeyboardInterrupt

        def server_close(self):
            pass

    sites = []
    real_build = D.build

    def build(data_dir, out, **kw):
        sites.append(Path(out))
        r = real_build(data_dir, out, **kw)
        assert (Path(out) / "index.html").is_file()  # (built, then served)
        return r

    monkeypatch.setattr(cmd, "make_server", lambda site, port: Server())
    monkeypatch.setattr(D, "build", build)
    assert cli.main(["dashboard", "--data", str(data), "--serve", "--json"]) == 0
    capsys.readouterr()
    assert len(sites) == 1 and not sites[0].exists()


def test_port_in_use_is_a_clear_error(data, tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc = cli.main(["dashboard", "--data", str(data), "--serve", "--port", str(port)])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"port {port}" in err and "already in use" in err and err.count("\n") == 1


def test_server_binds_loopback_only(built):
    server = make_server(built, 0)
    assert server.server_address[0] == "127.0.0.1"
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        port = server.server_address[1]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/index.html") as r:
            assert r.status == 200 and b"Clinic overview" in r.read()
    finally:
        server.shutdown()
        server.server_close()


def test_a_session_cut_off_before_its_first_frame_is_listed_not_fatal(tmp_path, capsys):
    """A recording killed in its first instant (an empty session.mcap, manifest 'recording')
    sits beside a normal session: `rehab analyze` reports no trials and the dashboard builds."""
    import shutil

    from rehabdata.config import Config
    from rehabdata.recorders.manifest import read_manifest, write_manifest
    from rehabdata.recorders.synthetic import synthetic_frames
    from rehabdata.session import write_session_from_frames

    data = tmp_path / "DATA"
    plan = {"exercise": "centre_out", "level": 1, "seconds": 5}
    for sid in ("a", "b"):
        fr, ev = synthetic_frames(n_trials=3, trial_s=1.0, rest_s=0.3)
        folder = write_session_from_frames(data, "P001", fr, ev, Config(), plan, session_id=sid)
    (folder / "session.mcap").write_bytes(b"")
    shutil.rmtree(folder / "lerobot")
    write_manifest(folder, {**read_manifest(folder), "status": "recording"})
    assert cli.main(["analyze", str(folder), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["trials"] == [] and res["summary"]["dose"]["repetitions"] == 0
    out = tmp_path / "site"
    assert cli.main(["dashboard", "--data", str(data), "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["sessions"] == 2
    assert (out / "sessions" / "a.html").exists() and (out / "sessions" / "b.html").exists()


# --- the site folder: never a folder of the user's, never the data folder ----------------------


def _tree(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (links followed) with its bytes, and every folder (as None)."""
    return {
        str(p.relative_to(root)): p.read_bytes() if p.is_file() else None
        for p in sorted(root.rglob("*"))
    }


def _refused(capsys, argv: list[str]) -> str:
    """Run ``rehab`` with ``argv``: exit code 2 and one line on stderr, which is returned."""
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rehab: error: "), err
    return lines[0]


def _built(data: Path, out: Path, capsys) -> dict:
    assert cli.main(["dashboard", "--data", str(data), "--out", str(out), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_files_of_a_site_are_the_ones_it_lists(built):
    model = json.loads((built / "model.json").read_text())
    assert model["format"] == D.SITE_FORMAT
    on_disk = sorted(str(p.relative_to(built)) for p in built.rglob("*") if p.is_file())
    assert on_disk == D.site_files(model) == sorted([*model["site_files"], "model.json"])
    for rel, sha in model["site_files"].items():
        assert sha == hashlib.sha256((built / rel).read_bytes()).hexdigest(), rel


def test_a_folder_of_the_users_is_refused_and_left_as_it_is(data, tmp_path, capsys):
    mine = tmp_path / "OTHER"
    (mine / "csv").mkdir(parents=True)
    (mine / "index.html").write_text("<p>my own page</p>")
    (mine / "csv" / "mine.csv").write_text("a,b\n1,2\n")
    (mine / "notes.txt").write_text("keep me")
    theirs = tmp_path / "THEIRS"  # a model.json, but not one of a dashboard site
    theirs.mkdir()
    (theirs / "model.json").write_text('{"weights": [1, 2, 3]}')
    for out in (mine, theirs):
        before = _tree(out)
        line = _refused(capsys, ["dashboard", "--data", str(data), "--out", str(out)])
        assert f"--out {out} is not empty" in line and "choose a new folder" in line
        assert _tree(out) == before


def test_the_data_folder_and_folders_in_or_around_it_are_refused(data, tmp_path, capsys):
    import shutil

    copy = tmp_path / "DATA"
    shutil.copytree(data, copy, ignore=shutil.ignore_patterns("catalog.sqlite*"))
    (tmp_path / "link").symlink_to(copy, target_is_directory=True)
    before, around = _tree(copy), sorted(p.name for p in tmp_path.iterdir())
    for out in (
        copy,
        tmp_path / "DATA" / ".." / "DATA",
        tmp_path / "link",
        copy / "site",  # (new)
        copy / "P001" / "site",  # (new, in a patient's folder)
        tmp_path,
    ):
        line = _refused(capsys, ["dashboard", "--data", str(copy), "--out", str(out)])
        assert f"--out {out} " in line and "data folder" in line
    assert _tree(copy) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == around


def test_a_site_already_inside_the_data_folder_is_rebuilt_in_place(data, tmp_path, capsys):
    """The demo keeps its site in its data folder (demo-data/site): `rehab dashboard` rebuilds
    a site of ours found there, and still makes no new folder in the data folder."""
    import shutil

    copy = tmp_path / "DATA"
    shutil.copytree(data, copy, ignore=shutil.ignore_patterns("catalog.sqlite*"))
    first = _built(copy, tmp_path / "site", capsys)
    shutil.move(tmp_path / "site", copy / "site")  # (where the demo writes its own)
    sessions = sorted(str(p.relative_to(copy)) for p in copy.rglob("manifest.json"))
    again = _built(copy, copy / "site", capsys)
    assert again["pages"] == first["pages"] and again["csv"] == first["csv"]
    assert sorted(str(p.relative_to(copy)) for p in copy.rglob("manifest.json")) == sessions
    line = _refused(capsys, ["dashboard", "--data", str(copy), "--out", str(copy / "site2")])
    assert "data folder" in line and not (copy / "site2").exists()


def test_building_again_keeps_what_the_user_added_and_does_not_count_it(tmp_path, capsys):
    """The docs' round: build, add a note, build again into the same folder."""
    from rehabdata.datasets.catalog import Catalog

    copy = tmp_path / "DATA"  # (its own catalog, for the note)
    write_demo_dataset(copy, patients=("P001",), sessions=1, seconds=12.0, lerobot=False)
    site = tmp_path / "site"
    first = _built(copy, site, capsys)
    added = {
        "csv/mine.csv": b"a,b\n1,2\n",
        "my-report.html": b"<p>my report</p>",
        ".DS_Store": b"\0\1",
        "patients/letters/P001.txt": b"Dear Dr",
    }
    for rel, content in added.items():
        (site / rel).parent.mkdir(parents=True, exist_ok=True)
        (site / rel).write_bytes(content)
    cat = Catalog(copy)
    cat.add_note("P001", "reached further today", author="PT")
    cat.close()
    assert cli.main(["dashboard", "--data", str(copy), "--out", str(site)]) == 0
    out = capsys.readouterr().out
    assert f"{len(first['pages'])} pages, {len(first['csv'])} CSV files in {site}" in out
    assert "reached further today" in (site / "patients" / "P001.html").read_text()
    for rel, content in added.items():
        assert (site / rel).read_bytes() == content, rel
    again = _built(copy, site, capsys)  # and again, the added files still not counted
    assert again["csv"] == first["csv"] and again["pages"] == first["pages"]
    assert all(rel not in again["csv"] + again["pages"] for rel in added)


def test_building_again_refuses_what_stands_where_the_site_writes(data, tmp_path, capsys):
    import shutil

    site = tmp_path / "site"
    _built(data, site, capsys)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "mine.csv").write_text("a,b\n")
    (elsewhere / "page.html").write_text("<p>mine</p>")
    sid = sorted(p.stem for p in (site / "sessions").iterdir())[0]

    def edited(s: Path) -> str:
        with open(s / "index.html", "a") as fh:
            fh.write("<!-- my change -->")
        return "index.html"

    def moved_in(s: Path) -> str:  # a page the site writes, and had not written (the user's)
        m = json.loads((s / "model.json").read_text())
        del m["site_files"][f"sessions/{sid}.html"]
        (s / "model.json").write_text(json.dumps(m))
        (s / "sessions" / f"{sid}.html").write_text("<p>my page</p>")
        return f"sessions/{sid}.html"

    def linked_folder(s: Path) -> str:
        shutil.rmtree(s / "csv")
        (s / "csv").symlink_to(elsewhere, target_is_directory=True)
        return "csv"

    def linked_page(s: Path) -> str:
        (s / "index.html").unlink()
        (s / "index.html").symlink_to(elsewhere / "page.html")
        return "index.html"

    def folder_for_a_page(s: Path) -> str:
        (s / "patients" / "P002.html").unlink()
        (s / "patients" / "P002.html").mkdir()
        (s / "patients" / "P002.html" / "draft.txt").write_text("mine")
        return "patients/P002.html"

    outside = _tree(elsewhere)
    for change in (edited, moved_in, linked_folder, linked_page, folder_for_a_page):
        out = tmp_path / change.__name__
        shutil.copytree(site, out)
        rel = change(out)
        before = _tree(out)
        line = _refused(capsys, ["dashboard", "--data", str(data), "--out", str(out)])
        assert f"{out / rel} " in line and "choose a new folder" in line, (change, line)
        assert _tree(out) == before, change
        assert _tree(elsewhere) == outside, change


def test_a_rebuild_removes_only_its_own_pages_of_sessions_gone(data, tmp_path):
    model = D.collect(data)
    site = tmp_path / "site"
    D.write_site(model, site)
    (site / "sessions" / "notes.txt").write_text("mine")
    fewer = {
        **model,
        "patients": [p for p in model["patients"] if p["patient_id"] == "P001"],
        "sessions": [s for s in model["sessions"] if s["patient_id"] == "P001"],
    }
    res = D.write_site(fewer, site)
    gone = [s["session_id"] for s in model["sessions"] if s["patient_id"] != "P001"]
    assert gone and not any((site / "sessions" / f"{sid}.html").exists() for sid in gone)
    assert not (site / "patients" / "P002.html").exists()
    assert (site / "sessions" / "notes.txt").read_text() == "mine"
    on_disk = sorted(p.relative_to(site).as_posix() for p in site.rglob("*.html"))
    assert res["pages"] == on_disk and "patients/P001.html" in on_disk


def test_a_site_written_before_the_mark_is_built_again(data, tmp_path, capsys):
    """A site from before model.json carried its mark: its own files by their names."""
    site = tmp_path / "site"
    _built(data, site, capsys)
    m = json.loads((site / "model.json").read_text())
    old = {k: m[k] for k in ("generated_utc", "data_dir", "index_report", "patients", "sessions")}
    (site / "model.json").write_text(json.dumps(old))
    (site / "csv" / "mine.csv").write_text("a,b\n")
    # a page of the user's under a name the site could write: not the old site's (its model
    # names no patient "mine"), so it is neither taken as the site's nor deleted
    (site / "patients" / "mine.html").write_text("mine")
    assert cli.main(["dashboard", "--data", str(data), "--out", str(site)]) == 2
    assert "mine.html was not written by rehab dashboard" in capsys.readouterr().err
    assert (site / "patients" / "mine.html").read_text() == "mine"
    (site / "patients" / "mine.html").unlink()
    res = _built(data, site, capsys)
    assert "csv/mine.csv" not in res["csv"] and (site / "csv" / "mine.csv").read_text() == "a,b\n"
    assert json.loads((site / "model.json").read_text())["format"] == D.SITE_FORMAT


def test_each_session_shows_the_workspace_of_its_own_robot(tmp_path):
    """A serial arm's session was drawn inside the five-bar's workspace (the default robot's),
    whatever robot recorded it."""
    import numpy as np

    from rehabdata.analysis.replay import workspace_boundary
    from rehabdata.config import Config, serial2r_config
    from rehabdata.kinematics import robot_from_config
    from rehabdata.recorders.synthetic import synthetic_frames
    from rehabdata.session import write_session_from_frames

    fr, ev = synthetic_frames(n_trials=1, trial_s=0.5, rest_s=0.2)
    for pid, cfg in (("P001", Config()), ("P002", serial2r_config())):
        write_session_from_frames(
            tmp_path, pid, fr, ev, cfg, session_id=f"s{pid}", lerobot=False,
            started_utc="2026-03-02T09:00:00Z",
        )  # fmt: skip
    model = D.collect(tmp_path, catalog=tmp_path / "cat.sqlite", today=None)
    drawn = {s["session_id"]: np.array(s["workspace"]) for s in model["sessions"]}
    for sid, cfg in (("sP001", Config()), ("sP002", serial2r_config())):
        want = workspace_boundary(robot_from_config(cfg.robot)).round(4)
        assert drawn[sid].shape == want.shape and np.allclose(drawn[sid], want), sid
    assert drawn["sP001"].shape != drawn["sP002"].shape or not np.allclose(
        drawn["sP001"], drawn["sP002"]
    )


def _serve(data, tmp_path, **kw):
    """``rehab dashboard --serve`` in a child, once it serves: (process, site folder)."""
    import os
    import select
    import subprocess
    import sys
    import time

    env = {**os.environ, "TMPDIR": str(tmp_path)}
    p = subprocess.Popen(
        [sys.executable, "-m", "rehabdata", "dashboard", "--data", str(data), "--serve",
         "--port", "0"],
        stderr=subprocess.PIPE, text=True, env=env, **kw,
    )  # fmt: skip
    t_end, line = time.monotonic() + 60, ""
    while "serving" not in line and time.monotonic() < t_end:
        ready, _, _ = select.select([p.stderr], [], [], max(t_end - time.monotonic(), 0))
        if not ready:
            break
        line = p.stderr.readline()
        if not line:  # (it ended)
            break
    if "serving" not in line:
        p.kill()
        raise AssertionError(f"the dashboard did not serve: {line!r}")
    return p, Path(line.split()[1])


def test_a_hang_up_ends_serve_as_ctrl_c_does(data, tmp_path):
    """A hang-up (the terminal or the SSH session gone) killed a command where it stood, by
    default: its temporary site, or an export's partial folder, stayed behind."""
    import signal

    p, site = _serve(data, tmp_path)
    try:
        assert (site / "index.html").is_file()
        p.send_signal(signal.SIGHUP)
        assert p.wait(30) == 0
    finally:
        p.kill()
    assert not site.exists()


def test_under_nohup_a_hang_up_is_left_ignored(data, tmp_path):
    """nohup sets SIGHUP to be ignored, so that what it started outlives the terminal: the
    handler that ends a command on a hang-up must not undo that."""
    import signal
    import subprocess

    p, site = _serve(data, tmp_path,
                     preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))  # fmt: skip
    try:
        p.send_signal(signal.SIGHUP)
        with pytest.raises(subprocess.TimeoutExpired):
            p.wait(2)  # (still serving)
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 0
    finally:
        p.kill()
    assert not site.exists()
