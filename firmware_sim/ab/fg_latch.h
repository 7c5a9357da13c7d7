/*
 * fg_latch.h - the device's persistent safety latch and the clinic's signed commands (C99, no malloc).
 *
 * When the control loop latches its fallback (fg_control.h: the torque envelope's watchdog or an
 * implausible sensor), the device runs the safe model - the base segment alone - and must keep doing
 * so across installs and reboots until the clinic resets it explicitly. The latch is a record log in a
 * flash region of its own (next to the A/B layer's; the same fg_flash_t operations, fg_flash.h): exactly
 * two sectors, uniform or two entries of the region's sector table (their sizes may differ):
 *   [sector 0][sector 1], records of 32 bytes {magic "FGLT", seq, state SET | CLEARED, FG_CAUSE_* bits,
 *   0 x 12, CRC-32 of the first 28 bytes}, programmed last and whole: a torn record fails its CRC.
 * The newest valid record (highest seq) is the state; none = not latched. A full sector is compacted by
 * erasing the other one and programming the new record there first (the old sector keeps the previous
 * state until the new record is complete). Boot never writes flash.
 *
 * Clinic commands are Ed25519-signed with the clinic's key (fg_abi_t.public_key) over the 56-byte
 * message {"FGCK", kind, the base identity (32 bytes), this board's key id (8 bytes, fg_blob_local_key_id
 * of fg_abi_t.local_key), a, b}: a reset names the latch record it clears (a = its seq, b = its cause),
 * so it is refused on another device, another base or a later latch; a confirmation of a device-fitted
 * trial names the trial image (a = its security counter, b = its image CRC; fg_personalise.h).
 * Mirror on the host: forestgen.update.clinic.
 */
#ifndef FG_LATCH_H
#define FG_LATCH_H

#include <stdint.h>

#include "fg_ab.h"

#ifdef __cplusplus
extern "C" {
#endif

/* BEGIN GENERATED records (forestgen.update.wireformat: python -m forestgen.update.wireformat --write) */
/* safety latch record: 32 bytes, little-endian (forestgen.update.wireformat). */
#define FG_LATCH_REC_SIZE 32u
#define FG_LATCH_REC_OFF_MAGIC 0u /* 4 B u32: "FGLT" read as a little-endian uint32 */
#define FG_LATCH_REC_OFF_SEQ 4u /* 4 B u32: record sequence number (the newest valid record is the latch's state) */
#define FG_LATCH_REC_OFF_STATE 8u /* 4 B u32: 1 SET (latched), 2 CLEARED (the clinic's reset) */
#define FG_LATCH_REC_OFF_CAUSE 12u /* 4 B u32: FG_CAUSE_* bits of the fallback (fg_control.h); 0 when cleared */
#define FG_LATCH_REC_OFF_RESERVED 16u /* 12 B bytes: 0 */
#define FG_LATCH_REC_OFF_CRC 28u /* 4 B u32: CRC-32 of bytes [0, 28) */

/* clinic command (the bytes the clinic signs): 56 bytes, little-endian (forestgen.update.wireformat). */
#define FG_CLINIC_MSG_SIZE 56u
#define FG_CLINIC_MSG_OFF_MAGIC 0u /* 4 B u32: "FGCK" read as a little-endian uint32 */
#define FG_CLINIC_MSG_OFF_KIND 4u /* 4 B u32: 1 reset the safety latch, 2 confirm the running device-fitted trial */
#define FG_CLINIC_MSG_OFF_BASE_ID 8u /* 32 B bytes: identity of the device's base model (base_identity) */
#define FG_CLINIC_MSG_OFF_KEY_ID 40u /* 8 B bytes: the unit the command is for: the id of its board key (fg_blob_local_key_id) */
#define FG_CLINIC_MSG_OFF_A 48u /* 4 B u32: reset: the latch record's seq; confirm: the trial image's security counter */
#define FG_CLINIC_MSG_OFF_B 52u /* 4 B u32: reset: the latch record's cause; confirm: the trial image's CRC-32 */
/* END GENERATED records */

#define FG_LATCH_MAGIC 0x544C4746u /* "FGLT" */
#define FG_LATCH_SET 1u
#define FG_LATCH_CLEARED 2u

#define FG_CLINIC_MAGIC 0x4B434746u /* "FGCK" */
#define FG_CLINIC_RESET_LATCH 1u    /* a = the latch record's seq, b = its cause */
#define FG_CLINIC_CONFIRM_TRIAL 2u  /* a = the trial image's security counter, b = its image CRC */
#define FG_CLINIC_SIG_SIZE 64u

typedef struct {
    fg_flash_t *flash; /* the latch's own region: two sectors (fg_flash_sector_bytes) */
    uint32_t seq;      /* seq of the newest record (0: none) */
    uint32_t latched;  /* 1: the newest record is SET */
    uint32_t cause;    /* its FG_CAUSE_* bits (fg_control.h) */
} fg_latch_t;

/* Read the newest valid record of the region (never writes): FG_OK, or FG_ERR_NULL / FG_ERR_BUDGET
 * for a region that is not exactly two sectors (uniform or from its sector table, fg_flash.h) of whole
 * records. */
fg_status_t fg_latch_boot(fg_latch_t *l, fg_flash_t *flash);

/* Persist the latch with the cause bits (merged with a latched record's): FG_OK (also when the
 * record already holds them), FG_ERR_FLASH on a flash failure (the previous record stays). */
fg_status_t fg_latch_set(fg_latch_t *l, uint32_t cause);

/* The clinic's reset: FG_OK and a CLEARED record if sig is the clinic's over
 * {FG_CLINIC_RESET_LATCH, the newest record's seq, its cause}; FG_ERR_STATE when not latched,
 * FG_ERR_KEY without a clinic key, FG_ERR_SIGNATURE otherwise (nothing written). */
fg_status_t fg_latch_clear(fg_latch_t *l, const fg_abi_t *abi, const uint8_t sig[FG_CLINIC_SIG_SIZE]);

/* The clinic's install path of a latched device: FG_ERR_STATE while latched, else fg_ab_install. */
fg_status_t fg_latch_install(const fg_latch_t *l, fg_ab_t *ab, const uint8_t *image, uint32_t len);

/* The clinic's signed confirmation of the running trial: FG_ERR_STATE while latched or without a trial,
 * fg_clinic_verify's status for {FG_CLINIC_CONFIRM_TRIAL, the trial's security counter, its image CRC},
 * else fg_ab_confirm's. */
fg_status_t fg_clinic_confirm(const fg_latch_t *l, fg_ab_t *ab, const uint8_t sig[FG_CLINIC_SIG_SIZE]);

/* The signed message of a clinic command (see above). */
void fg_clinic_message(const fg_abi_t *abi, uint32_t kind, uint32_t a, uint32_t b, uint8_t msg[FG_CLINIC_MSG_SIZE]);

/* FG_OK if sig is the clinic's Ed25519 signature of fg_clinic_message(abi, kind, a, b); FG_ERR_KEY
 * without a clinic key (fg_abi_t.public_key NULL), FG_ERR_SIGNATURE otherwise. */
fg_status_t fg_clinic_verify(const fg_abi_t *abi, uint32_t kind, uint32_t a, uint32_t b,
                             const uint8_t sig[FG_CLINIC_SIG_SIZE]);

#ifdef __cplusplus
}
#endif

#endif /* FG_LATCH_H */
