"""The edges of the simulated MCU: a pty or a TCP port, and the clock.

:func:`serve_pty` and :func:`serve_tcp` run one loop: wait (``select``) for bytes or for the
firmware's next deadline, call ``firmware.step(bytes, clock())``, write what it returns. The
loop never busy-waits, so a reply leaves within one ``step`` of the command's arrival.

Output is buffered up to ``max_backlog`` bytes; when the peer does not read (nobody has the pty
open, or a slow socket), newer frames are dropped whole rather than blocking the firmware. The
host sees them as sequence gaps.
"""

from __future__ import annotations

import os
import select
import socket
import time
import tty
from dataclasses import dataclass
from typing import Callable

from dhlearn.mcu.firmware import Firmware

__all__ = ["TransportCounters", "open_pty", "serve_pty", "serve_tcp"]

_MAX_WAIT = 0.02  # s: longest sleep, so that a stop request is seen promptly
_BACKLOG = 2048  # bytes of output kept for a peer that is not reading (about 25 states)


@dataclass
class TransportCounters:
    bytes_in: int = 0
    bytes_out: int = 0
    frames_dropped_tx: int = 0  # replies dropped because the peer was not reading
    connections: int = 0
    refused: int = 0  # TCP connections refused because a session was open


def open_pty() -> tuple[int, int, str]:
    """Open a pty pair in raw mode; returns ``(master_fd, slave_fd, slave_path)``.

    The slave is made raw at once (no echo, no line discipline: 0x00 and 0x0A pass untouched),
    and the simulator keeps it open so that the master never sees a hang-up between clients.
    """
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def _wait_time(fw: Firmware, now: float) -> float:
    return min(max(fw.next_deadline() - now, 0.0), _MAX_WAIT)


def _send(out: bytearray, reply: bytes, write: Callable[[bytearray], int], max_backlog: int,
          counters: "TransportCounters") -> None:
    """Queue the firmware's reply behind what the peer has not read yet, then write what the
    non-blocking ``write`` takes. A reply that would push the backlog past ``max_backlog`` is
    dropped whole (and its frames counted), so a peer that stops reading never gets stale states.
    Other ``OSError`` s from ``write`` propagate: the caller decides what a broken link means."""
    if reply:
        if len(out) + len(reply) <= max_backlog:
            out += reply
        else:
            counters.frames_dropped_tx += reply.count(0)
    if out:
        try:
            n = write(out)
            counters.bytes_out += n
            del out[:n]
        except (BlockingIOError, InterruptedError):
            pass


def serve_pty(
    fw: Firmware, *, on_ready: Callable[[str], None], should_stop: Callable[[], bool],
    clock: Callable[[], float] = time.monotonic, max_backlog: int = _BACKLOG,
) -> TransportCounters:
    """Run ``fw`` on a new pty until ``should_stop()``; ``on_ready(slave_path)`` is called once
    the pty exists."""
    master, slave, path = open_pty()
    counters = TransportCounters()
    out = bytearray()
    on_ready(path)
    try:
        while not should_stop():
            r, w, _ = select.select([master], [master] if out else [], [], _wait_time(fw, clock()))
            data = b""
            if r:
                try:
                    data = os.read(master, 65536)
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:  # EIO: no slave side (cannot happen while we hold it); idle
                    time.sleep(_MAX_WAIT)
                counters.bytes_in += len(data)
            reply = fw.step(data, clock())
            _send(out, reply, lambda b: os.write(master, b), max_backlog, counters)
    finally:
        os.close(master)
        os.close(slave)
    return counters


def serve_tcp(
    fw: Firmware, host: str, port: int, *, on_ready: Callable[[str], None],
    should_stop: Callable[[], bool], clock: Callable[[], float] = time.monotonic,
    max_backlog: int = _BACKLOG,
) -> TransportCounters:
    """Run ``fw`` behind a TCP server on ``host:port`` (0: any free port) until
    ``should_stop()``; ``on_ready("socket://host:port")`` gives the URL for the client.

    One session at a time: while the firmware has a session open, a new connection is accepted
    and closed at once (counted in ``refused``); with no session open it replaces the old
    connection. When the connected peer goes away the firmware is told (``fw.link_lost``), which
    ends its session and holds the arm. While no client is connected the firmware keeps running
    and its output is discarded."""
    srv = socket.create_server((host, port))
    srv.setblocking(False)
    counters = TransportCounters()
    conn: socket.socket | None = None
    out = bytearray()
    on_ready(f"socket://{host}:{srv.getsockname()[1]}")
    try:
        while not should_stop():
            rlist: list[socket.socket] = [srv] + ([conn] if conn else [])
            wlist = [conn] if conn and out else []
            r, w, _ = select.select(rlist, wlist, [], _wait_time(fw, clock()))
            data = b""
            if srv in r:
                try:
                    c, _ = srv.accept()
                except (BlockingIOError, InterruptedError):
                    c = None
                if c is not None and fw.session_open and conn is not None:
                    c.close()  # one session at a time: the live session's host keeps the link
                    counters.refused += 1
                    c = None
                if c is not None:
                    if conn is not None:
                        conn.close()
                    conn = c
                    conn.setblocking(False)
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    out.clear()
                    counters.connections += 1
            if conn is not None and conn in r:
                try:
                    data = conn.recv(65536)
                    if not data:
                        conn.close()
                        conn = None
                        fw.link_lost(clock())
                except (BlockingIOError, InterruptedError):
                    data = b""
                except OSError:
                    conn.close()
                    conn, data = None, b""
                    fw.link_lost(clock())
                counters.bytes_in += len(data)
            reply = fw.step(data, clock())
            if conn is None:
                continue
            try:
                _send(out, reply, conn.send, max_backlog, counters)
            except OSError:  # the peer went away (reset, broken pipe): wait for the next one
                conn.close()
                conn = None
                fw.link_lost(clock())
    finally:
        if conn is not None:
            conn.close()
        srv.close()
    return counters
