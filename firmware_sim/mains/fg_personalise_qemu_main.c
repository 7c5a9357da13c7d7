/*
 * fg_personalise_qemu_main.c - proof image (qemu -M mps2-an386, -icount): the personalisation task
 * runs in thread mode while the tick runs from the SysTick interrupt, so a fit (hundreds of ticks
 * long) never delays a tick. Every tick: the model the loop runs (fg_pers_predict) on the next
 * recorded feature vector, then fg_pers_sample (fg_pers_sample_rig with the recorded torque when the
 * rig's channel is linked in); its deadline is checked in the ISR itself against a free-running CMSDK
 * timer (TIMER1, the same 25 MHz clock as SysTick, started with it): tick k is due at (k + 1) periods
 * and must have returned before tick k + 1 is due, and no further tick may be pending when it returns
 * (SCB ICSR.PENDSTSET). main() calls fg_pers_step in a
 * loop. The data (recording, base model, keys, configuration, and the normative table of the
 * generated fg_normative.h) is linked in from fg_pq_data.c (forestgen.firmware.personalise_qemu); results go
 * to the host file "fg_pq.bin" by semihosting:
 *   words 0..7   ticks served, late ticks, max entry latency, max ISR time (timer counts), reload,
 *                n_events, blob bytes written, status
 *   then         the fg_pers_t counters (cycles, rejected[6], skipped, fitted, installed, confirmed,
 *                rolled_back, failed), the last torque, the flash words (sector erases, program units,
 *                stall window total, ticks the ISR stalled, longest ISR stall, tick of the first erase),
 *                the task's last_status, then the deferred install's words (ticks served with the hold
 *                set, late ones among them, ticks with the hold set whose motor command was nonzero,
 *                ticks that waited for the flash with a nonzero motor command, erases of a bank the tick
 *                reads without the tick's hold acknowledged, installs deferred, still pending at the end,
 *                (the motor words count ticks after which the task's hold_ack was set),
 *                first and last tick served with the hold set, held ticks whose model output was nonzero,
 *                SysTick firings lost in stalls of held ticks),
 *                the events (tick << 8 | event), every installed blob.
 *
 * Flash stalls (docs/personalise.md "Flash stalls"): the simulated flash (a RAM array, FG_PQ_SECTOR x
 * (2 + 2 FG_PQ_SLOT_SECTORS)) is split into banks of FG_PQ_BANK_SIZE bytes. fg_flash_sim_stall makes
 * every erase / program unit a stall window of FG_PQ_ERASE_STALL / FG_PQ_PROG_STALL timer counts: a
 * busy wait in thread mode, interrupts enabled (the CPU runs from memory the operation does not
 * touch). A tick that reads the bank being erased/programmed - FG_PQ_TICK_IN_BANKS (where this build
 * declares the ISR, the control law, the walk and the base tables) or the bank of a segment of the view
 * it walks - waits in the ISR until the window ends (a real part stalls its fetches). FG_PQ_TICK_BANKS
 * is what the board descriptor tells the A/B layer (fg_flash_t.tick_banks), which refuses such erases.
 *
 * Deferred install (a single-bank part, docs/personalise.md "Single-bank parts"): the motor command is
 * fg_pers_output(task, model output) - zero while the task holds it for the install in the safe window.
 * A tick served with the hold set may be late (it stalls with the erase: expected, no torque); its
 * lateness is counted apart, and the deadline schedule restarts from the SysTick firings after it
 * (ticks lost in a stall are not counted late again).
 */
#include <stddef.h>
#include <stdint.h>

#include "fg_pq_data.h"
#include "fg_semihost.h"

