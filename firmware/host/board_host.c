/* board.h on the host: the stub the host tests boot the core through (app/boot.c). Its reset
 * cause is the STM32 board's own decision (board/stm32f4/reset_cause.h) on a register the test
 * sets; time, UART output and entropy are plain variables. Never built for a board. */
#include "board.h"
#include "board_host.h"
#include "stm32f4/reset_cause.h"

uint32_t board_host_rcc_csr;
uint64_t board_host_now_us;
host_sink_t board_host_tx;

static int restarted;
static uint32_t lcg = 1u;

void board_init(void)
{
    restarted = stm32_reset_was_restart(board_host_rcc_csr);
    board_host_rcc_csr = 0; /* RMVF: the next reset starts with the flags cleared */
}

int board_restarted(void) { return restarted; }
uint64_t board_now_us(void) { return board_host_now_us; }
int board_uart_getc(void) { return -1; }
uint32_t board_uart_rx_overruns(void) { return 0; }
int board_uart_send(const uint8_t *p, size_t n) { return host_sink_send(&board_host_tx, p, n); }
size_t board_uart_pump(void) { return 0; }
void board_watchdog_kick(void) {}
void board_idle(void) {}
uint32_t board_entropy(void) { return lcg = lcg * 1664525u + 1013904223u; }

void board_actuate(const float *q, size_t n, float gripper)
{
    (void)q;
    (void)n;
    (void)gripper;
}
