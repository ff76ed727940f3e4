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
    (old / "demo.json").write_text('{"wrote": {"sessions": ["P001/S1"], "files": ["demo.json"]}}')
    (old / "P001" / "S1").mkdir(parents=True)
    with pytest.raises(DemoError, match="--force"):
        prepare_out(old, force=False)
    assert (old / "P001" / "S1").is_dir()
    prepare_out(old, force=True)
    assert old.is_dir() and not any(old.iterdir())
    # a marker that does not list what its demo wrote (an older demo's): nothing is removed
    older = tmp_path / "older"
    older.mkdir()
    (older / "demo.json").write_text("{}")
    (older / "P001").mkdir()
    with pytest.raises(DemoError, match="does not list what the earlier demo wrote"):
        prepare_out(older, force=True)
    assert (older / "P001").is_dir() and (older / "demo.json").exists()


@pytest.fixture(scope="module")
def small_demo(tmp_path_factory):
    """One tiny session's demo run (with its dashboard, no replay), to copy per test."""
    from rehabdata.demo import run_demo

    out = tmp_path_factory.mktemp("small") / "demo-data"
    r = run_demo(out, patients=1, weeks=1, per_week=1, jobs=1, tiny=True, replay=False)
    assert r["ok"], r
    return out


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def test_force_refuses_a_folder_holding_what_the_demo_did_not_write(small_demo, tmp_path):
    import shutil

    (sid,) = [p.name for p in (small_demo / "P001").iterdir()]
    # a real recording, in a patient folder of its own or in the demo patient's
    for extra, named in (("P009/S1", "P009"), ("P001/S2", "P001/S2")):
        out = tmp_path / extra.replace("/", "-")
        shutil.copytree(small_demo, out)
        (out / extra).mkdir(parents=True)
        (out / extra / "manifest.json").write_text('{"session_id": "S1"}')
        before = _tree(out)
        with pytest.raises(DemoError, match=f"holds {named}, not written by the earlier demo"):
            prepare_out(out, force=True)
        assert _tree(out) == before  # nothing removed, the demo's own files neither
    res = _rehab(
        "demo", "--patients", "1", "--weeks", "1", "--tiny", "--force", "--out",
        str(tmp_path / "P009-S1"), timeout=120,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    msg = res.stderr.strip().splitlines()
    assert len(msg) == 1 and "P009" in msg[0]
    assert (tmp_path / "P009-S1" / "P009" / "S1" / "manifest.json").exists()
    assert (tmp_path / "P009-S1" / "P001" / sid / "session.mcap").exists()
    # nor a file put into one of the demo's session folders (a recovery's backup, a replay)
    inside = tmp_path / "inside"
    shutil.copytree(small_demo, inside)
    (inside / "P001" / sid / "session.mcap.damaged").write_bytes(b"kept")
    before = _tree(inside)
    with pytest.raises(DemoError, match=f"holds P001/{sid}/session.mcap.damaged, not written"):
        prepare_out(inside, force=True)
    assert _tree(inside) == before
    # a therapist's note in the demo's catalog is not the demo's either
    from rehabdata.datasets.catalog import Catalog

    noted = tmp_path / "noted"
    shutil.copytree(small_demo, noted)
    cat = Catalog(noted)
    cat.add_note("P001", "reached further today", author="PT")
    cat.close()
    before = _tree(noted)
    with pytest.raises(DemoError, match="1 therapist note"):
        prepare_out(noted, force=True)
    assert _tree(noted) == before
    # only the demo's own: --force removes exactly that
    clean = tmp_path / "clean"
    shutil.copytree(small_demo, clean)
    prepare_out(clean, force=True)
    assert clean.is_dir() and not any(clean.iterdir())


def test_force_refuses_a_user_file_among_the_demos_own_and_removes_nothing(small_demo, tmp_path):
    """In the demo's site, in a session's LeRobot dataset, hidden in a session folder: the
    command stops with one line naming the file, and every file is as it was."""
    import shutil

    (sid,) = [p.name for p in (small_demo / "P001").iterdir()]
    session = f"P001/{sid}"
    for rel in (
        "site/my-report.html",
        f"{session}/lerobot/mine.txt",
        f"{session}/.therapist-notes.txt",
        "replay.rrd",  # (the user's own replay, saved there: this demo wrote none, --no-replay)
    ):
        out = tmp_path / rel.replace("/", "-")
        shutil.copytree(small_demo, out)
        (out / rel).write_text("the user's, not the demo's")
        before = _tree(out)
        res = _rehab(
            "demo", "--patients", "1", "--weeks", "1", "--sessions-per-week", "1", "--tiny",
            "--no-replay", "--force", "--out", str(out), timeout=120,
        )  # fmt: skip
        assert res.returncode == 2, res.stderr
        msg = res.stderr.strip().splitlines()
        assert len(msg) == 1 and msg[0].startswith("rehab: error: "), res.stderr
        assert f"holds {rel}, not written by the earlier demo" in msg[0]
        assert _tree(out) == before, rel


def test_force_takes_only_what_the_recorder_and_the_dashboard_wrote(small_demo, tmp_path):
    import json as _json
    import shutil

    (sid,) = [p.name for p in (small_demo / "P001").iterdir()]
    session = small_demo / "P001" / sid
    elsewhere = tmp_path / "elsewhere.txt"
    elsewhere.write_text("mine")

    def add(rel: str, named: str | None = None):
        def change(out: Path) -> str:
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            (out / rel).write_text("mine")
            return named or rel

        change.__name__ = rel
        return change

    def edited_page(out: Path) -> str:
        with open(out / "site" / "index.html", "a") as fh:
            fh.write("<!-- my change -->")
        return "site/index.html"

    def empty_folder(out: Path) -> str:
        (out / "site" / "drafts").mkdir()
        return "site/drafts"

    def linked(out: Path) -> str:
        (out / "P001" / sid / "lerobot" / "meta" / "notes.txt").symlink_to(elsewhere)
        return f"P001/{sid}/lerobot/meta/notes.txt"

    for change in (
        add("site/csv/mine.csv"),
        add(f"P001/{sid}/lerobot/meta/notes.md"),
        add(f"P001/{sid}/lerobot/data/chunk-000/file-000.parquet.bak"),
        add(f"P001/{sid}/lerobot/videos/clip.mp4", named=f"P001/{sid}/lerobot/videos"),
        edited_page,
        empty_folder,
        linked,
    ):
        out = tmp_path / "case"
        shutil.copytree(small_demo, out, symlinks=True)
        rel = change(out)
        before = _tree(out)
        with pytest.raises(DemoError, match=f"holds {rel}(,| and)"):
            prepare_out(out, force=True)
        assert _tree(out) == before and elsewhere.read_text() == "mine", change.__name__
        assert (out / rel).exists() or (out / rel).is_symlink()
        shutil.rmtree(out)
    # what the recorder leaves when cut off (an atomic write's temporary) is the demo's, and so
    # is a site written before the dashboard marked its sites
    out = tmp_path / "theirs"
    shutil.copytree(small_demo, out)
    (out / "P001" / sid / "lerobot" / "meta" / ".info.json.tmp").write_text("{}")
    (out / "P001" / sid / ".manifest.json.tmp").write_text("{}")
    m = _json.loads((out / "site" / "model.json").read_text())
    old = {k: m[k] for k in ("generated_utc", "data_dir", "index_report", "patients", "sessions")}
    (out / "site" / "model.json").write_text(_json.dumps(old))
    prepare_out(out, force=True)
    assert out.is_dir() and not any(out.iterdir())
    assert session.is_dir()  # (the fixture's own, untouched)


def test_jobs_are_bounded_by_the_cpus(tmp_path, monkeypatch, capsys):
    import multiprocessing

    from rehabdata import demo
    from rehabdata.cli import main

    asked = []

    class Stop(Exception):
        pass

    class Ctx:
        def Pool(self, n):  # noqa: N802 - multiprocessing's name
            asked.append(n)
            raise Stop

    monkeypatch.setattr(multiprocessing, "get_context", lambda method: Ctx())
    with pytest.raises(Stop):  # 3 patients x 4 weeks x 7 a week: 80 sessions, 1000 jobs asked
        demo.run_demo(tmp_path / "a", patients=3, weeks=4, per_week=7, jobs=1000, tiny=True)
    assert asked and asked[0] <= demo.max_jobs() <= (multiprocessing.cpu_count() or 1)
    # the command says so, and passes the bounded number on
    got = {}
    monkeypatch.setattr(demo, "run_demo", lambda out, **kw: got.update(kw) or {"ok": True})
    assert main(["demo", "--jobs", "1000", "--out", str(tmp_path / "b"), "--json"]) == 0
    assert got["jobs"] == demo.max_jobs()
    err = capsys.readouterr().err
    assert f"--jobs 1000 is more than the {demo.max_jobs()} CPU(s) here" in err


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
