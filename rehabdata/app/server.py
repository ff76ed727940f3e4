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
import http
import ipaddress
import json
import math
import mimetypes
import re
import secrets
import sys
import threading
import traceback
from importlib import resources
from typing import Any
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection, broadcast, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed, InvalidHandshake, SecurityError
from websockets.frames import OP_TEXT, CloseCode, Frame
from websockets.http11 import Request, Response

from rehabdata import rt
from rehabdata.errors import MAX_TEXT_FILE_BYTES, UserError

STATIC = resources.files("rehabdata.app") / "static"
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
SPECIALIST_COMMANDS = {"select", "set_preset", "set_plan"}
#: commands a STOP voids when they still wait their turn (sent before it, run after it)
VOIDED_BY_STOP = {"start", "resume", "select"}
#: wrong PINs a connection may send before it is refused. PINs are checked one at a time for
#: every connection together, and after a wrong one no PIN (on any connection) is checked for
#: ``PIN_DELAY_S`` times the wrong PINs sent so far on all of them, at most ``PIN_MAX_DELAY_S``:
#: opening more connections does not try PINs faster (a 4-digit PIN takes hours, not seconds)
PIN_TRIES, PIN_DELAY_S, PIN_MAX_DELAY_S = 5, 0.5, 5.0
#: the largest message the app reads from a page: a plan text as big as the plan reader takes
#: (:data:`rehabdata.errors.MAX_TEXT_FILE_BYTES`) sent as JSON (a newline or a quote is two
#: bytes there), with room for the command around it. A bigger one is answered "too big" and the
#: page stays connected; one over ``MAX_FRAME_BYTES`` (websockets' own limit: it closes the
#: connection, code 1009) is answered the same just before the close.
MAX_MESSAGE_BYTES = 2 * MAX_TEXT_FILE_BYTES + 2**16
MAX_FRAME_BYTES = 4 * MAX_MESSAGE_BYTES
#: commands of one page waiting for their turn (they run in order); one more is refused at once
MAX_WAITING = 16
#: a page that stops reading (a tablet asleep with its connection open) is sent nothing while
#: this much waits unsent for it, and is closed when that lasted STALLED_CLOSE_S: the live view
#: is sent without waiting on any page (one waited on froze every other page's)
STALLED_BYTES, STALLED_CLOSE_S = 256 * 1024, 10.0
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
    shown = repr(v)
    if len(shown) > 60:  # (a field may hold a megabyte: the answer stays one short line)
        shown = shown[:57] + "..."
    raise ValueError(f"{key} = {shown} must be {want}")


def _response(status: int, body: bytes, ctype: str, *, head: bool = False) -> Response:
    """An HTTP response; ``head``: to a HEAD request (the headers of ``body``, not the body)."""
    headers = Headers()
    headers["Content-Type"] = ctype
    headers["Content-Length"] = str(len(body))
    headers["Cache-Control"] = "no-store"
    if status >= 400:
        headers["X-Content-Type-Options"] = "nosniff"
    return Response(status, http.HTTPStatus(status).phrase, headers, b"" if head else body)


