/* fg_update.c - the clinic's update path in the control firmware (see fg_update.h). */
#include <stddef.h>
#include <stdint.h>

#include "fg_control.h"
#include "fg_hold.h"
#include "fg_update.h"

#if (FG_UPDATE_RING & (FG_UPDATE_RING - 1u)) != 0u
#error "FG_UPDATE_RING must be a power of two"
#endif

#define FG_UPD_HEAD 4u /* type, len (2), and the sync before them */

static uint8_t fg_upd_ring[FG_UPDATE_RING];
static volatile uint32_t fg_upd_head; /* written by the receive interrupt only */
static uint32_t fg_upd_tail;          /* written by the loop only */

static fg_flash_t *fg_upd_flash;
static const fg_ab_map_t *fg_upd_map;
static const fg_abi_t *fg_upd_abi;
static const fg_segment_t *fg_upd_base; /* the exported model's segments, base first */
static uint32_t fg_upd_n_base;
static fg_ab_t fg_upd_ab;
static fg_ab_stage_t fg_upd_stage;
static fg_ab_verify_t fg_upd_verify; /* the staged image's check, one slice per poll */
static fg_ab_view_t fg_upd_views[2];
static const fg_ab_view_t *volatile fg_upd_published; /* the tick's view: one aligned word */
static uint32_t fg_upd_back;                          /* the buffer the tick is not reading */
static fg_update_status_t fg_upd_status;
static fg_hold_t *fg_upd_hold;  /* the tick's standstill hold (NULL: none, a refused erase refuses the frame) */
static uint32_t fg_upd_pending; /* 1: the frame in fg_upd_payload waits for the hold (BEGIN or CONFIRM) */
static uint32_t fg_upd_pending_since; /* control steps when it began to wait */

/* The frame being received. */
static uint32_t fg_upd_phase; /* 0 sync, 1 type, 2 len lo, 3 len hi, 4 payload, 5..8 CRC */
static uint8_t fg_upd_type;
static uint32_t fg_upd_len, fg_upd_got, fg_upd_crc_rx;
static uint8_t fg_upd_payload[FG_UPDATE_MAX_PAYLOAD];

void fg_update_rx_byte(uint8_t b)
{
    const uint32_t head = fg_upd_head;
    if (head - fg_upd_tail >= FG_UPDATE_RING) {
        fg_upd_status.overruns += 1u; /* full: the byte is lost, its frame fails its CRC and is resent */
    } else {
        fg_upd_ring[head & (FG_UPDATE_RING - 1u)] = b;
        fg_upd_head = head + 1u;
    }
}

int32_t fg_update_predict(const void *ctx, const int16_t *x, int32_t *base)
{
    const fg_ab_view_t *v = fg_upd_published; /* read once: the whole step walks one view */
    (void)ctx;
    return fg_forest_predict_split(v->segs, v->n_segs, v->total_weight, x, base);
}

/* Build the A/B layer's model in the back buffer and hand it to the tick. */
static void fg__upd_publish(void)
{
    fg_ab_view_t *v = &fg_upd_views[fg_upd_back];
    fg_ab_view(&fg_upd_ab, FG_BAND_ANY, v);
    __asm volatile("cpsid i" ::: "memory");
    fg_upd_published = v;
    fg_control_set_model(fg_update_predict, NULL); /* a new model: the envelope's watchdog starts clear */
    __asm volatile("cpsie i" ::: "memory");
    fg_upd_back ^= 1u;
}

fg_status_t fg_update_init(fg_flash_t *flash, const fg_ab_map_t *map, const fg_abi_t *abi, const fg_segment_t *segments,
                           uint32_t n_segments)
{
    fg_ab_view_t *v = &fg_upd_views[0];
    uint32_t i;
    if (flash == NULL || map == NULL || abi == NULL || segments == NULL) {
        return FG_ERR_NULL;
    }
    if (n_segments == 0u || n_segments > FG_AB_MAX_SEGS) {
        return FG_ERR_BUDGET;
    }
    fg_upd_flash = flash;
    fg_upd_map = map;
    fg_upd_abi = abi;
    fg_upd_base = segments;
    fg_upd_n_base = n_segments;
    v->total_weight = 0u;
    for (i = 0u; i < n_segments; ++i) { /* the exported model, until the A/B boot has validated the slots */
        v->segs[i] = segments[i];
        v->total_weight += (uint32_t)segments[i].weight * (uint32_t)segments[i].n_trees;
    }
    v->n_segs = n_segments;
    v->band = FG_BAND_ANY;
    fg_upd_published = v;
    fg_upd_back = 1u;
    fg_upd_status.state = FG_UPDATE_BOOTING;
    fg_control_set_model(fg_update_predict, NULL);
    return FG_OK;
}

static uint32_t fg__upd_le32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static uint32_t fg__upd_refused(fg_status_t st)
{
    fg_upd_status.last_error = st;
    fg_upd_status.state = FG_UPDATE_IDLE;
    return FG_UPDATE_EV_REFUSED;
}

void fg_update_set_hold(fg_hold_t *hold)
{
    fg_upd_hold = hold;
}

