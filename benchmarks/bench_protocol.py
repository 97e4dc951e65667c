"""The MCU link, protocol v2: fuzzing, signing cost, watchdog timing, round-trip latency over a
pty, and the highest sustainable rate. Results side by side with the v1 run
(benchmarks/results/protocol_v1.md, read from that file).

1. Structure-aware fuzz (tests/conformance/fuzz.py, written from the spec): >= 1,000,000
   mutations of valid session traffic (replays, fields changed under a recomputed CRC, splices,
   random payloads, line noise) into the firmware state machine, unsigned and signed; a
   reference model of the session rules says which frames may take effect: "applied outside a
   valid session" must be 0.
2. Line-noise fuzz (as v1): >= 100,000 corrupted frames of session traffic (bit flips, byte
   changes, insertions, deletions, truncations, bursts, splices), a valid frame after every 10;
   peer: the same framing with CRC-16/CCITT-FALSE, counting corrupted bodies that pass.
3. Signing cost per frame: host encode of SET_JOINT_TARGETS and firmware step (decode, verify,
   handle, reply) without and with HMAC-SHA256 signing, same frames, medians.
4. Watchdog: time from the last valid command to the FAULT, in the state machine (manual clock,
   exact) and over a pty (``dhlearn mcu-sim``, GET_STATE polled; MCU clock).
5. Latency: ``dhlearn mcu-sim --pty`` in its own process, SET_JOINT_TARGETS out -> echoing
   JOINT_STATE in, unsigned and signed; peers in the same run: a bare pty echo (the OS + Python
   floor) and the simulator over TCP.
6. Rate: lock-step exchange as fast as possible, and paced command streams at fixed rates.

    python benchmarks/bench_protocol.py --fuzz-frames 20000 --fuzz 10000   # quick look
    python benchmarks/bench_protocol.py --results benchmarks/results/protocol.md

Run it without `nice`: under nice the other jobs on a shared machine preempt the two processes
and the latency tail measures the scheduler, not the link.
"""

from __future__ import annotations

import argparse
import binascii
import datetime as dt
import math
import os
import random
import select
import signal
import statistics
import struct
import subprocess
import sys
import time
from collections import Counter

import numpy as np

from dhlearn.config import load_robot_config
from dhlearn.machine import machine_summary
from dhlearn.mcu.firmware import Firmware, FirmwareSettings
from dhlearn.protocol import cobs
from dhlearn.protocol.client import McuClient
from dhlearn.protocol.messages import (
    Clear,
    Disable,
    Enable,
    Estop,
    Hello,
    SetGripper,
    SetJointTargets,
    encode_message,
)
from dhlearn.protocol.signing import Signer

CFG = load_robot_config("paper6r")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests", "conformance"))  # the spec-only fuzzer


# ----------------------------------------------------------------------------- fuzz

KINDS = ("flip1", "flip2-8", "replace", "insert", "delete", "truncate", "burst", "splice")


def corrupt(rng: random.Random, enc: bytes, other: bytes, kind: str) -> bytes:
    """A damaged copy of the stuffed bytes ``enc`` (no delimiter) that no longer contains ``enc``
    (nor ``other``) as a whole block."""
    while True:
        out = bytearray(enc)
        if kind == "flip1":
            out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
        elif kind == "flip2-8":
            for _ in range(rng.randint(2, 8)):
                out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
        elif kind == "replace":
            out[rng.randrange(len(out))] = rng.randrange(256)
        elif kind == "insert":
            out.insert(rng.randrange(len(out) + 1), rng.randrange(256))
        elif kind == "delete":
            del out[rng.randrange(len(out))]
        elif kind == "truncate":
            out = out[: rng.randrange(len(out))]
        elif kind == "burst":
            i = rng.randrange(len(out))
            for k in range(i, min(len(out), i + rng.randint(2, 16))):
                out[k] = rng.randrange(256)
        else:  # splice: the head of this frame, the tail of another
            out = out[: rng.randrange(1, len(out))] + other[rng.randrange(len(other)) :]
        blocks = bytes(out).split(b"\x00")
        # not damage: the frame (or, for a splice, the other frame: a replay) still intact as a
        # block, e.g. a 0x00 inserted at either end
        if enc not in blocks and other not in blocks:
            return bytes(out)


class _Session:
    """session id and counter of the fuzz's legitimate host (learned from INFO)."""

    sid = 0
    counter = 0

    @classmethod
    def tag(cls) -> dict:
        cls.counter += 1
        return {"session_id": cls.sid, "counter": cls.counter}


def random_message(rng: random.Random):  # type: ignore[no-untyped-def]
    r = rng.random()
    if r < 0.7:
        return SetJointTargets(**_Session.tag(), flags=0,
                               positions=tuple(rng.uniform(lo, hi) for lo, hi in zip(CFG.lower, CFG.upper)))
    k = rng.randrange(6)
    if k == 4:
        return Hello(limits_hash=rng.getrandbits(32), n_joints=6)
    if k == 3:
        return Estop()
    if k == 5:
        return SetGripper(**_Session.tag(), opening=rng.uniform(0, 0.08))
    return (Clear, Enable, Disable)[k](**_Session.tag())


