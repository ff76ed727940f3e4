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
    ok, msg = b.set_plan("name = 'short'\n[[block]]\nexercise = 'free'\nlevel = 3\nseconds = 20\n")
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


class _Counting(_Stub):
    """A stub backend that records the commands it gets."""

    def __init__(self):
        self.calls = []

    def stop(self, sent_at_ms=None):
        self.calls.append(("stop", sent_at_ms))
        return True, "Stopped."

    def start(self):
        self.calls.append(("start",))
        return False, "A session is already running."

    def set_preset(self, *a):
        self.calls.append(("set_preset", *a))
        return True, "ok"


@pytest.fixture
def counting_server():
    """An app server (PIN 9999) on a :class:`_Counting` backend: (backend, server, ws URL)."""
    b = _Counting()
    srv = AppServer(b, port=0, pin="9999")
    srv.start()
    try:
        yield b, srv, f"ws://127.0.0.1:{srv.port}/ws"
    finally:
        srv.stop()


def test_the_server_stops_on_any_stop_and_answers_bad_commands_in_one_line(counting_server):
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    b, srv, url = counting_server
    with connect(url) as ws:
        for sent_at in ("abc", [1], None, True, 1.7e12):
            ws.send(json.dumps({"cmd": "stop", "sent_at": sent_at}))
        ws.send(json.dumps({"cmd": "start"}))  # refused: the page is told why
        r = _recv_type(ws, "result")
        assert not r["ok"] and "already running" in r["message"]
        stops = [c for c in b.calls if c[0] == "stop"]
        assert [c[1] for c in stops] == [None, None, None, None, 1.7e12]
        ws.send("[1]")
        assert "JSON object" in _recv_type(ws, "result")["message"]
        ws.send(json.dumps({"cmd": "login", "pin": "9999"}))
        assert _recv_type(ws, "login")["ok"] is True
        good = {"cmd": "set_preset", "exercise": "circle", "level": 1, "stiffness": 100,
                "damping": 20}  # fmt: skip
        for key, bad in (("level", 2.9), ("level", "1"), ("level", True), ("stiffness", True),
                         ("damping", "20"), ("stiffness", 1e999), ("exercise", 3)):  # fmt: skip
            ws.send(json.dumps({**good, key: bad}).replace("Infinity", "1e999"))
            r = _recv_type(ws, "result")
            assert not r["ok"] and r["message"].startswith(f"bad request: {key} ="), r
        assert not [c for c in b.calls if c[0] == "set_preset"]  # none reached the backend
        ws.send(json.dumps(good))
        assert _recv_type(ws, "result")["ok"] is True
    # a page of another site may not connect; this server's own page may
    with pytest.raises(InvalidStatus) as e:
        connect(url, origin="http://evil.example")
    assert e.value.response.status_code == 403
    connect(url, origin=f"http://127.0.0.1:{srv.port}").close()
    # the rule: the origin is the address the browser connected to, and that address is ours
    # (not a name another site's DNS points here); on every address, any IP literal
    from websockets.datastructures import Headers
    from websockets.http11 import Request

    def ok(origin, host, listen="127.0.0.1"):
        h = Headers()
        h["Origin"], h["Host"] = origin, host
        srv.host = listen
        return srv._origin_ok(Request("/ws", h))

    p = srv.port
    assert ok(f"http://localhost:{p}", f"localhost:{p}")
    assert ok(f"http://[::1]:{p}", f"[::1]:{p}")
    assert not ok(f"http://evil.example:{p}", f"evil.example:{p}")  # DNS rebinding
    assert not ok(f"http://localhost:{p}", f"127.0.0.1:{p}")  # not where it connected
    assert ok(f"http://192.168.1.20:{p}", f"192.168.1.20:{p}", listen="192.168.1.20")
    assert not ok(f"http://192.168.1.21:{p}", f"192.168.1.21:{p}", listen="192.168.1.20")
    assert ok(f"http://192.168.1.21:{p}", f"192.168.1.21:{p}", listen="0.0.0.0")
    assert not ok(f"http://evil.example:{p}", f"evil.example:{p}", listen="0.0.0.0")
    srv.host = "127.0.0.1"
    # a token that is not ASCII is a 403, not a 500
    tok = AppServer(_Stub(), port=0, token="tok123")
    tok.start()
    try:
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(f"http://127.0.0.1:{tok.port}/?token=%C3%A9")
        assert e.value.code == 403
    finally:
        tok.stop()


