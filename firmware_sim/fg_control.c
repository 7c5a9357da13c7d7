/* fg_control.c - fixed-rate torque control loop with the torque safety envelope (see fg_control.h). */
#include "fg_control.h"

#if !defined(FG_ENVELOPE_TORQUE_MIN) || !defined(FG_ENVELOPE_TORQUE_MAX) || !defined(FG_ENVELOPE_SLEW_MAX) || \
    !defined(FG_ENVELOPE_FAULT_WINDOW) || !defined(FG_ENVELOPE_FAULT_LIMIT) || !defined(FG_ENVELOPE_DELTA) || \
    !defined(FG_PLAUSIBILITY_RAW_MIN) || !defined(FG_PLAUSIBILITY_RAW_MAX) || !defined(FG_PLAUSIBILITY_RATE_MAX) || \
    !defined(FG_PLAUSIBILITY_STUCK_TICKS) || !defined(FG_MODEL_PREDICT_SPLIT)
#error "fg_features.h must define the FG_ENVELOPE_* and FG_PLAUSIBILITY_* defaults (render it with forestgen firmware --write-features)"
#endif

static fg_features_t fg_ctl_features;
static int16_t fg_ctl_x[FG_FEATURES_N_FEATURES];
static int32_t fg_ctl_torque;    /* command, N*m/kg */
static int32_t fg_ctl_torque_nm; /* command, N*m */
static uint32_t fg_ctl_mass_q16 = 4587520u; /* 70 kg */
static uint32_t fg_ctl_overruns;
static volatile uint32_t fg_ctl_ticks; /* written only by the timer ISR */
static uint32_t fg_ctl_served;         /* written only by the loop */

#define FG_ENVELOPE_DEFAULTS                                                                                   \
    {FG_ENVELOPE_TORQUE_MIN, FG_ENVELOPE_TORQUE_MAX, FG_ENVELOPE_SLEW_MAX, FG_ENVELOPE_FAULT_WINDOW,             \
     FG_ENVELOPE_FAULT_LIMIT, FG_ENVELOPE_DELTA}
#define FG_PLAUSIBILITY_DEFAULTS \
    {FG_PLAUSIBILITY_RAW_MIN, FG_PLAUSIBILITY_RAW_MAX, FG_PLAUSIBILITY_RATE_MAX, FG_PLAUSIBILITY_STUCK_TICKS}

/* The defaults must be a valid envelope (the rules of fg_control_set_envelope). */
typedef char fg_envelope_defaults_valid[(FG_ENVELOPE_TORQUE_MIN >= -FG_ENVELOPE_LIMIT_MAX && FG_ENVELOPE_TORQUE_MIN <= 0 &&
                                         FG_ENVELOPE_TORQUE_MAX >= 0 && FG_ENVELOPE_TORQUE_MAX <= FG_ENVELOPE_LIMIT_MAX &&
                                         FG_ENVELOPE_SLEW_MAX >= 1 && FG_ENVELOPE_SLEW_MAX <= FG_ENVELOPE_LIMIT_MAX &&
                                         FG_ENVELOPE_FAULT_WINDOW >= 1u &&
                                         FG_ENVELOPE_FAULT_WINDOW <= FG_ENVELOPE_WINDOW_MAX &&
                                         FG_ENVELOPE_FAULT_LIMIT < FG_ENVELOPE_FAULT_WINDOW &&
                                         FG_ENVELOPE_DELTA >= 0 && FG_ENVELOPE_DELTA <= FG_ENVELOPE_LIMIT_MAX &&
                                         FG_PLAUSIBILITY_STUCK_TICKS >= 2u) ? 1 : -1];

static fg_envelope_t fg_ctl_env = FG_ENVELOPE_DEFAULTS;
static const fg_plausibility_t fg_ctl_plaus_defaults = FG_PLAUSIBILITY_DEFAULTS;
static const fg_plausibility_t *fg_ctl_plaus = &fg_ctl_plaus_defaults; /* the caller's limits stay valid */
static fg_envelope_stats_t fg_ctl_stats;
static uint32_t fg_ctl_history; /* bit i: the update model's output was out of range i steps ago */
static fg_control_model_t fg_ctl_model;
static const void *fg_ctl_model_ctx;
static int16_t fg_ctl_raw_prev[FG_FEATURES_N_CHANNELS]; /* the previous step's raw samples */
static uint32_t fg_ctl_same[FG_FEATURES_N_CHANNELS];    /* steps since the channel last changed (saturating) */

