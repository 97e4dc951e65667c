"""The simulated MCU's transport at its edges (issue 16), in process: the backlog bound at and one
byte past it, partial and refused writes, the wait bounded by the next deadline and by 20 ms,
and the pty and TCP loops run in a thread against the real firmware for a few frames (one
session at a time, link loss, a replaced connection). Fast: no subprocess."""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import termios
import threading
import time
from types import SimpleNamespace

import pytest

from conformance import spec_codec as spec  # tests/ is on sys.path
import dhlearn.mcu.transport as transport
from dhlearn.config import load_robot_config
from dhlearn.mcu.firmware import Firmware, FirmwareSettings
from dhlearn.mcu.transport import TransportCounters, _send, _wait_time, open_pty, serve_pty, serve_tcp

CFG = load_robot_config("paper6r")
MAX_WAIT = 0.02  # s: the transport's longest sleep
WAIT = 2.0  # s: generous bound for a thread's answer on a loaded machine (never reached when it works)


# ----------------------------------------------------------------------------- _wait_time, _send


@pytest.mark.parametrize("deadline, now, want", [(10.0, 0.0, MAX_WAIT), (0.005, 0.0, 0.005), (1.0, 1.0, 0.0),
                                                 (1.0, 2.0, 0.0), (0.02, 0.0, MAX_WAIT), (float("inf"), 0.0, MAX_WAIT)])
def test_wait_is_the_time_to_the_deadline_bounded_by_20_ms(deadline, now, want):
    assert _wait_time(SimpleNamespace(next_deadline=lambda: deadline), now) == pytest.approx(want, abs=1e-15)


class Sink:
    def __init__(self, take=None, error=None):  # type: ignore[no-untyped-def]
        self.take, self.error, self.got, self.calls = take, error, bytearray(), 0

    def __call__(self, b: bytearray) -> int:
        self.calls += 1
        if self.error is not None:
            raise self.error
        n = len(b) if self.take is None else min(self.take, len(b))
        self.got += b[:n]
        return n


def test_reply_that_fills_the_backlog_exactly_is_kept_one_byte_more_is_dropped_whole():
    c = TransportCounters()
    out = bytearray(b"\x01" * 6)
    sink = Sink(take=0)
    _send(out, b"\x02\x00\x03\x00", sink, 10, c)
    assert bytes(out) == b"\x01" * 6 + b"\x02\x00\x03\x00" and c.frames_dropped_tx == 0
    _send(out, b"\x04\x00", sink, 11, c)  # 10 + 2 > 11: the frame is dropped, the backlog kept
    assert len(out) == 10 and c.frames_dropped_tx == 1
    _send(out, b"\x05\x00\x06\x00\x07\x00", sink, 10, c)
    assert c.frames_dropped_tx == 4 and c.bytes_out == 0


def test_what_the_peer_takes_is_counted_and_the_rest_kept_in_order():
    c = TransportCounters()
    out = bytearray()
    sink = Sink(take=3)
    _send(out, b"abcde\x00", sink, 100, c)
    assert bytes(sink.got) == b"abc" and bytes(out) == b"de\x00" and c.bytes_out == 3
    _send(out, b"", sink, 100, c)  # nothing new: the backlog still drains
    assert bytes(sink.got) == b"abcde\x00" and out == b"" and c.bytes_out == 6
    calls = sink.calls
    _send(out, b"", sink, 100, c)  # nothing at all: no write
    assert sink.calls == calls


@pytest.mark.parametrize("err", [BlockingIOError(), InterruptedError()])
def test_a_peer_that_cannot_take_anything_now_keeps_the_backlog(err):
    c = TransportCounters()
    out = bytearray()
    _send(out, b"xy\x00", Sink(error=err), 100, c)
    assert bytes(out) == b"xy\x00" and c.bytes_out == 0


def test_other_write_errors_propagate():
    with pytest.raises(BrokenPipeError):
        _send(bytearray(), b"x\x00", Sink(error=BrokenPipeError()), 100, TransportCounters())


# ----------------------------------------------------------------------------- the pty


