# The boards of the forestgen firmware: one folder per board under firmware_sim/boards/, each with
#   board.mk          its make fragment (BOARD_DEFS, BOARD_SRCS, BOARD_FAMILY, BOARD_QEMU, BOARD_UPDATE_FLASH)
#   fg_m4_memory.ld   its memory map (FLASH, RAM, STACK_RAM, __fg_stack_size; included by fg_m4.ld)
#   fg_board_irqs.h   its device interrupts, one X(name) per vector position (fg_startup.c)
#   board C           what the family code needs to know of the part
# This list is the one source of truth: examples/m4_firmware/Makefile includes it and
# forestgen.target.boards reads it (tests/target/test_boards.py checks list, folders and Makefile agree).
FG_BOARDS := stm32f405 stm32f407 stm32f429 mps2_an386
