/* The host board stub (board_host.c): board.h for the host build, driven by a test. */
#ifndef DHL_BOARD_HOST_H
#define DHL_BOARD_HOST_H

#include <stdint.h>

#include "dhl_host.h"

/* The reset-cause register the next board_init() reads (the STM32's RCC_CSR; QEMU reads 0), and
 * clears, as the STM32 board does with RMVF. */
extern uint32_t board_host_rcc_csr;
/* board_now_us() */
extern uint64_t board_host_now_us;
/* what the core sent through board_uart_send() */
extern host_sink_t board_host_tx;

#endif
