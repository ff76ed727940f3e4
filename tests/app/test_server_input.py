"""The app server against input a page would not send: requests that are no WebSocket
handshake, deeply nested and oversized messages, PINs tried from many connections at once,
and commands sent right behind a login. Every server binds 127.0.0.1 on a free port."""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import time

import pytest

from rehabdata.app import server as app_server
from rehabdata.app.server import AppServer
from rehabdata.errors import MAX_TEXT_FILE_BYTES

PIN = "9999"
PRESET = {"cmd": "set_preset", "exercise": "circle", "level": 1, "stiffness": 100, "damping": 20}


class _Backend:
    """A stub backend that records what reaches it."""

    def __init__(self):
        self.calls = []

    def scene(self):
        return {}

    def current_trial(self):
        return None

    def drain_messages(self):
        return []

    def snapshot(self):
        return {}

    def presets(self):
        return {}

    def start(self):
        self.calls.append(("start",))
        return False, "A session is already running."

    def stop(self, sent_at_ms=None):
        self.calls.append(("stop",))
        return True, "Stopped."

    def set_preset(self, *a):
        self.calls.append(("set_preset", *a))
        return True, "ok"

    def set_plan(self, text):
        self.calls.append(("set_plan", len(text)))
        return True, "Plan saved."


@pytest.fixture
def app():
    """(backend, server, ws URL) of a running server with PIN 9999."""
    b = _Backend()
    srv = AppServer(b, host="127.0.0.1", port=0, pin=PIN)
    srv.start()
    try:
        yield b, srv, f"ws://127.0.0.1:{srv.port}/ws"
    finally:
        srv.stop()


def _recv_type(ws, kind: str) -> dict:
    """The next message of type ``kind`` (the state messages, 50 a second, are skipped)."""
    for _ in range(500):
        m = json.loads(ws.recv(timeout=5))
        if m["type"] == kind:
            return m
    raise AssertionError(f"no {kind} message")


def _replies(ws, n: int) -> list[dict]:
    """The next ``n`` login or result messages, in the order they came."""
    out = []
    while len(out) < n:
        m = json.loads(ws.recv(timeout=5))
        if m["type"] in ("login", "result"):
            out.append(m)
    return out


def _http(port: int, request: bytes) -> tuple[int, dict[str, str], bytes]:
    """Send ``request`` as it is; the status, headers and body of the answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(request)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    assert data, f"no answer to {request[:30]!r}"
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), headers, body


def test_requests_that_are_no_websocket_handshake_get_an_http_error_in_one_line(app, capfd, caplog):
    """POST, PUT, HEAD, an oversized header and a plain GET of /ws: an HTTP error status with
    a one-line body (none for HEAD), and one short line on the terminal, no traceback."""
    _, srv, _ = app
    capfd.readouterr()
    caplog.set_level(logging.INFO)
    host = b"Host: 127.0.0.1\r\n"
    cases = [
        (b"POST / HTTP/1.1\r\n" + host + b"Content-Length: 2\r\n\r\n{}", 405),
        (b"PUT /ws HTTP/1.1\r\n" + host + b"\r\n", 405),
        (b"HEAD / HTTP/1.1\r\n" + host + b"\r\n", 405),
        (b"GET / HTTP/1.1\r\n" + host + b"X-Big: " + b"a" * 20000 + b"\r\n\r\n", 431),
        (b"GET /ws HTTP/1.1\r\n" + host + b"\r\n", 400),  # a browser's address bar
        (b"GET / HTTP/1.0\r\n\r\n", 400),
    ]
    for request, want in cases:
        status, headers, body = _http(srv.port, request)
        assert status == want, (request[:20], status, body)
        if request.startswith(b"HEAD"):
            assert body == b""  # (an answer to HEAD has no body)
        else:
            text = body.decode()
            assert text.endswith("\n") and text.count("\n") == 1 and len(text) < 120, text
            assert int(headers["Content-Length"]) == len(body)
        if want == 405:
            assert headers["Allow"] == "GET"
    err, t_end = "", time.monotonic() + 5  # (the server writes its line once the client left)
    while err.count("\n") < len(cases) and time.monotonic() < t_end:
        time.sleep(0.05)
        err += capfd.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line]
    assert len(lines) == len(cases), err
    assert all(line.startswith("rehab app: refused") and len(line) < 160 for line in lines)
    assert not [r for r in caplog.records if r.exc_info], [r.getMessage() for r in caplog.records]
    # the page, its files and the WebSocket still work
    assert _http(srv.port, b"GET /app.js HTTP/1.1\r\n" + host + b"\r\n")[0] == 200


def test_deeply_nested_json_is_a_bad_request_in_one_line(app, capfd):
    from websockets.sync.client import connect

    b, _, url = app
    capfd.readouterr()
    with connect(url) as ws:
        for raw in ("[" * 30000, '{"a":' * 30000):
            ws.send(raw)
            r = _recv_type(ws, "result")
            assert not r["ok"] and r["message"] == "bad request: the JSON is nested too deeply"
        ws.send(json.dumps({"cmd": "start"}))  # the page is still served
        assert "already running" in _recv_type(ws, "result")["message"]
    assert "Traceback" not in capfd.readouterr().err


def test_a_plan_as_big_as_the_plan_reader_takes_reaches_the_backend(app):
    """The largest plan text the plan reader takes, in the costliest JSON (a newline is two
    bytes there), is one message the server takes."""
    from websockets.sync.client import connect

    b, _, url = app
    with connect(url) as ws:
        ws.send(json.dumps({"cmd": "login", "pin": PIN}))
        assert _recv_type(ws, "login")["ok"] is True
        ws.send(json.dumps({"cmd": "set_plan", "text": "\n" * MAX_TEXT_FILE_BYTES}))
        r = _recv_type(ws, "result")
        assert r["ok"] and r["target"] == "plan-msg", r
    assert ("set_plan", MAX_TEXT_FILE_BYTES) in b.calls


def test_a_message_too_big_is_answered_in_one_line(app):
    """Over the limit: a result saying so, and the page stays connected and logged in; over
    websockets' own limit too: the same result before the connection closes (1009)."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    b, _, url = app
    limit = app_server.MAX_MESSAGE_BYTES
    with connect(url) as ws:
        ws.send(json.dumps({"cmd": "login", "pin": PIN}))
        assert _recv_type(ws, "login")["ok"] is True
        msg = json.dumps({"cmd": "set_plan", "text": ""})
        ws.send(msg[:-2] + "x" * (limit + 1 - len(msg)) + msg[-2:])
        r = _recv_type(ws, "result")
        assert not r["ok"] and r["target"] == "plan-msg", r
        assert r["message"].startswith(f"bad request: the message is {limit + 1} bytes, too big")
        assert "\n" not in r["message"] and str(limit) in r["message"]
        ws.send(json.dumps(PRESET))  # still connected, still unlocked
        assert _recv_type(ws, "result")["ok"] is True
        ws.send("x" * (app_server.MAX_FRAME_BYTES + 1))
        r = _recv_type(ws, "result")
        assert not r["ok"] and "too big" in r["message"], r
        with pytest.raises(ConnectionClosed) as e:
            _recv_type(ws, "result")
        assert e.value.rcvd is not None and e.value.rcvd.code == 1009
    assert not [c for c in b.calls if c[0] == "set_plan"]


