/* fg_board_emu.c - board of the emulator measurement image (forestgen.firmware.host.build_firmware_image):
 * no hardware. The emulator writes each sample into fg_firmware_raw before it calls the step, and
 * reads the command from fg_board_torque_nm. Never link this into a device firmware: it is the
 * explicit "no sensors" board (the real hooks are required, fg_board.h). */
#include <stdint.h>

#include "fg_board.h"

volatile int32_t fg_board_torque_nm;   /* last commanded torque, N*m */
volatile uint32_t fg_board_motor_off;  /* 1 after fg_board_motor_disable() */

void fg_board_read_sensors(int16_t *raw)
{
    (void)raw; /* the emulator already wrote the sample into fg_firmware_raw */
}

void fg_board_write_torque(int32_t torque_nm)
{
    fg_board_torque_nm = torque_nm;
}

void fg_board_motor_disable(void)
{
    fg_board_motor_off = 1u;
}

void fg_board_motor_enable(void)
{
    fg_board_motor_off = 0u;
}

uint32_t fg_board_resume_request(void)
{
    return 0u; /* no user: an attended restart never resumes */
}
