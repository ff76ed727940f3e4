"""The dashboard build without a browser: offline site, CSV for every table, clear errors."""

from __future__ import annotations

import csv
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
