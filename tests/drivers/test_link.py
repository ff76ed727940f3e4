"""Serial link on serial_for_url: loop://, socket://, pty; errors, counters, reconnects."""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
import tty

import pytest

from rehabdata.drivers import protocol as P
from rehabdata.drivers.emulator import _PtyTransport
from rehabdata.drivers.errors import NoDeviceError, PortBusyError
from rehabdata.drivers.link import SerialLink
from rehabdata.errors import UserError


def _poll_until(link: SerialLink, n: int, timeout: float = 1.0) -> list:
    out: list = []
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        out += link.poll()
        link.wait(0.01)
    return out


def test_loop_echo_round_trip() -> None:
    link = SerialLink("loop://")
    link.open()
    msgs = [P.TorqueCommand(i, 1, 0.5 * i, -0.25) for i in range(1, 6)]
    for m in msgs:
        assert link.send(m)
    assert _poll_until(link, 5) == msgs
    assert link.stats.frames_out == 5 and link.stats.frames_in == 5
    link.close()


def test_sequence_gaps_and_drops_are_counted() -> None:
    link = SerialLink("loop://")
    link.open()
    for seq in (1, 2, 5, 6, 7, 10):
        link.send(P.State(seq=seq))
    assert len(_poll_until(link, 6)) == 6
    assert link.stats.sequence_gaps == 2
    assert link.stats.drops == 2 + 2
    assert link.stats.states == 6


def test_crc_errors_are_counted_and_link_resumes() -> None:
    link = SerialLink("loop://")
    link.open()
    body = bytes((P.MsgType.HEARTBEAT,)) + P.STRUCTS[P.MsgType.HEARTBEAT].pack(1, 2)
    crc = P.crc16(body) ^ 0x0100  # a frame whose CRC is wrong by one bit
    link.send_frame(P._cobs_encode(body + crc.to_bytes(2, "little")) + b"\x00")
    link.send_frame(b"\x13\x37garbage")  # no delimiter yet: joins the next frame's segment
    link.send_frame(b"\x00")
    link.send(P.Heartbeat(3, 4))
    assert _poll_until(link, 1) == [P.Heartbeat(3, 4)]
    assert link.stats.crc_errors == 1
    assert link.stats.bad_frames == 2


