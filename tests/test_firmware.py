"""The C firmware (firmware/): built with one command, its core tested on the host under ASan +
UBSan, and the image run under QEMU mps2-an386.

- ``make -C firmware O=<tmp> all host`` builds the Cortex-M4F image (flash/RAM reported) and
  the host programs; the tests only write into temporary folders.
- host: the C unit tests (COBS, CRC check value, the spec's worked examples byte for byte,
  decoder bounds, actuator, SHA-256/HMAC test vectors), the shared vectors of
  tests/vectors/protocol_v2.json through the C decoder and the generated C pack/unpack, and a
  fuzz of 1,000,000 random and structure-aware frames with a live session (0 applied by the
  attacker, no sanitizer report);
- QEMU: the firmware image boots, opens a session, moves at the velocity limit, trips its
  session watchdog at 250 ms on its own clock, e-stops on a foreign-version frame; and
  ``dhlearn mcu-sim --firmware qemu`` prints a pty, answers there and stops QEMU on SIGINT and
  when it is killed.

The QEMU tests need gcc-arm-none-eabi and qemu-system-arm (scripts/setup.sh installs them); they
are skipped, with that reason, only where those are absent. Budget: about 30 s.
"""

from __future__ import annotations

import json
import math
import os
import re
import select
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conformance import spec_codec as spec
from dhlearn.config import load_robot_config
from dhlearn.protocol._generated import TEST_WATCHDOG_PERIODS, WATCHDOG_PERIODS

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"
VECTORS = json.loads((ROOT / "tests" / "vectors" / "protocol_v2.json").read_text())
CFG = load_robot_config("paper6r")
FUZZ_FRAMES = 1_000_000  # the figure; about 5 s under the sanitizers
F32 = 1e-6  # rad: float32 on the MCU and on the wire
WATCHDOG_S = 0.250  # paper6r: 5 control periods of 50 ms
SERVO_S = 1e-3
STREAM_S = 0.01  # the 100 Hz state stream: the resolution of "when did the fault show up"
QEMU_START_TIMEOUT = 30.0  # s: QEMU start and the first answered ping on a loaded machine

HAVE_ARM = shutil.which("arm-none-eabi-gcc") is not None
HAVE_QEMU = shutil.which("qemu-system-arm") is not None
needs_arm = pytest.mark.skipif(not HAVE_ARM, reason="gcc-arm-none-eabi not installed (bash scripts/setup.sh none)")
needs_qemu = pytest.mark.skipif(not (HAVE_ARM and HAVE_QEMU),
                                reason="gcc-arm-none-eabi or qemu-system-arm not installed (bash scripts/setup.sh none)")


