/* fg_control.c - fixed-rate torque control loop (see fg_control.h). */
#include "fg_control.h"

static fg_features_t fg_ctl_features;
static int16_t fg_ctl_x[FG_FEATURES_N_FEATURES];
static int32_t fg_ctl_torque;    /* N*m/kg */
static int32_t fg_ctl_torque_nm; /* N*m */
static uint32_t fg_ctl_mass_g = 70000u;
static uint32_t fg_ctl_overruns;
static volatile uint32_t fg_ctl_ticks; /* written only by the timer ISR */
static uint32_t fg_ctl_served;         /* written only by the loop */

/* floor(n / d) for d > 0 (C '/' truncates toward zero). */
static int64_t fg_div_floor(int64_t n, int64_t d)
{
    int64_t q = n / d;
    if ((n % d != 0) && (n < 0)) {
        q -= 1;
    }
    return q;
}

int32_t fg_control_init(uint32_t body_mass_g)
{
    if (body_mass_g < FG_CONTROL_MASS_MIN_G || body_mass_g > FG_CONTROL_MASS_MAX_G) {
        return -1;
    }
    fg_ctl_mass_g = body_mass_g;
    fg_features_init(&fg_ctl_features);
    fg_ctl_torque = 0;
    fg_ctl_torque_nm = 0;
    fg_ctl_overruns = 0u;
    fg_ctl_served = fg_ctl_ticks;
    return 0;
}

int32_t fg_control_step(const int16_t *raw)
{
    int32_t torque;
    fg_features_step(&fg_ctl_features, raw, fg_ctl_x);
    torque = FG_MODEL_PREDICT(fg_ctl_x);
    /* N*m = N*m/kg * mass_g / 1000, round half up; |torque| < 2^31 / 2 and mass <= 5e5 keep int64 exact */
    fg_ctl_torque = torque;
    fg_ctl_torque_nm = (int32_t)fg_div_floor(2 * (int64_t)torque * (int64_t)fg_ctl_mass_g + 1000, 2000);
    return torque;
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
