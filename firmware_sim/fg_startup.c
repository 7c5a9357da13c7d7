/* Minimal Cortex-M4F start-up for forestgen images: vector table, reset handler (copy .data,
 * zero .bss, enable the FPU, call main), default handlers. C99, no libc. */
#include <stdint.h>

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
extern int main(void);

void Reset_Handler(void);
void fg_default_handler(void);
void SysTick_Handler(void) __attribute__((weak, alias("fg_default_handler")));
void NMI_Handler(void) __attribute__((weak, alias("fg_default_handler")));
void HardFault_Handler(void) __attribute__((weak, alias("fg_default_handler")));

#define FG_SCB_CPACR (*(volatile uint32_t *)0xE000ED88u)

/* Without this attribute GCC turns the copy loops into memcpy/memset calls (absent: -nostdlib). */
__attribute__((optimize("no-tree-loop-distribute-patterns"))) void Reset_Handler(void)
{
    const uint32_t *src = &_sidata;
    uint32_t *dst = &_sdata;
    while (dst < &_edata) {
        *dst++ = *src++;
    }
    for (dst = &_sbss; dst < &_ebss; ++dst) {
        *dst = 0u;
    }
    FG_SCB_CPACR |= (0xFu << 20); /* CP10, CP11 full access: the image is built for the FPU */
    __asm volatile("dsb\n\tisb" ::: "memory");
    (void)main();
    for (;;) {
    }
}

void fg_default_handler(void)
{
    for (;;) {
    }
}

typedef void (*fg_vector_t)(void);

/* Cortex-M core vectors (16 entries); device IRQs are not used by forestgen images. */
__attribute__((section(".isr_vector"), used)) const fg_vector_t fg_vector_table[16] = {
    (fg_vector_t)(uintptr_t)&_estack,
    Reset_Handler,
    NMI_Handler,
    HardFault_Handler,
    fg_default_handler, /* MemManage */
    fg_default_handler, /* BusFault */
    fg_default_handler, /* UsageFault */
    0, 0, 0, 0,
    fg_default_handler, /* SVCall */
    fg_default_handler, /* DebugMon */
    0,
    fg_default_handler, /* PendSV */
    SysTick_Handler,
};
