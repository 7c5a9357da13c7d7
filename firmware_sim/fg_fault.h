/*
 * fg_fault.h - the firmware's fault path and its reset policy (Cortex-M4, any board).
 *
 * Every fault exception (NMI, HardFault, MemManage, BusFault, UsageFault), every unused interrupt and
 * every fault the firmware detects itself (fg_fault_stop) take one path: fg_board_motor_disable()
 * first - the actuator's safe state (fg_board.h) - then the fault is recorded in RAM that survives a
 * reset (fg_fault_record, section .noinit), then the system is reset (AIRCR.SYSRESETREQ; the
 * watchdog is the backstop if that fails). The handler runs on its own stack, so a corrupt or
 * overflowed main stack cannot stop it. At the next boot fg_fault_reset_cause() reports
 * FG_RESET_FAULT (or the board's watchdog, brown-out... cause) and the firmware does not apply torque
 * again until fg_board_resume_request() (an attended restart, fg_firmware_main.c).
 *
 * fg_fault_init() (after the clock, before the loop): MemManage, BusFault and UsageFault enabled (not
 * escalated to HardFault), divide by zero traps, SysTick below the configurable faults (a fault in the
 * tick preempts it), and the MPU: a 1 KB no-access guard at the bottom of the main stack (_sstack: larger
 * than any stack frame of the firmware, so an overflow cannot step over it)
 * and the model tables an export places in RAM (.fg_model_ram, fg_m4.ld) read-only after the start-up
 * copy; everything else the default memory map.
 */
#ifndef FG_FAULT_H
#define FG_FAULT_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FG_FAULT_MAGIC 0x544C4146u /* "FALT": fg_fault_record holds a fault of the previous run */

/* What stopped the previous run (fg_fault_record_t.kind): the exception number (2 NMI, 3 HardFault,
 * 4 MemManage, 5 BusFault, 6 UsageFault, 16 + n device IRQ n, 11/12/14 SVC/DebugMon/PendSV), or one of: */
#define FG_FAULT_SW_CRC 0x100u   /* the model constants changed (fg_control_check_model) */
#define FG_FAULT_SW_CLOCK 0x101u /* no accurate clock: the crystal failed, the PLL runs from the RC */
#define FG_FAULT_SW_INIT 0x102u  /* initialisation failed */
#define FG_FAULT_SW_IMAGE 0x103u /* the installed update image changed (its commit record's CRC, fg_firmware_clinic.c) */

/* How the last reset happened (fg_board_reset_cause, fg_fault_reset_cause). Only POWER_ON and PIN let
 * the firmware apply torque without an attended restart. */
#define FG_RESET_POWER_ON 0u  /* power-on (POR/PDR) */
#define FG_RESET_PIN 1u       /* the reset pin alone (a reset button) */
#define FG_RESET_WATCHDOG 2u  /* independent or window watchdog */
#define FG_RESET_FAULT 3u     /* the fault path of the previous run (fg_fault_record) */
#define FG_RESET_SOFTWARE 4u  /* a software reset not by the fault path */
#define FG_RESET_BROWNOUT 5u  /* brown-out without power-on */
#define FG_RESET_LOW_POWER 6u /* low-power management reset */

typedef struct {
    uint32_t magic;   /* FG_FAULT_MAGIC while it describes an unattended fault */
    uint32_t count;   /* faults since the last attended restart */
    uint32_t kind;    /* exception number or FG_FAULT_SW_* */
    uint32_t cfsr;    /* SCB CFSR, HFSR, MMFAR, BFAR at the fault */
    uint32_t hfsr;
    uint32_t mmfar;
    uint32_t bfar;
    uint32_t pc;      /* stacked PC and LR (0 if the stacked frame was outside RAM) */
    uint32_t lr;
    uint32_t nmi;     /* the board's NMI cause (fg_board_nmi_cause) for kind 2 */
    uint32_t detail;  /* FG_FAULT_SW_*: what the detector reports (e.g. the CRC it computed) */
    uint32_t check;   /* ~magic ^ kind: a torn or random record is not a fault */
} fg_fault_record_t;

extern fg_fault_record_t fg_fault_record;

void fg_fault_init(void);

/* fg_board_reset_cause(), or FG_RESET_FAULT when fg_fault_record holds a fault of the previous run. */
uint32_t fg_fault_reset_cause(void);

/* An attended restart: forget the recorded fault. */
void fg_fault_clear(void);

/* The handler of every fault and unused interrupt (fg_startup.c's vectors): never returns. */
void fg_fault_handler(void);

/* A fault the firmware detected itself: the same path (motor off, record, reset). */
void fg_fault_stop(uint32_t kind, uint32_t detail) __attribute__((noreturn));

/* The system reset (AIRCR.SYSRESETREQ) alone, no record: the next boot sees no fault. */
void fg_fault_reset(void) __attribute__((noreturn));

/* A condition no reset cures (initialisation failed, no accurate clock): motor off, record, interrupts
 * off, spin without feeding a watchdog (a running watchdog resets into an attended restart). */
void fg_fault_halt(uint32_t kind, uint32_t detail) __attribute__((noreturn));

#ifdef __cplusplus
}
#endif

#endif /* FG_FAULT_H */
