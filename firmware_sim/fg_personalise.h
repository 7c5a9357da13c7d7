/*
 * fg_personalise.h - the device personalises itself (docs/personalise.md). C99, integer only, no
 * malloc, no recursion, static buffers sized by macros.
 *
 * Two halves with one hand-over (a single-producer / single-consumer pair of cycle buffers):
 *   fg_pers_sample(p, x)   every control tick, with the feature vector the loop computed (tick side:
 *                          bounded, a few dozen instructions): decimation, heel-strike detector,
 *                          one cycle buffered, a finished cycle handed to the task side;
 *   fg_pers_step(p, fb)    in the background (thread mode / idle loop; never in the tick): one
 *                          finished cycle -> duration, feature-range, torque (rig) and base-fit gates
 *                          (rejections counted per reason), resample to FG_PERS_ROWS rows, target = the
 *                          normative torque of the cycle's speed band (flash table) or, on a rig
 *                          (rig_torque, target_measured), the cycle's measured torque, fg_fit_segment,
 *                          self-tests, a device-local blob (sig_kind 2, MAC'd with the board key of
 *                          the unit's provisioning record, band in byte 47) staged straight into the inactive A/B slot (the fit
 *                          streams FG_PERS_CHUNK_WORDS node words at a time: no RAM image), validated
 *                          there by the loader and run as a TRIAL (the image: the new segment, then
 *                          the running clinic segments and local segment of the other band, re-sealed); the
 *                          following cycles of that band confirm it after confirm_cycles good ones
 *                          (judged as the loop runs it, within delta of the base segment's output:
 *                          its error at most worse_pct % above the base's - 0 by default - on the
 *                          cycle's measured torque with rig_torque, else on the normative target, its
 *                          bound held - at most bound_pct % of the rows needed the delta clamp - and the
 *                          control loop did not fall back; a cycle of another band ends the trial),
 *                          else it is rolled back (fg_ab_boot: the boot rule, without a reset). With
 *                          confirm_mode clinic the judged trial waits for the clinic's signed
 *                          confirmation (fg_pers_clinic_confirm). While the loop's fallback is
 *                          latched the task neither fits nor installs (a running trial is rolled back).
 * forestgen.device.personalise is the Python specification: same events, same node words, same blob bytes.
 */
#ifndef FG_PERSONALISE_H
#define FG_PERSONALISE_H

#include <stdint.h>

#include "fg_ab.h"
#include "fg_latch.h"

#ifndef FG_PERS_MAX_FEATURES
#define FG_PERS_MAX_FEATURES 4u /* features buffered per sample */
#endif
#define FG_PERS_ROWS 200u  /* one cycle resampled */
/* The fitter's static work buffers sized for the task (FG_FIT_WORK_BYTES: 9 000 B at 4 features, 200 rows). */
#ifndef FG_FIT_MAX_FEATURES
#define FG_FIT_MAX_FEATURES FG_PERS_MAX_FEATURES
#endif
#ifndef FG_FIT_MAX_ROWS
#define FG_FIT_MAX_ROWS FG_PERS_ROWS
#endif
#include "fg_fit.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifndef FG_PERS_MAX_SAMPLES
#define FG_PERS_MAX_SAMPLES 256u /* kept samples per cycle buffer (two buffers) */
#endif
#ifndef FG_PERS_MAX_TREES
#define FG_PERS_MAX_TREES 128u /* trees of one fitted segment (roots: 4 bytes each) */
#endif
#ifndef FG_PERS_CHUNK_WORDS
/* Node words fitted at once (RAM, 4 bytes each) and streamed to the slot: at least one tree of
 * FG_PERS_ROWS rows (2 * 200 - 1); depth-10 trees: 5 per chunk, depth 6 (<= 127 nodes): 16. */
