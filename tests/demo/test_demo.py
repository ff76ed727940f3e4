"""``rehab demo`` end to end through the CLI (tiny sessions), its output folder rules, and the
schedule it dates sessions with."""

from __future__ import annotations

import datetime as dt
import json
import subprocess
import sys
from pathlib import Path

import pytest

from rehabdata.demo import DemoError, prepare_out, programme, schedule, session_plan

_SCRIPT = Path(sys.executable).parent / "rehab"
REHAB = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "rehabdata"]


def _rehab(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([*REHAB, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo-data"
    res = _rehab(
        "demo", "--patients", "3", "--weeks", "1", "--tiny", "--out", str(out), "--json"
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    lines = [ln for ln in res.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stdout
    return out, json.loads(lines[0])


@pytest.mark.slow
def test_demo_writes_sessions_catalog_dashboard_and_replay(demo_run):
    out, r = demo_run
    assert r["ok"] and r["sessions"] == 9 and not r["sessions_failed"]
    folders = sorted(p for p in out.glob("P*/*") if p.is_dir())
    assert len(folders) == 9
    for f in folders:
        m = json.loads((f / "manifest.json").read_text())
        assert m["status"] == "complete"
        assert m["ended_utc"] and m["started_utc"] < m["ended_utc"]
        assert m["counts"]["frames"] > 1000 and m["counts"]["ring_overflows"] == 0
        assert m["counts"]["episodes"] == m["counts"]["trials"] > 0
        assert m["loop"]["reason"] == "end of plan"
        assert m["loop"]["link"]["crc_errors"] == 0
        assert set(m["files"]) >= {"session.mcap", "lerobot/meta/info.json"}
        assert (f / "lerobot" / "meta" / "info.json").exists()
    assert (out / "catalog.sqlite").exists()
    assert (out / "site" / "index.html").exists()
    assert (out / "replay.rrd").stat().st_size > 10_000
    assert json.loads((out / "demo.json").read_text())["status"] == "complete"
    assert any(c.startswith("rehab dashboard --data") and "--serve" in c for c in r["next"])
    assert any(c.startswith("rehab replay ") for c in r["next"])
    assert any(c.startswith("rehab export lerobot ") for c in r["next"])


@pytest.mark.slow
def test_demo_dates_reach_the_catalog(demo_run):
    out, _ = demo_run
    res = _rehab("catalog", "list", "--data", str(out), "--json")
    assert res.returncode == 0, res.stderr
    sessions = json.loads(res.stdout)["sessions"]
    assert len(sessions) == 9
    days = {s["started_at"][:10] for s in sessions if s["patient_id"] == "P001"}
    assert len(days) == 3  # three different days in the week
    now = dt.datetime.now(dt.UTC).isoformat()
    assert all(s["started_at"] < now for s in sessions)


@pytest.mark.slow
def test_improving_patient_trends_better_than_worsening(demo_run):
    _, r = demo_run
    by = {p["profile"]: p for p in r["patients"]}
    assert set(by) == {"improving", "stable", "worsening"}
    imp, wor = by["improving"], by["worsening"]
    # the score is lower-is-better
    assert imp["score_last"] - imp["score_first"] < wor["score_last"] - wor["score_first"]
    assert imp["score_slope_per_session"] < wor["score_slope_per_session"]


@pytest.mark.slow
def test_second_run_does_not_overwrite(demo_run):
    out, _ = demo_run
    before = {p: p.stat().st_mtime_ns for p in out.rglob("manifest.json")}
    res = _rehab("demo", "--patients", "1", "--weeks", "1", "--tiny", "--out", str(out))
    assert res.returncode == 2
    msg = res.stderr.strip().splitlines()
    assert len(msg) == 1 and "--force" in msg[0] and "--out" in msg[0]
    assert {p: p.stat().st_mtime_ns for p in out.rglob("manifest.json")} == before


def test_prepare_out_rules(tmp_path):
    fresh = tmp_path / "new"
    prepare_out(fresh, force=False)
    assert fresh.is_dir()
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    for force in (False, True):  # a folder the demo did not write is never removed
        with pytest.raises(DemoError, match="not written by rehab demo"):
            prepare_out(other, force=force)
    assert (other / "notes.txt").read_text() == "keep me"
    old = tmp_path / "old"
    old.mkdir()
    (old / "demo.json").write_text("{}")
    (old / "P001").mkdir()
    with pytest.raises(DemoError, match="--force"):
        prepare_out(old, force=False)
    assert (old / "P001").is_dir()
    prepare_out(old, force=True)
    assert old.is_dir() and not any(old.iterdir())


def test_bad_arguments_are_one_line_user_errors(tmp_path):
    res = _rehab("demo", "--patients", "0", "--out", str(tmp_path / "x"), timeout=120)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1


def test_schedule_spreads_sessions_and_the_worsening_patient_misses_some():
    end = dt.datetime(2026, 3, 14, 10, 0, tzinfo=dt.UTC)
    imp = schedule(4, 3, "improving", end)
    assert len(imp) == 12 and imp[-1] == end and imp == sorted(imp)
    assert (imp[-1] - imp[0]).days == 3 * 7 + 5
    per_week = [sum(1 for d in imp if (d - imp[0]).days // 7 == w) for w in range(4)]
    assert per_week == [3, 3, 3, 3]
    assert len({d.date() for d in imp}) == 12
    wor = schedule(4, 3, "worsening", end)
    assert 8 <= len(wor) < 12 and set(wor) <= set(imp)


def test_programme_and_plans():
    now = dt.datetime(2026, 3, 14, 10, 0, tzinfo=dt.UTC)
    specs = programme(3, 2, 3, now=now)
    assert {s["profile"] for s in specs} == {"improving", "stable", "worsening"}
    assert all(s["started"] < now for s in specs)
    plan = session_plan(0)
    levels = {b["level"] for b in plan["block"]}
    assert levels == {1, 2, 3, 4}
    first = plan["block"][0]
    assert first["assessment"] and first["level"] == 3 and first["repetitions"] >= 6
    from rehabdata.config import Config
    from rehabdata.plan import PlanRunner, plan_from_dict

    body = {k: v for k, v in plan.items() if k != "prescription"}
    runner = PlanRunner(Config(), plan_from_dict(body, "demo"), seed=0)  # validates the plan
    assert 30 < runner.expected_duration < 120
