/* The device interrupts of this board (fg_startup.c): STM32F42x/43x, 91 IRQs. */
#include "fg_stm32f4_irqs.h"
#define FG_DEVICE_IRQS(X) FG_STM32F42X_IRQS(X)