#define FG_PERS_CHUNK_WORDS 2048u
#endif
#define FG_PERS_N_TESTS 8u /* self-test vectors per blob: rows 0, 25, ..., 175 of the fitted cycle */
#if FG_PERS_CHUNK_WORDS < 2u * FG_PERS_ROWS - 1u
#error "FG_PERS_CHUNK_WORDS must hold one tree: at least 2 * FG_PERS_ROWS - 1"
#endif
#if FG_PERS_MAX_TREES < 1 || FG_PERS_MAX_TREES > 65535
#error "FG_PERS_MAX_TREES must be in 1..65535"
#endif
#if FG_PERS_MAX_FEATURES < 1 || FG_PERS_MAX_FEATURES > FG_FIT_MAX_FEATURES
#error "FG_PERS_MAX_FEATURES must be in 1..FG_FIT_MAX_FEATURES"
#endif
#if FG_PERS_MAX_SAMPLES < 2 || FG_PERS_MAX_SAMPLES > 65535
#error "FG_PERS_MAX_SAMPLES must be in 2..65535"
#endif

/* Why a cycle was not used (fg_pers_t.rejected[reason]). */
#define FG_PERS_REJ_SHORT 0u /* fewer than min_samples kept samples */
#define FG_PERS_REJ_LONG 1u  /* more than max_samples (the buffer stopped) */
#define FG_PERS_REJ_RANGE 2u /* a feature left [feat_min, feat_max] or moved less than span_min */
#define FG_PERS_REJ_FIT 3u   /* base model's R^2 on the normative target below r2_min */
#define FG_PERS_REJ_BUSY 4u  /* the task had not taken the previous cycle yet */
#define FG_PERS_REJ_TORQUE 5u /* rig_torque: a tick without a valid torque (outside [tau_min, tau_max],
                               * fg_pers_sample's "none") or the torque moved less than tau_span_min */
#define FG_PERS_N_REASONS 6u

/* What fg_pers_step did. */
#define FG_PERS_EV_NONE 0       /* no finished cycle waiting */
/* Security counter = release << 16 | local (docs/blob-format.md): a local fit takes floor + 1 only
 * while the low half has room, so it never reaches the clinic's next release number. */
#define FG_PERS_COUNTER_LOCAL_MASK 0xFFFFu

#define FG_PERS_EV_REJECTED 1   /* a gate refused the cycle (reason in last_reason) */
#define FG_PERS_EV_SKIPPED 2    /* the active model already fits (R^2 >= r2_skip) */
#define FG_PERS_EV_INSTALLED 3  /* a segment was fitted and runs as a trial */
#define FG_PERS_EV_FAILED 4     /* fit or install refused (status in last_status) */
#define FG_PERS_EV_GOOD 5       /* a trial cycle was good (not yet enough to confirm) */
#define FG_PERS_EV_CONFIRMED 6  /* the trial was confirmed */
#define FG_PERS_EV_ROLLED_BACK 7 /* the trial was worse than the base or the envelope fell back */
#define FG_PERS_EV_OTHER_BAND 8 /* a cycle of another band ended the trial (rolled back, counted) */
#define FG_PERS_EV_DEFERRED 9   /* the flash bank rule refused the install (FG_ERR_BANK, nothing erased):
                                 * the gated cycle is kept pending until the safe window (still_samples) */
#define FG_PERS_EV_LATCHED 10   /* the loop's fallback is latched: the cycle was not used (or a pending
                                 * install dropped); nothing is fitted or installed until a clinic reset */
#define FG_PERS_EV_AWAITING 11  /* confirm_mode clinic: the trial passed the judge and waits for the
                                 * clinic's signed confirmation (fg_pers_clinic_confirm) */
#define FG_PERS_CONFIRM_DEVICE 0u
#define FG_PERS_CONFIRM_CLINIC 1u
#define FG_PERS_DELTA_MAX 1073741823 /* the do-no-harm bound's range (fg_control.h FG_ENVELOPE_LIMIT_MAX) */

