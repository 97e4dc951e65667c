/* Fuzz of the firmware core in the host build (ASan + UBSan): random and structure-aware frames.
 *
 *   dhl_fuzz N SEED    feeds N attacker frames; exit 0 iff no invariant broke
 *
 * A legitimate host holds a real session (HELLO, reads the id from INFO, ENABLE, targets at
 * increasing counters, re-opening the session whenever the attacker ends it). Between its
 * commands the attacker sends frames built from recorded traffic of *other* sessions (their
 * session ids and counters, signed and unsigned, every message type) and mutated in a
 * structure-aware way: fields rewritten (session id, counter, version, type, length, flags,
 * values), bytes flipped, truncated, extended, spliced, with the CRC recomputed most of the time
 * so that the frame reaches the state machine; plus plain random bytes with delimiters.
 *
 * Invariants, checked around every attacker frame: it applies nothing (no target, no gripper
 * target, no ENABLE, no CLEAR of a latched fault: the attacker never holds the session; an
 * e-stop is allowed, it is fail-safe), the joints stay finite and inside their limits, the
 * decoder's buffer stays bounded. The sanitizers catch any out-of-bounds access or undefined
 * behaviour and abort. Prints one summary line. */
#include <inttypes.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "dhl_config.h"
#include "dhl_crc32.h"
#include "dhl_host.h"
#include "dhl_mcu.h"
#include "dhl_sha256.h"

static uint64_t rs;
static uint32_t rnd(void)
{
    rs ^= rs << 13; rs ^= rs >> 7; rs ^= rs << 17; /* xorshift64 */
    return (uint32_t)(rs >> 16);
}
static uint32_t below(uint32_t n) { return n ? rnd() % n : 0; }

static uint32_t mcu_entropy(void *ctx)
{
    (void)ctx;
    return rnd() ^ 0xA5A5A5A5u;
}

static dhl_mcu_t mcu;
static host_sink_t sink;
static uint64_t now_us = 1000;

/* ------------------------------------------------------------------ frame building */

typedef struct {
    uint8_t b[DHL_MAX_BODY];
    size_t n;
} body_t;

static void finish_crc(body_t *f)
{
    dhl_put_u32(f->b + f->n - DHL_CRC_LEN, dhl_crc32(f->b, f->n - DHL_CRC_LEN));
}

static const uint8_t KEY[32] = {0x20, 0x21, 0x22, 0x23, 0x24, 0x25, 0x26, 0x27, 0x28, 0x29, 0x2a,
                                0x2b, 0x2c, 0x2d, 0x2e, 0x2f, 0x30, 0x31, 0x32, 0x33, 0x34, 0x35,
                                0x36, 0x37, 0x38, 0x39, 0x3a, 0x3b, 0x3c, 0x3d, 0x3e, 0x3f};

static void make_body(body_t *f, uint8_t type, uint16_t seq, const uint8_t *p, size_t len, int sign)
{
    f->b[0] = DHL_PROTOCOL_VERSION;
    f->b[1] = type;
    dhl_put_u16(f->b + 2, seq);
    f->b[4] = (uint8_t)len;
    memcpy(f->b + DHL_HEADER_LEN, p, len);
    f->n = DHL_HEADER_LEN + len;
    if (sign) {
        uint64_t ts = ((uint64_t)rnd() << 16) ^ rnd();
        for (size_t i = 0; i < DHL_SIG_TIMESTAMP_LEN; i++) f->b[f->n++] = (uint8_t)(ts >> (8 * i));
        uint8_t mac[DHL_SHA256_LEN];
        dhl_hmac_sha256(KEY, sizeof KEY, f->b, f->n, mac);
        memcpy(f->b + f->n, mac, DHL_MAC_LEN);
        f->n += DHL_MAC_LEN;
    }
    f->n += DHL_CRC_LEN;
    finish_crc(f);
}

