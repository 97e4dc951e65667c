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
 * target, no goal, no ENABLE, no CLEAR of a latched fault: the attacker never holds the session;
 * an e-stop is allowed, it is fail-safe), the joints stay finite and inside their limits, the
 * decoder's buffer stays bounded. The sanitizers catch any out-of-bounds access or undefined
 * behaviour and abort. Prints one summary line.
 *
 * Goals-only mode (SET_GOAL, docs/protocol.md 6.5): the MCU carries a stub policy whose output is
 * built from the goal (so a non-finite goal would reach the targets) and often lands past the
 * limits (clamped), and every 101st step is NaN (held, never applied). The legitimate host sets
 * goals, and also sends refused ones in its own session: NaN / +-inf on an axis, one float32 step
 * past the reach bound, far out, a stale counter, a wrong session id, a verbatim replay, after
 * its own END_SESSION (no session) and when DISABLED; each must be NACKed with its code (and the
 * axis as detail for NOT_FINITE) and change nothing. The attacker sends SET_GOAL frames of other
 * sessions and replays of the live session's, with goal values mutated to NaN, infinities and
 * bound-crossing values; each one that reaches the state machine must be NACKed. Always: the
 * policy only sees the goal the legitimate host had accepted (finite, within the reach bound),
 * and goals-only mode is never on outside an ENABLED session. */
#include <float.h>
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
static unsigned long violations;

#define VIOLATION(...) do { violations++; printf("VIOLATION " __VA_ARGS__); } while (0)

/* ------------------------------------------------------------------ the on-board policy (stub) */

#define POLICY_NAN_EVERY 101u /* every this many steps the stub's output is NaN */
#define POLICY_GAIN 4.0f      /* rad per m of goal: outputs up to 2.2 rad off q, often past a limit */
static float legit_goal[DHL_GOAL_DIM]; /* the goal the legitimate host last had accepted */
static int legit_goal_set;
static unsigned long policy_calls;

static double norm3(const float g[DHL_GOAL_DIM])
{
    return sqrt((double)g[0] * (double)g[0] + (double)g[1] * (double)g[1] + (double)g[2] * (double)g[2]);
}

static void stub_policy(void *ctx, const float *q, const float *q_target, const float *goal, float *next)
{
    (void)ctx;
    (void)q_target;
    policy_calls++;
    if (!(mcu.state == DHL_STATE_ENABLED && mcu.session && mcu.goal_mode))
        VIOLATION("policy ran outside an ENABLED session in goals-only mode (state %u, session %08x)\n", mcu.state,
                  (unsigned)mcu.session);
    if (!(isfinite(goal[0]) && isfinite(goal[1]) && isfinite(goal[2])) || !(norm3(goal) <= dhl_board_config.reach_m))
        VIOLATION("the policy saw goal (%g, %g, %g): non-finite or past the reach bound\n", (double)goal[0],
                  (double)goal[1], (double)goal[2]);
    if (!legit_goal_set || memcmp(goal, legit_goal, sizeof legit_goal) != 0)
        VIOLATION("the policy saw goal (%g, %g, %g), not the one the host set\n", (double)goal[0], (double)goal[1],
                  (double)goal[2]);
    for (uint8_t i = 0; i < dhl_board_config.n_joints; i++) next[i] = q[i] + POLICY_GAIN * goal[i % DHL_GOAL_DIM];
    if (policy_calls % POLICY_NAN_EVERY == 0)
        next[policy_calls / POLICY_NAN_EVERY % dhl_board_config.n_joints] = NAN;
}

/* ------------------------------------------------------------------ goals */

/* the largest float32 on the +x axis within the reach bound, and the next one (past it) */
static float bound_in, bound_out;

static void find_bound(void)
{
    float a = (float)dhl_board_config.reach_m;
    while ((double)a > dhl_board_config.reach_m) a = nextafterf(a, 0.0f);
    while ((double)nextafterf(a, INFINITY) <= dhl_board_config.reach_m) a = nextafterf(a, INFINITY);
    bound_in = a;
    bound_out = nextafterf(a, INFINITY);
}

