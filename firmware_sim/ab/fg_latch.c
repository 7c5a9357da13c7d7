/* fg_latch.c - the persistent safety latch and the clinic's signed commands (see fg_latch.h). */
#include <stddef.h>

#include "fg_latch.h"

static void fg__latch_le32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

/* Offset of the region's sector 0 or 1 (the region is exactly two sectors: fg_latch_boot). */
static uint32_t fg__latch_base(const fg_latch_t *l, uint32_t sector)
{
    return (sector == 0u) ? 0u : fg_flash_sector_bytes(l->flash, 0u);
}

static uint32_t fg__latch_per_sector(const fg_latch_t *l, uint32_t sector)
{
    return fg_flash_sector_bytes(l->flash, fg__latch_base(l, sector)) / FG_LATCH_REC_SIZE;
}

static uint32_t fg__latch_addr(const fg_latch_t *l, uint32_t sector, uint32_t idx)
{
    return fg__latch_base(l, sector) + idx * FG_LATCH_REC_SIZE;
}

static const uint8_t *fg__latch_slot(const fg_latch_t *l, uint32_t sector, uint32_t idx)
{
    return &l->flash->mem[fg__latch_addr(l, sector, idx)];
}

/* 1 if p is a complete record (magic, known state, CRC); its seq, state and cause. */
static uint32_t fg__latch_decode(const uint8_t *p, uint32_t *seq, uint32_t *state, uint32_t *cause)
{
    const uint32_t st = fg_le32_read(p + FG_LATCH_REC_OFF_STATE);
    if (fg_le32_read(p + FG_LATCH_REC_OFF_MAGIC) != FG_LATCH_MAGIC || (st != FG_LATCH_SET && st != FG_LATCH_CLEARED) ||
        fg_crc32_update(0u, p, FG_LATCH_REC_OFF_CRC) != fg_le32_read(p + FG_LATCH_REC_OFF_CRC)) {
        return 0u;
    }
    *seq = fg_le32_read(p + FG_LATCH_REC_OFF_SEQ);
    *state = st;
    *cause = fg_le32_read(p + FG_LATCH_REC_OFF_CAUSE);
    return 1u;
}

/* The sector holding the newest record and the index after its last used slot (0, 0 when empty). */
static void fg__latch_tail(const fg_latch_t *l, uint32_t *sector, uint32_t *next)
{
    uint32_t s, i, best = 0u;
    *sector = 0u;
    *next = 0u;
    for (s = 0u; s < 2u; ++s) {
        for (i = 0u; i < fg__latch_per_sector(l, s); ++i) {
            uint32_t seq = 0u, state = 0u, cause = 0u;
            const uint8_t *p = fg__latch_slot(l, s, i);
            if (fg__latch_decode(p, &seq, &state, &cause) != 0u && seq > best) {
                best = seq;
                *sector = s;
            }
        }
    }
    for (i = fg__latch_per_sector(l, *sector); i > 0u; --i) { /* after the last slot that is not erased */
        const uint8_t *p = fg__latch_slot(l, *sector, i - 1u);
        uint32_t j, erased = 1u;
        for (j = 0u; j < FG_LATCH_REC_SIZE; ++j) {
            erased = (p[j] == 0xFFu) ? erased : 0u;
        }
        if (erased == 0u) {
            *next = i;
            break;
        }
    }
}

fg_status_t fg_latch_boot(fg_latch_t *l, fg_flash_t *flash)
{
    uint32_t s, i, s0, s1;
    if (l == NULL || flash == NULL || flash->mem == NULL) {
        return FG_ERR_NULL;
    }
    s0 = fg_flash_sector_bytes(flash, 0u);
    s1 = (s0 < flash->size) ? fg_flash_sector_bytes(flash, s0) : 0u;
    if (s0 < FG_LATCH_REC_SIZE || s1 < FG_LATCH_REC_SIZE || s0 % FG_LATCH_REC_SIZE != 0u ||
        s1 % FG_LATCH_REC_SIZE != 0u || s0 + s1 != flash->size || flash->prog_unit == 0u ||
        flash->prog_unit > FG_LATCH_REC_SIZE || FG_LATCH_REC_SIZE % flash->prog_unit != 0u) {
        return FG_ERR_BUDGET;
    }
    l->flash = flash;
    l->seq = 0u;
    l->latched = 0u;
    l->cause = 0u;
    for (s = 0u; s < 2u; ++s) {
        for (i = 0u; i < fg__latch_per_sector(l, s); ++i) {
            uint32_t seq = 0u, state = 0u, cause = 0u;
            if (fg__latch_decode(fg__latch_slot(l, s, i), &seq, &state, &cause) != 0u && seq > l->seq) {
                l->seq = seq;
                l->latched = (state == FG_LATCH_SET) ? (uint32_t)1u : (uint32_t)0u;
                l->cause = cause;
            }
        }
    }
    return FG_OK;
}

