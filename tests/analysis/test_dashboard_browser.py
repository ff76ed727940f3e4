"""The dashboard in a real headless Chromium: every page type renders its plots from the data,
with no console errors, working links, visible alerts and keyboard access. Screenshots land in
docs/images/ for the clinician guide (docs/dashboard.md)."""

from __future__ import annotations

import datetime as dt
import importlib.util
import math
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from rehabdata.analysis.dashboard import build
from rehabdata.analysis.demo_data import write_demo_dataset
from rehabdata.analysis.scores import EXERCISE_KINDS, UNASSISTED_LEVELS
from rehabdata.commands.dashboard import make_server
from rehabdata.datasets.catalog import Catalog
from rehabdata.exercises import EXERCISE_NAMES
from rehabdata.recorders.manifest import read_manifest
from rehabdata.recorders.mcap_reader import read_mcap

_spec = importlib.util.spec_from_file_location(
    "rehab_test_browser", Path(__file__).parents[1] / "browser.py"
)
browser = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(browser)

pytestmark = [pytest.mark.browser, browser.needs_chromium]
chromium = browser.chromium_fixture()

IMAGES = Path(__file__).parents[2] / "docs" / "images"
TODAY = dt.datetime(2026, 3, 14, 23, 59, 59, tzinfo=dt.UTC)
NOTE = "Reaches further to the left; keep level 2 next week."


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    root = tmp_path_factory.mktemp("dash")
    data = root / "DATA"
    folders = write_demo_dataset(data, sessions=3, seconds=20.0)
    cat = Catalog(data)
    cat.index(data)
    cat.add_note("P001", NOTE, author="physio")
    cat.close()
    out = root / "site"
    summary = build(data, out, today=TODAY)
    server = make_server(out, 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    host, port = server.server_address[:2]
    yield {"url": f"http://{host}:{port}", "out": out, "folders": folders, "summary": summary}
    server.shutdown()
    server.server_close()


def open_page(chromium, url: str):
    page = browser.new_page(chromium)
    page.goto(url)
    page.wait_for_selector("body[data-plots-ready]", timeout=20_000)
    return page


def traces(page, fig_id: str) -> list[dict]:
    return page.evaluate(
        """id => document.getElementById(id).data.map(t => ({
            name: t.name, n: (t.x || []).length, y: (t.y || []).length}))""",
        fig_id,
    )


def check_links(page, base: str) -> int:
    hrefs = page.eval_on_selector_all("a[href]", "els => els.map(e => e.href)")
    for h in hrefs:
        assert h.startswith(base), h  # nothing leaves the site
        with urllib.request.urlopen(h.split("#")[0]) as r:
            assert r.status == 200, h
    return len(hrefs)


def by_patient(folders):
    out: dict[str, list[Path]] = {}
    for f in folders:
        out.setdefault(f.parent.name, []).append(f)
    return out


def scored_classes(folder: Path) -> set[bool]:
    """Assistance classes (True: assisted) of the scored trials of a session, read from its
    archive: the trend plots have a session point per class only if the session has such a
    trial. A trial is a run of one ``trial_index >= 0``; it is scored if its exercise is a reach
    (centre-out), assisted if its assist level is not an unassisted one (0, 3 transparent)."""
    fr = read_mcap(folder / "session.mcap").frames
    ti = fr["trial_index"]
    out = set()
    for k in np.unique(ti[ti >= 0]):
        sel = ti == k
        name = EXERCISE_NAMES.get(int(np.median(fr["exercise_id"][sel])), "none")
        if EXERCISE_KINDS.get(name, "reach") == "reach":
            out.add(int(np.median(fr["assist_level"][sel])) not in UNASSISTED_LEVELS)
    return out


def test_overview(chromium, site):
    page = open_page(chromium, f"{site['url']}/index.html")
    assert page.console_errors == []
    # adherence bars = sessions of the last 7 days, counted from the manifests
    recent = {
        pid: sum(
            dt.datetime.fromisoformat(read_manifest(f)["started_utc"]) >= TODAY - dt.timedelta(7)
            for f in fs
        )
        for pid, fs in by_patient(site["folders"]).items()
    }
    data = page.evaluate("document.getElementById('fig-adherence').data")
    bars = dict(zip(data[0]["x"], data[0]["y"], strict=True))
    assert bars == recent
    # alerts show: P002 had safety interventions in the demo data
    alerts = page.locator("ul.alerts li.alert")
    assert alerts.count() == site["summary"]["alerts"] > 0
    assert alerts.filter(has_text="P002").count() >= 1
    assert page.locator("ul.alerts").is_visible()
    # patients table lists every patient with a working link
    assert page.locator("#patients tbody tr").count() == len(recent)
    assert check_links(page, site["url"]) >= len(recent)
    # keyboard: the first Tab lands on the skip link, Enter moves focus to the content
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.className") == "skip"
    page.screenshot(path=str(IMAGES / "dashboard-overview.png"), full_page=True)
    page.click("#patients a[href$='P001.html']")
    page.wait_for_selector("body[data-plots-ready]")
    assert page.url.endswith("/patients/P001.html")


def test_patient_page(chromium, site):
    folders = by_patient(site["folders"])["P001"]
    page = open_page(chromium, f"{site['url']}/patients/P001.html")
    assert page.console_errors == []
    days = {read_manifest(f)["started_utc"][:10] for f in folders}
    (day,) = [t for t in traces(page, "fig-dose-day") if t["name"] == "Active minutes"]
    assert day["n"] == len(days)
    # one point per session that has scored trials of that class (P001's first session is at
    # level 3, transparent: it has no assisted point)
    classes = [scored_classes(f) for f in folders]
    n_un, n_as = sum(False in c for c in classes), sum(True in c for c in classes)
    assert 0 < n_as < len(folders) and n_un == len(folders)  # both cases are exercised
    figs = page.eval_on_selector_all("div.plot[id^='fig-trend-']", "els => els.map(e => e.id)")
    assert figs
    for fig in figs:
        tr = {t["name"]: t["n"] for t in traces(page, fig)}
        assert tr["Without assistance"] == n_un, fig
        assert tr["With assistance"] == n_as, fig
        assert any(n.startswith("No real change") for n in tr), fig  # the MDC band
    ass = {t["name"]: t["n"] for t in traces(page, "fig-assistance")}
    assert ass["Assistance (0 none to 2 most)"] == ass["Stiffness (N/m)"] == len(folders)
    assert traces(page, "fig-workspace")[0]["n"] == len(folders)
    assert NOTE in page.locator("#notes").inner_text()
    assert page.locator("#sessions tbody tr").count() == len(folders)
    check_links(page, site["url"])
    page.screenshot(path=str(IMAGES / "dashboard-patient.png"), full_page=True)


def test_session_page(chromium, site):
    folder = by_patient(site["folders"])["P002"][-1]  # the one with safety interventions
    fr = read_mcap(folder / "session.mcap").frames  # the archive, read independently
    trials = sorted(set(fr["trial_index"][fr["trial_index"] >= 0].tolist()))
    step = 250 // 50
    page = open_page(chromium, f"{site['url']}/sessions/{folder.name}.html")
    assert page.console_errors == []
    paths = traces(page, "fig-paths")
    assert len(paths) == len(trials) + 2  # workspace boundary, one per trial, the targets
    for k, t in zip(trials, paths[1:-1], strict=True):
        assert t["name"] == f"Trial {k}"
        assert t["n"] == math.ceil(np.count_nonzero(fr["trial_index"] == k) / step)
    assert paths[-1]["name"] == "Targets" and paths[-1]["n"] == len(trials)
    # the plotted path of trial 0 is the recorded one
    x0 = page.evaluate("document.getElementById('fig-paths').data[1].x")
    np.testing.assert_allclose(x0, fr["hand_pos"][fr["trial_index"] == trials[0], 0][::step])
    speed = traces(page, "fig-speed")
    assert len(speed) == len(trials)
    force = {t["name"]: t["n"] for t in traces(page, "fig-force")}
    assert force["Patient force (N)"] == math.ceil(len(fr) / step)
    assert page.locator("#trials tbody tr").count() == len(trials)
    n_events = len(read_mcap(folder / "session.mcap").events)
    assert page.locator("#events tbody tr").count() == n_events
    safety = page.locator("#h-safety + ul.alerts li")
    assert safety.count() >= 1 and "speed limit" in safety.first.inner_text()
    check_links(page, site["url"])
    page.screenshot(path=str(IMAGES / "dashboard-session.png"), full_page=True)


def test_csv_downloads_match_the_tables(chromium, site):
    page = open_page(chromium, f"{site['url']}/index.html")
    href = page.get_attribute("#patients caption a.csv", "href")
    with urllib.request.urlopen(f"{site['url']}/{href}") as r:
        lines = r.read().decode().strip().splitlines()
    assert len(lines) == 1 + page.locator("#patients tbody tr").count()
