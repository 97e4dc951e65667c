"""The conformance harness: MCU implementations, raw links and a host written from the spec.

An implementation is a small class registered with :func:`register`: it starts an MCU that
speaks protocol v2 for ``configs/robots/paper6r.yaml`` (optionally with a signing key), gives
its port (a pty path, or ``socket://host:port``), can restart it (a reboot), and stops it in
``stop()``. The fixture ``mcu`` is parametrized over every registered implementation and always
calls ``stop()`` in a ``finally``.

Today: ``sim-pty`` and ``sim-tcp`` (``dhlearn mcu-sim`` on a pty and on TCP). To add another one
(e.g. the C firmware under QEMU), drop a module ``tests/conformance/impl_<name>.py`` that defines a
subclass of :class:`McuImpl` decorated with ``@register("<name>")``; this conftest imports every
``impl_*.py`` beside it. ``DHLEARN_MCU_IMPLS=sim-pty,qemu`` restricts the run to some of them.

The suite's own encoder is :mod:`spec_codec` (written from docs/protocol.md; it does not import
``dhlearn.protocol``).

The session watchdog: an implementation starts with the schema's ``test_watchdog_periods``
(``mcu-sim --watchdog-periods``, the firmware's ``make WATCHDOG=test``) unless it is given
``watchdog_periods``; the suite's watchdog tests ask for the shipping ``watchdog_periods``
(fixture ``mcu_shipping``). So no other test depends on a loaded host, or a starved MCU process,
answering within 250 ms. Both numbers are read from ``dhlearn/protocol/schema.yaml``.
"""

from __future__ import annotations

import importlib
import os
import select
import socket
import subprocess
import sys
import threading
import time
import tty
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE))  # spec_codec, fuzz

import spec_codec as spec  # noqa: E402

START_TIMEOUT = 30.0  # s: a cold Python (or QEMU) start on a shared machine
REPLY_TIMEOUT = 3.0  # s: an answer the spec says comes at once (QEMU on a loaded 2-core host: over 1 s seen); waits end when it comes
HEARTBEAT_S = 0.05  # s: keepalive period, a fifth of paper6r's shipping 250 ms session watchdog
IMPLEMENTATIONS: dict[str, type["McuImpl"]] = {}


def register(name: str) -> Callable[[type["McuImpl"]], type["McuImpl"]]:
    def deco(cls: type["McuImpl"]) -> type["McuImpl"]:
        cls.name = name
        IMPLEMENTATIONS[name] = cls
        return cls

    return deco


# ----------------------------------------------------------------------------- links