def test_open_pty_is_raw_and_non_blocking():
    master, slave, path = open_pty()
    try:
        assert path == os.ttyname(slave) and not os.get_blocking(master)
        lflag = termios.tcgetattr(slave)[3]
        assert not lflag & (termios.ECHO | termios.ICANON)
        os.write(slave, b"\x00\n\x0a\x00")
        assert os.read(master, 16) == b"\x00\n\n\x00"  # 0x00 and 0x0A pass untouched
    finally:
        os.close(master)
        os.close(slave)


def _serve(target, *args, **kw):  # type: ignore[no-untyped-def]
    ready: list[str] = []
    stop = threading.Event()
    result: list = []
    th = threading.Thread(target=lambda: result.append(target(*args, on_ready=ready.append, should_stop=stop.is_set, **kw)),
                          daemon=True)
    th.start()
    t0 = time.monotonic()
    while not ready and time.monotonic() - t0 < WAIT:
        time.sleep(0.001)
    assert ready, "no on_ready"
    return ready[0], stop, th, result


def _read_replies(fd_or_sock, n: int) -> list:  # type: ignore[no-untyped-def]
    st = spec.Stream()
    got: list = []
    t0 = time.monotonic()
    while len(got) < n and time.monotonic() - t0 < WAIT:
        r, _, _ = select.select([fd_or_sock], [], [], 0.05)
        if r:
            data = os.read(fd_or_sock, 4096) if isinstance(fd_or_sock, int) else fd_or_sock.recv(4096)
            if not data:
                break
            got += st.feed(data)
    return got


def test_serve_pty_answers_and_counts():
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    path, stop, th, result = _serve(serve_pty, fw)
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        req = spec.frame(spec.GET_STATE, 0, b"") + spec.frame(spec.HELLO, 1, spec.p_hello(CFG.limits_hash(), 6))
        os.write(fd, req)
        got = _read_replies(fd, 2)
        assert [r.msg_type for r in got] == [spec.JOINT_STATE, spec.INFO]
    finally:
        stop.set()
        th.join(WAIT)
        os.close(fd)
    (c,) = result
    assert not th.is_alive() and c.bytes_in == len(req) and c.bytes_out > 0 and c.frames_dropped_tx == 0
    assert fw.session_open  # the pty does not end a session: it has no notion of a peer leaving


def test_serve_pty_drops_whole_frames_when_nobody_reads():
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=1000))  # a state every ms, nobody reading
    path, stop, th, result = _serve(serve_pty, fw, max_backlog=64)
    time.sleep(0.2)
    stop.set()
    th.join(WAIT)
    (c,) = result
    assert c.frames_dropped_tx > 0 and c.bytes_in == 0


# ----------------------------------------------------------------------------- TCP


def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("socket://").rsplit(":", 1)
    s = socket.create_connection((host, int(port)), timeout=WAIT)
    return s


def _until(cond, what: str) -> None:  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < WAIT, what
        time.sleep(0.002)


def test_serve_tcp_one_session_at_a_time_and_link_loss_ends_it():
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    url, stop, th, result = _serve(serve_tcp, fw, "127.0.0.1", 0)
    assert url.startswith("socket://127.0.0.1:") and not url.endswith(":0")
    a = _connect(url)
    try:
        assert a.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 0  # ours; the server's is set on its side
        a.sendall(spec.frame(spec.HELLO, 0, spec.p_hello(CFG.limits_hash(), 6)))
        (info,) = _read_replies(a, 1)
        assert info.fields["hello_ok"] == 1
        _until(lambda: fw.session_open, "session")
        # a second host while the session is open: accepted and closed at once
        b = _connect(url)
        b.settimeout(WAIT)
        assert b.recv(16) == b""
        b.close()
        a.sendall(spec.frame(spec.GET_STATE, 1, b""))
        (st,) = _read_replies(a, 1)
        assert st.msg_type == spec.JOINT_STATE and st.fields["status"] & 0x01
    finally:
        a.close()
    _until(lambda: not fw.session_open, "link loss ends the session")
    # with no session open a new connection is taken
    d = _connect(url)
    try:
        d.sendall(spec.frame(spec.GET_STATE, 0, b""))
        (st,) = _read_replies(d, 1)
        assert st.msg_type == spec.JOINT_STATE
        # and with no session open, a newer connection replaces it
        e = _connect(url)
        try:
            e.sendall(spec.frame(spec.GET_STATE, 0, b""))
            assert [r.msg_type for r in _read_replies(e, 1)] == [spec.JOINT_STATE]
            d.settimeout(WAIT)
            assert d.recv(16) == b""  # the old one was closed
        finally:
            e.close()
    finally:
        d.close()
        stop.set()
        th.join(WAIT)
    (c,) = result
    assert not th.is_alive() and c.connections == 3 and c.refused == 1 and c.bytes_in > 0 and c.bytes_out > 0