@contextlib.contextmanager
def _socket_peer(serve):
    """A ``socket://`` URL on 127.0.0.1 whose one connection ``serve(conn)`` handles in a
    thread (closed after it returns)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def run() -> None:
        c, _ = srv.accept()
        try:
            serve(c)
        finally:
            c.close()

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield f"socket://127.0.0.1:{srv.getsockname()[1]}"
    finally:
        th.join(1)
        srv.close()


def test_socket_url() -> None:
    def echo(c) -> None:
        c.sendall(c.recv(4096))
        time.sleep(0.2)

    with _socket_peer(echo) as url:
        link = SerialLink(url)
        link.open()
        link.send(P.Hello())
        assert _poll_until(link, 1) == [P.Hello()]
        link.close()


def test_a_socket_poll_takes_in_everything_that_came() -> None:
    """Over socket:// pyserial's in_waiting says 1 for "readable", not a byte count: one poll
    still takes in every frame that has come (it read one byte a poll, and a 250 Hz stream fell
    behind: 5 of 500 states received)."""
    frames = b"".join(P.encode(P.State(seq=k, board_time_us=4000 * k)) for k in range(20))
    sent = threading.Event()

    def send(c) -> None:  # (once the link is open: opening a socket:// port flushes its
        c.recv(64)  # input, and what came before that is gone, as on a serial port)
        c.sendall(frames)
        sent.set()
        time.sleep(0.5)

    with _socket_peer(send) as url:
        link = SerialLink(url)
        link.open()
        link.send(P.Hello())
        assert sent.wait(5)
        time.sleep(0.05)  # (all on the local socket by now)
        msgs = link.poll()
        assert [m.seq for m in msgs] == list(range(20))
        link.close()


def test_no_device_names_the_port(tmp_path) -> None:
    path = str(tmp_path / "ttyACM9")
    with pytest.raises(NoDeviceError) as e:
        SerialLink(path).open()
    assert path in str(e.value) and isinstance(e.value, UserError)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(NoDeviceError, match=f"127.0.0.1:{port}") as e:
        SerialLink(f"socket://127.0.0.1:{port}").open()
    assert str(e.value).count(f"127.0.0.1:{port}") == 1, e.value  # (said once, not twice)


@pytest.mark.parametrize(
    "addr", ["127.0.0.1:99999", "127.0.0.1:x", ":5", "127.0.0.1", "h:0", "h:-1"]
)
def test_a_bad_socket_address_says_what_is_wrong(addr: str) -> None:
    """(pyserial's own message for these was a piece of its format string)"""
    with pytest.raises(UserError, match=r"expected socket://HOST:PORT, PORT a number from 1"):
        SerialLink(f"socket://{addr}").open()


def test_a_socket_address_with_a_slash_or_options_is_taken() -> None:
    """(as pyserial takes it: socket://HOST:PORT/ and ?logging=... are good addresses)"""
    from rehabdata.drivers.link import _check_socket_url

    for url in ("socket://127.0.0.1:5/", "socket://localhost:5?logging=debug", "socket://[::1]:5"):
        _check_socket_url(url)


def test_busy_port_names_the_port() -> None:
    m, s = os.openpty()
    tty.setraw(m)
    path = os.ttyname(s)
    a = SerialLink(path)
    a.open()
    try:
        with pytest.raises(PortBusyError) as e:
            SerialLink(path).open()
        assert path in str(e.value) and "busy" in str(e.value)
    finally:
        a.close()
        os.close(m)
        os.close(s)


def test_pty_reconnects_after_device_comes_back(tmp_path) -> None:
    tr = _PtyTransport(str(tmp_path / "ttyEMU0"))
    tr.up()
    link = SerialLink(tr.url, reconnect_s=0.01)
    link.open()
    reconnected = []
    link.on_reconnect = lambda: reconnected.append(True)
    tr.write(P.encode(P.State(seq=1)))
    assert len(_poll_until(link, 1)) == 1
    tr.down()  # unplugged
    end = time.monotonic() + 1
    while link.connected and time.monotonic() < end:
        link.poll()
        time.sleep(0.005)
    assert not link.connected and link.stats.disconnects == 1
    for _ in range(5):  # device still absent: retries fail quietly
        assert link.poll() == []
        time.sleep(0.012)
    tr.up()  # plugged back in (a new pty behind the same path)
    end = time.monotonic() + 1
    while not link.connected and time.monotonic() < end:
        link.poll()
        time.sleep(0.005)
    assert link.connected and reconnected == [True] and link.stats.reconnects == 1
    tr.write(P.encode(P.State(seq=2)))
    assert [m.seq for m in _poll_until(link, 1)] == [2]
    assert link.send(P.Hello())
    dec, got, end = P.FrameDecoder(), [], time.monotonic() + 1
    while not got and time.monotonic() < end:  # (the pty's worker may be woken late)
        got += dec.feed(tr.read())
        time.sleep(0.005)
    assert got == [P.Hello()]
    link.close()
    tr.down()


def test_poll_is_non_blocking_and_decodes_every_state() -> None:
    """poll() on a quiet port returns at once (a blocking read would wait for bytes that never
    come: the polls run in a thread with a generous deadline), and one frame written before each
    poll comes out of it. What a poll costs is measured by ``python -m benchmarks link``."""
    m, s = os.openpty()
    tty.setraw(m)
    link = SerialLink(os.ttyname(s))
    link.open()
    n = 2000
    empty: list[list] = []
    th = threading.Thread(target=lambda: empty.extend(link.poll() for _ in range(n)), daemon=True)
    try:
        th.start()
        th.join(60.0)
        assert not th.is_alive(), "poll() blocked on a quiet port"
        assert len(empty) == n and not any(empty)
        seqs = []
        for i in range(n):
            os.write(m, P.encode(P.State(seq=i + 1)))
            seqs += [x.seq for x in link.poll()]
        if len(seqs) < n:  # a pty may split a frame across two reads: the rest comes next
            seqs += [x.seq for x in _poll_until(link, n - len(seqs))]
    finally:
        link.close()
        os.close(m)
        os.close(s)
    assert seqs == list(range(1, n + 1))


def test_a_frame_that_comes_between_the_empty_read_and_the_hang_up_check_is_kept(
    monkeypatch,
) -> None:
    """On a pty an empty read is either a quiet port or a hang-up; poll() asks select() which.
    A frame that arrives in between makes the port readable and is read by that check: it must
    come out of poll(), not be thrown away (link-test saw such states lost on a slow host)."""
    from rehabdata.drivers import link as link_mod

    m, s = os.openpty()
    tty.setraw(m)
    link = SerialLink(os.ttyname(s))
    link.open()
    real_select = link_mod.select.select
    arrived = []

    def select_after_a_frame_came(r, w, x, timeout=None):
        if not arrived:  # the first check of a quiet port: a frame lands just before it
            arrived.append(os.write(m, P.encode(P.State(seq=7))))
            time.sleep(0.01)  # let the pty move it to the slave side
        return real_select(r, w, x, timeout)

    monkeypatch.setattr(link_mod.select, "select", select_after_a_frame_came)
    try:
        got = [x.seq for x in link.poll()]
        monkeypatch.setattr(link_mod.select, "select", real_select)
        got += [x.seq for x in _poll_until(link, 1 - len(got))]
        assert arrived and got == [7]
        assert link.connected and link.stats.frames_in == 1
    finally:
        link.close()
        os.close(m)
        os.close(s)


def test_pty_write_sends_frames_whole_when_the_buffer_is_nearly_full(tmp_path) -> None:
    """A host that reads slowly fills the pty: a frame that finds room for only part of it is
    finished (as a UART sends a frame), or dropped whole; never half a frame, which would also
    spoil the next one on the wire."""
    tr = _PtyTransport(str(tmp_path / "ttyEMU0"))
    tr.up()
    tty.setraw(tr.slave)
    os.set_blocking(tr.slave, False)
    while tr.write(b"\x00" * 97):  # fill the pty with empty frames (COBS delimiters)
        pass
    got = bytearray()
    done = threading.Event()

    def slow_reader() -> None:  # takes 64 bytes a millisecond: room comes in small pieces
        while not done.is_set():
            try:
                got.extend(os.read(tr.slave, 64))
            except BlockingIOError:
                pass
            time.sleep(0.001)

    th = threading.Thread(target=slow_reader, daemon=True)
    th.start()
    sent = []
    for s in range(1, 301):  # a frame a millisecond, a little less than the reader takes
        if tr.write(P.encode(P.State(seq=s))):
            sent.append(s)
        time.sleep(0.001)
    time.sleep(0.1)
    done.set()
    th.join()
    while True:
        try:
            chunk = os.read(tr.slave, 65536)
        except BlockingIOError:
            break
        if not chunk:
            break
        got.extend(chunk)
    tr.down()
    dec = P.FrameDecoder()
    seqs = [m.seq for m in dec.feed(bytes(got)) if m.TYPE == P.MsgType.STATE]
    assert seqs == sent and dec.n_bad == 0, (dec.n_bad, len(seqs), len(sent))
    assert len(sent) > 250, len(sent)  # the reader keeps up on average: nearly all go out


def _send_with_first_write_cut(monkeypatch, keep, msgs) -> tuple[SerialLink, list, bytes]:
    """Send ``msgs`` over a pty whose first write takes only ``keep(data)`` of its bytes (a
    full output buffer); returns the link, what each send returned and the bytes that came."""
    m, s = os.openpty()
    tty.setraw(m)
    link = SerialLink(os.ttyname(s))
    link.open()
    real_write = os.write
    cut = {"n": 1}

    def write(fd: int, data: bytes) -> int:
        if fd == link._fd and cut["n"]:
            cut["n"] -= 1
            return real_write(fd, keep(data))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", write)
    try:
        sent = [link.send(x) for x in msgs]
        time.sleep(0.05)
        got = os.read(m, 4096)
    finally:
        link.close()
        os.close(m)
        os.close(s)
    return link, sent, got


def test_a_frame_written_in_part_is_not_sent_and_does_not_spoil_the_next(monkeypatch) -> None:
    """A full output buffer can take only the start of a frame: that send reports failure, and
    the next frame goes out behind a delimiter, so the board drops the torn one and decodes the
    next (without it the two would join into one bad frame)."""
    cmds = [P.TorqueCommand(i, 1, 0.1 * i, -0.2) for i in (1, 2, 3)]
    link, sent, got = _send_with_first_write_cut(monkeypatch, lambda d: d[:5], cmds)
    assert sent == [False, True, True]
    assert link.stats.write_drops == 1 and link.stats.frames_out == 2
    dec = P.FrameDecoder()
    assert [c.seq for c in dec.feed(got)] == [2, 3]
    assert dec.n_bad == 1  # the torn start, ended by the delimiter


def test_a_frame_that_lacks_only_its_delimiter_is_sent(monkeypatch) -> None:
    """The next frame's leading delimiter completes it: the board takes it, so it was sent."""
    cmds = [P.TorqueCommand(i, 1, 0.1, -0.2) for i in (1, 2)]
    link, sent, got = _send_with_first_write_cut(monkeypatch, lambda d: d[:-1], cmds)
    dec = P.FrameDecoder()
    assert sent == [True, True] and link.stats.write_drops == 0
    assert [c.seq for c in dec.feed(got)] == [1, 2] and dec.n_bad == 0
