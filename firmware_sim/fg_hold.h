/*
 * fg_hold.h - the standstill hold of the clinic's update path: the tick holds the motor command at zero
 * while the background loop erases flash the tick reads (docs/target.md "The clinic update path", fg_ab.h
 * "Flash banks"). C99, no malloc; one fg_hold_t shared by the tick (SysTick ISR) and the background loop.
 *
 *   background  fg_hold_request(h, 1)   an erase would stall the tick (fg_ab_* returned FG_ERR_BANK)
 *               h->ack != 0             the tick holds: the erase may run (fg_flash_t.tick_hold = &h->ack)
 *               fg_hold_request(h, 0)   the erases are done
 *   tick        fg_hold_output(h, raw, n, cmd)   the last stage before the motor driver, every step
 *
 * The tick grants the hold only at a standstill it measures itself: every raw sensor channel within
 * still_q6 of where it was still_ticks steps ago and since (a move restarts the count). Requested and
 * still, the output goes down to 0 by at most step per tick from the last output, then the tick sets ack
 * and returns 0 until the request drops, whatever the user does meanwhile. A request while the user moves
 * passes the command through (no zero-torque step for a user who walks). After the release the output
 * ramps from 0 by at most step per tick until it meets cmd (the envelope's slew limit did not see the
 * hold), then passes cmd through. Without a request the stage is the identity.
 */
#ifndef FG_HOLD_H
#define FG_HOLD_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FG_HOLD_MAX_CHANNELS 8u

typedef struct {
    volatile uint32_t request; /* background: 1 = hold the motor command at zero */
    volatile uint32_t ack;     /* tick: 1 = held at zero at a standstill, until request drops */
    uint32_t still;            /* tick: consecutive steps within still_q6 of ref on every channel */
    uint32_t still_ticks;      /* the standstill the grant needs (steps) */
    int32_t still_q6;          /* largest excursion of a channel at a standstill (Q9.6 deg) */
    int32_t step;              /* into and out of the hold the output moves by at most this per tick, >= 1 */
    int32_t out_last;          /* tick: the last output */
    uint32_t ramping;          /* tick: 1 while the output returns from the hold */
    uint32_t held;             /* tick: steps that returned 0 with ack set */
    int16_t ref[FG_HOLD_MAX_CHANNELS];
} fg_hold_t;

/* from moved towards to by at most step (>= 1; |from|, |to| < 2^31 - step): the ramp into and out of a hold
 * (here and fg_pers_output). */
static inline int32_t fg_hold_slew(int32_t from, int32_t to, int32_t step)
{
    int32_t out = to;
    if (to > from + step) {
        out = from + step;
    } else if (to < from - step) {
        out = from - step;
    } else {
        /* within one step: there */
    }
    return out;
}

/* still_ticks >= 1, still_q6 >= 0, 1 <= step <= 2^30: 0, else -1 (h unchanged). */
int32_t fg_hold_init(fg_hold_t *h, uint32_t still_ticks, int32_t still_q6, int32_t step);

/* Background side: ask for the hold (on = 1) or release it (0). */
void fg_hold_request(fg_hold_t *h, uint32_t on);

/* Tick side: the command to send to the motor for this step's sample raw[0..n) (n <= FG_HOLD_MAX_CHANNELS)
 * and the envelope's command cmd (|cmd| <= 2^30). */
int32_t fg_hold_output(fg_hold_t *h, const int16_t *raw, uint32_t n, int32_t cmd);

#ifdef __cplusplus
}
#endif

#endif /* FG_HOLD_H */