/* a payload of host type t in session sid with counter ctr; positions near home or anywhere */
static size_t host_payload(uint8_t t, uint32_t sid, uint32_t ctr, uint8_t *p)
{
    const dhl_config_t *c = &dhl_board_config;
    switch (t) {
    case DHL_MSG_HELLO: {
        dhl_hello_t h = {.limits_hash = below(4) ? c->limits_hash : rnd(), .n_joints = below(4) ? c->n_joints : (uint8_t)rnd()};
        return dhl_hello_pack(&h, p);
    }
    case DHL_MSG_SET_JOINT_TARGETS: {
        dhl_set_joint_targets_t s = {.session_id = sid, .counter = ctr, .flags = (uint8_t)below(2), .n = c->n_joints};
        for (uint8_t i = 0; i < s.n; i++) s.positions[i] = c->lower[i] + (c->upper[i] - c->lower[i]) * (float)below(1001) / 1000.0f;
        return dhl_set_joint_targets_pack(&s, p);
    }
    case DHL_MSG_SET_GRIPPER: {
        dhl_set_gripper_t g = {.session_id = sid, .counter = ctr, .opening = c->grip_max * (float)below(101) / 100.0f};
        return dhl_set_gripper_pack(&g, p);
    }
    case DHL_MSG_ESTOP:
    case DHL_MSG_GET_STATE: return 0;
    default: /* HEARTBEAT, ENABLE, DISABLE, CLEAR, END_SESSION: the session prefix only */
        dhl_put_u32(p, sid);
        dhl_put_u32(p + 4, ctr);
        return DHL_SESSION_PREFIX_LEN;
    }
}

static const uint8_t HOST_TYPES[] = {DHL_MSG_HELLO, DHL_MSG_HEARTBEAT, DHL_MSG_ENABLE, DHL_MSG_DISABLE,
                                     DHL_MSG_ESTOP, DHL_MSG_CLEAR, DHL_MSG_GET_STATE, DHL_MSG_END_SESSION,
                                     DHL_MSG_SET_JOINT_TARGETS, DHL_MSG_SET_GRIPPER};

/* recorded traffic of other sessions: ids the live MCU never drew (it draws from mcu_entropy) */
#define CORPUS 256
static body_t corpus[CORPUS];

static void build_corpus(void)
{
    for (int k = 0; k < CORPUS; k++) {
        uint32_t sid = 0x5EC00000u + (uint32_t)(k / 16); /* 16 frames per recorded session */
        uint8_t t = HOST_TYPES[below(sizeof HOST_TYPES)];
        uint8_t p[DHL_MAX_PAYLOAD];
        size_t len = host_payload(t, sid, (uint32_t)(k % 16) + 1u, p);
        make_body(&corpus[k], t, (uint16_t)k, p, len, below(4) == 0);
    }
}

static void mutate(body_t *f)
{
    int fix_crc = below(8) != 0;
    switch (below(12)) {
    case 0: f->b[below((uint32_t)f->n)] ^= (uint8_t)(1u << below(8)); break;           /* bit flip */
    case 1: if (f->n > DHL_MIN_BODY) dhl_put_u32(f->b + DHL_HEADER_LEN, rnd()); break;  /* session id */
    case 2: if (f->n > DHL_MIN_BODY + 4) dhl_put_u32(f->b + DHL_HEADER_LEN + 4, below(2) ? rnd() : 0xFFFFFFFFu); break;
    case 3: f->b[0] = (uint8_t)(below(2) ? below(4) : rnd()); break;                      /* version */
    case 4: f->b[1] = (uint8_t)(below(2) ? HOST_TYPES[below(sizeof HOST_TYPES)] : rnd()); break; /* type */
    case 5: f->b[4] = (uint8_t)rnd(); break;                                              /* length field */
    case 6: if (f->n > DHL_MIN_ESTOP_BODY) f->n -= 1 + below((uint32_t)(f->n - DHL_MIN_ESTOP_BODY)); break; /* truncate */
    case 7: { size_t add = below(40); if (f->n + add <= DHL_MAX_BODY) { for (size_t i = 0; i < add; i++) f->b[f->n + i] = (uint8_t)rnd(); f->n += add; } break; }
    case 8: { const body_t *g = &corpus[below(CORPUS)]; size_t cut = below((uint32_t)f->n); /* splice */
              size_t m = g->n - (cut < g->n ? cut : 0); if (cut + m <= DHL_MAX_BODY && cut < g->n) { memcpy(f->b + cut, g->b + cut, m); f->n = cut + m; } break; }
    case 9: for (size_t i = DHL_HEADER_LEN; i + DHL_CRC_LEN < f->n; i++) if (below(4) == 0) f->b[i] = (uint8_t)rnd(); break;
    case 10: if (f->n > DHL_HEADER_LEN + 9) { float v = below(2) ? NAN : (below(2) ? INFINITY : 1e30f); dhl_put_f32(f->b + DHL_HEADER_LEN + 10, v); } break;
    default: f->b[DHL_HEADER_LEN + below((uint32_t)(f->n > DHL_HEADER_LEN ? f->n - DHL_HEADER_LEN : 1))] = 0xFF; break; /* flags */
    }
    if (f->n < DHL_MIN_ESTOP_BODY)
        f->n = DHL_MIN_ESTOP_BODY;
    if (fix_crc)
        finish_crc(f);
}

