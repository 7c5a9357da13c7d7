/* fg_control_sanitize_main.c - host stress driver of fg_control.c for -fsanitize=address,undefined
 * (tests/firmware/test_firmware.py): the widest envelope (+-(2^30 - 1), slew 2^30 - 1, do-no-harm bound
 * 2^30 - 1), the widest plausibility limits (every int16 sample plausible, any change per step), 500 kg,
 * int16-extreme sensor samples and an update model that outputs the int32 extremes. Checks the envelope
 * invariants on every step; exit code 0 when they hold (UBSan aborts on any overflow). */
#include <stdint.h>
#include <stdio.h>

#include "fg_control.h"

static const int32_t fg_stress_outputs[] = {INT32_MAX, INT32_MIN, 0, 1073741823, -1073741823, 1073741824, -1073741824,
                                            -1073741825, 1073741825, 1, -1, INT32_MAX, INT32_MAX, INT32_MIN, INT32_MIN};

static int32_t fg_stress_predict(const void *ctx, const int16_t *x, int32_t *base)
{
    const uint32_t *k = (const uint32_t *)ctx;
    *base = (int32_t)x[0]; /* any int16 as the base model's output */
    return fg_stress_outputs[*k % (uint32_t)(sizeof(fg_stress_outputs) / sizeof(fg_stress_outputs[0]))];
}

int main(void)
{
    static const int16_t levels[] = {INT16_MIN, INT16_MAX, 0, -1, 1};
    int16_t raw[FG_FEATURES_N_CHANNELS];
    fg_envelope_t env = {-FG_ENVELOPE_LIMIT_MAX, FG_ENVELOPE_LIMIT_MAX, FG_ENVELOPE_LIMIT_MAX, 32u, 31u,
                         FG_ENVELOPE_LIMIT_MAX};
    static fg_plausibility_t wide;
    fg_envelope_stats_t st;
    uint32_t k = 0u;
    uint32_t c;
    int32_t prev = 0;
    int32_t nm = 0;
    for (c = 0u; c < FG_FEATURES_N_CHANNELS; ++c) {
        wide.raw_min[c] = INT16_MIN;
        wide.raw_max[c] = INT16_MAX;
        wide.rate_max[c] = UINT16_MAX;
    }
    wide.stuck_ticks = UINT16_MAX;
    if (fg_control_init(FG_CONTROL_MASS_MAX_G) != 0 || fg_control_set_envelope(&env) != 0 ||
        fg_control_set_plausibility(&wide) != 0) {
        return 1;
    }
    fg_control_set_model(fg_stress_predict, &k);
    for (k = 0u; k < 20000u; ++k) {
        int32_t t;
        for (c = 0u; c < FG_FEATURES_N_CHANNELS; ++c) {
            raw[c] = levels[(k / (c + 1u)) % 5u];
        }
        fg_control_tick();
        if (fg_control_poll(raw, &nm) != 1u) {
            return 2;
        }
        t = fg_control_torque();
        if (t > env.torque_max || t < env.torque_min || (int64_t)t - prev > env.slew_max ||
            prev - (int64_t)t > env.slew_max || nm != fg_torque_nm(t, fg_mass_q16(FG_CONTROL_MASS_MAX_G))) {
            return 3;
        }
        prev = t;
        if (k == 10000u) { /* a tight envelope mid-run: the command is pulled inside it */
            fg_envelope_t tight = {-5, 5, 1, 1u, 0u, 2};
            if (fg_control_set_envelope(&tight) != 0) {
                return 4;
            }
            env = tight;
            prev = fg_control_torque();
            fg_control_set_model(fg_stress_predict, &k);
        }
    }
    fg_control_stats(&st);
    printf("steps %u range_clips %u slew_clips %u fallback %u\n", (unsigned)st.steps, (unsigned)st.range_clips,
           (unsigned)st.slew_clips, (unsigned)st.fallback);
    return (st.steps == 20000u && st.fallback == 1u) ? 0 : 5;
}