static uint32_t fg_count(uint32_t n)
{
    return (n == UINT32_MAX) ? n : n + 1u;
}

static int32_t fg_envelope_ok(const fg_envelope_t *env)
{
    const int32_t lim = FG_ENVELOPE_LIMIT_MAX;
    return (env->torque_min >= -lim && env->torque_min <= 0 && env->torque_max >= 0 && env->torque_max <= lim &&
            env->slew_max >= 1 && env->slew_max <= lim && env->fault_window >= 1u &&
            env->fault_window <= FG_ENVELOPE_WINDOW_MAX && env->fault_limit < env->fault_window && env->delta >= 0 &&
            env->delta <= lim)
               ? 1
               : 0;
}

static int32_t fg_plausibility_ok(const fg_plausibility_t *pl)
{
    uint32_t c;
    int32_t ok = (pl->stuck_ticks >= 2u) ? (int32_t)1 : (int32_t)0;
    for (c = 0u; c < FG_FEATURES_N_CHANNELS; ++c) {
        if (pl->raw_min[c] > pl->raw_max[c] || pl->rate_max[c] == 0u) {
            ok = 0;
        }
    }
    return ok;
}

/* Field by field: struct assignment may become a memcpy/memset call (absent: -nostdlib). */
static void fg_envelope_copy(fg_envelope_t *dst, const fg_envelope_t *src)
{
    dst->torque_min = src->torque_min;
    dst->torque_max = src->torque_max;
    dst->slew_max = src->slew_max;
    dst->fault_window = src->fault_window;
    dst->fault_limit = src->fault_limit;
    dst->delta = src->delta;
}

static void fg_watchdog_clear(void)
{
    fg_ctl_history = 0u;
    fg_ctl_stats.window_faults = 0u;
}

void fg_control_latch(uint32_t cause)
{
    if (fg_ctl_stats.fallback == 0u) {
        fg_ctl_stats.fallback = 1u;
        fg_ctl_stats.fallback_step = fg_ctl_stats.steps;
    }
    fg_ctl_stats.fallback_cause |= cause & FG_CAUSE_MASK;
}

void fg_control_clear_latch(void)
{
    fg_ctl_stats.fallback = 0u;
    fg_ctl_stats.fallback_step = 0u;
    fg_ctl_stats.fallback_cause = 0u;
    fg_watchdog_clear();
}

int32_t fg_control_init(uint32_t body_mass_g)
{
    static const fg_envelope_t defaults = FG_ENVELOPE_DEFAULTS;
    uint32_t c;
    if (body_mass_g < FG_CONTROL_MASS_MIN_G || body_mass_g > FG_CONTROL_MASS_MAX_G) {
        return -1;
    }
    fg_ctl_mass_q16 = fg_mass_q16(body_mass_g);
    fg_features_init(&fg_ctl_features);
    fg_ctl_torque = 0;
    fg_ctl_torque_nm = 0;
    fg_ctl_overruns = 0u;
    fg_ctl_served = fg_ctl_ticks;
    fg_envelope_copy(&fg_ctl_env, &defaults);
    fg_ctl_plaus = &fg_ctl_plaus_defaults;
    fg_ctl_stats.steps = 0u;
    fg_ctl_stats.range_clips = 0u;
    fg_ctl_stats.slew_clips = 0u;
    fg_ctl_stats.model_output = 0;
    fg_ctl_stats.delta_clips = 0u;
    fg_ctl_stats.range_faults = 0u;
    fg_ctl_stats.rate_faults = 0u;
    fg_ctl_stats.stuck_faults = 0u;
    fg_ctl_stats.fault_channels = 0u;
    fg_ctl_stats.implausible = 0u;
    fg_ctl_stats.base_output = 0;
    fg_control_clear_latch();
    for (c = 0u; c < FG_FEATURES_N_CHANNELS; ++c) {
        fg_ctl_raw_prev[c] = 0;
        fg_ctl_same[c] = 0u;
    }
    fg_ctl_model = (fg_control_model_t)0;
    fg_ctl_model_ctx = (const void *)0;
    return 0;
}