def _one_line(text: str, limit: int = 120) -> str:
    """``text`` as one short printable line (it may quote what a client sent)."""
    text = "".join(c if c.isprintable() else "?" for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _bad_request(e: BaseException) -> dict[str, Any]:
    """The one-line answer to a command the server cannot take."""
    why = "the JSON is nested too deeply" if isinstance(e, RecursionError) else str(e)
    return {"type": "result", "ok": False, "message": f"bad request: {why}"}


def _unsent(ws: Any) -> int:
    """The bytes written to ``ws`` that its peer has not taken yet (in the transport's buffer)."""
    try:
        return int(ws.transport.get_write_buffer_size())
    except Exception:  # noqa: BLE001 - (a transport gone: nothing waits)
        return 0


def _too_big(raw: str | bytes) -> int:
    """The size in bytes of a message over :data:`MAX_MESSAGE_BYTES`; 0 for one within it."""
    n = len(raw)
    if isinstance(raw, str) and n > MAX_MESSAGE_BYTES // 4:  # (up to 4 bytes a character)
        n = len(raw.encode("utf-8", "surrogatepass"))
    return n if n > MAX_MESSAGE_BYTES else 0


def _too_big_reply(size: str, target: str | None = None) -> dict[str, Any]:
    mib = MAX_TEXT_FILE_BYTES / 2**20
    text = (
        f"bad request: the message is {size}, too big: the app takes at most "
        f"{MAX_MESSAGE_BYTES} bytes (a plan of at most {mib:g} MiB)"
    )
    reply = {"type": "result", "ok": False, "message": text}
    if target:
        reply["target"] = target
    return reply


#: what the page sends first in a plan message (its answer then goes under the plan)
_STOP = re.compile(r'"cmd"\s*:\s*"stop"')
_SET_PLAN = re.compile(r'\s*\{\s*"cmd"\s*:\s*"set_plan"')


class _Connection(ServerConnection):
    """A connection that answers what websockets would drop without a word.

    - A request websockets cannot read (not GET, not HTTP/1.1, a header line over 8 KiB, a
      body) gets an HTTP error with a one-line body, where websockets closed the connection
      with no reply; each refusal is one line on the app's terminal, not a traceback.
    - A message over websockets' ``max_size`` is answered with a result saying so, just before
      websockets closes the connection (1009), where the page learnt nothing.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.first_bytes = b""  # the start of the request (its method)
        self.refusal = ""  # how the request was refused (for the app's terminal)
        self._answered = False  # the HTTP error / the too-big result is written

    def data_received(self, data: bytes) -> None:
        if self.request is None and len(self.first_bytes) < 32:
            self.first_bytes += data[: 32 - len(self.first_bytes)]
        super().data_received(data)

    def send_data(self) -> None:
        # (websockets calls this right after it failed on what came in: the request it could
        # not parse, or the frame over max_size; what it sends then is the end of the stream)
        if not self._answered:
            p = self.protocol
            if self.request is None and p.handshake_exc is not None:
                self._answered = True
                self._http_error(p.handshake_exc)
            elif p.close_sent is not None and p.close_sent.code == CloseCode.MESSAGE_TOO_BIG:
                self._answered = True
                size = f"over {MAX_FRAME_BYTES} bytes"
                text = json.dumps(_too_big_reply(size)).encode()
                self.transport.write(Frame(OP_TEXT, text).serialize(mask=False))
        super().send_data()

    def _http_error(self, exc: BaseException) -> None:
        """Answer a request websockets could not parse (``exc``, caused by why)."""
        cause = exc.__cause__
        if isinstance(cause, EOFError) and self.protocol.reader.eof:
            return  # the client left before it sent a whole request: nobody to answer
        while cause is not None and cause.__cause__ is not None:  # (the first why)
            cause = cause.__cause__
        method = self.first_bytes.split(b" ", 1)[0]
        known = re.fullmatch(rb"[A-Z]{1,20}", method) is not None
        if known and method != b"GET":
            status, body = 405, "method not allowed: this app answers GET only"
            note = method.decode()
        elif isinstance(cause, SecurityError):
            status, body = 431, "request too large: a header line over 8192 bytes or too many"
            note = str(cause)
        else:
            status, body = 400, "bad request: not an HTTP/1.1 GET request this app can read"
            note = str(cause or exc)
        r = _response(status, f"{body}\n".encode(), "text/plain", head=method == b"HEAD")
        r.headers["Connection"] = "close"
        if status == 405:
            r.headers["Allow"] = "GET"
        self.transport.write(r.serialize())
        self.refusal = f"{status} {r.reason_phrase} ({_one_line(note, 60)})"

    async def handshake(self, *args: Any, **kwargs: Any) -> None:
        try:
            await super().handshake(*args, **kwargs)
        except InvalidHandshake:
            # refused (websockets logs each as "opening handshake failed" and a traceback)
            if self.refusal:
                peer = self.remote_address
                who = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else "a client"
                sys.stderr.write(f"rehab app: refused a request from {who}: {self.refusal}\n")
            # else: the connection closed before a whole request came; nothing to say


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
        self._stalled: dict[ServerConnection, float] = {}  # (pages not reading: since when)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self.sent_states = 0
        self._pump_error = ""  # the last error of the state pump (reported once)
        self.priority_refused: str | None = None  # why the server thread kept the normal policy
        self._wrong_pins = 0  # on every connection since the last right PIN (each waits longer)
        self._pin_lock: asyncio.Lock | None = None  # one PIN check at a time, on every connection
        self._tasks: set[asyncio.Future] = set()  # each connection's command worker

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

    def _process_response(
        self, connection: ServerConnection, request: Request, response: Response
    ) -> Response | None:
        """websockets' own refusals of a WebSocket handshake (a plain GET of /ws: 426 with a
        paragraph, a missing key: 400) become a one-line answer; ours pass as they are."""
        exc = connection.protocol.handshake_exc
        if response.status_code == 101 or exc is None:
            return None
        if response.status_code in (400, 426):
            status, body = 400, "bad request: /ws is the page's WebSocket: open the app's address"
            if request.headers.get("Upgrade", "").lower() == "websocket":
                body = f"bad request: not a WebSocket handshake this app can take: {exc}"
        else:
            status, body = response.status_code, "the app could not answer: see its terminal"
        r = _response(status, f"{_one_line(body)}\n".encode(), "text/plain")
        r.headers["Connection"] = "close"
        if isinstance(connection, _Connection):
            connection.refusal = f"{status} {r.reason_phrase} ({_one_line(str(exc), 60)})"
        return r

    # --- WebSocket -----------------------------------------------------------------------
    async def _send(self, ws: ServerConnection, msg: dict[str, Any]) -> None:
        try:
            await ws.send(json.dumps(msg, allow_nan=False, default=float))
        except (ConnectionClosed, ValueError):
            pass

    async def _handler(self, ws: ServerConnection) -> None:
        """Read the page's messages. A STOP is taken here at once, whatever waits; every other
        command goes to this connection's worker (:meth:`_work`), which runs them one after the
        other in the order they came (a command after a login waits for the login)."""
        waiting: asyncio.Queue[tuple[str, dict[str, Any]] | None] = asyncio.Queue()
        client: dict[str, Any] = {
            "specialist": False, "wrong_pins": 0, "closed": False, "waiting": waiting
        }  # fmt: skip
        self._clients[ws] = client
        worker = asyncio.ensure_future(self._work(ws, client, waiting))
        self._tasks.add(worker)
        worker.add_done_callback(self._tasks.discard)
        worker.add_done_callback(lambda _: self._clients.pop(ws, None))  # (then, not before)
        try:
            await self._send(ws, {"type": "scene", **self.backend.scene()})
            trial = self.backend.current_trial()
            if trial:
                await self._send(ws, {"type": "trial", **trial})
            async for raw in ws:
                item = self._read(raw)
                if item is None:  # a STOP, taken: a Start or Continue any page sent before
                    self._void_starts()  # it (still waiting its turn) is not run after it
                    continue
                if waiting.qsize() >= MAX_WAITING:
                    text = f"busy: {MAX_WAITING} commands are waiting; wait for their answers"
                    await self._send(ws, {"type": "result", "ok": False, "message": text})
                    continue
                waiting.put_nowait(item)
        except ConnectionClosed:
            pass
        finally:
            # closing a tab never stops the session; what came before the close still runs
            client["closed"] = True
            waiting.put_nowait(None)

    def _read(self, raw: str | bytes) -> tuple[str, dict[str, Any]] | None:
        """One message from the page: None for a STOP (taken here and now), else
        ``("cmd", command)`` or ``("reply", answer)`` (to a message that is no command) for
        the worker, which sends its answers in order."""
        size = _too_big(raw)
        if size:
            head = raw[:64] if isinstance(raw, str) else raw[:64].decode("utf-8", "replace")
            target = "plan-msg" if _SET_PLAN.match(head) else None
            return "reply", _too_big_reply(f"{size} bytes", target)
        try:
            msg = json.loads(raw)
            if not isinstance(msg, dict):
                raise ValueError("a command is a JSON object")
            if msg.get("cmd") == "stop":  # first, and whatever else the message holds
                self._emergency_stop(msg)
                return None
            if not isinstance(msg.get("cmd"), str):
                raise ValueError(f"cmd is {type(msg.get('cmd')).__name__}, not a command name")
        except (ValueError, TypeError, RecursionError) as e:  # (deep nesting: RecursionError)
            if _STOP.search(raw if isinstance(raw, str) else raw.decode("utf-8", "replace")):
                self.backend.stop()  # (a STOP is taken, whatever else is wrong with it)
                return None
            return "reply", _bad_request(e)
        except Exception as e:  # noqa: BLE001 - one bad command never ends the page
            return "reply", self._failed(e)
        return "cmd", msg

    def _void_starts(self) -> None:
        """Drop the Start and Continue commands waiting in every page's queue (a STOP came
        after them), each answered as not run."""
        for client in list(self._clients.values()):
            q = client.get("waiting")
            if q is None:
                continue
            keep = []
            while not q.empty():
                item = q.get_nowait()
                cmd = item[1].get("cmd") if item is not None and item[0] == "cmd" else None
                if isinstance(cmd, str) and cmd in VOIDED_BY_STOP:
                    text = "Not done: STOP was pressed after it."
                    note = {"type": "result", "target": "feedback", "ok": False, "message": text}
                    keep.append(("reply", note))
                else:
                    keep.append(item)
            for item in keep:
                q.put_nowait(item)

    @staticmethod
    def _failed(e: Exception) -> dict[str, Any]:
        traceback.print_exc(file=sys.stderr)
        text = f"the command failed ({type(e).__name__}: {e})"
        return {"type": "result", "ok": False, "message": text}

    async def _work(
        self,
        ws: ServerConnection,
        client: dict[str, Any],
        waiting: asyncio.Queue[tuple[str, dict[str, Any]] | None],
    ) -> None:
        """Run one connection's commands in order, until its reader puts None."""
        while (item := await waiting.get()) is not None:
            kind, msg = item
            reply: dict[str, Any] | None = msg if kind == "reply" else None
            if kind == "cmd":
                try:
                    if msg.get("cmd") == "login":  # (its reply may wait: never STOP behind it)
                        if not client["closed"]:  # (nobody to unlock: no PIN tried)
                            await self._login(ws, msg)
                        continue
                    if msg.get("cmd") in SPECIALIST_COMMANDS:  # (they build plans: slow work)
                        # off this thread (real-time priority): a worker at the normal policy
                        reply = await asyncio.get_running_loop().run_in_executor(
                            None, self._command, ws, msg
                        )
                    else:
                        reply = self._command(ws, msg)
                except (ValueError, TypeError, KeyError, OverflowError, RecursionError) as e:
                    reply = _bad_request(e)
                except Exception as e:  # noqa: BLE001 - one bad command never ends the page
                    reply = self._failed(e)
            if reply:
                await self._send(ws, reply)

    def _emergency_stop(self, msg: dict[str, Any]) -> None:
        """STOP, whatever ``sent_at`` holds (the page's send time, for the latency figure)."""
        t = msg.get("sent_at")
        if isinstance(t, int) and not isinstance(t, bool) and abs(t) < 2**53:
            t = float(t)  # (an int of 400 digits is no float: math.isfinite raised first)
        if isinstance(t, float) and math.isfinite(t):
            self.backend.stop(sent_at_ms=t)
        else:
            self.backend.stop()

    async def _login(self, ws: ServerConnection, msg: dict[str, Any]) -> None:
        """The PIN check and its reply. PINs are checked one at a time on every connection
        together; a wrong one holds the next check (on any connection) and its own reply for
        a delay that grows with the wrong PINs sent on every connection (reset by a right
        one). A connection that sent :data:`PIN_TRIES` wrong ones is refused until the page
        is reloaded."""
        client = self._clients.get(ws)
        if client is None:
            return
        if client.get("wrong_pins", 0) >= PIN_TRIES:
            msg_ = "Too many wrong PINs: reload the page to try again."
            await self._send(ws, {"type": "login", "ok": False, "message": msg_})
            return
        pin = msg.get("pin", "")
        if self._pin_lock is None:
            self._pin_lock = asyncio.Lock()
        async with self._pin_lock:  # (in turn behind the other connections' PINs)
            ok = isinstance(pin, str) and hmac.compare_digest(pin.encode(), self.pin.encode())
            client["specialist"] = ok
            if ok:
                self._wrong_pins = 0
            else:
                self._wrong_pins += 1
                client["wrong_pins"] = client.get("wrong_pins", 0) + 1
                await asyncio.sleep(min(PIN_DELAY_S * self._wrong_pins, PIN_MAX_DELAY_S))
        if ok:
            await self._send(ws, {"type": "login", "ok": True, "presets": self.backend.presets()})
        else:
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
                now = asyncio.get_running_loop().time()
                reading = []
                for ws in list(self._clients):
                    if _unsent(ws) <= STALLED_BYTES:
                        reading.append(ws)
                        self._stalled.pop(ws, None)
                        continue
                    since = self._stalled.setdefault(ws, now)
                    if now - since > STALLED_CLOSE_S:
                        sys.stderr.write(
                            f"rehab app: a page read nothing for {STALLED_CLOSE_S:g} s: closed\n"
                        )
                        self._stalled.pop(ws, None)
                        ws.transport.abort()
                for p in payload:
                    broadcast(reading, p)  # (no wait: each page's own buffer, bounded above)
            await asyncio.sleep(max(0.0, period - (asyncio.get_running_loop().time() - t0)))

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        self._pin_lock = asyncio.Lock()  # (of this loop)
        try:
            server = await serve(
                self._handler,
                self.host,
                self.port,
                process_request=self._process_request,
                process_response=self._process_response,
                create_connection=_Connection,
                max_size=MAX_FRAME_BYTES,  # (MAX_MESSAGE_BYTES is checked in _read)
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
        for task in list(self._tasks):  # commands still waiting (a wrong PIN's delay)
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