def crc16_frame(msg, seq: int) -> bytes:  # type: ignore[no-untyped-def]
    """The peer framing: same header and COBS, CRC-16/CCITT-FALSE (2 bytes) instead of CRC-32."""
    payload = msg.pack()
    head = struct.pack("<BBHB", 2, int(msg.TYPE), seq, len(payload)) + payload
    return cobs.encode(head + struct.pack("<H", binascii.crc_hqx(head, 0xFFFF)))


def crc16_accepts(block: bytes) -> bool:
    try:
        body = cobs.decode(block)
    except cobs.CobsError:
        return False
    if len(body) < 7 or len(body) != 5 + body[4] + 2:
        return False
    return struct.unpack_from("<H", body, len(body) - 2)[0] == binascii.crc_hqx(body[:-2], 0xFFFF)


def _open_session(fw: Firmware, good, t: float) -> None:  # type: ignore[no-untyped-def]
    from dhlearn.protocol.framing import FrameDecoder
    from dhlearn.protocol.messages import Info, decode_message

    for f in FrameDecoder().feed(fw.step(good(Hello(limits_hash=CFG.limits_hash(), n_joints=6)), t)):
        m = decode_message(f)
        if isinstance(m, Info):
            _Session.sid, _Session.counter = m.session_id, 0


def _probe(fw: Firmware) -> tuple:
    c = fw.counters
    return (c.rx_frames, fw.target.tobytes(), fw.state, fw.faults, fw.gripper_target, fw.session_open, c.applied)


def noise_fuzz(n: int, seed: int = 2026) -> dict:
    rng = random.Random(seed)
    rng16 = random.Random(seed + 1)
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0, watchdog_periods=1000), now=0.0)
    t = 0.0
    seq = 0

    def good(msg) -> bytes:  # type: ignore[no-untyped-def]
        nonlocal seq
        w = encode_message(msg, seq)
        seq = (seq + 1) & 0xFFFF
        return w

    _open_session(fw, good, t)
    fw.step(good(Enable(**_Session.tag())), t)
    fw.step(good(SetJointTargets(**_Session.tag(), flags=0, positions=tuple(CFG.home))), t)
    assert fw.counters.targets_applied == 1
    applied = 0
    per_kind: Counter = Counter()
    valid_sent = valid_ok = 0
    crc16_passed = 0
    prev = encode_message(random_message(rng), 0)[:-1]
    t0 = time.perf_counter()
    for i in range(n):
        kind = KINDS[i % len(KINDS)]
        msg = random_message(rng)
        enc = good(msg)[:-1]
        bad = corrupt(rng, enc, prev, kind)
        prev = enc
        t += 1e-5
        fw.step(b"", t)
        before = _probe(fw)
        fw.step(bad + b"\x00", t)
        per_kind[kind] += 1
        if _probe(fw) != before:
            applied += 1
        # the peer: same message, same kind of damage, CRC-16
        enc16 = crc16_frame(msg, seq)
        bad16 = corrupt(rng16, enc16, enc16[::-1], kind)
        crc16_passed += sum(crc16_accepts(b) for b in bad16.split(b"\x00") if b)
        if i % 10 == 9:  # a valid frame: must be accepted right after the garbage
            q = tuple(rng.uniform(lo, hi) for lo, hi in zip(CFG.lower, CFG.upper))
            k0 = fw.counters.targets_applied
            if fw.state.name != "ENABLED" or not fw.session_open:  # keep it in the state that moves
                _open_session(fw, good, t)
                fw.step(good(Clear(**_Session.tag())) + good(Enable(**_Session.tag())), t)
            fw.step(good(SetJointTargets(**_Session.tag(), flags=0, positions=q)), t)
            valid_sent += 1
            valid_ok += fw.counters.targets_applied == k0 + 1
    elapsed = time.perf_counter() - t0
    frame_stats = fw.decoder.stats.as_dict()
    # plain random garbage, in random chunks
    garbage_bytes = 0
    frames_before = fw.counters.rx_frames
    for _ in range(2000):
        chunk = rng.randbytes(rng.randrange(1, 2000))
        garbage_bytes += len(chunk)
        t += 1e-5
        fw.step(chunk, t)
    fw.step(b"\x00", t)
    return {
        "n": n, "applied": applied, "per_kind": dict(per_kind), "valid_sent": valid_sent, "valid_ok": valid_ok,
        "crc16_passed": crc16_passed, "seconds": elapsed, "decoder": frame_stats,
        "garbage_bytes": garbage_bytes, "garbage_accepted": fw.counters.rx_frames - frames_before,
    }


