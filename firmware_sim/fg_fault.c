/* fg_fault.c - the fault path and the reset policy (see fg_fault.h). */
#include <stddef.h>
#include <stdint.h>

#include "fg_board.h"
#include "fg_fault.h"

#define FG_SCB_REG(off) (*(volatile uint32_t *)(0xE000ED00u + (off)))
#define FG_SCB_CCR FG_SCB_REG(0x14u)
#define FG_SCB_SHPR3 FG_SCB_REG(0x20u)
#define FG_SCB_SHCSR FG_SCB_REG(0x24u)
#define FG_SCB_CFSR FG_SCB_REG(0x28u)
#define FG_SCB_HFSR FG_SCB_REG(0x2Cu)
#define FG_SCB_MMFAR FG_SCB_REG(0x34u)
#define FG_SCB_BFAR FG_SCB_REG(0x38u)
#define FG_SCB_AIRCR FG_SCB_REG(0x0Cu)
#define FG_MPU_TYPE FG_SCB_REG(0x90u)
#define FG_MPU_CTRL FG_SCB_REG(0x94u)
#define FG_MPU_RNR FG_SCB_REG(0x98u)
#define FG_MPU_RBAR FG_SCB_REG(0x9Cu)
#define FG_MPU_RASR FG_SCB_REG(0xA0u)

#define FG_SHCSR_FAULTS (((uint32_t)1u << 16) | ((uint32_t)1u << 17) | ((uint32_t)1u << 18)) /* Mem, Bus, Usage */
#define FG_CCR_DIV_0_TRP ((uint32_t)1u << 4)
#define FG_SYSTICK_PRIORITY 0x80u /* below the configurable faults (priority 0) */
#define FG_AIRCR_SYSRESETREQ 0x05FA0004u
#define FG_RASR_ENABLE 1u
#define FG_RASR_XN ((uint32_t)1u << 28)
#define FG_RASR_AP_NONE 0u
#define FG_RASR_AP_RO ((uint32_t)6u << 24)  /* read-only, privileged and unprivileged */
#define FG_RASR_NORMAL ((uint32_t)3u << 16) /* TEX 000, C 1, B 1: normal memory, write-back */
#define FG_MPU_PRIVDEFENA 4u
#define FG_FAULT_STACK_WORDS 128u
#define FG_STACK_GUARD_BYTES 1024u /* > the largest stack frame of the firmware (checked with -fstack-usage) */

extern uint32_t _sstack[], _estack[];                               /* fg_m4.ld: the main stack */
extern uint8_t __fg_ro_ram_start[], __fg_ro_ram_end[], __fg_ro_ram_sub[]; /* fg_m4.ld: RAM model tables */

__attribute__((section(".noinit"))) fg_fault_record_t fg_fault_record;
static uint32_t fg_fault_stack[FG_FAULT_STACK_WORDS] __attribute__((used)); /* the fault path's own stack */

void fg_fault_safe(uint32_t ipsr, const uint32_t *frame) __attribute__((noreturn, used));

void fg_fault_reset(void)
{
    __asm volatile("dsb" ::: "memory");
    FG_SCB_AIRCR = FG_AIRCR_SYSRESETREQ;
    __asm volatile("dsb" ::: "memory");
    for (;;) {
        __asm volatile("" ::: "memory"); /* the reset is pending; the watchdog is the backstop */
    }
}

static uint32_t fg__fault_valid(void)
{
    return (fg_fault_record.magic == FG_FAULT_MAGIC && fg_fault_record.check == (~FG_FAULT_MAGIC ^ fg_fault_record.kind))
               ? 1u
               : 0u;
}

static void fg__fault_record(uint32_t kind, const uint32_t *frame, uint32_t detail)
{
    const uintptr_t f = (uintptr_t)frame;
    fg_fault_record.count = (fg__fault_valid() != 0u) ? fg_fault_record.count + 1u : 1u;
    fg_fault_record.kind = kind;
    fg_fault_record.cfsr = FG_SCB_CFSR;
    fg_fault_record.hfsr = FG_SCB_HFSR;
    fg_fault_record.mmfar = FG_SCB_MMFAR;
    fg_fault_record.bfar = FG_SCB_BFAR;
    fg_fault_record.pc = 0u;
    fg_fault_record.lr = 0u;
    if (frame != NULL && f >= (uintptr_t)_sstack + FG_STACK_GUARD_BYTES && f + 32u <= (uintptr_t)_estack) {
        fg_fault_record.pc = frame[6]; /* the hardware-stacked frame: r0-r3, r12, lr, pc, xpsr */
        fg_fault_record.lr = frame[5];
    }
    fg_fault_record.nmi = (kind == 2u) ? fg_board_nmi_cause() : 0u;
    fg_fault_record.detail = detail;
    fg_fault_record.check = ~FG_FAULT_MAGIC ^ kind;
    fg_fault_record.magic = FG_FAULT_MAGIC;
}

