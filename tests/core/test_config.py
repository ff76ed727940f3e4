"""Configuration: defaults reproduce the five-bar, validation names file, key and range, and
`rehab config check` exits 2 with one line for a bad file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rehabdata.config import Config, config_from_dict, describe, load_config, serial2r_config
from rehabdata.errors import ConfigError, UserError

# the installed console script next to this interpreter, else the module
_SCRIPT = Path(sys.executable).parent / "rehab"
REHAB = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "rehabdata"]


def test_defaults_reproduce_the_fivebar_prototype():
    r = Config().robot
    assert r.model == "fivebar"
    assert (r.l1, r.l2) == (0.3, 0.3)
    assert (r.joint_min_deg, r.joint_max_deg) == (-45.0, 225.0)
    assert (r.stop_min_deg, r.stop_max_deg) == (30.0, 150.0)
    assert r.gear_ratio == 11.0  # 11:1 cycloidal gearbox
    assert load_config(None) == Config()


def test_every_default_is_inside_its_own_range():
    for row in describe():
        assert row["doc"], row["key"]
    config_from_dict(Config().to_dict())  # round trip through the validator


def test_serial2r_defaults():
    cfg = serial2r_config("vertical")
    assert (cfg.robot.model, cfg.robot.l1, cfg.robot.l2, cfg.robot.mount) == (
        "serial2r",
        0.2,
        0.2,
        "vertical",
    )


@pytest.mark.parametrize(
    "data,needle",
    [
        ({"robot": {"l1": 5.0}}, "robot.l1"),
        ({"robot": {"l1": "long"}}, "robot.l1"),
        ({"robot": {"model": "delta"}}, "robot.model"),
        ({"robot": {"wheels": 3}}, "robot.wheels"),
        ({"robots": {}}, "robots"),
        ({"robot": {"encoder_cpr": 1.5}}, "robot.encoder_cpr"),
        ({"robot": {"has_emg": 1}}, "robot.has_emg"),
        ({"robot": {"stop_min_deg": 80.0, "stop_max_deg": 90.0}}, None),
        ({"robot": {"mount": "vertical"}}, "robot.mount"),
        ({"robot": 3}, "robot"),
        ({"app": {"pin": ""}}, "app.pin"),  # an empty PIN would let anyone in
        ({"app": {"pin": "12 34"}}, "app.pin"),
        ({"app": {"pin": "0000"}}, None),
        # a misspelt exercise would be a specialist's override that silently does nothing
        ({"impedance": {"overrides": {"sqaure": {"1": {"stiffness": 400.0}}}}}, "sqaure"),
        ({"impedance": {"overrides": {"none": {"1": {"stiffness": 400.0}}}}}, "unknown exercise"),
        ({"impedance": {"overrides": {"square": {"1": {"stiffness": 400.0}}}}}, None),
        ({"link": {"port": " "}}, "link.port is empty"),
    ],
)
def test_bad_values_name_the_key(data, needle):
    if needle is None:  # valid
        config_from_dict(data)
        return
    with pytest.raises(ConfigError) as err:
        config_from_dict(data)
    assert isinstance(err.value, UserError)
    assert needle in str(err.value)
    assert "\n" not in str(err.value)


def test_out_of_range_message_gives_value_and_range():
    with pytest.raises(ConfigError) as err:
        config_from_dict({"robot": {"l1": 5.0}})
    msg = str(err.value)
    assert "5.0" in msg and "[0.05, 1]" in msg and "m" in msg


def test_load_config_names_the_file(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[robot]\nl2 = -1.0\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: robot\.l2"):
        load_config(f)
    f.write_text("[robot\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(f)
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml")


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*REHAB, *args], capture_output=True, text=True, timeout=120, cwd=cwd)


def test_config_check_cli_bad_value_exits_2_with_one_line(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('[robot]\nmodel = "fivebar"\njoint_max_deg = 400\n')
    res = _run("config", "check", str(f))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "robot.joint_max_deg" in lines[0] and "400" in lines[0]
    assert "Traceback" not in res.stderr
    assert res.stdout == ""


@pytest.mark.parametrize(
    "body,key",
    [
        ("[safety]\nbogus = 1\n", "safety.bogus"),
        ('[robot]\nl1 = "x"\n', "robot.l1"),
        ("[control]\nrate_hz = 1e9\n", "control.rate_hz"),
        # (a LeRobot dataset's fps is whole: 333.3 Hz became 333 fps, timestamps drifting)
        ("[control]\nrate_hz = 333.3\n", "control.rate_hz = 333.3: must be a whole number"),
    ],
)
def test_config_check_cli_unknown_key_and_wrong_type(tmp_path, body, key):
    f = tmp_path / "c.toml"
    f.write_text(body)
    res = _run("config", "check", str(f))
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1
    assert key in res.stderr


def test_config_check_cli_good_file_json(tmp_path):
    import json

    f = tmp_path / "good.toml"
    f.write_text('[robot]\nmodel = "serial2r"\nl1 = 0.2\nl2 = 0.2\nmount = "vertical"\n')
    res = _run("config", "check", str(f), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["ok"] is True and out["robot"] == "serial2r"