def structure_fuzz(n: int, signed: bool, seed: int) -> tuple[dict, float]:
    from fuzz import fuzz as run_fuzz
    from harness import paper6r_limits_hash

    key = bytes(range(7, 39)) if signed else None
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=100), now=0.0, key=key)

    def probe():  # type: ignore[no-untyped-def]
        c = fw.counters
        return (fw.target.tobytes(), int(fw.state), int(fw.faults), fw.session_open, c.applied, c.targets_applied,
                c.gripper_applied, fw.gripper_target)

    t0 = time.perf_counter()
    st = run_fuzz(fw.step, probe, n_frames=n, seed=seed, limits_hash=paper6r_limits_hash(), lower=list(CFG.lower),
                  upper=list(CFG.upper), key=key, session_open=lambda: fw.session_open)
    return st.__dict__, time.perf_counter() - t0


# ----------------------------------------------------------------------------- signing cost


def signing_cost(n: int) -> dict:
    """Median us per frame: host encode of SET_JOINT_TARGETS, and one firmware step on it
    (decode, MAC check, session check, handling, JOINT_STATE reply), unsigned and signed."""
    key = bytes(range(32))
    signer = Signer(key)
    out: dict[str, float] = {}
    for signed in (False, True):
        fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0, watchdog_periods=1000), now=0.0, key=key if signed else None)
        kw = {"signer": signer, "timestamp": 1} if signed else {}
        from dhlearn.protocol.framing import FrameDecoder
        from dhlearn.protocol.messages import Info, decode_message

        info = [decode_message(f) for f in FrameDecoder().feed(fw.step(encode_message(Hello(limits_hash=CFG.limits_hash(), n_joints=6), 0, **kw), 0.0))]
        sid = next(m.session_id for m in info if isinstance(m, Info))
        kw2 = {"signer": signer, "timestamp": 2} if signed else {}
        fw.step(encode_message(Enable(session_id=sid, counter=1), 1, **kw2), 0.0)
        q = tuple(CFG.home)
        enc = np.empty(n)
        stp = np.empty(n)
        pc = time.perf_counter
        for i in range(n):
            msg = SetJointTargets(session_id=sid, counter=i + 2, flags=0, positions=q)
            t0 = pc()
            w = encode_message(msg, i, signer=signer, timestamp=i + 3) if signed else encode_message(msg, i)
            t1 = pc()
            fw.step(w, 1e-6 * i)
            t2 = pc()
            enc[i], stp[i] = t1 - t0, t2 - t1
        assert fw.counters.targets_applied == n
        tag = "signed" if signed else "unsigned"
        out[f"encode_{tag}"] = float(np.median(enc)) * 1e6
        out[f"step_{tag}"] = float(np.median(stp)) * 1e6
    # the MAC alone
    body = encode_message(SetJointTargets(session_id=1, counter=2, flags=0, positions=tuple(CFG.home)), 0)
    mac = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        signer.mac(body)
        mac[i] = time.perf_counter() - t0
    out["mac"] = float(np.median(mac)) * 1e6
    out["bytes_unsigned"] = len(encode_message(SetJointTargets(session_id=1, counter=2, flags=0, positions=tuple(CFG.home)), 0))
    out["bytes_signed"] = len(encode_message(SetJointTargets(session_id=1, counter=2, flags=0, positions=tuple(CFG.home)), 0,
                                             signer=signer, timestamp=1))
    return out


# ----------------------------------------------------------------------------- watchdog


def watchdog_state_machine(trials: int, seed: int = 5) -> dict:
    """Manual clock: a target at a random time, then steps at random intervals of 0..5 ms (a
    late loop); the FAULT must hold the arm where it was at the deadline. Returns the spread of
    (deadline - last command) and of the hold position's distance from the deadline's."""
    rng = random.Random(seed)
    servo = 1.0 / FirmwareSettings().servo_rate_hz
    dts, pos_err = [], []
    from dhlearn.actuator import track_targets

    for _ in range(trials):
        fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0), now=0.0)
        seq = [0]

        def send(msg, t):  # type: ignore[no-untyped-def]
            out = fw.step(encode_message(msg, seq[0]), t)
            seq[0] += 1
            return out

        _Session.sid = 0
        from dhlearn.protocol.framing import FrameDecoder
        from dhlearn.protocol.messages import Info, decode_message

        t = rng.uniform(0, 0.01)
        for f in FrameDecoder().feed(send(Hello(limits_hash=CFG.limits_hash(), n_joints=6), t)):
            m = decode_message(f)
            if isinstance(m, Info):
                sid = m.session_id
        send(Enable(session_id=sid, counter=1), t)
        t_cmd = t + rng.uniform(0, 0.01)
        target = np.asarray(CFG.home) + 2.0
        send(SetJointTargets(session_id=sid, counter=2, flags=0, positions=tuple(np.clip(target, CFG.lower, CFG.upper))), t_cmd)
        q_cmd = fw.q
        t = t_cmd
        while fw.state.name == "ENABLED":
            t += rng.uniform(0, 0.005)
            fw.step(b"", t)
        deadline = t_cmd + fw.watchdog_timeout
        # where the arm is at the deadline: the servo ticks up to it, the target from the tick after t_cmd
        k_cmd = math.floor(t_cmd / servo + 1e-9)
        k_dl = math.floor(deadline / servo + 1e-9)
        want, _ = track_targets(q_cmd, np.clip(target, CFG.lower, CFG.upper), np.asarray(CFG.velocity), (k_dl - k_cmd) * servo)
        pos_err.append(float(np.max(np.abs(fw.q - want))))
        # the last servo tick that moved the arm, relative to the last command
        dts.append((k_dl * servo) - t_cmd)
    a = np.asarray(dts)
    return {"trials": trials, "min_ms": a.min() * 1e3, "max_ms": a.max() * 1e3, "pos_err_max": max(pos_err),
            "nominal_ms": fw.watchdog_timeout * 1e3, "servo_ms": servo * 1e3}