int32_t fg_control_set_envelope(const fg_envelope_t *env)
{
    if (env == (const fg_envelope_t *)0 || fg_envelope_ok(env) == 0) {
        return -1;
    }
    fg_envelope_copy(&fg_ctl_env, env);
    fg_watchdog_clear();
    /* keep the invariant "the previous command is inside the range" (the range contains 0) */
    if (fg_ctl_torque > env->torque_max) {
        fg_ctl_torque = env->torque_max;
    } else if (fg_ctl_torque < env->torque_min) {
        fg_ctl_torque = env->torque_min;
    } else {
        /* inside */
    }
    fg_ctl_torque_nm = fg_torque_nm(fg_ctl_torque, fg_ctl_mass_q16);
    return 0;
}

void fg_control_envelope(fg_envelope_t *out)
{
    fg_envelope_copy(out, &fg_ctl_env);
}

int32_t fg_control_set_plausibility(const fg_plausibility_t *pl)
{
    if (pl == (const fg_plausibility_t *)0 || fg_plausibility_ok(pl) == 0) {
        return -1;
    }
    fg_ctl_plaus = pl;
    return 0;
}

const fg_plausibility_t *fg_control_plausibility(void)
{
    return fg_ctl_plaus;
}

void fg_control_set_model(fg_control_model_t predict, const void *ctx)
{
    fg_ctl_model = predict;
    fg_ctl_model_ctx = ctx;
    fg_watchdog_clear();
}

void fg_control_stats(fg_envelope_stats_t *out)
{
    out->steps = fg_ctl_stats.steps;
    out->range_clips = fg_ctl_stats.range_clips;
    out->slew_clips = fg_ctl_stats.slew_clips;
    out->window_faults = fg_ctl_stats.window_faults;
    out->fallback = fg_ctl_stats.fallback;
    out->fallback_step = fg_ctl_stats.fallback_step;
    out->model_output = fg_ctl_stats.model_output;
    out->delta_clips = fg_ctl_stats.delta_clips;
    out->range_faults = fg_ctl_stats.range_faults;
    out->rate_faults = fg_ctl_stats.rate_faults;
    out->stuck_faults = fg_ctl_stats.stuck_faults;
    out->fallback_cause = fg_ctl_stats.fallback_cause;
    out->fault_channels = fg_ctl_stats.fault_channels;
    out->implausible = fg_ctl_stats.implausible;
    out->base_output = fg_ctl_stats.base_output;
}

/* Step 2: the FG_CAUSE_* bits of the raw samples' faults (0: plausible); counters per kind and channel.
 * Range and rate per channel; stuck when a channel has not changed for stuck_ticks steps while another
 * one changed within them (the gait goes on). The first step has no previous sample: no rate check. */