typedef struct {
    uint16_t n_features;     /* columns of x (the model's inputs), 1..FG_PERS_MAX_FEATURES */
    uint16_t hs_feature;     /* heel-strike signal: x[hs_feature] (e.g. shank angular velocity) */
    int16_t hs_arm;          /* the detector arms when the signal is > hs_arm (swing) ...        */
    int16_t hs_fire;         /* ... and fires (heel strike) at the first kept sample <= hs_fire */
    uint16_t decimate;       /* keep one of every `decimate` ticks (>= 1) */
    uint16_t min_samples;    /* duration gate, in kept samples, both heel strikes included (>= 2) */
    uint16_t max_samples;    /* <= FG_PERS_MAX_SAMPLES */
    uint16_t fast_below;     /* band: FAST if kept samples - 1 < fast_below, else COMFORTABLE */
    uint16_t confirm_cycles; /* good trial cycles to confirm (>= 1) */
    uint16_t weight;         /* weight of a fitted segment (>= 1) */
    uint16_t speed_aware;    /* 1: the loop runs base + the segments of the current band */
    uint16_t worse_pct;      /* a trial cycle is good if SSE_trial * 100 <= SSE_base * (100 + worse_pct) (default 0) */
    uint16_t rig_torque;     /* 1: the rig measures torque (fg_pers_sample_rig), buffered beside x, gated,
                              * resampled like x; the trial is judged on it (held out: later cycles) */
    uint16_t target_measured; /* 1 (needs rig_torque): fit to the cycle's measured torque, 0: the normative table */
    int16_t tau_min;         /* rig_torque: a torque sample is valid in [tau_min, tau_max] (leaf Q format) */
    int16_t tau_max;
    uint16_t tau_span_min;   /* rig_torque: max - min of the cycle's torque >= this (stuck channel) */
    int32_t r2_min_q15;      /* base-fit gate: R^2 >= r2_min_q15 / 32768 (-32768..32768) */
    int32_t r2_skip_q15;     /* no update when the active model's R^2 >= this (> 32768: never) */
    int16_t feat_min[FG_PERS_MAX_FEATURES]; /* every kept sample inside [feat_min, feat_max] */
    int16_t feat_max[FG_PERS_MAX_FEATURES];
    uint16_t span_min[FG_PERS_MAX_FEATURES]; /* max - min over the cycle >= span_min (stuck sensor) */
    uint32_t seed;           /* fit seed of the k-th fit: seed + k */
    fg_fit_config_t fit;     /* n_trees <= FG_PERS_MAX_TREES, n_features = n_features, first_tree = 0 */
    /* Deferred install (a single-bank part, docs/personalise.md "Single-bank parts"): 0 = off (a refused
     * install fails). Else an install the bank rule refuses is kept pending and run only in the safe
     * window: the user has stood still for still_samples consecutive kept samples (|x[hs_feature]| <=
     * still_vel) and, with window_request, the application asks for it (fg_pers_request_install); the
     * tick then holds the motor command at zero (fg_pers_output) until the install has ended. */
    uint16_t still_samples;
    int16_t still_vel;       /* >= 0, the heel-strike signal's Q format (e.g. 20 deg/s) */
    uint16_t window_request; /* 1: the window also needs fg_pers_request_install(p, 1) */
    uint16_t release_step;   /* into and out of the hold the output moves by at most this per tick (leaf
                              * Q format; >= 1 with a deferred install): down to 0 before the hold is
                              * acknowledged, back up to the command after it (fg_pers_output sits after
                              * the torque envelope, whose slew limit does not see the hold) */
    int32_t delta;           /* the loop's do-no-harm bound (fg_envelope_t.delta, leaf Q format): the judge
                              * scores the trial as the loop runs it, clamp(y, b - delta, b + delta) */
    uint16_t bound_pct;      /* its bound held: at most this % of a judged cycle's rows needed the clamp */
    uint16_t confirm_mode;   /* FG_PERS_CONFIRM_DEVICE, or _CLINIC: the clinic's signed confirmation */
} fg_pers_config_t;

