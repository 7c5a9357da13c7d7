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
 */
#include <stdint.h>

#include "fg_board.h"
#include "fg_control.h"
#include "fg_semihost.h"
#ifdef FG_FIRMWARE_PERSONALISE
#include "fg_firmware_pers.h"
#endif

#ifndef FG_REPLAY_OUT
#define FG_REPLAY_OUT "fg_replay.bin"
#endif

extern const uint32_t fg_replay_n;
extern const int16_t fg_replay_samples[];
#define FG_REPLAY_N_STATS 13u
extern int32_t fg_replay_trace[]; /* 3 * fg_replay_n words + FG_REPLAY_N_STATS */

static uint32_t fg_replay_k; /* samples handed out */

#if defined(FG_REPLAY_UPDATE)
int32_t fg_control_update_predict(const void *ctx, const int16_t *x, int32_t *base); /* fg_control_model.c */
#endif

static void fg_replay_finish(uint32_t code) __attribute__((noreturn));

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
    fg_fwp_out[0] = fg_firmware_late;
    fg_fwp_out[1] = fg_firmware_tick_max;
    fg_fwp_out[2] = (*(volatile uint32_t *)0xE000E014u) + 1u; /* SysTick period in counts */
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
    if (fg_semihost_write_file(path, (uint32_t)(sizeof(path) - 1u), fg_replay_trace, (n + FG_REPLAY_N_STATS) * 4u) != 0u) {
        code = 3u;
    }
    fg_semihost_exit(code);
}

void fg_board_read_sensors(int16_t *raw)
{
    uint32_t c;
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
    fg_replay_k += 1u;
}

void fg_board_write_torque(int32_t torque_nm)
{
    fg_envelope_stats_t st;
    const uint32_t k = fg_replay_k - 1u;
    if (fg_replay_k == 0u) {
        return; /* fg_firmware_safe_stop before the first sample: fg_board_motor_disable() reports it */
    }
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
    fg_replay_finish(2u); /* the firmware stopped in its safe state */
}
