/* Start-up for the Cortex-M3 of QEMU's mps2-an385: the vector table, and a reset handler that
 * copies .data, zeroes .bss and calls main(). Unused exceptions stop in a loop; a HardFault
 * restarts the chip (the host then sees Fault RESET, as after any reset). */
#include <stdint.h>

extern uint32_t _data_load, _data_start, _data_end, _bss_start, _bss_end, _stack_top;
extern int main(void);
void Reset_Handler(void);
void SysTick_Handler(void);
void UART0RX_Handler(void);
void Timer0_Handler(void);

static void Default_Handler(void)
{
    for (;;) {
    }
}

static void HardFault_Handler(void)
{
    /* SCB AIRCR: VECTKEY | SYSRESETREQ */
    *(volatile uint32_t *)0xE000ED0Cu = 0x05FA0004u;
    for (;;) {
    }
}

void Reset_Handler(void)
{
    uint32_t *src = &_data_load, *dst = &_data_start;
    while (dst < &_data_end) *dst++ = *src++;
    for (dst = &_bss_start; dst < &_bss_end;) *dst++ = 0u;
    (void)main();
    for (;;) {
    }
}

typedef void (*vector_t)(void);

/* Exceptions 0–15, then external interrupts 0–8 (IRQ 0 UART0 RX, IRQ 8 Timer0, on this board). The first entry is
 * the initial stack pointer, stored as an address (cast through uintptr_t). */
__attribute__((section(".vectors"), used)) static const uintptr_t vectors[16 + 9] = {
    (uintptr_t)&_stack_top,
    (uintptr_t)Reset_Handler,
    (uintptr_t)Default_Handler,   /* NMI */
    (uintptr_t)HardFault_Handler,
    (uintptr_t)Default_Handler,   /* MemManage */
    (uintptr_t)Default_Handler,   /* BusFault */
    (uintptr_t)Default_Handler,   /* UsageFault */
    0u, 0u, 0u, 0u,
    (uintptr_t)Default_Handler,   /* SVCall */
    (uintptr_t)Default_Handler,   /* DebugMonitor */
    0u,
    (uintptr_t)Default_Handler,   /* PendSV */
    (uintptr_t)SysTick_Handler,
    (uintptr_t)UART0RX_Handler,   /* IRQ 0: UART0 RX */
    (uintptr_t)Default_Handler,   /* IRQ 1: UART0 TX (not enabled) */
    0u, 0u, 0u, 0u, 0u, 0u,       /* IRQ 2–7 */
    (uintptr_t)Timer0_Handler,    /* IRQ 8: APB Timer0, the wake-up */
};
