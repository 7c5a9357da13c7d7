# forestgen Cortex-M4F firmware example: the fixed-rate torque control loop of firmware_sim/ around
# an exported model, for one board, built out of tree (nothing is written inside the repository):
#
#   make -C examples/m4_firmware MODEL_DIR=/abs/export [NAME=model] [BOARD=stm32f407] [COMPILER=gcc]
#        [BUILD_DIR=/abs/build] [MASS_G=70000] [HOOKS=/abs/my_board_hooks.c]
#
# MODEL_DIR: NAME.h, NAME.c, fg_runtime.h (forestgen export) and fg_features.h/.c
#            (forestgen firmware EXPORT --subject S --write-features MODEL_DIR).
# BOARD:     one of firmware_sim/boards/boards.mk (stm32f405 | stm32f407 | stm32f429 | mps2_an386, the
#            last for qemu -M mps2-an386); `make boards` lists them
# COMPILER:  gcc (arm-none-eabi-gcc) | clang (--target=thumbv7em-none-eabihf -ffreestanding,
#            linked by arm-none-eabi-gcc with libgcc)
# BUILD_DIR: default MODEL_DIR/m4_BOARD_COMPILER
# HOOKS:     the board's fg_board_read_sensors / fg_board_write_torque / fg_board_motor_disable
#            (required; default: board_hooks_FAMILY.c here; on a board qemu emulates the semihosting
#            replay hooks of firmware_sim/fg_board_replay.c with REPLAY_DATA=/abs/fg_replay_data.c)
# UPDATE_DIR/UPDATE_NAME (optional, with the replay hooks): an exported update model run under the
#            torque envelope from the first step.
# PERSONALISE=1 (a board with an update flash driver, BOARD_UPDATE_FLASH): the device personalises
#            itself (-DFG_FIRMWARE_PERSONALISE,
#            firmware_sim/fg_firmware_pers.h; docs/personalise.md "In the control firmware"): the tick
#            in the SysTick ISR, fg_pers_step in the background loop. PERS_DATA=/abs/fg_pq_data.c (board
#            key, task configuration, base identity; its folder holds fg_normative.h), MONO_DIR=/abs
#            (Monocypher 4.0.3: python3 -m forestgen.core.vendor). PERS_IN_ISR=1: the negative control
#            of the tests (the task inside the tick; never a product build); PERS_PROFILE=1: time
#            the sampler + output stage per tick (SysTick counts).
# CHECKIN=N (PERSONALISE=1 or CLINIC=1): the ticks the background loop may go without checking in before the
#            tick stops feeding the watchdog (FG_FIRMWARE_CHECKIN_TICKS, firmware_sim/fg_checkin.h).
# TICK_BANK=1 (CLINIC=1 on mps2_an386): the RAM update region declared in the tick's bank, as an STM32F405/407's
#            region is: every erase waits for the standstill hold (firmware_sim/fg_hold.h; a test build).
# HOLD_STEP=N (CLINIC=1): the hold's ramp into and out of it, N*m per tick in the output's Q format
#            (FG_FIRMWARE_CLINIC_HOLD_STEP; default 1 N*m).
# HOLD_WAIT=N (CLINIC=1): the control steps a frame waits for the standstill hold before it is refused
#            (FG_UPDATE_HOLD_WAIT_STEPS; default 60 000: 60 s).

MODEL_DIR ?= $(error set MODEL_DIR to the folder written by forestgen export)
NAME      ?= model
BOARD     ?= stm32f407
COMPILER  ?= gcc
BUILD_DIR ?= $(MODEL_DIR)/m4_$(BOARD)_$(COMPILER)
MASS_G    ?= 70000

HERE   := $(abspath $(dir $(lastword $(MAKEFILE_LIST))))
FG_DIR := $(abspath $(HERE)/../../firmware_sim)

# The boards: firmware_sim/boards/boards.mk lists them, each folder's board.mk describes one.
include $(FG_DIR)/boards/boards.mk
ifeq ($(filter $(BOARD),$(FG_BOARDS)),)
  $(error BOARD must be one of $(FG_BOARDS), got '$(BOARD)')
endif
BOARD_DIR := $(FG_DIR)/boards/$(BOARD)
include $(BOARD_DIR)/board.mk

# PROTECT=1 (stm32f4 boards): a production image sets read-out / write protection and the option bytes
# at boot and refuses to run unprovisioned (-DFG_STM32F4_PROTECT, fg_stm32f4_protect.c; docs/trust.md)
PROTECT_SRCS  =
PROTECT_FLAGS =
ifeq ($(PROTECT),1)
  ifneq ($(BOARD_FAMILY),stm32f4)
    $(error PROTECT=1 sets STM32F4 option bytes: BOARD must be an stm32f4 board, got $(BOARD))
  endif
  PROTECT_SRCS  = $(FG_DIR)/fg_stm32f4_protect.c
  PROTECT_FLAGS = -DFG_STM32F4_PROTECT
