/*
 * fg_board.h - what fg_firmware_main.c needs from a board (C99).
 *
 * Bring-up, implemented once per board family (fg_board_stm32f4.c with the part of the board folder,
 * boards/mps2_an386/fg_board_mps2.c), selected by the build (examples/m4_firmware BOARD=..., the boards of
 * firmware_sim/boards/boards.mk; docs/target.md "Boards"):
 *   fg_board_clock_init()   core clock, flash wait states, caches; returns the core clock in Hz
 *   fg_board_watchdog_start() / fg_board_watchdog_feed()   independent hardware watchdog
 *   fg_board_watchdog_window(on)  a timeout beyond the longest flash stall (a deferred install)
 *   fg_board_flash_bank_bytes()  the flash bank size (the A/B layer's bank rule, fg_flash_sim.h)
 *   fg_board_reset_cause()   how the last reset happened (FG_RESET_*, fg_fault.h), hardware flags cleared
 *   fg_board_nmi_cause()     why the NMI fired (FG_NMI_*), its source acknowledged (the fault path asks)
 *
 * Application hooks: REQUIRED, no weak defaults. A firmware that does not define one of them (or
 * misspells it) fails to link, instead of commanding a constant torque:
 *   fg_board_read_sensors(raw)      one sample per channel, Q9.6 deg, order FG_CHANNEL_* (fg_features.h)
 *   fg_board_write_torque(nm)       the motor command in N*m, Q(FG_MODEL_OUTPUT_FRAC_BITS)
 *   fg_board_motor_disable()        put the motor driver in its safe state: called first on every fault,
 *                                   from any context, with the stack possibly broken - a few register
 *                                   writes, no blocking, no interrupts. The documented default is
 *                                   PASSIVE: the driver's enable line off, the phases open, the ankle
 *                                   back-drivable (a brake - phases shorted - is the board's choice if
 *                                   its mechanics need it). The enable line must also be off in
 *                                   hardware at reset (a pull-down): a lockup or a reset disables it.
 *   fg_board_motor_enable()         let the driver apply torque (enable line on): main calls it once,
 *                                   when the firmware is initialised and allowed to (below)
 *   fg_board_resume_request()       1 while the user or clinician asks to resume torque after a reset
 *                                   that was not a power-on (a watchdog, a fault): an attended restart,
 *                                   e.g. a button held at standstill; never 1 by itself
 */
#ifndef FG_BOARD_H
#define FG_BOARD_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* How fg_board_clock_init() got its clock (fg_board_clock_source()). */
#define FG_CLOCK_PLL_HSE 0u /* PLL from the crystal: the nominal core clock */
#define FG_CLOCK_PLL_HSI 1u /* the crystal did not start: PLL from the internal RC (same Hz, ~1 % accuracy) */
#define FG_CLOCK_HSI 2u     /* the PLL did not lock: internal RC only (16 MHz on STM32F4) */
#define FG_CLOCK_FIXED 3u   /* the board has one fixed clock (MPS2) */

uint32_t fg_board_clock_init(void);
uint32_t fg_board_clock_source(void);
/* Bytes of one flash bank (erasing or programming stalls every read of its bank): fill
 * fg_flash_t.bank_size with it (docs/personalise.md "Flash stalls"); 0 = no on-chip flash. */
uint32_t fg_board_flash_bank_bytes(void);
void fg_board_watchdog_start(void);
void fg_board_watchdog_feed(void);
/* The deferred install's window (docs/personalise.md "Single-bank parts"): on = 1 lengthens the watchdog
 * beyond the longest flash stall (one sector erase: 2 s on an STM32F4), 0 restores the loop's timeout.
 * The tick calls it right after fg_pers_output with the task's hold_ack, so it is long before the task
 * (thread mode) erases. */
void fg_board_watchdog_window(uint32_t on);

/* Why the NMI fired (fg_board_nmi_cause). */
#define FG_NMI_OTHER 0u
#define FG_NMI_CLOCK 1u    /* the clock security system: the crystal (HSE) failed, the core runs on the RC */
#define FG_NMI_WATCHDOG 2u /* the watchdog's early interrupt (MPS2: the CMSDK watchdog's first time-out) */

uint32_t fg_board_reset_cause(void);
uint32_t fg_board_nmi_cause(void);

void fg_board_read_sensors(int16_t *raw);
void fg_board_write_torque(int32_t torque_nm);
void fg_board_motor_disable(void);
void fg_board_motor_enable(void);
uint32_t fg_board_resume_request(void);

#ifdef __cplusplus
}
#endif

#endif /* FG_BOARD_H */