/* Entered from fg_fault_handler on the fault stack; frame = the stack pointer at the exception. */
void fg_fault_safe(uint32_t ipsr, const uint32_t *frame)
{
    fg_board_motor_disable(); /* first: the actuator's safe state */
    fg__fault_record(ipsr & 0x1FFu, frame, 0u);
    fg_fault_reset();
}

/* Every fault and unused interrupt: interrupts masked, the exception number and the faulting stack
 * pointer in r0, r1, the fault stack, then fg_fault_safe. No instruction before the switch touches the
 * main stack. */
__attribute__((naked, used)) void fg_fault_handler(void)
{
    __asm volatile("cpsid i\n\t"
                   "mrs r0, ipsr\n\t"
                   "mov r1, sp\n\t"
                   "ldr r2, =fg_fault_stack + 512\n\t"
                   "mov sp, r2\n\t"
                   "b fg_fault_safe\n\t");
}

void fg_fault_stop(uint32_t kind, uint32_t detail)
{
    __asm volatile("cpsid i" ::: "memory");
    fg_board_motor_disable();
    fg__fault_record(kind, NULL, detail);
    fg_fault_reset();
}

void fg_fault_halt(uint32_t kind, uint32_t detail)
{
    __asm volatile("cpsid i" ::: "memory");
    fg_board_motor_disable();
    fg__fault_record(kind, NULL, detail);
    for (;;) {
        __asm volatile("" ::: "memory"); /* no watchdog feed, no torque */
    }
}

uint32_t fg_fault_reset_cause(void)
{
    const uint32_t board = fg_board_reset_cause(); /* reads and clears the hardware's flags */
    return (fg__fault_valid() != 0u) ? FG_RESET_FAULT : board;
}

void fg_fault_clear(void)
{
    fg_fault_record.magic = 0u;
    fg_fault_record.count = 0u;
}

/* log2 of a power of two p (p >= 32). */
static uint32_t fg__log2(uint32_t p)
{
    uint32_t n = 0u;
    while (((uint32_t)1u << n) < p && n < 31u) {
        n += 1u;
    }
    return n;
}

void fg_fault_init(void)
{
    const uint32_t ro = (uint32_t)(uintptr_t)__fg_ro_ram_start;
    const uint32_t used = (uint32_t)(uintptr_t)__fg_ro_ram_end - ro;
    const uint32_t sub = (uint32_t)(uintptr_t)__fg_ro_ram_sub; /* an eighth of the region, fg_m4.ld */
    FG_SCB_SHCSR |= FG_SHCSR_FAULTS;
    FG_SCB_CCR |= FG_CCR_DIV_0_TRP;
    FG_SCB_SHPR3 = (FG_SCB_SHPR3 & 0x00FFFFFFu) | ((uint32_t)FG_SYSTICK_PRIORITY << 24);
    if (((FG_MPU_TYPE >> 8) & 0xFFu) >= 2u) {
        FG_MPU_CTRL = 0u;
        __asm volatile("dsb\n\tisb" ::: "memory");
        FG_MPU_RNR = 0u; /* the stack guard: no access, never executed */
        FG_MPU_RBAR = (uint32_t)(uintptr_t)_sstack;
        FG_MPU_RASR = FG_RASR_XN | FG_RASR_AP_NONE | FG_RASR_NORMAL | ((fg__log2(FG_STACK_GUARD_BYTES) - 1u) << 1) |
                      FG_RASR_ENABLE;
        FG_MPU_RNR = 1u;
        FG_MPU_RBAR = ro;
        FG_MPU_RASR = 0u;
        if (used > 0u && sub >= 32u && ro % (8u * sub) == 0u && used % sub == 0u) {
            const uint32_t n_sub = used / sub; /* subregions holding tables: enabled, the rest disabled */
            const uint32_t srd = (0xFFu << n_sub) & 0xFFu;
            FG_MPU_RASR = FG_RASR_XN | FG_RASR_AP_RO | FG_RASR_NORMAL | (srd << 8) | ((fg__log2(8u * sub) - 1u) << 1) |
                          FG_RASR_ENABLE;
        }
        FG_MPU_CTRL = FG_MPU_PRIVDEFENA | 1u;
        __asm volatile("dsb\n\tisb" ::: "memory");
    }
}
