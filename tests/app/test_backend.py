"""The session app without a browser: preset validation and the parameter mailbox, the
patient's files, the plan editor, the stop-latency measure, the server's token and PIN, and the
CLI's user errors."""

from __future__ import annotations

import json
import math
import tomllib
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from rehabdata.app import patient as pfiles
from rehabdata.app.backend import SessionBackend, parse_plan_text, zero_torque_latency_ms
from rehabdata.app.controller import AppController, app_controller, check_preset
from rehabdata.app.server import AppServer
from rehabdata.config import Config
from rehabdata.control import ControlState, level_params
from rehabdata.errors import UserError

PLAN = {"name": "t", "block": [{"exercise": "centre_out", "level": 2, "repetitions": 2}]}


def test_check_preset_refuses_unsafe_and_accepts_safe():
    cfg = Config()
    assert check_preset(cfg, 2, 400.0, 20.0) is None
    why = check_preset(cfg, 2, 5000.0, 20.0)
    assert why and "unsafe" in why and "2000" in why
    # passivity: K <= (b + B) / T = (2 + 1) * 250 = 750 with almost no virtual damping
    assert check_preset(cfg, 1, 700.0, 1.0) is None
    assert "unsafe" in check_preset(cfg, 1, 800.0, 1.0)
    assert check_preset(cfg, 3, 10.0, 5.0)  # free movement has no stiffness
    assert check_preset(cfg, 2, -1.0, 20.0)
    assert check_preset(cfg, 2, math.nan, 20.0)


def _state(tick: int, cfg: Config, runner) -> ControlState:
    p = runner.ws.c
    q = runner.robot.inverse_kinematics(p)
    return ControlState(t=tick * 0.004, q=q, qd=np.zeros(2), hand_pos=p, hand_vel=np.zeros(2),
                        tick=tick)  # fmt: skip


def test_controller_mailbox_applies_safe_and_refuses_unsafe():
    cfg = Config()
    c = app_controller(cfg, PLAN)
    assert isinstance(c, AppController)
    k0 = level_params(cfg, "centre_out", 2).stiffness
    for i in range(3):
        out = c.step(_state(i, cfg, c.runner), 0.004)
    assert out.stiffness == pytest.approx(k0)
    c.set_params({"exercise": "centre_out", "level": 2, "stiffness": 9000.0, "damping": 20.0})
    out = c.step(_state(3, cfg, c.runner), 0.004)
    assert out.stiffness == pytest.approx(k0)
    assert any("refused" in e["message"] for e in out.events)
    c.set_params({"exercise": "centre_out", "level": 2, "stiffness": 300.0, "damping": 25.0})
    out = c.step(_state(4, cfg, c.runner), 0.004)
    assert out.stiffness == pytest.approx(300.0) and out.damping == pytest.approx(25.0)
    assert c.runner.cfg.impedance.overrides["centre_out"]["2"]["stiffness"] == 300.0
    # paused: the plan's clock stands still
    t = c.runner.t
    st = _state(5, cfg, c.runner)
    st.paused = True
    c.step(st, 0.004)
    assert c.runner.t == t


def test_the_app_controller_passes_the_warming_pass_to_its_runner():
    """The loop's warming pass (TickWarmer) reaches the app's plan runner: its hook is there
    and hands the state on (the runner's own hook is tested in tests/core/test_plan.py)."""
    c = app_controller(Config(), PLAN)
    seen = []
    c.runner.warm = seen.append
    st = _state(0, c.cfg, c.runner)
    c.warm(st)
    assert seen == [st]