typedef struct {
    const fg_pers_config_t *cfg;
    fg_ab_t *ab;
    const int16_t *normative; /* [2][FG_PERS_ROWS]: comfortable, fast (leaf Q format) */
    /* tick side */
    int16_t buf[2][FG_PERS_MAX_SAMPLES][FG_PERS_MAX_FEATURES];
    uint32_t phase;     /* decimation counter */
    uint32_t armed;     /* detector armed by a swing */
    uint32_t recording; /* 1 after the first heel strike */
    volatile uint32_t fill; /* which buffer the tick side fills (read by the task after ready) */
    uint32_t count;     /* samples in it */
    uint32_t overflow;  /* 1: more than max_samples */
    uint32_t swings;    /* swings in the cycle being filled: rises above hs_arm from below hs_arm / 2 (a
                         * cycle of two is two strides merged by a missed heel strike: rejected LONG) */
    uint32_t in_swing;  /* 1 while above hs_arm since the last fall below hs_arm / 2 */
    volatile uint32_t ready;       /* 1: buf[1 - fill] holds a finished cycle for the task */
    volatile uint32_t ready_count; /* its samples (0 with ready_long) */
    volatile uint32_t ready_long;
    int16_t tbuf[2][FG_PERS_MAX_SAMPLES]; /* rig_torque: the torque beside buf (saturated to [tau_min, tau_max]) */
    uint32_t tbad;                        /* rig_torque: 1 once a sample of the cycle being filled was invalid */
    volatile uint32_t ready_tbad;         /* ... of the handed-over cycle */
    /* task side */
    int16_t X[FG_PERS_ROWS * FG_PERS_MAX_FEATURES]; /* the resampled cycle, row-major ROWS x n_features */
    int32_t pred[FG_PERS_ROWS];
    int16_t tq[FG_PERS_ROWS]; /* rig_torque: the cycle's measured torque resampled (fg_pers_resample's rule) */
    uint32_t roots[FG_PERS_MAX_TREES];
    uint32_t chunk[FG_PERS_CHUNK_WORDS]; /* node words of the trees being fitted, then streamed */
    uint32_t hdr[FG_BLOB_HEADER_SIZE / 4u]; /* the header of the blob being staged */
    uint32_t chunk_trees; /* trees per chunk (fg_pers_init: FG_PERS_CHUNK_WORDS / nodes per tree) */
    fg_ab_stage_t stage;  /* the image streamed into the inactive slot */
    uint32_t n_image;     /* blobs of the image being staged (its n_blobs) */
    uint8_t link[FG_BLOB_LINK_SIZE]; /* the last staged blob's MAC, first half: the next one's prev_sig */
    fg_ab_view_t base_view, views[2];
    volatile uint32_t view; /* views[view] is the one the loop runs (fg_pers_model): written last, one store */
    uint32_t band;       /* band of the last used cycle (FG_BAND_*; 0 before the first) */
    uint32_t trial_band; /* band of the running trial */
    uint32_t good;       /* good cycles of the running trial */
    /* counters */
    uint32_t cycles, rejected[FG_PERS_N_REASONS], skipped, fitted, installed, confirmed, rolled_back, failed;
    uint32_t last_reason;
    fg_status_t last_status;
    uint32_t last_len;   /* bytes of the last image staged */
    int64_t last_sse_base, last_sse_active; /* of the last cycle that reached the fit gate */
    /* deferred install (still_samples != 0) */
    volatile uint32_t still;    /* tick side: consecutive kept samples with |x[hs_feature]| <= still_vel */
    volatile uint32_t request;  /* the application's fg_pers_request_install */
    volatile uint32_t hold;     /* task: 1 = hold the motor command at zero (the window is open) */
    volatile uint32_t hold_ack; /* tick (fg_pers_output): 1 = held at zero in an open window; the A/B
                                 * layer lets an erase of the tick's bank run only then (fg_flash_t.tick_hold) */
    uint32_t pending;           /* 1: a gated cycle (X, tq, band) waits for the window */
    const int16_t *pending_target; /* its fit target (the band's normative table or tq) */
    uint32_t deferred;          /* installs deferred */
    uint32_t held_ticks;        /* ticks fg_pers_output held at zero */
    uint32_t ramping;           /* tick side: 1 while the command returns from the hold (release_step) */
    int32_t out_last;           /* tick side: the last command fg_pers_output returned */
    uint32_t awaiting;          /* confirm_mode clinic: 1 = the trial passed the judge, awaits the clinic */
    uint32_t latched;           /* cycles not used (and pending installs dropped) because the loop is latched */
    uint32_t last_beyond;       /* rows of the last judged cycle that needed the delta clamp */
} fg_pers_t;

/* Bind the task to a booted A/B device, its configuration and the normative table; FG_OK,
 * FG_ERR_PROVISION (the A/B layer's fg_abi_t has no device id or board key: the unit has no valid
 * provisioning record, so it never fits or seals), FG_ERR_STATE (invalid configuration - among others a
 * deferred install without release_step >= 1 or without the application's consent, window_request = 1:
 * the motor is held at zero; also when 4 n_trees + the self-test inputs' bytes are fewer than the flash
 * program unit: the segment's words must reach flash before its self-tests) or FG_ERR_NULL. A fit is
 * refused (FG_PERS_EV_FAILED, FG_ERR_ROLLBACK) while the running image's counter is below the A/B floor (a
 * fallback) or the release's local counters are used up; a carried segment's signature or MAC is checked
 * again in the slot before it is re-sealed. */
