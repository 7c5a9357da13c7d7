/*
 * fg_firmware_main.c - Cortex-M4 main of the forestgen control loop.
 *
 *   fg_board_clock_init()            core clock (returns Hz; SysTick is derived from it)
 *   fg_control_init(FG_BODY_MASS_G)  controller, torque envelope defaults, base model
 *   SysTick at FG_FEATURES_FS_HZ  -> fg_control_tick()
 *   fg_board_watchdog_start()        only once everything is initialised
 *   loop: sleep until a tick; read the sensors; one step (features -> model -> envelope);
 *         write the torque; feed the watchdog (only after a step ran: a stalled loop resets).
 * Any failure before the loop -> fg_firmware_safe_stop(): torque 0, motor disabled, interrupts off,
 * spin forever without feeding a watchdog.
 * Extension point for an on-device update task (fg_control_set_model, fg_control.h): run it in
 * the loop after fg_board_write_torque(), within the slack of the step (FG_FEATURES_FS_HZ budget).
 * The board hooks fg_board_read_sensors / fg_board_write_torque / fg_board_motor_disable are
 * required (fg_board.h): there are no weak defaults, a missing one is a link error.
 * Build option: -DFG_BODY_MASS_G=70000 (grams).
 */
#include <stdint.h>
#include "fg_board.h"
#include "fg_control.h"

#ifndef FG_BODY_MASS_G
#define FG_BODY_MASS_G 70000u
#endif

#define FG_SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define FG_SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define FG_SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define FG_SYST_RELOAD_MAX 0x00FFFFFFu

extern int16_t fg_firmware_raw[FG_FEATURES_N_CHANNELS]; /* external: a debugger, DMA or the emulator writes it */
int16_t fg_firmware_raw[FG_FEATURES_N_CHANNELS]; /* last sensor sample (Q9.6 deg) */

void SysTick_Handler(void);
void fg_firmware_safe_stop(void) __attribute__((noreturn));

void SysTick_Handler(void)
{
    fg_control_tick();
}

void fg_firmware_safe_stop(void)
{
    __asm volatile("cpsid i" ::: "memory");
    fg_board_write_torque(0);
    fg_board_motor_disable();
    for (;;) {
        __asm volatile("" ::: "memory"); /* no watchdog feed, no torque */
    }
}

int main(void)
{
    int32_t torque_nm = 0;
    const uint32_t cpu_hz = fg_board_clock_init();
    const uint32_t ticks = cpu_hz / FG_FEATURES_FS_HZ;
    if (fg_control_init(FG_BODY_MASS_G) != 0 || ticks < 2u || ticks - 1u > FG_SYST_RELOAD_MAX) {
        fg_firmware_safe_stop();
    }
    FG_SYST_RVR = ticks - 1u;
    FG_SYST_CVR = 0u;
    FG_SYST_CSR = 7u; /* processor clock, interrupt, enable */
    fg_board_watchdog_start();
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
                fg_board_watchdog_feed();
            }
        }
    }
}