/* a goal inside the reach bound (the cube of half-side reach / sqrt(3), or on an axis at the bound) */
static void valid_goal(float g[DHL_GOAL_DIM])
{
    const float h = (float)(dhl_board_config.reach_m / sqrt(3.0)) * 0.999f;
    if (below(8) == 0) {
        g[0] = g[1] = g[2] = 0.0f;
        g[below(DHL_GOAL_DIM)] = below(2) ? bound_in : -bound_in;
        return;
    }
    for (int i = 0; i < DHL_GOAL_DIM; i++) g[i] = h * ((float)below(2001) / 1000.0f - 1.0f);
}

/* a goal refused on its values: returns the NACK code and sets *axis (NOT_FINITE's detail) */
static uint8_t bad_goal(float g[DHL_GOAL_DIM], uint8_t *axis)
{
    valid_goal(g);
    *axis = 0;
    switch (below(4)) {
    case 0: { float v[3] = {NAN, INFINITY, -INFINITY}; *axis = (uint8_t)below(DHL_GOAL_DIM); g[*axis] = v[below(3)];
              if (below(2)) g[(*axis + 1u) % DHL_GOAL_DIM] = 1e30f; /* finiteness is checked first */
              return DHL_ERR_NOT_FINITE; }
    case 1: g[0] = g[1] = g[2] = 0.0f; g[below(DHL_GOAL_DIM)] = below(2) ? bound_out : -bound_out; return DHL_ERR_OUT_OF_RANGE;
    case 2: g[below(DHL_GOAL_DIM)] = below(2) ? 1e30f : -FLT_MAX; return DHL_ERR_OUT_OF_RANGE;
    default: for (int i = 0; i < DHL_GOAL_DIM; i++) g[i] = (float)dhl_board_config.reach_m; return DHL_ERR_OUT_OF_RANGE;
    }
}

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
    case DHL_MSG_SET_GOAL: {
        float g[DHL_GOAL_DIM];
        uint8_t axis;
        if (below(2)) valid_goal(g); else (void)bad_goal(g, &axis);
        dhl_set_goal_t s = {.session_id = sid, .counter = ctr, .x = g[0], .y = g[1], .z = g[2]};
        return dhl_set_goal_pack(&s, p);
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
                                     DHL_MSG_SET_JOINT_TARGETS, DHL_MSG_SET_GRIPPER, DHL_MSG_SET_GOAL};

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
    case 10: if (f->b[1] == DHL_MSG_SET_GOAL && f->n >= DHL_HEADER_LEN + DHL_SET_GOAL_LEN) { /* a goal value */
                 const float v[] = {NAN, INFINITY, -INFINITY, bound_in, -bound_out, FLT_MAX, -0.0f, 1e-40f};
                 dhl_put_f32(f->b + DHL_HEADER_LEN + DHL_SET_GOAL_OFF_X + 4u * below(DHL_GOAL_DIM), v[below(sizeof v / sizeof v[0])]);
             } else if (f->n > DHL_HEADER_LEN + 9) { float v = below(2) ? NAN : (below(2) ? INFINITY : 1e30f); dhl_put_f32(f->b + DHL_HEADER_LEN + 10, v); } break;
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

/* the reply to the frame (seq, type) among the MCU's output of the last step: its ACK (returns 1),
 * its NACK (returns 2, *code and *detail set) or none (0) */
static int reply_to(uint16_t seq, uint8_t type, uint8_t *code, uint8_t *detail)
{
    static dhl_decoder_t d;
    dhl_frame_t fr;
    dhl_decoder_init(&d);
    for (size_t i = 0; i < sink.n; i++) {
        if (!dhl_decoder_push(&d, sink.buf[i], &fr) || !fr.layout_ok)
            continue;
        uint8_t det;
        if (fr.msg_type == DHL_MSG_ACK) {
            dhl_ack_t a;
            if (dhl_ack_unpack(&a, fr.payload, fr.length, &det) == 0 && a.seq == seq && a.msg_type == type)
                return 1;
        } else if (fr.msg_type == DHL_MSG_NACK) {
            dhl_nack_t a;
            if (dhl_nack_unpack(&a, fr.payload, fr.length, &det) == 0 && a.seq == seq && a.msg_type == type) {
                *code = a.code;
                *detail = a.detail;
                return 2;
            }
        }
    }
    return 0;
}

