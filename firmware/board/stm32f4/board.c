/* STM32F405/F407 board layer (RM0090), register-level. The path to real hardware: it builds with
 * the same core and main loop as the QEMU board, and runs in QEMU as -M netduinoplus2 (which has
 * no watchdog model: there the IWDG writes are ignored).
 *
 * Clocks: the reset HSI at 16 MHz, no PLL (a production build sets the PLL for 168 MHz and
 * rescales BRR and the prescaler). USART1 on PA9 (TX) / PA10 (RX), AF7, 1 Mbaud, RX interrupt
 * into a ring buffer; TIM2 (32 bit) free-running at 1 MHz is the clock; the independent
 * watchdog (IWDG, LSI about 32 kHz) is the backstop at about 2 s; the RNG gives session ids.
 * Hardware-specific and not written here: motor drivers (PWM timers, enable lines, the e-stop
 * relay), encoder inputs, current sensing; they belong in board_actuate(). */
#include <stdbool.h>
#include <stdint.h>

#include "board.h"
#include "reset_cause.h"

#define REG(addr) (*(volatile uint32_t *)(addr))

#define RCC_BASE 0x40023800u
#define RCC_AHB1ENR REG(RCC_BASE + 0x30)
#define RCC_AHB2ENR REG(RCC_BASE + 0x34)
#define RCC_APB1ENR REG(RCC_BASE + 0x40)
#define RCC_APB2ENR REG(RCC_BASE + 0x44)
#define RCC_CSR REG(RCC_BASE + 0x74)
#define HSI_HZ 16000000u

#define GPIOA_BASE 0x40020000u
#define GPIOA_MODER REG(GPIOA_BASE + 0x00)
#define GPIOA_AFRH REG(GPIOA_BASE + 0x24)

#define USART1_BASE 0x40011000u
#define USART_SR REG(USART1_BASE + 0x00)
#define USART_DR REG(USART1_BASE + 0x04)
#define USART_BRR REG(USART1_BASE + 0x08)
#define USART_CR1 REG(USART1_BASE + 0x0C)
#define USART_SR_ORE (1u << 3)
#define USART_SR_RXNE (1u << 5)
#define USART_SR_TXE (1u << 7)
#define USART_CR1_RE (1u << 2)
#define USART_CR1_TE (1u << 3)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_UE (1u << 13)
#define BAUD 1000000u
#define USART1_IRQ 37u

#define TIM2_BASE 0x40000000u
#define TIM2_CR1 REG(TIM2_BASE + 0x00)
#define TIM2_EGR REG(TIM2_BASE + 0x14)
#define TIM2_CNT REG(TIM2_BASE + 0x24)
#define TIM2_PSC REG(TIM2_BASE + 0x28)
#define TIM2_ARR REG(TIM2_BASE + 0x2C)

#define IWDG_KR REG(0x40003000u + 0x00)
#define IWDG_PR REG(0x40003000u + 0x04)
#define IWDG_RLR REG(0x40003000u + 0x08)

#define RNG_CR REG(0x50060800u + 0x00)
#define RNG_SR REG(0x50060800u + 0x04)
#define RNG_DR REG(0x50060800u + 0x08)

#define SYST_CSR REG(0xE000E010u)
#define SYST_RVR REG(0xE000E014u)
#define SYST_CVR REG(0xE000E018u)
#define NVIC_ISER(n) REG(0xE000E100u + 4u * (n))

#define RX_RING 1024u
#define TX_QUEUE 2048u
_Static_assert((RX_RING & (RX_RING - 1u)) == 0, "RX_RING must be a power of two");

static volatile uint8_t rx_ring[RX_RING];
static volatile uint32_t rx_head, rx_tail, rx_overruns;
static uint8_t tx_queue[TX_QUEUE];
static uint32_t tx_start, tx_end;
static uint32_t counter_last;
static uint64_t counter_high;
__attribute__((section(".noinit"))) static uint32_t boot_count;
static int restarted;

