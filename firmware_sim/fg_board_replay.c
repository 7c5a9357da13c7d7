/*
 * fg_board_replay.c - board hooks that replay a recording through the firmware under an emulator
 * with semihosting (qemu -semihosting-config enable=on,target=native), for bit-exact tests.
 *
 * The recording is linked in (fg_replay_data.c, written by forestgen.firmware.qemu): FG_REPLAY_N
 * samples of FG_FEATURES_N_CHANNELS int16. fg_board_read_sensors() hands out one sample per step;
 * fg_board_write_torque() records per step {raw model output, command N*m/kg, command N*m}. After
 * the last sample the trace and the envelope counters (FG_REPLAY_N_STATS words: fg_envelope_stats_t's
 * counters, the overruns, the do-no-harm and plausibility counters, the latch's cause) are written
 * to the host file FG_REPLAY_OUT ("fg_replay.bin" in qemu's working directory) and the program
 * exits with code 0 (SYS_EXIT_EXTENDED). With -DFG_REPLAY_UPDATE the exported model built into
 * fg_control_model.c runs as the update model (fg_control_set_model before the first step).
 * With -DFG_FIRMWARE_PERSONALISE the task's report goes to "fg_fwp.bin" before that file:
 *   late ticks, longest tick (SysTick counts), reload, the fg_pers_t counters (cycles, rejected[6],
 *   skipped, fitted, installed, confirmed, rolled_back, failed), last_status, n_events, with
 *   -DFG_FIRMWARE_PERS_PROFILE the SysTick counts spent in fg_firmware_pers_tick (sum, max), the ticks that
 *   did not feed the watchdog, the persistent latch (latched, cause), the task's latched cycles, the events
 *   (steps << 8 | event, FG_FIRMWARE_PERS_MAX_EVENTS words), the active image's bytes, the image.
 * The motor: main disables it at reset (the first fg_board_motor_disable of a boot); a second one is
 * the safe stop (exit code 2). fg_board_resume_request() is 1 from step FG_REPLAY_RESUME_STEP on (never
 * without it).
 *
 * With -DFG_FIRMWARE_CLINIC_UPDATE the board's UART receives the linked byte stream (fg_stream_data.c:
 * fg_stream_n bytes fg_stream_bytes, from step fg_stream_start at fg_stream_num / fg_stream_den bytes per
 * step, as a 115 200 Bd UART delivers 11.52 a millisecond), fed to fg_update_rx_byte in the tick as its
 * receive interrupt would; the report "fg_clinic.bin": late ticks, longest tick, period, qemu ns from
 * main's first statement to the first torque written, fg_update_status (state, next, length, frames,
 * dropped, overruns, last_error), the A/B state (boot, active slot, trial, security floor), bytes
 * delivered, n_events, the ticks that did not feed the watchdog, the verification slices, whether the A/B boot
 * ran its image validated once, the longest background step (control steps), the passes of the running image's
 * CRC that matched and the bytes of that image, the events (steps << 8 | event).
 * -DFG_REPLAY_REBOOT_STEP=K resets the part at step K of the first boot (fg_clinic_reboot): the reports are
 * the second boot's, which finds what the first installed in the update region.
 * -DFG_REPLAY_FAULT=K injects fault K at step FG_REPLAY_FAULT_STEP (tests/firmware/test_qemu.py, the
 * fault-injection table): 1 HardFault (an undefined instruction with UsageFault disabled: escalated),
 * 2 MemManage (a store into the MPU's stack guard), 3 BusFault (a load from an unmapped address),
 * 4 UsageFault (an undefined instruction), 5 divide by zero (DIV_0_TRP), 6 an unused interrupt (IRQ 0
 * enabled and pended), 7 NMI (the clock security system's path on an STM32F4), 8 stack overflow (a
 * recursion into the guard), 9 a hung loop (the watchdog's NMI), 10 a store into the model tables
 * placed in RAM (read-only by the MPU), 11 a bit flipped in those RAM tables (the MPU off for the flip:
 * a memory upset), 12 a bit flipped in the tables in "flash" (mps2's code SSRAM: a flash cell error), both
 * found by the background CRC (fg_integrity.h), 13 a bit flipped in the installed update image in its A/B slot
 * (the clinic build, mps2's RAM "flash": found by the background loop's image CRC). The fault path's fg_board_motor_disable records the SysTick
 * counts since the injection in .noinit; the reset follows; the next boot (an attended restart)
 * runs FG_REPLAY_AFTER steps and writes "fg_fault.bin": magic, fault kind injected, step, counts to
 * the motor's safe state, period, the reset cause seen, steps after the reset, motor enables, nonzero
 * torques written, the first nonzero torque's step and value, fg_fault_record (12 words); exit 0.
 */
