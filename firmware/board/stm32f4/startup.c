/* Reset handler and vector table for the STM32F405/F407 (Cortex-M4F). As on every board here, the
 * FPU is enabled (CPACR) before any C code that may use it runs. */
#include <stdint.h>

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
extern int main(void);

void Reset_Handler(void);
void Default_Handler(void);
void NMI_Handler(void);
void SysTick_Handler(void);
void USART1_IRQHandler(void);

#define SCB_CPACR (*(volatile uint32_t *)0xE000ED88u)

void Reset_Handler(void)
{
    SCB_CPACR |= (0xFu << 20); /* CP10, CP11: full access */
    __asm volatile("dsb\n\tisb" ::: "memory");
    uint32_t *src = &_sidata, *dst = &_sdata;
    while (dst < &_edata)
        *dst++ = *src++;
    for (dst = &_sbss; dst < &_ebss;)
        *dst++ = 0;
    (void)main();
    for (;;)
        __asm volatile("wfi");
}

void Default_Handler(void)
{
    for (;;) /* an unexpected exception: stop kicking, the independent watchdog resets the MCU */
        ;
}

void NMI_Handler(void) __attribute__((weak, alias("Default_Handler")));
void HardFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void MemManage_Handler(void) __attribute__((weak, alias("Default_Handler")));
void BusFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void UsageFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void SVC_Handler(void) __attribute__((weak, alias("Default_Handler")));
void PendSV_Handler(void) __attribute__((weak, alias("Default_Handler")));

#define N_IRQ 82 /* STM32F405/F407 (RM0090, table 61) */
#define USART1_IRQ 37

__attribute__((section(".vectors"), used)) static void (*const vectors[16 + N_IRQ])(void) = {
    (void (*)(void))(uintptr_t)&_estack,
    Reset_Handler,
    NMI_Handler,
    HardFault_Handler,
    MemManage_Handler,
    BusFault_Handler,
    UsageFault_Handler,
    0, 0, 0, 0,
    SVC_Handler,
    0, 0,
    PendSV_Handler,
    SysTick_Handler,
    [16 ... 16 + USART1_IRQ - 1] = Default_Handler,
    [16 + USART1_IRQ] = USART1_IRQHandler,
    [16 + USART1_IRQ + 1 ... 16 + N_IRQ - 1] = Default_Handler,
};