def test_wrong_pins_wait_longer_and_never_hold_up_a_stop(counting_server):
    import time

    from websockets.sync.client import connect

    from rehabdata.app.server import PIN_TRIES

    b, _, url = counting_server
    with connect(url) as ws:
        waits = []
        for k in range(PIN_TRIES):
            t0 = time.monotonic()
            ws.send(json.dumps({"cmd": "login", "pin": f"{k:04d}"}))
            if k == PIN_TRIES - 1:  # a STOP behind a wrong PIN is served at once
                ws.send(json.dumps({"cmd": "stop"}))
                time.sleep(0.3)
                assert ("stop", None) in b.calls
            r = _recv_type(ws, "login")
            waits.append(time.monotonic() - t0)
            assert r["ok"] is False and r["message"] == "Wrong PIN."
        assert all(y > x for x, y in zip(waits, waits[1:], strict=False)), waits
        ws.send(json.dumps({"cmd": "login", "pin": "9999"}))  # this page: no more tries
        r = _recv_type(ws, "login")
        assert r["ok"] is False and "reload" in r["message"]
    with connect(url) as ws:  # a new page may try again, and the right PIN opens it
        ws.send(json.dumps({"cmd": "login", "pin": "9999"}))
        assert _recv_type(ws, "login")["ok"] is True


def test_who_set_a_preset_cannot_write_into_the_settings(tmp_path):
    b = SessionBackend(Config(), tmp_path, "P001")
    for who in ("dr\nsafety.max_stiffness = 20000.0 #", "a" * 41, "", "x\x00y"):
        ok, text = b.set_preset("circle", 1, 100.0, 20.0, who)
        if who == "":  # (empty: recorded as "specialist")
            continue
        assert not ok and "Nothing was changed" in text, text
    cfg = tmp_path / "P001" / "config.toml"
    data = tomllib.loads(cfg.read_text())
    assert "safety" not in data and b.cfg.safety.max_stiffness == Config().safety.max_stiffness
    assert [h["who"] for h in pfiles.history(tmp_path, "P001")] == ["specialist"]


def test_presets_set_at_once_from_several_pages_are_all_kept(tmp_path):
    from concurrent.futures import ThreadPoolExecutor

    b = SessionBackend(Config(), tmp_path, "P001")
    exercises = ["centre_out", "circle", "square", "figure_eight", "tracking", "game"]
    with ThreadPoolExecutor(len(exercises)) as pool:
        replies = list(pool.map(lambda ex: b.set_preset(ex, 1, 100.0, 20.0, "physio"), exercises))
    assert all(ok for ok, _ in replies), replies
    over = tomllib.loads((tmp_path / "P001" / "config.toml").read_text())["impedance"]["overrides"]
    assert sorted(over) == sorted(exercises) == sorted(b.cfg.impedance.overrides)
    assert len(pfiles.history(tmp_path, "P001")) == len(exercises)
    assert not list((tmp_path / "P001").glob("*.tmp"))


def test_damping_of_free_movement_keeps_the_transparent_damping_bound():
    from rehabdata.config import config_from_dict
    from rehabdata.errors import ConfigError

    cfg = Config()
    hi = 50.0  # impedance.transparent_damping's range, [0, 50] N s/m
    assert check_preset(cfg, 3, 0.0, hi) is None
    for level in (3, 4):
        assert "above the allowed 50" in check_preset(cfg, level, 0.0, hi + 1)
    assert check_preset(cfg, 1, 100.0, 150.0) is None  # the attractor's range is [0, 200]
    with pytest.raises(ConfigError, match="free.3.damping"):
        config_from_dict({"impedance": {"overrides": {"free": {"3": {"damping": 200.0}}}}})
    with pytest.raises(ConfigError, match="transparent_damping"):
        config_from_dict({"impedance": {"transparent_damping": 200.0}})