#include <stdint.h>

#include "fg_board.h"
#include "fg_control.h"
#include "fg_fault.h"
#include "fg_semihost.h"
#ifdef FG_FIRMWARE_PERSONALISE
#include "fg_firmware_pers.h"
#endif
#ifdef FG_FIRMWARE_CLINIC_UPDATE
#include "fg_firmware_clinic.h"
#endif

#ifndef FG_REPLAY_OUT
#define FG_REPLAY_OUT "fg_replay.bin"
#endif

extern const uint32_t fg_replay_n;
extern const int16_t fg_replay_samples[];
#define FG_REPLAY_N_STATS 13u
extern int32_t fg_replay_trace[]; /* 3 * fg_replay_n words + FG_REPLAY_N_STATS */

static uint32_t fg_replay_k; /* samples handed out */
static uint32_t fg_replay_disables; /* fg_board_motor_disable calls this boot (the first: main at reset) */

#ifndef FG_REPLAY_RESUME_STEP
#define FG_REPLAY_RESUME_STEP 0xFFFFFFFFu
#endif

#if defined(FG_REPLAY_UPDATE)
int32_t fg_control_update_predict(const void *ctx, const int16_t *x, int32_t *base); /* fg_control_model.c */
#endif

static void fg_replay_finish(uint32_t code) __attribute__((noreturn));
#if defined(FG_FIRMWARE_CLINIC_UPDATE)
static uint32_t fg_clinic_report(void);
#endif

#if defined(FG_FIRMWARE_PERSONALISE) || defined(FG_FIRMWARE_CLINIC_UPDATE)
/* The first words of a background-task report: late ticks, the longest tick, the SysTick period in counts. */
static void fg_replay_tick_report(uint32_t *out)
{
    out[0] = fg_firmware_late;
    out[1] = fg_firmware_tick_max;
    out[2] = (*(volatile uint32_t *)0xE000E014u) + 1u;
}
#endif

#ifdef FG_FIRMWARE_PERSONALISE
#define FG_FWP_HEAD 24u
#define FG_FWP_WORDS (FG_FWP_HEAD + FG_FIRMWARE_PERS_MAX_EVENTS + 1u + 2u * FG_FIRMWARE_PERS_SLOT_SECTORS * FG_FIRMWARE_PERS_SECTOR / 4u)
static uint32_t fg_fwp_out[FG_FWP_WORDS];

