/* The device interrupts of this board (fg_startup.c): Arm MPS2 AN386 (CMSDK), IRQ 0..31. */
#define FG_DEVICE_IRQS(X)                                                                                           \
    X(UARTRX0) X(UARTTX0) X(UARTRX1) X(UARTTX1) X(UARTRX2) X(UARTTX2) X(PORT0_COMB) X(PORT1_COMB) X(TIMER0)        \
    X(TIMER1) X(DUALTIMER) X(SPI) X(UARTOVF) X(ETHERNET) X(I2S) X(TSC) X(PORT2_COMB) X(PORT3_COMB) X(UARTRX3)      \
    X(UARTTX3) X(UARTRX4) X(UARTTX4) X(ADCSPI) X(SHIELDSPI) X(PORT0_0) X(PORT0_1) X(PORT0_2) X(PORT0_3)            \
    X(PORT0_4) X(PORT0_5) X(PORT0_6) X(PORT0_7)