fg_status_t fg_pers_init(fg_pers_t *p, const fg_pers_config_t *cfg, fg_ab_t *ab, const int16_t *normative);

/* Tick side: one feature vector (cfg->n_features int16); with rig_torque the tick has no torque
 * (FG_PERS_TAU_NONE: the cycle is rejected, FG_PERS_REJ_TORQUE). */
void fg_pers_sample(fg_pers_t *p, const int16_t *x);

/* Tick side on a rig: x and the measured torque tau in the leaf Q format, before any saturation
 * (int32: a value outside [tau_min, tau_max] marks the cycle invalid and is buffered saturated). */
#define FG_PERS_TAU_NONE INT32_MIN
void fg_pers_sample_rig(fg_pers_t *p, const int16_t *x, int32_t tau);

/* Task side: process at most one finished cycle; envelope_fallback = the control loop's latched
 * fallback flag (fg_envelope_stats_t.fallback: the envelope or a sensor, also restored from the
 * persistent latch). Latched, a running trial is rolled back and no cycle is fitted. Returns FG_PERS_EV_*. */
uint32_t fg_pers_step(fg_pers_t *p, uint32_t envelope_fallback);

/* The clinic's signed confirmation of a trial awaiting it (confirm_mode clinic): fg_clinic_confirm
 * (fg_latch.h: sig over {FG_CLINIC_CONFIRM_TRIAL, the trial image's security counter, its image CRC},
 * refused while latched). FG_OK (confirmed), FG_ERR_STATE when no trial awaits, or the refusal.
 * Background context only (it appends a record). */
fg_status_t fg_pers_clinic_confirm(fg_pers_t *p, const fg_latch_t *latch, const uint8_t sig[FG_CLINIC_SIG_SIZE]);

/* The model the loop runs now: base + the active segments (of the current band when speed_aware).
 * fg_pers_step rebuilds the view the loop does not use and then publishes it with one aligned 32-bit
 * store, so the tick may read it at any time, also from an interrupt that preempts the task:
 * fg_control_set_model(fg_pers_predict, p) once, and the control loop's torque envelope guards every
 * model the task installs (a trial included). */
const fg_ab_view_t *fg_pers_model(const fg_pers_t *p);

/* Output of fg_pers_model(p) for x and, from the same walk, the base segment's in *base (an
 * fg_control_model_t with ctx = the task: the loop clamps the output to *base +- delta). */
int32_t fg_pers_predict(const void *p, const int16_t *x, int32_t *base);

/* Tick side, the last stage before the motor driver: the command cmd (after the torque envelope), or
 * 0 while the task holds the output for a deferred install: from the first tick that finds the hold
 * requested and the window open (it sets hold_ack; the A/B layer erases the tick's bank only after
 * that) until the task releases it; then it returns towards cmd by at most cfg->release_step per tick.
 * A hold requested while the window has closed again passes cmd. */
int32_t fg_pers_output(fg_pers_t *p, int32_t cmd);

/* The application's consent to the install window (cfg->window_request): 1 = may open, 0 = not. */
void fg_pers_request_install(fg_pers_t *p, uint32_t on);

/* Resample m >= 2 rows of n_features int16 (row stride in_stride) to FG_PERS_ROWS rows (stride n_features):
 * row j sits at u = j (m - 1) / (ROWS - 1), i = floor(u), r = j (m - 1) mod (ROWS - 1);
 * out = floor((2 (x[i] (ROWS-1-r) + x[i+1] r) + ROWS-1) / (2 (ROWS-1))) (linear, rounded half up). */
void fg_pers_resample(const int16_t *in, uint32_t in_stride, uint32_t m, uint32_t n_features, int16_t *out);

/* 1 if R^2 of pred against target (FG_PERS_ROWS values) >= r2_q15 / 32768, exactly:
 * n SSE 2^15 <= (2^15 - r2) (n S2 - S1^2) in uint64 (0 when the target is constant). */
uint32_t fg_pers_r2_at_least(const int32_t *pred, const int16_t *target, int32_t r2_q15, int64_t *sse);

#ifdef __cplusplus
}
#endif

#endif /* FG_PERSONALISE_H */
