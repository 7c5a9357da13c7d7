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
 *
 * -DFG_FIRMWARE_PERSONALISE (docs/personalise.md "In the control firmware"): the device personalises
 * itself (fg_firmware_pers.h). The whole tick then runs in the SysTick interrupt - read the sensors,
 * fg_control_poll (features -> the task's model view -> envelope), the task's sampler on the step's
 * features, fg_pers_output as the last stage before fg_board_write_torque, watchdog feed - and the
 * background loop runs fg_firmware_pers_idle (fg_pers_step: gates, fit, install; hundreds of ticks long,
 * preempted by every tick), sleeping when it has nothing to do. A tick that ends with the next one
 * already pending is counted in fg_firmware_late. The tick feeds the watchdog only while the background
 * loop keeps checking in (fg_firmware_pers_alive): a hung fit stops the feeds and the watchdog resets. (-DFG_FIRMWARE_PERS_IN_ISR runs the task in the tick
 * instead: the negative control of tests/firmware/test_qemu.py, never a product build.)
 * The board hooks fg_board_read_sensors / fg_board_write_torque / fg_board_motor_disable are
 * required (fg_board.h): there are no weak defaults, a missing one is a link error.
 * Build option: -DFG_BODY_MASS_G=70000 (grams).
 */
#include <stdint.h>
#include "fg_board.h"
#include "fg_control.h"
#ifdef FG_FIRMWARE_PERSONALISE
#include "fg_firmware_pers.h"
#endif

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

#ifdef FG_FIRMWARE_PERSONALISE
#define FG_SCB_ICSR (*(volatile uint32_t *)0xE000ED04u)
#define FG_ICSR_PENDSTSET (1u << 26)
volatile uint32_t fg_firmware_late; /* the tick's report: fg_firmware_pers.h */
volatile uint32_t fg_firmware_tick_max;
volatile uint32_t fg_firmware_unfed;
static uint32_t fg_firmware_mass_q16;
#ifdef FG_FIRMWARE_PERS_PROFILE
volatile uint32_t fg_firmware_pers_sum, fg_firmware_pers_max;
#endif

void SysTick_Handler(void)
{
    int32_t torque_nm = 0;
    uint32_t used;
    fg_control_tick();
    fg_board_read_sensors(fg_firmware_raw);
    if (fg_control_poll(fg_firmware_raw, &torque_nm) != 0u) {
#ifdef FG_FIRMWARE_PERS_PROFILE
        const uint32_t c0 = FG_SYST_CVR;
#endif
        const int32_t cmd = fg_firmware_pers_tick(fg_control_torque());
#ifdef FG_FIRMWARE_PERS_PROFILE
        const uint32_t c1 = FG_SYST_CVR;
        if (c0 >= c1) { /* no reload in between (SysTick counts down) */
            fg_firmware_pers_sum += c0 - c1;
            if (c0 - c1 > fg_firmware_pers_max) {
                fg_firmware_pers_max = c0 - c1;
            }
        }
#endif
        fg_board_watchdog_window(fg_firmware_pers_task()->hold_ack);
        fg_board_write_torque(fg_torque_nm(cmd, fg_firmware_mass_q16));
        if (fg_firmware_pers_alive() != 0u) {
            fg_board_watchdog_feed(); /* only while the background task keeps checking in */
        } else {
            fg_firmware_unfed = fg_firmware_unfed + 1u;
        }
    }
#ifdef FG_FIRMWARE_PERS_IN_ISR
    (void)fg_firmware_pers_idle(); /* the negative control: the task inside the tick */
#endif
    used = FG_SYST_RVR - FG_SYST_CVR; /* counts since this tick fired (valid while no tick is pending) */
    if ((FG_SCB_ICSR & FG_ICSR_PENDSTSET) != 0u) {
        fg_firmware_late = fg_firmware_late + 1u; /* the next tick fired before this one ended */
    } else if (used > fg_firmware_tick_max) {
        fg_firmware_tick_max = used;
    } else {
        /* within the period, not the longest */
    }
}
#else
void SysTick_Handler(void)
{
    fg_control_tick();
}
#endif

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
#ifdef FG_FIRMWARE_PERSONALISE
    fg_firmware_mass_q16 = fg_mass_q16(FG_BODY_MASS_G);
    if (fg_firmware_pers_init() != FG_OK) {
        fg_firmware_safe_stop();
    }
#endif
    FG_SYST_RVR = ticks - 1u;
    FG_SYST_CVR = 0u;
    FG_SYST_CSR = 7u; /* processor clock, interrupt, enable */
    fg_board_watchdog_start();
#ifdef FG_FIRMWARE_PERSONALISE
    (void)torque_nm;
    for (;;) {
        if (fg_firmware_pers_idle() == (uint32_t)FG_PERS_EV_NONE) {
            __asm volatile("wfi"); /* nothing to fit: sleep until the next tick */
        }
    }
#else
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
#endif
}
