/* The STM32F4's reset cause (RM0090 6.3.21, RCC_CSR), as a pure function so that the host build
 * tests the same decision the board makes at boot (firmware/host/board_host.c). */
#ifndef DHL_STM32F4_RESET_CAUSE_H
#define DHL_STM32F4_RESET_CAUSE_H

#include <stdint.h>

#define STM32_RCC_CSR_RMVF (1u << 24) /* write 1: clear the reset flags for the next reset */
/* reset flags of a restart without a power cycle: software, independent and window watchdog */
#define STM32_RCC_CSR_WARM ((1u << 28) | (1u << 29) | (1u << 30))

/* 1 if RCC_CSR says this boot follows a restart without a power cycle (QEMU netduinoplus2 reads
 * 0 there: a cold boot) */
static inline int stm32_reset_was_restart(uint32_t rcc_csr)
{
    return (rcc_csr & STM32_RCC_CSR_WARM) != 0u;
}

#endif
