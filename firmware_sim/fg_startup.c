/* Cortex-M4F start-up for forestgen images: vector table (core + the device's IRQs), reset handler
 * (copy .data, zero .bss, enable the FPU, call main), default handlers. C99, no libc.
 * The device table is the board folder's (firmware_sim/boards/BOARD/fg_board_irqs.h, on the include
 * path with -DFG_BOARD_DEVICE_IRQS=N, N its IRQ count: checked); without a board (measurement images
 * run in unicorn) only the 16 core vectors. Every handler is weak: define e.g.
 * void TIM2_IRQHandler(void) to take the interrupt; the others are the fault path (fg_default_handler). */
#include <stdint.h>

extern uint32_t _sidata[], _sdata[], _edata[], _sbss[], _ebss[], _sccmbss[], _eccmbss[], _estack[]; /* fg_m4.ld */
extern int main(void);

void Reset_Handler(void);
void fg_default_handler(void);

#define FG_WEAK_HANDLER(name) void name(void) __attribute__((weak, alias("fg_default_handler")));
FG_WEAK_HANDLER(NMI_Handler)
FG_WEAK_HANDLER(HardFault_Handler)
FG_WEAK_HANDLER(MemManage_Handler)
FG_WEAK_HANDLER(BusFault_Handler)
FG_WEAK_HANDLER(UsageFault_Handler)
FG_WEAK_HANDLER(SVC_Handler)
FG_WEAK_HANDLER(DebugMon_Handler)
FG_WEAK_HANDLER(PendSV_Handler)
FG_WEAK_HANDLER(SysTick_Handler)

#if defined(FG_BOARD_DEVICE_IRQS)
#include "fg_board_irqs.h" /* the board folder's FG_DEVICE_IRQS(X): one X(name) per IRQ position */
#else
#define FG_DEVICE_IRQS(X)
#endif

#define FG_IRQ_NAME2(name) name##_IRQHandler
#define FG_IRQ_NAME(name) FG_IRQ_NAME2(name)
#define FG_IRQ_DECLARE(name) void FG_IRQ_NAME(name)(void) __attribute__((weak, alias("fg_default_handler")));
#define FG_IRQ_ENTRY(name) FG_IRQ_NAME(name),
#define FG_IRQ_COUNT(name) +1

FG_DEVICE_IRQS(FG_IRQ_DECLARE)

#define FG_SCB_CPACR (*(volatile uint32_t *)0xE000ED88u)

/* The stores go through a volatile pointer, so neither GCC nor clang turns the loops into
 * memcpy/memset calls (absent: -nostdlib). The loops run on word counts (addresses compared as
 * uintptr_t, not as pointers to distinct objects: cppcheck comparePointers). */
void Reset_Handler(void)
{
    const uint32_t *src = _sidata;
    volatile uint32_t *dst = _sdata;
    uint32_t n = (uint32_t)(((uintptr_t)_edata - (uintptr_t)_sdata) / sizeof(uint32_t));
    uint32_t i;
    for (i = 0u; i < n; ++i) {
        dst[i] = src[i];
    }
    dst = _sbss;
    n = (uint32_t)(((uintptr_t)_ebss - (uintptr_t)_sbss) / sizeof(uint32_t));
    for (i = 0u; i < n; ++i) {
        dst[i] = 0u;
    }
    dst = _sccmbss;
    n = (uint32_t)(((uintptr_t)_eccmbss - (uintptr_t)_sccmbss) / sizeof(uint32_t));
    for (i = 0u; i < n; ++i) {
        dst[i] = 0u;
    }
    FG_SCB_CPACR |= (0xFu << 20); /* CP10, CP11 full access: the image is built for the FPU */
    __asm volatile("dsb\n\tisb" ::: "memory");
    (void)main();
    for (;;) {
    }
}

/* Every exception and interrupt without its own handler - the core faults included - is a fault:
 * fg_fault_handler (fg_fault.c: motor off, record, reset). A branch, no stack: naked. Images without
 * a motor (measurement and proof images, -DFG_IMAGE_WITHOUT_FAULT_PATH) spin instead. */
__attribute__((naked)) void fg_default_handler(void)
{
    __asm volatile("b fg_fault_handler");
}

#if defined(FG_IMAGE_WITHOUT_FAULT_PATH)
void fg_fault_handler(void) __attribute__((used)); /* referenced from the branch above only (-flto) */
void fg_fault_handler(void)
{
    for (;;) {
    }
}
#endif

typedef void (*fg_vector_t)(void);

#define FG_N_VECTORS (16 FG_DEVICE_IRQS(FG_IRQ_COUNT))
#if defined(FG_BOARD_DEVICE_IRQS)
typedef char fg_board_irq_count_ok[(FG_N_VECTORS == 16 + (FG_BOARD_DEVICE_IRQS)) ? 1 : -1];
#endif

extern const fg_vector_t fg_vector_table[FG_N_VECTORS]; /* the linker script places .isr_vector */
__attribute__((section(".isr_vector"), used)) const fg_vector_t fg_vector_table[FG_N_VECTORS] = {
    (fg_vector_t)(uintptr_t)_estack,
    Reset_Handler,
    NMI_Handler,
    HardFault_Handler,
    MemManage_Handler,
    BusFault_Handler,
    UsageFault_Handler,
    0, 0, 0, 0,
    SVC_Handler,
    DebugMon_Handler,
    0,
    PendSV_Handler,
    SysTick_Handler,
    FG_DEVICE_IRQS(FG_IRQ_ENTRY)
};
