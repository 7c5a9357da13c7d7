# stm32f429: the STM32F4 family bring-up and this part's description (fg_board_part.c); 91 device IRQs.
BOARD_DEFS         := FG_BOARD_STM32F429 FG_BOARD_DEVICE_IRQS=91 FG_FIT_IN_RAM FG_PROVISION_AREA=0x1FFF7800u
BOARD_SRCS         := $(FG_DIR)/fg_board_stm32f4.c $(BOARD_DIR)/fg_board_part.c
BOARD_FAMILY       := stm32f4
BOARD_QEMU         :=
BOARD_UPDATE_FLASH := $(FG_DIR)/fg_flash_stm32f4.c
