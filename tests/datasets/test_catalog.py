"""The catalog: incremental idempotent index, corrupt and interrupted sessions, queries, notes."""

from __future__ import annotations

import json
import math

import pytest

from rehabdata.analysis import reach_sim
from rehabdata.cli import main
from rehabdata.datasets.catalog import Catalog, CatalogError
from rehabdata.errors import UserError


def _write(d, patient, i, impairment=0.3, **kw):
    fr, ev = reach_sim.session_frames(8, impairment=impairment, seed=i)
    return reach_sim.write_session(
        d,
        patient,
        fr,
        ev,
        session_id=f"202601{i + 1:02d}T100000-abcdef",
        started_utc=f"2026-01-{i + 1:02d}T10:00:00Z",
        lerobot=False,
        **kw,
    )


def test_index_is_incremental_idempotent_and_survives_corrupt(tmp_path):
    for i in range(3):
        _write(tmp_path, "P001", i)
    bad = tmp_path / "P002" / "20260101T000000-badbad"
    bad.mkdir(parents=True)
    (bad / "session.mcap").write_bytes(b"not an mcap")
    cat = Catalog(tmp_path)
    r = cat.index(tmp_path)
    assert len(r["indexed"]) == 3 and len(r["failed"]) == 1
    assert cat.index(tmp_path) == {"indexed": [], "unchanged": 4, "failed": [], "interrupted": []}
    # a changed session is re-indexed, and only that one
    man = tmp_path / "P001" / "20260102T100000-abcdef" / "manifest.json"
    m = json.loads(man.read_text())
    m["status"] = "recording"  # never closed: interrupted
    man.write_text(json.dumps(m))
    r = cat.index(tmp_path)
    assert r["indexed"] == ["20260102T100000-abcdef"]
    assert r["interrupted"] == ["20260102T100000-abcdef"]
    assert r["unchanged"] == 3
    st = {s["session_id"]: s["status"] for s in cat.sessions()}
    assert st["20260102T100000-abcdef"] == "interrupted"
    assert st["20260101T000000-badbad"] == "corrupt"
    # no duplicated rows after re-indexing
    trials = cat.trials("20260102T100000-abcdef")
    assert [t["trial_index"] for t in trials] == list(range(8))


def test_a_newer_analysis_analyses_every_session_again(tmp_path, monkeypatch):
    """A catalog indexed by an older analysis kept its sessions' old figures for good (only
    a changed file made a session be analysed again): old scores stood beside new ones in a
    patient's trend, and what the new analysis adds (moved_fraction) never came."""
    from rehabdata.datasets import catalog as C

    for i in range(2):
        _write(tmp_path, "P001", i)
    cat = Catalog(tmp_path)
    assert len(cat.index(tmp_path)["indexed"]) == 2
    assert cat.index(tmp_path)["unchanged"] == 2
    monkeypatch.setattr(C, "ANALYSIS_VERSION", C.ANALYSIS_VERSION + 1)
    r = cat.index(tmp_path)
    assert len(r["indexed"]) == 2 and r["unchanged"] == 0
    assert cat.index(tmp_path)["unchanged"] == 2


def test_queries_and_notes(tmp_path):
    _write(tmp_path, "P001", 0)
    _write(tmp_path, "P003", 1)
    cat = Catalog(tmp_path / "cat.sqlite")
    cat.index(tmp_path)
    assert [p["patient_id"] for p in cat.patients()] == ["P001", "P003"]
    s = cat.sessions("P001")
    assert len(s) == 1 and s[0]["n_trials"] == 8 and s[0]["analysed"]
    assert s[0]["repetitions"] == 8 and s[0]["active_minutes"] == pytest.approx(8 * 3 / 60)
    sid = s[0]["session_id"]
    tr = cat.trials(sid)
    assert math.isfinite(tr[0]["metrics"]["sparc"])
    df = cat.metrics(patient_id="P001")
    assert set(df["session_id"]) == {sid}
    assert {"sparc", "score"} <= set(df["name"])
    assert [e["kind"] for e in cat.events(sid, kinds=["SESSION_START"])] == ["SESSION_START"]
    nid = cat.add_note("P001", "tolerated well", author="PT", session_id=sid)
    assert cat.notes("P001")[0]["id"] == nid and cat.notes("P001")[0]["text"] == "tolerated well"
    with pytest.raises(CatalogError):
        cat.add_note("P999", "x")
    with pytest.raises(CatalogError):
        cat.session("nope")


