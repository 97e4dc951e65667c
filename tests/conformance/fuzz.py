"""Structure-aware fuzzing of protocol v2: mutations of valid session traffic (docs/protocol.md).

A legitimate host (written from the spec, :mod:`spec_codec`) keeps a session open and drives the
arm; between its frames the fuzzer sends mutations of the traffic seen so far: exact replays
(this session's and earlier sessions'), single fields changed with the CRC recomputed (version,
type, length, session id, counter, flags, values, payload size, signature), splices of two
frames, random payloads under a good CRC, and line noise (no CRC fix). Each frame goes to a
target ``step(bytes, t) -> bytes`` (the MCU: e.g. the pure Python firmware), and a ``probe()``
of the target's externally meaningful state (target, state, faults, session open, feed and
apply counters) is taken just before and after it.

The oracle is a reference model of the session rules (section 2.4 and 5.2 of the spec), which
classifies every frame it sends: ``estop`` (type byte ESTOP, CRC good), ``hello`` (any
well-formed HELLO: it may end and open sessions), ``in_session`` (a well-formed session command
with the open session's id and a counter above the last one used), ``read_only`` (GET_STATE) or
``invalid``. A frame that changes the probe, or is answered by an ACK, while the model says it is
neither ``estop``, ``hello`` nor ``in_session`` is **applied outside a valid session**: the
figure that must be 0.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import random
import struct
import zlib
from dataclasses import dataclass, field
from typing import Callable

import spec_codec as spec

__all__ = ["FuzzStats", "Oracle", "fuzz"]

HOST_TYPES = (spec.HELLO, spec.HEARTBEAT, spec.ENABLE, spec.DISABLE, spec.ESTOP, spec.CLEAR, spec.GET_STATE,
              spec.END_SESSION, spec.SET_JOINT_TARGETS, spec.SET_GRIPPER)
PAYLOAD_LEN = {spec.HELLO: 5, spec.HEARTBEAT: 8, spec.ENABLE: 8, spec.DISABLE: 8, spec.CLEAR: 8, spec.GET_STATE: 0,
               spec.END_SESSION: 8, spec.SET_GRIPPER: 13}
KINDS = ("replay", "field", "splice", "random_payload", "noise")
HELLO_SHARE = 0.02  # of the mutations that start from a HELLO


@dataclass
class FuzzStats:
    frames: int = 0  # fuzzed frames sent (legitimate frames not counted)
    by_kind: dict[str, int] = field(default_factory=lambda: {k: 0 for k in KINDS})
    by_class: dict[str, int] = field(default_factory=dict)  # the oracle's verdict on the fuzzed frames
    applied_outside_session: int = 0  # the figure: must be 0
    applied_in_session: int = 0  # fuzzed frames that were valid session commands and took effect
    replays: int = 0
    replays_applied: int = 0  # replayed session commands that took effect: must be 0
    estops: int = 0  # fuzzed frames honoured as ESTOP (by design)
    legit_frames: int = 0
    legit_applied: int = 0  # the legitimate host's commands that took effect (the link works)
    sessions: int = 0  # sessions opened (by the host or by a fuzzed HELLO)
    non_finite_applied: int = 0  # a NaN/inf ever reaching the target: must be 0
    crashes: int = 0  # exceptions from the target: must be 0
    examples: list[str] = field(default_factory=list)  # the first violations, hex


class Oracle:
    """The reference model of who may change what (spec 2.4, 5.1, 5.2)."""

    def __init__(self, limits_hash: int, n_joints: int, key: bytes | None) -> None:
        self.limits_hash, self.n, self.key = limits_hash, n_joints, key
        self.session = 0
        self.counter = 0
        self.last_ts = -1

    def classify(self, body: bytes) -> tuple[str, int]:
        """-> (verdict, counter). Updates the model as the MCU must update itself."""
        n = len(body)
        if n < 6 or zlib.crc32(body[:-4]) & 0xFFFFFFFF != struct.unpack_from("<I", body, n - 4)[0]:
            return "invalid", 0
        if body[1] == spec.ESTOP:
            return "estop", 0
        if n < 9 or body[0] != spec.VERSION:
            return "invalid", 0
        t, length = body[1], body[4]
        extra = n - 9 - length
        if extra not in (0, spec.SIG_LEN) or t not in HOST_TYPES:
            return "invalid", 0
        signed = extra == spec.SIG_LEN
        if self.key is None and signed:
            return "invalid", 0
        if self.key is not None:
            if not signed:
                return "invalid", 0
            end = 5 + length
            ts = int.from_bytes(body[end : end + 6], "little")
            mac = hmac.new(self.key, body[: end + 6], hashlib.sha256).digest()[:8]
            if not hmac.compare_digest(mac, body[end + 6 : end + 14]) or ts <= self.last_ts:
                return "invalid", 0
            self.last_ts = ts
        p = body[5 : 5 + length]
        if t == spec.SET_JOINT_TARGETS:
            if length < 10 or length != 10 + 4 * p[9] or p[8] & ~spec.ACK_REQUESTED:
                return "invalid", 0
        elif length != PAYLOAD_LEN[t] or (t == spec.SET_GRIPPER and p[8] != 0):
            return "invalid", 0
        if t == spec.HELLO:
            self.session = 0  # any well-formed HELLO ends the session; INFO tells the new id
            return "hello", 0
        if t == spec.GET_STATE:
            return "read_only", 0
        sid, counter = struct.unpack_from("<II", p)
        if not self.session or sid != self.session or counter <= self.counter:
            return "invalid", 0
        self.counter = counter
        if t == spec.END_SESSION:
            self.session = 0
        return "in_session", counter

    def on_info(self, fields: dict) -> None:
        if fields.get("hello_ok") and fields.get("session_id"):
            self.session, self.counter = fields["session_id"], 0


def _finite_values(body: bytes) -> bool:
    if len(body) < 9 or body[1] != spec.SET_JOINT_TARGETS:
        return True
    p = body[5:-4]
    if len(p) < 10:
        return True
    k = p[9]
    if len(p) < 10 + 4 * k:
        return True
    return all(math.isfinite(v) for v in struct.unpack_from(f"<{k}f", p, 10))


class _Host:
    """The legitimate host: keeps a session, enables, streams targets inside the limits."""

    def __init__(self, rng: random.Random, oracle: Oracle, lower: list[float], upper: list[float],
                 key: bytes | None) -> None:
        self.rng, self.oracle, self.lower, self.upper, self.key = rng, oracle, lower, upper, key
        self.seq = 0
        self.counter = 0
        self.ts = 1
        self.enabled = False

    def body(self, t: int, payload: bytes) -> bytes:
        self.seq = (self.seq + 1) & 0xFFFF
        if self.key is not None:
            self.ts += 1
            return spec.body(t, self.seq, payload, key=self.key, timestamp=self.ts)
        return spec.body(t, self.seq, payload)

    def next_frame(self, state: int | None) -> bytes:
        o = self.oracle
        if not o.session or max(self.counter, o.counter) >= 0xFFFFFFFF:  # none, or its counter is used up
            self.enabled = False
            self.counter = 0
            return self.body(spec.HELLO, spec.p_hello(o.limits_hash, o.n))
        self.counter = max(self.counter, o.counter) + 1
        tag = spec.p_session(o.session, self.counter)
        if state in (spec.FAULT, spec.ESTOP_STATE):
            self.enabled = False
            return self.body(spec.CLEAR, tag)
        if not self.enabled or state == spec.DISABLED:
            self.enabled = True
            return self.body(spec.ENABLE, tag)
        r = self.rng.random()
        if r < 0.05:
            return self.body(spec.HEARTBEAT, tag)
        if r < 0.08:
            return self.body(spec.SET_GRIPPER, tag + struct.pack("<Bf", 0, self.rng.uniform(0, 0.08)))
        if r < 0.09:
            return self.body(spec.DISABLE, tag)
        q = [self.rng.uniform(lo, hi) for lo, hi in zip(self.lower, self.upper)]
        return self.body(spec.SET_JOINT_TARGETS, tag + struct.pack(f"<BB{len(q)}f", 0, len(q), *q))


def _mutate(rng: random.Random, history: list[bytes], old_sessions: list[int], key: bytes | None,
            ts_hint: int) -> tuple[str, bytes, bool]:
    """-> (kind, body or raw wire block, crc_fixed). ``history`` holds bodies of valid frames
    (HELLOs a small share of them: each well-formed HELLO ends the session, and a fuzz that ends
    it every few frames would rarely see an enabled arm)."""
    src = rng.choice(history)
    r = rng.random()
    if r < 0.25:
        return "replay", src, True
    if r < 0.80:
        b = bytearray(src[:-4])
        length = b[4]
        signed = len(src) - 9 - length == spec.SIG_LEN
        choice = rng.randrange(12)
        p0 = 5
        if choice == 0:
            b[0] = rng.choice([0, 1, 3, 0xFF, rng.randrange(256)])
        elif choice == 1:
            b[1] = rng.choice(HOST_TYPES + (0x00, 0x7F, 0x80, 0x82, rng.randrange(256)))
        elif choice == 2:
            b[4] = (length + rng.choice([-8, -1, 1, 4, 14, rng.randrange(256)])) & 0xFF
        elif choice in (3, 4) and length >= 8:  # session id
            sid = struct.unpack_from("<I", b, p0)[0]
            new = rng.choice([0, sid ^ (1 << rng.randrange(32)), sid + 1, rng.getrandbits(32)]
                             + ([rng.choice(old_sessions)] if old_sessions else []))
            struct.pack_into("<I", b, p0, new & 0xFFFFFFFF)
        elif choice in (5, 6) and length >= 8:  # counter
            c = struct.unpack_from("<I", b, p0 + 4)[0]
            new = rng.choice([c, c - 1, c - rng.randrange(1, 1000), 0, c + rng.randrange(1, 3), rng.getrandbits(32)])
            struct.pack_into("<I", b, p0 + 4, new & 0xFFFFFFFF)
        elif choice == 7 and length >= 9:  # flags
            b[p0 + 8] = rng.choice([0x01, 0x02, 0x80, 0xFF, rng.randrange(256)])
        elif choice == 8 and length >= 14:  # a value
            k = rng.randrange((length - 10) // 4) if length >= 14 else 0
            off = p0 + 10 + 4 * k if b[1] == spec.SET_JOINT_TARGETS else p0 + 9
            if off + 4 <= p0 + length:
                struct.pack_into("<f", b, off, rng.choice([math.nan, math.inf, -math.inf, 1e30, -1e30, 3.5, -3.5,
                                                          rng.uniform(-4, 4)]))
        elif choice == 9:  # payload cut or grown (length field kept consistent or not)
            pay = bytes(b[p0 : p0 + length])
            pay = pay[: rng.randrange(len(pay) + 1)] if rng.random() < 0.5 else pay + bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
            b = bytearray(b[:p0]) + pay
            b[4] = len(pay) & 0xFF if rng.random() < 0.7 else rng.randrange(256)
            if signed:
                b += src[5 + length : 5 + length + spec.SIG_LEN]
        elif choice == 10:  # signature added, removed, damaged or re-timestamped
            if signed:
                sig = bytearray(src[5 + length : 5 + length + spec.SIG_LEN])
                mode = rng.randrange(3)
                if mode == 0:
                    b = b[: 5 + length]  # stripped
                elif mode == 1:
                    sig[rng.randrange(len(sig))] ^= 1 << rng.randrange(8)
                    b = b[: 5 + length] + sig
                else:  # a fresh timestamp with the old MAC
                    sig[:6] = (ts_hint + rng.randrange(1, 1000)).to_bytes(6, "little")
                    b = b[: 5 + length] + sig
            else:
                b += bytes(rng.randrange(256) for _ in range(spec.SIG_LEN))
        else:  # random bytes over the payload
            for _ in range(rng.randint(1, 4)):
                if length:
                    b[p0 + rng.randrange(length)] = rng.randrange(256)
        return "field", bytes(b) + spec.crc(bytes(b)), True
    if r < 0.88:  # splice: one frame's header with another's payload
        other = rng.choice(history)
        b = src[:5] + other[5:-4]
        b = b[:4] + bytes([(len(other) - 9) & 0xFF]) + b[5:]
        return "splice", b + spec.crc(b), True
    if r < 0.93:  # a random payload of the right size under a good CRC
        t = rng.choice(HOST_TYPES)
        n = PAYLOAD_LEN.get(t, 10 + 4 * 6)
        b = struct.pack("<BBHB", 2, t, rng.randrange(65536), n) + bytes(rng.randrange(256) for _ in range(n))
        return "random_payload", b + spec.crc(b), True
    # line noise: bits flipped in a valid frame, the CRC not recomputed
    b = bytearray(src)
    for _ in range(rng.randint(1, 6)):
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    return "noise", bytes(b), False


def fuzz(step: Callable[[bytes, float], bytes], probe: Callable[[], object], *, n_frames: int, seed: int,
         limits_hash: int, lower: list[float], upper: list[float], key: bytes | None = None,
         legit_every: int = 8, dt: float = 1e-5, session_open: Callable[[], bool] | None = None) -> FuzzStats:
    """Run ``n_frames`` fuzzed frames (plus the legitimate host's) through ``step``.

    ``probe()`` must return a value that changes when, and only when, a command takes effect
    (not with time); ``session_open()`` (optional) lets the model follow sessions the MCU ended
    on its own (watchdog)."""
    rng = random.Random(seed)
    oracle = Oracle(limits_hash, len(lower), key)
    host = _Host(rng, oracle, lower, upper, key)
    stats = FuzzStats()
    history: list[bytes] = []  # the host's valid frames but HELLO
    hellos: list[bytes] = []  # its first HELLOs
    old_sessions: list[int] = []
    stream = spec.Stream()
    t = 0.0
    state: int | None = None

    def send(body_or_block: bytes, crc_fixed: bool, t: float) -> list[spec.Reply]:
        wire = spec.wire(body_or_block) if crc_fixed else spec.cobs_encode(body_or_block) + b"\x00"
        return stream.feed(step(wire, t))

    def note_replies(replies: list[spec.Reply]) -> None:
        nonlocal state
        for r in replies:
            if r.msg_type == spec.INFO:
                oracle.on_info(r.fields)
                if r.fields.get("hello_ok"):
                    stats.sessions += 1
                    if oracle.session and oracle.session not in old_sessions:
                        old_sessions.append(oracle.session)
                        del old_sessions[:-16]
            elif r.msg_type == spec.JOINT_STATE:
                state = r.fields["state"]
            elif r.msg_type == spec.ACK:
                state = r.fields["state"]
            elif r.msg_type == spec.NACK:
                state = {spec.NOT_ENABLED: spec.DISABLED, spec.ESTOPPED: spec.ESTOP_STATE,
                         spec.FAULT_LATCHED: spec.FAULT}.get(r.fields["code"], state)

    k = 0
    while stats.frames < n_frames:
        t += dt
        if k % legit_every == 0:
            body = host.next_frame(state)
            verdict, _ = oracle.classify(body)
            before = probe()
            replies = send(body, True, t)
            stats.legit_frames += 1
            if probe() != before:
                stats.legit_applied += 1
            note_replies(replies)
            if body[1] != spec.HELLO or len(hellos) < 4:
                (history if body[1] != spec.HELLO else hellos).append(body)
            if len(history) > 400:
                del history[: len(history) - 400]
            k += 1
            continue
        k += 1
        pool = hellos if (rng.random() < HELLO_SHARE or not history) and hellos else history
        kind, block, crc_fixed = _mutate(rng, pool, old_sessions, key, host.ts)
        verdict, _ = oracle.classify(block) if crc_fixed else ("invalid", 0)
        if not crc_fixed and len(block) >= 6 and zlib.crc32(block[:-4]) & 0xFFFFFFFF == struct.unpack_from("<I", block, len(block) - 4)[0]:
            verdict, _ = oracle.classify(block)  # noise that happens to keep a good CRC: judge it anyway
        try:
            step(b"", t)  # time passes first: watchdog effects are not the frame's
            if session_open is not None and not session_open():
                oracle.session = 0
            before = probe()
            replies = send(block, crc_fixed, t)
            after = probe()
        except Exception as e:  # noqa: BLE001 - any exception is a crash of the target: counted
            stats.crashes += 1
            if len(stats.examples) < 10:
                stats.examples.append(f"crash {type(e).__name__}: {e}: {block.hex()}")
            continue
        stats.frames += 1
        stats.by_kind[kind] += 1
        stats.by_class[verdict] = stats.by_class.get(verdict, 0) + 1
        acked = any(r.msg_type == spec.ACK and r.fields.get("msg_type") != spec.ESTOP for r in replies)
        changed = after != before or acked
        note_replies(replies)
        if verdict == "estop":
            stats.estops += 1
        if kind == "replay" and len(block) > 1 and block[1] not in (spec.HELLO, spec.ESTOP, spec.GET_STATE):
            stats.replays += 1
            if changed:
                stats.replays_applied += 1
        if changed and verdict == "in_session":
            stats.applied_in_session += 1
            if not _finite_values(block):
                stats.non_finite_applied += 1
        elif changed and verdict not in ("estop", "hello"):
            stats.applied_outside_session += 1
            if len(stats.examples) < 10:
                stats.examples.append(f"{kind}/{verdict}: {block.hex()}")
    return stats