#define FG_SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define FG_SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define FG_SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define FG_SCB_ICSR (*(volatile uint32_t *)0xE000ED04u)
#define FG_ICSR_PENDSTSET (1u << 26)
#ifndef FG_PQ_SECTOR
#define FG_PQ_SECTOR 4096u
#endif
#ifndef FG_PQ_SLOT_SECTORS
#define FG_PQ_SLOT_SECTORS 4u /* 16 KiB slots; the study's 100 x depth-10 update needs 80 KiB */
#endif
#ifndef FG_PQ_BANK_SIZE
#define FG_PQ_BANK_SIZE 0u /* 0: no banks declared (one bank, nothing refused) */
#endif
#ifndef FG_PQ_TICK_BANKS
#define FG_PQ_TICK_BANKS 0u /* the board descriptor: banks the tick reads outside the slots */
#endif
#ifndef FG_PQ_TICK_IN_BANKS
#define FG_PQ_TICK_IN_BANKS FG_PQ_TICK_BANKS /* where the build really put them (a wrong descriptor differs) */
#endif
#ifndef FG_PQ_ERASE_STALL
#define FG_PQ_ERASE_STALL 0u /* timer counts one sector erase stalls its bank */
#endif
#ifndef FG_PQ_PROG_STALL
#define FG_PQ_PROG_STALL 0u /* timer counts one program unit stalls its bank */
#endif
#define FG_PQ_FLASH_BYTES ((2u + 2u * FG_PQ_SLOT_SECTORS) * FG_PQ_SECTOR)
#define FG_PQ_MAX_EVENTS 64u
#define FG_PQ_SLOT_WORDS (FG_PQ_SLOT_SECTORS * FG_PQ_SECTOR / 4u)
#ifndef FG_PQ_REQUEST_TICK
#define FG_PQ_REQUEST_TICK 0xFFFFFFFFu /* the tick at which the application consents to the install window
                                          (fg_pers_request_install: the user sat down / pressed "update"); never */
#endif
#define FG_PQ_N_COUNTERS 14u /* cycles, rejected[6], skipped .. failed, the last torque */
#define FG_PQ_N_FLASH 18u
#define FG_PQ_EV_OFF (8u + FG_PQ_N_COUNTERS + FG_PQ_N_FLASH)
#define FG_PQ_OUT_WORDS (FG_PQ_EV_OFF + FG_PQ_MAX_EVENTS + 2u * FG_PQ_SLOT_WORDS)

void SysTick_Handler(void);

static uint8_t fg_pq_flash_mem[FG_PQ_FLASH_BYTES];
static fg_flash_t fg_pq_flash;
static fg_ab_t fg_pq_ab;
static fg_pers_t fg_pq_pers;
static uint32_t fg_pq_out[FG_PQ_OUT_WORDS];
static volatile uint32_t fg_pq_tick, fg_pq_late, fg_pq_max_latency, fg_pq_max_busy, fg_pq_t0;
static volatile int32_t fg_pq_torque; /* the model's output of the last tick (the motor command's input) */
static volatile uint32_t fg_pq_busy_banks, fg_pq_busy_until; /* the flash operation in progress (its window) */
static uint32_t fg_pq_erases, fg_pq_programs, fg_pq_stall_total, fg_pq_first_erase_tick;
static volatile uint32_t fg_pq_isr_stalled, fg_pq_isr_max_stall;
static volatile int32_t fg_pq_motor; /* what reached the motor driver in the last tick */
static volatile uint32_t fg_pq_lost; /* SysTick firings lost in stalls of held ticks (the schedule restarts) */
static volatile uint32_t fg_pq_held, fg_pq_late_held, fg_pq_motor_held, fg_pq_model_held, fg_pq_motor_stalled, fg_pq_hold_first,
    fg_pq_hold_last;
static uint32_t fg_pq_erase_unheld;

static uint32_t fg_pq_now(void)
{
    return fg_pq_t0 - FG_EMU_T1_VALUE; /* timer counts since SysTick started */
}

static const uint32_t fg_pq_bank_size = FG_PQ_BANK_SIZE;

/* Wait until the flash operation's window ends (the timer is read every 32 loops: a device register
 * read is slow on qemu; the window overruns by about 100 instructions). */
static void fg_pq_wait_window(void)
{
    while ((int32_t)(fg_pq_now() - fg_pq_busy_until) < 0) {
        volatile uint32_t i;
        for (i = 0u; i < 32u; ++i) {
        }
    }
}

static uint32_t fg_pq_bank_bit(uint32_t off)
{
    return (fg_pq_bank_size == 0u) ? 1u : (uint32_t)1u << ((off / fg_pq_bank_size) & 31u);
}

void fg_flash_sim_stall(const fg_flash_t *fl, uint32_t addr, uint32_t erase)
{
    const uint32_t n = (erase != 0u) ? FG_PQ_ERASE_STALL : FG_PQ_PROG_STALL;
    (void)fl;
    if (erase != 0u) {
        if ((fg_pq_bank_bit(addr) & FG_PQ_TICK_IN_BANKS) != 0u && fg_pq_pers.hold_ack == 0u) {
            fg_pq_erase_unheld += 1u; /* an erase the tick stalls on, without the motor held: must not happen */
        }
        if (fg_pq_erases == 0u) {
            fg_pq_first_erase_tick = fg_pq_tick;
        }
        fg_pq_erases += 1u;
    } else {
        fg_pq_programs += 1u;
    }
    if (n == 0u) {
        return;
    }
    fg_pq_busy_until = fg_pq_now() + n;
    fg_pq_busy_banks = fg_pq_bank_bit(addr); /* written last: the window is open */
    fg_pq_wait_window(); /* the operation runs; thread mode waits, every tick preempts it */
    fg_pq_busy_banks = 0u;
    fg_pq_stall_total += n;
}