def test_pins_from_many_connections_are_tried_in_turn(app, monkeypatch):
    """A wrong PIN holds up the next try on every connection: ten connections trying at once
    take as long as ten tries one after the other (with the back-off shrunk for the test)."""
    from websockets.asyncio.client import connect

    step = app_server.PIN_DELAY_S
    monkeypatch.setattr(app_server, "PIN_DELAY_S", 0.02)
    _, _, url = app
    n = 10

    async def one_try(k: int) -> dict:
        async with connect(url) as ws:
            await ws.send(json.dumps({"cmd": "login", "pin": f"{k:04d}"}))
            while (m := json.loads(await asyncio.wait_for(ws.recv(), 10)))["type"] != "login":
                pass
            return m

    async def attack() -> list[dict]:
        return await asyncio.gather(*(one_try(k) for k in range(n)))

    t0 = time.monotonic()
    replies = asyncio.run(attack())
    took = time.monotonic() - t0
    assert all(r["ok"] is False and r["message"] == "Wrong PIN." for r in replies)
    in_turn = sum(0.02 * k for k in range(1, n + 1))  # 1.1 s; at once it is 0.2 s
    assert took >= 0.9 * in_turn, f"{n} tries at once took {took:.2f} s"
    # a right PIN still opens
    from websockets.sync.client import connect as sync_connect

    with sync_connect(url) as ws:
        ws.send(json.dumps({"cmd": "login", "pin": PIN}))
        assert _recv_type(ws, "login")["ok"] is True
    # so at the real numbers (0.5 s a step, at most 5 s) every 4-digit PIN takes hours
    most = app_server.PIN_MAX_DELAY_S
    assert sum(min(step * k, most) for k in range(1, 10**4 + 1)) > 10 * 3600


def test_a_command_right_after_login_waits_for_it(app, monkeypatch):
    """Commands on one connection are handled in the order they came, a login included; a
    STOP behind a (slow) wrong PIN is still taken at once."""
    from websockets.sync.client import connect

    monkeypatch.setattr(app_server, "PIN_DELAY_S", 0.3)
    b, _, url = app
    with connect(url) as ws:
        ws.send(json.dumps({"cmd": "login", "pin": PIN}))
        ws.send(json.dumps(PRESET))
        login, result = _replies(ws, 2)
        assert login["type"] == "login" and login["ok"] is True
        assert result["type"] == "result" and result["ok"] is True, result
        assert [c[0] for c in b.calls] == ["set_preset"]
        t0 = time.monotonic()
        ws.send(json.dumps({"cmd": "login", "pin": "0000"}))  # locks again, after 0.3 s
        ws.send(json.dumps(PRESET))
        ws.send(json.dumps({"cmd": "stop"}))
        time.sleep(0.1)
        assert b.calls[-1] == ("stop",)  # (before the wrong PIN's answer)
        login, result = _replies(ws, 2)
        assert time.monotonic() - t0 >= 0.3
        assert login["type"] == "login" and login["ok"] is False
        assert not result["ok"] and "PIN" in result["message"]
        assert [c[0] for c in b.calls] == ["set_preset", "stop"]


