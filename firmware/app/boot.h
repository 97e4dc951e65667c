/* The boot of the core on a board: the core on the board's clock, UART and entropy, in FAULT with
 * DHL_FAULT_RESTART latched when the board says this boot follows a reset without a power cycle.
 * Apart from main()'s loop so that the host build tests it through the host board stub
 * (firmware/host/board_host.c, firmware/host/dhl_boot_test.c). */
#ifndef DHL_BOOT_H
#define DHL_BOOT_H

#include "dhl_mcu.h"

/* After board_init(): m is initialised on dhl_board_config at board_now_us(). */
void dhl_boot(dhl_mcu_t *m);

#endif
