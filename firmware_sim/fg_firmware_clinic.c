/* fg_firmware_clinic.c - the clinic's update path in the control firmware (see fg_firmware_clinic.h). */
#include <stddef.h>
#include <stdint.h>

#include "fg_control.h"
#include "fg_fault.h"
#include "fg_firmware_clinic.h"
#include "fg_integrity.h"

#if !defined(FG_MODEL_SEGMENTS) || !defined(FG_MODEL_TRUST_HEADER)
#error "FG_FIRMWARE_CLINIC_UPDATE needs a table-walk export (fg_features.h: FG_MODEL_SEGMENTS, FG_MODEL_TRUST_HEADER)"
#endif
#include FG_MODEL_TRUST_HEADER

#ifndef FG_FIRMWARE_CLINIC_MAX_DEPTH
#define FG_FIRMWARE_CLINIC_MAX_DEPTH 12u
#endif
#ifndef FG_FIRMWARE_CLINIC_MAX_TREES
#define FG_FIRMWARE_CLINIC_MAX_TREES 4096u
#endif
#ifndef FG_FIRMWARE_CLINIC_IMAGE_SLICE
#define FG_FIRMWARE_CLINIC_IMAGE_SLICE 256u /* bytes of the running image's CRC per pass of the background loop */
#endif

/* The standstill the tick's hold needs (fg_hold.h): every sensor channel within 2 deg (Q9.6) for 1 s, and the
 * ramp into and out of the hold: 1 N*m per tick (0 to a 100 N*m push-off in 0.1 s at 1 kHz). */
#ifndef FG_FIRMWARE_CLINIC_STILL_TICKS
#define FG_FIRMWARE_CLINIC_STILL_TICKS FG_FEATURES_FS_HZ
#endif
#ifndef FG_FIRMWARE_CLINIC_STILL_Q6
#define FG_FIRMWARE_CLINIC_STILL_Q6 128
#endif
#ifndef FG_FIRMWARE_CLINIC_HOLD_STEP
#define FG_FIRMWARE_CLINIC_HOLD_STEP ((int32_t)((uint32_t)1u << FG_MODEL_OUTPUT_FRAC_BITS))
#endif

#ifdef FG_PROVISION_AREA
#define FG_FWC_PROVISION ((const uint8_t *)(FG_PROVISION_AREA))
#else
extern const uint8_t fg_fwc_provision[]; /* the board data's stand-in for the provisioning area */
#define FG_FWC_PROVISION fg_fwc_provision
#endif

static fg_flash_t fg_fwc_flash;
static fg_ab_map_t fg_fwc_map;
static fg_abi_t fg_fwc_abi;
static uint32_t fg_fwc_log[FG_FIRMWARE_CLINIC_MAX_EVENTS];
static uint32_t fg_fwc_n_log;
static uint32_t fg_fwc_longest;
static fg_integrity_image_t fg_fwc_scan;
static fg_hold_t fg_fwc_hold;

fg_status_t fg_firmware_clinic_init(void)
{
    fg_status_t st = fg_board_update_flash(&fg_fwc_flash, &fg_fwc_map);
    fg_fwc_abi.abi_id = FG_MODEL_ABI_ID;
    fg_fwc_abi.n_features = FG_FEATURES_N_FEATURES;
    fg_fwc_abi.max_depth = FG_FIRMWARE_CLINIC_MAX_DEPTH;
    fg_fwc_abi.max_nodes = fg_fwc_map.slot_bytes / 4u;
    fg_fwc_abi.max_total_trees = FG_FIRMWARE_CLINIC_MAX_TREES;
    fg_fwc_abi.public_key = FG_MODEL_TRUSTED_KEY;
    fg_fwc_abi.base_id = FG_MODEL_BASE_ID;
    fg_fwc_abi.min_security_counter = 0u;
    fg_fwc_abi.keyset = NULL; /* the A/B boot points it at the stored key set */
    (void)fg_provision_read(FG_FWC_PROVISION, FG_PROV_SIZE, &fg_fwc_abi); /* on failure: no device id */
    fg_fwc_abi.local_key = NULL; /* the clinic's path: signed blobs only (no board key in this image) */
    if (st == FG_OK && fg_hold_init(&fg_fwc_hold, FG_FIRMWARE_CLINIC_STILL_TICKS, FG_FIRMWARE_CLINIC_STILL_Q6,
                                    FG_FIRMWARE_CLINIC_HOLD_STEP) != 0) {
        st = FG_ERR_STATE;
    }
    if (st == FG_OK) {
        fg_fwc_flash.tick_hold = &fg_fwc_hold.ack; /* the A/B layer erases the tick's bank only while held */
        st = fg_update_init(&fg_fwc_flash, &fg_fwc_map, &fg_fwc_abi, FG_MODEL_SEGMENTS, FG_MODEL_N_SEGMENTS);
        fg_update_set_hold(&fg_fwc_hold);
    }
    return st;
}

/* One slice of the running image's CRC against its commit record; a new active image (the boot's, an install's)
 * starts a new check from its first byte. A mismatch is the fault path (motor off, record, reset). */
static void fg__fwc_check_image(void)
{
    uint32_t len = 0u;
    uint32_t crc = 0u;
    const uint32_t state = fg_update_status()->state;
    if ((state == FG_UPDATE_IDLE) || (state == FG_UPDATE_STAGING) ||
        (state == FG_UPDATE_VERIFYING)) { /* the A/B state is booted (before: the tick runs the exported model,
                                           * fg_integrity_step) */
        const fg_ab_t *ab = fg_update_ab();
        const uint8_t *img = fg_ab_active_image(ab, &len);
        if ((img != fg_fwc_scan.image) || (len != fg_fwc_scan.len) || (ab->active.seq != fg_fwc_scan.tag)) {
            fg_integrity_image_start(&fg_fwc_scan, img, len, ab->active.image_crc, ab->active.seq);
        }
        if (fg_integrity_image_step(&fg_fwc_scan, FG_FIRMWARE_CLINIC_IMAGE_SLICE, &crc) == FG_INTEGRITY_MISMATCH) {
            fg_fault_stop(FG_FAULT_SW_IMAGE, crc);
        }
    }
}

uint32_t fg_firmware_clinic_idle(void)
{
    fg_envelope_stats_t st;
    uint32_t ev, t0;
    fg_control_stats(&st);
    t0 = st.steps;
    ev = fg_update_poll();
    fg_control_stats(&st);
    if (st.steps - t0 > fg_fwc_longest) {
        fg_fwc_longest = st.steps - t0;
    }
    if (ev != FG_UPDATE_EV_NONE && ev != FG_UPDATE_EV_VERIFYING && fg_fwc_n_log < FG_FIRMWARE_CLINIC_MAX_EVENTS) {
        fg_fwc_log[fg_fwc_n_log] = (st.steps << 8) | ev;
        fg_fwc_n_log += 1u;
    }
    fg__fwc_check_image();
    return ev;
}

uint32_t fg_firmware_clinic_longest(void)
{
    return fg_fwc_longest;
}

const fg_integrity_image_t *fg_firmware_clinic_image_check(void)
{
    return &fg_fwc_scan;
}

int32_t fg_firmware_clinic_output(const int16_t *raw, int32_t torque_nm)
{
    return fg_hold_output(&fg_fwc_hold, raw, FG_FEATURES_N_CHANNELS, torque_nm);
}

const fg_hold_t *fg_firmware_clinic_hold(void)
{
    return &fg_fwc_hold;
}

uint32_t fg_firmware_clinic_events(const uint32_t **log)
{
    *log = fg_fwc_log;
    return fg_fwc_n_log;
}