/* ------------------------------------------------------------------ the legitimate host */

static uint32_t live_sid, live_ctr;
static uint16_t host_seq;
static uint64_t legit_targets, legit_cmds;

static void step_bytes(const uint8_t *p, size_t n)
{
    sink.n = 0;
    now_us += 1 + below(3000); /* time moves: servo ticks, stream, sometimes the watchdog */
    dhl_mcu_step(&mcu, p, n, now_us);
}

static void send_body(const body_t *f, int flush)
{
    uint8_t w[DHL_MAX_FRAME + 1] = {0};
    size_t n = dhl_wire_from_body(f->b, f->n, w + 1, sizeof w - 1);
    step_bytes(flush ? w : w + 1, n + (flush ? 1u : 0u));
}

/* the live session's own recent frames: replayed verbatim (or with values changed, counter kept)
 * they are stale, so refused */
#define RECENT 64
static body_t recent[RECENT];
static unsigned n_recent;

static void legit(uint8_t t)
{
    body_t f;
    uint8_t p[DHL_MAX_PAYLOAD];
    size_t len = host_payload(t, live_sid, ++live_ctr, p);
    if (t == DHL_MSG_HELLO) {
        dhl_hello_t h = {.limits_hash = dhl_board_config.limits_hash, .n_joints = dhl_board_config.n_joints};
        len = dhl_hello_pack(&h, p);
    }
    make_body(&f, t, host_seq++, p, len, 0);
    /* a leading 0x00 ends any partial block the attacker left, so no legitimate frame is lost
     * (a lost one would be a delayed, never-applied command that a later replay may rightly apply) */
    send_body(&f, 1);
    legit_cmds++;
    recent[n_recent++ % RECENT] = f;
    if (t == DHL_MSG_HELLO) { /* the id is in the INFO reply */
        static dhl_decoder_t d;
        dhl_frame_t fr;
        dhl_decoder_init(&d);
        for (size_t i = 0; i < sink.n; i++)
            if (dhl_decoder_push(&d, sink.buf[i], &fr) && fr.msg_type == DHL_MSG_INFO && fr.layout_ok) {
                dhl_info_t info;
                uint8_t det;
                if (dhl_info_unpack(&info, fr.payload, fr.length, &det) == 0 && info.hello_ok) {
                    live_sid = info.session_id;
                    live_ctr = 0;
                }
            }
    }
}

static void legit_turn(void)
{
    if (!mcu.session || mcu.session != live_sid) {
        legit(DHL_MSG_HELLO);
        if (mcu.faults) legit(DHL_MSG_CLEAR);
        legit(DHL_MSG_ENABLE);
        return;
    }
    if (mcu.state != DHL_STATE_ENABLED) {
        if (mcu.faults) legit(DHL_MSG_CLEAR);
        legit(DHL_MSG_ENABLE);
        return;
    }
    uint32_t before = mcu.counters.targets_applied;
    legit(below(8) ? DHL_MSG_SET_JOINT_TARGETS : DHL_MSG_SET_GRIPPER);
    legit_targets += mcu.counters.targets_applied - before;
}

/* ------------------------------------------------------------------ invariants */

static unsigned long violations;