def test_serve_tcp_discards_output_while_nobody_is_connected():
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=1000))
    url, stop, th, result = _serve(serve_tcp, fw, "127.0.0.1", 0)
    time.sleep(0.05)  # ~50 states made, none sent anywhere, none kept
    a = _connect(url)
    try:
        a.sendall(spec.frame(spec.HELLO, 0, spec.p_hello(CFG.limits_hash(), 6)))
        got = _read_replies(a, 1)
        # what arrives first is fresh: a state made after the connection, or the INFO
        assert got and (got[0].msg_type == spec.INFO or got[0].fields["t_us"] >= 50_000 - 20_000)
    finally:
        a.close()
        stop.set()
        th.join(WAIT)
    (c,) = result
    assert c.frames_dropped_tx == 0


# ----------------------------------------------------------------------------- the loops' wake-ups and error paths
# The loops below run against the real firmware; what they must do is read through its counters
# (frames handled, bytes its decoder was fed, sessions ended) and through the bytes that arrive.
# Where a branch guards an error that this kernel does not produce on demand (EAGAIN after select
# said readable, EIO on a pty whose slave we hold), the call raises it once through a stub that
# fires only in the loop's thread; everything else is the real pty or socket.

SERVER = "transport-under-test"  # the loop's thread, so that a stub fires there and nowhere else
LONG = 30.0  # s: a wait that no test sits through: a loop that returns from select did so on an event
IDLE = 0.1  # s: a quiet spell in which an idle loop must not wake (a spinning one wakes thousands of times)
BURST = 600  # GET_STATE frames sent at once: ~50 kB of replies, several times what the link buffers below hold
SMALL_BUF = 4096  # bytes: SO_SNDBUF / SO_RCVBUF of a slow link (the kernel doubles it)


class Waits:
    """Stands in for the transport's ``_wait_time``: counts the loop's passes (one call each) and
    returns ``fixed`` s if given, else the real wait."""

    def __init__(self, fixed: float | None = None) -> None:
        self.calls, self.fixed = 0, fixed

    def __call__(self, fw, now: float) -> float:  # type: ignore[no-untyped-def]
        self.calls += 1
        return _wait_time(fw, now) if self.fixed is None else self.fixed


class Clock:
    """A manual clock: the firmware's time moves only when the test says so."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _serve_named(target, *args, **kw):  # type: ignore[no-untyped-def]
    """:func:`_serve` with the loop in a thread named SERVER."""
    ready: list[str] = []
    stop = threading.Event()
    result: list = []
    th = threading.Thread(target=lambda: result.append(target(*args, on_ready=ready.append, should_stop=stop.is_set, **kw)),
                          daemon=True, name=SERVER)
    th.start()
    _until(lambda: bool(ready), "no on_ready")
    return ready[0], stop, th, result


def _fail_once(monkeypatch, owner, name: str, err: BaseException) -> list:  # type: ignore[no-untyped-def]
    """Make ``owner.name`` raise ``err`` on its first call from the loop's thread; returns a list
    that holds one entry once it has."""
    real = getattr(owner, name)
    fired: list = []

    def stub(*a, **kw):  # type: ignore[no-untyped-def]
        if threading.current_thread().name == SERVER and not fired:
            fired.append(err)
            raise err
        return real(*a, **kw)

    monkeypatch.setattr(owner, name, stub)
    return fired


def _finish(stop, th, poke=None):  # type: ignore[no-untyped-def]
    stop.set()
    if poke is not None:
        poke()  # wakes a loop that sleeps LONG in select
    th.join(WAIT)
    assert not th.is_alive(), "the loop did not stop"


def _reset(s: socket.socket) -> None:
    """Close with an RST instead of a FIN (SO_LINGER 0), as a crashed or unplugged host's stack does."""
    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    s.close()


