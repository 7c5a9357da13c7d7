/*
 * board_hooks_stm32f4.c - the three required application hooks (fg_board.h) of the example, shaped
 * like a real STM32F4 board: replace the bodies with your sensor and motor drivers.
 *
 * Sensors: a DMA channel (e.g. SPI encoders or ADC) keeps fg_app_sensor_dma[] up to date; the loop
 * takes one consistent snapshot per step. Motor: the command goes to the driver's set-point register
 * (here a variable standing for it); fg_board_motor_disable() drops the driver's enable line (the safe
 * state: passive, phases open; called first on every fault, so a few stores and nothing else) and
 * fg_board_motor_enable() raises it. The line starts low (and must be pulled low in hardware, so a
 * reset or a lockup disables the drive). fg_board_resume_request(): the user's or clinician's explicit
 * request to resume after a watchdog or fault reset (here a button flag set by your input driver).
 * Nothing here is tested on a board: the example is built for every board and run on qemu only.
 */
#include <stdint.h>

#include "fg_board.h"
#include "fg_control.h"

extern volatile int16_t fg_app_sensor_dma[FG_FEATURES_N_CHANNELS];
extern volatile int32_t fg_app_motor_setpoint_nm;
extern volatile uint32_t fg_app_motor_enabled;
extern volatile uint32_t fg_app_resume_button;
volatile int16_t fg_app_sensor_dma[FG_FEATURES_N_CHANNELS]; /* REPLACE: written by your sensor DMA */
volatile int32_t fg_app_motor_setpoint_nm;                  /* REPLACE: your motor driver's set-point */
volatile uint32_t fg_app_motor_enabled = 0u;                /* REPLACE: your driver's enable line (off) */
volatile uint32_t fg_app_resume_button;                     /* REPLACE: set by your input driver */

void fg_board_read_sensors(int16_t *raw)
{
    uint32_t c;
    for (c = 0u; c < FG_FEATURES_N_CHANNELS; ++c) {
        raw[c] = fg_app_sensor_dma[c];
    }
}

void fg_board_write_torque(int32_t torque_nm)
{
    fg_app_motor_setpoint_nm = torque_nm;
}

void fg_board_motor_disable(void)
{
    fg_app_motor_enabled = 0u;
    fg_app_motor_setpoint_nm = 0;
}

void fg_board_motor_enable(void)
{
    fg_app_motor_enabled = 1u;
}

uint32_t fg_board_resume_request(void)
{
    return (fg_app_resume_button != 0u) ? 1u : 0u;
}
