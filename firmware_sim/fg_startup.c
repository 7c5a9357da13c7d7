/* Cortex-M4F start-up for forestgen images: vector table (core + the device's IRQs), reset handler
 * (copy .data, zero .bss, enable the FPU, call main), default handlers. C99, no libc.
 * The device table follows the board macro: -DFG_BOARD_STM32F405 / _STM32F407 (82 IRQs, RM0090),
 * -DFG_BOARD_STM32F429 (91 IRQs), -DFG_BOARD_MPS2_AN386 (32 IRQs, CMSDK); without one (measurement
 * images run in unicorn) only the 16 core vectors. Every handler is weak: define e.g.
 * void TIM2_IRQHandler(void) to take the interrupt. */
#include <stdint.h>

extern uint32_t _sidata[], _sdata[], _edata[], _sbss[], _ebss[], _estack[]; /* linker script symbols */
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

#if defined(FG_BOARD_STM32F405) || defined(FG_BOARD_STM32F407) || defined(FG_BOARD_STM32F429)
#if defined(FG_BOARD_STM32F429)
#define FG_IRQ_FSMC FMC
#define FG_IRQS_F429(X) X(UART7) X(UART8) X(SPI4) X(SPI5) X(SPI6) X(SAI1) X(LTDC) X(LTDC_ER) X(DMA2D)
#else
#define FG_IRQ_FSMC FSMC
#define FG_IRQS_F429(X)
#endif
/* RM0090 table 61, positions 0..81 (F405/407), then 82..90 (F429). */
#define FG_DEVICE_IRQS(X)                                                                                           \
    X(WWDG) X(PVD) X(TAMP_STAMP) X(RTC_WKUP) X(FLASH) X(RCC) X(EXTI0) X(EXTI1) X(EXTI2) X(EXTI3) X(EXTI4)           \
    X(DMA1_Stream0) X(DMA1_Stream1) X(DMA1_Stream2) X(DMA1_Stream3) X(DMA1_Stream4) X(DMA1_Stream5)                \
    X(DMA1_Stream6) X(ADC) X(CAN1_TX) X(CAN1_RX0) X(CAN1_RX1) X(CAN1_SCE) X(EXTI9_5) X(TIM1_BRK_TIM9)              \
    X(TIM1_UP_TIM10) X(TIM1_TRG_COM_TIM11) X(TIM1_CC) X(TIM2) X(TIM3) X(TIM4) X(I2C1_EV) X(I2C1_ER) X(I2C2_EV)     \
    X(I2C2_ER) X(SPI1) X(SPI2) X(USART1) X(USART2) X(USART3) X(EXTI15_10) X(RTC_Alarm) X(OTG_FS_WKUP)              \
    X(TIM8_BRK_TIM12) X(TIM8_UP_TIM13) X(TIM8_TRG_COM_TIM14) X(TIM8_CC) X(DMA1_Stream7) X(FG_IRQ_FSMC) X(SDIO)     \
    X(TIM5) X(SPI3) X(UART4) X(UART5) X(TIM6_DAC) X(TIM7) X(DMA2_Stream0) X(DMA2_Stream1) X(DMA2_Stream2)          \
    X(DMA2_Stream3) X(DMA2_Stream4) X(ETH) X(ETH_WKUP) X(CAN2_TX) X(CAN2_RX0) X(CAN2_RX1) X(CAN2_SCE) X(OTG_FS)    \
    X(DMA2_Stream5) X(DMA2_Stream6) X(DMA2_Stream7) X(USART6) X(I2C3_EV) X(I2C3_ER) X(OTG_HS_EP1_OUT)              \
    X(OTG_HS_EP1_IN) X(OTG_HS_WKUP) X(OTG_HS) X(DCMI) X(CRYP) X(HASH_RNG) X(FPU) FG_IRQS_F429(X)
#elif defined(FG_BOARD_MPS2_AN386)
/* AN386 (CMSDK), IRQ 0..31 */
#define FG_DEVICE_IRQS(X)                                                                                           \
    X(UARTRX0) X(UARTTX0) X(UARTRX1) X(UARTTX1) X(UARTRX2) X(UARTTX2) X(PORT0_COMB) X(PORT1_COMB) X(TIMER0)        \
    X(TIMER1) X(DUALTIMER) X(SPI) X(UARTOVF) X(ETHERNET) X(I2S) X(TSC) X(PORT2_COMB) X(PORT3_COMB) X(UARTRX3)      \
    X(UARTTX3) X(UARTRX4) X(UARTTX4) X(ADCSPI) X(SHIELDSPI) X(PORT0_0) X(PORT0_1) X(PORT0_2) X(PORT0_3)            \
    X(PORT0_4) X(PORT0_5) X(PORT0_6) X(PORT0_7)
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

#define FG_N_VECTORS (16 FG_DEVICE_IRQS(FG_IRQ_COUNT))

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
