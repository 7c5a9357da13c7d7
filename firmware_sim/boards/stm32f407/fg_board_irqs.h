/* The device interrupts of this board (fg_startup.c): STM32F405/407, 82 IRQs. */
#include "fg_stm32f4_irqs.h"
#define FG_DEVICE_IRQS(X) FG_STM32F40X_IRQS(X)
