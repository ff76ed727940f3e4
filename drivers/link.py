"""Serial link to the board on pyserial's ``serial_for_url``.

Works on a real port (``/dev/ttyACM0``), a pseudo-terminal path, ``socket://HOST:PORT`` and
``loop://``; also on in-process ports registered with :func:`register_url` (the firmware
emulator's direct transport, ``emu://N``). Reads never block. The link frames and unframes
messages (:mod:`rehabdata.drivers.protocol`), counts CRC errors, dropped state reports and
sequence gaps, measures round-trip time from heartbeat echoes, and reopens the port when the
device disappears and comes back.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import serial

from rehabdata.drivers import protocol as P
from rehabdata.drivers.clock import WALL, Clock
from rehabdata.drivers.errors import LinkError, NoDeviceError, PortBusyError
from rehabdata.errors import UserError

_REGISTRY: dict[str, Callable[[], Any]] = {}
_T_STATE = P.T_STATE
_T_HEARTBEAT_ECHO = P.T_HEARTBEAT_ECHO


class PortPermissionError(LinkError, UserError):
    """The port exists but this user may not open it."""


def register_url(url: str, opener: Callable[[], Any] | None) -> None:
    """Make ``url`` open an in-process serial-like port (``None`` unregisters it)."""
    if opener is None:
        _REGISTRY.pop(url, None)
    else:
        _REGISTRY[url] = opener


def _check_socket_url(url: str) -> None:
    """A ``socket://HOST:PORT`` address pyserial can open (its own message for a bad port is
    a fragment of its format string); read as pyserial reads it, with ``urlsplit``."""
    parts = urllib.parse.urlsplit(url)
    try:
        port = parts.port
    except ValueError:  # (not a number, or out of range)
        port = None
    if not (parts.hostname and port):
        raise UserError(
            f"bad address {url}: expected socket://HOST:PORT, PORT a number from 1 to 65535"
        )


def open_port(url: str, baudrate: int = 1_000_000, exclusive: bool = True) -> Any:
    """Open ``url`` non-blocking; errors name the port and say what is wrong."""
    if url in _REGISTRY:
        try:
            return _REGISTRY[url]()
        except OSError as e:
            raise NoDeviceError(f"no device at {url}: {e}", url) from None
    if url.startswith("socket://"):
        _check_socket_url(url)
    kw: dict[str, Any] = {"baudrate": baudrate, "timeout": 0}
    if "://" not in url:  # a device path: written with os.write, non-blocking
        kw["exclusive"] = exclusive
        kw["write_timeout"] = 0
    try:
        return serial.serial_for_url(url, **kw)
    except (serial.SerialException, OSError, ValueError) as e:
        code = getattr(e, "errno", None)
        text = str(e)
        if code in (errno.EAGAIN, errno.EBUSY) or "lock" in text.lower():
            raise PortBusyError(
                f"port {url} is busy: another program holds it (close it and retry)", url
            ) from None
        if code == errno.EACCES or "Permission denied" in text:
            raise PortPermissionError(
                f"permission denied opening {url} (add your user to the dialout group)", url
            ) from None
        text = text.removeprefix(f"Could not open port {url}: ")  # (pyserial's prefix)
        raise NoDeviceError(
            f"no device at {url}: {text.split(': ', 1)[-1] if code else text}", url
        ) from None


@dataclass
class LinkStats:
    """Counters of one link, across reconnects."""

    bytes_in: int = 0
    bytes_out: int = 0
    frames_in: int = 0
    frames_out: int = 0
    states: int = 0
    crc_errors: int = 0
    bad_frames: int = 0
    drops: int = 0
    sequence_gaps: int = 0
    write_drops: int = 0
    disconnects: int = 0
    reconnects: int = 0
    rtt_ms: float = float("nan")
    rtt_ms_max: float = 0.0
    rtt_samples: int = 0
    rtt_ms_sum: float = 0.0

    @property
    def rtt_ms_mean(self) -> float:
        return self.rtt_ms_sum / self.rtt_samples if self.rtt_samples else float("nan")

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "rtt_ms_sum"}
        d["rtt_ms_mean"] = self.rtt_ms_mean
        return d


class SerialLink:
    """Framed, non-blocking, self-reconnecting link.

    ``poll()`` returns the messages received since the last call (never blocks); ``send(msg)``
    and ``send_frame(bytes)`` write one frame and return False if the link is down.
    While disconnected, ``poll()`` retries opening every ``reconnect_s`` and calls
    ``on_reconnect()`` once the port is back.
    """

    def __init__(
        self,
        url: str,
        *,
        baudrate: int = 1_000_000,
        exclusive: bool = True,
        reconnect_s: float = 0.05,
        clock: Clock = WALL,
    ) -> None:
        self.url = url
        self.baudrate = baudrate
        self.exclusive = exclusive
        self.reconnect_ns = int(reconnect_s * 1e9)
        self.clock = clock
        self.decoder = P.FrameDecoder()
        self.stats = LinkStats()
        self.on_reconnect: Callable[[], None] | None = None
        self.on_disconnect: Callable[[str], None] | None = None
        self.disconnect_reason = ""
        self._port: Any = None
        self._fd: int | None = None
        self._wait_fd: Any = None
        self._next_try = 0
        self._last_seq: int | None = None
        self._hb_seq = 0
        self._ever_open = False
        self._torn = False  # a frame went out in part: the next starts with a delimiter

    # -- port handling -------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._port is not None

    def open(self) -> None:
        """Open the port now; raises NoDeviceError / PortBusyError naming the port."""
        port = open_port(self.url, self.baudrate, self.exclusive)
        self._attach(port)

    def _attach(self, port: Any) -> None:
        self._port = port
        fd = getattr(port, "fd", None)
        self._fd = fd if isinstance(fd, int) and not self.url.startswith("loop://") else None
        sock = getattr(port, "_socket", None)
        if sock is not None:
            try:  # one small frame per tick: do not let Nagle hold it back
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass
        self._wait_fd = fd if self._fd is not None else sock
        self.decoder.reset()
        self._last_seq = None
        if self._ever_open:
            self.stats.reconnects += 1
        self._ever_open = True

    def close(self) -> None:
        port, self._port, self._fd = self._port, None, None
        if port is not None:
            try:
                port.close()
            except Exception:  # noqa: BLE001 - closing a vanished device
                pass

    def _lost(self, reason: str) -> None:
        if self._port is None:
            return
        self.close()
        self.stats.disconnects += 1
        self.disconnect_reason = reason
        self._next_try = time.monotonic_ns()  # reopening is about a real device: wall time
        if self.on_disconnect is not None:
            self.on_disconnect(reason)

    def _try_reopen(self) -> bool:
        now = time.monotonic_ns()
        if now < self._next_try:
            return False
        self._next_try = now + self.reconnect_ns
        try:
            port = open_port(self.url, self.baudrate, self.exclusive)
        except LinkError:
            return False
        self._attach(port)
        if self.on_reconnect is not None:
            self.on_reconnect()
        return True

    # -- reading -------------------------------------------------------------------------
    def _read(self) -> bytes:
        fd = self._fd
        if fd is not None:
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:
                return b""
            except OSError as e:
                self._lost(f"read failed: {e}")
                return b""
            if not data:  # VMIN=0: no data, or a hang-up (then select says readable)
                try:
                    if select.select([fd], [], [], 0)[0]:
                        # readable: a hang-up reads b"", bytes that came meanwhile are kept
                        data = os.read(fd, 65536)
                        if not data:
                            self._lost("device closed (hang-up)")
                except BlockingIOError:
                    pass
                except OSError:
                    self._lost("device closed (hang-up)")
            return data
        try:
            n = self._port.in_waiting
            # (a socket:// port says 1 for "readable", not a byte count: read what has come,
            # up to a large size; reads do not block, timeout 0)
            return self._port.read(max(n, 65536)) if n else b""
        except (serial.SerialException, OSError) as e:
            self._lost(f"read failed: {e}")
            return b""

    def poll(self) -> list[Any]:
        """Messages received since the last call. Non-blocking; reconnects when due."""
        if self._port is None and not self._try_reopen():
            return []
        data = self._read()
        if not data:
            return []
        st = self.stats
        st.bytes_in += len(data)
        dec = self.decoder
        bad0 = dec.n_bad
        msgs = dec.feed(data)
        st.bad_frames += dec.n_bad - bad0
        st.crc_errors = dec.stats.crc_errors
        st.frames_in += len(msgs)
        for m in msgs:
            t = m.TYPE
            if t == _T_STATE:
                self._count_seq(m.seq)
            elif t == _T_HEARTBEAT_ECHO:
                rtt = (self.clock.now_ns() // 1000 - m.host_time_us) / 1000.0
                if 0 <= rtt < 60_000:
                    st.rtt_ms = rtt
                    st.rtt_samples += 1
                    st.rtt_ms_sum += rtt
                    if rtt > st.rtt_ms_max:
                        st.rtt_ms_max = rtt
        return msgs

    def _count_seq(self, seq: int) -> None:
        st = self.stats
        st.states += 1
        last = self._last_seq
        self._last_seq = seq
        if last is None:
            return
        if (last - seq) & 0xFFFFFFFF < 100_000:  # a state older than the last, come late: it
            self._last_seq = last  # was counted as lost when the gap it left was seen
            if st.drops:
                st.drops -= 1
            return
        gap = (seq - last - 1) & 0xFFFFFFFF
        if gap == 0:
            return
        st.sequence_gaps += 1
        if gap < 100_000:  # a larger jump is a board reset, not lost frames
            st.drops += gap

    def forget_sequence(self) -> None:
        """The next state starts a new sequence (after a board reset)."""
        self._last_seq = None

    def wait(self, timeout_s: float) -> bool:
        """Block until bytes may be readable or ``timeout_s`` passes (for lock-step loops)."""
        port = self._port
        if port is None:
            time.sleep(min(timeout_s, 0.005))
            return False
        w = getattr(port, "wait_readable", None)
        if w is not None:
            return bool(w(timeout_s))
        if self._wait_fd is not None:
            try:
                r, _, _ = select.select([self._wait_fd], [], [], timeout_s)
                return bool(r)
            except (OSError, ValueError):
                return False
        time.sleep(min(timeout_s, 0.0005))
        return True

    # -- writing -------------------------------------------------------------------------
    def send_frame(self, data: bytes) -> bool:
        """Write one encoded frame; False if the link is down or the write would block.

        A frame only partly written is not sent (False, counted in ``write_drops``): its
        start is on the wire without its delimiter, so the next frame goes out behind a lone
        delimiter, which ends the torn one as a bad frame for the board to drop instead of
        joining it to the next and losing both. A frame that lacks only its delimiter is sent
        (that leading delimiter completes it).
        """
        lead = 1 if self._torn else 0
        if lead:
            data = P.DELIMITER + data
        torn = False  # (after this write)
        fd = self._fd
        if fd is not None:
            try:
                n = os.write(fd, data)
            except BlockingIOError:
                self.stats.write_drops += 1
                return False
            except OSError as e:
                self._lost(f"write failed: {e}")
                return False
            if n == len(data) - 1:
                # all but the delimiter: the next frame's leading one ends it, and the board
                # takes it then (one frame late, but whole)
                torn = True
            elif n != len(data):  # torn unless nothing of this frame went out
                self._torn = n != lead
                self.stats.write_drops += 1
                return False
        else:
            port = self._port
            if port is None:
                return False
            try:
                port.write(data)
            except serial.SerialTimeoutException:  # some of it may be out: end it next time
                self._torn = True
                self.stats.write_drops += 1
                return False
            except (serial.SerialException, OSError) as e:
                self._lost(f"write failed: {e}")
                return False
        self._torn = torn
        self.stats.bytes_out += len(data)
        self.stats.frames_out += 1
        return True

    def send(self, msg: Any) -> bool:
        return self.send_frame(P.encode(msg))

    def heartbeat(self) -> bool:
        """Send a heartbeat stamped with the host clock (the echo gives the RTT)."""
        self._hb_seq = (self._hb_seq + 1) & 0xFFFFFFFF
        return self.send(P.Heartbeat(self._hb_seq, self.clock.now_ns() // 1000))
