/*
 * fg_control.h - firmware-shaped fixed-rate torque control loop of forestgen (C99, no malloc,
 * no floats, no 64-bit division). One static controller instance:
 *   SysTick (or any timer) ISR at FG_FEATURES_FS_HZ -> fg_control_tick()
 *   main loop: if (fg_control_pending()) { read sensors; fg_control_poll(raw, &torque_nm); actuate; }
 * Torques are in the model's output Q format (FG_MODEL_OUTPUT_FRAC_BITS fractional bits):
 * N*m/kg (plantar-flexion positive) and N*m for the configured body mass.
 *
 * One step (fg_control_step), in this order (docs/target.md "Torque safety envelope"):
 *   1. features   x = fg_features_step(raw)
 *   2. plausible  every raw channel c: raw in [raw_min, raw_max] (range), |raw - previous| <= rate_max
 *                 (rate, from the second step on), not unchanged for stuck_ticks steps while another
 *                 channel changed within them (stuck). Any fault latches the fallback (cause and
 *                 channel recorded, counted per kind) and drives the command to 0 in this step
 *   3. model      y = the active model (fg_control_set_model) unless the fallback is latched, else
 *                 the image's model (FG_MODEL_PREDICT_SPLIT); b = the base segment's output for the
 *                 same x (one walk). Latched, the safe model runs: y = b (the base segment alone)
 *   4. do-no-harm d = clamp(y, b - delta, b + delta)            (counts delta_clips when d != y)
 *   5. range      c = clamp(d, torque_min, torque_max)          (counts range_clips when y is outside)
 *   6. watchdog   only while an update model runs: if more than fault_limit of the last
 *                 fault_window steps had y outside [torque_min, torque_max], latch the fallback
 *   7. slew       c = clamp(c, prev - slew_max, prev + slew_max)  (counts slew_clips when limited);
 *                 0 instead of c in a step with an implausible sample (step 2)
 *   8. command    prev = c; N*m = fg_torque_nm(c, mass_q16)
 * The command is always inside [torque_min, torque_max], within delta of the base model's output
 * unless the slew limit holds it back, and changes by at most slew_max per step; after
 * fg_control_init it starts from 0 (the envelope must contain 0).
 * The fallback latch is cleared only by fg_control_init (a reset; the firmware restores a persisted
 * latch right after it with fg_control_latch) and fg_control_clear_latch (an explicit clinic reset,
 * verified by the firmware): installing a model (fg_control_set_model) or an envelope never clears it.
 * Extension point: an on-device update task installs its model with fg_control_set_model() from
 * the main loop (between two polls, never from an ISR); the envelope then guards it.
 */
#ifndef FG_CONTROL_H
#define FG_CONTROL_H

#include <stdint.h>
#include "fg_features.h"

