"""The simulated MCU's transport at its edges (issue 16), in process: the backlog bound at and one
byte past it, partial and refused writes, the wait bounded by the next deadline and by 20 ms,
and the pty and TCP loops run in a thread against the real firmware for a few frames (one
session at a time, link loss, a replaced connection). Fast: no subprocess."""

from __future__ import annotations

import os
import select
import socket
import termios
import threading
import time
from types import SimpleNamespace

import pytest

from conformance import spec_codec as spec  # tests/ is on sys.path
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
