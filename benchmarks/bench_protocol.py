"""The MCU link: fuzzing, round-trip latency over a pty, and the highest sustainable rate.

1. Fuzz: >= 100,000 corrupted frames (bit flips, byte changes, insertions, deletions,
   truncations, bursts, splices of two frames) into the firmware state machine, each followed by
   a delimiter, with a valid frame after every 10 to prove resynchronisation. A corrupted frame is
   "applied" if the firmware accepted any frame from it or its target, state, gripper or
   handshake changed. Peer, side by side on the same kinds of damage: the same framing with
   CRC-16/CCITT-FALSE (binascii.crc_hqx) in place of CRC-32, counting corrupted bodies that pass.
2. Latency: `dhlearn mcu-sim --pty` in its own process, the client sends SET_JOINT_TARGETS and
   waits for the JOINT_STATE that echoes its seq (command out -> state in). Peers on the same
   run: a bare pty echo process (the OS + Python floor: same byte counts, no protocol), and the
   simulator over TCP (socket://).
3. Rate: lock-step exchange as fast as possible, and paced command streams at fixed rates (each
   command's reply must arrive, no sequence gaps).

    python benchmarks/bench_protocol.py                           # quick look
    python benchmarks/bench_protocol.py --results benchmarks/results/protocol.md

Run it without `nice`: under nice the other jobs on a shared machine preempt the two processes
and the latency tail measures the scheduler (about 5 ms p99 here), not the link.
"""

from __future__ import annotations

import argparse
import binascii
import datetime as dt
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

CFG = load_robot_config("paper6r")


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


def random_message(rng: random.Random):  # type: ignore[no-untyped-def]
    r = rng.random()
    if r < 0.7:
        return SetJointTargets(tuple(rng.uniform(lo, hi) for lo, hi in zip(CFG.lower, CFG.upper)))
    return rng.choice([Clear(), Enable(), Disable(), Estop(), Hello(rng.getrandbits(32), 6), SetGripper(rng.uniform(0, 0.08))])


def crc16_frame(msg, seq: int) -> bytes:  # type: ignore[no-untyped-def]
    """The peer framing: same header and COBS, CRC-16/CCITT-FALSE (2 bytes) instead of CRC-32."""
    payload = msg.pack()
    head = struct.pack("<BBHB", 1, int(msg.TYPE), seq, len(payload)) + payload
    return cobs.encode(head + struct.pack("<H", binascii.crc_hqx(head, 0xFFFF)))


def crc16_accepts(block: bytes) -> bool:
    try:
        body = cobs.decode(block)
    except cobs.CobsError:
        return False
    if len(body) < 7 or len(body) != 5 + body[4] + 2:
        return False
    return struct.unpack_from("<H", body, len(body) - 2)[0] == binascii.crc_hqx(body[:-2], 0xFFFF)


def fuzz(n: int, seed: int = 2026) -> dict:
    rng = random.Random(seed)
    rng16 = random.Random(seed + 1)
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0, watchdog_periods=10**7), now=0.0)
    t = 0.0
    seq = 0

    def good(msg) -> bytes:  # type: ignore[no-untyped-def]
        nonlocal seq
        w = encode_message(msg, seq)
        seq = (seq + 1) & 0xFFFF
        return w

    fw.step(good(Hello(CFG.limits_hash(), 6)), t)
    fw.step(good(Enable()), t)
    fw.step(good(SetJointTargets(tuple(CFG.home))), t)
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
        before = (fw.counters.rx_frames, fw.target.tobytes(), fw.state, fw.faults, fw.gripper_target, fw.handshaken)
        t += 1e-4
        fw.step(bad + b"\x00", t)
        after = (fw.counters.rx_frames, fw.target.tobytes(), fw.state, fw.faults, fw.gripper_target, fw.handshaken)
        per_kind[kind] += 1
        if after != before:
            applied += 1
        # the peer: same message, same kind of damage, CRC-16
        enc16 = crc16_frame(msg, seq)
        bad16 = corrupt(rng16, enc16, enc16[::-1], kind)
        crc16_passed += sum(crc16_accepts(b) for b in bad16.split(b"\x00") if b)
        if i % 10 == 9:  # a valid frame: must be accepted right after the garbage
            q = tuple(rng.uniform(lo, hi) for lo, hi in zip(CFG.lower, CFG.upper))
            k0 = fw.counters.targets_applied
            if fw.state.name != "ENABLED" or not fw.handshaken:  # keep it in the state that moves
                fw.step(good(Hello(CFG.limits_hash(), 6)) + good(Clear()) + good(Enable()), t)
            fw.step(good(SetJointTargets(q)), t)
            valid_sent += 1
            valid_ok += fw.counters.targets_applied == k0 + 1
    elapsed = time.perf_counter() - t0
    frame_stats = fw.decoder.stats.as_dict()
    # replays: exact copies of older valid SET_JOINT_TARGETS frames (not corruption; refused by seq)
    fw.step(good(Clear()) + good(Enable()), t)
    history = []
    for _ in range(200):
        w = good(SetJointTargets(tuple(rng.uniform(lo, hi) for lo, hi in zip(CFG.lower, CFG.upper))))
        fw.step(w, t)
        history.append(w)
    replays = replay_applied = 0
    for _ in range(2000):
        before = fw.target.tobytes()
        fw.step(rng.choice(history), t)
        replays += 1
        replay_applied += fw.target.tobytes() != before
    # plain random garbage, in random chunks
    garbage_bytes = 0
    frames_before = fw.counters.rx_frames
    for _ in range(2000):
        chunk = rng.randbytes(rng.randrange(1, 2000))
        garbage_bytes += len(chunk)
        t += 1e-4
        fw.step(chunk, t)
    fw.step(b"\x00", t)
    return {
        "n": n, "applied": applied, "per_kind": dict(per_kind), "valid_sent": valid_sent, "valid_ok": valid_ok,
        "crc16_passed": crc16_passed, "seconds": elapsed, "decoder": frame_stats,
        "replays": replays, "replay_applied": replay_applied, "garbage_bytes": garbage_bytes, "garbage_accepted": fw.counters.rx_frames - frames_before,
    }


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


