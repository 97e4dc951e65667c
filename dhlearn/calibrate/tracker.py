"""A measuring instrument on a line protocol: the simulated laser tracker that ``dhlearn mcu-sim
--true-robot`` starts beside the MCU, and the client ``dhlearn calibrate measure --device`` uses.

The instrument protocol (docs/calibration.md, section 1): ASCII lines ending in ``\\n`` (a ``\\r``
before it is ignored), one reply line per request, on a pty/serial line or a TCP port::

    ID             -> DHLEARN-TRACKER 1
    MEASURE        -> x y z                 the tool point (m) in the instrument's own frame
    MEASURE POSE   -> x y z qx qy qz qw     and the tool's orientation (unit quaternion)
    (anything else, or no reading possible) -> ERR reason

Replies ``ERR moving`` while the arm moves (a tracker cannot lock on a moving target). Numbers
are written with ``%.9e``. A real instrument behind a small adapter speaking these lines is
driven by the same client.

The simulation (:class:`TrackerServer`) runs in a thread of the MCU simulator's process: it reads
the arm's *true* joint positions from the firmware (``read_joints``) and answers with a
:class:`~dhlearn.calibrate.device.SimulatedDevice` (its own frame, Gaussian noise).
"""

from __future__ import annotations

import os
import select
import socket
import threading
from typing import Any, Callable

import numpy as np

from dhlearn.config import load_robot_config
from dhlearn.mcu.transport import open_pty

__all__ = ["start_tracker", "TrackerServer", "TrackerClient", "TrackerError", "IDENT", "REST_RAD_S", "MAX_LINE"]

IDENT = "DHLEARN-TRACKER 1"  # the reply to ID: protocol name and version
REST_RAD_S = 1e-6  # rad/s: above this joint speed the target counts as moving (ERR moving)
MAX_LINE = 256  # bytes: a longer request is answered ERR and dropped
_WAIT = 0.05  # s: longest select sleep, so that a stop request is seen promptly


class TrackerError(RuntimeError):
    """The instrument could not be reached or answered ``ERR`` / something unreadable."""


# ----------------------------------------------------------------------------- the simulated instrument


class TrackerServer:
    """The simulated instrument: answers the line protocol from ``device`` at the joints read.

    Args:
        device: a :class:`~dhlearn.calibrate.device.SimulatedDevice` (the true arm, the
            instrument's frame and noise).
        read_joints: ``() -> (q (n,) rad, qd (n,) rad/s)``: the arm's true joint state (the
            simulated firmware's ``q`` and ``qd``).
    """

    def __init__(self, device: Any, read_joints: Callable[[], tuple[np.ndarray, np.ndarray]]) -> None:
        self.device = device
        self.read_joints = read_joints
        self.requests = 0
        self.errors = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.url = ""

    # -- the protocol, independent of the transport
    def answer(self, line: str) -> str:
        """One request line (without its newline) -> one reply line (without its newline)."""
        self.requests += 1
        cmd = " ".join(line.strip().upper().split())
        if cmd == "ID":
            return IDENT
        if cmd in ("MEASURE", "MEASURE POSE"):
            q, qd = self.read_joints()
            if float(np.max(np.abs(qd))) > REST_RAD_S:
                return self._err("moving")
            m = self.device.measure(np.asarray(q, dtype=np.float64)[None], orientation=cmd == "MEASURE POSE")
            vals = list(m.p[0]) + ([] if m.quat is None else list(m.quat[0]))
            if not np.all(np.isfinite(vals)):
                return self._err("no reading")
            return " ".join(f"{v:.9e}" for v in vals)
        return self._err(f"unknown command {line.strip()[:40]!r}")

    def _err(self, why: str) -> str:
        self.errors += 1
        return f"ERR {why}"

    def _feed(self, buf: bytearray, data: bytes) -> bytes:
        """Append received bytes, answer every complete line; returns the reply bytes."""
        buf += data
        out = bytearray()
        while True:
            k = buf.find(b"\n")
            if k < 0:
                if len(buf) > MAX_LINE:
                    del buf[:]
                    out += (self._err("line too long") + "\n").encode()
                break
            raw = bytes(buf[:k]).rstrip(b"\r")
            del buf[:k + 1]
            if len(raw) > MAX_LINE:
                out += (self._err("line too long") + "\n").encode()
                continue
            if raw.strip():
                out += (self.answer(raw.decode("ascii", "replace")) + "\n").encode()
        return bytes(out)

    # -- transports
    def start_pty(self) -> str:
        """Serve on a new raw pty in a daemon thread; returns its path (also ``self.url``)."""
        master, slave, path = open_pty()
        self.url = path
        self._thread = threading.Thread(target=self._serve_pty, args=(master, slave), daemon=True, name="tracker")
        self._thread.start()
        return path

    def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> str:
        """Serve on a TCP port (0: any free one) in a daemon thread; returns ``socket://host:port``."""
        srv = socket.create_server((host, port))
        srv.setblocking(False)
        self.url = f"socket://{host}:{srv.getsockname()[1]}"
        self._thread = threading.Thread(target=self._serve_tcp, args=(srv,), daemon=True, name="tracker")
        self._thread.start()
        return self.url

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)

    def _serve_pty(self, master: int, slave: int) -> None:
        buf = bytearray()
        try:
            while not self._stop.is_set():
                r, _, _ = select.select([master], [], [], _WAIT)
                if not r:
                    continue
                try:
                    data = os.read(master, 4096)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:  # EIO: no slave side open (cannot happen while we hold it)
                    self._stop.wait(_WAIT)
                    continue
                reply = self._feed(buf, data)
                if reply:
                    os.set_blocking(master, True)  # replies are short: let the kernel take them whole
                    os.write(master, reply)
                    os.set_blocking(master, False)
        finally:
            os.close(master)
            os.close(slave)

    def _serve_tcp(self, srv: socket.socket) -> None:
        conn: socket.socket | None = None
        buf = bytearray()
        try:
            while not self._stop.is_set():
                r, _, _ = select.select([srv] + ([conn] if conn else []), [], [], _WAIT)
                if srv in r:
                    try:
                        c, _ = srv.accept()
                    except (BlockingIOError, InterruptedError):
                        c = None
                    if c is not None:  # the newest client replaces the old one
                        if conn is not None:
                            conn.close()
                        conn, buf = c, bytearray()
                if conn is not None and conn in r:
                    try:
                        data = conn.recv(4096)
                    except OSError:
                        data = b""
                    if not data:
                        conn.close()
                        conn = None
                        continue
                    reply = self._feed(buf, data)
                    if reply:
                        conn.sendall(reply)
        finally:
            if conn is not None:
                conn.close()
            srv.close()


