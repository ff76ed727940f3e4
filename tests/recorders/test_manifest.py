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