def test_patient_files_keep_who_and_when(tmp_path):
    rec = pfiles.save_preset(tmp_path, "P007", "square", 1, 450.0, 30.0, "dr-x")
    assert rec["who"] == "dr-x" and rec["at"].endswith("Z")
    text = (tmp_path / "P007" / "config.toml").read_text()
    assert "dr-x" in text and rec["at"] in text
    data = tomllib.loads(text)
    assert data["impedance"]["overrides"]["square"]["1"] == {"stiffness": 450.0, "damping": 30.0}
    cfg = pfiles.patient_config(Config(), tmp_path, "P007")
    assert level_params(cfg, "square", 1).stiffness == 450.0
    pfiles.save_preset(tmp_path, "P007", "square", 1, 500.0, 30.0, "dr-y")
    assert [h["who"] for h in pfiles.history(tmp_path, "P007")] == ["dr-x", "dr-y"]
    with pytest.raises(UserError):
        pfiles.patient_dir(tmp_path, "../etc")


def test_plan_text_is_validated():
    cfg = Config()
    assert parse_plan_text('[[block]]\nexercise = "circle"\nlevel = 2\nrepetitions = 1\n', cfg)
    for bad in ("[[block]\n", '[[block]]\nexercise = "juggling"\nlevel = 2\nrepetitions = 1\n',
                '[[block]]\nexercise = "circle"\nlevel = 9\nrepetitions = 1\n'):  # fmt: skip
        with pytest.raises(UserError):
            parse_plan_text(bad, cfg)


def test_backend_without_a_session(tmp_path):
    b = SessionBackend(Config(), tmp_path, "P001")
    assert b.snapshot()["running"] is False and "Ready" in b.snapshot()["status"]["text"]
    sc = json.loads(json.dumps(b.scene(), allow_nan=False))
    assert sc["robot"] == "fivebar" and len(sc["boundary"]) > 10
    assert {e["name"] for e in sc["exercises"]} >= {"centre_out", "square", "game"}
    ok, msg = b.set_preset("centre_out", 2, 5000.0, 20.0, "me")
    assert not ok and "unsafe" in msg
    assert not (tmp_path / "P001" / "config.toml").exists()
    ok, msg = b.set_preset("centre_out", 2, 350.0, 20.0, "me")
    assert ok and "saved" in msg
    assert b.presets()["centre_out"]["2"] == {"stiffness": 350.0, "damping": 20.0}
    assert (
        SessionBackend(Config(), tmp_path, "P001").presets()["centre_out"]["2"]["stiffness"] == 350
    )
    ok, msg = b.set_plan("name = 1\n[[block]]\nexercise = 'free'\nlevel = 3\nseconds = 20\n")
    assert ok, msg
    assert "free" in (tmp_path / "P001" / "plan.toml").read_text()
    assert SessionBackend(Config(), tmp_path, "P001").plan["block"][0]["exercise"] == "free"
    ok, msg = b.set_plan("[[block]]\nexercise = 'free'\n")
    assert not ok and msg.startswith("Not saved")
    assert b.select("centre_out", 7, 30)[0] is False
    assert b.stop()[0] is False and b.pause()[0] is False


def test_zero_torque_latency():
    log = [(100, 1.0, 1.0, True), (2_000_000, 0.5, 0.0, True), (5_000_000, 0.0, 0.0, True),
           (9_000_000, 0.0, 0.0, False)]  # fmt: skip
    assert zero_torque_latency_ms(log, 1_000_000) == pytest.approx(4.0)
    assert zero_torque_latency_ms(log + [(9_500_000, 0.2, 0.0, True)], 1_000_000) is None
    assert zero_torque_latency_ms(log[:2], 1_000_000) is None
    # a transient zero (a stale state ridden out) before the real stop does not count
    blip = [(1_500_000, 0.0, 0.0, True), (1_800_000, 0.3, 0.1, True)]
    assert zero_torque_latency_ms(sorted(log + blip), 1_000_000) == pytest.approx(4.0)


class _Stub:
    def scene(self):
        return {"bounds": [0, 0, 1, 1]}

    def current_trial(self):
        return None

    def snapshot(self):
        return {"running": False}

    def drain_messages(self):
        return []

    def presets(self):
        return {}

    def set_preset(self, *a):
        return True, "ok"