def _poke_tcp(url: str):  # type: ignore[no-untyped-def]
    def poke() -> None:
        try:
            _connect(url).close()
        except (ConnectionRefusedError, ConnectionResetError):  # the loop had woken on its own, seen the
            pass  # stop and closed its server (before or while this connection was queued)
    return poke


def _slow_server(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The server's listening socket gets a small, fixed SO_SNDBUF (its connections inherit it),
    so that a link fills with a few kB instead of the megabytes loopback's autotuning allows."""
    real = socket.create_server

    def create_server(*a, **kw):  # type: ignore[no-untyped-def]
        s = real(*a, **kw)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SMALL_BUF)
        return s

    monkeypatch.setattr(socket, "create_server", create_server)


def _slow_client(url: str) -> socket.socket:
    host, port = url.removeprefix("socket://").rsplit(":", 1)
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, SMALL_BUF)  # before connect: the window follows it
    s.settimeout(WAIT)
    s.connect((host, int(port)))
    return s


def _burst() -> bytes:
    return b"".join(spec.frame(spec.GET_STATE, i, b"") for i in range(BURST))


def test_pty_counts_every_read_and_feeds_the_firmware_nothing_while_idle(monkeypatch):
    waits = Waits()
    monkeypatch.setattr(transport, "_wait_time", waits)
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    path, stop, th, result = _serve_named(serve_pty, fw)
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        r1 = spec.frame(spec.GET_STATE, 0, b"")
        os.write(fd, r1)
        assert [r.msg_type for r in _read_replies(fd, 1)] == [spec.JOINT_STATE]
        n = waits.calls
        _until(lambda: waits.calls >= n + 3, "idle wake-ups")  # the loop timed out in select, read nothing
        r2 = spec.frame(spec.GET_STATE, 1, b"")
        os.write(fd, r2)
        assert [r.msg_type for r in _read_replies(fd, 1)] == [spec.JOINT_STATE]
    finally:
        _finish(stop, th)
        os.close(fd)
    (c,) = result
    assert c.bytes_in == len(r1) + len(r2)  # two reads, both counted
    assert fw.decoder.stats.bytes_in == len(r1) + len(r2)  # the idle passes fed it nothing


@pytest.mark.parametrize("err", [OSError(errno.EIO, "EIO"), BlockingIOError(), InterruptedError()],
                         ids=["EIO", "EAGAIN", "EINTR"])
def test_pty_read_error_after_select_is_survived_and_nothing_is_fed(monkeypatch, err):
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    fired = _fail_once(monkeypatch, os, "read", err)
    path, stop, th, result = _serve_named(serve_pty, fw)
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        req = spec.frame(spec.GET_STATE, 0, b"")
        os.write(fd, req)  # select says readable; the first read fails, the next one gets it
        assert [r.msg_type for r in _read_replies(fd, 1)] == [spec.JOINT_STATE]
        assert fired and th.is_alive()
    finally:
        _finish(stop, th)
        os.close(fd)
    (c,) = result
    assert c.bytes_in == len(req) and fw.decoder.stats.bytes_in == len(req) and fw.decoder.stats.frames_ok == 1


def test_an_idle_pty_loop_sleeps_in_select(monkeypatch):
    """Nothing to read, nothing to write: the loop does not wake (it would burn a core)."""
    waits = Waits(fixed=LONG)
    monkeypatch.setattr(transport, "_wait_time", waits)
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    path, stop, th, result = _serve_named(serve_pty, fw)
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, spec.frame(spec.GET_STATE, 0, b""))
        assert len(_read_replies(fd, 1)) == 1  # the reply is out: nothing pending
        n = waits.calls
        time.sleep(IDLE)
        assert waits.calls - n <= 1, f"{waits.calls - n} wake-ups in {IDLE} s of silence"
    finally:
        _finish(stop, th, lambda: os.write(fd, b"\x00"))  # a lone delimiter: ignored by the decoder
        os.close(fd)