static void send_legit(body_t *f, uint8_t t, const uint8_t *p, size_t len)
{
    make_body(f, t, host_seq++, p, len, 0);
    /* a leading 0x00 ends any partial block the attacker left, so no legitimate frame is lost
     * (a lost one would be a delayed, never-applied command that a later replay may rightly apply) */
    send_body(f, 1);
    legit_cmds++;
    recent[n_recent++ % RECENT] = *f;
}

static void legit(uint8_t t)
{
    body_t f;
    uint8_t p[DHL_MAX_PAYLOAD];
    size_t len = host_payload(t, live_sid, ++live_ctr, p);
    if (t == DHL_MSG_HELLO) {
        dhl_hello_t h = {.limits_hash = dhl_board_config.limits_hash, .n_joints = dhl_board_config.n_joints};
        len = dhl_hello_pack(&h, p);
    }
    send_legit(&f, t, p, len);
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

/* SET_GOAL from the legitimate host; expect_code 0: it must be ACKed and applied, else NACKed
 * with that code (and detail, for NOT_FINITE) and change nothing */
static uint64_t legit_goals, legit_goal_refusals;
static body_t last_goal; /* the last goal frame the host sent, for a verbatim replay */
static int have_last_goal;

static void send_goal(const float g[DHL_GOAL_DIM], uint32_t sid, uint32_t ctr, uint8_t expect_code, uint8_t expect_detail,
                       const body_t *verbatim)
{
    body_t f;
    uint8_t p[DHL_MAX_PAYLOAD];
    float goal_before[DHL_GOAL_DIM];
    dhl_counters_t before = mcu.counters;
    memcpy(goal_before, mcu.goal, sizeof goal_before);
    int mode_before = mcu.goal_mode;
    float legit_before[DHL_GOAL_DIM];
    memcpy(legit_before, legit_goal, sizeof legit_before);
    int set_before = legit_goal_set;
    if (!expect_code) { /* the policy may run in this very step: it must see this goal */
        memcpy(legit_goal, g, sizeof legit_goal);
        legit_goal_set = 1;
    }
    if (verbatim) {
        f = *verbatim;
        send_body(&f, 1);
        legit_cmds++;
    } else {
        dhl_set_goal_t s = {.session_id = sid, .counter = ctr, .x = g[0], .y = g[1], .z = g[2]};
        send_legit(&f, DHL_MSG_SET_GOAL, p, dhl_set_goal_pack(&s, p));
        if (!expect_code) {
            last_goal = f;
            have_last_goal = 1;
        }
    }
    uint16_t seq = dhl_get_u16(f.b + 2);
    uint8_t code = 0, detail = 0;
    int r = reply_to(seq, DHL_MSG_SET_GOAL, &code, &detail);
    if (!expect_code) {
        legit_goals++;
        if (r != 1 || mcu.counters.goals_applied != before.goals_applied + 1u || memcmp(mcu.goal, g, sizeof mcu.goal) != 0)
            VIOLATION("the host's goal (%g, %g, %g) was not applied (reply %d, code %u)\n", (double)g[0], (double)g[1],
                      (double)g[2], r, code);
        return;
    }
    legit_goal_refusals++;
    if (r != 2 || code != expect_code || (expect_code == DHL_ERR_NOT_FINITE && detail != expect_detail))
        VIOLATION("goal (%g, %g, %g) in session %08x counter %u: reply %d code %u detail %u, expected NACK %u detail %u\n",
                  (double)g[0], (double)g[1], (double)g[2], (unsigned)sid, (unsigned)ctr, r, code, detail, expect_code,
                  expect_detail);
    if (mcu.counters.goals_applied != before.goals_applied || memcmp(mcu.goal, goal_before, sizeof goal_before) != 0
        || (mcu.goal_mode && !mode_before))
        VIOLATION("a refused goal (code %u) applied: goals %u->%u, mode %d->%d\n", expect_code,
                  (unsigned)before.goals_applied, (unsigned)mcu.counters.goals_applied, mode_before, mcu.goal_mode);
    memcpy(legit_goal, legit_before, sizeof legit_goal);
    legit_goal_set = set_before;
}

/* goals in the live session: mostly valid, often refused on their values, sometimes refused on
 * the session prefix (stale counter, wrong id, a replay), after the host's own END_SESSION and
 * when DISABLED */
static void legit_goal_turn(void)
{
    float g[DHL_GOAL_DIM];
    uint8_t axis = 0;
    switch (below(16)) {
    case 0: case 1: case 2: case 3: case 4: case 5: case 6:
        valid_goal(g);
        send_goal(g, live_sid, ++live_ctr, 0, 0, NULL);
        break;
    case 7: case 8: case 9: case 10: {
        uint8_t code = bad_goal(g, &axis);
        send_goal(g, live_sid, ++live_ctr, code, axis, NULL);
        break;
    }
    case 11: /* a stale counter: the last one used */
        valid_goal(g);
        send_goal(g, live_sid, live_ctr, DHL_ERR_STALE_COUNTER, 0, NULL);
        break;
    case 12: /* a wrong session id, a fresh counter */
        valid_goal(g);
        send_goal(g, live_sid ^ (1u << below(32)), live_ctr + 1u, DHL_ERR_BAD_SESSION, 0, NULL);
        break;
    case 13: /* the last accepted goal frame again, verbatim: stale in its session, or of an ended one */
        if (have_last_goal) {
            const uint8_t *q = last_goal.b + DHL_HEADER_LEN;
            uint32_t sid = dhl_get_u32(q + DHL_SET_GOAL_OFF_SESSION_ID);
            g[0] = dhl_get_f32(q + DHL_SET_GOAL_OFF_X);
            g[1] = dhl_get_f32(q + DHL_SET_GOAL_OFF_Y);
            g[2] = dhl_get_f32(q + DHL_SET_GOAL_OFF_Z);
            send_goal(g, sid, dhl_get_u32(q + DHL_SET_GOAL_OFF_COUNTER),
                      sid == live_sid ? DHL_ERR_STALE_COUNTER : DHL_ERR_BAD_SESSION, 0, &last_goal);
        }
        break;
    case 14: /* DISABLED: a valid goal in the session is refused NOT_ENABLED */
        legit(DHL_MSG_DISABLE);
        valid_goal(g);
        send_goal(g, live_sid, ++live_ctr, DHL_ERR_NOT_ENABLED, 0, NULL);
        break;
    default: /* the host ends its session: the same goal in it now finds none */
        legit(DHL_MSG_END_SESSION);
        valid_goal(g);
        send_goal(g, live_sid, ++live_ctr, DHL_ERR_NO_SESSION, 0, NULL);
        break;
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
    uint32_t r = below(16);
    if (mcu.goal_mode && r < 12) /* goals-only mode: the host mostly heartbeats, as deploy --on-mcu does */
        legit(below(8) ? DHL_MSG_HEARTBEAT : DHL_MSG_GET_STATE);
    else if (r < 4)
        legit_goal_turn();
    else
        legit(r < 14 ? DHL_MSG_SET_JOINT_TARGETS : DHL_MSG_SET_GRIPPER);
    legit_targets += mcu.counters.targets_applied - before;
}

/* ------------------------------------------------------------------ invariants */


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
    find_bound();
    build_corpus();
    dhl_mcu_init(&mcu, &dhl_board_config, now_us, host_sink_send, &sink, mcu_entropy, NULL);
    dhl_mcu_set_policy(&mcu, stub_policy, NULL);
    unsigned long reached = 0, random_frames = 0, replays = 0, estops = 0, attacker_sessions_ended = 0;
    unsigned long goal_frames = 0, goal_nacked = 0, mode_steps = 0;
    for (unsigned long k = 0; k < n; k++) {
        if (k % 4 == 0)
            legit_turn();
        dhl_counters_t before = mcu.counters;
        uint8_t state_before = mcu.state;
        uint16_t faults_before = mcu.faults;
        uint32_t sid_before = mcu.session;
        int mode_before = mcu.goal_mode;
        float goal_before[DHL_GOAL_DIM];
        memcpy(goal_before, mcu.goal, sizeof goal_before);
        body_t f; /* the attacker's frame, unless random bytes */
        int framed = 1;
        if (below(10) == 0) { /* plain random bytes, delimiters included */
            uint8_t junk[320];
            size_t m = 1 + below(sizeof junk);
            for (size_t i = 0; i < m; i++) junk[i] = below(16) ? (uint8_t)rnd() : 0;
            step_bytes(junk, m);
            random_frames++;
            framed = 0;
        } else if (below(4) == 0 && n_recent) { /* a replay from the live session */
            f = recent[below(n_recent < RECENT ? n_recent : RECENT)];
            if (below(2) && f.n > DHL_MIN_BODY + DHL_SESSION_PREFIX_LEN) { /* values changed, counter kept */
                f.b[DHL_HEADER_LEN + DHL_SESSION_PREFIX_LEN + below((uint32_t)(f.n - DHL_MIN_BODY - DHL_SESSION_PREFIX_LEN))] ^= 0x01;
                finish_crc(&f);
            }
            send_body(&f, 0);
            replays++;
        } else {
            f = corpus[below(CORPUS)];
            int rounds = (int)below(4);
            for (int r = 0; r < rounds; r++) mutate(&f);
            send_body(&f, 0);
        }
        if (mcu.counters.rx_frames != before.rx_frames) reached++;
        if (mode_before) mode_steps++;
        /* every attacker SET_GOAL that reached the state machine is refused with its NACK */
        if (framed && f.n >= DHL_MIN_BODY && f.b[1] == DHL_MSG_SET_GOAL && mcu.counters.rx_frames == before.rx_frames + 1u) {
            uint8_t code = 0, detail = 0;
            goal_frames++;
            if (reply_to(dhl_get_u16(f.b + 2), DHL_MSG_SET_GOAL, &code, &detail) == 2)
                goal_nacked++;
            else
                VIOLATION("at attacker frame %lu: a SET_GOAL reached the state machine and was not NACKed\n", k);
        }
        if (mcu.counters.goals_applied != before.goals_applied || memcmp(mcu.goal, goal_before, sizeof goal_before) != 0
            || (mcu.goal_mode && !mode_before))
            VIOLATION("at attacker frame %lu: a goal applied (goals %" PRIu32 "->%" PRIu32 ", mode %d->%d)\n", k,
                      before.goals_applied, mcu.counters.goals_applied, mode_before, mcu.goal_mode);
        if (mcu.goal_mode && !(mcu.session && mcu.state == DHL_STATE_ENABLED))
            VIOLATION("at attacker frame %lu: goals-only mode on outside an ENABLED session\n", k);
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
           "%lu e-stops, %lu sessions ended (HELLO replays, watchdog), %lu violations (attacker frames that applied, joints outside limits, goal invariants); "
           "legitimate host: %" PRIu64 " commands, %" PRIu64 " targets applied; rx dropped %" PRIu32 "; "
           "goals: %lu attacker SET_GOAL reached, %lu NACKed; %lu attacker frames in goals-only mode; legitimate host %" PRIu64
           " goals applied, %" PRIu64 " refused as expected; %" PRIu32 " policy steps, %" PRIu32 " NaN outputs held\n",
           n, random_frames, replays, reached, estops, attacker_sessions_ended, violations, legit_cmds, legit_targets,
           dhl_rx_dropped(&mcu.dec.stats), goal_frames, goal_nacked, mode_steps, legit_goals, legit_goal_refusals,
           mcu.counters.policy_steps, mcu.counters.policy_refused);
    return violations != 0;
}