static uint32_t fg_replay_pers_report(void)
{
    static const char path[] = "fg_fwp.bin";
    const fg_pers_t *t = fg_firmware_pers_task();
    const uint32_t *log = (const uint32_t *)0;
    const uint32_t n_ev = fg_firmware_pers_events(&log);
    uint32_t len = 0u, i, o;
    const uint8_t *img = fg_ab_active_image(fg_firmware_pers_ab(), &len);
    fg_replay_tick_report(fg_fwp_out);
    fg_fwp_out[3] = t->cycles;
    for (i = 0u; i < FG_PERS_N_REASONS; ++i) {
        fg_fwp_out[4u + i] = t->rejected[i];
    }
    fg_fwp_out[10] = t->skipped;
    fg_fwp_out[11] = t->fitted;
    fg_fwp_out[12] = t->installed;
    fg_fwp_out[13] = t->confirmed;
    fg_fwp_out[14] = t->rolled_back;
    fg_fwp_out[15] = t->failed;
    fg_fwp_out[16] = (uint32_t)t->last_status;
    fg_fwp_out[17] = n_ev;
#ifdef FG_FIRMWARE_PERS_PROFILE
    fg_fwp_out[18] = fg_firmware_pers_sum; /* SysTick counts spent in the sampler + output stage */
    fg_fwp_out[19] = fg_firmware_pers_max;
#else
    fg_fwp_out[18] = 0u;
    fg_fwp_out[19] = 0u;
#endif
    fg_fwp_out[20] = fg_firmware_unfed; /* ticks that did not feed the watchdog */
    fg_fwp_out[21] = fg_firmware_pers_latch()->latched; /* the persistent latch */
    fg_fwp_out[22] = fg_firmware_pers_latch()->cause;
    fg_fwp_out[23] = t->latched; /* cycles the task left unused while latched */
    for (i = 0u; i < n_ev; ++i) {
        fg_fwp_out[FG_FWP_HEAD + i] = log[i];
    }
    o = FG_FWP_HEAD + FG_FIRMWARE_PERS_MAX_EVENTS;
    if (img == (const uint8_t *)0 || len > 4u * (FG_FWP_WORDS - o - 1u)) {
        len = 0u;
    }
    fg_fwp_out[o] = len;
    for (i = 0u; i < len / 4u; ++i) {
        fg_fwp_out[o + 1u + i] = (uint32_t)img[4u * i] | ((uint32_t)img[4u * i + 1u] << 8) |
                                 ((uint32_t)img[4u * i + 2u] << 16) | ((uint32_t)img[4u * i + 3u] << 24);
    }
    return fg_semihost_write_file(path, (uint32_t)(sizeof(path) - 1u), fg_fwp_out, 4u * (o + 1u + len / 4u));
}
#endif
static void fg_replay_finish(uint32_t code)
{
    static const char path[] = FG_REPLAY_OUT;
    fg_envelope_stats_t st;
    const uint32_t n = 3u * fg_replay_n;
    fg_control_stats(&st);
    fg_replay_trace[n + 0u] = (int32_t)st.steps;
    fg_replay_trace[n + 1u] = (int32_t)st.range_clips;
    fg_replay_trace[n + 2u] = (int32_t)st.slew_clips;
    fg_replay_trace[n + 3u] = (int32_t)st.window_faults;
    fg_replay_trace[n + 4u] = (int32_t)st.fallback;
    fg_replay_trace[n + 5u] = (int32_t)st.fallback_step;
    fg_replay_trace[n + 6u] = (int32_t)fg_control_overruns();
    fg_replay_trace[n + 7u] = (int32_t)st.delta_clips;
    fg_replay_trace[n + 8u] = (int32_t)st.range_faults;
    fg_replay_trace[n + 9u] = (int32_t)st.rate_faults;
    fg_replay_trace[n + 10u] = (int32_t)st.stuck_faults;
    fg_replay_trace[n + 11u] = (int32_t)st.fallback_cause;
    fg_replay_trace[n + 12u] = (int32_t)st.fault_channels;
#ifdef FG_FIRMWARE_PERSONALISE
    if (fg_replay_pers_report() != 0u) {
        code = 3u;
    }
#endif
#ifdef FG_FIRMWARE_CLINIC_UPDATE
    if (fg_clinic_report() != 0u) {
        code = 3u;
    }
#endif
    if (fg_semihost_write_file(path, (uint32_t)(sizeof(path) - 1u), fg_replay_trace, (n + FG_REPLAY_N_STATS) * 4u) != 0u) {
        code = 3u;
    }
    fg_semihost_exit(code);
}

#if defined(FG_FIRMWARE_CLINIC_UPDATE)
extern const uint32_t fg_stream_n, fg_stream_start, fg_stream_num, fg_stream_den;
extern const uint8_t fg_stream_bytes[];
static uint32_t fg_stream_sent, fg_clinic_first;
#define FG_CLINIC_WORDS (24u + FG_FIRMWARE_CLINIC_MAX_EVENTS)

#if defined(FG_REPLAY_REBOOT_STEP)
#define FG_REPLAY_REBOOT_MAGIC 0x544F4252u /* "RBOT" */
__attribute__((section(".noinit"))) static uint32_t fg_replay_rebooted;

/* At step FG_REPLAY_REBOOT_STEP of the first boot: a system reset (SYSRESETREQ); the update region keeps what the
 * clinic installed, the second boot replays the recording from its start with no stream and writes the reports. */
static void fg_clinic_reboot(void)
{
    if (fg_replay_rebooted != FG_REPLAY_REBOOT_MAGIC && fg_replay_k == FG_REPLAY_REBOOT_STEP) {
        fg_replay_rebooted = FG_REPLAY_REBOOT_MAGIC;
        fg_fault_reset();
    }
}
#endif

