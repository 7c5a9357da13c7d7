/* fg_hold.c - the standstill hold of the clinic's update path (see fg_hold.h). */
#include <stddef.h>
#include <stdint.h>

#include "fg_hold.h"

int32_t fg_hold_init(fg_hold_t *h, uint32_t still_ticks, int32_t still_q6, int32_t step)
{
    uint32_t c;
    if (h == NULL || still_ticks == 0u || still_q6 < 0 || step < 1 || step > (int32_t)1073741824) {
        return -1;
    }
    h->request = 0u;
    h->ack = 0u;
    h->still = 0u;
    h->still_ticks = still_ticks;
    h->still_q6 = still_q6;
    h->step = step;
    h->out_last = 0;
    h->ramping = 0u;
    h->held = 0u;
    for (c = 0u; c < FG_HOLD_MAX_CHANNELS; ++c) {
        h->ref[c] = 0;
    }
    return 0;
}

void fg_hold_request(fg_hold_t *h, uint32_t on)
{
    h->request = (on != 0u) ? (uint32_t)1u : (uint32_t)0u;
}

/* The standstill: every channel within still_q6 of ref for still_ticks steps (a move re-anchors ref). */
static uint32_t fg__hold_still(fg_hold_t *h, const int16_t *raw, uint32_t n)
{
    uint32_t c, moved = 0u;
    for (c = 0u; c < n && c < FG_HOLD_MAX_CHANNELS; ++c) {
        const int32_t d = (int32_t)raw[c] - (int32_t)h->ref[c];
        if (d > h->still_q6 || d < -h->still_q6) {
            moved = 1u;
        }
    }
    if (moved != 0u) {
        for (c = 0u; c < n && c < FG_HOLD_MAX_CHANNELS; ++c) {
            h->ref[c] = raw[c];
        }
        h->still = 0u;
    } else if (h->still < h->still_ticks) {
        h->still += 1u;
    } else {
        /* still, long enough */
    }
    return (h->still >= h->still_ticks) ? (uint32_t)1u : (uint32_t)0u;
}

int32_t fg_hold_output(fg_hold_t *h, const int16_t *raw, uint32_t n, int32_t cmd)
{
    const int32_t step = h->step;
    const uint32_t still = fg__hold_still(h, raw, n);
    int32_t out = cmd;
    if (h->request != 0u) {
        if (h->ack == 0u && still != 0u && (h->out_last > step || h->out_last < -step)) {
            h->out_last = (h->out_last > 0) ? h->out_last - step : h->out_last + step; /* down towards 0 */
            return h->out_last;
        }
        if (h->ack != 0u || still != 0u) {
            h->ack = 1u; /* at zero, at a standstill: held until the background releases it */
            h->held += 1u;
            h->ramping = 1u;
            h->out_last = 0;
            return 0;
        }
        /* moving: the request waits for a standstill, the command passes */
    } else {
        h->ack = 0u;
    }
    if (h->ramping != 0u) { /* back from the hold: at most step per tick towards cmd */
        out = fg_hold_slew(h->out_last, cmd, step);
        h->ramping = (out == cmd) ? (uint32_t)0u : (uint32_t)1u; /* caught up */
    }
    h->out_last = out;
    return out;
}
