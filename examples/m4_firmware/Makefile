# forestgen Cortex-M4F firmware example: the fixed-rate torque control loop of firmware_sim/
# around an exported model.  make MODEL_DIR=/path/to/export [NAME=model] [FS_HZ=1000]
#
# MODEL_DIR must hold NAME.h, NAME.c, fg_runtime.h (forestgen export) and fg_features.h/.c
# (forestgen firmware-features, see README.md).

MODEL_DIR ?= $(error set MODEL_DIR to the folder written by forestgen export)
NAME      ?= model
FG_DIR    ?= ../../firmware_sim
CPU_HZ    ?= 168000000
MASS_G    ?= 70000

CC   = arm-none-eabi-gcc
SIZE = arm-none-eabi-size

CPU    = -mthumb -mcpu=cortex-m4 -mfloat-abi=hard -mfpu=fpv4-sp-d16
WARN   = -std=c99 -Wall -Wextra -Wconversion -Wsign-conversion -Wshadow -Werror
CFLAGS = $(CPU) $(WARN) -Os -ffunction-sections -fdata-sections -I$(MODEL_DIR) -I$(FG_DIR) \
         -DFG_CPU_HZ=$(CPU_HZ)u -DFG_BODY_MASS_G=$(MASS_G)u
LDFLAGS = $(CPU) -nostdlib -Wl,--gc-sections -L$(FG_DIR) -T fg_m4.ld -Wl,-Map,build/firmware.map

SRCS = $(FG_DIR)/fg_startup.c $(FG_DIR)/fg_control.c $(FG_DIR)/fg_firmware_main.c \
       $(MODEL_DIR)/fg_features.c $(MODEL_DIR)/$(NAME).c
OBJS = $(patsubst %.c,build/%.o,$(notdir $(SRCS)))

vpath %.c $(FG_DIR) $(MODEL_DIR)

all: build/firmware.elf
	$(SIZE) -A build/firmware.elf

build/%.o: %.c | build
	$(CC) $(CFLAGS) -c $< -o $@

build/firmware.elf: $(OBJS)
	$(CC) $(LDFLAGS) $(OBJS) -lgcc -o $@

build:
	mkdir -p build

clean:
	rm -rf build

.PHONY: all clean
