/* MPS2 AN386 (Cortex-M4F) as QEMU 7.2 emulates it: CMSDK APB UART0, the FPGAIO 25 MHz counter,
 * the CMSDK APB watchdog (its interrupt is the NMI), SysTick as a wake-up tick only.
 * Register-level: no CMSIS or vendor HAL exists for this board in Debian. */
#include <stdbool.h>
#include <stdint.h>

#include "board.h"

#define REG(addr) (*(volatile uint32_t *)(addr))

/* CMSDK APB UART0 */
#define UART0_BASE 0x40004000u
#define UART_DATA REG(UART0_BASE + 0x000)
#define UART_STATE REG(UART0_BASE + 0x004)
#define UART_CTRL REG(UART0_BASE + 0x008)
#define UART_INTCLEAR REG(UART0_BASE + 0x00C)
#define UART_BAUDDIV REG(UART0_BASE + 0x010)
#define UART_STATE_TXFULL (1u << 0)
#define UART_STATE_RXFULL (1u << 1)
#define UART_CTRL_TXEN (1u << 0)
#define UART_CTRL_RXEN (1u << 1)
#define UART_CTRL_RXINTEN (1u << 3)
#define UART_INT_RX (1u << 1)
#define UART0_RX_IRQ 0u

/* FPGAIO: COUNTER counts the 25 MHz reference clock from power-on (QEMU: the virtual clock,
 * which keeps wall time) */
#define FPGAIO_COUNTER REG(0x40028000u + 0x018)
#define COUNTER_HZ 25000000u

/* CMSDK APB watchdog: counts WDOGCLK (25 MHz) down from LOAD; at zero it raises its interrupt
 * (wired to the NMI) and reloads; at zero again with the interrupt still set it resets. */
#define WDOG_BASE 0x40008000u
#define WDOG_LOAD REG(WDOG_BASE + 0x000)
#define WDOG_CTRL REG(WDOG_BASE + 0x008)
#define WDOG_INTCLR REG(WDOG_BASE + 0x00C)
#define WDOG_LOCK REG(WDOG_BASE + 0xC00)
#define WDOG_UNLOCK_KEY 0x1ACCE551u
#define WDOG_CTRL_INTEN (1u << 0)
#define WDOG_CTRL_RESEN (1u << 1)
/* NMI after 1 s without a kick, reset after 2 s. Far above the protocol's 250 ms, which the
 * core enforces on the counter: this only catches a main loop that hangs. (Generous because
 * QEMU's virtual clock runs on while the host deschedules it.) */
#define WDOG_TIMEOUT_S 1u

/* SysTick: a wake-up tick for WFI, 1 kHz. Its interrupt count is never used as time. */
#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)
#define SYSCLK_HZ 25000000u
#define WAKE_HZ 1000u

#define NVIC_ISER0 REG(0xE000E100u)

/* receive ring: a power of two, filled by the RX interrupt, emptied by the main loop */
#define RX_RING 1024u
#define TX_QUEUE 2048u /* like mcu-sim's backlog: about 25 JOINT_STATEs */
_Static_assert((RX_RING & (RX_RING - 1u)) == 0, "RX_RING must be a power of two");

static volatile uint8_t rx_ring[RX_RING];
static volatile uint32_t rx_head; /* written by the interrupt only */
static volatile uint32_t rx_tail; /* written by the main loop only */
static volatile uint32_t rx_overruns;

static uint8_t tx_queue[TX_QUEUE];
static uint32_t tx_start, tx_end;

static uint32_t counter_last;
static uint64_t counter_high;

__attribute__((section(".noinit"))) static uint32_t boot_count;
__attribute__((section(".noinit"))) static uint32_t boot_magic;
#define BOOT_MAGIC 0x44484C42u
static int restarted; /* RAM kept its boot count: a warm reset (the AN386 has no reset-cause register) */

void UART0RX_Handler(void)
{
    /* clear first, then empty the data register: a byte that lands after the loop raises the
     * interrupt again. (The other order loses it for good: RXFULL stays set, QEMU passes no
     * more input, and nothing ever interrupts again.) */
    UART_INTCLEAR = UART_INT_RX;
    while (UART_STATE & UART_STATE_RXFULL) {
        uint8_t b = (uint8_t)UART_DATA;
        uint32_t h = rx_head;
        if (h - rx_tail < RX_RING) {
            rx_ring[h & (RX_RING - 1u)] = b;
            rx_head = h + 1u;
        } else {
            rx_overruns++; /* the frame it belonged to fails its CRC and is dropped */
        }
    }
}