/* The banks the tick reads: where the build put its code and tables, and the view's segments in flash. */
static uint32_t fg_pq_tick_reads(void)
{
    const fg_ab_view_t *v = fg_pers_model(&fg_pq_pers);
    const uintptr_t lo = (uintptr_t)fg_pq_flash_mem;
    uint32_t i, m = FG_PQ_TICK_IN_BANKS;
    for (i = 0u; i < v->n_segs; ++i) {
        const uintptr_t a = (uintptr_t)v->segs[i].nodes;
        if (a >= lo && a < lo + FG_PQ_FLASH_BYTES) {
            const uint32_t off = (uint32_t)(a - lo);
            m |= fg_pq_bank_bit(off) | fg_pq_bank_bit(off + 4u * v->segs[i].n_nodes - 1u);
        }
    }
    return m;
}

void SysTick_Handler(void)
{
    const uint32_t entry = fg_pq_now();
    const uint32_t k = fg_pq_tick;
    const uint32_t held = fg_pq_pers.hold; /* the task holds the motor command for a deferred install */
    uint32_t due, done, latency, busy, stalled = 0u;
    if (held != 0u && entry / fg_pq_reload > k + 1u + fg_pq_lost) {
        fg_pq_lost = entry / fg_pq_reload - (k + 1u); /* firings lost in the stall: the schedule restarts */
    }
    due = (k + 1u + fg_pq_lost) * fg_pq_reload; /* tick k fires one period after tick k - 1 */
    if ((fg_pq_busy_banks & fg_pq_tick_reads()) != 0u) { /* a fetch from the busy bank: wait for the op */
        fg_pq_wait_window();
        stalled = 1u;
        fg_pq_isr_stalled = fg_pq_isr_stalled + 1u;
        if (fg_pq_now() - entry > fg_pq_isr_max_stall) {
            fg_pq_isr_max_stall = fg_pq_now() - entry;
        }
    }
    if (k == FG_PQ_REQUEST_TICK) {
        fg_pers_request_install(&fg_pq_pers, 1u);
    }
    if (k < fg_pq_n_ticks) {
        const int16_t *x = &fg_pq_X[(size_t)k * fg_pq_cfg.n_features];
        int32_t base = 0;
        fg_pq_torque = fg_pers_predict(&fg_pq_pers, x, &base); /* the model (the proof image has no envelope) */
        fg_pq_motor = fg_pers_output(&fg_pq_pers, fg_pq_torque); /* the motor driver's input */
        fg_pq_sample(&fg_pq_pers, x, k); /* with the rig's torque channel when one is linked in */
        if (fg_pq_motor != 0 && fg_pq_pers.hold_ack != 0u) { /* the device says it holds the motor */
            fg_pq_motor_held = fg_pq_motor_held + 1u;
        }
        if (fg_pq_torque != 0 && fg_pq_pers.hold_ack != 0u) {
            fg_pq_model_held = fg_pq_model_held + 1u; /* the model asked for torque: the hold took it away */
        }
        if (fg_pq_motor != 0 && stalled != 0u) {
            fg_pq_motor_stalled = fg_pq_motor_stalled + 1u;
        }
    }
    if (held != 0u) {
        if (fg_pq_held == 0u) {
            fg_pq_hold_first = k;
        }
        fg_pq_held = fg_pq_held + 1u;
        fg_pq_hold_last = k;
    }
    fg_pq_tick = k + 1u;
    done = fg_pq_now();
    latency = (entry >= due) ? entry - due : 0u;
    busy = done - entry;
    if (latency > fg_pq_max_latency) {
        fg_pq_max_latency = latency;
    }
    if (busy > fg_pq_max_busy) {
        fg_pq_max_busy = busy;
    }
    if ((FG_SCB_ICSR & FG_ICSR_PENDSTSET) != 0u || done >= due + fg_pq_reload) {
        if (held != 0u) {
            fg_pq_late_held = fg_pq_late_held + 1u; /* expected: it stalled with the erase, no torque */
        } else {
            fg_pq_late = fg_pq_late + 1u; /* the next tick was due before this one was served */
        }
    }
}

