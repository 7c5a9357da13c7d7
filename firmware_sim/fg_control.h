/*
 * fg_control.h - firmware-shaped fixed-rate torque control loop of forestgen (C99, no malloc,
 * no floats). One static controller instance:
 *   SysTick (or any timer) ISR at FG_FEATURES_FS_HZ -> fg_control_tick()
 *   main loop: if (fg_control_pending()) { read sensors; fg_control_poll(raw, &torque_nm); actuate; }
 * Torques are in the model's output Q format (FG_MODEL_OUTPUT_FRAC_BITS fractional bits):
 * N*m/kg (plantar-flexion positive) and N*m for the configured body mass.
 */
#ifndef FG_CONTROL_H
#define FG_CONTROL_H

#include <stdint.h>
#include "fg_features.h"

#define FG_CONTROL_MASS_MIN_G 1000u   /* 1 kg */
#define FG_CONTROL_MASS_MAX_G 500000u /* 500 kg */

/* Reset the controller; body mass in grams. Returns 0, or -1 (and keeps the old mass) if outside 1..500 kg. */
int32_t fg_control_init(uint32_t body_mass_g);

/* One control step on one raw sample per channel (Q9.6 deg); returns the torque in N*m/kg. */
int32_t fg_control_step(const int16_t *raw);

/* Timer ISR: one sample period has elapsed. */
void fg_control_tick(void);

/* Number of ticks not yet served. */
uint32_t fg_control_pending(void);

/* Serve pending ticks with one step (a late loop drops extra ticks and counts an overrun).
 * Returns the number of steps run (0 or 1); writes the torque in N*m to *torque_nm when it ran. */
uint32_t fg_control_poll(const int16_t *raw, int32_t *torque_nm);

int32_t fg_control_torque(void);          /* last torque in N*m/kg, Q(FG_MODEL_OUTPUT_FRAC_BITS) */
int32_t fg_control_torque_nm(void);       /* last torque in N*m, Q(FG_MODEL_OUTPUT_FRAC_BITS) */
uint32_t fg_control_overruns(void);       /* ticks dropped because the loop was late */
void fg_control_features(int16_t *out);   /* last feature vector (FG_FEATURES_N_FEATURES int16) */

/* Clamp a wider sensor reading (Q9.6 deg in int32) to the int16 input range. */
int16_t fg_sensor_saturate(int32_t q6);

#endif /* FG_CONTROL_H */