void SysTick_Handler(void) {}

void NMI_Handler(void)
{
    /* the hardware watchdog's first stage: the main loop has not run for WDOG_TIMEOUT_S. Cut the
     * motors (hardware-specific; nothing on QEMU) and let the second stage reset the MCU. */
    for (;;)
        ;
}

void board_init(void)
{
    if (boot_magic != BOOT_MAGIC) {
        boot_magic = BOOT_MAGIC;
        boot_count = 0;
    }
    boot_count++;
    restarted = boot_count > 1u;

    UART_BAUDDIV = 16; /* QEMU ignores the rate; a real AN386 at 25 MHz: 1.5625 Mbaud */
    UART_CTRL = UART_CTRL_TXEN | UART_CTRL_RXEN | UART_CTRL_RXINTEN;
    NVIC_ISER0 = 1u << UART0_RX_IRQ;

    WDOG_LOCK = WDOG_UNLOCK_KEY;
    WDOG_LOAD = SYSCLK_HZ * WDOG_TIMEOUT_S;
    WDOG_CTRL = WDOG_CTRL_INTEN | WDOG_CTRL_RESEN;
    WDOG_LOCK = 0;

    SYST_RVR = SYSCLK_HZ / WAKE_HZ - 1u;
    SYST_CVR = 0;
    SYST_CSR = 7u; /* processor clock, interrupt, enable */
    counter_last = FPGAIO_COUNTER;
    __asm volatile("cpsie i" ::: "memory");
}

int board_restarted(void) { return restarted; }

uint64_t board_now_us(void)
{
    uint32_t c = FPGAIO_COUNTER;
    if (c < counter_last)
        counter_high += 1ull << 32;
    counter_last = c;
    return (counter_high | c) / (COUNTER_HZ / 1000000u);
}

int board_uart_getc(void)
{
    uint32_t t = rx_tail;
    if (t == rx_head)
        return -1;
    uint8_t b = rx_ring[t & (RX_RING - 1u)];
    rx_tail = t + 1u;
    return b;
}

uint32_t board_uart_rx_overruns(void) { return rx_overruns; }

int board_uart_send(const uint8_t *p, size_t n)
{
    if (tx_start == tx_end)
        tx_start = tx_end = 0;
    if (n > TX_QUEUE - tx_end) { /* compact, then give up if it still does not fit */
        for (uint32_t i = tx_start; i < tx_end; i++)
            tx_queue[i - tx_start] = tx_queue[i];
        tx_end -= tx_start;
        tx_start = 0;
        if (n > TX_QUEUE - tx_end)
            return 0;
    }
    for (size_t i = 0; i < n; i++)
        tx_queue[tx_end++] = p[i];
    return 1;
}

size_t board_uart_pump(void)
{
    while (tx_start < tx_end && !(UART_STATE & UART_STATE_TXFULL))
        UART_DATA = tx_queue[tx_start++];
    return tx_end - tx_start;
}

void board_watchdog_kick(void)
{
    WDOG_LOCK = WDOG_UNLOCK_KEY;
    WDOG_INTCLR = 1u; /* clears the interrupt and reloads the counter */
    WDOG_LOCK = 0;
}

void board_idle(void)
{
    /* PRIMASK set around the check: an interrupt that arrives after it still ends the WFI */
    __asm volatile("cpsid i" ::: "memory");
    if (rx_tail == rx_head)
        __asm volatile("wfi");
    __asm volatile("cpsie i" ::: "memory");
}

uint32_t board_entropy(void)
{
    /* the counter's low bits at the moment of a host's HELLO carry the host's timing jitter;
     * the boot counter separates warm resets; a hardware RNG belongs here on a real part */
    uint32_t x = FPGAIO_COUNTER ^ (boot_count * 0x9E3779B9u);
    x ^= x >> 16;
    x *= 0x7FEB352Du;
    x ^= x >> 15;
    return x;
}

void board_actuate(const float *q, size_t n, float gripper)
{
    (void)q; /* hardware-specific: no motors on QEMU, the core's model is the arm */
    (void)n;
    (void)gripper;
}
