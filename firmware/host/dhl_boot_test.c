/* The boot with its reset cause, on the host build under ASan + UBSan: app/boot.c through the
 * host board stub (host/board_host.c), whose reset cause is the STM32 board's own decision on an
 * RCC_CSR value set here (run by tests/test_firmware.py; make -C firmware check).
 *
 * A boot that follows a restart without a power cycle (hardware watchdog, software reset) starts
 * in FAULT, holding at the boot pose, with DHL_FAULT_RESTART latched: ENABLE and every motion
 * command are refused FAULT_LATCHED, a session opens and ends without clearing it, and only a
 * CLEAR in a session does (docs/protocol.md, FaultFlags). A cold boot starts DISABLED with no
 * fault. Exit status 0 iff every check passed; one line per failure. */
#include <stdio.h>
#include <string.h>

#include "board.h"
#include "board_host.h"
#include "boot.h"
#include "dhl_config.h"
#include "dhl_mcu.h"

/* RCC_CSR reset flags, written from RM0090 6.3.21 (not from the board's header) */
#define RM0090_BORRSTF (1u << 25)
#define RM0090_PINRSTF (1u << 26) /* set on every reset: the reset drives the NRST pin */
#define RM0090_PORRSTF (1u << 27)
#define RM0090_SFTRSTF (1u << 28)
#define RM0090_IWDGRSTF (1u << 29)
#define RM0090_WWDGRSTF (1u << 30)

#define STEP_US 1000u          /* between commands */
#define BOOT_US 5000u          /* the counter at boot */
#define LONG_WAIT_US 10000000u /* far past the session watchdog */

static int failures, checks;