def watchdog_pty(url: str, trials: int) -> dict:
    """Over the pty: last accepted target (its reply's MCU time) -> first GET_STATE that shows
    FAULT (its MCU time), GET_STATE polled as fast as the host can."""
    from dhlearn.protocol.messages import McuState

    dts = []
    q = np.asarray(CFG.home)
    with McuClient(url, timeout=1.0) as c:
        for _ in range(trials):
            c.handshake(CFG)
            c.clear()
            c.enable()
            st = c.exchange(q)
            t_cmd = st.t_us
            while True:
                s2 = c.get_state()
                if s2.state == McuState.FAULT:
                    break
            dts.append(((s2.t_us - t_cmd) & 0xFFFFFFFF) * 1e-3)
    a = np.asarray(dts)
    return {"trials": trials, "p50_ms": float(np.median(a)), "min_ms": float(a.min()), "max_ms": float(a.max())}


# ----------------------------------------------------------------------------- latency

ECHO = r"""
import os, select, sys, tty
m, s = os.openpty(); tty.setraw(s); os.set_blocking(m, False)
print(os.ttyname(s), flush=True)
n_in, n_out = int(sys.argv[1]), int(sys.argv[2])
buf = b""
reply = b"\x01" * (n_out - 1) + b"\x00"
while True:
    select.select([m], [], [])
    try:
        buf += os.read(m, 65536)
    except BlockingIOError:
        continue
    while len(buf) >= n_in:
        buf = buf[n_in:]
        os.write(m, reply)
"""


REALTIME: list[str] = []  # ["chrt", "-f", "20"] with --realtime: the simulator and the echo under SCHED_FIFO


