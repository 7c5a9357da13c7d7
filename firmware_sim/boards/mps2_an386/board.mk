# mps2_an386: Arm MPS2 + AN386 (Cortex-M4), the board qemu emulates (-M mps2-an386); 32 device IRQs.
# No on-chip flash: the update region is RAM (fg_flash_sim.c).
BOARD_DEFS         := FG_BOARD_MPS2_AN386 FG_BOARD_DEVICE_IRQS=32
BOARD_SRCS         := $(BOARD_DIR)/fg_board_mps2.c
BOARD_FAMILY       := mps2
BOARD_QEMU         := mps2-an386
BOARD_UPDATE_FLASH := $(FG_DIR)/ab/fg_flash_sim.c