def test_pty_backlog_leaves_as_soon_as_the_peer_reads(monkeypatch):
    """Replies beyond what the pty holds wait in the backlog; the loop is woken by the pty becoming
    writable (not by its timer, which here never fires) and sends them all."""
    monkeypatch.setattr(transport, "_wait_time", Waits(fixed=LONG))
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    path, stop, th, result = _serve_named(serve_pty, fw, max_backlog=1 << 20)
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        os.write(fd, _burst())
        _until(lambda: fw.counters.rx_frames == BURST, "the burst handled")
        got = _read_replies(fd, BURST)
        assert len(got) == BURST and [r.seq for r in got] == list(range(BURST))
    finally:
        _finish(stop, th, lambda: os.write(fd, b"\x00"))
        os.close(fd)
    (c,) = result
    assert c.frames_dropped_tx == 0 and c.bytes_out == BURST * len(fw.step(spec.frame(spec.GET_STATE, 0, b""), 0.0))


def test_an_idle_tcp_loop_sleeps_in_select_while_a_client_is_connected(monkeypatch):
    waits = Waits(fixed=LONG)
    monkeypatch.setattr(transport, "_wait_time", waits)
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    url, stop, th, result = _serve_named(serve_tcp, fw, "127.0.0.1", 0)
    a = _connect(url)
    try:
        a.sendall(spec.frame(spec.GET_STATE, 0, b""))
        assert len(_read_replies(a, 1)) == 1
        n = waits.calls
        time.sleep(IDLE)
        assert waits.calls - n <= 1, f"{waits.calls - n} wake-ups in {IDLE} s of silence"
    finally:
        _finish(stop, th, lambda: a.sendall(b"\x00"))
        a.close()


def test_tcp_backlog_leaves_as_soon_as_the_peer_reads(monkeypatch):
    monkeypatch.setattr(transport, "_wait_time", Waits(fixed=LONG))
    _slow_server(monkeypatch)
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    url, stop, th, result = _serve_named(serve_tcp, fw, "127.0.0.1", 0, max_backlog=1 << 20)
    a = _slow_client(url)
    try:
        a.sendall(_burst())
        _until(lambda: fw.counters.rx_frames == BURST, "the burst handled")
        got = _read_replies(a, BURST)
        assert len(got) == BURST and [r.seq for r in got] == list(range(BURST))
    finally:
        a.close()
        _finish(stop, th, _poke_tcp(url))


def test_a_tcp_peer_that_stops_reading_does_not_stall_the_firmware(monkeypatch):
    """The link is full and the backlog holds tens of kB: the loop must not block in send; the
    watchdog still ends the session when its deadline passes."""
    _slow_server(monkeypatch)
    clock = Clock()
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    url, stop, th, result = _serve_named(serve_tcp, fw, "127.0.0.1", 0, clock=clock, max_backlog=1 << 20)
    a = _slow_client(url)
    try:
        a.sendall(spec.frame(spec.HELLO, 0, spec.p_hello(CFG.limits_hash(), 6)))
        (info,) = _read_replies(a, 1)
        assert info.fields["hello_ok"] == 1 and fw.session_open
        a.sendall(_burst())  # and never read again
        _until(lambda: fw.counters.rx_frames == 1 + BURST, "the burst handled")
        clock.t = fw.watchdog_timeout + 0.001
        _until(lambda: not fw.session_open, "the watchdog ends the session while the link is full")
    finally:
        _reset(a)
        _finish(stop, th)
    assert fw.counters.sessions_ended == 1


def test_an_idle_tcp_link_still_services_the_watchdog():
    clock = Clock()
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    url, stop, th, result = _serve_named(serve_tcp, fw, "127.0.0.1", 0, clock=clock)
    a = _connect(url)
    try:
        a.sendall(spec.frame(spec.HELLO, 0, spec.p_hello(CFG.limits_hash(), 6)))
        assert len(_read_replies(a, 1)) == 1 and fw.session_open
        clock.t = fw.watchdog_timeout  # its deadline, and no byte arrives
        _until(lambda: not fw.session_open, "the watchdog ends the session of a silent host")
        assert fw.counters.sessions_ended == 1
    finally:
        a.close()
        _finish(stop, th)


def test_every_client_refused_during_a_session_is_counted():
    clock = Clock()
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    url, stop, th, result = _serve_named(serve_tcp, fw, "127.0.0.1", 0, clock=clock)
    a = _connect(url)
    try:
        a.sendall(spec.frame(spec.HELLO, 0, spec.p_hello(CFG.limits_hash(), 6)))
        assert len(_read_replies(a, 1)) == 1 and fw.session_open
        for _ in range(2):
            b = _connect(url)
            assert b.recv(16) == b""  # accepted and closed at once
            b.close()
        a.sendall(spec.frame(spec.GET_STATE, 1, b""))
        assert [r.msg_type for r in _read_replies(a, 1)] == [spec.JOINT_STATE]  # the session's host kept the link
    finally:
        a.close()
        _finish(stop, th)
    (c,) = result
    assert c.refused == 2 and c.connections == 1


