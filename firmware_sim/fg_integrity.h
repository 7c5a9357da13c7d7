/*
 * fg_integrity.h - the device checks its model constants (IEC 60730 class B: invariable memory).
 *
 * The base model's tables (FG_MODEL_SEGMENTS of fg_features.h: nodes, roots, leaves of every segment,
 * in flash or, exported with --place ram, in RAM) must have the CRC-32 the export computed
 * (FG_MODEL_TABLES_CRC32 = NAME_TABLES_CRC32). main checks them whole at start-up (a mismatch: no
 * torque, fg_fault_halt) and then FG_INTEGRITY_SLICE bytes per control step after the motor command is
 * written (a mismatch: the fault path, fg_fault_stop: motor off, reset; a RAM copy is restored by the
 * reset's start-up copy, a flash error stops at the next start-up check). A table-walk model of
 * ~25 KB is checked about every 100 steps (100 ms at 1 kHz) at 256 B a step.
 * A model exported with the unrolled or hybrid walk keeps its constants in instructions
 * (FG_MODEL_CONSTANTS_IN_CODE): nothing to check here - the board's code-flash test covers it.
 *
 * An image in flash with a CRC-32 to match (the update image installed in an A/B slot against its commit
 * record's image_crc: fg_firmware_clinic.c) is checked the same way in the background, in slices, pass after
 * pass: fg_integrity_image_start() names the image, fg_integrity_image_step() reads the next slice.
 */
#ifndef FG_INTEGRITY_H
#define FG_INTEGRITY_H

#include <stdint.h>

#include "fg_features.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifndef FG_INTEGRITY_SLICE
#define FG_INTEGRITY_SLICE 256u /* bytes per control step */
#endif

#define FG_INTEGRITY_RUNNING 0u
#define FG_INTEGRITY_PASS_OK 1u
#define FG_INTEGRITY_MISMATCH 2u

/* The whole check now: FG_OK, or FG_ERR_CRC with the CRC computed in *crc. */
fg_status_t fg_integrity_check(uint32_t *crc);

/* FG_INTEGRITY_SLICE bytes more: FG_INTEGRITY_RUNNING, _PASS_OK, or _MISMATCH (the CRC in *crc). */
uint32_t fg_integrity_step(uint32_t *crc);

/* The background check of one image (fg_integrity_image_*). */
typedef struct {
    const uint8_t *image; /* NULL: nothing to check */
    uint32_t len;         /* bytes of the image */
    uint32_t want;        /* its CRC-32 (fg_crc32_update from 0) */
    uint32_t tag;         /* the caller's name of the image (e.g. its commit record's seq) */
    uint32_t off;         /* bytes of this pass read */
    uint32_t crc;         /* of this pass so far */
    uint32_t passes;      /* whole passes that matched */
} fg_integrity_image_t;

/* Check `image` (len bytes, CRC-32 want) from its first byte on; passes = 0. */
void fg_integrity_image_start(fg_integrity_image_t *s, const uint8_t *image, uint32_t len, uint32_t want, uint32_t tag);

/* At most `slice` bytes more: FG_INTEGRITY_RUNNING, _PASS_OK (a pass matched; the next call starts the next
 * pass), or _MISMATCH (the pass's CRC in *crc). No image: _PASS_OK, nothing read. */
uint32_t fg_integrity_image_step(fg_integrity_image_t *s, uint32_t slice, uint32_t *crc);

#ifdef __cplusplus
}
#endif

#endif /* FG_INTEGRITY_H */
