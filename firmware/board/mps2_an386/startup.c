/* Reset handler and vector table for the Cortex-M4F of MPS2 AN386.
 *
 * The FPU is enabled (CPACR, CP10/CP11 full access) before anything else: the compiler may use
 * FPU registers in any C function built with -mfloat-abi=hard, and the first such instruction
 * with the FPU off is a UsageFault. This function itself does only integer work. */
#include <stdint.h>

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
extern int main(void);

void Reset_Handler(void);
void Default_Handler(void);
void NMI_Handler(void);
void HardFault_Handler(void);
void SysTick_Handler(void);
void UART0RX_Handler(void);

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
    for (;;) /* an unexpected exception: stop kicking, the hardware watchdog resets the MCU */
        ;
}

void HardFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void MemManage_Handler(void) __attribute__((weak, alias("Default_Handler")));
void BusFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void UsageFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void SVC_Handler(void) __attribute__((weak, alias("Default_Handler")));
void PendSV_Handler(void) __attribute__((weak, alias("Default_Handler")));

#define N_IRQ 32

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
    /* external interrupts of AN386 (QEMU hw/arm/mps2.c): 0 UART0 RX, 1 UART0 TX, ... */
    [16 + 0] = UART0RX_Handler,
    [16 + 1 ... 16 + N_IRQ - 1] = Default_Handler,
};
