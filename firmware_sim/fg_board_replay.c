/*
 * fg_board_replay.c - board hooks that replay a recording through the firmware under an emulator
 * with semihosting (qemu -semihosting-config enable=on,target=native), for bit-exact tests.
 *
 * The recording is linked in (fg_replay_data.c, written by forestgen.firmware_qemu): FG_REPLAY_N
 * samples of FG_FEATURES_N_CHANNELS int16. fg_board_read_sensors() hands out one sample per step;
 * fg_board_write_torque() records per step {raw model output, command N*m/kg, command N*m}. After
 * the last sample the trace and the envelope counters (fg_envelope_stats_t, 7 words) are written
 * to the host file FG_REPLAY_OUT ("fg_replay.bin" in qemu's working directory) and the program
 * exits with code 0 (SYS_EXIT_EXTENDED). With -DFG_REPLAY_UPDATE the exported model built into
 * fg_control_model.c runs as the update model (fg_control_set_model before the first step).
 */
#include <stdint.h>

#include "fg_board.h"
#include "fg_control.h"
#include "fg_semihost.h"

#ifndef FG_REPLAY_OUT
#define FG_REPLAY_OUT "fg_replay.bin"
#endif

extern const uint32_t fg_replay_n;
extern const int16_t fg_replay_samples[];
extern int32_t fg_replay_trace[]; /* 3 * fg_replay_n words + 7 */

static uint32_t fg_replay_k; /* samples handed out */

#if defined(FG_REPLAY_UPDATE)
int32_t fg_control_update_predict(const void *ctx, const int16_t *x); /* fg_control_model.c */
#endif

static void fg_replay_finish(uint32_t code) __attribute__((noreturn));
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
    if (fg_semihost_write_file(path, (uint32_t)(sizeof(path) - 1u), fg_replay_trace, (n + 7u) * 4u) != 0u) {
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
