"""Patient ids and the manifest."""

from __future__ import annotations

import json

import pytest

from rehabdata.config import Config
from rehabdata.recorders.manifest import (
    ManifestError,
    PatientIdError,
    finish_manifest,
    new_manifest,
    read_manifest,
    sha256_file,
    validate_patient_id,
    write_manifest,
)


@pytest.mark.parametrize("pid", ["P001", "PT-0042", "ABC123", "S2_17", "p7", "X9"])
def test_pseudonymous_ids_accepted(pid):
    assert validate_patient_id(pid) == pid


@pytest.mark.parametrize(
    "pid",
    [
        "John Smith",
        "jane@example.org",
        "1980-05-12",
        "P12.05.1980",
        "P19800512",
        "MARGARET1",
        "Smith",
        "PABC",
        "",
        "P/001",
        "../P001",
        "P001 ",
        "A" * 17 + "1",
    ],
)
def test_personal_data_refused(pid):
    with pytest.raises(PatientIdError):
        validate_patient_id(pid)


def test_manifest_round_trip_and_checksums(tmp_path):
    cfg = Config()
    m = new_manifest("s1", "P001", cfg, {"exercise": "reach"})
    assert m["config_digest"] == cfg.digest() and m["status"] == "recording"
    write_manifest(tmp_path, m)
    assert read_manifest(tmp_path) == m
    (tmp_path / "session.mcap").write_bytes(b"abc")
    done = finish_manifest(tmp_path, m, "complete", {"frames": 3})
    # SHA-256 of "abc" (FIPS 180-2 test vector)
    assert done["files"]["session.mcap"]["sha256"] == (
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    )
    assert sha256_file(tmp_path / "session.mcap") == done["files"]["session.mcap"]["sha256"]
    assert read_manifest(tmp_path)["status"] == "complete"
    assert not list(tmp_path.glob(".*.tmp"))


def test_bad_manifests(tmp_path):
    with pytest.raises(ManifestError, match="not a session folder"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{broken")
    with pytest.raises(ManifestError, match="unreadable"):
        read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(
        json.dumps({"format": "rehabdata.session", "format_version": 7})
    )
    with pytest.raises(ManifestError, match="format version"):
        read_manifest(tmp_path)


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"status": None}, "status must be a string"),
        ({"status": "done"}, "status 'done' is none of recording, complete"),
        ({"counts": "12 frames"}, "counts must be an object"),
        ({"files": []}, "files must be an object"),
        ({"session_id": 5}, "session_id must be a string"),
        ({"started_utc": 3}, "started_utc must be a string or null"),
        # (read as a time by recover, progress and the dashboard: it crashed recover, after it
        # had rewritten the MCAP, and every recovery after)
        ({"started_utc": "1 Jan 2026"}, "started_utc '1 Jan 2026' is not an ISO 8601 time"),
        ({"ended_utc": "yesterday"}, "ended_utc 'yesterday' is not an ISO 8601 time"),
        ({"plan": None}, "plan must be an object"),
        ({"counts": ...}, "no 'counts'"),
    ],
)
def test_a_manifest_with_a_missing_or_mistyped_field_is_one_line_and_stays_as_it_is(
    tmp_path, capsys, change, needle
):
    from rehabdata.cli import main

    m = new_manifest("s1", "P001", Config())
    for k, v in change.items():
        if v is ...:
            del m[k]
        else:
            m[k] = v
    text = json.dumps(m)
    (tmp_path / "manifest.json").write_text(text)
    with pytest.raises(ManifestError, match="not a valid session manifest") as e:
        read_manifest(tmp_path)
    assert needle in str(e.value)
    for cmd in (["info", str(tmp_path)], ["recover", str(tmp_path)]):
        assert main(cmd) == 2, cmd
        err = capsys.readouterr().err
        assert err.startswith("rehab: error:") and err.count("\n") == 1 and needle in err, err
    assert (tmp_path / "manifest.json").read_text() == text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.json"]


def test_a_file_given_for_the_session_folder_is_named_as_such(tmp_path):
    (tmp_path / "session.mcap").write_bytes(b"x")
    with pytest.raises(ManifestError, match="a file; give the session folder"):
        read_manifest(tmp_path / "session.mcap")