static void fg_pq_copy(uint32_t *dst, const uint32_t *src, uint32_t n)
{
    uint32_t i;
    for (i = 0u; i < n; ++i) {
        dst[i] = src[i];
    }
}

int main(void)
{
    static const char path[] = "fg_pq.bin";
    static fg_segment_t base;
    uint32_t i, n_events = 0u, blob_words = 0u, o;
    fg_status_t st;
    st = fg_pq_boot(&fg_pq_flash, fg_pq_flash_mem, FG_PQ_FLASH_BYTES, FG_PQ_SECTOR, FG_PQ_SLOT_SECTORS, &base,
                    &fg_pq_ab, &fg_pq_pers);
    fg_pq_flash.bank_size = FG_PQ_BANK_SIZE; /* the board descriptor (boot never erases) */
    fg_pq_flash.tick_banks = FG_PQ_TICK_BANKS;
    o = FG_PQ_EV_OFF + FG_PQ_MAX_EVENTS;
    if (st == FG_OK) {
        FG_EMU_T1_RELOAD = 0xFFFFFFFFu;
        FG_EMU_T1_VALUE = 0xFFFFFFFFu;
        FG_SYST_RVR = fg_pq_reload - 1u;
        FG_SYST_CVR = 0u;
        FG_EMU_T1_CTRL = 1u;  /* enable, no interrupt */
        FG_SYST_CSR = 7u; /* processor clock, interrupt, enable */
        fg_pq_t0 = FG_EMU_T1_VALUE;
        while (fg_pq_tick < fg_pq_n_ticks) {
            const uint32_t ev = fg_pers_step(&fg_pq_pers, 0u); /* preempted by every tick */
            if (ev != FG_PERS_EV_NONE && n_events < FG_PQ_MAX_EVENTS) {
                fg_pq_out[FG_PQ_EV_OFF + n_events] = (fg_pq_tick << 8) | ev;
                n_events += 1u;
                if (ev == FG_PERS_EV_INSTALLED) { /* the image as the task staged it in the slot */
                    uint32_t len = 0u;
                    const uint8_t *img = fg_ab_active_image(&fg_pq_ab, &len);
                    if (img != NULL && blob_words + len / 4u <= 2u * FG_PQ_SLOT_WORDS) {
                        fg_pq_copy(&fg_pq_out[o + blob_words], (const uint32_t *)(const void *)img, len / 4u);
                        blob_words += len / 4u;
                    }
                }
            }
        }
        FG_SYST_CSR = 0u;
    }
    fg_pq_out[0] = fg_pq_tick;
    fg_pq_out[1] = fg_pq_late;
    fg_pq_out[2] = fg_pq_max_latency;
    fg_pq_out[3] = fg_pq_max_busy;
    fg_pq_out[4] = fg_pq_reload;
    fg_pq_out[5] = n_events;
    fg_pq_out[6] = 4u * blob_words;
    fg_pq_out[7] = (uint32_t)st;
    fg_pq_out[8] = fg_pq_pers.cycles;
    for (i = 0u; i < FG_PERS_N_REASONS; ++i) {
        fg_pq_out[9u + i] = fg_pq_pers.rejected[i];
    }
    fg_pq_out[15] = fg_pq_pers.skipped;
    fg_pq_out[16] = fg_pq_pers.fitted;
    fg_pq_out[17] = fg_pq_pers.installed;
    fg_pq_out[18] = fg_pq_pers.confirmed;
    fg_pq_out[19] = fg_pq_pers.rolled_back;
    fg_pq_out[20] = fg_pq_pers.failed;
    fg_pq_out[21] = (uint32_t)fg_pq_torque;
    {
        const uint32_t flash[FG_PQ_N_FLASH] = {fg_pq_erases, fg_pq_programs, fg_pq_stall_total, fg_pq_isr_stalled,
                                               fg_pq_isr_max_stall, fg_pq_first_erase_tick,
                                               (uint32_t)fg_pq_pers.last_status, fg_pq_held, fg_pq_late_held,
                                               fg_pq_motor_held, fg_pq_motor_stalled, fg_pq_erase_unheld,
                                               fg_pq_pers.deferred, fg_pq_pers.pending, fg_pq_hold_first,
                                               fg_pq_hold_last, fg_pq_model_held, fg_pq_lost};
        fg_pq_copy(&fg_pq_out[8u + FG_PQ_N_COUNTERS], flash, FG_PQ_N_FLASH);
    }
    fg_semihost_exit(fg_semihost_write_file(path, (uint32_t)(sizeof(path) - 1u), fg_pq_out,
                                            4u * (o + blob_words)));
}
