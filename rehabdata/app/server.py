"""The session app's web server: static front end + one WebSocket, on 127.0.0.1 by default.

The server never touches the control loop. It reads the live state from a *backend* (the
recorder side of a running session, see :mod:`rehabdata.app.backend`) at ``rate_hz`` (30-60 Hz)
and pushes it to every open page; commands from the page go back to the backend, which passes
them to the control process through the shared control block.

A LAN address is opt-in (``host != 127.0.0.1``) and then every request must carry the one-time
token printed at start-up (``?token=...``). The specialist commands need the PIN from config.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import math
import mimetypes
import secrets
import sys
import threading
import traceback
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from rehabdata import rt
from rehabdata.errors import UserError

STATIC = resources.files("rehabdata.app") / "static"
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
SPECIALIST_COMMANDS = {"select", "set_preset", "set_plan"}
#: wrong PINs a connection may send before it is refused; each one waits a little longer
#: (``PIN_DELAY_S`` times the wrong PINs sent so far on any connection, at most 5 s)
PIN_TRIES, PIN_DELAY_S = 5, 0.5
#: the real-time priority of the server's thread, where the OS allows it: STOP comes in there,
#: and must not wait behind the browser's drawing or the recorder. Below the simulated board's
#: (40) and the control loop's (50); what the thread starts gets the normal policy.
SERVER_PRIORITY = 20


class AppError(UserError):
    """The app cannot start (port in use, bad host)."""


def _field(msg: dict[str, Any], key: str, kind: str, default: Any = None) -> Any:
    """``msg[key]`` if it is of ``kind`` ("int", "number" or "str"; a bool is neither number);
    ``default`` when absent and a default is given; else ValueError naming the field."""
    if key not in msg and default is not None:
        return default
    v = msg.get(key)
    if kind == "str" and isinstance(v, str):
        return v
    if kind in ("int", "number") and isinstance(v, int | float) and not isinstance(v, bool):
        if kind == "number" and math.isfinite(v):
            return float(v)
        if kind == "int" and (isinstance(v, int) or (math.isfinite(v) and v == int(v))):
            return int(v)
    want = {"int": "a whole number", "number": "a finite number", "str": "text"}[kind]
    raise ValueError(f"{key} = {v!r} must be {want}")


def _response(status: int, body: bytes, ctype: str) -> Response:
    headers = Headers()
    headers["Content-Type"] = ctype
    headers["Content-Length"] = str(len(body))
    headers["Cache-Control"] = "no-store"
    reason = {200: "OK", 403: "Forbidden", 404: "Not Found"}.get(status, "OK")
    return Response(status, reason, headers, body)


class AppServer:
    """Serve the app for one backend. ``start()`` runs it in a background thread."""

    def __init__(
        self,
        backend: Any,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        pin: str = "2468",
        rate_hz: float = 50.0,
        token: str | None = None,
    ) -> None:
        if not 30.0 <= rate_hz <= 60.0:
            raise AppError(f"app state rate {rate_hz} Hz must be in [30, 60]")
        self.backend = backend
        self.host = host
        self.port = port
        self.pin = str(pin)
        self.rate_hz = rate_hz
        self.local = host in LOCAL_HOSTS
        self.token = (
            token if token is not None else ("" if self.local else secrets.token_urlsafe(16))
        )
        self._clients: dict[ServerConnection, dict[str, Any]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.sent_states = 0
        self._pump_error = ""  # the last error of the state pump (reported once)
        self.priority_refused: str | None = None  # why the server thread kept the normal policy
        self._wrong_pins = 0  # on every connection since the last right PIN (each waits longer)
        self._tasks: set[asyncio.Future] = set()  # login replies under way

    # --- HTTP ----------------------------------------------------------------------------
    def _authorised(self, path: str) -> bool:
        if not self.token:
            return True
        given = parse_qs(urlsplit(path).query).get("token", [""])[0]
        return hmac.compare_digest(given.encode(), self.token.encode())

    def _origin_ok(self, request: Request) -> bool:
        """A browser sends the page's origin with the WebSocket handshake: only a page this
        server served may drive the robot (not a page of another site open in the same
        browser). The origin must be the address the browser connected to (``Host``), and
        that address this server's own: its host, a local name, or (listening on every
        address) an IP address, never a name another site's DNS could point here. Programs
        that send no Origin (tests, scripts on this computer) pass."""
        origins = request.headers.get_all("Origin")
        if not origins:
            return True
        origin = origins[0]
        hosts = request.headers.get_all("Host")
        if len(origins) != 1 or len(hosts) != 1 or origin != f"http://{hosts[0]}":
            return False
        name = urlsplit(origin).hostname or ""
        if self.host in ("0.0.0.0", "::", ""):
            try:
                ipaddress.ip_address(name)
                return True
            except ValueError:
                return name == "localhost"
        return name in {self.host.strip("[]"), *LOCAL_HOSTS}

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        name = url.path.lstrip("/") or "index.html"
        if name == "ws":
            if not self._authorised(request.path):
                return _response(403, b"forbidden: token required", "text/plain")
            if not self._origin_ok(request):
                return _response(403, b"forbidden: a page of another site", "text/plain")
            return None  # continue with the WebSocket handshake
        if name == "index.html" and not self._authorised(request.path):
            return _response(
                403, b"forbidden: open the address printed with its token", "text/plain"
            )
        if "/" in name or name.startswith("."):
            return _response(404, b"not found", "text/plain")
        f = STATIC / name
        if not f.is_file():
            return _response(404, b"not found", "text/plain")
        ctype = mimetypes.guess_type(name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith("javascript"):
            ctype += "; charset=utf-8"
        return _response(200, f.read_bytes(), ctype)

    # --- WebSocket -----------------------------------------------------------------------
    async def _send(self, ws: ServerConnection, msg: dict[str, Any]) -> None:
        try:
            await ws.send(json.dumps(msg, allow_nan=False, default=float))
        except (ConnectionClosed, ValueError):
            pass

    async def _handler(self, ws: ServerConnection) -> None:
        self._clients[ws] = {"specialist": False}
        try:
            await self._send(ws, {"type": "scene", **self.backend.scene()})
            trial = self.backend.current_trial()
            if trial:
                await self._send(ws, {"type": "trial", **trial})
            async for raw in ws:
                try:
                    msg = json.loads(raw)
                    if not isinstance(msg, dict):
                        raise ValueError("a command is a JSON object")
                    if msg.get("cmd") == "stop":  # first, and whatever else the message holds
                        self._emergency_stop(msg)
                        continue
                    if msg.get("cmd") == "login":  # (its reply may wait: never STOP behind it)
                        task = asyncio.ensure_future(self._login(ws, msg))
                        self._tasks.add(task)
                        task.add_done_callback(self._tasks.discard)
                        continue
                    if msg.get("cmd") in SPECIALIST_COMMANDS:  # (they build plans: slow work)
                        # off this thread (real-time priority): a worker at the normal policy
                        reply = await asyncio.get_running_loop().run_in_executor(
                            None, self._command, ws, msg
                        )
                    else:
                        reply = self._command(ws, msg)
                except (ValueError, TypeError, KeyError, OverflowError) as e:
                    reply = {"type": "result", "ok": False, "message": f"bad request: {e}"}
                except Exception as e:  # noqa: BLE001 - one bad command never ends the page
                    traceback.print_exc(file=sys.stderr)
                    reply = {
                        "type": "result",
                        "ok": False,
                        "message": f"the command failed ({type(e).__name__}: {e})",
                    }
                if reply:
                    await self._send(ws, reply)
        except ConnectionClosed:
            pass
        finally:
            # closing a tab never stops the session
            self._clients.pop(ws, None)

    def _emergency_stop(self, msg: dict[str, Any]) -> None:
        """STOP, whatever ``sent_at`` holds (the page's send time, for the latency figure)."""
        t = msg.get("sent_at")
        if isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t):
            self.backend.stop(sent_at_ms=float(t))
        else:
            self.backend.stop()

    async def _login(self, ws: ServerConnection, msg: dict[str, Any]) -> None:
        """The PIN check and its reply. A wrong PIN is answered after a delay that grows with
        the wrong PINs sent on every connection (reset by a right one); a connection that sent
        :data:`PIN_TRIES` wrong ones is refused until the page is reloaded."""
        client = self._clients.get(ws)
        if client is None:
            return
        if client.get("wrong_pins", 0) >= PIN_TRIES:
            msg_ = "Too many wrong PINs: reload the page to try again."
            await self._send(ws, {"type": "login", "ok": False, "message": msg_})
            return
        pin = msg.get("pin", "")
        ok = isinstance(pin, str) and hmac.compare_digest(pin.encode(), self.pin.encode())
        client["specialist"] = ok
        if ok:
            self._wrong_pins = 0
            await self._send(ws, {"type": "login", "ok": True, "presets": self.backend.presets()})
            return
        self._wrong_pins += 1
        client["wrong_pins"] = client.get("wrong_pins", 0) + 1
        await asyncio.sleep(min(PIN_DELAY_S * self._wrong_pins, 5.0))
        await self._send(ws, {"type": "login", "ok": False, "message": "Wrong PIN."})

    def _command(self, ws: ServerConnection, msg: dict[str, Any]) -> dict[str, Any] | None:
        cmd = msg.get("cmd")
        b = self.backend
        if cmd in ("start", "pause", "resume"):
            ok, text = getattr(b, cmd)()
            if ok:
                return None
            return {"type": "result", "target": "feedback", "ok": False, "message": text}
        if cmd in SPECIALIST_COMMANDS:
            if not self._clients[ws]["specialist"]:
                return {"type": "result", "ok": False, "message": "Unlock with the PIN first."}
            if cmd == "set_preset":
                ok, text = b.set_preset(
                    _field(msg, "exercise", "str"),
                    _field(msg, "level", "int"),
                    _field(msg, "stiffness", "number"),
                    _field(msg, "damping", "number"),
                    _field(msg, "who", "str", "specialist"),
                )
                return {
                    "type": "result",
                    "target": "imp-msg",
                    "ok": ok,
                    "message": text,
                    "presets": b.presets(),
                }
            if cmd == "select":
                ok, text = b.select(
                    _field(msg, "exercise", "str"),
                    _field(msg, "level", "int"),
                    _field(msg, "seconds", "number", 60.0),
                )
                return {"type": "result", "target": "choose-msg", "ok": ok, "message": text}
            if cmd == "set_plan":
                ok, text = b.set_plan(_field(msg, "text", "str"))
                return {"type": "result", "target": "plan-msg", "ok": ok, "message": text}
        return {"type": "result", "ok": False, "message": f"unknown command {cmd!r}"}

    async def _pump(self) -> None:
        period = 1.0 / self.rate_hz
        while True:
            t0 = asyncio.get_running_loop().time()
            messages = self.backend.drain_messages()
            try:
                state = self.backend.snapshot()
            except Exception as e:  # noqa: BLE001 - one bad tick must not freeze every page
                key = f"{type(e).__name__}: {e}"
                if key != self._pump_error:
                    self._pump_error = key
                    sys.stderr.write("rehab app: the state update failed:\n")
                    traceback.print_exc(file=sys.stderr)
                state = None
            if self._clients:
                payload = []
                for m in messages:
                    payload.append(json.dumps(m, allow_nan=False, default=float))
                if state is not None:
                    payload.append(
                        json.dumps({"type": "state", **state}, allow_nan=False, default=float)
                    )
                    self.sent_states += 1
                for ws in list(self._clients):
                    for p in payload:
                        try:
                            await ws.send(p)
                        except ConnectionClosed:
                            break
            await asyncio.sleep(max(0.0, period - (asyncio.get_running_loop().time() - t0)))

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        try:
            server = await serve(
                self._handler,
                self.host,
                self.port,
                process_request=self._process_request,
                max_size=2**16,
                compression=None,  # small messages, 50 a second: deflate costs more than it saves
            )
        except OSError as e:
            self._error = AppError(f"cannot listen on {self.host}:{self.port}: {e.strerror}")
            self._ready.set()
            return
        self.port = server.sockets[0].getsockname()[1]
        self._ready.set()
        pump = asyncio.create_task(self._pump())
        await self._stop.wait()
        pump.cancel()
        for task in list(self._tasks):  # login replies still waiting
            task.cancel()
        server.close()
        await server.wait_closed()

    # --- life cycle ----------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        q = f"?token={self.token}" if self.token else ""
        return f"http://{host}:{self.port}/{q}"

    def start(self) -> str:
        """Start in a background thread; returns the URL (with the token when needed)."""

        def run() -> None:
            try:
                if getattr(self.backend, "wants_realtime", False):  # (a test's stub: no)
                    self.priority_refused = rt.thread_fifo(SERVER_PRIORITY)
                self._loop = asyncio.new_event_loop()
                self._loop.run_until_complete(self._main())
            except BaseException as e:  # noqa: BLE001 - start() raises it, never waits 10 s
                if not self._ready.is_set():
                    self._error = e
                    self._ready.set()
                raise

        self._thread = threading.Thread(target=run, name="rehab-app", daemon=True)
        self._thread.start()
        self._ready.wait(10)
        if self._error:
            raise self._error
        return self.url

    def stop(self) -> None:
        if self._loop and self._stop:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread:
            self._thread.join(5)
