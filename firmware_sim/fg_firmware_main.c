/*
 * fg_firmware_main.c - Cortex-M4 main of the forestgen control loop: SysTick at FG_FEATURES_FS_HZ
 * drives fg_control_tick(); the loop reads the sensors, runs one step and writes the torque.
 * Board hooks are weak: a real board overrides fg_board_read_sensors / fg_board_write_torque.
 * Build options: -DFG_CPU_HZ=168000000 -DFG_BODY_MASS_G=70000
 */
#include <stdint.h>
#include "fg_control.h"

#ifndef FG_CPU_HZ
#define FG_CPU_HZ 168000000u
#endif
#ifndef FG_BODY_MASS_G
#define FG_BODY_MASS_G 70000u
#endif

#define FG_SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define FG_SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define FG_SYST_CVR (*(volatile uint32_t *)0xE000E018u)

int16_t fg_firmware_raw[FG_FEATURES_N_CHANNELS];   /* last sensor sample (Q9.6 deg) */
volatile int32_t fg_firmware_torque_nm;            /* last commanded torque, N*m */

void fg_board_read_sensors(int16_t *raw) __attribute__((weak));
void fg_board_write_torque(int32_t torque_nm) __attribute__((weak));
void SysTick_Handler(void);

void fg_board_read_sensors(int16_t *raw)
{
    (void)raw; /* default board: the samples already in fg_firmware_raw (written by a debugger/DMA) */
}

void fg_board_write_torque(int32_t torque_nm)
{
    fg_firmware_torque_nm = torque_nm;
}

void SysTick_Handler(void)
{
    fg_control_tick();
}

int main(void)
{
    int32_t torque_nm = 0;
    (void)fg_control_init(FG_BODY_MASS_G);
    FG_SYST_RVR = FG_CPU_HZ / FG_FEATURES_FS_HZ - 1u;
    FG_SYST_CVR = 0u;
    FG_SYST_CSR = 7u; /* processor clock, interrupt, enable */
    for (;;) {
        __asm volatile("cpsid i" ::: "memory");
        if (fg_control_pending() == 0u) {
            __asm volatile("wfi"); /* wakes on the pending SysTick even with interrupts masked */
        }
        __asm volatile("cpsie i" ::: "memory");
        if (fg_control_pending() != 0u) {
            fg_board_read_sensors(fg_firmware_raw);
            if (fg_control_poll(fg_firmware_raw, &torque_nm) != 0u) {
                fg_board_write_torque(torque_nm);
            }
        }
    }
}