def start_tracker(firmware: Any, config: Any, true_robot: str, *, noise_m: float, seed: int = 0,
                  tcp: bool = False) -> TrackerServer:
    """The simulated tracker of ``dhlearn mcu-sim --true-robot``: a :class:`TrackerServer` measuring
    the arm ``true_robot`` (YAML; the joints and limits of ``config``, the model the MCU runs) at
    ``firmware``'s joint positions, started on a pty (or, with ``tcp``, a loopback TCP port).
    Raises ``ValueError`` (one line) for a true arm that does not fit the MCU's config."""
    from dhlearn.calibrate.device import SimulatedDevice  # lazy: torch (its FK); mcu-sim needs none otherwise

    true = load_robot_config(true_robot)
    if true.n_joints != config.n_joints or true.lower != config.lower or true.upper != config.upper:
        raise ValueError(f"{true_robot}: the true arm must have {config.name}'s joints and limits")
    if not noise_m >= 0:
        raise ValueError(f"--device-noise must be >= 0, got {noise_m}")
    server = TrackerServer(SimulatedDevice(true, noise_m=noise_m, seed=seed), lambda: (firmware.q, firmware.qd))
    if tcp:
        server.start_tcp()
    else:
        server.start_pty()
    return server


# ----------------------------------------------------------------------------- the client


class TrackerClient:
    """The host side of the instrument protocol over pyserial: a serial device, a pty path or
    ``socket://host:port``.

    Args:
        url: where the instrument is.
        timeout: seconds to wait for each reply line.
    """

    def __init__(self, url: str, timeout: float = 2.0) -> None:
        import serial  # pyserial (as the MCU client): imported here so parsing replies needs none

        self.url = url
        try:
            self._ser = serial.serial_for_url(url, timeout=timeout, write_timeout=timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            raise TrackerError(f"instrument {url}: cannot open: {e}") from e
        self._ser.reset_input_buffer()
        ident = self.request("ID")
        if ident != IDENT:
            self.close()
            raise TrackerError(f"instrument {url}: answered {ident!r} to ID, expected {IDENT!r}")

    def __enter__(self) -> "TrackerClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._ser.close()

    def request(self, line: str) -> str:
        """Send one request line, return the reply line (stripped); raises :class:`TrackerError`
        on a timeout or an ``ERR`` reply."""
        self._ser.write((line + "\n").encode("ascii"))
        raw = self._ser.readline()
        if not raw.endswith(b"\n"):
            raise TrackerError(f"instrument {self.url}: no answer to {line!r} within {self._ser.timeout} s")
        reply = raw.decode("ascii", "replace").strip()
        if reply.startswith("ERR"):
            raise TrackerError(f"instrument {self.url}: {line}: {reply[3:].strip() or 'error'}")
        return reply

    def read(self, orientation: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """One reading: -> (p (3,) m, quat (4,) ``qx qy qz qw`` or None), the instrument's frame."""
        cmd = "MEASURE POSE" if orientation else "MEASURE"
        reply = self.request(cmd)
        try:
            vals = np.array([float(v) for v in reply.split()], dtype=np.float64)
        except ValueError:
            vals = np.array([])
        if vals.shape != (7 if orientation else 3,) or not np.all(np.isfinite(vals)):
            raise TrackerError(f"instrument {self.url}: {cmd}: unreadable reply {reply[:60]!r}")
        return (vals[:3], vals[3:]) if orientation else (vals, None)