static void fg_clinic_deliver(void)
{
    uint32_t due = 0u;
#if defined(FG_REPLAY_REBOOT_STEP)
    if (fg_replay_rebooted == FG_REPLAY_REBOOT_MAGIC) {
        return; /* the second boot: the stream was the first one's */
    }
#endif
    if (fg_replay_k >= fg_stream_start) {
        due = ((fg_replay_k - fg_stream_start + 1u) * fg_stream_num) / fg_stream_den;
    }
    while (fg_stream_sent < due && fg_stream_sent < fg_stream_n) {
        fg_update_rx_byte(fg_stream_bytes[fg_stream_sent]); /* the UART's receive interrupt, one byte */
        fg_stream_sent += 1u;
    }
}

static uint32_t fg_clinic_report(void)
{
    static const char path[] = "fg_clinic.bin";
    static uint32_t out[FG_CLINIC_WORDS];
    const fg_update_status_t *s = fg_update_status();
    const fg_ab_t *ab = fg_update_ab();
    const uint32_t *log = (const uint32_t *)0;
    const uint32_t n_ev = fg_firmware_clinic_events(&log);
    uint32_t i;
    fg_replay_tick_report(out);
    out[3] = (fg_clinic_first - 1u) * FG_EMU_T1_NS; /* ns of virtual time (-icount: instruction-counted, not the host's clock) */
    out[4] = s->state;
    out[5] = s->next;
    out[6] = s->length;
    out[7] = s->frames;
    out[8] = s->dropped;
    out[9] = s->overruns;
    out[10] = (uint32_t)s->last_error;
    out[11] = (uint32_t)ab->boot;
    out[12] = ab->active.slot;
    out[13] = ab->trial;
    out[14] = ab->security_floor;
    out[15] = fg_stream_sent;
    out[16] = n_ev;
    out[17] = fg_firmware_unfed; /* ticks that did not feed the watchdog */
    out[18] = s->slices;
    out[19] = ab->boot_presigned;
    out[20] = fg_firmware_clinic_longest();
    out[21] = fg_firmware_clinic_image_check()->passes;
    out[22] = fg_firmware_clinic_image_check()->len;
    for (i = 23u; i < 24u; ++i) {
        out[i] = 0u;
    }
    for (i = 0u; i < n_ev; ++i) {
        out[24u + i] = log[i];
    }
    return fg_semihost_write_file(path, (uint32_t)(sizeof(path) - 1u), out, 4u * (24u + n_ev));
}
#endif

#if defined(FG_REPLAY_FAULT)
#define FG_SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define FG_SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define FG_SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define FG_REPLAY_FAULT_MAGIC 0x464A4E49u /* "INJF" */
#ifndef FG_REPLAY_FAULT_STEP
#define FG_REPLAY_FAULT_STEP 100u
#endif
#ifndef FG_REPLAY_AFTER
#define FG_REPLAY_AFTER 300u
#endif
#define FG_FAULT_OUT_WORDS (16u + 12u)
typedef struct {
    uint32_t magic, kind, step, cvr, pending, counts, period, done;
} fg_replay_fault_t;
__attribute__((section(".noinit"))) static fg_replay_fault_t fg_replay_fault;
static uint32_t fg_replay_cause, fg_replay_enables, fg_replay_nonzero, fg_replay_first_step;
static int32_t fg_replay_first_value;
static volatile uint32_t fg_replay_hang = 1u; /* fault 9: the hung loop spins while it is set */
extern uint32_t _sstack[];
extern uint8_t __fg_ro_ram_start[];

static uint32_t fg_replay_recurse(uint32_t n) /* a frame of 256 B per call: into the stack guard */
{
    volatile uint32_t frame[64];
    frame[n & 63u] = n;
    return (n == 0u) ? frame[0] : fg_replay_recurse(n + 1u) + frame[n & 63u];
}