#define CHECK(cond)                                                                                \
    do {                                                                                           \
        checks++;                                                                                  \
        if (!(cond)) {                                                                             \
            failures++;                                                                            \
            printf("FAIL %s:%d (%s): %s\n", __FILE__, __LINE__, what, #cond);                      \
        }                                                                                          \
    } while (0)

static const char *what = "";
static dhl_mcu_t mcu;
static uint16_t seq;
static uint32_t sid, ctr;

/* what the MCU answered to one command */
typedef struct {
    int ack, nack, info, state;
    uint8_t code;
    dhl_info_t inf;
    dhl_joint_state_t js;
} reply_t;

static reply_t run(uint8_t type, const uint8_t *payload, size_t len, uint64_t wait_us)
{
    static uint8_t wire[DHL_MAX_FRAME];
    reply_t r;
    memset(&r, 0, sizeof r);
    uint16_t s = seq++;
    size_t n = dhl_frame_encode(DHL_PROTOCOL_VERSION, type, s, payload, len, wire, sizeof wire);
    board_host_tx.n = 0;
    board_host_now_us += wait_us;
    dhl_mcu_step(&mcu, wire, n, board_host_now_us);
    dhl_decoder_t d;
    dhl_frame_t f;
    dhl_decoder_init(&d);
    for (size_t i = 0; i < board_host_tx.n; i++) {
        if (!dhl_decoder_push(&d, board_host_tx.buf[i], &f) || !f.layout_ok)
            continue;
        uint8_t det;
        if (f.msg_type == DHL_MSG_ACK) {
            dhl_ack_t a;
            if (dhl_ack_unpack(&a, f.payload, f.length, &det) == 0 && a.seq == s && a.msg_type == type)
                r.ack++;
        } else if (f.msg_type == DHL_MSG_NACK) {
            dhl_nack_t a;
            if (dhl_nack_unpack(&a, f.payload, f.length, &det) == 0 && a.seq == s && a.msg_type == type) {
                r.nack++;
                r.code = a.code;
            }
        } else if (f.msg_type == DHL_MSG_INFO) {
            r.info += dhl_info_unpack(&r.inf, f.payload, f.length, &det) == 0;
        } else if (f.msg_type == DHL_MSG_JOINT_STATE) {
            r.state += dhl_joint_state_unpack(&r.js, f.payload, f.length, &det) == 0;
        }
    }
    return r;
}

static reply_t session_cmd(uint8_t type)
{
    uint8_t p[DHL_SESSION_PREFIX_LEN];
    dhl_put_u32(p, sid);
    dhl_put_u32(p + 4, ++ctr);
    return run(type, p, sizeof p, STEP_US);
}

static reply_t hello(void)
{
    uint8_t p[DHL_MAX_PAYLOAD];
    dhl_hello_t h = {.limits_hash = dhl_board_config.limits_hash, .n_joints = dhl_board_config.n_joints};
    reply_t r = run(DHL_MSG_HELLO, p, dhl_hello_pack(&h, p), STEP_US);
    if (r.info && r.inf.hello_ok) {
        sid = r.inf.session_id;
        ctr = 0;
    }
    return r;
}

static reply_t targets_home(void)
{
    uint8_t p[DHL_MAX_PAYLOAD];
    dhl_set_joint_targets_t t = {.session_id = sid, .counter = ++ctr, .flags = 0, .n = dhl_board_config.n_joints};
    for (uint8_t i = 0; i < t.n; i++) t.positions[i] = 0.5f * (dhl_board_config.lower[i] + dhl_board_config.upper[i]);
    return run(DHL_MSG_SET_JOINT_TARGETS, p, dhl_set_joint_targets_pack(&t, p), STEP_US);
}

static reply_t gripper(void)
{
    uint8_t p[DHL_MAX_PAYLOAD];
    dhl_set_gripper_t g = {.session_id = sid, .counter = ++ctr, .opening = 0.5f * dhl_board_config.grip_max};
    return run(DHL_MSG_SET_GRIPPER, p, dhl_set_gripper_pack(&g, p), STEP_US);
}

static reply_t goal(void)
{
    uint8_t p[DHL_MAX_PAYLOAD];
    dhl_set_goal_t g = {.session_id = sid, .counter = ++ctr, .x = 0.0f, .y = 0.0f, .z = (float)(0.5 * dhl_board_config.reach_m)};
    return run(DHL_MSG_SET_GOAL, p, dhl_set_goal_pack(&g, p), STEP_US);
}

static void boot(uint32_t rcc_csr)
{
    board_host_rcc_csr = rcc_csr;
    board_host_now_us = BOOT_US;
    seq = 0;
    sid = ctr = 0;
    board_init();
    dhl_boot(&mcu);
}

static void check_held_at_boot_pose(void)
{
    const dhl_config_t *c = &dhl_board_config;
    for (uint8_t i = 0; i < c->n_joints; i++) CHECK(mcu.joints.q[i] == c->home[i] && mcu.joints.target[i] == c->home[i]);
    CHECK(!(dhl_mcu_status(&mcu) & (DHL_STATUS_MOVING | DHL_STATUS_GOAL_MODE)));
}

static void test_cold_boot(uint32_t rcc_csr, const char *name)
{
    what = name;
    boot(rcc_csr);
    CHECK(!board_restarted());
    CHECK(mcu.state == DHL_STATE_DISABLED && mcu.faults == 0 && mcu.session == 0);
    check_held_at_boot_pose();
    reply_t r = run(DHL_MSG_GET_STATE, NULL, 0, STEP_US);
    CHECK(r.state == 1 && r.js.state == DHL_STATE_DISABLED && r.js.faults == 0);
    r = hello();
    CHECK(r.info == 1 && r.inf.hello_ok == 1 && sid != 0);
    r = session_cmd(DHL_MSG_ENABLE);
    CHECK(r.ack == 1 && r.nack == 0 && mcu.state == DHL_STATE_ENABLED);
    r = targets_home();
    CHECK(r.nack == 0 && r.state == 1 && mcu.counters.targets_applied == 1);
}

static void test_restart_boot(uint32_t rcc_csr, const char *name)
{
    what = name;
    boot(rcc_csr);
    CHECK(board_restarted());
    CHECK(mcu.state == DHL_STATE_FAULT && mcu.faults == DHL_FAULT_RESTART && mcu.session == 0);
    check_held_at_boot_pose();
    /* a host that reads the state before any session is told why */
    reply_t r = run(DHL_MSG_GET_STATE, NULL, 0, STEP_US);
    CHECK(r.state == 1 && r.js.state == DHL_STATE_FAULT && r.js.faults == DHL_FAULT_RESTART);
    /* a session opens, but nothing moves the arm until CLEAR */
    r = hello();
    CHECK(r.info == 1 && r.inf.hello_ok == 1 && sid != 0);
    r = session_cmd(DHL_MSG_ENABLE);
    CHECK(r.nack == 1 && r.code == DHL_ERR_FAULT_LATCHED && r.ack == 0 && mcu.state == DHL_STATE_FAULT);
    r = targets_home();
    CHECK(r.nack == 1 && r.code == DHL_ERR_FAULT_LATCHED && mcu.counters.targets_applied == 0);
    r = gripper();
    CHECK(r.nack == 1 && r.code == DHL_ERR_FAULT_LATCHED && mcu.counters.gripper_applied == 0);
    r = goal();
    CHECK(r.nack == 1 && r.code == DHL_ERR_FAULT_LATCHED && mcu.counters.goals_applied == 0);
    session_cmd(DHL_MSG_DISABLE); /* DISABLE is no CLEAR */
    CHECK(mcu.state == DHL_STATE_FAULT && mcu.faults == DHL_FAULT_RESTART);
    check_held_at_boot_pose();
    /* the session's watchdog ends it; the latch stays */
    r = run(DHL_MSG_GET_STATE, NULL, 0, LONG_WAIT_US);
    CHECK(mcu.session == 0 && r.js.state == DHL_STATE_FAULT && r.js.faults == DHL_FAULT_RESTART);
    /* an e-stop adds its own flag; one CLEAR in a new session clears both */
    r = hello();
    CHECK(r.inf.hello_ok == 1);
    r = run(DHL_MSG_ESTOP, NULL, 0, STEP_US);
    CHECK(r.ack == 1 && mcu.state == DHL_STATE_ESTOP && mcu.faults == (DHL_FAULT_RESTART | DHL_FAULT_ESTOP));
    r = session_cmd(DHL_MSG_CLEAR);
    CHECK(r.ack == 1 && mcu.state == DHL_STATE_DISABLED && mcu.faults == 0);
    check_held_at_boot_pose();
    r = session_cmd(DHL_MSG_ENABLE);
    CHECK(r.ack == 1 && mcu.state == DHL_STATE_ENABLED);
    r = targets_home();
    CHECK(r.nack == 0 && r.state == 1 && r.js.faults == 0 && mcu.counters.targets_applied == 1);
}

int main(void)
{
    test_cold_boot(0u, "QEMU netduinoplus2: RCC_CSR reads 0");
    test_cold_boot(RM0090_PORRSTF | RM0090_BORRSTF | RM0090_PINRSTF, "power-on reset");
    test_cold_boot(RM0090_BORRSTF | RM0090_PINRSTF, "brown-out reset");
    test_restart_boot(RM0090_IWDGRSTF | RM0090_PINRSTF, "independent watchdog reset");
    test_restart_boot(RM0090_WWDGRSTF | RM0090_PINRSTF, "window watchdog reset");
    test_restart_boot(RM0090_SFTRSTF | RM0090_PINRSTF, "software reset");
    test_restart_boot(RM0090_IWDGRSTF | RM0090_PORRSTF | RM0090_BORRSTF | RM0090_PINRSTF,
                      "watchdog reset with the power-on flags never cleared");
    /* the board clears the flags (RMVF) at boot: the next boot, with none set, is a cold one */
    test_restart_boot(RM0090_IWDGRSTF | RM0090_PINRSTF, "watchdog reset, then a boot with the flags cleared");
    test_cold_boot(board_host_rcc_csr, "the boot after it");
    printf("%d checks, %d failures\n", checks, failures);
    return failures != 0;
}