static void check_joints(void)
{
    const dhl_config_t *c = &dhl_board_config;
    for (uint8_t i = 0; i < c->n_joints; i++) {
        float q = mcu.joints.q[i], t = mcu.joints.target[i];
        if (!isfinite(q) || q < c->lower[i] || q > c->upper[i] || !isfinite(t) || t < c->lower[i] || t > c->upper[i]) {
            violations++;
            printf("VIOLATION joint %u at %g (target %g) outside [%g, %g]\n", i, (double)q, (double)t,
                   (double)c->lower[i], (double)c->upper[i]);
        }
    }
    if (mcu.dec.len > DHL_MAX_ENCODED) {
        violations++;
        printf("VIOLATION decoder buffer %u > %u\n", mcu.dec.len, DHL_MAX_ENCODED);
    }
}

int main(int argc, char **argv)
{
    unsigned long n = argc > 1 ? strtoul(argv[1], NULL, 10) : 100000ul;
    rs = argc > 2 ? strtoull(argv[2], NULL, 10) * 0x9E3779B97F4A7C15ull + 1u : 88172645463325252ull;
    build_corpus();
    dhl_mcu_init(&mcu, &dhl_board_config, now_us, host_sink_send, &sink, mcu_entropy, NULL);
    unsigned long reached = 0, random_frames = 0, replays = 0, estops = 0, attacker_sessions_ended = 0;
    for (unsigned long k = 0; k < n; k++) {
        if (k % 4 == 0)
            legit_turn();
        dhl_counters_t before = mcu.counters;
        uint8_t state_before = mcu.state;
        uint16_t faults_before = mcu.faults;
        uint32_t sid_before = mcu.session;
        if (below(10) == 0) { /* plain random bytes, delimiters included */
            uint8_t junk[320];
            size_t m = 1 + below(sizeof junk);
            for (size_t i = 0; i < m; i++) junk[i] = below(16) ? (uint8_t)rnd() : 0;
            step_bytes(junk, m);
            random_frames++;
        } else if (below(4) == 0 && n_recent) { /* a replay from the live session */
            body_t f = recent[below(n_recent < RECENT ? n_recent : RECENT)];
            if (below(2) && f.n > DHL_MIN_BODY + DHL_SESSION_PREFIX_LEN) { /* values changed, counter kept */
                f.b[DHL_HEADER_LEN + DHL_SESSION_PREFIX_LEN + below((uint32_t)(f.n - DHL_MIN_BODY - DHL_SESSION_PREFIX_LEN))] ^= 0x01;
                finish_crc(&f);
            }
            send_body(&f, 0);
            replays++;
        } else {
            body_t f = corpus[below(CORPUS)];
            int rounds = (int)below(4);
            for (int r = 0; r < rounds; r++) mutate(&f);
            send_body(&f, 0);
        }
        if (mcu.counters.rx_frames != before.rx_frames) reached++;
        /* nothing the attacker sent may apply (e-stops are fail-safe and allowed) */
        int bad = mcu.counters.targets_applied != before.targets_applied
               || mcu.counters.gripper_applied != before.gripper_applied
               || (mcu.state == DHL_STATE_ENABLED && state_before != DHL_STATE_ENABLED)
               || (faults_before & ~mcu.faults);
        if (bad) {
            violations++;
            printf("VIOLATION at attacker frame %lu: applied %" PRIu32 "->%" PRIu32 ", gripper %" PRIu32 "->%" PRIu32
                   ", state %u->%u, faults %u->%u\n", k, before.targets_applied, mcu.counters.targets_applied,
                   before.gripper_applied, mcu.counters.gripper_applied, state_before, mcu.state, faults_before, mcu.faults);
        }
        estops += mcu.counters.estops - before.estops;
        if (sid_before && !mcu.session) attacker_sessions_ended++;
        check_joints();
        if (violations > 20) break;
    }
    printf("fuzz: %lu attacker frames (%lu random-byte runs, %lu replays of the live session), %lu reached the state machine (CRC good), "
           "%lu e-stops, %lu sessions ended (HELLO replays, watchdog), %lu violations (attacker frames that applied, joints outside limits); "
           "legitimate host: %" PRIu64 " commands, %" PRIu64 " targets applied; rx dropped %" PRIu32 "\n",
           n, random_frames, replays, reached, estops, attacker_sessions_ended, violations, legit_cmds, legit_targets,
           dhl_rx_dropped(&mcu.dec.stats));
    return violations != 0;
}