static void fg_replay_inject(void)
{
    volatile uint32_t zero = 0u;
    fg_replay_fault.magic = FG_REPLAY_FAULT_MAGIC;
    fg_replay_fault.kind = (uint32_t)FG_REPLAY_FAULT;
    fg_replay_fault.step = fg_replay_k;
    fg_replay_fault.done = 0u;
    fg_replay_fault.period = FG_SYST_RVR + 1u;
    (void)FG_SYST_CSR; /* clears COUNTFLAG */
    fg_replay_fault.pending = fg_control_pending();
    fg_replay_fault.cvr = FG_SYST_CVR;
    switch (FG_REPLAY_FAULT) {
    case 1: /* HardFault: UsageFault off, so the undefined instruction escalates */
        *(volatile uint32_t *)0xE000ED24u &= ~((uint32_t)1u << 18);
        __asm volatile("udf #0");
        break;
    case 2:
        *(volatile uint32_t *)(void *)&_sstack[1] = 0u;
        break;
    case 3:
        zero = *(volatile uint32_t *)0x60000000u;
        break;
    case 4:
        __asm volatile("udf #0");
        break;
    case 5:
        zero = 7u / zero;
        break;
    case 6:
        *(volatile uint32_t *)0xE000E100u = 1u; /* NVIC ISER0: IRQ 0, no handler */
        *(volatile uint32_t *)0xE000E200u = 1u; /* ISPR0: pend it */
        break;
    case 7:
        *(volatile uint32_t *)0xE000ED04u = (uint32_t)1u << 31; /* ICSR.NMIPENDSET */
        break;
    case 8:
        zero = fg_replay_recurse(1u);
        break;
    case 9:
        while (fg_replay_hang != 0u) { /* the loop hangs: nothing feeds the watchdog (never cleared) */
            __asm volatile("" ::: "memory");
        }
        break;
    case 10:
        *(volatile uint32_t *)(void *)__fg_ro_ram_start = 0u;
        break;
    case 11:
        *(volatile uint32_t *)0xE000ED94u = 0u; /* MPU_CTRL: off */
        __asm volatile("dsb\n\tisb" ::: "memory");
        *(volatile uint32_t *)(void *)__fg_ro_ram_start ^= 1u;
        break;
    case 12:
        *(volatile uint32_t *)(uintptr_t)FG_MODEL_SEGMENTS[0].nodes ^= (uint32_t)1u << 7;
        break;
#if defined(FG_FIRMWARE_CLINIC_UPDATE)
    case 13: { /* the middle byte of the running image, in its slot */
        uint32_t len = 0u;
        const uint8_t *img = fg_ab_active_image(fg_update_ab(), &len);
        if (img != (const uint8_t *)0 && len > 0u) {
            *(volatile uint8_t *)(uintptr_t)&img[len / 2u] ^= (uint8_t)0x10u;
        }
        break;
    }
#endif
    default:
        break;
    }
    (void)zero;
}

static void fg_replay_fault_report(void)
{
    static const char path[] = "fg_fault.bin";
    uint32_t out[FG_FAULT_OUT_WORDS], i;
    const uint32_t *rec = (const uint32_t *)(const void *)&fg_fault_record;
    out[0] = fg_replay_fault.magic;
    out[1] = fg_replay_fault.kind;
    out[2] = fg_replay_fault.step;
    out[3] = fg_replay_fault.counts;
    out[4] = fg_replay_fault.period;
    out[5] = fg_replay_cause;
    out[6] = fg_replay_k;
    out[7] = fg_replay_enables;
    out[8] = fg_replay_nonzero;
    out[9] = fg_replay_first_step;
    out[10] = (uint32_t)fg_replay_first_value;
    for (i = 11u; i < 16u; ++i) {
        out[i] = 0u;
    }
    for (i = 0u; i < 12u; ++i) {
        out[16u + i] = rec[i];
    }
    fg_replay_fault.magic = 0u;
    fg_semihost_exit(fg_semihost_write_file(path, (uint32_t)(sizeof(path) - 1u), out, sizeof(out)));
}
#endif

uint32_t fg_board_resume_request(void)
{
    return (fg_replay_k >= FG_REPLAY_RESUME_STEP) ? 1u : 0u;
}

void fg_board_motor_enable(void)
{
#if defined(FG_REPLAY_FAULT)
    fg_replay_enables += 1u;
#endif
}