/* Control steps so far (the tick's count). */
static uint32_t fg__upd_steps(void)
{
    fg_envelope_stats_t es;
    fg_control_stats(&es);
    return es.steps;
}

/* An erase the A/B layer refused because the tick reads its bank (fg_ab.h "Flash banks"): with a hold, the
 * frame is kept, the tick is asked to hold the motor, and the frame runs again once the tick has acknowledged
 * (fg_update_poll). 1: the frame waits. */
static uint32_t fg__upd_wait_hold(fg_status_t st)
{
    if (st == FG_ERR_BANK && fg_upd_hold != NULL && fg_upd_hold->ack == 0u) {
        fg_hold_request(fg_upd_hold, 1u);
        fg_upd_pending = 1u;
        fg_upd_pending_since = fg__upd_steps();
    }
    return fg_upd_pending;
}

/* The hold lasts while a frame waits for it, while an image is staged (every erase of the slot) and verified
 * (the TEST record may compact a record sector); then it is released and the tick ramps the torque back from 0. */
static void fg__upd_hold_release(void)
{
    if (fg_upd_hold != NULL && fg_upd_pending == 0u && fg_upd_status.state != FG_UPDATE_STAGING &&
        fg_upd_status.state != FG_UPDATE_VERIFYING) {
        fg_hold_request(fg_upd_hold, 0u);
    }
}

/* One complete frame whose CRC matched. */
static uint32_t fg__upd_frame(void)
{
    uint32_t ev = FG_UPDATE_EV_NONE;
    fg_status_t st;
    if (fg_upd_type == FG_UPDATE_BEGIN && fg_upd_len == 4u) {
        fg_upd_status.length = fg__upd_le32(fg_upd_payload);
        fg_upd_status.next = 0u;
        st = fg_ab_stage_begin(&fg_upd_ab, &fg_upd_stage);
        fg_upd_status.state = (fg__upd_wait_hold(st) != 0u) ? (uint32_t)FG_UPDATE_HOLDING : (uint32_t)FG_UPDATE_STAGING;
        ev = (fg_upd_pending != 0u) ? FG_UPDATE_EV_HOLD : (st == FG_OK) ? FG_UPDATE_EV_BEGIN : fg__upd_refused(st);
    } else if (fg_upd_type == FG_UPDATE_DATA && fg_upd_len > 4u && fg_upd_status.state == FG_UPDATE_STAGING) {
        if (fg__upd_le32(fg_upd_payload) != fg_upd_status.next) {
            fg_upd_status.dropped += 1u;
            ev = FG_UPDATE_EV_RESEND; /* a gap or a repeat: the sender resumes from next */
        } else if (fg_upd_len - 4u > fg_upd_status.length - fg_upd_status.next) {
            ev = fg__upd_refused(FG_ERR_LENGTH);
        } else {
            st = fg_ab_stage_write(&fg_upd_ab, &fg_upd_stage, &fg_upd_payload[4], fg_upd_len - 4u);
            fg_upd_status.next += fg_upd_len - 4u;
            ev = (st == FG_OK) ? FG_UPDATE_EV_NONE : fg__upd_refused(st);
        }
    } else if (fg_upd_type == FG_UPDATE_END && fg_upd_status.state == FG_UPDATE_STAGING) {
        st = (fg_upd_status.next == fg_upd_status.length)
                 ? fg_ab_stage_verify(&fg_upd_ab, &fg_upd_stage, &fg_upd_verify)
                 : FG_ERR_LENGTH;
        if (st == FG_OK) {
            fg_upd_status.state = FG_UPDATE_VERIFYING; /* fg_update_poll: one slice at a time */
            ev = FG_UPDATE_EV_VERIFYING;
        } else {
            ev = fg__upd_refused(st);
        }
    } else if (fg_upd_type == FG_UPDATE_CONFIRM && fg_upd_status.state == FG_UPDATE_IDLE) {
        st = fg_ab_confirm(&fg_upd_ab);
        ev = (fg__upd_wait_hold(st) != 0u) ? FG_UPDATE_EV_HOLD
             : (st == FG_OK)              ? FG_UPDATE_EV_CONFIRMED
                                          : fg__upd_refused(st);
    } else {
        fg_upd_status.dropped += 1u; /* not a frame for this state */
        ev = FG_UPDATE_EV_BAD_FRAME;
    }
    fg_upd_status.frames +=
        (ev == FG_UPDATE_EV_BAD_FRAME || ev == FG_UPDATE_EV_RESEND || ev == FG_UPDATE_EV_HOLD) ? 0u : 1u;
    return ev;
}

/* One slice of the staged image's verification; at the verdict the commit (published as a trial) or the refusal. */
static uint32_t fg__upd_verify_slice(void)
{
    fg_status_t st;
    fg_upd_status.slices += 1u;
    if (fg_ab_verify_step(&fg_upd_verify) == 0u) {
        return FG_UPDATE_EV_VERIFYING;
    }
    st = fg_ab_stage_finish(&fg_upd_ab, &fg_upd_stage, &fg_upd_verify);
    if (st != FG_OK) {
        return fg__upd_refused(st);
    }
    fg__upd_publish();
    fg_upd_status.state = FG_UPDATE_IDLE;
    return FG_UPDATE_EV_COMMITTED;
}