def test_cli_index_and_list(tmp_path, capsys):
    _write(tmp_path, "P001", 0)
    assert main(["catalog", "index", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["indexed"] == ["20260101T100000-abcdef"]
    assert main(["catalog", "list", "--data", str(tmp_path), "--patient", "P001", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sessions"][0]["patient_id"] == "P001"
    assert main(["catalog", "list", "--data", str(tmp_path), "--patient", "P002"]) == 2
    assert "patient 'P002' is not in the catalog" in capsys.readouterr().err
    folder = tmp_path / "P001" / "20260101T100000-abcdef"
    assert main(["analyze", str(folder), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["trials"]) == 8 and "stored_in" in out
    assert main(["analyze", str(tmp_path / "missing"), "--json"]) == 2
    capsys.readouterr()


@pytest.mark.parametrize("where", ["session", "patient"])
def test_analyze_of_a_relative_path_stores_in_the_data_folders_catalog(
    tmp_path, capsys, monkeypatch, where
):
    _write(tmp_path, "P001", 0)
    folder = tmp_path / "P001" / "20260101T100000-abcdef"
    if where == "session":
        monkeypatch.chdir(folder)
        arg = "."
    else:
        monkeypatch.chdir(folder.parent)
        arg = folder.name
    assert main(["analyze", arg, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert str(tmp_path / "catalog.sqlite") in out["stored_in"]
    assert not (folder / "catalog.sqlite").exists()
    assert not (folder.parent / "catalog.sqlite").exists()


def test_a_mistyped_or_broken_catalog_is_one_line_and_nothing_is_created(tmp_path, capsys):
    missing = tmp_path / "nope"
    garbage = tmp_path / "garb"
    garbage.mkdir()
    (garbage / "catalog.sqlite").write_bytes(b"this is not a database" * 100)
    folder_db = tmp_path / "dirdb"
    (folder_db / "catalog.sqlite").mkdir(parents=True)
    cases = [
        (["catalog", "list", "--data", str(missing)], "no such data folder"),
        (["catalog", "index", str(missing)], "no such data folder"),
        (["progress", "--patient", "P001", "--data", str(missing)], "no such data folder"),
        (["catalog", "list", "--data", str(garbage)], "not a catalog"),
        (["catalog", "list", "--data", str(folder_db)], "not a catalog"),
        (["catalog", "list", "--catalog", str(missing)], "no such catalog"),
        (["catalog", "list", "--catalog", str(missing / "c.sqlite")], "no such catalog"),
        (
            ["catalog", "note", str(tmp_path), "P1", "x", "--catalog", str(missing)],
            "no such catalog",
        ),
        (["catalog", "list", "--catalog", "nosuchdb://x/y"], "cannot open this catalog"),
        (["catalog", "list", "--catalog", "postgresql://u@h/db"], "driver is not installed"),
    ]
    for args, needle in cases:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("rehab: error:") and err.count("\n") == 1, (args, err)
        assert needle in err, (args, err)
    assert not missing.exists()
    assert (garbage / "catalog.sqlite").read_bytes() == b"this is not a database" * 100


def test_cli_note_adds_a_note_the_catalog_keeps_and_refuses_bad_ones_in_one_line(tmp_path, capsys):
    _write(tmp_path, "P001", 0)
    _write(tmp_path, "P002", 1)
    assert main(["catalog", "index", str(tmp_path), "--json"]) == 0
    capsys.readouterr()
    sid = "20260101T100000-abcdef"
    args = ["catalog", "note", str(tmp_path), "P001", "reached further today"]
    assert main([*args, "--author", "PT", "--session", sid]) == 0
    assert capsys.readouterr().out.startswith("note 1 added for P001, session " + sid)
    (n,) = Catalog(tmp_path).notes("P001")
    assert (n["text"], n["author"], n["session_id"]) == ("reached further today", "PT", sid)
    cases = [
        ([*args[:3], "P999", "x"], "patient 'P999' is not in the catalog"),
        ([*args[:3], "P001", "   "], "a note needs some text"),
        ([*args, "--session", "nope"], "session 'nope' is not in the catalog"),
        ([*args[:3], "P002", "x", "--session", sid], "belongs to patient 'P001', not 'P002'"),
        (["catalog", "note", str(tmp_path / "missing"), "P001", "x"], "no such data folder"),
    ]
    for a, needle in cases:
        assert main(a) == 2, a
        err = capsys.readouterr().err
        assert err.startswith("rehab: error:") and err.count("\n") == 1, (a, err)
        assert needle in err, (a, err)
    assert len(Catalog(tmp_path).notes("P001")) == 1 and Catalog(tmp_path).notes("P002") == []


def test_a_copied_session_is_refused_and_the_original_entry_kept(tmp_path, capsys):
    import shutil

    _write(tmp_path, "P001", 0)
    sid = "20260101T100000-abcdef"
    orig = tmp_path / "P001" / sid
    assert main(["catalog", "index", str(tmp_path), "--json"]) == 0
    capsys.readouterr()
    before = Catalog(tmp_path).session(sid)
    trials_before = Catalog(tmp_path).trials(sid)
    # a copy of the folder, under another name, in the same data folder: the same session id
    shutil.copytree(orig, tmp_path / "P001" / f"{sid}-copy")
    assert main(["catalog", "index", str(tmp_path), "--json"]) == 1  # (one not indexed)
    r = json.loads(capsys.readouterr().out)
    assert r["indexed"] == [] and len(r["failed"]) == 1, r
    assert f"session id '{sid}'" in r["failed"][0]["error"]
    assert str(orig) in r["failed"][0]["error"]
    # analyze of a copy elsewhere, stored into this data folder: refused in one line
    other = tmp_path.parent / f"{tmp_path.name}-other" / "P001" / sid
    shutil.copytree(orig, other)
    assert main(["analyze", str(other), "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already in the catalog for" in err, err
    assert main(["analyze", str(orig), "--data", str(tmp_path / "nope")]) == 2
    assert "no such data folder" in capsys.readouterr().err
    assert not (tmp_path / "nope").exists()
    cat = Catalog(tmp_path)
    same = json.dumps  # (NaN == NaN in its text)
    assert same(cat.session(sid)) == same(before) and same(cat.trials(sid)) == same(trials_before)


def test_analyze_says_when_the_recording_is_truncated_or_empty(tmp_path, capsys):
    _write(tmp_path, "P001", 0)
    folder = tmp_path / "P001" / "20260101T100000-abcdef"
    mcap = folder / "session.mcap"
    data = mcap.read_bytes()
    assert main(["analyze", str(folder), "--json", "--no-store"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert full["complete"] is True
    mcap.write_bytes(data[: len(data) * 2 // 3])  # a recording cut short: no summary section
    assert main(["analyze", str(folder), "--json", "--no-store"]) == 0
    out, err = capsys.readouterr()
    cut = json.loads(out)
    assert cut["complete"] is False and 0 < len(cut["trials"]) < len(full["trials"])
    assert err.startswith("rehab: warning:") and err.count("\n") == 1 and "truncated" in err
    mcap.write_bytes(b"")
    assert not (folder / "lerobot").exists()  # (_write makes none: nothing else to read)
    assert main(["analyze", str(folder), "--json", "--no-store"]) == 0  # (no trials: analysed)
    out, err = capsys.readouterr()
    assert json.loads(out)["trials"] == [] and json.loads(out)["complete"] is False
    assert err.startswith("rehab: warning:") and err.count("\n") == 1, err
    assert "no frames could be read" in err


def test_a_session_or_patient_folder_given_for_the_data_folder_makes_no_catalog(tmp_path, capsys):
    """A session's folder given as the data folder made a catalog inside the recording (and a
    patient's made one there, holding no session: its sessions were read as patients)."""
    _write(tmp_path, "P001", 0)
    session = tmp_path / "P001" / "20260101T100000-abcdef"
    before = sorted(p.name for p in session.iterdir())
    cases = ((session, "inside the session folder"), (session.parent, "a patient's folder"))
    for where, what in cases:
        for argv in (
            ["catalog", "index", str(where)],
            ["progress", "--patient", "P001", "--data", str(where)],
            ["catalog", "note", str(where), "P001", "x"],
            ["dashboard", "--data", str(where), "--out", str(tmp_path / "site")],
        ):
            assert main(argv) == 2, argv
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and what in err, (argv, err)
    # a catalog named by path or URL inside a recording
    for cat in (session / "cat.sqlite", f"sqlite:///{session}/cat.sqlite", session / "sub"):
        with pytest.raises(UserError, match="never goes into a recording"):
            Catalog(cat)
    assert sorted(p.name for p in session.iterdir()) == before
    assert not list(tmp_path.rglob("*.sqlite")) and not (tmp_path / "site").exists()
    Catalog(f"sqlite:///{tmp_path}/ok.sqlite").close()  # (outside: made)
    assert (tmp_path / "ok.sqlite").exists()
    # a session folder copied into the data folder beside the patients' is no patient folder
    import shutil

    shutil.copytree(session, tmp_path / "stray")
    assert main(["catalog", "index", str(tmp_path), "--json"]) == 0
    capsys.readouterr()


def test_analyze_outside_a_session_folder_stores_nothing_and_says_so(tmp_path, capsys):
    """An MCAP copied out of its session folder is analysed but not catalogued (there was a
    catalog.sqlite made two folders above it, wherever that was); with --data it is refused,
    and an empty stray file, with nothing to analyse and no manifest, is an error."""
    _write(tmp_path, "P001", 0)
    folder = tmp_path / "P001" / "20260101T100000-abcdef"
    stray = tmp_path / "a" / "b" / "c"
    stray.mkdir(parents=True)
    (stray / "session.mcap").write_bytes((folder / "session.mcap").read_bytes())
    assert main(["analyze", str(stray / "session.mcap"), "--json"]) == 0
    out, err = capsys.readouterr()
    assert len(json.loads(out)["trials"]) == 8 and "stored_in" not in json.loads(out)
    assert err.startswith("rehab: warning:") and "not a session folder" in err
    assert err.count("\n") == 1
    assert not list(tmp_path.rglob("catalog.sqlite"))
    assert main(["analyze", str(stray), "--data", str(tmp_path)]) == 2
    assert "is already in the catalog for" in capsys.readouterr().err  # (the original)
    assert list(tmp_path.rglob("catalog.sqlite")) == [tmp_path / "catalog.sqlite"]
    # one whose manifest is lost, in its place in the data folder: stored, as indexed
    (folder / "manifest.json").unlink()
    assert main(["analyze", str(folder), "--data", str(tmp_path), "--json"]) == 0
    assert "stored_in" in json.loads(capsys.readouterr().out)
    (stray / "session.mcap").write_bytes(b"")
    assert main(["analyze", str(stray / "session.mcap"), "--no-store"]) == 2
    err = capsys.readouterr().err
    assert "no frames could be read, and it is in no session folder" in err
    assert err.count("\n") == 1


def test_one_folder_spelt_two_ways_is_one_session_not_a_copy(tmp_path, monkeypatch, capsys):
    _write(tmp_path / "data", "P001", 0)
    monkeypatch.chdir(tmp_path)
    cat = Catalog(tmp_path / "data")
    assert len(cat.index("data")["indexed"]) == 1  # relative: the row's path is data/P001/...
    man = tmp_path / "data" / "P001" / "20260101T100000-abcdef" / "manifest.json"
    man.write_text(man.read_text().replace('"complete"', '"interrupted"'))  # a change to index
    r = cat.index(tmp_path / "data")  # the same folder, spelt absolute
    assert r["failed"] == [] and r["indexed"] == ["20260101T100000-abcdef"], r
    assert main(["analyze", str(man.parent), "--json"]) == 0  # (analyze resolves its folder)
    assert "stored_in" in json.loads(capsys.readouterr().out)
    assert len(cat.sessions()) == 1


def test_a_session_damaged_since_it_was_closed_does_not_replace_its_stored_analysis(
    tmp_path, capsys
):
    """A session stored whole, whose MCAP is cut short later: analysing it again to store is
    refused in one line and the catalog keeps what it had (its 2 trials became 1, then 0)."""
    _write(tmp_path, "P001", 0)
    folder = tmp_path / "P001" / "20260101T100000-abcdef"
    assert main(["analyze", str(folder), "--json"]) == 0
    stored = json.loads(capsys.readouterr().out)
    assert "stored_in" in stored and len(stored["trials"]) >= 2
    cat = Catalog(tmp_path)
    before = cat.trials(stored["session_id"])
    mcap = folder / "session.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    assert main(["analyze", str(folder), "--json"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and "not stored" in err
    after = cat.trials(stored["session_id"])
    assert json.dumps(after, sort_keys=True) == json.dumps(before, sort_keys=True)
    assert main(["analyze", str(folder), "--json", "--no-store"]) == 0  # (what is left)


def test_a_path_that_is_not_utf8_is_one_line_not_a_traceback(tmp_path, capsys):
    """A file name in another encoding (its bytes kept as surrogates) cannot be stored in the
    catalog, nor written as JSON: recover, catalog index and progress ended in tracebacks."""
    import os
    import shutil

    _write(tmp_path, "P001", 0)
    good = tmp_path / "P001" / "20260101T100000-abcdef"
    bad = tmp_path / "P001" / os.fsdecode(b"s\xfe")
    shutil.copytree(good, bad)
    for argv in (["recover", str(bad)], ["analyze", str(bad), "--json"]):
        assert main(argv) == 2, argv
        out, err = capsys.readouterr()
        assert err.count("\n") == 1 and "not valid UTF-8" in err and "s\\udcfe" in err, err
    shutil.rmtree(good)  # (its session id would be the copy's)
    assert main(["catalog", "index", str(tmp_path), "--json"]) == 1  # (a session not indexed)
    r = json.loads(capsys.readouterr().out)
    assert r["indexed"] == [] and len(r["failed"]) == 1
    assert "not valid UTF-8" in r["failed"][0]["error"]


def test_sessions_are_in_time_order_whatever_their_time_zone(tmp_path):
    """A start written with an offset sorted by its local hour among the UTC ones: progress
    took an earlier session for the last."""
    from rehabdata.analysis.progress import patient_progress

    starts = {
        "s0": "2026-01-01T10:00:00Z",
        "s1": "2026-01-02T10:00:00+09:00",
        "s2": "2026-01-02T05:00:00Z",
    }  # fmt: skip  (s1 is 01:00Z: before s2)
    for i, (sid, start) in enumerate(starts.items()):
        fr, ev = reach_sim.session_frames(8, impairment=0.2 + 0.2 * i, seed=i)
        reach_sim.write_session(tmp_path, "P001", fr, ev, session_id=sid, started_utc=start,
                                lerobot=False)  # fmt: skip
    cat = Catalog(tmp_path)
    cat.index(tmp_path)
    assert [s["session_id"] for s in cat.sessions("P001")] == ["s0", "s1", "s2"]
    last = patient_progress(cat, "P001")
    assert last["sessions"][-1]["session_id"] == "s2"
    from rehabdata.analysis.dashboard import _trends  # (the dashboard's trend plots too)

    dates = _trends(cat, "P001", cat.sessions("P001"), {})["score"]["unassisted"]["date"]
    assert dates == [starts[k] for k in ("s0", "s1", "s2")]