void fg_board_read_sensors(int16_t *raw)
{
    uint32_t c;
#if defined(FG_REPLAY_FAULT)
    if (fg_replay_k == 0u) {
        fg_replay_cause = fg_fault_reset_cause(); /* the record main acted on (nothing cleared it yet) */
    }
    if (fg_replay_fault.magic == FG_REPLAY_FAULT_MAGIC && fg_replay_fault.done != 0u) {
        if (fg_replay_k >= FG_REPLAY_AFTER) {
            fg_replay_fault_report(); /* after the reset: the attended restart ran this long */
        }
    } else if (fg_replay_k == FG_REPLAY_FAULT_STEP) {
        fg_replay_inject();
    } else {
        /* before the fault */
    }
#endif
#if defined(FG_REPLAY_UPDATE)
    if (fg_replay_k == 0u) {
        fg_control_set_model(fg_control_update_predict, (const void *)0);
    }
#endif
    if (fg_replay_k >= fg_replay_n) {
        fg_replay_finish(5u); /* more steps than samples: the loop ran without writing a torque */
    }
    for (c = 0u; c < FG_FEATURES_N_CHANNELS; ++c) {
        raw[c] = fg_replay_samples[fg_replay_k * FG_FEATURES_N_CHANNELS + c];
    }
#if defined(FG_FIRMWARE_CLINIC_UPDATE)
    fg_clinic_deliver();
#endif
    fg_replay_k += 1u;
#if defined(FG_FIRMWARE_CLINIC_UPDATE) && defined(FG_REPLAY_REBOOT_STEP)
    fg_clinic_reboot();
#endif
}

void fg_board_write_torque(int32_t torque_nm)
{
    fg_envelope_stats_t st;
    const uint32_t k = fg_replay_k - 1u;
    if (fg_replay_k == 0u) {
        return; /* fg_firmware_safe_stop before the first sample: fg_board_motor_disable() reports it */
    }
#if defined(FG_REPLAY_FAULT)
    if (fg_replay_fault.magic == FG_REPLAY_FAULT_MAGIC && fg_replay_fault.done != 0u) {
        if (torque_nm != 0) {
            if (fg_replay_nonzero == 0u) {
                fg_replay_first_step = fg_replay_k;
                fg_replay_first_value = torque_nm;
            }
            fg_replay_nonzero += 1u;
        }
        return; /* after the fault's reset: the report, not the trace */
    }
#endif
#if defined(FG_FIRMWARE_CLINIC_UPDATE)
    if (fg_clinic_first == 0u) {
        fg_clinic_first = 0xFFFFFFFFu - FG_EMU_T1_VALUE + 1u; /* the first torque written: boot-to-torque ends */
    }
#endif
    fg_control_stats(&st);
    fg_replay_trace[3u * k + 0u] = st.model_output;
    fg_replay_trace[3u * k + 1u] = fg_control_torque();
    fg_replay_trace[3u * k + 2u] = torque_nm;
    if (fg_replay_k == fg_replay_n) {
        fg_replay_finish(0u);
    }
}

void fg_board_motor_disable(void)
{
    fg_replay_disables += 1u;
    if (fg_replay_disables == 1u) {
#if defined(FG_FIRMWARE_CLINIC_UPDATE)
        FG_EMU_T1_CTRL = 0u; /* main's first statement: the emulated timer counts from here (qemu's virtual time) */
        FG_EMU_T1_RELOAD = 0xFFFFFFFFu;
        FG_EMU_T1_VALUE = 0xFFFFFFFFu;
        FG_EMU_T1_CTRL = 1u;
#endif
        return; /* main, at reset */
    }
#if defined(FG_REPLAY_FAULT)
    if (fg_replay_fault.magic == FG_REPLAY_FAULT_MAGIC && fg_replay_fault.done == 0u) {
        const uint32_t csr = FG_SYST_CSR, cvr = FG_SYST_CVR; /* read first: the counts to this point */
        /* ticks since the injection: the steps served since (one tick each), plus the change of the pending count */
        uint32_t ticks = (fg_replay_k - fg_replay_fault.step) + fg_control_pending() - fg_replay_fault.pending;
        if ((csr & ((uint32_t)1u << 16)) != 0u && ticks == 0u) {
            ticks = 1u; /* the counter wrapped with the tick masked */
        }
        fg_replay_fault.counts = ticks * fg_replay_fault.period + fg_replay_fault.cvr - cvr;
        fg_replay_fault.done = 1u;
        return; /* the fault path records and resets */
    }
#endif
    fg_replay_finish(2u); /* the firmware stopped in its safe state */
}
