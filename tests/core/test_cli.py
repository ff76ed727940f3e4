"""The `rehab` command line: help everywhere, one JSON object with --json, exit 2 with one line
for a user's mistake."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from rehabdata.cli import build_parser, main

_SCRIPT = Path(sys.executable).parent / "rehab"
REHAB = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "rehabdata"]


def _commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """Every (sub)command path of the parser, depth first."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name)
                yield from _commands(sub, (*prefix, name))


COMMANDS = list(_commands(build_parser()))


def test_top_level_help_subprocess():
    res = subprocess.run([*REHAB, "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    for name in ("config", "workspace", "demo"):
        assert name in res.stdout


def test_expected_commands_exist():
    for path in [("config", "show"), ("config", "check"), ("workspace", "fivebar"), ("demo",)]:
        assert path in COMMANDS


@pytest.mark.parametrize("path", COMMANDS, ids=" ".join)
def test_every_subcommand_help_exits_0(path, capsys):
    with pytest.raises(SystemExit) as e:
        main([*path, "--help"])
    assert e.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_missing_subcommand_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["config"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1


def _json_once(args: list[str]) -> dict:
    res = subprocess.run([*REHAB, *args], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stdout[:500]
    obj = json.loads(lines[0])  # strict JSON: no NaN
    assert isinstance(obj, dict)
    return obj


def test_config_show_json_is_one_object():
    obj = _json_once(["config", "show", "--json"])
    assert obj["robot"]["l1"] == 0.3


def test_workspace_json_is_one_object():
    obj = _json_once(["workspace", "serial2r", "--mount", "vertical", "--json"])
    assert obj["mount"] == "vertical"


@pytest.mark.parametrize(
    "args,needle",
    [
        (["workspace", "serial2r", "--l1", "-1"], "--l1"),
        (["workspace", "serial2r", "--mount", "ceiling"], "--mount"),
        (["workspace", "fivebar", "--config", "/nonexistent/x.toml"], "no such config file"),
        (["config", "check", "/nonexistent/x.toml"], "no such config file"),
        (["bench", "estimator", "--seconds", "nan"], "--seconds nan"),
        (["bench", "estimator", "--seconds", "0"], "--seconds 0"),
        (["bench", "estimator", "--seconds", "1"], "--seconds 1: must be in [2, 3600]"),
        (["dashboard", "--data", ".", "--serve", "--port", "99999"], "--port 99999"),
    ],
)
def test_user_mistakes_exit_2_with_one_line(args, needle, capsys):
    try:
        code = main(args)
    except SystemExit as e:  # argparse errors
        code = e.code
    assert code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert needle in err
    assert "Traceback" not in err


def test_a_file_given_as_a_folder_is_one_line_and_stays_as_it_was(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep me")
    for args in (
        ["workspace", "serial2r", "--out", str(f)],
        ["record", "--sim", "--patient", "P001", "--exercise", "centre_out", "--seconds", "3",
         "--data", str(f)],
    ):  # fmt: skip
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("rehab: error:") and err.count("\n") == 1, err
        assert str(f) in err and "Traceback" not in err
    assert f.read_text() == "keep me"


@pytest.mark.parametrize(
    "text,extra,needle",
    [
        ('exercise = "centre_out"\nseconds = 3\nlevle = 4\n', [], "levle: unknown key"),
        ('[[blocks]]\nexercise = "centre_out"\nseconds = 3\n', [], "[[block]]"),
        ('exercise = "centre_out"\nseconds = 3\nlevel = "x"\n', [], "level = 'x'"),
        ('exercise = "centre_out"\nseconds = 3\n', ["--exercise", "circle"], "not both"),
        ('exercise = "centre_out"\nseconds = 3\n', ["--level", "4"], "not both"),
        (None, [], "a folder, not a plan file"),
    ],
)
def test_record_refuses_a_plan_it_would_misread(tmp_path, capsys, text, extra, needle):
    plan = tmp_path / "plan.toml"
    if text is None:
        plan.mkdir()
    else:
        plan.write_text(text)
    data = tmp_path / "data"
    args = ["record", "--sim", "--patient", "P001", "--plan", str(plan), "--data", str(data)]
    assert main([*args, *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rehab: error:") and err.count("\n") == 1 and needle in err, err
    assert not data.exists()  # nothing recorded, no folder made


@pytest.mark.parametrize(
    "prog,args",
    [
        ("rehab run", ["run", "--sim", "--seconds", "1"]),
        ("rehab record", ["record", "--sim", "--patient", "P001", "--exercise", "centre_out",
                          "--seconds", "1"]),
        ("rehab link-test", ["link-test"]),
        ("rehab bench estimator", ["bench", "estimator", "--seconds", "1"]),
        # (the missing config stops the app before it serves, were --seed not refused first)
        ("rehab app", ["app", "--sim", "--config", "/nonexistent/x.toml"]),
    ],
)  # fmt: skip
@pytest.mark.parametrize("seed", ["-1", "1.5", "x"])
def test_a_seed_is_a_whole_number_ge_0_refused_while_parsing(tmp_path, capsys, prog, args, seed):
    data = tmp_path / "data"
    if args[0] in ("record", "app"):
        args = [*args, "--data", str(data)]
    assert build_parser().parse_args([*args, "--seed", "7"]).seed == 7
    with pytest.raises(SystemExit) as e:  # while parsing: nothing started, nothing made
        main([*args, "--seed", seed])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err == f"{prog}: error: argument --seed: {seed} must be a whole number >= 0\n", err
    assert list(tmp_path.iterdir()) == []


def _unreadable_plan(kind: str, tmp_path: Path) -> Path:
    if kind == "binary":
        plan = tmp_path / "binary.toml"
        plan.write_bytes(b"\x9b\xff\x00\xfe" + bytes(range(128, 256)))
        return plan
    if kind == "folder":
        plan = tmp_path / "plan.toml"
        plan.mkdir()
        return plan
    plan = Path("/proc/self/mem")  # opens, but reading from offset 0 is an I/O error (EIO)
    if not plan.exists():
        pytest.skip("no /proc/self/mem here")
    return plan


@pytest.mark.parametrize(
    "args",
    [
        ["run", "--sim", "--seconds", "1"],
        ["app", "--sim", "--patient", "P001"],
        ["record", "--sim", "--patient", "P001"],
    ],
    ids=["run", "app", "record"],
)
@pytest.mark.parametrize(
    "kind,needle",
    [
        ("binary", "binary.toml: not a text file (UTF-8)"),
        ("unreadable", "/proc/self/mem: cannot be read: "),
        ("folder", "plan.toml: a folder, not a plan file"),
    ],
)
def test_a_plan_file_that_cannot_be_read_as_text_is_one_line(tmp_path, capsys, args, kind, needle):
    plan = _unreadable_plan(kind, tmp_path)
    data = tmp_path / "data"
    before = sorted(tmp_path.iterdir())
    extra = ["--data", str(data)] if args[0] in ("app", "record") else []
    assert main([*args, *extra, "--plan", str(plan)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rehab: error:") and err.count("\n") == 1 and needle in err, err
    assert sorted(tmp_path.iterdir()) == before and not data.exists()  # nothing made


def test_a_one_block_plan_keeps_the_block_keys_a_plan_takes():
    from rehabdata.plan import plan_from_dict
    from rehabdata.session import plan_dict

    d = plan_dict({"exercise": "circle", "level": 3, "seconds": 5.0, "assessment": True,
                   "spasm_damping": True, "description": "Monday", "file": "p.toml"})  # fmt: skip
    (block,) = plan_from_dict(d, "p.toml").blocks
    assert (block.exercise, block.level, block.seconds) == ("circle", 3, 5.0)
    assert block.assessment is True and block.spasm_damping is True
    assert d["description"] == "Monday"


@pytest.mark.parametrize("sid", ["john@example.com", "John Smith", "-rf", "", "../up", "a" * 65])
def test_a_session_id_that_is_no_plain_name_is_refused(tmp_path, capsys, sid):
    """A session id given by hand is a plain folder name: no e-mail address, no name with
    spaces, nothing that reads as an option (all were recorded under their own folder)."""
    args = ["record", "--sim", "--data", str(tmp_path), "--patient", "P001", "--exercise",
            "free", "--seconds", "1"]  # fmt: skip
    assert main([*args, f"--session-id={sid}"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "session id" in err, err
    assert not any(tmp_path.rglob("manifest.json"))


def test_catalog_index_with_a_session_it_cannot_index_exits_1(tmp_path, capsys):
    from rehabdata.recorders.synthetic import synthetic_frames
    from rehabdata.session import write_session_from_frames

    fr, ev = synthetic_frames(n_trials=1, trial_s=0.5, rest_s=0.2)
    write_session_from_frames(tmp_path, "P001", fr, ev, session_id="good", lerobot=False)
    bad = write_session_from_frames(tmp_path, "P001", fr, ev, session_id="bad", lerobot=False)
    (bad / "manifest.json").write_text("{not json")
    assert main(["catalog", "index", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "indexed 1" in out and "failed 1" in out


def test_the_app_refuses_an_empty_host(tmp_path, capsys):
    """An empty --host listened on every address and printed a URL that works nowhere."""
    assert main(["app", "--sim", "--data", str(tmp_path), "--host", ""]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--host" in err


def test_nothing_is_written_into_a_session_folder(tmp_path, capsys):
    """Every output a command writes (a new session, a catalog, an export, a replay, a plot,
    the demo) is refused in one line inside a session folder, and the session is unchanged."""
    import hashlib

    from rehabdata.recorders.synthetic import synthetic_frames
    from rehabdata.session import write_session_from_frames

    fr, ev = synthetic_frames(n_trials=1, trial_s=0.5, rest_s=0.2)
    s = write_session_from_frames(tmp_path / "data", "P001", fr, ev, session_id="s1")

    def snapshot():
        return {
            p.relative_to(s).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(s.rglob("*"))
            if p.is_file()
        }

    before = snapshot()
    inside = [
        ["record", "--sim", "--data", str(s), "--patient", "P002", "--exercise", "free",
         "--seconds", "1"],
        ["record", "--sim", "--data", str(s / "lerobot"), "--patient", "P002", "--exercise",
         "free", "--seconds", "1"],
        ["catalog", "index", str(s)],
        ["catalog", "index", str(tmp_path / "data"), "--catalog", str(s / "lerobot")],
        ["export", "lerobot", str(s), "--out", str(s / "newds")],
        ["replay", str(s), "--save", str(s / "x.rrd")],
        ["workspace", "serial2r", "--out", str(s)],
        ["demo", "--out", str(s / "sub")],
        ["app", "--sim", "--data", str(s)],
    ]  # fmt: skip
    for args in inside:
        assert main(args) == 2, args
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "inside the session folder" in err, (args, err)
    assert snapshot() == before