void USART1_IRQHandler(void)
{
    /* reading SR then DR clears RXNE and ORE */
    while (USART_SR & (USART_SR_RXNE | USART_SR_ORE)) {
        uint32_t sr = USART_SR;
        uint8_t b = (uint8_t)USART_DR;
        if (sr & USART_SR_ORE)
            rx_overruns++;
        uint32_t h = rx_head;
        if (h - rx_tail < RX_RING) {
            rx_ring[h & (RX_RING - 1u)] = b;
            rx_head = h + 1u;
        } else {
            rx_overruns++;
        }
    }
}

void SysTick_Handler(void) {}

void board_init(void)
{
    boot_count++;
    restarted = stm32_reset_was_restart(RCC_CSR); /* QEMU netduinoplus2 reads 0 here: a cold boot */
    RCC_CSR |= STM32_RCC_CSR_RMVF;                /* clear the flags for the next reset */
    RCC_AHB1ENR |= 1u << 0;  /* GPIOA */
    RCC_AHB2ENR |= 1u << 6;  /* RNG */
    RCC_APB1ENR |= 1u << 0;  /* TIM2 */
    RCC_APB2ENR |= 1u << 4;  /* USART1 */
    GPIOA_MODER = (GPIOA_MODER & ~(0xFu << 18)) | (0xAu << 18);         /* PA9, PA10: alternate function */
    GPIOA_AFRH = (GPIOA_AFRH & ~(0xFFu << 4)) | (0x77u << 4);           /* AF7: USART1 */
    USART_BRR = HSI_HZ / BAUD;                                           /* 16x oversampling */
    USART_CR1 = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
    NVIC_ISER(USART1_IRQ / 32u) = 1u << (USART1_IRQ % 32u);

    TIM2_PSC = HSI_HZ / 1000000u - 1u; /* 1 MHz */
    TIM2_ARR = 0xFFFFFFFFu;
    TIM2_EGR = 1u;                     /* load the prescaler */
    TIM2_CR1 = 1u;
    counter_last = TIM2_CNT;

    RNG_CR = 1u << 2;

    IWDG_KR = 0x5555u; /* unlock PR, RLR */
    IWDG_PR = 4u;      /* LSI / 64: about 500 Hz */
    IWDG_RLR = 1000u;  /* about 2 s */
    IWDG_KR = 0xCCCCu; /* start (it cannot be stopped) */

    SYST_RVR = HSI_HZ / 1000u - 1u;
    SYST_CVR = 0;
    SYST_CSR = 7u;
    __asm volatile("cpsie i" ::: "memory");
}

uint64_t board_now_us(void)
{
    uint32_t c = TIM2_CNT;
    if (c < counter_last)
        counter_high += 1ull << 32;
    counter_last = c;
    return counter_high | c;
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
    if (n > TX_QUEUE - tx_end) {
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
    while (tx_start < tx_end && (USART_SR & USART_SR_TXE))
        USART_DR = tx_queue[tx_start++];
    return tx_end - tx_start;
}

void board_watchdog_kick(void) { IWDG_KR = 0xAAAAu; }

int board_restarted(void) { return restarted; }

void board_idle(void)
{
    __asm volatile("cpsid i" ::: "memory");
    if (rx_tail == rx_head)
        __asm volatile("wfi");
    __asm volatile("cpsie i" ::: "memory");
}

uint32_t board_entropy(void)
{
    /* the RNG when it has a number (a few bounded polls: QEMU does not model it), mixed with the
     * timer's phase at the HELLO and the boot count */
    uint32_t x = TIM2_CNT ^ (boot_count * 0x9E3779B9u);
    for (int i = 0; i < 64; i++)
        if (RNG_SR & 1u) {
            x ^= RNG_DR;
            break;
        }
    x ^= x >> 16;
    x *= 0x7FEB352Du;
    x ^= x >> 15;
    return x;
}

void board_actuate(const float *q, size_t n, float gripper)
{
    (void)q; /* hardware-specific: PWM duty / step commands to the motor drivers go here */
    (void)n;
    (void)gripper;
}
