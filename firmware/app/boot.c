#include "boot.h"

#include "board.h"
#include "dhl_config.h"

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

void dhl_boot(dhl_mcu_t *m)
{
    dhl_mcu_init(m, &dhl_board_config, board_now_us(), send_to_uart, 0, entropy, 0);
    if (board_restarted())
        dhl_mcu_restarted(m);
}