def test_a_start_waiting_behind_a_login_is_void_after_a_stop(app, monkeypatch):
    """A Start the page sent before STOP, still waiting its turn behind a slow (wrong) PIN, is
    not run after the STOP: the page is told it was not done."""
    from websockets.sync.client import connect

    monkeypatch.setattr(app_server, "PIN_DELAY_S", 0.3)
    b, _, url = app
    with connect(url) as ws:
        ws.send(json.dumps({"cmd": "login", "pin": "0000"}))  # a mistyped PIN
        ws.send(json.dumps({"cmd": "start"}))
        ws.send(json.dumps({"cmd": "stop"}))  # then STOP
        login, result = _replies(ws, 2)
        assert login["type"] == "login" and login["ok"] is False
        assert result["ok"] is False and "STOP" in result["message"], result
    assert [c[0] for c in b.calls] == ["stop"]


def test_a_page_that_stops_reading_holds_up_no_other_page(monkeypatch):
    """The live view went to each page in turn, waiting on each: one page that stopped reading
    (a tablet asleep with its connection open) froze every other page's view for good (0
    states a second after about 40 s, in the hunt). Now nothing waits on a page: one with
    STALLED_BYTES unsent is skipped, and closed after STALLED_CLOSE_S."""
    import base64
    import os

    monkeypatch.setattr(app_server, "STALLED_BYTES", 64 * 1024, raising=False)
    monkeypatch.setattr(app_server, "STALLED_CLOSE_S", 1.5, raising=False)

    class Big(_Backend):
        def snapshot(self):
            return {"pad": "x" * 20_000}  # (a megabyte a second: buffers fill in a second)

    srv = AppServer(Big(), host="127.0.0.1", port=0, pin=PIN)
    srv.start()
    stalled = socket.socket()
    try:
        from websockets.sync.client import connect

        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stalled.connect(("127.0.0.1", srv.port))
        key = base64.b64encode(os.urandom(16)).decode()
        stalled.sendall(
            f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{srv.port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            "Sec-WebSocket-Version: 13\r\n\r\n".encode()
        )  # (and never read again)
        with connect(f"ws://127.0.0.1:{srv.port}/ws", max_size=None) as ws:
            t_end = time.monotonic() + 6.0
            late = []
            while time.monotonic() < t_end:
                m = json.loads(ws.recv(timeout=5))
                if m["type"] == "state" and time.monotonic() > t_end - 2.0:
                    late.append(m)
            assert len(late) >= 40  # (50 a second: the stalled page holds up nothing)
            assert len(srv._clients) == 1  # (the stalled one closed)
    finally:
        stalled.close()
        srv.stop()


@pytest.mark.parametrize("cmd", [[1], {"a": 1}, 3, None])
def test_a_command_name_that_is_no_text_is_a_bad_request_and_stop_still_voids_starts(app, cmd):
    """A ``cmd`` that was a list or an object raised in STOP's voiding of waiting Starts: the
    page that pressed STOP was disconnected and a Start sent before the STOP ran after it."""
    b, srv, url = app
    from websockets.sync.client import connect

    with connect(url) as ws:
        ws.send(json.dumps({"cmd": cmd}))
        r = _recv_type(ws, "result")
        assert not r["ok"] and r["message"].startswith("bad request: cmd is"), r
        ws.send(json.dumps({"cmd": "stop"}))
        ws.send(json.dumps({"cmd": "start"}))
        assert not _recv_type(ws, "result")["ok"]  # (the start, refused: the page is still on)
    assert [c[0] for c in b.calls] == ["stop", "start"]


@pytest.mark.parametrize("sent_at", ["10**400", "1" * 5000])
def test_a_stop_is_taken_whatever_its_send_time(app, sent_at):
    """A STOP whose send time was an integer too big for a float raised before it was taken
    (OverflowError), and one of 5000 digits failed to parse at all."""
    b, srv, url = app
    from websockets.sync.client import connect

    raw = '{"cmd": "stop", "sent_at": %s}' % (str(10**400) if sent_at == "10**400" else sent_at)
    with connect(url) as ws:
        ws.send(raw)
        ws.send(json.dumps({"cmd": "start"}))
        _recv_type(ws, "result")
    assert b.calls[0] == ("stop",)