def start(cmd: list[str]) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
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


def exchange_latency(url: str, n: int) -> tuple[dict, dict]:
    q = np.asarray(CFG.home)
    with McuClient(url, timeout=1.0) as c:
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
    n_in = len(encode_message(SetJointTargets(tuple(CFG.home)), 1))
    from dhlearn.protocol.messages import FaultFlags, JointState, McuState, StatusFlags

    js = JointState(0, 1, 1, FaultFlags.NONE, 0, McuState.ENABLED, StatusFlags.NONE, 0.0, CFG.home, (0.0,) * 6)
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
            if st is None or st.last_target_seq not in sent_at:
                return
            for seq in [x for x in sent_at if (st.last_target_seq - x) & 0xFFFF < 0x8000]:
                lags.append(c.latest_state_time - sent_at.pop(seq))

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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fuzz", type=int, default=100_000, help="corrupted frames (default 100000)")
    ap.add_argument("--latency", type=int, default=5000, help="round trips per latency run (default 5000)")
    ap.add_argument("--repeats", type=int, default=3, help="latency runs, alternating peers (default 3)")
    ap.add_argument("--rates", type=float, nargs="+", default=[250, 500, 1000, 2000, 4000])
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds per rate run (default 5)")
    ap.add_argument("--results", help="write the Markdown report here")
    args = ap.parse_args()

    lines: list[str] = []

    def out(s: str = "") -> None:
        print(s, flush=True)
        lines.append(s)

    out("# MCU protocol benchmark")
    out()
    out(f"- date: {dt.datetime.now().isoformat(timespec='seconds')}")
    out(f"- machine: {machine_summary()}; a shared VM (load average at start, above 1 when other jobs held a core: "
        f"{', '.join(f'{x:.2f}' for x in os.getloadavg())})")
    out(f"- command: `python benchmarks/bench_protocol.py {' '.join(sys.argv[1:])}`")
    out()

    f = fuzz(args.fuzz)
    out("## 1. Fuzz: corrupted frames into the firmware")
    out()
    out(f"{f['n']:,} corrupted frames ({', '.join(f'{k} {v:,}' for k, v in f['per_kind'].items())}), "
        f"{f['seconds']:.1f} s.")
    out()
    d = f["decoder"]
    out("| what | count |")
    out("|---|---|")
    out(f"| corrupted frames **applied** (any frame accepted, or target/state/gripper/handshake changed) | **{f['applied']}** |")
    out(f"| rejected by COBS / length / CRC / oversize (blocks; a frame cut by a 0x00 gives two) | "
        f"{d['cobs_errors']:,} / {d['length_errors']:,} / {d['crc_errors']:,} / {d['oversize']:,} |")
    out(f"| valid frames sent right after garbage / accepted | {f['valid_sent']:,} / {f['valid_ok']:,} |")
    out(f"| replays of older valid SET_JOINT_TARGETS frames / applied | {f['replays']:,} / {f['replay_applied']} |")
    out(f"| random garbage: bytes / frames accepted | {f['garbage_bytes']:,} / {f['garbage_accepted']} |")
    out(f"| peer, same damage with CRC-16/CCITT-FALSE: corrupted blocks that pass | {f['crc16_passed']} |")
    out()

    out("## 2. Round trip over a pty: SET_JOINT_TARGETS out -> echoing JOINT_STATE in (us)")
    out()
    runs: dict[str, list[dict]] = {"mcu-sim, pty": [], "bare pty echo (floor)": [], "mcu-sim, TCP socket://": []}
    client_stats = None
    for _ in range(args.repeats):
        p, url = start([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--pty", "--quiet"])
        try:
            r, client_stats = exchange_latency(url, args.latency)
            runs["mcu-sim, pty"].append(r)
        finally:
            stop(p)
        runs["bare pty echo (floor)"].append(echo_latency(args.latency))
        p, url = start([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--tcp", "0", "--quiet"])
        try:
            runs["mcu-sim, TCP socket://"].append(exchange_latency(url, args.latency)[0])
        finally:
            stop(p)
    out(f"{args.repeats} runs of {args.latency:,} round trips each, the three alternating; medians over runs.")
    out()
    out("| link | p50 | p90 | p99 | p99.9 | max | p99 of each run |")
    out("|---|---|---|---|---|---|---|")
    med = {}
    for name, rs in runs.items():
        m = {k: statistics.median(r[k] for r in rs) for k in ("p50", "p90", "p99", "p99.9", "max")}
        med[name] = m
        each = ", ".join(f"{r['p99']:.0f}" for r in rs)
        out(f"| {name} | {m['p50']:.0f} | {m['p90']:.0f} | {m['p99']:.0f} | {m['p99.9']:.0f} | {m['max']:.0f} | {each} |")
    floor = med["bare pty echo (floor)"]
    out()
    out(f"Protocol over the floor (p50): {med['mcu-sim, pty']['p50'] / floor['p50']:.2f}x; "
        f"client counters of the last pty run: corrupted {client_stats['corrupted']}, frames lost {client_stats['frames_lost']}.")
    out()

    out("## 3. Command rate over a pty")
    out()
    p, url = start([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--pty", "--quiet"])
    try:
        ls = lockstep_rate(url, args.seconds)
        paced = [paced_rate(url, hz, args.seconds) for hz in args.rates]
    finally:
        stop(p)
    out(f"Lock-step (send, wait for the echoing state, repeat) for {args.seconds:.0f} s: **{ls['hz']:.0f} Hz** "
        f"({ls['n']:,} exchanges, frames lost {ls['frames_lost']}, corrupted {ls['corrupted']}).")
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
    out(f"Highest paced rate sustained (>= 99% of the rate achieved, every command answered, nothing lost, corrupted or refused; 'late slots' are commands the host process sent more than one period after their slot: host scheduling jitter on the shared CPU, reported, not counted against the link): "
        f"**{sustained:.0f} Hz**.")
    out()
    out("## Figures to reach")
    out()
    pty = med["mcu-sim, pty"]
    out(f"- 0 corrupted frames applied out of >= 100,000: **{f['applied']} of {f['n']:,}** "
        f"({'met' if f['applied'] == 0 and f['n'] >= 100_000 else 'NOT met'})")
    out(f"- round trip over a pty p99 < 1 ms: **{pty['p99']:.0f} us** ({'met' if pty['p99'] < 1000 else 'NOT met'})")
    out(f"- >= 500 Hz sustained: **{max(sustained, 0):.0f} Hz paced, {ls['hz']:.0f} Hz lock-step** "
        f"({'met' if sustained >= 500 else 'NOT met'})")
    out()
    out("## Notes")
    out()
    out("- Both processes (client and `mcu-sim`) are plain CPython, default scheduling, not under `nice`: on this "
        "shared 2-core machine other jobs preempt them now and then, which is what the multi-ms p99.9 and max (and "
        "the runs with a multi-ms p99) are; the bare pty echo shows the same tail. Medians over runs are reported, "
        "and each run's p99 is listed.")
    out("- SCHED_FIFO (`chrt -f 50`) for both processes was tried and made the tail worse on this VM.")
    out("- Frames lost at the highest rates are replies the simulator dropped on purpose when the host stopped "
        "reading for a while (its output backlog is capped at 2 KiB so stale states never pile up); the client "
        "counts them as sequence gaps.")
    if args.results:
        with open(args.results, "w") as fh:
            fh.write("\n".join(lines) + "\n")
        print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
