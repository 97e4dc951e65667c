/* The core on stdin/stdout, for differential tests against the Python simulator
 * (tests/test_firmware.py). One command per line:
 *   T <t_us> <hex bytes or ->    step at t_us with these received bytes; prints "O <hex or ->"
 *   Q                            prints "S <state> <faults> <targets_applied> <applied> <rx_dropped> <session> q_0 .. q_n-1"
 *   V <key hex or -> <wire hex>  decodes one frame with the core's decoder and the generated
 *                                unpack/pack; prints "V <ok> <version> <type> <seq> <layout_ok>
 *                                <signed> <mac_ok or -> <body hex> <re-stuffed wire hex>
 *                                <repacked payload hex or ->" (ok 0: dropped)
 * The config is the board's (dhl_robot.h from the robot YAML). Session ids come from a fixed
 * generator seeded by argv[1] (default 1), so runs are reproducible. */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>

#include "dhl_config.h"
#include "dhl_host.h"
#include "dhl_sha256.h"

static dhl_mcu_t mcu;
static uint64_t rng;

static uint32_t entropy(void *ctx)
{
    (void)ctx;
    rng = rng * 6364136223846793005ull + 1442695040888963407ull; /* Knuth's MMIX LCG */
    return (uint32_t)(rng >> 32);
}
static host_sink_t sink;
static char line[1 << 20];
static uint8_t data[1 << 19];

static int hexval(char c)
{
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static size_t parse_hex(const char **pp, uint8_t *out, size_t cap)
{
    const char *p = *pp;
    size_t n = 0;
    while (*p == ' ') p++;
    while (hexval(p[0]) >= 0 && hexval(p[1]) >= 0 && n < cap) {
        out[n++] = (uint8_t)(hexval(p[0]) * 16 + hexval(p[1]));
        p += 2;
    }
    while (*p && *p != ' ' && *p != '\n') p++; /* a "-" */
    *pp = p;
    return n;
}

static void print_hex(const uint8_t *p, size_t n)
{
    fputc(' ', stdout);
    if (n == 0) fputc('-', stdout);
    for (size_t i = 0; i < n; i++) printf("%02x", p[i]);
}

/* unpack with the generated code, pack again: the payload bytes back, or 0 if unpack refused */
static size_t repack(const dhl_frame_t *f, uint8_t *out)
{
    uint8_t d;
    const uint8_t *p = f->payload;
    size_t n = f->length;
    union {
        dhl_hello_t a; dhl_heartbeat_t b; dhl_enable_t c; dhl_disable_t e; dhl_estop_t g; dhl_clear_t h;
        dhl_get_state_t i; dhl_end_session_t j; dhl_set_joint_targets_t k; dhl_set_gripper_t l; dhl_info_t m;
        dhl_joint_state_t o; dhl_ack_t q; dhl_nack_t r;
    } u;
#define RP(T, F) return dhl_##T##_unpack(&u.F, p, n, &d) ? 0 : dhl_##T##_pack(&u.F, out)
    switch (f->msg_type) {
    case DHL_MSG_HELLO: RP(hello, a);
    case DHL_MSG_HEARTBEAT: RP(heartbeat, b);
    case DHL_MSG_ENABLE: RP(enable, c);
    case DHL_MSG_DISABLE: RP(disable, e);
    case DHL_MSG_ESTOP: RP(estop, g);
    case DHL_MSG_CLEAR: RP(clear, h);
    case DHL_MSG_GET_STATE: RP(get_state, i);
    case DHL_MSG_END_SESSION: RP(end_session, j);
    case DHL_MSG_SET_JOINT_TARGETS: RP(set_joint_targets, k);
    case DHL_MSG_SET_GRIPPER: RP(set_gripper, l);
    case DHL_MSG_INFO: RP(info, m);
    case DHL_MSG_JOINT_STATE: RP(joint_state, o);
    case DHL_MSG_ACK: RP(ack, q);
    case DHL_MSG_NACK: RP(nack, r);
    default: return 0;
    }
#undef RP
}

static void vector(const char *p)
{
    static uint8_t key[DHL_MAX_KEY_LEN], wire[DHL_MAX_FRAME * 2], rewire[DHL_MAX_FRAME + 8], out[DHL_MAX_PAYLOAD];
    size_t key_len = parse_hex(&p, key, sizeof key);
    size_t n = parse_hex(&p, wire, sizeof wire);
    static dhl_decoder_t d;
    dhl_frame_t f;
    int ok = 0;
    dhl_decoder_init(&d);
    for (size_t i = 0; i < n; i++)
        if (dhl_decoder_push(&d, wire[i], &f))
            ok = 1;
    printf("V %d", ok);
    if (ok) {
        printf(" %u %u %u %d %d", f.version, f.msg_type, f.seq, f.layout_ok, f.is_signed);
        if (f.is_signed && key_len) {
            uint8_t mac[DHL_SHA256_LEN];
            dhl_hmac_sha256(key, key_len, f.body, f.signed_len, mac);
            printf(" %d", dhl_ct_equal(mac, f.mac, DHL_MAC_LEN));
        } else {
            fputs(" -", stdout);
        }
        print_hex(f.body, f.n);
        print_hex(rewire, dhl_wire_from_body(f.body, f.n, rewire, sizeof rewire));
        print_hex(out, f.layout_ok ? repack(&f, out) : 0);
    }
    fputc('\n', stdout);
}

int main(int argc, char **argv)
{
    int booted = 0;
    rng = argc > 1 ? strtoull(argv[1], NULL, 10) : 1u;
    while (fgets(line, sizeof line, stdin)) {
        if (line[0] == 'T') {
            char *p = line + 1;
            uint64_t t = strtoull(p, &p, 10);
            while (*p == ' ') p++;
            size_t n = 0;
            while (hexval(p[0]) >= 0 && hexval(p[1]) >= 0 && n < sizeof data) {
                data[n++] = (uint8_t)(hexval(p[0]) * 16 + hexval(p[1]));
                p += 2;
            }
            if (!booted) {
                dhl_mcu_init(&mcu, &dhl_board_config, t, host_sink_send, &sink, entropy, NULL);
                booted = 1;
            }
            sink.n = 0;
            dhl_mcu_step(&mcu, data, n, t);
            fputs("O ", stdout);
            if (sink.n == 0) fputc('-', stdout);
            for (size_t i = 0; i < sink.n; i++) printf("%02x", sink.buf[i]);
            fputc('\n', stdout);
        } else if (line[0] == 'V') {
            vector(line + 1);
        } else if (line[0] == 'Q' && booted) {
            printf("S %d %u %" PRIu32 " %" PRIu32 " %" PRIu32 " %" PRIu32, (int)mcu.state, (unsigned)mcu.faults,
                   mcu.counters.targets_applied, mcu.counters.applied, dhl_rx_dropped(&mcu.dec.stats), mcu.session);
            for (uint8_t i = 0; i < mcu.joints.n; i++) printf(" %.9g", (double)mcu.joints.q[i]);
            fputc('\n', stdout);
        }
        fflush(stdout);
    }
    return 0;
}