class Link:
    """A raw byte link to the MCU (no dhlearn code): write bytes, read replies as spec frames."""

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def read(self, timeout: float) -> bytes:
        """Whatever arrives within ``timeout`` s (b"" if nothing); raises EOFError if closed."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def fileno(self) -> int:
        raise NotImplementedError


class PtyLink(Link):
    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                select.select([], [self.fd], [], 0.1)
                continue
            view = view[n:]

    def read(self, timeout: float) -> bytes:
        r, _, _ = select.select([self.fd], [], [], timeout)
        if not r:
            return b""
        try:
            return os.read(self.fd, 65536)
        except BlockingIOError:
            return b""
        except OSError as e:
            raise EOFError(str(e)) from None

    def close(self) -> None:
        if self.fd >= 0:  # idempotent: a second close must not hit a reused fd number
            os.close(self.fd)
            self.fd = -1

    def fileno(self) -> int:
        return self.fd


class TcpLink(Link):
    def __init__(self, url: str) -> None:
        host, port = url.removeprefix("socket://").rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)), timeout=START_TIMEOUT)
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def write(self, data: bytes) -> None:
        self.sock.setblocking(True)
        try:
            self.sock.sendall(data)
        except OSError as e:  # reset or broken pipe: the MCU closed the connection
            raise EOFError(str(e)) from None
        finally:
            self.sock.setblocking(False)

    def read(self, timeout: float) -> bytes:
        r, _, _ = select.select([self.sock], [], [], timeout)
        if not r:
            return b""
        try:
            data = self.sock.recv(65536)
        except BlockingIOError:
            return b""
        except OSError as e:
            raise EOFError(str(e)) from None
        if not data:
            raise EOFError("the MCU closed the connection")
        return data

    def close(self) -> None:
        self.sock.close()

    def fileno(self) -> int:
        return self.sock.fileno()


def open_link(port: str) -> Link:
    return TcpLink(port) if port.startswith("socket://") else PtyLink(port)


# ----------------------------------------------------------------------------- implementations


def _yaml(path: Path) -> dict:
    import yaml

    return yaml.safe_load(path.read_text())


_FIRMWARE = _yaml(ROOT / "dhlearn" / "protocol" / "schema.yaml")["firmware"]
SHIPPING_WATCHDOG_PERIODS = int(_FIRMWARE["watchdog_periods"])  # as shipped (the watchdog's own tests)
TEST_WATCHDOG_PERIODS = int(_FIRMWARE["test_watchdog_periods"])  # a test build (every other test)
CONTROL_PERIOD_S = 1.0 / float(_yaml(ROOT / "configs" / "robots" / "paper6r.yaml")["control"]["rate_hz"])


class McuImpl:
    """One MCU implementation under test. Subclasses set ``transport`` and implement
    :meth:`start` / :meth:`stop`; the port is in ``self.port`` once started. ``watchdog_periods``:
    the session watchdog to start it with (default: the test build's, see the module doc)."""

    name = "?"
    transport = "pty"  # or "tcp": the one-session-at-a-time test differs
    servo_period_s = 0.001

    def __init__(self, tmp_path: Path, key_file: Path | None = None, watchdog_periods: int | None = None) -> None:
        self.tmp_path, self.key_file = tmp_path, key_file
        self.watchdog_periods = TEST_WATCHDOG_PERIODS if watchdog_periods is None else int(watchdog_periods)
        self.port = ""

    @property
    def watchdog_s(self) -> float:
        """The session watchdog it was started with (s): paper6r's control periods."""
        return self.watchdog_periods * CONTROL_PERIOD_S

    def start(self) -> str:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def restart(self) -> str:
        """Power-cycle the MCU (RAM state lost); returns the (possibly new) port."""
        self.stop()
        return self.start()

    def connect(self) -> Link:
        return open_link(self.port)


class _Sim(McuImpl):
    args: tuple[str, ...] = ()

    def __init__(self, tmp_path: Path, key_file: Path | None = None, watchdog_periods: int | None = None) -> None:
        super().__init__(tmp_path, key_file, watchdog_periods)
        self.proc: subprocess.Popen | None = None

    def start(self) -> str:
        cmd = [sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet", *self.args,
               "--watchdog-periods", str(self.watchdog_periods)]
        if self.key_file is not None:
            cmd += ["--key", str(self.key_file)]
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        r, _, _ = select.select([self.proc.stdout], [], [], START_TIMEOUT)
        if not r:
            self.stop()
            pytest.fail(f"{self.name}: mcu-sim printed no port within {START_TIMEOUT} s")
        self.port = self.proc.stdout.readline().strip()  # type: ignore[union-attr]
        if not self.port:
            err = self.proc.stderr.read() if self.proc.stderr else ""  # type: ignore[union-attr]
            self.stop()
            pytest.fail(f"{self.name}: mcu-sim failed to start: {err}")
        return self.port

    def stop(self) -> None:
        p, self.proc = self.proc, None
        if p is None:
            return
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        for f in (p.stdout, p.stderr):
            if f is not None:
                f.close()


@register("sim-pty")
class SimPty(_Sim):
    transport = "pty"
    args = ("--pty",)


@register("sim-tcp")
class SimTcp(_Sim):
    transport = "tcp"
    args = ("--tcp", "0")


def load_implementations() -> dict[str, type[McuImpl]]:
    """Import every ``impl_*.py`` beside this file (each registers its implementations)."""
    for mod in sorted(HERE.glob("impl_*.py")):
        importlib.import_module(mod.stem)
    return IMPLEMENTATIONS


# ----------------------------------------------------------------------------- a host from the spec


def paper6r_limits_hash() -> int:
    """The limits hash as docs/protocol.md defines it, from the robot YAML (no dhlearn import)."""
    import hashlib
    import struct

    import yaml

    cfg = yaml.safe_load((ROOT / "configs" / "robots" / "paper6r.yaml").read_text())
    vals = [float(len(cfg["joints"]))]
    for j in cfg["joints"]:
        vals += [float(j["lower"]), float(j["upper"]), float(j["velocity"])]
    return int.from_bytes(hashlib.sha256(struct.pack(f"<{len(vals)}d", *vals)).digest()[:4], "little")


def paper6r_limits() -> tuple[list[float], list[float], list[float]]:
    import yaml

    cfg = yaml.safe_load((ROOT / "configs" / "robots" / "paper6r.yaml").read_text())
    return ([float(j["lower"]) for j in cfg["joints"]], [float(j["upper"]) for j in cfg["joints"]],
            [float(j["velocity"]) for j in cfg["joints"]])


class SpecHost:
    """A host written from the spec: frames by :mod:`spec_codec`, replies parsed the same way."""

    _ts = int(time.time() * 1e5)  # shared by every SpecHost: signed timestamps keep increasing

    def __init__(self, link: Link, key: bytes | None = None) -> None:
        self.link, self.key = link, key
        self.stream = spec.Stream()
        self.seq = 0
        self.session = 0
        self.counter = 0
        self.replies: list[spec.Reply] = []
        self.sent: list[bytes] = []
        # held while a frame takes its seq (and counter) and is written, so that a keepalive
        # thread's HEARTBEAT never lands between a command's seq and its frame
        self._lock = threading.RLock()

    @contextmanager
    def keepalive(self, period: float = HEARTBEAT_S):
        """HEARTBEATs in the open session every ``period`` s from a thread, for tests that are not
        about the watchdog: on a loaded host two commands of a test may be more than the 250 ms
        watchdog apart, and its NO_SESSION would hide what the test checks."""
        stop = threading.Event()

        def beat() -> None:
            while not stop.wait(period):
                with self._lock:
                    if self.session:
                        self.write(self.frame(spec.HEARTBEAT, self.tag()))

        t = threading.Thread(target=beat, name="spec-host-keepalive", daemon=True)
        t.start()
        try:
            yield self
        finally:
            stop.set()
            t.join()

    def frame(self, msg_type: int, payload: bytes = b"", **kw) -> bytes:  # type: ignore[no-untyped-def]
        if self.key is not None and "key" not in kw:
            SpecHost._ts += 1
            kw = {"key": self.key, "timestamp": SpecHost._ts, **kw}
        f = spec.frame(msg_type, self.seq, payload, **kw)
        self.seq = (self.seq + 1) & 0xFFFF
        return f

    def write(self, data: bytes) -> None:
        with self._lock:
            self.sent.append(data)
            self.link.write(data)

    def pump(self, timeout: float) -> list[spec.Reply]:
        new = self.stream.feed(self.link.read(timeout))
        self.replies += new
        return new

    def wait(self, pred: Callable[[spec.Reply], bool], timeout: float = REPLY_TIMEOUT) -> spec.Reply | None:
        deadline = time.monotonic() + timeout
        while True:
            for k, r in enumerate(self.replies):
                if pred(r):
                    del self.replies[: k + 1]
                    return r
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.pump(min(left, 0.05))

    def answer(self, data: bytes, seq: int, timeout: float = REPLY_TIMEOUT) -> spec.Reply | None:
        """Write a frame and wait for the ACK / NACK / INFO / JOINT_STATE that answers it."""
        with self._lock:
            self.replies.clear()
            self.write(data)
        return self._wait_answer(seq, timeout)

    def _wait_answer(self, seq: int, timeout: float = REPLY_TIMEOUT) -> spec.Reply | None:
        def is_answer(r: spec.Reply) -> bool:
            if r.msg_type in (spec.ACK, spec.NACK):
                return r.fields.get("seq") == seq
            return r.msg_type == spec.INFO
        return self.wait(is_answer, timeout)

    def _send_own(self, msg_type: int, payload: bytes) -> int:
        """Frame and write under the lock (seq and counter in writing order); returns the seq."""
        with self._lock:
            seq = self.seq
            self.replies.clear()
            self.write(self.frame(msg_type, payload))
        return seq

    def tag(self) -> bytes:
        self.counter += 1
        return spec.p_session(self.session, self.counter)

    def hello(self, limits_hash: int | None = None, n_joints: int = 6) -> dict:
        h = paper6r_limits_hash() if limits_hash is None else limits_hash
        r = self._wait_answer(self._send_own(spec.HELLO, spec.p_hello(h, n_joints)))
        assert r is not None and r.msg_type == spec.INFO, f"no INFO answering HELLO: {r}"
        if r.fields["hello_ok"]:
            with self._lock:  # a keepalive must not tag a frame with the new id and an old counter
                self.session, self.counter = r.fields["session_id"], 0
        return r.fields

    def command(self, msg_type: int, extra: bytes = b"") -> spec.Reply | None:
        with self._lock:  # the counter (tag), the seq and the write in one go
            seq = self._send_own(msg_type, self.tag() + extra)
        return self._wait_answer(seq)

    def command_as(self, session: int, msg_type: int, extra: bytes = b"") -> spec.Reply | None:
        """A command tagged with another ``session`` id (and the next counter), while
        :attr:`session` (and a keepalive) stays on the real one."""
        with self._lock:
            self.counter += 1
            seq = self._send_own(msg_type, spec.p_session(session, self.counter) + extra)
        return self._wait_answer(seq)

    def targets(self, q, flags: int = 0) -> spec.Reply | None:  # type: ignore[no-untyped-def]
        """SET_JOINT_TARGETS; returns the NACK, or the JOINT_STATE echoing its counter."""
        with self._lock:
            seq = self.seq
            self.replies.clear()
            payload = spec.p_targets(self.session, self.counter + 1, q, flags)
            self.counter += 1
            c = self.counter
            self.write(self.frame(spec.SET_JOINT_TARGETS, payload))
        # the reply has last_rx_seq == seq; a stream frame sent before the MCU read this one may
        # echo the same (stale) counter and must not be taken for it
        return self.wait(lambda r: (r.msg_type == spec.NACK and r.fields.get("seq") == seq)
                         or (r.msg_type == spec.JOINT_STATE and r.fields.get("last_target_counter") == c
                             and r.fields.get("last_rx_seq") == seq))

    def state(self) -> dict:
        with self._lock:
            self.replies.clear()
            self.write(self.frame(spec.GET_STATE))
        r = self.wait(lambda r: r.msg_type == spec.JOINT_STATE and "positions" in r.fields)
        assert r is not None, "no JOINT_STATE answering GET_STATE"
        return r.fields

    def enable(self) -> None:
        r = self.command(spec.ENABLE)
        assert r is not None and r.msg_type == spec.ACK and r.fields["state"] == spec.ENABLED, r


def nack_code(r: spec.Reply | None) -> int | None:
    return r.fields["code"] if r is not None and r.msg_type == spec.NACK else None