/* Feed one received byte to the frame parser; an event when it completed a frame. */
static uint32_t fg__upd_byte(uint8_t b)
{
    uint32_t ev = FG_UPDATE_EV_NONE;
    if (fg_upd_phase == 0u) {
        if (b == FG_UPDATE_SYNC) {
            fg_upd_phase = 1u;
        }
    } else if (fg_upd_phase == 1u) {
        fg_upd_type = b;
        fg_upd_phase = 2u;
    } else if (fg_upd_phase == 2u) {
        fg_upd_len = b;
        fg_upd_phase = 3u;
    } else if (fg_upd_phase == 3u) {
        fg_upd_len |= (uint32_t)b << 8;
        fg_upd_got = 0u;
        if (fg_upd_len > FG_UPDATE_MAX_PAYLOAD) {
            fg_upd_phase = 0u;
            fg_upd_status.dropped += 1u;
            ev = FG_UPDATE_EV_BAD_FRAME;
        } else if (fg_upd_len > 0u) {
            fg_upd_phase = 4u;
        } else {
            fg_upd_phase = 5u;
        }
    } else if (fg_upd_phase == 4u) {
        fg_upd_payload[fg_upd_got] = b;
        fg_upd_got += 1u;
        if (fg_upd_got == fg_upd_len) {
            fg_upd_phase = 5u;
        }
        fg_upd_crc_rx = 0u;
    } else {
        fg_upd_crc_rx |= (uint32_t)b << (8u * (fg_upd_phase - 5u));
        fg_upd_phase += 1u;
        if (fg_upd_phase == 9u) {
            uint8_t head[3];
            uint32_t crc;
            head[0] = fg_upd_type;
            head[1] = (uint8_t)fg_upd_len;
            head[2] = (uint8_t)(fg_upd_len >> 8);
            crc = fg_crc32_update(fg_crc32_update(0u, head, 3u), fg_upd_payload, fg_upd_len);
            fg_upd_phase = 0u;
            if (crc == fg_upd_crc_rx) {
                ev = fg__upd_frame();
            } else {
                fg_upd_status.dropped += 1u;
                ev = FG_UPDATE_EV_BAD_FRAME;
            }
        }
    }
    if (fg_upd_phase == 5u && fg_upd_len == 0u) {
        fg_upd_crc_rx = 0u;
    }
    return ev;
}

uint32_t fg_update_poll(void)
{
    uint32_t ev = FG_UPDATE_EV_NONE;
    if (fg_upd_status.state == FG_UPDATE_BOOTING) {
        fg_ab_map_t map;
        map.record[0] = fg_upd_map->record[0]; /* a copy: the A/B boot writes its own */
        map.record[1] = fg_upd_map->record[1];
        map.slot[0] = fg_upd_map->slot[0];
        map.slot[1] = fg_upd_map->slot[1];
        map.slot_bytes = fg_upd_map->slot_bytes;
        fg_upd_status.last_error = fg_ab_boot_map(&fg_upd_ab, fg_upd_flash, &map, fg_upd_abi, fg_upd_base,
                                                       fg_upd_n_base);
        if (fg_upd_status.last_error == FG_OK) {
            fg__upd_publish(); /* the newest confirmed image, validated from flash (or the base) */
        }
        fg_upd_status.state = FG_UPDATE_IDLE;
        ev = FG_UPDATE_EV_BOOTED;
    } else if (fg_upd_status.state == FG_UPDATE_VERIFYING) {
        ev = fg__upd_verify_slice(); /* the stream waits in the ring meanwhile */
    } else if (fg_upd_pending != 0u) {
        if (fg_upd_hold->ack != 0u) { /* held: the kept frame again (its type, length and payload are unchanged) */
            fg_upd_pending = 0u;
            ev = fg__upd_frame();
        } else if (fg__upd_steps() - fg_upd_pending_since >= FG_UPDATE_HOLD_WAIT_STEPS) {
            fg_upd_pending = 0u; /* no standstill in time: the frame is refused, the request dropped below */
            ev = fg__upd_refused(FG_ERR_BANK);
        } else {
            /* the received bytes wait in the ring (a full ring drops bytes: the sender resumes from next) */
        }
    } else {
        const uint32_t head = fg_upd_head;
        while (fg_upd_tail != head && (ev == FG_UPDATE_EV_NONE || ev == FG_UPDATE_EV_RESEND) &&
               fg_upd_status.state != FG_UPDATE_VERIFYING) {
            const uint8_t b = fg_upd_ring[fg_upd_tail & (FG_UPDATE_RING - 1u)];
            fg_upd_tail += 1u; /* the ISR may now reuse the byte's place */
            ev = fg__upd_byte(b);
        }
    }
    fg__upd_hold_release();
    return ev;
}

const fg_update_status_t *fg_update_status(void)
{
    return &fg_upd_status;
}

const fg_ab_t *fg_update_ab(void)
{
    return &fg_upd_ab;
}