static uint32_t fg_plausibility_step(const int16_t *raw, uint32_t first)
{
    const uint32_t n = fg_ctl_plaus->stuck_ticks;
    uint32_t c, moving = 0u, cause = 0u, bad = 0u;
    for (c = 0u; c < FG_FEATURES_N_CHANNELS; ++c) {
        const int32_t d = (int32_t)raw[c] - (int32_t)fg_ctl_raw_prev[c];
        uint32_t kind = 0u;
        if (raw[c] < fg_ctl_plaus->raw_min[c] || raw[c] > fg_ctl_plaus->raw_max[c]) {
            kind |= FG_CAUSE_RANGE;
        }
        if (first == 0u && (d > (int32_t)fg_ctl_plaus->rate_max[c] || -d > (int32_t)fg_ctl_plaus->rate_max[c])) {
            kind |= FG_CAUSE_RATE;
        }
        if (first != 0u || d != 0) {
            fg_ctl_same[c] = 0u;
        } else if (fg_ctl_same[c] < n) {
            fg_ctl_same[c] += 1u;
        } else {
            /* saturated at stuck_ticks */
        }
        if (fg_ctl_same[c] < n) {
            moving |= (uint32_t)1u << c;
        }
        if (kind != 0u) {
            bad |= (uint32_t)1u << c;
        }
        cause |= kind;
        fg_ctl_raw_prev[c] = raw[c];
    }
    for (c = 0u; c < FG_FEATURES_N_CHANNELS; ++c) {
        const uint32_t bit = (uint32_t)1u << c;
        if ((moving & bit) == 0u && (moving & ~bit) != 0u) {
            cause |= FG_CAUSE_STUCK;
            bad |= bit;
        }
    }
    if ((cause & FG_CAUSE_RANGE) != 0u) {
        fg_ctl_stats.range_faults = fg_count(fg_ctl_stats.range_faults);
    }
    if ((cause & FG_CAUSE_RATE) != 0u) {
        fg_ctl_stats.rate_faults = fg_count(fg_ctl_stats.rate_faults);
    }
    if ((cause & FG_CAUSE_STUCK) != 0u) {
        fg_ctl_stats.stuck_faults = fg_count(fg_ctl_stats.stuck_faults);
    }
    fg_ctl_stats.fault_channels |= bad;
    return cause;
}

/* Step 4: sliding-window count of out-of-range outputs of the update model; latch the fallback. */
static void fg_watchdog_step(uint32_t out_of_range)
{
    const uint32_t w = fg_ctl_env.fault_window;
    const uint32_t mask = (w >= 32u) ? UINT32_MAX : (((uint32_t)1u << w) - 1u);
    fg_ctl_stats.window_faults -= (fg_ctl_history >> (w - 1u)) & 1u; /* the step leaving the window */
    fg_ctl_history = ((fg_ctl_history << 1) | out_of_range) & mask;
    fg_ctl_stats.window_faults += out_of_range;
    if (fg_ctl_stats.window_faults > fg_ctl_env.fault_limit) {
        fg_control_latch(FG_CAUSE_ENVELOPE);
    }
}

int32_t fg_control_step(const int16_t *raw)
{
    const int32_t prev = fg_ctl_torque;
    const uint32_t first = (fg_ctl_stats.steps == 0u) ? (uint32_t)1u : (uint32_t)0u;
    uint32_t update, implausible, out_of_range = 0u;
    int32_t y;
    int32_t b = 0;
    int32_t c;
    fg_ctl_stats.steps = fg_count(fg_ctl_stats.steps);
    fg_features_step(&fg_ctl_features, raw, fg_ctl_x);
    implausible = fg_plausibility_step(raw, first);
    if (implausible != 0u) {
        fg_control_latch(implausible);
    }
    update = (fg_ctl_model != (fg_control_model_t)0 && fg_ctl_stats.fallback == 0u) ? (uint32_t)1u : (uint32_t)0u;
    if (update != 0u) {
        y = fg_ctl_model(fg_ctl_model_ctx, fg_ctl_x, &b);
    } else {
        y = FG_MODEL_PREDICT_SPLIT(fg_ctl_x, &b);
        if (fg_ctl_stats.fallback != 0u) {
            y = b; /* the safe model: the base segment alone */
        }
    }
    fg_ctl_stats.model_output = y;
    fg_ctl_stats.base_output = b;
    fg_ctl_stats.implausible = (implausible != 0u) ? (uint32_t)1u : (uint32_t)0u;
    /* |b| <= 2^15 (a leaf value) and delta <= 2^30 - 1: b +- delta fits in int32 */
    c = y;
    if (c > b + fg_ctl_env.delta) {
        c = b + fg_ctl_env.delta;
    } else if (c < b - fg_ctl_env.delta) {
        c = b - fg_ctl_env.delta;
    } else {
        /* within the do-no-harm bound */
    }
    if (c != y) {
        fg_ctl_stats.delta_clips = fg_count(fg_ctl_stats.delta_clips);
    }
    if (y > fg_ctl_env.torque_max || y < fg_ctl_env.torque_min) {
        out_of_range = 1u;
        fg_ctl_stats.range_clips = fg_count(fg_ctl_stats.range_clips);
    }
    if (c > fg_ctl_env.torque_max) {
        c = fg_ctl_env.torque_max;
    } else if (c < fg_ctl_env.torque_min) {
        c = fg_ctl_env.torque_min;
    } else {
        /* inside the range */
    }
    if (update != 0u) {
        fg_watchdog_step(out_of_range);
    }
    if (implausible != 0u) {
        c = 0; /* the safe state while a sensor is implausible: no torque (reached through the slew limit) */
    }
    /* prev, c in [-(2^30 - 1), 2^30 - 1] and slew <= 2^30 - 1: c - prev, prev - c and prev +- slew fit in int32 */
    if (c - prev > fg_ctl_env.slew_max) {
        c = prev + fg_ctl_env.slew_max;
        fg_ctl_stats.slew_clips = fg_count(fg_ctl_stats.slew_clips);
    } else if (prev - c > fg_ctl_env.slew_max) {
        c = prev - fg_ctl_env.slew_max;
        fg_ctl_stats.slew_clips = fg_count(fg_ctl_stats.slew_clips);
    } else {
        /* within the slew limit */
    }
    fg_ctl_torque = c;
    fg_ctl_torque_nm = fg_torque_nm(c, fg_ctl_mass_q16);
    return c;
}