#ifdef __cplusplus
extern "C" {
#endif

#define FG_CONTROL_MASS_MIN_G 1000u   /* 1 kg */
#define FG_CONTROL_MASS_MAX_G 500000u /* 500 kg */
#define FG_ENVELOPE_LIMIT_MAX 1073741823 /* |torque_min|, |torque_max|, slew_max <= 2^30 - 1 */
#define FG_ENVELOPE_WINDOW_MAX 32u

/* Why the fallback latched (fg_envelope_stats_t.fallback_cause, bits). */
#define FG_CAUSE_ENVELOPE 1u /* the update model's output left the range too often (watchdog) */
#define FG_CAUSE_RANGE 2u    /* a raw sample outside [raw_min, raw_max] */
#define FG_CAUSE_RATE 4u     /* a raw sample changed by more than rate_max in one step */
#define FG_CAUSE_STUCK 8u    /* a channel unchanged for stuck_ticks steps while another one moved */
#define FG_CAUSE_MASK 15u

/* A predictor: output in Q(FG_MODEL_OUTPUT_FRAC_BITS) N*m/kg for FG_FEATURES_N_FEATURES int16 inputs, and
 * in *base the output of the base model (the image's base segment) for the same inputs: equal to the
 * output when the model holds no update segment. */
typedef int32_t (*fg_control_model_t)(const void *ctx, const int16_t *x, int32_t *base);

/* Torque safety envelope; defaults FG_ENVELOPE_* from fg_features.h (the export's manifest). */
typedef struct {
    int32_t torque_min;    /* N*m/kg, Q(FG_MODEL_OUTPUT_FRAC_BITS); -(2^30 - 1) <= torque_min <= 0 */
    int32_t torque_max;    /* 0 <= torque_max <= 2^30 - 1 */
    int32_t slew_max;      /* largest change of the command per step, 1..2^30 - 1 */
    uint32_t fault_window; /* steps the watchdog looks back, 1..32 */
    uint32_t fault_limit;  /* fall back when MORE than this many of them were out of range, < fault_window */
    int32_t delta;         /* do-no-harm: |command - base model's output| <= delta (before range and slew),
                            * 0..2^30 - 1 (N*m/kg, Q(FG_MODEL_OUTPUT_FRAC_BITS)) */
} fg_envelope_t;

/* Sensor plausibility per raw channel (Q9.6 deg); defaults FG_PLAUSIBILITY_* from fg_features.h. */
typedef struct {
    int16_t raw_min[FG_FEATURES_N_CHANNELS]; /* range: raw_min <= raw <= raw_max */
    int16_t raw_max[FG_FEATURES_N_CHANNELS];
    uint16_t rate_max[FG_FEATURES_N_CHANNELS]; /* rate: |raw - previous raw| <= rate_max per step, >= 1 */
    uint16_t stuck_ticks; /* stuck: unchanged this many steps while another channel changed, >= 2 */
} fg_plausibility_t;

/* Counters since fg_control_init (saturating at UINT32_MAX). */
typedef struct {
    uint32_t steps;          /* control steps run */
    uint32_t range_clips;    /* steps whose model output was outside [torque_min, torque_max] */
    uint32_t slew_clips;     /* steps whose command was limited by slew_max */
    uint32_t window_faults;  /* out-of-range steps of the update model in the last fault_window steps */
    uint32_t fallback;       /* 1 once latched: the safe model (the base segment) runs (fallback_cause) */
    uint32_t fallback_step;  /* steps counted when the fallback latched first (0 if none) */
    int32_t model_output;    /* last raw model output y (before the envelope) */
    uint32_t delta_clips;    /* steps whose output was moved back to within delta of the base model's */
    uint32_t range_faults;   /* steps with a raw sample outside [raw_min, raw_max] */
    uint32_t rate_faults;    /* steps with a raw sample that changed by more than rate_max */
    uint32_t stuck_faults;   /* steps with a stuck channel */
    uint32_t fallback_cause; /* FG_CAUSE_* bits of everything that latched (or was restored) */
    uint32_t fault_channels; /* bit c: raw channel c was implausible in some step */
    uint32_t implausible;    /* 1: the last step's sample was implausible (its command was driven to 0) */
    int32_t base_output;     /* last output of the base model b (the do-no-harm reference) */
} fg_envelope_stats_t;

/* Reset the controller (features, counters, command 0, base model, default envelope); body mass in
 * grams. Returns 0, or -1 (and changes nothing) if outside 1..500 kg. */
int32_t fg_control_init(uint32_t body_mass_g);

/* Replace the envelope; returns 0, or -1 (and keeps the old one) if env is NULL or out of its ranges. */
int32_t fg_control_set_envelope(const fg_envelope_t *env);
void fg_control_envelope(fg_envelope_t *out);

/* Use the plausibility limits *pl from the next step (pl must stay valid, e.g. a static const; not
 * copied: the loop reads them every step); returns 0, or -1 (and keeps the old ones) if pl is NULL or
 * out of its ranges (raw_min <= raw_max, rate_max >= 1, stuck_ticks >= 2). fg_control_init selects the
 * defaults FG_PLAUSIBILITY_*. */
int32_t fg_control_set_plausibility(const fg_plausibility_t *pl);
const fg_plausibility_t *fg_control_plausibility(void);

/* Run predict(ctx, x) as the active (update) model from the next step and clear the watchdog window
 * (not the fallback latch); predict == NULL selects the image's model. */
void fg_control_set_model(fg_control_model_t predict, const void *ctx);

/* Latch the fallback with the given FG_CAUSE_* bits (the firmware restores a persisted latch at boot). */
void fg_control_latch(uint32_t cause);

/* Clear the fallback latch: only after the clinic's verified reset (the firmware's persistent record). */
void fg_control_clear_latch(void);

void fg_control_stats(fg_envelope_stats_t *out);

/* One control step on one raw sample per channel (Q9.6 deg); returns the command in N*m/kg. */
int32_t fg_control_step(const int16_t *raw);

/* Timer ISR: one sample period has elapsed. */
void fg_control_tick(void);

/* Number of ticks not yet served. */
uint32_t fg_control_pending(void);

/* Serve pending ticks with one step (a late loop drops extra ticks and counts an overrun).
 * Returns the number of steps run (0 or 1); writes the command in N*m to *torque_nm when it ran. */
uint32_t fg_control_poll(const int16_t *raw, int32_t *torque_nm);

/* The next command slews from zero (the motor was off: the envelope's previous command becomes 0). */
void fg_control_zero_command(void);

int32_t fg_control_torque(void);          /* last command in N*m/kg, Q(FG_MODEL_OUTPUT_FRAC_BITS) */
int32_t fg_control_torque_nm(void);       /* last command in N*m, Q(FG_MODEL_OUTPUT_FRAC_BITS) */
uint32_t fg_control_overruns(void);       /* ticks dropped because the loop was late */
void fg_control_features(int16_t *out);   /* last feature vector (FG_FEATURES_N_FEATURES int16) */

/* Body mass in kg as Q16: round(mass_g * 65536 / 1000) = floor((mass_g * 8192 + 62) / 125), exact in
 * uint32 for mass_g <= 524287 (125 is odd: no ties). */
uint32_t fg_mass_q16(uint32_t mass_g);

/* N*m from N*m/kg (same Q format): floor((torque * mass_q16 + 2^15) / 2^16) (round half up),
 * saturated to int32. One 32x32->64 multiply and shifts, no division. */
int32_t fg_torque_nm(int32_t torque, uint32_t mass_q16);

/* Clamp a wider sensor reading (Q9.6 deg in int32) to the int16 input range. */
int16_t fg_sensor_saturate(int32_t q6);

#ifdef __cplusplus
}
#endif

#endif /* FG_CONTROL_H */
