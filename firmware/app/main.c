/* The firmware's main loop: bytes from the UART ring into the core, the core's frames out, the
 * core's joint positions to the (board-specific) motors. Time is the board's free-running
 * counter; nothing here is timed by counting interrupts. */
#include <stdint.h>

#include "board.h"
#include "dhl_config.h"
#include "dhl_mcu.h"
#ifdef DHL_HAVE_POLICY
#include "policy_selftest.h"
/* the exported policy compiled in (make POLICY=dir); 1 once its boot self-test passed. A mode
 * that runs it at the control rate on goals sent by the host needs a message the protocol
 * (v2) does not have yet. */
int dhl_policy_ok;
#endif

static dhl_mcu_t mcu;

static int send_to_uart(void *ctx, const uint8_t *p, size_t n)
{
    (void)ctx;
    return board_uart_send(p, n);
}

static uint32_t entropy(void *ctx)
{
    (void)ctx;
    return board_entropy();
}

int main(void)
{
    board_init();
#ifdef DHL_HAVE_POLICY
    dhl_policy_ok = dhl_policy_selftest();
#endif
    dhl_mcu_init(&mcu, &dhl_board_config, board_now_us(), send_to_uart, 0, entropy, 0);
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