void fg_control_tick(void)
{
    fg_ctl_ticks = fg_ctl_ticks + 1u;
}

uint32_t fg_control_pending(void)
{
    return fg_ctl_ticks - fg_ctl_served; /* unsigned: correct across wrap-around */
}

uint32_t fg_control_poll(const int16_t *raw, int32_t *torque_nm)
{
    const uint32_t ticks = fg_ctl_ticks;
    const uint32_t pending = ticks - fg_ctl_served;
    if (pending == 0u) {
        return 0u;
    }
    fg_ctl_overruns += pending - 1u;
    fg_ctl_served = ticks; /* lock-free: the ISR only writes ticks, the loop only served */
    (void)fg_control_step(raw);
    *torque_nm = fg_ctl_torque_nm;
    return 1u;
}

void fg_control_zero_command(void)
{
    fg_ctl_torque = 0;
    fg_ctl_torque_nm = 0;
}

int32_t fg_control_torque(void)
{
    return fg_ctl_torque;
}

int32_t fg_control_torque_nm(void)
{
    return fg_ctl_torque_nm;
}

uint32_t fg_control_overruns(void)
{
    return fg_ctl_overruns;
}

void fg_control_features(int16_t *out)
{
    uint32_t j;
    for (j = 0u; j < FG_FEATURES_N_FEATURES; ++j) {
        out[j] = fg_ctl_x[j];
    }
}

uint32_t fg_mass_q16(uint32_t mass_g)
{
    const uint32_t g = (mass_g > FG_CONTROL_MASS_MAX_G) ? FG_CONTROL_MASS_MAX_G : mass_g;
    return (g * 8192u + 62u) / 125u;
}

int32_t fg_torque_nm(int32_t torque, uint32_t mass_q16)
{
    const int64_t p = (int64_t)torque * (int64_t)mass_q16; /* |p| < 2^63 */
    const uint64_t u = (uint64_t)p + 32768u;                /* v = p + 2^15, modulo 2^64 */
    int64_t q;
    if (p >= -32768) {
        q = (int64_t)(u >> 16); /* v >= 0 */
    } else {
        q = -(int64_t)((~u) >> 16) - 1; /* v < 0: floor(v / 2^16) = -floor((-v - 1) / 2^16) - 1, ~u = -v - 1 */
    }
    if (q > INT32_MAX) {
        return INT32_MAX;
    }
    if (q < INT32_MIN) {
        return INT32_MIN;
    }
    return (int32_t)q;
}

int16_t fg_sensor_saturate(int32_t q6)
{
    if (q6 > INT16_MAX) {
        return INT16_MAX;
    }
    if (q6 < INT16_MIN) {
        return INT16_MIN;
    }
    return (int16_t)q6;
}