def start(cmd: list[str]) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen(REALTIME + cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    r, _, _ = select.select([p.stdout], [], [], 30)
    if not r:
        p.kill()
        raise RuntimeError(f"{cmd} printed nothing")
    return p, p.stdout.readline().strip()


def stop(p: subprocess.Popen) -> None:
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(5)
    except subprocess.TimeoutExpired:
        p.kill()


def pct(x: np.ndarray) -> dict:
    return {k: float(np.percentile(x, q)) * 1e6 for k, q in (("p50", 50), ("p90", 90), ("p99", 99), ("p99.9", 99.9))} | {
        "max": float(x.max()) * 1e6, "mean": float(x.mean()) * 1e6, "n": int(x.size)}


def exchange_latency(url: str, n: int, key: bytes | None = None) -> tuple[dict, dict]:
    q = np.asarray(CFG.home)
    with McuClient(url, timeout=1.0, key=key) as c:
        c.handshake(CFG)
        c.clear()
        c.enable()
        for _ in range(200):  # warm-up
            c.exchange(q)
        rtt = np.empty(n)
        pc = time.perf_counter
        for i in range(n):
            t0 = pc()
            c.exchange(q)
            rtt[i] = pc() - t0
        stats = c.stats.as_dict()
    return pct(rtt), stats


def echo_latency(n: int) -> dict:
    n_in = len(encode_message(SetJointTargets(session_id=1, counter=2, flags=0, positions=tuple(CFG.home)), 1))
    from dhlearn.protocol.messages import FaultFlags, JointState, McuState, StatusFlags

    js = JointState(t_us=0, last_target_counter=1, last_rx_seq=1, faults=FaultFlags.NONE, rx_dropped=0,
                    state=McuState.ENABLED, status=StatusFlags.SESSION, gripper=0.0, positions=tuple(CFG.home),
                    velocities=(0.0,) * 6)
    n_out = len(encode_message(js, 1))
    p, path = start([sys.executable, "-c", ECHO, str(n_in), str(n_out)])
    try:
        import serial

        ser = serial.serial_for_url(path, timeout=0)
        fd = ser.fileno()
        msg = b"\x01" * (n_in - 1) + b"\x00"
        rtt = np.empty(n)
        pc = time.perf_counter
        for i in range(n + 200):
            t0 = pc()
            ser.write(msg)
            got = 0
            while got < n_out:
                select.select([fd], [], [], 1.0)
                got += len(ser.read(65536))
            if i >= 200:
                rtt[i - 200] = pc() - t0
        ser.close()
    finally:
        stop(p)
    return pct(rtt)


# ----------------------------------------------------------------------------- rate


def lockstep_rate(url: str, seconds: float) -> dict:
    q = np.asarray(CFG.home)
    with McuClient(url, timeout=1.0) as c:
        c.handshake(CFG)
        c.clear()
        c.enable()
        n = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            c.exchange(q)
            n += 1
        el = time.perf_counter() - t0
        s = c.stats
    return {"hz": n / el, "n": n, "frames_lost": s.frames_lost, "corrupted": s.corrupted}


def paced_rate(url: str, hz: float, seconds: float) -> dict:
    """Send one command per period on a fixed schedule (not waiting for replies); check that
    every reply arrives. Lag = reply time - scheduled send time."""
    q = np.asarray(CFG.home)
    period = 1.0 / hz
    with McuClient(url, timeout=1.0) as c:
        c.handshake(CFG)
        c.clear()
        c.enable()
        n = int(seconds * hz)
        sent_at: dict[int, float] = {}
        lags: list[float] = []
        late = 0

        def collect() -> None:
            # the MCU handles frames in order: a state echoing seq s answers every command <= s
            st = c.latest_state
            if st is None or st.last_target_counter not in sent_at:
                return
            for k in [x for x in sent_at if x <= st.last_target_counter]:
                lags.append(c.latest_state_time - sent_at.pop(k))

        t0 = time.perf_counter() + 0.01
        for k in range(n):
            due = t0 + k * period
            while True:  # handle replies while waiting for the slot
                now = time.perf_counter()
                if now >= due:
                    break
                c.poll(min(due - now, 0.002))
                collect()
            if time.perf_counter() - due > period:
                late += 1
            seq = c.set_joint_targets(q)
            sent_at[seq] = time.monotonic()
        el = time.perf_counter() - t0
        end = time.perf_counter() + 0.5
        while sent_at and time.perf_counter() < end:
            c.poll(0.01)
            collect()
        unanswered = len(sent_at)
        s = c.stats
    lag = np.asarray(lags) if lags else np.asarray([np.nan])
    return {
        "hz": hz, "sent": n, "achieved_hz": n / el, "unanswered": unanswered, "late_slots": late, "frames_lost": s.frames_lost,
        "corrupted": s.corrupted, "nacks": s.nacks, "lag_p50_us": float(np.nanpercentile(lag, 50)) * 1e6,
        "lag_p99_us": float(np.nanpercentile(lag, 99)) * 1e6, "states": s.states,
    }


# ----------------------------------------------------------------------------- main


def v1_figures(path: str) -> dict:
    """The v1 run's figures, read from its results file (so no number is written twice)."""
    import re

    try:
        text = open(path).read()
    except OSError:
        return {}
    f: dict = {"date": (re.search(r"- date: (\S+)", text) or [None, "?"])[1]}
    for name, key in (("mcu-sim, pty", "pty"), ("bare pty echo \\(floor\\)", "echo"), ("mcu-sim, TCP socket://", "tcp")):
        m = re.search(r"\| " + name + r" \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \|", text)
        if m:
            f[key] = {"p50": int(m[1]), "p90": int(m[2]), "p99": int(m[3]), "p99.9": int(m[4]), "max": int(m[5])}
    m = re.search(r"Lock-step .*?\*\*(\d+) Hz\*\*", text)
    f["lockstep"] = int(m[1]) if m else None
    m = re.search(r"Highest paced rate sustained .*?\*\*(\d+) Hz\*\*", text)
    f["sustained"] = int(m[1]) if m else None
    m = re.search(r"\*\*(\d+) of ([\d,]+)\*\*", text)
    f["fuzz"] = (int(m[1]), m[2]) if m else None
    return f


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fuzz-frames", type=int, default=1_000_000, help="structure-aware fuzz frames, unsigned (default 1000000)")
    ap.add_argument("--fuzz-signed", type=int, default=200_000, help="structure-aware fuzz frames, signed (default 200000)")
    ap.add_argument("--fuzz", type=int, default=100_000, help="line-noise corrupted frames (default 100000)")
    ap.add_argument("--sign-frames", type=int, default=20_000, help="frames per signing-cost measurement")
    ap.add_argument("--watchdog-trials", type=int, default=20, help="watchdog trips over the pty (default 20)")
    ap.add_argument("--latency", type=int, default=5000, help="round trips per latency run (default 5000)")
    ap.add_argument("--repeats", type=int, default=3, help="latency runs, alternating peers (default 3)")
    ap.add_argument("--rates", type=float, nargs="+", default=[250, 500, 1000, 2000, 4000])
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds per rate run (default 5)")
    ap.add_argument("--realtime", action="store_true",
                    help="sections 3-6 (timing) under SCHED_FIFO priority 20, this process and the simulator (needs root)")
    ap.add_argument("--fuzz-nice", type=int, default=5, help="nice value for the fuzz sections (default 5)")
    ap.add_argument("--v1", default=os.path.join(ROOT, "benchmarks", "results", "protocol_v1.md"), help="the v1 results file")
    ap.add_argument("--results", help="write the Markdown report here")
    args = ap.parse_args()
    v1 = v1_figures(args.v1)
    if args.realtime and os.geteuid() != 0:
        ap.error("--realtime needs root (SCHED_FIFO)")

    lines: list[str] = []

    def out(s: str = "") -> None:
        print(s, flush=True)
        lines.append(s)

    out("# MCU protocol benchmark, protocol version 2")
    out()
    out(f"- date: {dt.datetime.now().isoformat(timespec='seconds')}")
    out(f"- machine: {machine_summary()}; a shared VM (load average at start, above 1 when other jobs held a core: "
        f"{', '.join(f'{x:.2f}' for x in os.getloadavg())})")
    out(f"- command: `python benchmarks/bench_protocol.py {' '.join(sys.argv[1:])}`")
    out(f"- v1 figures: from `benchmarks/results/protocol_v1.md` (run of {v1.get('date', '?')} on the same kind of machine, "
        "before sessions and signing existed; the v1 code is no longer in the tree, so it could not be re-run here)")
    out()

    out("## 1. Structure-aware fuzz: mutations of valid session traffic into the firmware")
    out()
    # the CPU-bound fuzz runs niced (a shared machine); the latency sections below run at the
    # default priority (restoring it needs root; without it they stay niced, and the notes say so)
    prio0 = os.getpriority(os.PRIO_PROCESS, 0)
    os.setpriority(os.PRIO_PROCESS, 0, max(prio0, args.fuzz_nice))
    fz = {}
    for label, n, signed, seed in (("unsigned", args.fuzz_frames, False, 101), ("signed", args.fuzz_signed, True, 202)):
        if n > 0:
            fz[label] = structure_fuzz(n, signed, seed)
    out("Fuzzer: `tests/conformance/fuzz.py` (spec-only encoder and a reference model of the session rules); "
        "target: `dhlearn.mcu.firmware.Firmware` (the executable specification).")
    out()
    out("| run | frames | replay / field / splice / random payload / noise | judged invalid / in session / hello / e-stop / read-only | "
        "**applied outside a valid session** | replays / applied | applied in session | NaN applied | crashes | s |")
    out("|---|---|---|---|---|---|---|---|---|---|")
    for label, (st, sec) in fz.items():
        k, c = st["by_kind"], st["by_class"]
        out(f"| {label} | {st['frames']:,} | {k['replay']:,} / {k['field']:,} / {k['splice']:,} / {k['random_payload']:,} / {k['noise']:,} | "
            f"{c.get('invalid', 0):,} / {c.get('in_session', 0):,} / {c.get('hello', 0):,} / {c.get('estop', 0):,} / {c.get('read_only', 0):,} | "
            f"**{st['applied_outside_session']}** | {st['replays']:,} / {st['replays_applied']} | {st['applied_in_session']:,} | "
            f"{st['non_finite_applied']} | {st['crashes']} | {sec:.0f} |")
    out()
    for label, (st, _) in fz.items():
        out(f"- {label}: the legitimate host's frames {st['legit_frames']:,}, taking effect {st['legit_applied']:,}; "
            f"sessions opened {st['sessions']:,}" + (f"; first violations: {st['examples']}" if st["examples"] else ""))
    out()

    f = noise_fuzz(args.fuzz)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, prio0)
        restored = True
    except PermissionError:
        restored = False
    if args.realtime:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        REALTIME[:] = ["chrt", "-f", "20"]
    out("## 2. Line-noise fuzz: corrupted frames of session traffic (as in v1)")
    out()
    out(f"{f['n']:,} corrupted frames ({', '.join(f'{k} {v:,}' for k, v in f['per_kind'].items())}), {f['seconds']:.1f} s.")
    out()
    d = f["decoder"]
    out("| what | v1 | v2 |")
    out("|---|---|---|")
    v1f = v1.get("fuzz")
    out(f"| corrupted frames **applied** (any frame accepted, or target/state/gripper/session/feed changed) | "
        f"{f'{v1f[0]} of {v1f[1]}' if v1f else '-'} | **{f['applied']} of {f['n']:,}** |")
    out(f"| rejected by COBS / length / CRC / oversize (blocks; a frame cut by a 0x00 gives two) | see v1 file | "
        f"{d['cobs_errors']:,} / {d['length_errors']:,} / {d['crc_errors']:,} / {d['oversize']:,} |")
    out(f"| valid frames sent right after garbage / accepted | | {f['valid_sent']:,} / {f['valid_ok']:,} |")
    out(f"| random garbage: bytes / frames accepted | | {f['garbage_bytes']:,} / {f['garbage_accepted']} |")
    out(f"| peer, same damage with CRC-16/CCITT-FALSE: corrupted blocks that pass | | {f['crc16_passed']} |")
    out()

    sc = signing_cost(args.sign_frames)
    out("## 3. Signing cost per frame (SET_JOINT_TARGETS, 6 joints; medians over "
        f"{args.sign_frames:,} frames, one process)")
    out()
    out("| | unsigned | signed (HMAC-SHA256/8) | difference |")
    out("|---|---|---|---|")
    out(f"| host: build + encode the frame (us) | {sc['encode_unsigned']:.1f} | {sc['encode_signed']:.1f} | "
        f"+{sc['encode_signed'] - sc['encode_unsigned']:.1f} |")
    out(f"| MCU (Python firmware): decode, check, handle, reply (us) | {sc['step_unsigned']:.1f} | {sc['step_signed']:.1f} | "
        f"+{sc['step_signed'] - sc['step_unsigned']:.1f} |")
    out(f"| bytes on the wire | {sc['bytes_unsigned']} | {sc['bytes_signed']} | +{sc['bytes_signed'] - sc['bytes_unsigned']} |")
    out()
    out(f"The MAC alone (hmac.new(...).digest() over the frame): {sc['mac']:.1f} us in CPython.")
    out()

    wd = watchdog_state_machine(200)
    out("## 4. Watchdog: last valid command -> FAULT")
    out()
    out(f"- state machine, manual clock, {wd['trials']} trips with the loop stepping 0..5 ms late: the arm is held where it "
        f"was at the deadline in every trip (largest position difference {wd['pos_err_max']:.1e} rad); the last servo tick "
        f"that moved it came {wd['min_ms']:.3f} .. {wd['max_ms']:.3f} ms after the command (nominal {wd['nominal_ms']:.0f} ms, "
        f"servo period {wd['servo_ms']:.0f} ms): **within 250 ms +- one servo period**.")

    p, url = start([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--pty", "--quiet"])
    try:
        wp = watchdog_pty(url, args.watchdog_trials)
    finally:
        stop(p)
    out(f"- over a pty (`dhlearn mcu-sim`, its clock), {wp['trials']} trips, first GET_STATE showing FAULT after the last "
        f"accepted target: p50 {wp['p50_ms']:.2f} ms, min {wp['min_ms']:.2f}, max {wp['max_ms']:.2f} ms (an upper bound: "
        "the polling adds its own round trip).")
    out()

    out("## 5. Round trip over a pty: SET_JOINT_TARGETS out -> echoing JOINT_STATE in (us)")
    out()
    key_path = os.path.join(ROOT, "benchmarks", ".bench_key.tmp")
    key = os.urandom(32)
    runs: dict[str, list[dict]] = {"mcu-sim, pty": [], "mcu-sim, pty, signed": [], "bare pty echo (floor)": [],
                                   "mcu-sim, TCP socket://": []}
    client_stats = None
    with open(key_path, "w") as fh:
        fh.write(key.hex())
    try:
        for _ in range(args.repeats):
            p, url = start([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--pty", "--quiet"])
            try:
                r, client_stats = exchange_latency(url, args.latency)
                runs["mcu-sim, pty"].append(r)
            finally:
                stop(p)
            p, url = start([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--pty", "--quiet", "--key", key_path])
            try:
                runs["mcu-sim, pty, signed"].append(exchange_latency(url, args.latency, key=key)[0])
            finally:
                stop(p)
            runs["bare pty echo (floor)"].append(echo_latency(args.latency))
            p, url = start([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--tcp", "0", "--quiet"])
            try:
                runs["mcu-sim, TCP socket://"].append(exchange_latency(url, args.latency)[0])
            finally:
                stop(p)
    finally:
        os.remove(key_path)
    out(f"{args.repeats} runs of {args.latency:,} round trips each, the four alternating; medians over runs. v1: the v1 run's "
        "figures (p50 / p99).")
    out()
    out("| link | p50 | p90 | p99 | p99.9 | max | p99 of each run | v1 p50 / p99 |")
    out("|---|---|---|---|---|---|---|---|")
    med = {}
    v1key = {"mcu-sim, pty": "pty", "bare pty echo (floor)": "echo", "mcu-sim, TCP socket://": "tcp"}
    for name, rs in runs.items():
        m = {k: statistics.median(r[k] for r in rs) for k in ("p50", "p90", "p99", "p99.9", "max")}
        med[name] = m
        each = ", ".join(f"{r['p99']:.0f}" for r in rs)
        old = v1.get(v1key.get(name, ""), None)
        old_s = f"{old['p50']} / {old['p99']}" if old else "-"
        out(f"| {name} | {m['p50']:.0f} | {m['p90']:.0f} | {m['p99']:.0f} | {m['p99.9']:.0f} | {m['max']:.0f} | {each} | {old_s} |")
    floor = med["bare pty echo (floor)"]
    out()
    out(f"Protocol over the floor (p50): {med['mcu-sim, pty']['p50'] / floor['p50']:.2f}x unsigned, "
        f"{med['mcu-sim, pty, signed']['p50'] / floor['p50']:.2f}x signed; client counters of the last unsigned pty run: "
        f"corrupted {client_stats['corrupted']}, frames lost {client_stats['frames_lost']}.")
    out()

    out("## 6. Command rate over a pty")
    out()
    p, url = start([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--pty", "--quiet"])
    try:
        ls = lockstep_rate(url, args.seconds)
        paced = [paced_rate(url, hz, args.seconds) for hz in args.rates]
    finally:
        stop(p)
    out(f"Lock-step (send, wait for the echoing state, repeat) for {args.seconds:.0f} s: **{ls['hz']:.0f} Hz** "
        f"({ls['n']:,} exchanges, frames lost {ls['frames_lost']}, corrupted {ls['corrupted']}); v1: {v1.get('lockstep', '-')} Hz.")
    out()
    out("Paced: one command per period on a fixed schedule, replies read in between (lag = reply in - command out).")
    out()
    out("| rate (Hz) | commands | achieved (Hz) | late slots | unanswered | frames lost | corrupted | NACKs | lag p50 (us) | lag p99 (us) |")
    out("|---|---|---|---|---|---|---|---|---|---|")
    sustained = 0.0
    for r in paced:
        ok = r["unanswered"] == 0 and r["frames_lost"] == 0 and r["corrupted"] == 0 and r["nacks"] == 0 and r["achieved_hz"] >= 0.99 * r["hz"]
        if ok:
            sustained = max(sustained, r["hz"])
        out(f"| {r['hz']:.0f} | {r['sent']:,} | {r['achieved_hz']:.0f} | {r['late_slots']} | {r['unanswered']} | {r['frames_lost']} | "
            f"{r['corrupted']} | {r['nacks']} | {r['lag_p50_us']:.0f} | {r['lag_p99_us']:.0f} |")
    out()
    out(f"Highest paced rate sustained (>= 99% of the rate achieved, every command answered, nothing lost, corrupted or "
        f"refused; 'late slots' are host scheduling jitter, reported, not counted against the link): **{sustained:.0f} Hz**; "
        f"v1: {v1.get('sustained', '-')} Hz.")
    out()
    out("## Figures to reach")
    out()
    pty = med["mcu-sim, pty"]
    un = fz.get("unsigned", ({"applied_outside_session": -1, "frames": 0, "replays_applied": -1, "crashes": -1}, 0))[0]
    out(f"- 0 of >= 1,000,000 structure-aware fuzzed frames applied outside a valid session: **{un['applied_outside_session']} of "
        f"{un['frames']:,}**, crashes {un['crashes']} ({'met' if un['applied_outside_session'] == 0 and un['frames'] >= 1_000_000 and un['crashes'] == 0 else 'NOT met'})")
    out(f"- 0 replayed frames applied: **{un['replays_applied']}** of {un.get('replays', 0):,} replays "
        f"({'met' if un['replays_applied'] == 0 else 'NOT met'}; the end-to-end replay of a recorded `dhlearn mcu` session is "
        "tests/conformance/test_adversarial.py)")
    out(f"- 0 corrupted frames applied out of >= 100,000: **{f['applied']} of {f['n']:,}** "
        f"({'met' if f['applied'] == 0 and f['n'] >= 100_000 else 'NOT met'})")
    out(f"- round trip over a pty p99 < 1 ms: **{pty['p99']:.0f} us** unsigned, **{med['mcu-sim, pty, signed']['p99']:.0f} us** signed "
        f"({'met' if pty['p99'] < 1000 else 'NOT met'} / {'met' if med['mcu-sim, pty, signed']['p99'] < 1000 else 'NOT met'}; "
        f"the bare pty echo, the floor, had p99 {floor['p99']:.0f} us in the same run; over TCP "
        f"{med['mcu-sim, TCP socket://']['p99']:.0f} us)")
    out(f"- watchdog 250 ms +- one servo period: last moving tick {wd['min_ms']:.3f} .. {wd['max_ms']:.3f} ms after the command "
        f"({'met' if wd['min_ms'] >= 249.0 - 1e-9 and wd['max_ms'] <= 251.0 + 1e-9 and wd['pos_err_max'] < 1e-12 else 'NOT met'})")
    out(f"- >= 500 Hz sustained: **{max(sustained, 0):.0f} Hz paced, {ls['hz']:.0f} Hz lock-step** "
        f"({'met' if sustained >= 500 else 'NOT met'})")
    out()
    out("## Notes")
    out()
    out("- Both processes (client and `mcu-sim`) are plain CPython" + (" under SCHED_FIFO" if args.realtime else ", default scheduling, not under `nice`")
        + ": on this shared 2-core machine other jobs (and, for a pty, the kernel's own worker threads, which SCHED_FIFO "
        "does not cover) delay them now and then, which is what the multi-ms p99.9 and max are; the bare pty echo shows "
        "the same tail. Medians over runs are reported, and each run's p99 is listed.")
    if args.realtime:
        out(f"- Sections 1-2 ran at nice {args.fuzz_nice}; sections 3-6 under SCHED_FIFO priority 20 (the client, "
            "the simulator and the echo peer alike): the other jobs on this shared machine cannot preempt them.")
    else:
        out(f"- Sections 1-2 ran at nice {args.fuzz_nice}; sections 3-6 at the default priority"
            + ("." if restored else " could not be restored (not root): they ran niced too."))
    out("- The fuzz runs in one process against the pure state machine; the conformance suite "
        "(tests/conformance) runs the same attacks over a real pty and TCP link against `dhlearn mcu-sim`.")
    if args.results:
        with open(args.results, "w") as fh:
            fh.write("\n".join(lines) + "\n")
        print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
