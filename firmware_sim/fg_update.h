/*
 * fg_update.h - the clinic's update path in the control firmware (fg_firmware_main.c built with
 * -DFG_FIRMWARE_CLINIC_UPDATE; docs/target.md "The clinic update path"). C99, no malloc, one instance.
 *
 * Boot: the tick starts on the image's exported model (FG_MODEL_SEGMENTS: the base and every segment compiled
 * into the export) at once - boot-to-torque does not wait for any signature check. fg_update_poll, in the
 * background loop, then boots the A/B slots (fg_ab_boot_map: the newest confirmed image, validated once -
 * fg_ab.h: its CRCs, key, counters and tables checked, its signatures not again) and publishes its model.
 *
 * Transport: a byte stream (a UART's receive interrupt calls fg_update_rx_byte for every byte: a lock-free
 * ring of FG_UPDATE_RING bytes, the ISR the only writer of its head, the loop the only reader). Frames:
 *     0xA5 | type | len (u16 LE, <= FG_UPDATE_MAX_PAYLOAD) | payload | CRC-32 (IEEE) of type, len, payload
 *     BEGIN    payload: image length (u32)       the inactive slot is staged (fg_ab_stage_begin)
 *     DATA     payload: offset (u32), bytes      appended in order (fg_ab_stage_write); a frame at another
 *                                                offset than the next expected one is ignored: the sender
 *                                                resumes from fg_update_status()->next (a lost or corrupt
 *                                                frame, a ring overflow cost a resend, never a wrong byte)
 *     END      (empty)                           the image is validated FROM FLASH (fg_ab_stage_verify, then
 *                                                one fg_ab_verify_step per fg_update_poll - signature in
 *                                                slices, base identity, counters, tables, self-tests - and
 *                                                fg_ab_stage_finish) and runs as a trial; frames that
 *                                                arrive meanwhile wait in the ring
 *     CONFIRM  (empty)                           the trial becomes the confirmed image (fg_ab_confirm)
 * Activation: the tick walks the published view (fg_update_predict): the new view is built in the buffer the
 * tick is not reading and published with interrupts masked for the two stores of fg_control_set_model; the
 * tick never sees a half-copied model (the A/B layer's own arrays are never read by the tick).
 * The image's slot is never erased while its view is published (the A/B layer erases the inactive slot).
 * Standstill hold (fg_hold.h, fg_update_set_hold): where an erase stalls the tick (a single-bank STM32F405/407,
 * or the F429's bank 2 once an image runs there) the A/B layer refuses it with FG_ERR_BANK before erasing
 * anything; BEGIN (and a CONFIRM whose record compaction erases) then asks the tick for the hold, is kept
 * (EV_HOLD, state HOLDING) and runs again once the tick holds the motor at zero at a standstill; the hold
 * lasts until the image staged by BEGIN..END is verified and committed (or refused), then the torque ramps back
 * from zero. A frame that waits FG_UPDATE_HOLD_WAIT_STEPS control steps without a standstill is refused
 * (EV_REFUSED, last_error FG_ERR_BANK) and the request dropped: the clinic sends it again when the user is still.
 */
#ifndef FG_UPDATE_H
#define FG_UPDATE_H

#include <stdint.h>

#include "fg_ab.h"
#include "fg_hold.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifndef FG_UPDATE_RING
#define FG_UPDATE_RING 1024u /* receive ring, a power of two: ~90 ms of 115 200 Bd */
#endif
#define FG_UPDATE_MAX_PAYLOAD 256u
#ifndef FG_UPDATE_HOLD_WAIT_STEPS
#define FG_UPDATE_HOLD_WAIT_STEPS 60000u /* how long a frame waits for the standstill hold: 60 s at 1 kHz */
#endif
#define FG_UPDATE_SYNC 0xA5u
#define FG_UPDATE_BEGIN 1u
#define FG_UPDATE_DATA 2u
#define FG_UPDATE_END 3u
#define FG_UPDATE_CONFIRM 4u

/* What the path is doing (fg_update_status_t.state). */
#define FG_UPDATE_BOOTING 0u   /* the tick runs the base; the A/B boot is still to come */
#define FG_UPDATE_IDLE 1u      /* the booted (or installed) model is published */
#define FG_UPDATE_STAGING 2u   /* an image is being received into the inactive slot */
#define FG_UPDATE_VERIFYING 3u /* the staged image is being verified from flash, a slice per poll */
#define FG_UPDATE_HOLDING 4u   /* BEGIN waits for the tick's standstill hold (the ring is not read meanwhile) */

/* Events (fg_update_poll's return value and the log). */
#define FG_UPDATE_EV_NONE 0u
#define FG_UPDATE_EV_BOOTED 1u    /* the A/B boot's model is published */
#define FG_UPDATE_EV_BEGIN 2u
#define FG_UPDATE_EV_COMMITTED 3u /* validated in flash, published as a trial */
#define FG_UPDATE_EV_REFUSED 4u   /* END or BEGIN refused: the running model is unchanged (last_error) */
#define FG_UPDATE_EV_CONFIRMED 5u
#define FG_UPDATE_EV_RESEND 6u    /* a DATA frame at another offset than the next one: ignored */
#define FG_UPDATE_EV_BAD_FRAME 7u /* a CRC or length mismatch: the frame is dropped */
#define FG_UPDATE_EV_VERIFYING 8u /* a slice of the verification done, more to come (not logged) */
#define FG_UPDATE_EV_HOLD 9u      /* BEGIN or CONFIRM would erase a bank the tick reads: waits for the hold */

typedef struct {
    uint32_t state;
    uint32_t next;        /* image offset the next DATA frame must start at */
    uint32_t length;      /* of the image being staged */
    uint32_t frames;      /* frames accepted */
    uint32_t dropped;     /* frames dropped (CRC, length, offset) */
    uint32_t overruns;    /* bytes lost to a full ring */
    fg_status_t last_error;
    uint32_t slices;      /* verification slices run (all installs) */
} fg_update_status_t;

/* Before the tick starts: the region, the map and the trust the A/B boot will use (kept by pointer: static
 * storage), the exported model's n_segments segments, base first (FG_MODEL_SEGMENTS); binds fg_control to
 * fg_update_predict on exactly that model. FG_ERR_BUDGET for 0 or more than FG_AB_MAX_SEGS segments. */
fg_status_t fg_update_init(fg_flash_t *flash, const fg_ab_map_t *map, const fg_abi_t *abi, const fg_segment_t *segments,
                           uint32_t n_segments);

/* The tick's standstill hold (fg_hold.h; its ack is the flash descriptor's tick_hold), before the tick starts;
 * NULL (the default): an erase of a bank the tick reads refuses the frame (FG_ERR_BANK). */
void fg_update_set_hold(fg_hold_t *hold);

/* The UART receive interrupt (or whatever delivers the stream): one byte. */
void fg_update_rx_byte(uint8_t b);

/* The background loop: the A/B boot once, then the received frames, or one slice of a verification; returns the
 * last event (EV_NONE: idle, EV_VERIFYING: call again). */
uint32_t fg_update_poll(void);

/* The tick's model (an fg_control_model_t over the published view): its output and, in *base, its base
 * segment's (the do-no-harm bound's reference, fg_control.h), from one walk. */
int32_t fg_update_predict(const void *ctx, const int16_t *x, int32_t *base);

const fg_update_status_t *fg_update_status(void);
const fg_ab_t *fg_update_ab(void);

#ifdef __cplusplus
}
#endif

#endif /* FG_UPDATE_H */
