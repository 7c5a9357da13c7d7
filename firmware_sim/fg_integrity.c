/* fg_integrity.c - the model constants' CRC at start-up and in slices (see fg_integrity.h). */
#include <stddef.h>
#include <stdint.h>

#include "fg_integrity.h"

void fg_integrity_image_start(fg_integrity_image_t *s, const uint8_t *image, uint32_t len, uint32_t want, uint32_t tag)
{
    s->image = image;
    s->len = len;
    s->want = want;
    s->tag = tag;
    s->off = 0u;
    s->crc = 0u;
    s->passes = 0u;
}

uint32_t fg_integrity_image_step(fg_integrity_image_t *s, uint32_t slice, uint32_t *crc)
{
    uint32_t r = FG_INTEGRITY_PASS_OK; /* no image: nothing to check */
    uint32_t n = slice;
    if (s->image != NULL) {
        r = FG_INTEGRITY_RUNNING;
        if ((s->len - s->off) < n) {
            n = s->len - s->off;
        }
        s->crc = fg_crc32_update(s->crc, &s->image[s->off], n);
        s->off += n;
        if (s->off >= s->len) {
            *crc = s->crc;
            r = FG_INTEGRITY_MISMATCH;
            if (s->crc == s->want) {
                r = FG_INTEGRITY_PASS_OK;
                s->passes += 1u;
            }
            s->off = 0u;
            s->crc = 0u;
        }
    }
    return r;
}

#if defined(FG_MODEL_TABLES_CRC32)
static fg_tables_crc_t fg_integrity_scan;

fg_status_t fg_integrity_check(uint32_t *crc)
{
    fg_tables_crc_t s;
    s.seg = 0u; /* field by field: an initialiser may become a memset call (absent: -nostdlib) */
    s.part = 0u;
    s.off = 0u;
    s.crc = 0u;
    s.last = 0u;
    while (fg_tables_crc_step(&s, FG_MODEL_SEGMENTS, FG_MODEL_N_SEGMENTS, 0xFFFFFFFFu) == 0u) {
        /* one call reads everything */
    }
    *crc = s.last;
    return (s.last == (uint32_t)FG_MODEL_TABLES_CRC32) ? FG_OK : FG_ERR_CRC;
}

uint32_t fg_integrity_step(uint32_t *crc)
{
    uint32_t r = FG_INTEGRITY_RUNNING;
    if (fg_tables_crc_step(&fg_integrity_scan, FG_MODEL_SEGMENTS, FG_MODEL_N_SEGMENTS, FG_INTEGRITY_SLICE) != 0u) {
        *crc = fg_integrity_scan.last;
        r = FG_INTEGRITY_MISMATCH;
        if (fg_integrity_scan.last == (uint32_t)FG_MODEL_TABLES_CRC32) {
            r = FG_INTEGRITY_PASS_OK;
        }
    }
    return r;
}
#elif defined(FG_MODEL_CONSTANTS_IN_CODE)
fg_status_t fg_integrity_check(uint32_t *crc)
{
    *crc = 0u;
    return FG_OK; /* the constants are instructions (fg_integrity.h) */
}

uint32_t fg_integrity_step(uint32_t *crc)
{
    *crc = 0u;
    return FG_INTEGRITY_PASS_OK;
}
#else
#error "fg_features.h names no model tables (render it with forestgen firmware --write-features)"
#endif