endif

ifeq ($(MAKECMDGOALS),boards)
boards:
	@echo $(FG_BOARDS)
.PHONY: boards
else

ifneq ($(BOARD_QEMU),)
  REPLAY_DATA ?= $(error BOARD=$(BOARD) runs on qemu and replays a recording: set REPLAY_DATA=/abs/fg_replay_data.c)
  HOOKS ?= $(FG_DIR)/fg_board_replay.c $(FG_DIR)/fg_semihost.c $(REPLAY_DATA)
else
  HOOKS ?= $(HERE)/board_hooks_$(BOARD_FAMILY).c
endif

CPU  = -mthumb -mcpu=cortex-m4 -mfloat-abi=hard -mfpu=fpv4-sp-d16
ifeq ($(COMPILER),gcc)
  CC = arm-none-eabi-gcc
  CC_FLAGS = $(CPU)
else ifeq ($(COMPILER),clang)
  CC = clang
  CC_FLAGS = --target=thumbv7em-none-eabihf $(CPU) -ffreestanding
else
  $(error COMPILER must be gcc or clang, got '$(COMPILER)')
endif
LD   = arm-none-eabi-gcc
SIZE = arm-none-eabi-size

UPDATE_FLAGS =
UPDATE_SRCS  =
ifneq ($(UPDATE_DIR),)
  UPDATE_NAME ?= $(error set UPDATE_NAME with UPDATE_DIR)
  UPDATE_FLAGS = -I$(UPDATE_DIR) -DFG_REPLAY_UPDATE '-DFG_UPDATE_HEADER="$(UPDATE_NAME).h"' \
                 -DFG_UPDATE_PREDICT=$(UPDATE_NAME)_predict
  UPDATE_SRCS  = $(FG_DIR)/fg_control_model.c $(UPDATE_DIR)/$(UPDATE_NAME).c
endif

