/*
 * fg_firmware_main.c - Cortex-M4 main of the forestgen control loop.
 *
 *   fg_board_motor_disable()         the motor off at reset, whatever state the driver's lines are in
 *   fg_fault_reset_cause()           how the last reset happened (fg_fault.h): only a power-on or the
 *                                    reset pin start torque unattended; after a watchdog, a fault, a
 *                                    brown-out... the loop runs with the motor off until
 *                                    fg_board_resume_request() (an attended restart)
 *   fg_board_clock_init()            core clock (returns Hz; SysTick is derived from it); torque only on
 *                                    an accurate clock (the crystal's PLL, or a board's fixed clock): on
 *                                    the internal RC the loop rate and every deg/s feature would be off
 *                                    by its error (about -8/+4.5 % over temperature)
 *   fg_fault_init()                  fault exceptions, divide-by-zero trap, SysTick priority, MPU
 *   fg_control_init(FG_BODY_MASS_G)  controller, torque envelope defaults, base model
 *   fg_integrity_check()             the model's tables have the export's CRC (else no torque)
 *   SysTick at FG_FEATURES_FS_HZ  -> fg_control_tick()
 *   fg_board_watchdog_start()        only once everything is initialised
 *   fg_board_motor_enable()          when torque is allowed (now, or at the attended restart)
 *   loop: sleep until a tick; read the sensors; one step (features -> model -> envelope);
 *         write the torque (0 while the motor is off); feed the watchdog (only after a step ran);
 *         FG_INTEGRITY_SLICE bytes of the tables' CRC (a mismatch: the fault path).
 * Any failure before the loop -> fg_firmware_safe_stop() (fg_fault_halt): motor disabled, the reason
 * recorded, interrupts off, spin forever without feeding a watchdog. Every fault and unused interrupt
 * -> the fault path (fg_fault.c): motor disabled first, recorded, reset.
 * Extension point for an on-device update task (fg_control_set_model, fg_control.h): run it in
 * the loop after fg_board_write_torque(), within the slack of the step (FG_FEATURES_FS_HZ budget).
 *
 * -DFG_FIRMWARE_PERSONALISE (docs/personalise.md "In the control firmware"): the device personalises
 * itself (fg_firmware_pers.h). The whole tick then runs in the SysTick interrupt - read the sensors,
 * fg_control_poll (features -> the task's model view -> envelope), the task's sampler on the step's
 * features, fg_pers_output as the last stage before fg_board_write_torque, watchdog feed - and the
 * background loop runs fg_firmware_pers_idle (fg_pers_step: gates, fit, install; hundreds of ticks long,
 * preempted by every tick), sleeping when it has nothing to do. A tick that ends with the next one
 * already pending is counted in fg_firmware_late. (-DFG_FIRMWARE_PERS_IN_ISR runs the task in the tick
 * instead: the negative control of tests/firmware/test_qemu.py, never a product build.)
 * The board hooks fg_board_read_sensors / fg_board_write_torque / fg_board_motor_disable /
 * fg_board_motor_enable / fg_board_resume_request are required (fg_board.h): there are no weak
 * defaults, a missing one is a link error.
 * -DFG_FIRMWARE_CLINIC_UPDATE (fg_firmware_clinic.h, fg_update.h): the clinic's update path. The tick runs in
 * the SysTick interrupt as above on the published model (the exported model from the first step); the background
 * loop boots the A/B slots (validation from flash), then parses the received byte stream, stages an image
 * into the inactive slot, validates it from flash and publishes it to the tick (a trial, until CONFIRM). The tick's
 * last stage before the motor is the standstill hold (fg_firmware_clinic_output, fg_hold.h): zero torque while the
 * background erases a bank the tick reads.
 * With either background task the tick feeds the watchdog only while the background loop keeps checking in
 * (fg_checkin.h: one beat per pass of the loop; fg_firmware_unfed counts the ticks that did not feed): a hung
 * fit, install or CRC pass stops the feeds and the watchdog resets the part.
 * Build option: -DFG_BODY_MASS_G=70000 (grams).
 */
#include <stdint.h>
#include "fg_board.h"
#include "fg_control.h"
#include "fg_fault.h"
#include "fg_integrity.h"
#ifdef FG_FIRMWARE_PERSONALISE
#include "fg_firmware_pers.h"
#endif
#ifdef FG_FIRMWARE_CLINIC_UPDATE
#include "fg_firmware_clinic.h"
#endif
#if defined(FG_FIRMWARE_PERSONALISE) || defined(FG_FIRMWARE_CLINIC_UPDATE)
#define FG_FIRMWARE_TICK_IN_ISR 1 /* a background task: the whole tick in the SysTick interrupt */
#include "fg_checkin.h"
#endif
#if defined(FG_FIRMWARE_PERSONALISE) && defined(FG_FIRMWARE_CLINIC_UPDATE)
#error "one update path per image: the device's own (FG_FIRMWARE_PERSONALISE) or the clinic's (FG_FIRMWARE_CLINIC_UPDATE)"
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
void fg_firmware_safe_stop(uint32_t kind) __attribute__((noreturn));

static uint32_t fg_firmware_attended; /* 1 until fg_board_resume_request(): the motor stays off */
static uint32_t fg_firmware_motor_on;  /* fg_board_motor_enable() was called */