def test_stop_while_a_session_starts_means_it_never_pushes(tmp_path):
    import time

    b = SessionBackend(Config(), tmp_path, "P001", sim=True, lerobot=False, realtime=False)
    ok, _ = b.start()
    assert ok and b.starting
    ok, text = b.stop()
    assert ok and "will not start" in text
    assert not b.pause()[0]
    t0 = time.monotonic()
    while (b.starting or b.session is not None) and time.monotonic() - t0 < 60:
        time.sleep(0.05)
    r = b.last
    assert r is not None and r["stopped"], r
    pushed = [x for x in r["torque_log"] if x[3] and (x[1] or x[2])]
    assert pushed == []
    # and Ctrl-C (close) while starting stops it too, without waiting for it to run out
    ok, _ = b.start()
    assert ok
    t0 = time.monotonic()
    b.close()
    assert b.session is None and not b.starting and time.monotonic() - t0 < 25
    assert [x for x in b.last["torque_log"] if x[3] and (x[1] or x[2])] == []


def test_a_patients_plan_file_that_is_not_text_is_one_line(tmp_path):
    from rehabdata.plan import PlanError

    (tmp_path / "P001").mkdir()
    (tmp_path / "P001" / pfiles.PLAN_NAME).write_bytes(bytes(range(128, 256)))
    with pytest.raises(PlanError) as e:
        pfiles.read_plan_text(tmp_path, "P001")
    assert str(e.value).endswith("plan.toml: not a text file (UTF-8)")
    assert pfiles.read_plan_text(tmp_path, "P002") is None


ROOT = Path(__file__).resolve().parents[2]


def test_a_preset_with_which_today_s_plan_could_not_start_is_refused(tmp_path):
    """A preset safe by itself (square, level 1: 500 N/m, 3 N s/m) lowered the stiffness bound
    of the week-1 plan's assist-as-needed square block (1250 N/m, below aan.k_max 1500): it
    was saved, the next Start failed, and ``rehab app`` no longer started for the patient."""
    b = SessionBackend(Config(), tmp_path, "P001", lerobot=False, realtime=False)
    ok, _ = b.set_plan((ROOT / "plans" / "home-week1.toml").read_text())
    assert ok
    ok, text = b.set_preset("square", 1, 500.0, 3.0, "dr x")
    assert not ok and "today's plan could not start" in text and "Nothing was changed" in text
    assert b.presets()["square"]["1"]["damping"] != 3.0
    # the app starts again for the patient, with the plan it had
    again = SessionBackend(Config(), tmp_path, "P001", lerobot=False, realtime=False)
    assert len(again.plan["block"]) == len(b.plan["block"])
    ok, _ = b.set_preset("square", 1, 500.0, 20.0, "dr x")  # (a damping that keeps it: taken)
    assert ok


def test_a_plan_too_big_to_read_back_is_not_saved(tmp_path):
    """A plan over the plan reader's 1 MiB was saved, and the app then refused to start."""
    from rehabdata.errors import MAX_TEXT_FILE_BYTES

    b = SessionBackend(Config(), tmp_path, "P001", lerobot=False, realtime=False)
    block = '[[block]]\nexercise = "centre_out"\nlevel = 2\nrepetitions = 2\n'
    text = 'name = "big"\n' + "#" * MAX_TEXT_FILE_BYTES + "\n" + block
    ok, msg = b.set_plan(text)
    assert not ok and f"at most {MAX_TEXT_FILE_BYTES}" in msg
    SessionBackend(Config(), tmp_path, "P001", lerobot=False, realtime=False)  # (starts)


def test_a_start_prepared_before_a_stop_is_not_run(tmp_path):
    """ "Run this exercise" checks its plan on a worker thread before it starts: a STOP pressed
    meanwhile found no session and nothing starting, and was forgotten; the exercise then
    started (at level 1 moving the hand). A Start that began before a STOP is not run."""
    b = SessionBackend(Config(), tmp_path, "P001", lerobot=False, realtime=False)
    stops = b._stops
    assert b.stop() == (False, "No session is running.")
    ok, text = b.start(dict(PLAN), stops)
    assert not ok and "STOP" in text and not b.starting


def test_a_bad_plan_toml_of_the_patient_is_named_in_the_error(tmp_path):
    (tmp_path / "P001").mkdir()
    (tmp_path / "P001" / "plan.toml").write_text("[[block]]\nexercise = 'spiral'\n")
    with pytest.raises(UserError, match=r"P001/plan\.toml: patient plan: block\[0\]\.exercise"):
        SessionBackend(Config(), tmp_path, "P001")