# REPLAY_FAULT=K (with the replay hooks; tests only): inject fault K of fg_board_replay.c at step
#            REPLAY_FAULT_STEP, then run REPLAY_AFTER steps after the reset; REPLAY_RESUME=N: the user asks to
#            resume torque from step N.
# $(call need_update_flash,OPTION): the board must have an update flash driver for that option
need_update_flash = $(if $(BOARD_UPDATE_FLASH),,$(error $(1)=1 needs the board's update flash driver \
                      (BOARD_UPDATE_FLASH in its board.mk); $(BOARD) has none))

REPLAY_FLAGS =
ifneq ($(REPLAY_FAULT),)
  REPLAY_FLAGS += -DFG_REPLAY_FAULT=$(REPLAY_FAULT) -DFG_REPLAY_FAULT_STEP=$(or $(REPLAY_FAULT_STEP),100)u \
                  -DFG_REPLAY_AFTER=$(or $(REPLAY_AFTER),300)u
endif
ifneq ($(REPLAY_RESUME),)
  REPLAY_FLAGS += -DFG_REPLAY_RESUME_STEP=$(REPLAY_RESUME)u
endif
# REPLAY_REBOOT=K (CLINIC=1 with the replay hooks; tests only): a system reset at step K, the reports from the
#            second boot.
ifneq ($(REPLAY_REBOOT),)
  REPLAY_FLAGS += -DFG_REPLAY_REBOOT_STEP=$(REPLAY_REBOOT)u
endif

# CLINIC=1 (a board with an update flash driver): the clinic's update path (-DFG_FIRMWARE_CLINIC_UPDATE,
#            firmware_sim/fg_update.h): the tick in the SysTick ISR, the A/B boot, the received stream, staging,
#            validation from flash and the swap in the background loop; the export's loader and NAME_trust.c
#            (FG_NO_DEVICE_MAC: the clinic's signed blobs only, no BLAKE2b).
#            With the replay hooks STREAM_DATA=/abs/fg_stream_data.c is the byte stream the board receives.
#            VALIDATE_EVERY_BOOT=1: the A/B boot verifies every signature again (-DFG_AB_VALIDATE_EVERY_BOOT,
#            firmware_sim/ab/fg_ab.h "Validated once").
# The background loop's check-in with the tick (both background tasks: the clinic's path, personalisation)
CHECKIN_FLAGS = $(if $(CHECKIN),-DFG_FIRMWARE_CHECKIN_TICKS=$(CHECKIN)u)
CHECKIN_SRCS  = $(FG_DIR)/fg_checkin.c

CLINIC_FLAGS =
CLINIC_SRCS  =
ifeq ($(CLINIC),1)
  $(call need_update_flash,CLINIC)
  CLINIC_FLAGS = -DFG_FIRMWARE_CLINIC_UPDATE -DFG_NO_DEVICE_MAC -I$(FG_DIR)/ab $(CHECKIN_FLAGS) \
                 $(if $(filter 1,$(VALIDATE_EVERY_BOOT)),-DFG_AB_VALIDATE_EVERY_BOOT) \
                 $(if $(TICK_BANK),-DFG_MPS2_UPDATE_IN_TICK_BANK) $(if $(HOLD_STEP),-DFG_FIRMWARE_CLINIC_HOLD_STEP=$(HOLD_STEP)) \
                 $(if $(HOLD_WAIT),-DFG_UPDATE_HOLD_WAIT_STEPS=$(HOLD_WAIT)u)
  CLINIC_SRCS  = $(FG_DIR)/fg_firmware_clinic.c $(CHECKIN_SRCS) $(FG_DIR)/fg_update.c $(FG_DIR)/fg_hold.c $(FG_DIR)/ab/fg_ab.c $(BOARD_UPDATE_FLASH) \
                 $(FG_DIR)/fg_mem.c $(MODEL_DIR)/monocypher.c $(MODEL_DIR)/$(NAME)_trust.c $(STREAM_DATA)
endif

PERS_FLAGS =
PERS_SRCS  =
ifeq ($(PERSONALISE),1)
  $(call need_update_flash,PERSONALISE)
  PERS_DATA ?= $(error PERSONALISE=1: set PERS_DATA=/abs/fg_pq_data.c)
  MONO_DIR  ?= $(error PERSONALISE=1: set MONO_DIR to the Monocypher 4.0.3 sources)
  PERS_FLAGS = -DFG_FIRMWARE_PERSONALISE -I$(FG_DIR)/ab \
               -I$(abspath $(HERE)/../../templates/runtime) -I$(MONO_DIR) -I$(dir $(PERS_DATA))
  ifeq ($(PERS_IN_ISR),1)
    PERS_FLAGS += -DFG_FIRMWARE_PERS_IN_ISR
  endif
  ifeq ($(PERS_PROFILE),1)
    PERS_FLAGS += -DFG_FIRMWARE_PERS_PROFILE
  endif
  PERS_FLAGS += $(CHECKIN_FLAGS)
  PERS_SRCS  = $(FG_DIR)/fg_firmware_pers.c $(CHECKIN_SRCS) $(FG_DIR)/fg_personalise.c $(FG_DIR)/ab/fg_ab.c \
               $(BOARD_UPDATE_FLASH) $(FG_DIR)/ab/fg_latch.c $(FG_DIR)/fg_mem.c $(MONO_DIR)/monocypher.c \
               $(PERS_DATA)
endif

WARN   = -std=c99 -Wall -Wextra -Wconversion -Wsign-conversion -Wshadow -Werror
CFLAGS = $(CC_FLAGS) $(WARN) -Os -ffunction-sections -fdata-sections -I$(MODEL_DIR) -I$(FG_DIR) \
         -I$(BOARD_DIR) $(addprefix -D,$(BOARD_DEFS)) -DFG_BODY_MASS_G=$(MASS_G)u $(UPDATE_FLAGS) $(PERS_FLAGS) \
         $(PROTECT_FLAGS) $(CLINIC_FLAGS) $(REPLAY_FLAGS)
LDFLAGS = $(CPU) -nostdlib -Wl,--gc-sections -L$(BOARD_DIR) -L$(FG_DIR) -T fg_m4.ld \
          -Wl,-Map,$(BUILD_DIR)/firmware.map

SRCS = $(FG_DIR)/fg_startup.c $(FG_DIR)/fg_fault.c $(FG_DIR)/fg_integrity.c $(FG_DIR)/fg_control.c \
       $(FG_DIR)/fg_firmware_main.c $(BOARD_SRCS) \
       $(MODEL_DIR)/fg_features.c $(MODEL_DIR)/$(NAME).c $(HOOKS) $(UPDATE_SRCS) $(PERS_SRCS) $(PROTECT_SRCS) \
       $(CLINIC_SRCS)
OBJS = $(addprefix $(BUILD_DIR)/,$(addsuffix .o,$(basename $(notdir $(SRCS)))))

all: $(BUILD_DIR)/firmware.elf
	$(SIZE) -A $(BUILD_DIR)/firmware.elf

define compile_rule
$(BUILD_DIR)/$(basename $(notdir $(1))).o: $(1) | $(BUILD_DIR)
	$$(CC) $$(CFLAGS) -c $$< -o $$@
endef
$(foreach src,$(SRCS),$(eval $(call compile_rule,$(src))))

$(BUILD_DIR)/firmware.elf: $(OBJS)
	$(LD) $(LDFLAGS) $(OBJS) -lgcc -o $@

$(BUILD_DIR):
	mkdir -p $@

clean:
	rm -rf $(BUILD_DIR)

.PHONY: all clean
endif