def _make(out: Path, *targets: str) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "-C", str(FIRMWARE), f"O={out}", *targets], capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def host_build(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fw_host")
    r = _make(out, "host")
    assert r.returncode == 0, r.stdout + r.stderr
    return out / "host"


@pytest.fixture(scope="module")
def arm_build(tmp_path_factory) -> tuple[Path, str]:
    if not HAVE_ARM:
        pytest.skip("gcc-arm-none-eabi not installed (bash scripts/setup.sh none)")
    out = tmp_path_factory.mktemp("fw_arm")
    r = _make(out, "all")
    assert r.returncode == 0, r.stdout + r.stderr
    return out / "mps2_an386" / "dhl_fw.elf", r.stdout


class Driver:
    """The host build of the core on stdin/stdout (firmware/host/dhl_driver.c)."""

    def __init__(self, exe: Path, seed: int = 1) -> None:
        self.p = subprocess.Popen([str(exe), str(seed)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def cmd(self, line: str) -> str:
        assert self.p.stdin is not None and self.p.stdout is not None
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        return self.p.stdout.readline().strip()

    def step(self, t_us: int, data: bytes = b"") -> list[spec.Reply]:
        out = self.cmd(f"T {t_us} {data.hex() or '-'}")
        assert out.startswith("O "), out
        return spec.Stream().feed(b"" if out == "O -" else bytes.fromhex(out[2:]))

    def state(self) -> dict:
        f = self.cmd("Q").split()
        assert f[0] == "S", f
        keys = ("state", "faults", "targets_applied", "applied", "rx_dropped", "session")
        d = dict(zip(keys, map(int, f[1:7])))
        d["q"] = [float(v) for v in f[7:]]
        return d

    def close(self) -> None:
        assert self.p.stdin is not None
        self.p.stdin.close()
        rc = self.p.wait(timeout=10)
        assert rc == 0, f"driver exited {rc} (a sanitizer report?)"


# ----------------------------------------------------------------------------- build


@needs_arm
def test_firmware_builds_with_one_command_and_reports_its_size(arm_build):
    elf, log = arm_build
    assert elf.is_file()
    m = re.search(r"flash (\d+) B \(text\+data\), RAM (\d+) B", log)
    assert m, log
    flash, ram = int(m.group(1)), int(m.group(2))
    # an STM32F405 has 1 MiB of flash and 192 KiB of RAM; the firmware should fit the smallest F4
    assert 1000 < flash < 64 * 1024 and 1000 < ram < 64 * 1024, (flash, ram)
    # a Cortex-M4F image with the FPU used (hard-float ABI), no heap
    info = subprocess.run(["arm-none-eabi-readelf", "-A", str(elf)], capture_output=True, text=True).stdout
    assert "VFPv4" in info or "FPv4" in info, info
    syms = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True).stdout
    assert not re.search(r"\b(malloc|_sbrk|free)\b", syms), "no dynamic allocation"


# ----------------------------------------------------------------------------- host build


def test_host_unit_tests_under_sanitizers(host_build):
    r = subprocess.run([str(host_build / "dhl_test")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and ", 0 failures" in r.stdout, r.stdout + r.stderr
    assert int(r.stdout.split()[-4]) > 1000  # it ran its checks


def test_host_boot_after_a_restart_latches_restart_until_clear(host_build):
    """app/boot.c through the host board stub (firmware/host/dhl_boot_test.c): RCC_CSR values
    from RM0090; a watchdog or software reset boots FAULT with RESTART latched (ENABLE, targets,
    gripper, goal refused FAULT_LATCHED; a session and its watchdog end leave it; CLEAR clears),
    a power-on, brown-out or QEMU (0) boot is DISABLED with no fault."""
    r = subprocess.run([str(host_build / "dhl_boot_test")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and ", 0 failures" in r.stdout, r.stdout + r.stderr
    assert int(r.stdout.split()[-4]) > 200  # it ran its checks
    assert "runtime error" not in r.stderr and "AddressSanitizer" not in r.stderr


def test_shared_vectors_through_the_c_decoder_and_generated_pack(host_build):
    key = VECTORS["test_key_hex"]
    d = Driver(host_build / "dhl_driver")
    try:
        for v in VECTORS["frames"]:
            out = d.cmd(f"V {key} {v['wire_hex']}").split()
            assert out[:2] == ["V", "1"], (v["name"], out)
            version, msg_type, seq, layout_ok, signed, mac_ok, body, rewire, repacked = out[2:]
            assert (int(version), int(msg_type), int(seq)) == (v["version"], v["msg_type"], v["seq"]), v["name"]
            assert body == v["body_hex"] and rewire == v["wire_hex"], v["name"]  # COBS both ways, byte for byte
            assert layout_ok == "1" and signed == str(int(v["signed"])), v["name"]
            b = bytes.fromhex(v["body_hex"])
            payload = b[5:5 + b[4]]
            assert repacked == (payload.hex() or "-"), v["name"]  # generated C unpack then pack: same bytes
            if v["signed"]:
                assert mac_ok == "1", v["name"]
                bad = bytearray(b)
                bad[5] ^= 1  # a payload bit flipped, CRC fixed: the MAC must fail
                bad[-4:] = struct.pack("<I", __import__("zlib").crc32(bytes(bad[:-4])))
                assert d.cmd(f"V {key} {spec.wire(bytes(bad)).hex()}").split()[7] == "0", v["name"]
    finally:
        d.close()


@pytest.mark.parametrize("v", VECTORS["raw_frames"], ids=lambda v: v["name"])
def test_raw_vectors_behave_as_the_spec_says(host_build, v):
    d = Driver(host_build / "dhl_driver")
    try:
        d.step(0)
        replies = d.step(1000, bytes.fromhex(v["wire_hex"]))
        st = d.state()
        if v["expect"] == "estop":
            assert st["state"] == spec.ESTOP_STATE and st["faults"] & spec.FAULT_ESTOP
            assert [r.msg_type for r in replies] == [spec.ACK]
        elif v["expect"] == "nack_version_mismatch":
            assert [(r.msg_type, r.fields["code"], r.fields["detail"]) for r in replies] == [(spec.NACK, spec.VERSION_MISMATCH, 2)]
            assert st["session"] == 0 and st["state"] == spec.DISABLED
        elif v["expect"] == "drop":
            assert replies == [] and st["rx_dropped"] == 1
        else:
            pytest.fail(f"unknown expectation {v['expect']!r}")
    finally:
        d.close()


def _codes(replies: list) -> list[int]:
    """The NACK codes among replies (the state stream may come with them)."""
    return [r.fields["code"] for r in replies if r.msg_type == spec.NACK]


def _session(d: Driver, t: int) -> int:
    (info,) = [r for r in d.step(t, spec.frame(spec.HELLO, 0, spec.p_hello(CFG.limits_hash(), CFG.n_joints)))
               if r.msg_type == spec.INFO]
    assert info.fields["hello_ok"] == 1 and info.fields["session_id"] != 0
    return info.fields["session_id"]


def test_host_core_session_motion_and_watchdog(host_build):
    """The state machine on an exact clock: targets move at v_max (float32), the watchdog holds
    at its deadline, replays of the session's own frames and other sessions' are refused."""
    d = Driver(host_build / "dhl_driver")
    try:
        t = 1000
        d.step(t)
        sid = _session(d, t)
        assert _codes(d.step(t, spec.frame(spec.ENABLE, 1, spec.p_session(sid + 1, 1)))) == [spec.BAD_SESSION]
        (ack,) = d.step(t, spec.frame(spec.ENABLE, 2, spec.p_session(sid, 1)))
        assert ack.msg_type == spec.ACK and ack.fields["state"] == spec.ENABLED
        home = np.asarray(CFG.home)
        goal = home + np.array([1.0, 0, 0, 0, 0, -1.5])  # still moving when the watchdog trips
        tgt = spec.frame(spec.SET_JOINT_TARGETS, 3, spec.p_targets(sid, 2, goal))
        (js,) = d.step(t, tgt)
        assert js.msg_type == spec.JOINT_STATE and js.fields["last_target_counter"] == 2
        t += 100_000  # 100 servo ticks
        d.step(t)
        q = np.asarray(d.state()["q"])
        vmax = np.asarray(CFG.velocity)
        expect = home + np.clip(goal - home, -vmax * 0.1, vmax * 0.1)
        assert np.max(np.abs(q - expect)) < F32
        # the same frame again (a replay within the session) is stale and moves nothing
        assert _codes(d.step(t, tgt)) == [spec.STALE_COUNTER]
        # the watchdog: nothing for 250 ms after the last feed -> FAULT, held where the arm was at the deadline
        t_last = t
        assert d.step(t_last, spec.frame(spec.HEARTBEAT, 4, spec.p_session(sid, 3))) == []
        d.step(t_last + 249_000)
        assert d.state()["state"] == spec.ENABLED
        d.step(t_last + 400_000)
        st = d.state()
        assert st["state"] == spec.FAULT and st["faults"] & spec.FAULT_WATCHDOG and st["session"] == 0
        held = home + np.clip(goal - home, -vmax * 0.35, vmax * 0.35)  # 100 ms + 250 ms of motion
        assert np.max(np.abs(np.asarray(st["q"]) - held)) < F32
        # the whole recorded session, written back after the fault: nothing applies
        n_applied = st["targets_applied"]
        for seq, frame in enumerate([spec.frame(spec.CLEAR, 5, spec.p_session(sid, 4)), tgt,
                                     spec.frame(spec.ENABLE, 6, spec.p_session(sid, 5))]):
            assert _codes(d.step(t_last + 500_000 + seq, frame)) == [spec.NO_SESSION]
        assert d.state()["targets_applied"] == n_applied and d.state()["state"] == spec.FAULT
    finally:
        d.close()


def test_fuzz_a_million_frames_applies_nothing_outside_the_session(host_build):
    """firmware/host/dhl_fuzz.c under ASan + UBSan: the figures below are from its summary line."""
    r = subprocess.run([str(host_build / "dhl_fuzz"), str(FUZZ_FRAMES), "2026"], capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    m = re.search(r"fuzz: (\d+) attacker frames .*?(\d+) reached the state machine.*?, (\d+) violations.*?"
                  r"(\d+) targets applied", r.stdout)
    assert m, r.stdout
    frames, reached, violations, legit = map(int, m.groups())
    assert frames == FUZZ_FRAMES and violations == 0
    assert reached > FUZZ_FRAMES // 2  # structure-aware: most frames pass the CRC and reach the session checks
    assert legit > 10_000  # the legitimate session kept working between the attacks
    assert "runtime error" not in r.stderr and "AddressSanitizer" not in r.stderr
    # goals-only mode (SET_GOAL): every attacker SET_GOAL that reached the state machine was NACKed,
    # the host's own refused goals (NaN / inf per axis, a step past the reach bound, stale counter,
    # wrong session, replay, no session, DISABLED) got their codes, the stub policy ran and its NaN
    # outputs were held; a broken goal invariant is counted in `violations` above
    g = re.search(r"goals: (\d+) attacker SET_GOAL reached, (\d+) NACKed; (\d+) attacker frames in goals-only mode; "
                  r"legitimate host (\d+) goals applied, (\d+) refused as expected; (\d+) policy steps, (\d+) NaN outputs held",
                  r.stdout)
    assert g, r.stdout
    goal_reached, goal_nacked, in_mode, goals, refused, steps, nan_held = map(int, g.groups())
    assert goal_nacked == goal_reached > FUZZ_FRAMES // 50
    assert in_mode > FUZZ_FRAMES // 20  # attacks landed while the policy was driving
    assert goals > 5_000 and refused > 5_000 and steps > goals and nan_held > 50


# ----------------------------------------------------------------------------- QEMU


class QemuLink:
    """The raw pty of a QemuFirmware (opened once by it) with the spec's own codec."""

    def __init__(self, q) -> None:  # type: ignore[no-untyped-def]
        self.q = q
        self.stream = spec.Stream()
        self.seq = 0

    def send(self, msg_type: int, payload: bytes = b"", **kw) -> None:  # type: ignore[no-untyped-def]
        self.q._write_all(spec.frame(msg_type, self.seq, payload, **kw))
        self.seq += 1

    def wait(self, pred, timeout: float = 2.0):  # type: ignore[no-untyped-def]
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if select.select([self.q.fd], [], [], 0.05)[0]:
                for r in self.stream.feed(self.q._read()):
                    if pred(r):
                        return r
        raise AssertionError("no matching frame from the firmware")


@pytest.fixture(scope="module")
def qemu(arm_build):
    if not HAVE_QEMU:
        pytest.skip("qemu-system-arm not installed (bash scripts/setup.sh none)")
    from dhlearn.mcu.qemu import QemuFirmware

    q = QemuFirmware(arm_build[0], start_timeout=QEMU_START_TIMEOUT)
    try:
        q.start()
        yield QemuLink(q)
    finally:
        q.close()
        assert not q.running


@needs_qemu
def test_qemu_session_motion_watchdog_and_estop(qemu):
    link = qemu
    link.send(spec.HELLO, spec.p_hello(CFG.limits_hash(), CFG.n_joints))
    info = link.wait(lambda r: r.msg_type == spec.INFO)
    assert info.fields["hello_ok"] == 1 and info.fields["session_id"] != 0 and info.version == 2
    assert info.fields["watchdog_ms"] == round(WATCHDOG_S * 1000) and info.fields["limits_hash"] == CFG.limits_hash()
    sid = info.fields["session_id"]
    link.send(spec.ENABLE, spec.p_session(sid, 1))
    assert link.wait(lambda r: r.msg_type in (spec.ACK, spec.NACK)).msg_type == spec.ACK
    home = np.asarray(CFG.home)
    goal = home + np.array([2.0, 0, 0, 0, 0, 0])  # 1.3 s of motion at 1.5 rad/s
    link.send(spec.SET_JOINT_TARGETS, spec.p_targets(sid, 2, goal))
    first = link.wait(lambda r: r.msg_type == spec.JOINT_STATE and r.fields["last_target_counter"] == 2)
    # keep the session alive for 0.2 s, then sample: j1 moved at 1.5 rad/s on the MCU's own clock
    for c in range(3, 7):
        time.sleep(0.04)
        link.send(spec.HEARTBEAT, spec.p_session(sid, c))
    st = link.wait(lambda r: r.msg_type == spec.JOINT_STATE and r.fields["t_us"] > first.fields["t_us"] + 100_000)
    dt = (st.fields["t_us"] - first.fields["t_us"]) * 1e-6
    q1 = st.fields["positions"][0]
    # between two ticks of the MCU clock: within one servo tick of v_max * elapsed
    assert abs(q1 - (first.fields["positions"][0] + CFG.velocity[0] * dt)) <= CFG.velocity[0] * SERVO_S + F32, (q1, dt)
    # stop feeding: FAULT 250 ms after the last feed, on the MCU's clock. The last feed is a
    # target, whose JOINT_STATE reply carries the MCU time at which it was accepted
    link.send(spec.SET_JOINT_TARGETS, spec.p_targets(sid, 7, goal))
    fed = link.wait(lambda r: r.msg_type == spec.JOINT_STATE and r.fields["last_target_counter"] == 7)
    fault = link.wait(lambda r: r.msg_type == spec.JOINT_STATE and r.fields["state"] == spec.FAULT, timeout=3)
    gap = (fault.fields["t_us"] - fed.fields["t_us"]) * 1e-6
    assert WATCHDOG_S <= gap <= WATCHDOG_S + STREAM_S + SERVO_S, gap  # seen in the next stream frame
    assert fault.fields["faults"] & spec.FAULT_WATCHDOG and not fault.fields["status"] & spec.ST_SESSION
    # a foreign tool's e-stop (version 7, a stray payload byte) is honoured
    link.q._write_all(spec.wire(spec.body(spec.ESTOP, 99, b"\x01", version=7)))
    st = link.wait(lambda r: r.msg_type == spec.JOINT_STATE and r.fields["state"] == spec.ESTOP_STATE)
    assert st.fields["faults"] & spec.FAULT_ESTOP


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _start_cli(elf: Path) -> tuple[subprocess.Popen, str, int]:
    p = subprocess.Popen([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--firmware", "qemu", "--elf", str(elf)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    port = p.stdout.readline().strip()  # type: ignore[union-attr]
    assert port.startswith("/dev/pts/"), (port, p.stderr.read() if p.poll() is not None else "")  # type: ignore[union-attr]
    qemus = [c for c in _children(p.pid) if "qemu" in Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace")]
    assert len(qemus) == 1
    return p, port, qemus[0]


def _hello_over(port: str) -> dict:
    """Open the relay pty like any client would (open, write, read, close)."""
    import tty

    fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        tty.setraw(fd)
        os.write(fd, b"\x00" + spec.frame(spec.HELLO, 0, spec.p_hello(CFG.limits_hash(), CFG.n_joints)))
        stream, end = spec.Stream(), time.monotonic() + 5
        while time.monotonic() < end:
            if select.select([fd], [], [], 0.05)[0]:
                for r in stream.feed(os.read(fd, 4096)):
                    if r.msg_type == spec.INFO:
                        return r.fields
        raise AssertionError(f"no INFO on {port}")
    finally:
        os.close(fd)


@needs_qemu
def test_mcu_sim_firmware_qemu_prints_a_pty_and_stops_qemu(arm_build):
    elf = arm_build[0]
    p, port, qpid = _start_cli(elf)
    try:
        for _ in range(2):  # the relay pty can be opened and closed at will (QEMU's stays open)
            assert _hello_over(port)["hello_ok"] == 1
        p.send_signal(signal.SIGINT)  # Ctrl-C
        assert p.wait(timeout=15) == 0
        assert "QEMU stopped" in p.stderr.read()  # type: ignore[union-attr]
        deadline = time.monotonic() + 5
        while _alive(qpid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(qpid), "QEMU left running after Ctrl-C"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    # killed outright (no finally runs): QEMU goes with it (PR_SET_PDEATHSIG)
    p, port, qpid = _start_cli(elf)
    p.kill()
    p.wait()
    deadline = time.monotonic() + 5
    while _alive(qpid) and time.monotonic() < deadline:
        time.sleep(0.05)
    alive = _alive(qpid)
    if alive:
        os.kill(qpid, signal.SIGKILL)
    assert not alive, "QEMU outlived a killed mcu-sim"


def test_mcu_sim_firmware_qemu_refuses_options_it_cannot_honour(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--firmware", "qemu", "--tcp", "0"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "pty only" in r.stderr and r.stdout == ""
    r = subprocess.run([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--firmware", "qemu", "--rate", "50"],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "compiled into the firmware" in r.stderr
    r = subprocess.run([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--firmware", "qemu", "--elf",
                        str(tmp_path / "nosuch.elf")], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 1 and "nosuch.elf" in r.stderr and r.stdout == ""
    # a watchdog the C firmware has no build for: refused before anything is built or started
    odd = WATCHDOG_PERIODS + 1
    r = subprocess.run([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--firmware", "qemu", "--watchdog-periods",
                        str(odd), "--elf", str(tmp_path / "nosuch.elf")], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "compiled into the firmware" in r.stderr and r.stdout == ""


# the board's hardware watchdog: its first stage (NMI) after this long without a kick, the reset one
# more period later (firmware/board/mps2_an386/board.c, read from there)
HW_WATCHDOG_S = float(re.search(r"#define WDOG_TIMEOUT_S (\d+)u", (FIRMWARE / "board" / "mps2_an386" / "board.c").read_text())[1])
RESTART_WAIT_S = 15.0  # s: for the reset and the first state of the new boot, on a loaded host
REPLY_S = 3.0  # s: an answer through QEMU on a loaded host (a wait ends as soon as it comes)
RESTART_TRIES = 4  # stops of QEMU before the test gives up on seeing the watchdog reset (see the test)


@needs_qemu
def test_qemu_restart_is_latched_and_reported(arm_build):
    """QEMU stopped longer than the board's hardware watchdog (a starved MCU process): the
    watchdog resets the MCU. Before, it booted DISABLED with no fault and no session, and a host
    that was driving it read "left ENABLED, no fault latched"; now it boots in FAULT with RESTART
    latched: ENABLE is refused until a CLEAR, and deploy names it."""
    from conformance.impl_qemu import QemuMcu
    from dhlearn.deploy import _left_enabled_text
    from dhlearn.protocol.client import McuClient, McuNackError
    from dhlearn.protocol.messages import ErrorCode, FaultFlags, McuState, StatusFlags

    with QemuMcu(arm_build[0]) as mcu, McuClient(mcu.port, timeout=REPLY_S) as c:
        c.handshake(CFG)
        c.enable()
        before = c.get_state()
        assert before.state == McuState.ENABLED and before.faults == FaultFlags.NONE
        st = before
        # Whether the watchdog resets the MCU after a stop is a race inside QEMU: on resume the
        # firmware's loop may kick it before QEMU handles the expired timer (seen once on a quiet
        # host: only the session watchdog tripped). Each try is a fresh chance; RESTART_TRIES bounds it.
        for _ in range(RESTART_TRIES):
            os.kill(mcu.pid, signal.SIGSTOP)
            try:
                time.sleep(HW_WATCHDOG_S * 1.5)
            finally:
                os.kill(mcu.pid, signal.SIGCONT)
            deadline = time.monotonic() + RESTART_WAIT_S
            while time.monotonic() < deadline and not (st.faults & FaultFlags.RESTART):
                try:
                    st = c.read_state(timeout=0.5)
                except Exception:  # noqa: BLE001 - nothing comes while the NMI stage spins
                    continue
            if st.faults & FaultFlags.RESTART:
                break
        assert st.faults == FaultFlags.RESTART and st.state == McuState.FAULT, st
        assert not st.status & StatusFlags.SESSION and c.stats.out_of_order >= 1  # a new boot: its frame seq restarted
        assert "restarted" in _left_enabled_text(st, 250, mcu.port)
        c.handshake(CFG)
        with pytest.raises(McuNackError) as e:
            c.enable()
        assert e.value.code == ErrorCode.FAULT_LATCHED
        c.clear()
        st = c.get_state()
        assert st.state == McuState.DISABLED and st.faults == FaultFlags.NONE

@needs_qemu
def test_mcu_sim_firmware_qemu_checks_the_images_watchdog(arm_build):
    """An image whose compiled-in watchdog (its INFO) is not the one --watchdog-periods asks for is
    refused, with the make option that builds the right one: a test build is never taken for the
    shipping firmware, nor the other way round."""
    r = subprocess.run([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--firmware", "qemu", "--elf", str(arm_build[0]),
                        "--watchdog-periods", str(TEST_WATCHDOG_PERIODS)], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    want = round(TEST_WATCHDOG_PERIODS * 1000 / CFG.control.rate_hz)
    assert r.returncode == 2 and r.stdout == "", r.stderr
    assert f"has a {round(WATCHDOG_S * 1000)} ms session watchdog" in r.stderr and f"asks for {want} ms" in r.stderr
    assert "WATCHDOG=test" in r.stderr


# ----------------------------------------------------------------------------- deploy end to end

TOL_REACH = 0.005  # m: the figure
TOL_PARITY = 1e-4  # rad: a target deploy sent vs the env's policy step from the same measured state
TOL_REPLAY = 1e-6  # rad: a measured state vs the servo-tick replay of the accepted targets (float32 on the wire)


@pytest.fixture(scope="module")
def shipped(shipped_exports):
    from policy_helpers import SHIPPED_RUNS

    run = SHIPPED_RUNS / "reach_ppo"
    assert (run / "model.zip").exists(), f"no shipped policy at {run}"  # shipped: its absence is a failure
    return run, shipped_exports(run.name)  # one export for the session (tests/conftest.py)


def _deploy(onnx_path: Path, port: str, goal, out: Path) -> dict:
    from test_deploy import LINK, _deploy_proc

    proc = _deploy_proc(onnx_path, port, goal, out, "--timeout", "30", *LINK)
    stdout, stderr = proc.communicate(timeout=90)
    assert proc.returncode == 0, stdout + stderr
    return json.loads(out.read_text())


@needs_qemu
def test_deploy_shipped_policy_through_the_qemu_firmware(shipped, arm_build, tmp_path):
    """The shipped policy reaches its goal through the C firmware, on the same trajectory as
    through the Python simulator: each target the env's policy step (within 1e-4 rad) and each
    state the servo-tick model's for the targets the MCU accepted (within 1e-6 rad). Not a
    watchdog test: the firmware is the test build (make WATCHDOG=test), as the simulator runs
    with the same test watchdog (RELAXED_SIM)."""
    from conformance.impl_qemu import QemuMcu, firmware_elf
    from test_deploy import RELAXED_SIM, Sim, _goal

    run, onnx_path = shipped
    goal = _goal(7)

    def qemu_port():  # type: ignore[no-untyped-def]
        import contextlib

        @contextlib.contextmanager
        def cm():  # type: ignore[no-untyped-def]
            with QemuMcu(firmware_elf(test_watchdog=True)) as mcu:
                yield mcu.port
        return cm()

    def sim_port():  # type: ignore[no-untyped-def]
        import contextlib

        @contextlib.contextmanager
        def cm():  # type: ignore[no-untyped-def]
            s = Sim(*RELAXED_SIM)
            try:
                yield s.port
            finally:
                s.stop()
        return cm()

    from policy_helpers import env_targets, replay_mcu

    def run_checked(ports, name):  # type: ignore[no-untyped-def]
        # References that do not depend on when the host's samples landed in real time (a sample
        # 1 ms late finds a saturated joint a servo tick further on): every target is the env's
        # policy step from the measured state, every measured state the servo-tick replay of the
        # targets this MCU accepted, at the ticks of its own clock.
        with ports() as port:
            res = _deploy(onnx_path, port, goal, tmp_path / f"{name}.json")
        assert res["outcome"] == "success" and res["error_m"] < TOL_REACH, res["message"]
        q = np.asarray(res["q"])
        assert res["steps"] >= 5 and q.shape == (res["steps"] + 1, 6)
        worst = float(np.max(np.abs(np.asarray(res["targets"]) - env_targets(run, res))))
        assert worst < TOL_PARITY, f"{name}: a target is off the env's policy step by {worst:.2e} rad"
        worst = float(np.max(np.abs(q - replay_mcu(res, CFG))))
        assert worst < TOL_REPLAY, (f"{name}: a measured state is off the servo-tick replay by {worst:.2e} rad = "
                                    f"{worst / (max(CFG.velocity) * SERVO_S):.1f} servo ticks at the velocity limit")
        return res

    # the C firmware and the Python simulator: the same model of the same commands
    run_checked(qemu_port, "qemu")
    run_checked(sim_port, "sim")


@needs_qemu
def test_stm32f4_image_runs_in_qemu_netduinoplus2(arm_build):
    """The STM32F4 board file (the path to real hardware) runs the same core: a session opens, the
    clock runs. (Its rate is not checked here: QEMU's STM32 timer model counts a fixed 1 GHz
    through the prescaler, so TIM2 set for 1 MHz from the 16 MHz HSI of a real part runs 62.5x
    fast under netduinoplus2; docs/firmware.md.)"""
    from dhlearn.mcu.qemu import QemuFirmware

    elf = arm_build[0].parents[1] / "stm32f4" / "dhl_fw.elf"
    with QemuFirmware(elf, start_timeout=QEMU_START_TIMEOUT, machine="netduinoplus2") as q:
        link = QemuLink(q)
        link.send(spec.HELLO, spec.p_hello(CFG.limits_hash(), CFG.n_joints))
        info = link.wait(lambda r: r.msg_type == spec.INFO)
        assert info.fields["hello_ok"] == 1 and info.fields["session_id"] != 0
        def sample() -> tuple[float, float]:  # (host time of the request, MCU time of its reply)
            seq = link.seq
            t = time.monotonic()
            link.send(spec.GET_STATE)
            r = link.wait(lambda r: r.msg_type == spec.JOINT_STATE and r.fields["last_rx_seq"] == seq)
            return t, r.fields["t_us"] * 1e-6

        t_a, m_a = sample()
        time.sleep(1.0)
        t_b, m_b = sample()
        mcu_s = m_b - m_a
        assert mcu_s > 0 and t_b > t_a


# ----------------------------------------------------------------------------- the C core vs the Python simulator


class _Lcg:
    """The host driver's session-id generator (Knuth's MMIX LCG), as the Python firmware's entropy."""

    def __init__(self, seed: int) -> None:
        self.x = seed

    def __call__(self, k: int) -> bytes:
        assert k == 4
        self.x = (self.x * 6364136223846793005 + 1442695040888963407) % 2**64
        return (self.x >> 32).to_bytes(4, "little")


def _traffic(rng: np.random.Generator, steps: int):  # type: ignore[no-untyped-def]
    """(t_us, bytes) pairs: a host that opens sessions (reading the id from the replies is not
    needed: the generator knows it), commands, pauses past the watchdog, plus malformed frames."""
    lcg = _Lcg(7)
    sid, ctr, seq, t = 0, 0, 0, 0
    home = np.asarray(CFG.home)
    lo, hi = np.asarray(CFG.lower), np.asarray(CFG.upper)
    for _ in range(steps):
        t += int(rng.integers(1, 40_000)) if rng.random() < 0.97 else int(rng.integers(200_000, 400_000))
        k = rng.random()
        if k < 0.03 or sid == 0:
            data = spec.frame(spec.HELLO, seq, spec.p_hello(CFG.limits_hash(), CFG.n_joints))
            sid, ctr = int.from_bytes(lcg(4), "little"), 0
        elif k < 0.45:
            ctr += 1
            q = home + rng.normal(0, 0.5, 6) if rng.random() < 0.9 else rng.uniform(lo - 0.02, hi + 0.02)
            data = spec.frame(spec.SET_JOINT_TARGETS, seq, spec.p_targets(sid, ctr, np.float32(q), int(rng.integers(0, 2))))
        elif k < 0.75:
            ctr += 1
            typ = [spec.ENABLE, spec.HEARTBEAT, spec.DISABLE, spec.CLEAR, spec.END_SESSION][
                int(rng.choice(5, p=[0.4, 0.2, 0.1, 0.25, 0.05]))]
            data = spec.frame(typ, seq, spec.p_session(sid if rng.random() < 0.95 else sid ^ 1, ctr - int(rng.random() < 0.05)))
        elif k < 0.8:
            ctr += 1
            data = spec.frame(spec.SET_GRIPPER, seq, spec.p_gripper(sid, ctr, float(rng.uniform(-0.01, 0.09))))
        elif k < 0.85:
            data = spec.frame(spec.GET_STATE, seq)
        elif k < 0.865:
            data = spec.wire(spec.body(spec.ESTOP, seq, bytes(int(rng.integers(0, 3))), version=int(rng.integers(1, 4))))
        else:  # malformed: bit flips with and without the CRC fixed, stray bytes, a v1 frame
            b = bytearray(spec.body(int(rng.integers(0, 0x20)), seq, rng.bytes(int(rng.integers(0, 30)))))
            b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
            if rng.random() < 0.5:
                b[-4:] = spec.crc(bytes(b[:-4]))
            data = spec.wire(bytes(b)) if rng.random() < 0.8 else rng.bytes(int(rng.integers(1, 40)))
        seq += 1
        yield t, data


def _same_reply(a: spec.Reply, b: spec.Reply) -> bool:
    if (a.msg_type, a.version, a.seq) != (b.msg_type, b.version, b.seq):
        return False
    for key, va in a.fields.items():
        vb = b.fields[key]
        if key == "t_us":
            if abs(va - vb) > 1:  # us: the simulator's clock is a float in seconds
                return False
        elif key == "positions" or key == "gripper":
            if np.max(np.abs(np.asarray(va) - np.asarray(vb))) > F32:
                return False
        elif key == "velocities":
            if np.max(np.abs(np.asarray(va) - np.asarray(vb))) > 1e-3:  # rad/s: a float32 difference over 1 ms
                return False
        elif key == "implementation":  # INFO: each says who it is (the host build of the core: UNKNOWN)
            if (va, vb) != (0, 1):
                return False
        elif va != vb:
            return False
    return True


def test_c_core_answers_like_the_python_simulator(host_build):
    """Differential: the same bytes at the same times into the C core (host build) and into
    dhlearn.mcu.firmware.Firmware (the executable specification), with the same session-id
    source: every reply equal (integers exactly, float32 values within 1e-6), step by step."""
    from dhlearn.mcu.firmware import Firmware

    sim = Firmware(CFG, now=0.0, entropy=_Lcg(7))
    d = Driver(host_build / "dhl_driver", seed=7)
    rng = np.random.default_rng(12)
    kinds: dict[int, int] = {}
    try:
        d.step(0)
        for t, data in _traffic(rng, 3000):
            c = d.step(t, data)
            p = spec.Stream().feed(sim.step(data, t * 1e-6))
            assert len(c) == len(p) and all(_same_reply(x, y) for x, y in zip(c, p)), (t, data.hex(), c, p)
            for r in c:
                kinds[r.msg_type] = kinds.get(r.msg_type, 0) + 1
        st = d.state()
        assert st["targets_applied"] == sim.counters.targets_applied > 50
        assert st["state"] == int(sim.state) and np.max(np.abs(np.asarray(st["q"]) - sim.q)) < F32
    finally:
        d.close()
    assert all(kinds.get(k, 0) > 10 for k in (spec.INFO, spec.JOINT_STATE, spec.ACK, spec.NACK)), kinds


GOAL_ULPS = 3  # float32 steps tried on each side of SET_GOAL's reach bound


def _goals_at_the_reach_bound(rng: np.random.Generator) -> list[tuple[float, float, float]]:
    """float32 goals around the reach bound (judged in float64, as docs/protocol.md 6.5 and the
    simulator do): on each axis, both signs, with the other axes at 0 or half the reach, and in
    random directions; GOAL_ULPS float32 steps either side of the last goal inside; plus
    non-finite ones."""
    from dhlearn.config import reach_bound

    reach = reach_bound(CFG)
    f32 = np.float32

    def norm(g) -> float:  # type: ignore[no-untyped-def]
        x, y, z = (float(v) for v in g)
        return math.sqrt(x * x + y * y + z * z)

    def around(g: np.ndarray, axis: int) -> list[tuple[float, float, float]]:
        sign = f32(1.0) if g[axis] >= 0 else f32(-1.0)
        # start at the bound in closed form, so the ulp walks below take a few steps, not millions
        rest = sum(float(v) ** 2 for i, v in enumerate(g) if i != axis)
        g = g.copy()
        g[axis] = f32(sign * math.sqrt(max(reach * reach - rest, 0.0)))
        while norm(g) > reach:
            g[axis] = np.nextafter(g[axis], f32(0.0))
        while True:
            h = g.copy()
            h[axis] = np.nextafter(h[axis], sign * f32(np.inf))
            if norm(h) > reach:
                break
            g = h
        out = []
        for k in range(-GOAL_ULPS, GOAL_ULPS + 1):
            h = g.copy()
            for _ in range(abs(k)):
                h[axis] = np.nextafter(h[axis], sign * f32(np.inf) if k > 0 else f32(0.0))
            out.append(tuple(float(v) for v in h))
        return out

    goals: list[tuple[float, float, float]] = []
    for other in (0.0, 0.5):
        for axis in range(3):
            for sign in (1.0, -1.0):
                g = np.full(3, f32(other * reach), dtype=np.float32)
                g[axis] = f32(sign * reach)
                goals += around(g, axis)
    for _ in range(40):
        d = rng.normal(size=3)
        goals += around((d / np.linalg.norm(d) * reach).astype(np.float32), int(rng.integers(0, 3)))
    goals += [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, -math.inf), (1e30, math.nan, 0.0)]
    return goals


def test_c_goal_check_answers_like_the_python_simulator_at_the_reach_bound(host_build):
    """Differential at SET_GOAL's bound: the C core (host build, no policy) and the simulator
    answer every goal around the reach bound alike: OUT_OF_RANGE past it, NO_POLICY inside,
    NOT_FINITE with the axis. Before the float64 check the C core said NO_POLICY for goals a
    float32 step past the bound."""
    from dhlearn.mcu.firmware import Firmware

    sim = Firmware(CFG, now=0.0, entropy=_Lcg(7))
    d = Driver(host_build / "dhl_driver", seed=7)
    goals = _goals_at_the_reach_bound(np.random.default_rng(5))
    codes: dict[int, int] = {}
    try:
        d.step(0)
        # times off the 10 ms stream grid: at exactly t = 50 ms the simulator's float seconds put the
        # stream a rounding later than the C core's integer microseconds (not what this test is about)
        seq, t = 0, 1500
        lcg = _Lcg(7)

        def both(data: bytes) -> list[spec.Reply]:
            c = d.step(t, data)
            p = spec.Stream().feed(sim.step(data, t * 1e-6))
            assert len(c) == len(p) and all(_same_reply(x, y) for x, y in zip(c, p)), (t, data.hex(), c, p)
            return c

        both(spec.frame(spec.HELLO, seq, spec.p_hello(CFG.limits_hash(), CFG.n_joints)))
        sid = int.from_bytes(lcg(4), "little")
        ctr = 1
        seq, t = seq + 1, t + 1000
        assert [r.msg_type for r in both(spec.frame(spec.ENABLE, seq, spec.p_session(sid, ctr)))] == [spec.ACK]
        for g in goals:
            ctr, seq, t = ctr + 1, seq + 1, t + 1000
            if ctr % 20 == 0:  # keep the session's watchdog fed (a refused goal does not feed it)
                both(spec.frame(spec.HEARTBEAT, seq, spec.p_session(sid, ctr)))
                ctr, seq, t = ctr + 1, seq + 1, t + 1000
            answers = [r for r in both(spec.frame(spec.SET_GOAL, seq, spec.p_goal(sid, ctr, *g)))
                       if r.msg_type in (spec.ACK, spec.NACK)]  # the 100 Hz state stream aside
            assert len(answers) == 1 and answers[0].msg_type == spec.NACK, answers
            r = answers[0]
            codes[r.fields["code"]] = codes.get(r.fields["code"], 0) + 1
    finally:
        d.close()
    from dhlearn.protocol.messages import ErrorCode

    assert codes.get(int(ErrorCode.OUT_OF_RANGE), 0) > 100 and codes.get(int(ErrorCode.NO_POLICY), 0) > 100, codes
    assert codes.get(int(ErrorCode.NOT_FINITE), 0) == 4, codes


def test_signing_build_accepts_only_signed_frames(tmp_path):
    """make KEY=file compiles a key in: the signed vectors (published test key) are accepted in
    order of their timestamps, unsigned frames are refused UNSIGNED, a replayed timestamp
    STALE_TIMESTAMP, and ESTOP needs no signature."""
    key_file = tmp_path / "test.key"
    key_file.write_text(VECTORS["test_key_hex"] + "\n")
    r = _make(tmp_path / "build", "host", f"KEY={key_file}")
    assert r.returncode == 0, r.stdout + r.stderr
    signed = {v["name"]: bytes.fromhex(v["wire_hex"]) for v in VECTORS["frames"] if v["signed"]}
    d = Driver(tmp_path / "build" / "host" / "dhl_driver")
    try:
        d.step(0)
        (info,) = [x for x in d.step(1000, signed["hello_signed"]) if x.msg_type == spec.INFO]
        assert info.fields["hello_ok"] == 1 and info.fields["flags"] & 0x01  # SIGNING_REQUIRED
        assert _codes(d.step(2000, signed["hello_signed"])) == [spec.STALE_TIMESTAMP]  # the same timestamp again
        unsigned = spec.frame(spec.HELLO, 1, spec.p_hello(CFG.limits_hash(), CFG.n_joints))
        assert _codes(d.step(3000, unsigned)) == [spec.UNSIGNED]
        forged = bytearray(spec.body(spec.HELLO, 2, spec.p_hello(CFG.limits_hash(), CFG.n_joints), key=b"\x00" * 32,
                                     timestamp=2**40))
        assert _codes(d.step(4000, spec.wire(bytes(forged)))) == [spec.BAD_SIGNATURE]
        assert [x.msg_type for x in d.step(5000, spec.frame(spec.ESTOP, 3))] == [spec.ACK]  # unsigned e-stop
        assert d.state()["state"] == spec.ESTOP_STATE
    finally:
        d.close()
    assert not (ROOT / "firmware" / "build" / "key").exists()  # the key went to the temporary build only


# ----------------------------------------------------------------------------- the policy on the MCU

TOL_POLICY = 1e-5  # rad: the parity figure, C step vs ONNX Runtime


def test_policy_exported_as_c_matches_onnx_runtime(shipped, tmp_path):
    """dhlearn export --target c: the shipped policy's whole step (observation with FK and the IK
    feature, normalisation, MLP, scaling, clipping) in C, compiled with gcc under ASan + UBSan,
    agrees with ONNX Runtime within 1e-5 rad on 1,000 states."""
    from dhlearn.policy.export import load_run, random_states
    from dhlearn.policy.export_c import check_c_parity, export_c

    run, onnx_path = shipped
    h, c = export_c(onnx_path, onnx_path.with_name("policy.json"), tmp_path / "c")
    text = h.read_text()
    assert f"0x{CFG.limits_hash():08x}" in text and "void dhl_policy_step" in text
    assert "malloc" not in c.read_text()
    states = random_states(load_run(run)["task"], 1000, seed=3)
    d = check_c_parity(onnx_path, tmp_path / "c", tuple(s.numpy() for s in states))
    assert d["q_target_next"] <= TOL_POLICY and d["tool_position"] <= 1e-6, d


@needs_qemu
def test_policy_compiled_into_the_firmware_self_tests_and_is_measured(shipped, tmp_path):
    """make POLICY=dir links the step into the image (flash/RAM reported); under QEMU its boot
    self-test matches ONNX Runtime, and one step's instruction count is read with gdb on a
    QEMU run with -icount shift=0 (1 ns of virtual time per instruction, on the 25 MHz counter)."""
    from dhlearn.policy.export_c import export_c

    if shutil.which("gdb-multiarch") is None:
        pytest.skip("gdb-multiarch not installed (bash scripts/setup.sh none)")
    _, onnx_path = shipped
    export_c(onnx_path, onnx_path.with_name("policy.json"), tmp_path / "c")
    r = _make(tmp_path / "build", "all", f"POLICY={tmp_path / 'c'}")
    assert r.returncode == 0, r.stdout + r.stderr
    m = re.search(r"flash (\d+) B \(text\+data\), RAM (\d+) B", r.stdout)
    assert m and int(m.group(1)) < 1024 * 1024 and int(m.group(2)) < 128 * 1024, r.stdout  # fits an STM32F405
    elf = tmp_path / "build" / "mps2_an386" / "dhl_fw.elf"
    port = 3400 + os.getpid() % 500
    q = subprocess.Popen(["qemu-system-arm", "-M", "mps2-an386", "-display", "none", "-monitor", "none", "-serial", "null",
                          "-icount", "shift=0", "-kernel", str(elf), "-gdb", f"tcp::{port}", "-S"],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        time.sleep(0.5)
        g = subprocess.run(["gdb-multiarch", "-q", "-batch", str(elf), "-ex", f"target remote :{port}",
                            "-ex", "break dhl_policy_step", "-ex", "continue",
                            "-ex", "set $c0 = *(unsigned int *)0x40028018", "-ex", "finish",
                            "-ex", "set $c1 = *(unsigned int *)0x40028018", "-ex", "print ($c1 - $c0) * 40",
                            "-ex", "break dhl_mcu_init", "-ex", "continue",
                            "-ex", "print dhl_policy_ok", "-ex", "print dhl_policy_selftest_error", "-ex", "kill"],
                           capture_output=True, text=True, timeout=120)
    finally:
        if q.poll() is None:
            q.kill()
        q.wait()
    vals = re.findall(r"^\$\d+ = (\S+)", g.stdout, re.M)
    assert len(vals) >= 3, g.stdout + g.stderr
    insns, ok, err = int(vals[0]), int(vals[-2]), float(vals[-1])
    assert ok == 1 and 0 <= err <= TOL_POLICY, (ok, err)
    assert 10_000 < insns < 2_000_000, insns  # a step: FK, IK branches, 3 small layers
    print(f"policy step: {insns} instructions under QEMU (icount), flash {m.group(1)} B, RAM {m.group(2)} B, "
          f"self-test error {err:.2e} rad")


def test_policy_in_c_reaches_as_the_host_runtime_on_held_out_goals(shipped, tmp_path):
    """On-MCU policy (the C step, float32) against host mode (ONNX Runtime), both in closed loop
    with the env's actuator model on the 1,000 held-out evaluation goals: the same success rate
    within 0.5 % (the issue's figure), the same final poses."""
    import onnxruntime as ort
    import torch

    from dhlearn.evaluate import DEFAULT_GOALS, EVAL_SEED
    from dhlearn.policy.export import load_run
    from dhlearn.policy.export_c import CStep, closed_loop, export_c

    run, onnx_path = shipped
    export_c(onnx_path, onnx_path.with_name("policy.json"), tmp_path / "c")
    task = load_run(run)["task"]
    u = torch.from_numpy(np.random.default_rng(EVAL_SEED).random((DEFAULT_GOALS, task.n_draw)))
    q, qt, goal = (t.numpy() for t in task.reset_from_uniform(u))
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])

    def host(a, b, c):  # type: ignore[no-untyped-def]
        return sess.run(None, {"q": a, "q_target": b, "goal": c})

    common = dict(v_max=np.asarray(CFG.velocity), dt=CFG.control.dt, steps=100, tol_m=TOL_REACH)
    ref = closed_loop(host, q, qt, goal, **common)
    with CStep(tmp_path / "c", sanitize=False) as step:
        got = closed_loop(step, q, qt, goal, **common)
    s_ref, s_c = ref["success"].mean(), got["success"].mean()
    f_ref, f_c = (ref["final_distance"] < TOL_REACH).mean(), (got["final_distance"] < TOL_REACH).mean()
    dq = np.abs(ref["q"] - got["q"])
    print(f"reach success on {DEFAULT_GOALS} held-out goals: host (ONNX Runtime) {s_ref:.1%}, C step {s_c:.1%}; "
          f"still within 5 mm after 100 steps {f_ref:.1%} / {f_c:.1%}; final |dq| median {np.median(dq):.1e}, "
          f"max {dq.max():.1e} rad (per joint {np.round(dq.max(axis=0), 4).tolist()})")
    assert s_ref > 0.9 and abs(s_c - s_ref) <= 0.005 and abs(f_c - f_ref) <= 0.005
    # step by step the two agree to 1e-6 rad; over 100 closed-loop steps a few episodes drift apart
    # (where the policy's choice is nearly tied) but the typical one ends on the same pose
    assert np.median(dq) < 1e-4