/* The motor stage of a step: torque only once the motor is allowed on; an attended restart waits for
 * the resume request, then the command slews from zero. */
static void fg_firmware_output(int32_t torque_nm)
{
    if (fg_firmware_motor_on == 0u && fg_firmware_attended != 0u && fg_board_resume_request() != 0u) {
        fg_fault_clear();
        fg_control_zero_command();
        fg_firmware_attended = 0u;
        fg_board_motor_enable();
        fg_firmware_motor_on = 1u;
        fg_board_write_torque(0); /* this step: the command is still the one computed with the motor off */
    } else if (fg_firmware_motor_on != 0u) {
        fg_board_write_torque(torque_nm);
    } else {
        fg_board_write_torque(0);
    }
}

#ifdef FG_FIRMWARE_TICK_IN_ISR
#define FG_SCB_ICSR (*(volatile uint32_t *)0xE000ED04u)
#define FG_ICSR_PENDSTSET (1u << 26)
volatile uint32_t fg_firmware_late; /* the tick's report: fg_firmware_pers.h */
volatile uint32_t fg_firmware_tick_max;
volatile uint32_t fg_firmware_unfed;
#ifdef FG_FIRMWARE_PERSONALISE
static uint32_t fg_firmware_mass_q16;
#endif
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
#ifdef FG_FIRMWARE_CLINIC_UPDATE
        /* the step walked the published view (fg_update_predict); the hold for an erase is the last stage */
        fg_firmware_output(fg_firmware_clinic_output(fg_firmware_raw, torque_nm));
#else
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
        fg_firmware_output(fg_torque_nm(cmd, fg_firmware_mass_q16));
#endif
        if (fg_checkin_alive() != 0u) {
            fg_board_watchdog_feed(); /* only while the background loop keeps checking in */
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

void fg_firmware_safe_stop(uint32_t kind)
{
    fg_board_write_torque(0);
    fg_fault_halt(kind, 0u); /* motor disabled, recorded, interrupts off, no watchdog feed */
}

int main(void)
{
    int32_t torque_nm = 0;
    uint32_t cause, cpu_hz, ticks, clock, crc = 0u;
    fg_board_motor_disable(); /* off at reset, before anything else */
    cause = fg_fault_reset_cause();
    cpu_hz = fg_board_clock_init();
    clock = fg_board_clock_source();
    fg_fault_init();
    ticks = cpu_hz / FG_FEATURES_FS_HZ;
    if (fg_control_init(FG_BODY_MASS_G) != 0 || ticks < 2u || ticks - 1u > FG_SYST_RELOAD_MAX) {
        fg_firmware_safe_stop(FG_FAULT_SW_INIT);
    }
    if (clock != FG_CLOCK_PLL_HSE && clock != FG_CLOCK_FIXED) {
        fg_firmware_safe_stop(FG_FAULT_SW_CLOCK); /* the crystal failed: no loop on the RC's rate */
    }
    if (fg_integrity_check(&crc) != FG_OK) {
        fg_fault_halt(FG_FAULT_SW_CRC, crc); /* the model's constants are not the export's */
    }
#ifdef FG_FIRMWARE_PERSONALISE
    fg_firmware_mass_q16 = fg_mass_q16(FG_BODY_MASS_G);
    if (fg_firmware_pers_init() != FG_OK) {
        fg_firmware_safe_stop(FG_FAULT_SW_INIT);
    }
#endif
#ifdef FG_FIRMWARE_CLINIC_UPDATE
    if (fg_firmware_clinic_init() != FG_OK) { /* the tick runs the base at once; the A/B boot in the loop */
        fg_firmware_safe_stop(FG_FAULT_SW_INIT);
    }
#endif
    fg_firmware_attended = 1u; /* a watchdog, a fault, a brown-out...: no torque until the resume request */
    if (cause == FG_RESET_POWER_ON || cause == FG_RESET_PIN) {
        fg_firmware_attended = 0u;
        fg_board_motor_enable();
        fg_firmware_motor_on = 1u;
    }
    FG_SYST_RVR = ticks - 1u;
    FG_SYST_CVR = 0u;
    FG_SYST_CSR = 7u; /* processor clock, interrupt, enable */
    fg_board_watchdog_start();
#ifdef FG_FIRMWARE_TICK_IN_ISR
    (void)torque_nm;
    for (;;) {
        fg_checkin_beat(); /* one pass of the background loop: the tick may feed the watchdog */
        if (fg_integrity_step(&crc) == FG_INTEGRITY_MISMATCH) {
            fg_fault_stop(FG_FAULT_SW_CRC, crc);
        }
#ifdef FG_FIRMWARE_PERSONALISE
        if (fg_firmware_pers_idle() == (uint32_t)FG_PERS_EV_NONE) {
            __asm volatile("wfi"); /* nothing to fit: sleep until the next tick */
        }
#else
        if (fg_firmware_clinic_idle() == FG_UPDATE_EV_NONE) {
            __asm volatile("wfi"); /* no byte to parse: sleep until the next interrupt */
        }
#endif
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
                fg_firmware_output(torque_nm);
                fg_board_watchdog_feed();
                if (fg_integrity_step(&crc) == FG_INTEGRITY_MISMATCH) {
                    fg_fault_stop(FG_FAULT_SW_CRC, crc); /* a table changed: motor off, reset */
                }
            }
        }
    }
#endif
}