/* Append the record {seq + 1, state, cause}; a full sector: erase the other one and write it there. */
static fg_status_t fg__latch_append(fg_latch_t *l, uint32_t state, uint32_t cause)
{
    uint8_t r[FG_LATCH_REC_SIZE];
    uint32_t sector = 0u, next = 0u, i;
    fg_status_t st = FG_OK;
    for (i = 0u; i < FG_LATCH_REC_SIZE; ++i) {
        r[i] = 0u;
    }
    fg__latch_le32(r + FG_LATCH_REC_OFF_MAGIC, FG_LATCH_MAGIC);
    fg__latch_le32(r + FG_LATCH_REC_OFF_SEQ, l->seq + 1u);
    fg__latch_le32(r + FG_LATCH_REC_OFF_STATE, state);
    fg__latch_le32(r + FG_LATCH_REC_OFF_CAUSE, cause);
    fg__latch_le32(r + FG_LATCH_REC_OFF_CRC, fg_crc32_update(0u, r, FG_LATCH_REC_OFF_CRC));
    fg__latch_tail(l, &sector, &next);
    if (next >= fg__latch_per_sector(l, sector)) {
        sector = 1u - sector;
        next = 0u;
        st = fg_flash_erase(l->flash, fg__latch_base(l, sector));
    }
    if (st == FG_OK) {
        st = fg_flash_program(l->flash, fg__latch_addr(l, sector, next), r, FG_LATCH_REC_SIZE);
    }
    if (st == FG_OK) {
        l->seq += 1u;
        l->latched = (state == FG_LATCH_SET) ? (uint32_t)1u : (uint32_t)0u;
        l->cause = cause;
    }
    return st;
}

fg_status_t fg_latch_set(fg_latch_t *l, uint32_t cause)
{
    const uint32_t all = (l->latched != 0u) ? (l->cause | cause) : cause;
    if (l->latched != 0u && all == l->cause) {
        return FG_OK;
    }
    return fg__latch_append(l, FG_LATCH_SET, all);
}

fg_status_t fg_latch_clear(fg_latch_t *l, const fg_abi_t *abi, const uint8_t sig[FG_CLINIC_SIG_SIZE])
{
    fg_status_t st;
    if (l->latched == 0u) {
        return FG_ERR_STATE;
    }
    st = fg_clinic_verify(abi, FG_CLINIC_RESET_LATCH, l->seq, l->cause, sig);
    return (st == FG_OK) ? fg__latch_append(l, FG_LATCH_CLEARED, 0u) : st;
}

fg_status_t fg_latch_install(const fg_latch_t *l, fg_ab_t *ab, const uint8_t *image, uint32_t len)
{
    return (l->latched != 0u) ? FG_ERR_STATE : fg_ab_install(ab, image, len);
}

fg_status_t fg_clinic_confirm(const fg_latch_t *l, fg_ab_t *ab, const uint8_t sig[FG_CLINIC_SIG_SIZE])
{
    fg_status_t st = (l->latched != 0u || ab->trial == 0u) ? FG_ERR_STATE : FG_OK;
    if (st == FG_OK) {
        st = fg_clinic_verify(&ab->abi, FG_CLINIC_CONFIRM_TRIAL, ab->active.security_counter, ab->active.image_crc, sig);
    }
    return (st == FG_OK) ? fg_ab_confirm(ab) : st;
}

void fg_clinic_message(const fg_abi_t *abi, uint32_t kind, uint32_t a, uint32_t b, uint8_t msg[FG_CLINIC_MSG_SIZE])
{
    uint32_t i;
    fg__latch_le32(msg + FG_CLINIC_MSG_OFF_MAGIC, FG_CLINIC_MAGIC);
    fg__latch_le32(msg + FG_CLINIC_MSG_OFF_KIND, kind);
    for (i = 0u; i < FG_BLOB_BASE_ID_SIZE; ++i) {
        msg[FG_CLINIC_MSG_OFF_BASE_ID + i] = (abi->base_id != NULL) ? abi->base_id[i] : 0u;
    }
    for (i = 0u; i < FG_BLOB_KEY_ID_SIZE; ++i) {
        msg[FG_CLINIC_MSG_OFF_KEY_ID + i] = 0u;
    }
    if (abi->local_key != NULL) {
        fg_blob_local_key_id(abi->local_key, msg + FG_CLINIC_MSG_OFF_KEY_ID);
    }
    fg__latch_le32(msg + FG_CLINIC_MSG_OFF_A, a);
    fg__latch_le32(msg + FG_CLINIC_MSG_OFF_B, b);
}

fg_status_t fg_clinic_verify(const fg_abi_t *abi, uint32_t kind, uint32_t a, uint32_t b,
                             const uint8_t sig[FG_CLINIC_SIG_SIZE])
{
    uint8_t msg[FG_CLINIC_MSG_SIZE];
    if (abi->public_key == NULL) {
        return FG_ERR_KEY;
    }
    fg_clinic_message(abi, kind, a, b, msg);
    return fg_ed25519_verify(sig, abi->public_key, msg, FG_CLINIC_MSG_SIZE);
}
