/* The firmware's main loop: bytes from the UART ring into the core, the core's frames out, the
 * core's joint positions to the (board-specific) motors. Time is the board's free-running
 * counter; nothing here is timed by counting interrupts. */
#include <stdint.h>

#include "board.h"
#include "boot.h"
#include "dhl_config.h"
#include "dhl_mcu.h"
#ifdef DHL_HAVE_POLICY
#include "policy_selftest.h"
#include "dhl_policy.h"
/* the exported policy compiled in (make POLICY=dir); 1 once its boot self-test passed. Only
 * then is it handed to the core, which runs it in goals-only mode (SET_GOAL) and says so in
 * INFO (POLICY_ON_MCU). The build already refused a policy for other limits (policy_selftest.c). */
int dhl_policy_ok;

static void run_policy(void *ctx, const float *q, const float *q_target, const float *goal, float *q_target_next)
{
    (void)ctx;
    float tool[3], action[DHL_POLICY_N_JOINTS];
    dhl_policy_step(q, q_target, goal, q_target_next, tool, action);
}
#endif

static dhl_mcu_t mcu;

int main(void)
{
    board_init();
#ifdef DHL_HAVE_POLICY
    dhl_policy_ok = dhl_policy_selftest();
#endif
    dhl_boot(&mcu); /* FAULT with RESTART latched after a reset without a power cycle */
#ifdef DHL_HAVE_POLICY
    if (dhl_policy_ok)
        dhl_mcu_set_policy(&mcu, run_policy, 0);
#endif
    for (;;) {
        uint8_t buf[64];
        size_t n = 0;
        int c;
        while (n < sizeof buf && (c = board_uart_getc()) >= 0)
            buf[n++] = (uint8_t)c;
        dhl_mcu_step(&mcu, buf, n, board_now_us());
        board_actuate(mcu.joints.q, mcu.joints.n, mcu.grip.q[0]);
        board_watchdog_kick();
        if (board_uart_pump() == 0 && n == 0)
            board_idle(); /* until a byte arrives or the next wake-up tick (1 ms) */
    }
}