def test_server_token_and_pin():
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    srv = AppServer(_Stub(), port=0, pin="9999", token="tok123")
    srv.start()
    base = f"http://127.0.0.1:{srv.port}"
    try:
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + "/")
        assert e.value.code == 403
        assert b"rehabView" in urllib.request.urlopen(base + "/app.js").read()
        assert urllib.request.urlopen(base + "/?token=tok123").status == 200
        with pytest.raises(InvalidStatus):
            connect(f"ws://127.0.0.1:{srv.port}/ws?token=nope").close()
        with connect(f"ws://127.0.0.1:{srv.port}/ws?token=tok123") as ws:
            assert json.loads(ws.recv())["type"] == "scene"
            cmd = {"cmd": "set_preset", "exercise": "x", "level": 1, "stiffness": 1, "damping": 1}
            ws.send(json.dumps(cmd))
            r = _recv_type(ws, "result")
            assert not r["ok"] and "PIN" in r["message"]
            ws.send(json.dumps({"cmd": "login", "pin": "1111"}))
            assert _recv_type(ws, "login")["ok"] is False
            ws.send(json.dumps({"cmd": "login", "pin": "9999"}))
            assert _recv_type(ws, "login")["ok"] is True
            ws.send(json.dumps(cmd))
            assert _recv_type(ws, "result")["ok"] is True
    finally:
        srv.stop()


def _recv_type(ws, kind: str) -> dict:
    for _ in range(200):
        m = json.loads(ws.recv(timeout=5))
        if m["type"] == kind:
            return m
    raise AssertionError(f"no {kind} message")


def test_cli_user_errors(capsys):
    from rehabdata.cli import main

    assert main(["app", "--patient", "P001", "--data", "/tmp/x"]) == 2
    assert main(["app", "--sim", "--patient", "../x", "--data", "/tmp/x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all("Traceback" not in line for line in err)


def test_rehab_app_serves_and_exits_on_sigint(tmp_path):
    import os
    import re
    import signal
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("rehab")
    p = subprocess.Popen(
        [str(exe), "app", "--sim", "--port", "0", "--data", str(tmp_path), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = p.stderr.readline()
        m = re.search(r"open (http://127\.0\.0\.1:\d+/)", line)
        assert m, line
        page = urllib.request.urlopen(m.group(1)).read().decode()
        assert "Start today's session" in page and "STOP" in page
    finally:
        os.kill(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert json.loads(out)["sessions"] == []


def test_state_stays_readable_while_a_session_closes(tmp_path):
    """The page's state (snapshot, 50 Hz from the server) while _finish tears the session down:
    never a read of the closed shared memory (it froze the page at "Saving your session…")."""
    import threading
    import time
    import types

    from rehabdata.app.backend import _Session
    from rehabdata.plan import PlanRunner, plan_from_dict
    from rehabdata.ring import LoopShm

    b = SessionBackend(Config(), tmp_path, "P001")
    s = _Session("S1", tmp_path / "P001" / "S1", PLAN, PlanRunner(b.cfg, plan_from_dict(PLAN)))
    s.shm = LoopShm.create(64)
    unlink = s.shm.unlink
    s.shm.unlink = lambda: (time.sleep(0.3), unlink())  # a slow close, as on a loaded machine
    done = types.SimpleNamespace(alive=False, result={}, join=lambda *a: None, is_alive=bool)
    s.control, s.recorder, s.stop_ns = done, done, time.monotonic_ns()
    b.session = s
    t = threading.Thread(target=b._finish, args=(s,))
    t.start()
    seen = []
    while t.is_alive():
        seen.append(b.snapshot())  # raises on a closed segment without the ended/closed guard
        b.stop(), b.pause(), b.resume()  # the page may press these meanwhile: no error
    t.join()
    assert any(x["running"] and "Saving" in x["status"]["action"] for x in seen)
    final = b.snapshot()
    assert final["running"] is False and "Stopped" in final["status"]["text"]
