/* Unit tests of the portable core, built with the host compiler under ASan + UBSan
 * (make -C firmware host; run by tests/test_firmware.py). The byte strings are the worked
 * examples of docs/protocol.md, copied from the spec, not produced by any encoder here.
 * Exit status 0 iff every check passed; one line per failure. */
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "dhl_cobs.h"
#include "dhl_config.h"
#include "dhl_crc32.h"
#include "dhl_frame.h"
#include "dhl_host.h"
#include "dhl_mcu.h"
#include "dhl_robot.h"
#include "dhl_sha256.h"

static int failures, checks;

#define CHECK(cond)                                                                                \
    do {                                                                                           \
        checks++;                                                                                  \
        if (!(cond)) {                                                                             \
            failures++;                                                                            \
            printf("FAIL %s:%d: %s\n", __FILE__, __LINE__, #cond);                                 \
        }                                                                                          \
    } while (0)

static void test_crc(void)
{
    CHECK(dhl_crc32((const uint8_t *)"123456789", 9) == DHL_CRC32_CHECK); /* from the schema */
    CHECK(dhl_crc32(NULL, 0) == 0);
}

static void cobs_roundtrip(const uint8_t *in, size_t n)
{
    uint8_t enc[DHL_MAX_ENCODED + 8], dec[DHL_MAX_BODY + 8];
    size_t m = dhl_cobs_encode(in, n, enc, sizeof enc), k = 0;
    CHECK(m > 0 && m <= DHL_COBS_MAX_ENCODED(n));
    CHECK(memchr(enc, 0, m) == NULL);
    CHECK(dhl_cobs_decode(enc, m, dec, sizeof dec, &k) == 0 && k == n && memcmp(dec, in, n) == 0);
}

static void test_cobs(void)
{
    uint8_t buf[DHL_MAX_BODY], enc[DHL_MAX_ENCODED + 8], dec[DHL_MAX_BODY];
    size_t k = 0;
    /* canonical form: 254 non-zero bytes end after the full group, no extra 01 */
    for (size_t i = 0; i < 254; i++) buf[i] = (uint8_t)(i % 255 + 1);
    size_t m = dhl_cobs_encode(buf, 254, enc, sizeof enc);
    CHECK(m == 255 && enc[0] == 0xFF);
    /* decoders accept the extra 01 group */
    enc[255] = 0x01;
    CHECK(dhl_cobs_decode(enc, 256, dec, sizeof dec, &k) == 0 && k == 254 && memcmp(dec, buf, 254) == 0);
    /* Wikipedia's examples */
    const uint8_t z1[] = {0x00}, e1[] = {0x01, 0x01};
    CHECK(dhl_cobs_encode(z1, 1, enc, sizeof enc) == 2 && memcmp(enc, e1, 2) == 0);
    const uint8_t z2[] = {0x11, 0x22, 0x00, 0x33}, e2[] = {0x03, 0x11, 0x22, 0x02, 0x33};
    CHECK(dhl_cobs_encode(z2, 4, enc, sizeof enc) == 5 && memcmp(enc, e2, 5) == 0);
    /* round trips over every length up to the largest body, with and without zeros */
    for (size_t n = 0; n <= DHL_MAX_BODY; n++) {
        for (size_t i = 0; i < n; i++) buf[i] = (uint8_t)((i * 37u + n) % 7u == 0 ? 0 : i * 13u + 1u);
        cobs_roundtrip(buf, n);
        memset(buf, 0xA5, n);
        cobs_roundtrip(buf, n);
    }
    CHECK(DHL_COBS_MAX_ENCODED(DHL_MAX_BODY) == DHL_MAX_ENCODED);
    /* invalid blocks */
    const uint8_t bad1[] = {0x05, 0x01}, bad2[] = {0x02, 0x00};
    CHECK(dhl_cobs_decode(bad1, 2, dec, sizeof dec, &k) != 0);
    CHECK(dhl_cobs_decode(bad2, 2, dec, sizeof dec, &k) != 0);
    CHECK(dhl_cobs_decode(bad1, 0, dec, sizeof dec, &k) != 0);
    /* capacity is respected */
    CHECK(dhl_cobs_encode(buf, 10, enc, 5) == 0);
    m = dhl_cobs_encode(buf, 10, enc, sizeof enc);
    CHECK(dhl_cobs_decode(enc, m, dec, 9, &k) != 0);
}

/* docs/protocol.md v2 2.6, the worked example (HELLO); the others are the v1 spec's frames, kept
 * because the framing (COBS, CRC, header) is unchanged and they exercise every byte value case */
static const uint8_t HELLO2_BODY[] = {0x02, 0x01, 0x00, 0x00, 0x05, 0xcb, 0xd6, 0x8e, 0x13, 0x06, 0x19, 0xd0, 0x14, 0x5e};
static const uint8_t HELLO2_WIRE[] = {0x03, 0x02, 0x01, 0x01, 0x0b, 0x05, 0xcb, 0xd6, 0x8e, 0x13, 0x06, 0x19, 0xd0, 0x14, 0x5e, 0x00};
static const uint8_t HELLO_BODY[] = {0x01, 0x01, 0x00, 0x00, 0x05, 0xcb, 0xd6, 0x8e, 0x13, 0x06, 0x1a, 0x6b, 0x23, 0xb5};
static const uint8_t HELLO_WIRE[] = {0x03, 0x01, 0x01, 0x01, 0x0b, 0x05, 0xcb, 0xd6, 0x8e, 0x13, 0x06, 0x1a, 0x6b, 0x23, 0xb5, 0x00};
static const uint8_t TARGETS_WIRE[] = {
    0x04, 0x01, 0x10, 0x01, 0x02, 0x1a, 0x02, 0x06, 0x01, 0x01, 0x01, 0x01, 0x01, 0x01, 0x06, 0xbf, 0x9a, 0x99, 0x99,
    0xbe, 0x01, 0x01, 0x01, 0x05, 0x66, 0x66, 0x66, 0xbf, 0x01, 0x01, 0x01, 0x05, 0xfc, 0x8f, 0x88, 0x8d, 0x00};
static const uint8_t ACK_WIRE[] = {0x04, 0x01, 0x83, 0x07, 0x03, 0x04, 0x01, 0x07, 0x03, 0x01, 0xaa, 0x1e, 0x77, 0xf8, 0x00};
static const uint8_t NACK_WIRE[] = {0x04, 0x01, 0x84, 0x03, 0x03, 0x06, 0x01, 0x04, 0x10, 0x03, 0x02, 0x05, 0x49, 0x96, 0x8f, 0xb4, 0x00};

static void test_worked_examples(void)
{
    uint8_t out[DHL_MAX_FRAME], body[DHL_MAX_BODY];
    const uint8_t hello[] = {0xcb, 0xd6, 0x8e, 0x13, 0x06};
    CHECK(dhl_body_encode(2, 0x01, 0, hello, 5, body, sizeof body) == sizeof HELLO2_BODY);
    CHECK(memcmp(body, HELLO2_BODY, sizeof HELLO2_BODY) == 0);
    CHECK(dhl_frame_encode(2, 0x01, 0, hello, 5, out, sizeof out) == sizeof HELLO2_WIRE);
    CHECK(memcmp(out, HELLO2_WIRE, sizeof HELLO2_WIRE) == 0);
    CHECK(dhl_body_encode(1, 0x01, 0, hello, 5, body, sizeof body) == sizeof HELLO_BODY);
    CHECK(memcmp(body, HELLO_BODY, sizeof HELLO_BODY) == 0);
    CHECK(dhl_frame_encode(1, 0x01, 0, hello, 5, out, sizeof out) == sizeof HELLO_WIRE);
    CHECK(memcmp(out, HELLO_WIRE, sizeof HELLO_WIRE) == 0);

    uint8_t tp[26] = {0x00, 0x06};
    const float q[6] = {0.0f, -0.5f, -0.3f, 0.0f, -0.9f, 0.0f};
    for (int i = 0; i < 6; i++) dhl_put_f32(tp + 2 + 4 * i, q[i]);
    CHECK(dhl_frame_encode(1, 0x10, 1, tp, sizeof tp, out, sizeof out) == sizeof TARGETS_WIRE);
    CHECK(memcmp(out, TARGETS_WIRE, sizeof TARGETS_WIRE) == 0);

    const uint8_t ack[] = {0x01, 0x00, 0x03, 0x01};
    CHECK(dhl_frame_encode(1, 0x83, 7, ack, 4, out, sizeof out) == sizeof ACK_WIRE);
    CHECK(memcmp(out, ACK_WIRE, sizeof ACK_WIRE) == 0);
    const uint8_t nack[] = {0x01, 0x00, 0x10, 0x03, 0x02, 0x00};
    CHECK(dhl_frame_encode(1, 0x84, 3, nack, 6, out, sizeof out) == sizeof NACK_WIRE);
    CHECK(memcmp(out, NACK_WIRE, sizeof NACK_WIRE) == 0);

    /* and the decoder reads them back */
    dhl_decoder_t d;
    dhl_frame_t f;
    dhl_decoder_init(&d);
    int got = 0;
    for (size_t i = 0; i < sizeof TARGETS_WIRE; i++)
        if (dhl_decoder_push(&d, TARGETS_WIRE[i], &f)) {
            got++;
            CHECK(f.version == 1 && f.msg_type == 0x10 && f.seq == 1 && f.length == 26);
            CHECK(dhl_get_f32(f.payload + 2 + 4 * 4) == -0.9f);
        }
    CHECK(got == 1);
}

static void test_decoder_bounds(void)
{
    dhl_decoder_t d;
    dhl_frame_t f;
    dhl_decoder_init(&d);
    /* an endless run of non-zero bytes: counted once as oversize, then the next frame decodes */
    for (int i = 0; i < 5000; i++) CHECK(!dhl_decoder_push(&d, 0x55, &f));
    CHECK(d.stats.oversize == 1 && d.len <= DHL_MAX_ENCODED);
    CHECK(!dhl_decoder_push(&d, 0x00, &f));
    int got = 0;
    for (size_t i = 0; i < sizeof HELLO_WIRE; i++) got += dhl_decoder_push(&d, HELLO_WIRE[i], &f);
    CHECK(got == 1 && d.stats.frames_ok == 1 && f.layout_ok && !f.is_signed);
    /* a flipped bit is a CRC error, a truncated frame a length error; both dropped, counted */
    uint8_t w[sizeof HELLO_WIRE];
    memcpy(w, HELLO_WIRE, sizeof w);
    w[7] ^= 0x10;
    got = 0;
    for (size_t i = 0; i < sizeof w; i++) got += dhl_decoder_push(&d, w[i], &f);
    CHECK(got == 0 && d.stats.crc_errors == 1);
    const uint8_t shortf[] = {0x03, 0x01, 0x01, 0x00};
    for (size_t i = 0; i < sizeof shortf; i++) got += dhl_decoder_push(&d, shortf[i], &f);
    CHECK(got == 0 && d.stats.length_errors == 1);
    /* a 6-byte body (version, ESTOP, CRC) is honoured; the same with another type is dropped */
    uint8_t b6[6] = {0x07, DHL_MSG_ESTOP}, w6[16];
    dhl_put_u32(b6 + 2, dhl_crc32(b6, 2));
    size_t n6 = dhl_wire_from_body(b6, 6, w6, sizeof w6);
    for (size_t i = 0; i < n6; i++) got += dhl_decoder_push(&d, w6[i], &f);
    CHECK(got == 1 && f.msg_type == DHL_MSG_ESTOP && !f.layout_ok && f.seq == 0);
    got = 0;
    b6[1] = DHL_MSG_HELLO;
    dhl_put_u32(b6 + 2, dhl_crc32(b6, 2));
    n6 = dhl_wire_from_body(b6, 6, w6, sizeof w6);
    for (size_t i = 0; i < n6; i++) got += dhl_decoder_push(&d, w6[i], &f);
    CHECK(got == 0 && d.stats.length_errors == 2);
    /* the largest frame (signed, full payload) decodes; empty blocks are ignored, not counted */
    uint8_t body[DHL_MAX_BODY], out[DHL_MAX_FRAME];
    body[0] = DHL_PROTOCOL_VERSION;
    body[1] = 0x7E;
    dhl_put_u16(body + 2, 9);
    body[4] = DHL_MAX_PAYLOAD;
    for (size_t i = DHL_HEADER_LEN; i < DHL_MAX_BODY - DHL_CRC_LEN; i++) body[i] = (uint8_t)(i % 255u + 1u);
    dhl_put_u32(body + DHL_MAX_BODY - DHL_CRC_LEN, dhl_crc32(body, DHL_MAX_BODY - DHL_CRC_LEN));
    CHECK(dhl_wire_from_body(body, DHL_MAX_BODY, out, DHL_MAX_FRAME - 1) == 0);
    size_t n = dhl_wire_from_body(body, DHL_MAX_BODY, out, sizeof out);
    CHECK(n == DHL_MAX_FRAME);
    got = 0;
    for (int i = 0; i < 3; i++) got += dhl_decoder_push(&d, 0, &f);
    for (size_t i = 0; i < n; i++) got += dhl_decoder_push(&d, out[i], &f);
    CHECK(f.is_signed && f.signed_len == DHL_MAX_BODY - DHL_CRC_LEN - DHL_MAC_LEN);
    CHECK(got == 1);
    CHECK(f.length == DHL_MAX_PAYLOAD);
    CHECK(dhl_rx_dropped(&d.stats) == 4);
}

static void test_actuator(void)
{
    /* a move of k ticks lands where one move of k dt does, and arrives exactly on the target */
    const float v[2] = {1.5f, 2.0f};
    const float q0[2] = {0.0f, 1.0f}, tgt[2] = {0.1f, 0.99f};
    dhl_axes_t a;
    dhl_axes_init(&a, 2, v, 1e-3f, q0, 0);
    dhl_axes_set_target(&a, tgt);
    dhl_axes_advance(&a, 10);
    CHECK(fabsf(a.q[0] - 0.015f) < 1e-7f && a.q[1] == 0.99f);
    CHECK(fabsf(a.qd[0] - 1.5f) < 1e-4f && a.qd[1] == 0.0f);
    CHECK(dhl_axes_moving(&a));
    dhl_axes_advance(&a, 1000);
    CHECK(a.q[0] == 0.1f && !dhl_axes_moving(&a) && a.qd[0] == 0.0f);
    dhl_axes_advance(&a, 5); /* never backwards */
    CHECK(a.k == 1000);
    dhl_axes_hold(&a);
    CHECK(a.q[0] == a.target[0] && a.qd[0] == 0.0f);
}

static void step(dhl_mcu_t *m, host_sink_t *s, uint64_t t, const uint8_t *p, size_t n)
{
    s->n = 0;
    dhl_mcu_step(m, p, n, t);
}

static uint32_t fixed_entropy(void *ctx)
{
    uint32_t *x = (uint32_t *)ctx;
    return *x = *x * 1664525u + 1013904223u;
}

static void test_core_basics(void)
{
    static dhl_mcu_t m;
    static host_sink_t s;
    uint32_t seed = 1;
    const dhl_config_t *c = &dhl_board_config;
    dhl_mcu_init(&m, c, 1000, host_sink_send, &s, fixed_entropy, &seed);
    CHECK(m.state == DHL_STATE_DISABLED && m.session == 0);
    for (uint8_t i = 0; i < c->n_joints; i++) CHECK(m.joints.q[i] == c->home[i]);
    /* the worked example's HELLO opens a session: one INFO with hello_ok and a non-zero id */
    step(&m, &s, 2000, HELLO2_WIRE, sizeof HELLO2_WIRE);
    dhl_decoder_t d;
    dhl_frame_t f;
    dhl_decoder_init(&d);
    int infos = 0;
    for (size_t i = 0; i < s.n; i++)
        if (dhl_decoder_push(&d, s.buf[i], &f) && f.msg_type == DHL_MSG_INFO) {
            dhl_info_t info;
            uint8_t detail;
            infos++;
            CHECK(dhl_info_unpack(&info, f.payload, f.length, &detail) == 0);
            CHECK(info.hello_ok == 1 && info.limits_hash == c->limits_hash && info.session_id == m.session);
            CHECK(info.session_id != 0 && info.protocol_version == DHL_PROTOCOL_VERSION);
        }
    CHECK(infos == 1 && m.session != 0);
    /* the v1 HELLO is refused with VERSION_MISMATCH and ends nothing */
    uint32_t sid = m.session;
    step(&m, &s, 2500, HELLO_WIRE, sizeof HELLO_WIRE);
    CHECK(m.session == sid && m.counters.rx_rejected == 1);
    /* the state stream: one JOINT_STATE per 1 / state_rate_hz (the session's watchdog ends it) */
    int states = 0;
    for (uint64_t t = 3000; t < 3000 + 1000000; t += 1000) {
        step(&m, &s, t, NULL, 0);
        dhl_decoder_init(&d);
        for (size_t i = 0; i < s.n; i++) states += dhl_decoder_push(&d, s.buf[i], &f);
    }
    CHECK(states == c->state_rate_hz || states == c->state_rate_hz + 1);
    CHECK(m.session == 0 && m.counters.sessions_ended == 1 && m.state == DHL_STATE_DISABLED);
}

/* ------------------------------------------------------------------ SET_GOAL's goal check */

/* |g| in long double: the reference the bound is judged by (exact for float32 squares) */
static long double norm_ld(const float g[DHL_GOAL_DIM])
{
    long double s = 0.0L;
    for (int i = 0; i < DHL_GOAL_DIM; i++) s += (long double)g[i] * (long double)g[i];
    return sqrtl(s);
}

static uint8_t refusal(const float g[DHL_GOAL_DIM], uint8_t *detail)
{
    *detail = 0xEE; /* must be written */
    return dhl_goal_refusal(&dhl_board_config, g, detail);
}

/* The largest float32 value of axis `axis` (sign `sign`, the others as in g) whose goal is
 * within the reach bound by the long-double reference; g[axis] is left at it. */
static void to_bound(float g[DHL_GOAL_DIM], int axis, float sign)
{
    const long double reach = (long double)dhl_board_config.reach_m;
    long double rest = 0.0L;
    for (int i = 0; i < DHL_GOAL_DIM; i++)
        if (i != axis) rest += (long double)g[i] * (long double)g[i];
    float a = (float)sqrtl(reach * reach - rest); /* near the bound, then exact float32 steps */
    g[axis] = sign * a;
    while (norm_ld(g) > reach) g[axis] = sign * (a = nextafterf(a, 0.0f));
    for (;;) {
        g[axis] = sign * nextafterf(a, INFINITY);
        if (norm_ld(g) > reach) break;
        a = nextafterf(a, INFINITY);
    }
    g[axis] = sign * a;
}

static void test_goal_refusal(void)
{
    const dhl_config_t *c = &dhl_board_config;
    const long double reach = (long double)c->reach_m;
    uint8_t d;
    CHECK(c->reach_m > 0.0 && c->reach_m == DHL_ROBOT_REACH_M_F64); /* the generated float64 bound */
    const float zero[DHL_GOAL_DIM] = {0.0f, 0.0f, 0.0f}, neg0[DHL_GOAL_DIM] = {-0.0f, 0.0f, -0.0f};
    const float tiny[DHL_GOAL_DIM] = {FLT_TRUE_MIN, -FLT_MIN, FLT_TRUE_MIN};
    CHECK(refusal(zero, &d) == 0 && d == 0);
    CHECK(refusal(neg0, &d) == 0 && d == 0);
    CHECK(refusal(tiny, &d) == 0 && d == 0);
    /* at and one float32 step past the reach bound, along each axis and both signs, and with the
     * other axes at half the reach (the norm's rounding matters there) */
    const float others[2] = {0.0f, 0.5f};
    for (int o = 0; o < 2; o++)
        for (int axis = 0; axis < DHL_GOAL_DIM; axis++)
            for (int sgn = -1; sgn <= 1; sgn += 2) {
                float g[DHL_GOAL_DIM];
                for (int i = 0; i < DHL_GOAL_DIM; i++) g[i] = (float)((long double)others[o] * reach) * (i % 2 ? -1.0f : 1.0f);
                to_bound(g, axis, (float)sgn);
                CHECK(norm_ld(g) <= reach);
                CHECK(refusal(g, &d) == 0 && d == 0);
                g[axis] = nextafterf(g[axis], (float)sgn * INFINITY);
                CHECK(norm_ld(g) > reach);
                CHECK(refusal(g, &d) == DHL_ERR_OUT_OF_RANGE && d == 0);
            }
    /* far out, and past float32's range when squared (the check must not overflow into a pass) */
    const float far[DHL_GOAL_DIM] = {0.0f, 0.0f, -10.0f}, huge[DHL_GOAL_DIM] = {FLT_MAX, -FLT_MAX, FLT_MAX};
    CHECK(refusal(far, &d) == DHL_ERR_OUT_OF_RANGE && d == 0);
    CHECK(refusal(huge, &d) == DHL_ERR_OUT_OF_RANGE && d == 0);
    /* non-finite on each axis, before any range check; detail = the first such axis */
    const float bad[3] = {NAN, INFINITY, -INFINITY};
    for (int b = 0; b < 3; b++)
        for (int axis = 0; axis < DHL_GOAL_DIM; axis++) {
            float g[DHL_GOAL_DIM] = {0.1f, 0.1f, 0.1f};
            g[axis] = bad[b];
            CHECK(refusal(g, &d) == DHL_ERR_NOT_FINITE && d == axis);
            g[(axis + 1) % DHL_GOAL_DIM] = 100.0f; /* out of range too: NOT_FINITE still */
            CHECK(refusal(g, &d) == DHL_ERR_NOT_FINITE && d == axis);
            for (int j = axis + 1; j < DHL_GOAL_DIM; j++) g[j] = NAN; /* the first one is named */
            CHECK(refusal(g, &d) == DHL_ERR_NOT_FINITE && d == axis);
        }
}

static void hex(const char *h, uint8_t *out, size_t n)
{
    for (size_t i = 0; i < n; i++) {
        unsigned v;
        sscanf(h + 2 * i, "%2x", &v);
        out[i] = (uint8_t)v;
    }
}

static void test_sha256(void)
{
    /* FIPS 180-2 example and RFC 4231 test case 2 */
    uint8_t out[32], want[32];
    dhl_sha256_t s;
    dhl_sha256_init(&s);
    dhl_sha256_update(&s, (const uint8_t *)"abc", 3);
    dhl_sha256_final(&s, out);
    hex("ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad", want, 32);
    CHECK(memcmp(out, want, 32) == 0);
    dhl_hmac_sha256((const uint8_t *)"Jefe", 4, (const uint8_t *)"what do ya want for nothing?", 28, out);
    hex("5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843", want, 32);
    CHECK(memcmp(out, want, 32) == 0);
    /* RFC 4231 case 6: a 131-byte key (hashed first) */
    uint8_t key[131];
    memset(key, 0xaa, sizeof key);
    const char *msg = "Test Using Larger Than Block-Size Key - Hash Key First";
    dhl_hmac_sha256(key, sizeof key, (const uint8_t *)msg, strlen(msg), out);
    hex("60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54", want, 32);
    CHECK(memcmp(out, want, 32) == 0);
    CHECK(dhl_ct_equal(out, want, 32) && !dhl_ct_equal(out, key, 8));
}

int main(void)
{
    test_crc();
    test_cobs();
    test_worked_examples();
    test_decoder_bounds();
    test_actuator();
    test_core_basics();
    test_goal_refusal();
    test_sha256();
    printf("%d checks, %d failures\n", checks, failures);
    return failures != 0;
}
