/* What the portable core needs from a board. One implementation per board directory:
 * board/mps2_an386 (QEMU), board/stm32f4 (the path to real hardware). */
#ifndef DHL_BOARD_H
#define DHL_BOARD_H

#include <stddef.h>
#include <stdint.h>

/* Clocks, UART, hardware watchdog, FPU (the FPU is enabled in the reset handler, before C runs). */
void board_init(void);

/* 1 if this boot follows a reset without a power cycle (the hardware watchdog, a software
 * reset): the arm was let go mid-run, so the core boots in FAULT with DHL_FAULT_RESTART latched
 * and the host reads why (docs/protocol.md, FaultFlags). Valid after board_init. */
int board_restarted(void);

/* Microseconds since boot from the free-running hardware counter, extended to 64 bits; call at
 * least once per counter wrap (QEMU mps2: 2^32 / 25 MHz = 171 s). Never SysTick interrupt
 * counts: those fall behind wall time under host load. */
uint64_t board_now_us(void);

/* Next received byte from the interrupt-fed ring buffer, or -1 if none. */
int board_uart_getc(void);

/* Bytes lost because the receive ring was full. */
uint32_t board_uart_rx_overruns(void);

/* Queue bytes for sending; all or nothing (returns 0 if they do not fit). */
int board_uart_send(const uint8_t *p, size_t n);

/* Move queued bytes to the UART as far as it takes them; returns the bytes still queued. */
size_t board_uart_pump(void);

/* Restart the hardware watchdog (the backstop for a main loop that hangs). */
void board_watchdog_kick(void);

/* Sleep until an interrupt (a received byte, or the periodic wake-up tick). */
void board_idle(void);

/* Bits that differ across boots and sessions (session identifiers, docs/protocol.md): mixes the
 * free-running counter's phase with a boot counter kept in RAM that survives a warm reset. A
 * board with a hardware RNG returns that instead. */
uint32_t board_entropy(void);

/* Hardware-specific: drive the joint and gripper motors toward positions q (rad) and gripper
 * opening g (m). On QEMU this does nothing (the model is the arm); a real board runs its
 * position servo and reads its encoders here. */
void board_actuate(const float *q, size_t n, float gripper);

#endif