def _served_after(url: str) -> None:
    """A new client is taken and answered (the loop lives on, the decoder holds no garbage)."""
    d = _connect(url)
    try:
        d.sendall(spec.frame(spec.GET_STATE, 0, b""))
        assert [r.msg_type for r in _read_replies(d, 1)] == [spec.JOINT_STATE]
    finally:
        d.close()


def test_a_client_reset_ends_its_session_and_the_next_client_is_served():
    """The host's stack resets the connection (recv raises ECONNRESET, not b"")."""
    clock = Clock()
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    url, stop, th, result = _serve_named(serve_tcp, fw, "127.0.0.1", 0, clock=clock)
    a = _connect(url)
    hello = spec.frame(spec.HELLO, 0, spec.p_hello(CFG.limits_hash(), 6))
    a.sendall(hello)
    assert len(_read_replies(a, 1)) == 1 and fw.session_open
    clock.t = 0.1
    _reset(a)
    try:
        _until(lambda: not fw.session_open, "the reset ends the session")
        assert fw.counters.sessions_ended == 1 and th.is_alive()
        _served_after(url)
    finally:
        _finish(stop, th)
    (c,) = result
    assert c.connections == 2 and c.bytes_in == len(hello) + 11 and fw.decoder.stats.bytes_in == c.bytes_in


class _ResetsItsPeer(Firmware):
    """The real firmware; while handling the bytes of one step it has the peer reset the link, so
    that the reply's send (not a recv) is what finds the peer gone."""

    victim: socket.socket | None = None

    def step(self, data: bytes, now: float) -> bytes:
        out = super().step(data, now)
        if data and self.victim is not None:
            v, self.victim = self.victim, None
            _reset(v)  # on loopback the RST is processed before close() returns
        return out


def test_a_send_to_a_vanished_peer_ends_its_session_and_the_next_client_is_served():
    clock = Clock()
    fw = _ResetsItsPeer(CFG, FirmwareSettings(state_rate_hz=0))
    url, stop, th, result = _serve_named(serve_tcp, fw, "127.0.0.1", 0, clock=clock)
    a = _connect(url)
    try:
        a.sendall(spec.frame(spec.HELLO, 0, spec.p_hello(CFG.limits_hash(), 6)))
        assert len(_read_replies(a, 1)) == 1 and fw.session_open
        clock.t = 0.1
        fw.victim = a
        a.sendall(spec.frame(spec.GET_STATE, 1, b""))  # its reply goes to a socket reset meanwhile
        _until(lambda: not fw.session_open, "the failed send ends the session")
        assert fw.victim is None and fw.counters.sessions_ended == 1 and th.is_alive()
        _served_after(url)
    finally:
        _finish(stop, th)
    (c,) = result
    assert c.connections == 2


@pytest.mark.parametrize("err", [BlockingIOError(), InterruptedError()], ids=["EAGAIN", "EINTR"])
@pytest.mark.parametrize("call", ["recv", "accept"])
def test_tcp_accept_or_recv_failing_after_select_is_survived(monkeypatch, call, err):
    """select said readable and the call found nothing (as a BSD accept does for a connection reset
    before it is taken): the pass reads nothing and the next one gets the bytes."""
    fired = _fail_once(monkeypatch, socket.socket, call, err)
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0))
    url, stop, th, result = _serve_named(serve_tcp, fw, "127.0.0.1", 0)
    a = _connect(url)
    req = spec.frame(spec.GET_STATE, 0, b"")
    try:
        a.sendall(req)
        assert [r.msg_type for r in _read_replies(a, 1)] == [spec.JOINT_STATE]
        assert fired and th.is_alive()
    finally:
        a.close()
        _finish(stop, th)
    (c,) = result
    assert c.connections == 1 and c.bytes_in == len(req) and fw.decoder.stats.bytes_in == len(req)
