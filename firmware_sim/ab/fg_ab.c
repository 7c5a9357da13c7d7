/* fg_ab.c - A/B activation of model-update images (see fg_ab.h). C99, no malloc, no recursion. */
#include <stddef.h>
#include "fg_ab.h"

#define FG_AB_ANY_STATE 0u     /* a record filter: TEST or CONFIRMED (an image's record) */
#define FG_AB_EVERY_STATE 0xFFu /* a record filter: every commit record, ERASED ones too */
#define FG_AB_SEQ_ANY 0xFFFFFFFFu
#define FG_AB_ANY_SLOT FG_AB_NO_SLOT

static uint32_t fg__ab_slot_addr(const fg_ab_t *ab, uint32_t slot) { return ab->map.slot[slot]; }

static uint32_t fg__ab_slot_bytes(const fg_ab_t *ab) { return ab->map.slot_bytes; }

static uint32_t fg__ab_records_per_sector(const fg_ab_t *ab) { return ab->record_bytes / FG_AB_RECORD_SIZE; }

/* The banks bytes [addr, addr + n) of the region lie in (bit b = bank b; 0 if the board declared none). */
static uint32_t fg__ab_banks(const fg_flash_t *fl, uint32_t addr, uint32_t n)
{
    uint32_t b, m = 0u;
    if (fl->bank_size == 0u || n == 0u) {
        return 0u;
    }
    for (b = addr / fl->bank_size; b <= (addr + n - 1u) / fl->bank_size && b < 32u; ++b) {
        m |= (uint32_t)1u << b;
    }
    return m;
}

/* Erase the sector at addr, unless the tick reads its bank now: the board's tick banks (code, vector
 * table, base tables) or the active image's slot. An erase stalls every read of its bank (an STM32F4
 * sector: up to 2 s), so it would stall the tick: FG_ERR_BANK, nothing erased - unless the tick has
 * acknowledged (fl->tick_hold, written by the tick's output stage) that it holds the motor command at
 * zero in the device's safe window: then the stall is expected and commands no torque. */
static fg_status_t fg__ab_erase(fg_ab_t *ab, uint32_t addr)
{
    const fg_flash_t *fl = ab->flash;
    uint32_t busy = fl->tick_banks;
    if (ab->active.slot != FG_AB_NO_SLOT) {
        busy |= fg__ab_banks(fl, fg__ab_slot_addr(ab, ab->active.slot), fg__ab_slot_bytes(ab));
    }
    if ((fg__ab_banks(fl, addr, fg_flash_sector_bytes(fl, addr)) & busy) != 0u &&
        (fl->tick_hold == NULL || *fl->tick_hold == 0u)) {
        return FG_ERR_BANK;
    }
    ab->writes += 1u;
    return fg_flash_erase(ab->flash, addr);
}

/* Program n bytes of the A/B region (every write counts: a verification spanning one is void). */
static fg_status_t fg__ab_program(fg_ab_t *ab, uint32_t addr, const uint8_t *src, uint32_t n)
{
    ab->writes += 1u;
    return fg_flash_program(ab->flash, addr, src, n);
}

static const uint8_t *fg__ab_record_ptr(const fg_ab_t *ab, uint32_t sector, uint32_t idx)
{
    return ab->flash->mem + ab->map.record[sector] + idx * FG_AB_RECORD_SIZE;
}

static void fg__le32_write(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static void fg__ab_record_encode(const fg_ab_record_t *r, uint8_t out[FG_AB_RECORD_SIZE])
{
    uint32_t i;
    for (i = 0u; i < FG_AB_RECORD_SIZE; ++i) {
        out[i] = 0u;
    }
    fg__le32_write(out + FG_AB_REC_OFF_MAGIC, FG_AB_RECORD_MAGIC);
    fg__le32_write(out + FG_AB_REC_OFF_SEQ, r->seq);
    fg__le32_write(out + FG_AB_REC_OFF_IMAGE_LEN, r->image_len);
    fg__le32_write(out + FG_AB_REC_OFF_IMAGE_CRC, r->image_crc);
    out[FG_AB_REC_OFF_SLOT] = (uint8_t)r->slot;
    out[FG_AB_REC_OFF_STATE] = (uint8_t)r->state;
    out[FG_AB_REC_OFF_N_BLOBS] = (uint8_t)r->n_blobs;
    out[FG_AB_REC_OFF_N_BLOBS + 1u] = (uint8_t)(r->n_blobs >> 8);
    fg__le32_write(out + FG_AB_REC_OFF_SECURITY_COUNTER, r->security_counter);
    fg__le32_write(out + FG_AB_REC_OFF_CRC, fg_crc32_update(0u, out, FG_AB_REC_OFF_CRC));
}

/* 1 if p holds a complete commit record (magic, CRC, known state and slot). */
static uint32_t fg__ab_record_decode(const uint8_t *p, fg_ab_record_t *r)
{
    if (fg_le32_read(p) != FG_AB_RECORD_MAGIC ||
        fg_crc32_update(0u, p, FG_AB_REC_OFF_CRC) != fg_le32_read(p + FG_AB_REC_OFF_CRC)) {
        return 0u;
    }
    r->magic = FG_AB_RECORD_MAGIC;
    r->seq = fg_le32_read(p + FG_AB_REC_OFF_SEQ);
    r->image_len = fg_le32_read(p + FG_AB_REC_OFF_IMAGE_LEN);
    r->image_crc = fg_le32_read(p + FG_AB_REC_OFF_IMAGE_CRC);
    r->slot = p[FG_AB_REC_OFF_SLOT];
    r->state = p[FG_AB_REC_OFF_STATE];
    r->n_blobs = (uint32_t)fg_le16_read(p + FG_AB_REC_OFF_N_BLOBS);
    r->security_counter = fg_le32_read(p + FG_AB_REC_OFF_SECURITY_COUNTER);
    return (r->slot < 2u && (r->state == FG_AB_STATE_TEST || r->state == FG_AB_STATE_CONFIRMED ||
                             r->state == FG_AB_STATE_ERASED)) ? 1u : 0u;
}

/* CRC of a key-set record: bytes [0, crc) and [crc + 4, end). */
static uint32_t fg__ab_keyset_crc(const uint8_t *p)
{
    const uint32_t crc = fg_crc32_update(0u, p, FG_AB_KS_OFF_CRC);
    return fg_crc32_update(crc, p + FG_AB_KS_OFF_CRC + 4u, FG_AB_KS_SIZE - FG_AB_KS_OFF_CRC - 4u);
}

static void fg__ab_keyset_encode(const fg_keyset_t *ks, uint32_t seq, uint8_t out[FG_AB_KS_SIZE])
{
    uint32_t i, k;
    for (i = 0u; i < FG_AB_KS_SIZE; ++i) {
        out[i] = 0u;
    }
    fg__le32_write(out + FG_AB_KS_OFF_MAGIC, FG_AB_KEYSET_MAGIC);
    fg__le32_write(out + FG_AB_KS_OFF_SEQ, seq);
    fg__le32_write(out + FG_AB_KS_OFF_EPOCH, ks->epoch);
    for (k = 0u; k < FG_KEYSET_MAX; ++k) {
        out[FG_AB_KS_OFF_STATES + k] = ks->state[k];
        for (i = 0u; i < FG_ED25519_KEY_SIZE; ++i) {
            out[FG_AB_KS_OFF_KEYS + FG_ED25519_KEY_SIZE * k + i] = ks->keys[k][i];
        }
    }
    fg__le32_write(out + FG_AB_KS_OFF_CRC, fg__ab_keyset_crc(out));
}

/* 1 if p (FG_AB_KS_SIZE readable bytes) holds a complete key-set record: magic, CRC, known states,
 * zero reserved bytes and empty slots, at least one active key. */
static uint32_t fg__ab_keyset_decode(const uint8_t *p, fg_keyset_t *ks, uint32_t *seq)
{
    uint32_t i, k, active = 0u, ok;
    if (fg_le32_read(p) != FG_AB_KEYSET_MAGIC || fg__ab_keyset_crc(p) != fg_le32_read(p + FG_AB_KS_OFF_CRC)) {
        return 0u;
    }
    ok = fg__bytes_zero(p + FG_AB_KS_OFF_RESERVED, FG_AB_KS_OFF_CRC - FG_AB_KS_OFF_RESERVED);
    for (k = 0u; k < FG_KEYSET_MAX; ++k) {
        const uint8_t st = p[FG_AB_KS_OFF_STATES + k];
        ok &= (st <= FG_KEY_REVOKED) ? 1u : 0u;
        ok &= (st != FG_KEY_EMPTY || fg__bytes_zero(p + FG_AB_KS_OFF_KEYS + FG_ED25519_KEY_SIZE * k,
                                                    FG_ED25519_KEY_SIZE) != 0u) ? 1u : 0u;
        active += (st == FG_KEY_ACTIVE) ? 1u : 0u;
        ks->state[k] = st;
        for (i = 0u; i < FG_ED25519_KEY_SIZE; ++i) {
            ks->keys[k][i] = p[FG_AB_KS_OFF_KEYS + FG_ED25519_KEY_SIZE * k + i];
        }
    }
    ks->epoch = fg_le32_read(p + FG_AB_KS_OFF_EPOCH);
    *seq = fg_le32_read(p + FG_AB_KS_OFF_SEQ);
    return (ok != 0u && active > 0u) ? 1u : 0u;
}

/* What a record sector holds at slot idx, records being read in order from slot 0: the end of the log (the
 * slot's first word is erased: records are programmed first word first and appended at the end, so
 * nothing valid follows), a commit record (one slot), a key-set record (FG_AB_KEYSET_SLOTS slots from its
 * first word on, complete or torn: an appended record never overlaps it), or junk (a torn record: one
 * slot). Reading stops at the end, so a scan costs the records written, not the sector's size. */
#define FG__AB_ITEM_END 0u
#define FG__AB_ITEM_COMMIT 1u
#define FG__AB_ITEM_KEYSET 2u
#define FG__AB_ITEM_JUNK 3u

static uint32_t fg__ab_item(const fg_ab_t *ab, uint32_t sector, uint32_t idx, uint32_t *span)
{
    const uint32_t w = fg_le32_read(fg__ab_record_ptr(ab, sector, idx));
    const uint32_t left = fg__ab_records_per_sector(ab) - idx;
    *span = 1u;
    if (w == FG_AB_KEYSET_MAGIC) {
        *span = (left < FG_AB_KEYSET_SLOTS) ? left : FG_AB_KEYSET_SLOTS;
        return FG__AB_ITEM_KEYSET;
    }
    if (w == FG_AB_RECORD_MAGIC) {
        return FG__AB_ITEM_COMMIT;
    }
    return (w == 0xFFFFFFFFu) ? FG__AB_ITEM_END : FG__AB_ITEM_JUNK;
}

/* 1 if record r passes the filter: its state (or FG_AB_ANY_STATE / FG_AB_EVERY_STATE), its slot (or
 * FG_AB_ANY_SLOT). */
static uint32_t fg__ab_record_matches(const fg_ab_record_t *r, uint32_t state, uint32_t slot)
{
    const uint32_t image = (r->state != FG_AB_STATE_ERASED) ? (uint32_t)1u : (uint32_t)0u;
    const uint32_t st = (state == FG_AB_EVERY_STATE || r->state == state || (state == FG_AB_ANY_STATE && image != 0u))
                            ? (uint32_t)1u : (uint32_t)0u;
    return (st != 0u && (slot == FG_AB_ANY_SLOT || r->slot == slot)) ? 1u : 0u;
}

/* Newest commit record of one sector with seq < below that passes the filter (state, slot); 1 if found. */
static uint32_t fg__ab_sector_best(const fg_ab_t *ab, uint32_t sector, uint32_t below, uint32_t state, uint32_t slot,
                                   fg_ab_record_t *best)
{
    uint32_t i, span, kind, found = 0u;
    fg_ab_record_t r;
    for (i = 0u; i < fg__ab_records_per_sector(ab); i += span) {
        kind = fg__ab_item(ab, sector, i, &span);
        if (kind == FG__AB_ITEM_END) {
            break;
        }
        if (kind == FG__AB_ITEM_COMMIT && fg__ab_record_decode(fg__ab_record_ptr(ab, sector, i), &r) != 0u &&
            r.seq < below && fg__ab_record_matches(&r, state, slot) != 0u && (found == 0u || r.seq > best->seq)) {
            *best = r;
            found = 1u;
        }
    }
    return found;
}

/* Newest commit record of both sectors with seq < below that passes the filter (state, slot); 1 if found. */
static uint32_t fg__ab_find(const fg_ab_t *ab, uint32_t below, uint32_t state, uint32_t slot, fg_ab_record_t *best)
{
    fg_ab_record_t r1;
    const uint32_t f0 = fg__ab_sector_best(ab, 0u, below, state, slot, best);
    const uint32_t f1 = fg__ab_sector_best(ab, 1u, below, state, slot, &r1);
    if (f1 != 0u && (f0 == 0u || r1.seq > best->seq)) {
        *best = r1;
    }
    return f0 | f1;
}

/* The newest complete key-set record of both sectors: 1 and *ks, *seq and where it is (*sector, *idx). */
static uint32_t fg__ab_keyset_find(const fg_ab_t *ab, fg_keyset_t *ks, uint32_t *seq, uint32_t *sector,
                                   uint32_t *idx)
{
    uint32_t sec, i, span, kind, s, found = 0u;
    fg_keyset_t k;
    for (sec = 0u; sec < 2u; ++sec) {
        for (i = 0u; i < fg__ab_records_per_sector(ab); i += span) {
            kind = fg__ab_item(ab, sec, i, &span);
            if (kind == FG__AB_ITEM_END) {
                break;
            }
            if (kind == FG__AB_ITEM_KEYSET && span == FG_AB_KEYSET_SLOTS &&
                fg__ab_keyset_decode(fg__ab_record_ptr(ab, sec, i), &k, &s) != 0u && (found == 0u || s > *seq)) {
                *ks = k;
                *seq = s;
                *sector = sec;
                *idx = i;
                found = 1u;
            }
        }
    }
    return found;
}

/* Highest security counter of a valid CONFIRMED record in either sector (0: none). Confirmed
 * counters only increase, so the newest CONFIRMED record (the one compaction keeps) holds it. */
static uint32_t fg__ab_floor(const fg_ab_t *ab)
{
    uint32_t sector, i, span, kind, floor = 0u;
    fg_ab_record_t r;
    for (sector = 0u; sector < 2u; ++sector) {
        for (i = 0u; i < fg__ab_records_per_sector(ab); i += span) {
            kind = fg__ab_item(ab, sector, i, &span);
            if (kind == FG__AB_ITEM_END) {
                break;
            }
            if (kind == FG__AB_ITEM_COMMIT && fg__ab_record_decode(fg__ab_record_ptr(ab, sector, i), &r) != 0u &&
                r.state == FG_AB_STATE_CONFIRMED && r.security_counter > floor) {
                floor = r.security_counter;
            }
        }
    }
    return floor;
}

/* Slot index after the last record (complete or torn) of a sector: where the next one goes. */
static uint32_t fg__ab_sector_fill(const fg_ab_t *ab, uint32_t sector)
{
    uint32_t i, span;
    for (i = 0u; i < fg__ab_records_per_sector(ab); i += span) {
        if (fg__ab_item(ab, sector, i, &span) == FG__AB_ITEM_END) {
            return i;
        }
    }
    return fg__ab_records_per_sector(ab);
}

/* Seq of the newest record (commit or key set) of a sector; 1 if it holds one. */
static uint32_t fg__ab_sector_newest(const fg_ab_t *ab, uint32_t sector, uint32_t *seq)
{
    fg_ab_record_t r;
    fg_keyset_t ks;
    uint32_t s = 0u, sec = 0u, idx = 0u, found = fg__ab_sector_best(ab, sector, FG_AB_SEQ_ANY, FG_AB_EVERY_STATE,
                                                                     FG_AB_ANY_SLOT, &r);
    *seq = (found != 0u) ? r.seq : 0u;
    if (fg__ab_keyset_find(ab, &ks, &s, &sec, &idx) != 0u && sec == sector && (found == 0u || s > *seq)) {
        *seq = s;
        found = 1u;
    }
    return found;
}

/* Sector to append to: the one holding the newest record (on a tie the one with room). */
static uint32_t fg__ab_current_sector(const fg_ab_t *ab)
{
    uint32_t s0 = 0u, s1 = 0u;
    const uint32_t f0 = fg__ab_sector_newest(ab, 0u, &s0);
    const uint32_t f1 = fg__ab_sector_newest(ab, 1u, &s1);
    if (f1 != 0u && (f0 == 0u || s1 > s0)) {
        return 1u;
    }
    if (f1 != 0u && f0 != 0u && s1 == s0) {
        return (fg__ab_sector_fill(ab, 0u) < fg__ab_records_per_sector(ab)) ? 0u : 1u;
    }
    return 0u;
}

static uint32_t fg__ab_record_addr(const fg_ab_t *ab, uint32_t sector, uint32_t idx)
{
    return ab->map.record[sector] + idx * FG_AB_RECORD_SIZE;
}

/* Where a record of `slots` slots goes: after the current sector's last record or, when it does not
 * fit, in the other sector after compaction (erase it, copy the newest CONFIRMED commit record, the
 * ERASED record that voids it if its slot was erased since and, unless the new record is a key set
 * itself, the newest key-set record). */
static fg_status_t fg__ab_room(fg_ab_t *ab, uint32_t slots, uint32_t new_keyset, uint32_t *sector, uint32_t *idx)
{
    fg_ab_record_t keep, gone;
    fg_keyset_t ks;
    uint8_t buf[FG_AB_RECORD_SIZE];
    uint32_t s = 0u, ks_sector = 0u, ks_idx = 0u;
    fg_status_t st;
    *sector = fg__ab_current_sector(ab);
    *idx = fg__ab_sector_fill(ab, *sector);
    if (*idx + slots <= fg__ab_records_per_sector(ab)) {
        return FG_OK;
    }
    *sector = 1u - *sector;
    *idx = 0u;
    st = fg__ab_erase(ab, ab->map.record[*sector]);
    if (st == FG_OK && fg__ab_find(ab, FG_AB_SEQ_ANY, FG_AB_STATE_CONFIRMED, FG_AB_ANY_SLOT, &keep) != 0u) {
        fg__ab_record_encode(&keep, buf);
        st = fg__ab_program(ab, fg__ab_record_addr(ab, *sector, *idx), buf, FG_AB_RECORD_SIZE);
        *idx += 1u;
        if (st == FG_OK && fg__ab_find(ab, FG_AB_SEQ_ANY, FG_AB_STATE_ERASED, keep.slot, &gone) != 0u &&
            gone.seq > keep.seq) {
            fg__ab_record_encode(&gone, buf);
            st = fg__ab_program(ab, fg__ab_record_addr(ab, *sector, *idx), buf, FG_AB_RECORD_SIZE);
            *idx += 1u;
        }
    }
    if (st == FG_OK && new_keyset == 0u && fg__ab_keyset_find(ab, &ks, &s, &ks_sector, &ks_idx) != 0u) {
        st = fg__ab_program(ab, fg__ab_record_addr(ab, *sector, *idx), fg__ab_record_ptr(ab, ks_sector, ks_idx),
                              FG_AB_KS_SIZE); /* the record's own bytes, from the other sector */
        *idx += FG_AB_KEYSET_SLOTS;
    }
    return st;
}

/* Append a commit record (seq assigned here), compacting into the other sector when full. */
static fg_status_t fg__ab_record_append(fg_ab_t *ab, fg_ab_record_t *r)
{
    uint8_t buf[FG_AB_RECORD_SIZE];
    uint32_t sector, idx;
    fg_status_t st = fg__ab_room(ab, 1u, 0u, &sector, &idx);
    r->seq = ab->next_seq++;
    if (st == FG_OK) {
        fg__ab_record_encode(r, buf);
        st = fg__ab_program(ab, fg__ab_record_addr(ab, sector, idx), buf, FG_AB_RECORD_SIZE);
    }
    return st;
}

/* 1 if an ERASED record newer than rec names rec's slot: the slot was erased after rec was written. */
static uint32_t fg__ab_voided(const fg_ab_t *ab, const fg_ab_record_t *rec)
{
    fg_ab_record_t gone;
    return (fg__ab_find(ab, FG_AB_SEQ_ANY, FG_AB_STATE_ERASED, rec->slot, &gone) != 0u && gone.seq > rec->seq) ? 1u
                                                                                                            : 0u;
}

/* Before a slot's first erase: an ERASED record for it, if a record that is not voided yet names it. */
static fg_status_t fg__ab_void_slot(fg_ab_t *ab, uint32_t slot)
{
    fg_ab_record_t r;
    if (fg__ab_find(ab, FG_AB_SEQ_ANY, FG_AB_ANY_STATE, slot, &r) == 0u || fg__ab_voided(ab, &r) != 0u) {
        return FG_OK;
    }
    r.state = FG_AB_STATE_ERASED;
    r.image_len = 0u;
    r.image_crc = 0u;
    r.n_blobs = 0u;
    r.security_counter = 0u;
    return fg__ab_record_append(ab, &r);
}

/* Append a key-set record (one program call: a power cut leaves it torn, its CRC fails). */
static fg_status_t fg__ab_keyset_append(fg_ab_t *ab, const fg_keyset_t *ks)
{
    uint8_t buf[FG_AB_KS_SIZE];
    uint32_t sector, idx;
    fg_status_t st = fg__ab_room(ab, FG_AB_KEYSET_SLOTS, 1u, &sector, &idx);
    const uint32_t seq = ab->next_seq++;
    if (st == FG_OK) {
        fg__ab_keyset_encode(ks, seq, buf);
        st = fg__ab_program(ab, fg__ab_record_addr(ab, sector, idx), buf, FG_AB_KS_SIZE);
    }
    return st;
}

/* ------------------------------------------------------------------------------ OTP floor */

/* Highest counter of a valid OTP floor entry (0: none, or no OTP area). */
static uint32_t fg__ab_otp_floor(const fg_flash_t *otp)
{
    uint32_t off, floor = 0u;
    if (otp == NULL) {
        return 0u;
    }
    for (off = 0u; off + FG_AB_OTP_SIZE <= otp->size; off += FG_AB_OTP_SIZE) {
        const uint32_t c = fg_le32_read(otp->mem + off + FG_AB_OTP_OFF_COUNTER);
        if (fg_le32_read(otp->mem + off + FG_AB_OTP_OFF_CHECK) == ~c && c > floor) {
            floor = c;
        }
    }
    return floor;
}

/* Program an OTP floor entry for release counter c if it is above the OTP floor (the next erased
 * entry; none left: nothing, the flash floor still holds). */
static fg_status_t fg__ab_otp_raise(fg_ab_t *ab, uint32_t c)
{
    fg_flash_t *otp = ab->flash->otp;
    uint8_t e[FG_AB_OTP_SIZE];
    uint32_t off, i, erased;
    if (otp == NULL || c <= ab->otp_floor) {
        return FG_OK;
    }
    for (off = 0u; off + FG_AB_OTP_SIZE <= otp->size; off += FG_AB_OTP_SIZE) {
        erased = 1u;
        for (i = 0u; i < FG_AB_OTP_SIZE; ++i) {
            erased &= (otp->mem[off + i] == 0xFFu) ? 1u : 0u;
        }
        if (erased != 0u) {
            fg__le32_write(e + FG_AB_OTP_OFF_COUNTER, c);
            fg__le32_write(e + FG_AB_OTP_OFF_CHECK, ~c);
            if (fg_flash_program(otp, off, e, FG_AB_OTP_SIZE) != FG_OK) {
                return FG_ERR_FLASH;
            }
            ab->otp_floor = c;
            return FG_OK;
        }
    }
    return FG_OK;
}

/* ------------------------------------------------------------------------------ verification */

/* Start checking the len-byte image at img (4-byte aligned) against the base and the trust of ab, every blob's
 * counter >= min_counter; presigned: its signatures were verified when it was committed (fg_ab.h "Validated
 * once"). */
static void fg__ab_verify_init(const fg_ab_t *ab, fg_ab_verify_t *v, const uint8_t *img, uint32_t len,
                               uint32_t min_counter, uint32_t presigned)
{
    uint32_t i;
    v->ab = ab;
    v->img = img;
    v->len = len;
    v->off = 0u;
    v->blen = 0u;
    v->prev_len = 0u;
    v->release = 0u;
    v->counter = 0u;
    v->n_blobs = 0u;
    v->presigned = presigned;
    v->phase = FG_AB_VERIFY_NEXT;
    v->steps = 0u;
    v->writes = ab->writes;
    v->status = FG_OK;
    v->abi = ab->abi;
    v->abi.min_security_counter = min_counter;
    v->totals = ab->base_totals;
    for (i = 0u; i < ab->n_base; ++i) {
        v->segs[i] = ab->segs[i];
        v->bands[i] = (uint8_t)FG_BAND_ANY;
    }
    fg_segment_signature_begin(&v->sig, NULL, 0u, NULL); /* no verdict yet */
}

static void fg__ab_verify_stop(fg_ab_verify_t *v, fg_status_t st)
{
    v->status = st;
    v->phase = FG_AB_VERIFY_DONE;
}

/* The next blob: its length and room, then its signature job (none for a presigned image). At the end of the
 * image: a whole release (FG_ERR_RELEASE: a prefix, or nothing). */
static void fg__ab_verify_next(fg_ab_verify_t *v)
{
    const uint8_t *blob = v->img + v->off;
    if (v->off == v->len) {
        fg__ab_verify_stop(v, (v->n_blobs == v->release && v->n_blobs > 0u) ? FG_OK : FG_ERR_RELEASE);
        return;
    }
    v->blen = fg_blob_length(blob, v->len - v->off);
    if (v->blen == 0u || v->blen > v->len - v->off) {
        fg__ab_verify_stop(v, FG_ERR_LENGTH);
    } else if (v->ab->n_base + v->n_blobs >= FG_AB_MAX_SEGS) {
        fg__ab_verify_stop(v, FG_ERR_BUDGET);
    } else if (v->presigned != 0u) {
        v->phase = FG_AB_VERIFY_CHECK;
    } else {
        fg_segment_signature_begin(&v->sig, blob, v->blen, &v->abi);
        v->phase = FG_AB_VERIFY_SIG;
    }
}

/* Blob j (= n_blobs) with its signature's verdict: validated with running totals, then the release rules
 * (RELEASE: blob j is seq j + 1 of one release of n_blobs blobs under one counter, naming blob j - 1 by its
 * signature). */
static void fg__ab_verify_blob(fg_ab_verify_t *v)
{
    const uint8_t *blob = v->img + v->off;
    const uint32_t j = v->n_blobs, at = v->ab->n_base + v->n_blobs;
    uint8_t link[FG_BLOB_LINK_SIZE];
    fg_status_t st = fg_segment_validate_signed(blob, v->blen, &v->abi, &v->totals, &v->segs[at],
                                                (v->presigned != 0u) ? FG_OK : v->sig.status);
    if (st == FG_OK && (fg_blob_seq(blob) != j + 1u ||
                        (j > 0u && (fg_blob_n_blobs(blob) != v->release || fg_blob_counter(blob) != v->counter)))) {
        st = FG_ERR_RELEASE; /* out of order, or a blob of another release */
    }
    if (st == FG_OK && j > 0u) {
        fg_blob_link(blob - v->prev_len, v->prev_len, link);
        if (fg__bytes_equal(blob + FG_BLOB_OFF_PREV_SIG, link, FG_BLOB_LINK_SIZE) == 0u) {
            st = FG_ERR_RELEASE; /* it names another predecessor: a mix of releases */
        }
    }
    if (st != FG_OK) {
        fg__ab_verify_stop(v, st);
    } else {
        v->phase = FG_AB_VERIFY_TEST;
    }
}

/* Blob j's self-tests on the base + the blobs so far (its own segment last); then the next blob. */
static void fg__ab_verify_tests(fg_ab_verify_t *v)
{
    const uint8_t *blob = v->img + v->off;
    const uint32_t j = v->n_blobs, at = v->ab->n_base + v->n_blobs;
    const fg_status_t st = fg_segment_selftest(blob, v->segs, at + 1u, v->totals.total_weight);
    if (st != FG_OK) {
        fg__ab_verify_stop(v, st);
        return;
    }
    v->release = fg_blob_n_blobs(blob);
    v->counter = fg_blob_counter(blob);
    v->bands[at] = (uint8_t)fg_blob_band(blob);
    v->prev_len = v->blen;
    v->off += v->blen;
    v->n_blobs = j + 1u;
    v->phase = FG_AB_VERIFY_NEXT;
}

uint32_t fg_ab_verify_step(fg_ab_verify_t *v)
{
    if (v == NULL || v->ab == NULL) {
        return 1u;
    }
    if (v->phase != FG_AB_VERIFY_DONE) {
        v->steps += 1u;
    }
    if (v->phase == FG_AB_VERIFY_NEXT) {
        fg__ab_verify_next(v);
    } else if (v->phase == FG_AB_VERIFY_SIG) {
        if (fg_ed25519_job_step(&v->sig) != 0u) {
            v->phase = FG_AB_VERIFY_CHECK;
        }
    } else if (v->phase == FG_AB_VERIFY_CHECK) {
        fg__ab_verify_blob(v);
    } else if (v->phase == FG_AB_VERIFY_TEST) {
        fg__ab_verify_tests(v);
    } else {
        /* done: the verdict stays */
    }
    return (v->phase == FG_AB_VERIFY_DONE) ? 1u : 0u;
}

/* The whole check in one call (install, boot): its status. */
static fg_status_t fg__ab_verify_run(fg_ab_verify_t *v)
{
    while (fg_ab_verify_step(v) == 0u) {
    }
    return v->status;
}

/* Check the image a record describes, in its slot (boot): length, image CRC, then every blob, none below the
 * OTP floor; its signatures again unless the record's slot was never erased since the record was written (the
 * bytes whose CRC it holds were verified then) or the build validates at every boot. */
static fg_status_t fg__ab_load(const fg_ab_t *ab, const fg_ab_record_t *rec, fg_ab_verify_t *v)
{
    const uint8_t *img = ab->flash->mem + fg__ab_slot_addr(ab, rec->slot);
    uint32_t presigned = (fg__ab_voided(ab, rec) == 0u) ? (uint32_t)1u : (uint32_t)0u;
#if defined(FG_AB_VALIDATE_EVERY_BOOT)
    presigned = 0u;
#endif
    if (rec->slot > 1u || rec->image_len == 0u || rec->image_len > fg__ab_slot_bytes(ab)) {
        return FG_ERR_LENGTH;
    }
    if (fg_crc32_update(0u, img, rec->image_len) != rec->image_crc) {
        return FG_ERR_CRC;
    }
    fg__ab_verify_init(ab, v, img, rec->image_len, (ab->otp_floor > 1u) ? ab->otp_floor : 1u, presigned);
    v->rec = *rec;
    return fg__ab_verify_run(v);
}

/* Make the image v checked (its record v->rec) the running model. */
static void fg__ab_activate(fg_ab_t *ab, const fg_ab_verify_t *v)
{
    uint32_t i;
    for (i = ab->n_base; i < ab->n_base + v->n_blobs; ++i) {
        ab->segs[i] = v->segs[i];
        ab->bands[i] = v->bands[i];
    }
    ab->n_segs = ab->n_base + v->n_blobs;
    ab->totals = v->totals;
    ab->active = v->rec;
}

/* 1 if [a, a + na) and [b, b + nb) do not overlap. */
static uint32_t fg__ab_apart(uint32_t a, uint32_t na, uint32_t b, uint32_t nb)
{
    return (a >= b + nb || b >= a + na) ? 1u : 0u;
}

/* FG_OK if map fits the flash's geometry (fg_ab_map_t), else FG_ERR_BUDGET. */
static fg_status_t fg__ab_map_check(const fg_flash_t *fl, const fg_ab_map_t *m)
{
    const uint32_t rb = fg_flash_sector_bytes(fl, m->record[0]);
    const uint32_t sb = m->slot_bytes;
    uint32_t ok = 0u;
    if (rb >= (FG_AB_KEYSET_SLOTS + 3u) * FG_AB_RECORD_SIZE && rb % FG_AB_RECORD_SIZE == 0u &&
        fg_flash_sector_bytes(fl, m->record[1]) == rb && sb > 0u && fg_flash_whole_sectors(fl, m->slot[0], sb) != 0u &&
        fg_flash_whole_sectors(fl, m->slot[1], sb) != 0u) {
        ok = 1u;
    }
    if (ok != 0u) {
        ok = fg__ab_apart(m->record[0], rb, m->record[1], rb) & fg__ab_apart(m->slot[0], sb, m->slot[1], sb) &
             fg__ab_apart(m->record[0], rb, m->slot[0], sb) & fg__ab_apart(m->record[0], rb, m->slot[1], sb) &
             fg__ab_apart(m->record[1], rb, m->slot[0], sb) & fg__ab_apart(m->record[1], rb, m->slot[1], sb);
    }
    return (ok != 0u) ? FG_OK : FG_ERR_BUDGET;
}

fg_status_t fg_ab_boot(fg_ab_t *ab, fg_flash_t *flash, uint32_t slot_sectors, const fg_abi_t *abi,
                       const fg_segment_t *base, uint32_t n_base)
{
    fg_ab_map_t map;
    fg_status_t st;
    if (flash == NULL) {
        return FG_ERR_NULL;
    }
    if (slot_sectors == 0u || flash->sectors != NULL || flash->sector_size == 0u ||
        flash->size / flash->sector_size < 2u + 2u * slot_sectors) {
        return FG_ERR_BUDGET; /* uniform sectors only: a table of sectors needs fg_ab_boot_map */
    }
    map.record[0] = 0u;
    map.record[1] = flash->sector_size;
    map.slot[0] = 2u * flash->sector_size;
    map.slot[1] = (2u + slot_sectors) * flash->sector_size;
    map.slot_bytes = slot_sectors * flash->sector_size;
    st = fg_ab_boot_map(ab, flash, &map, abi, base, n_base);
    if (ab != NULL && st == FG_OK) {
        ab->slot_sectors = slot_sectors;
    }
    return st;
}

fg_status_t fg_ab_boot_map(fg_ab_t *ab, fg_flash_t *flash, const fg_ab_map_t *map, const fg_abi_t *abi,
                           const fg_segment_t *base, uint32_t n_base)
{
    fg_ab_verify_t v;
    fg_ab_record_t rec;
    uint32_t i, found;
    if (ab == NULL || flash == NULL || flash->mem == NULL || map == NULL || abi == NULL || base == NULL) {
        return FG_ERR_NULL;
    }
    if (n_base == 0u || n_base >= FG_AB_MAX_SEGS || flash->prog_unit == 0u ||
        FG_AB_RECORD_SIZE % flash->prog_unit != 0u || fg__ab_map_check(flash, map) != FG_OK ||
        (flash->otp != NULL && (flash->otp->mem == NULL || flash->otp->prog_unit == 0u ||
                                FG_AB_OTP_SIZE % flash->otp->prog_unit != 0u))) {
        return FG_ERR_BUDGET;
    }
    ab->flash = flash;
    ab->slot_sectors = 0u;
    ab->map = *map;
    ab->record_bytes = fg_flash_sector_bytes(flash, map->record[0]);
    ab->abi = *abi;
    ab->n_base = n_base;
    ab->base_totals.n_trees = 0u;
    ab->base_totals.total_weight = 0u;
    ab->base_totals.leaf_mass = 0u;
    for (i = 0u; i < n_base; ++i) {
        ab->segs[i] = base[i];
        ab->bands[i] = (uint8_t)FG_BAND_ANY;
        fg_totals_add_segment(&ab->base_totals, &base[i]);
    }
    ab->n_segs = n_base;
    ab->totals = ab->base_totals;
    ab->active.slot = FG_AB_NO_SLOT;
    ab->active.seq = 0u;
    ab->trial = 0u;
    ab->boot = FG_AB_BOOT_BASE;
    ab->boot_presigned = 0u;
    ab->last_error = FG_OK;
    {
        uint32_t ks_seq = 0u, ks_sector = 0u, ks_idx = 0u;
        if (fg__ab_keyset_find(ab, &ab->keyset, &ks_seq, &ks_sector, &ks_idx) == 0u) {
            fg_keyset_root(abi, &ab->keyset);
        }
    }
    ab->abi.keyset = &ab->keyset;
    ab->otp_floor = fg__ab_otp_floor(flash->otp);
    ab->security_floor = fg__ab_floor(ab);
    if (ab->otp_floor > ab->security_floor) {
        ab->security_floor = ab->otp_floor; /* the record sectors lost a confirmed release: OTP remembers it */
    }
    {
        uint32_t s0 = 0u, s1 = 0u; /* the next record's seq: after the newest of either kind */
        (void)fg__ab_sector_newest(ab, 0u, &s0);
        (void)fg__ab_sector_newest(ab, 1u, &s1);
        ab->next_seq = ((s0 > s1) ? s0 : s1) + 1u;
    }
    found = fg__ab_find(ab, FG_AB_SEQ_ANY, FG_AB_ANY_STATE, FG_AB_ANY_SLOT, &rec);
    if (found != 0u && rec.state == FG_AB_STATE_TEST) {
        ab->boot = FG_AB_BOOT_ROLLBACK;
        found = fg__ab_find(ab, rec.seq, FG_AB_STATE_CONFIRMED, FG_AB_ANY_SLOT, &rec);
    }
    while (found != 0u) {
        fg_status_t st = fg__ab_load(ab, &rec, &v);
        if (st == FG_OK && (v.n_blobs != rec.n_blobs || v.counter != rec.security_counter)) {
            st = FG_ERR_STATE; /* the image is not the one its record committed */
        }
        if (st == FG_OK) {
            fg__ab_activate(ab, &v);
            ab->boot_presigned = v.presigned;
            if (ab->boot == FG_AB_BOOT_BASE) {
                ab->boot = FG_AB_BOOT_CONFIRMED;
            }
            return FG_OK;
        }
        ab->last_error = st;
        if (ab->boot != FG_AB_BOOT_ROLLBACK) {
            ab->boot = FG_AB_BOOT_FALLBACK;
        }
        found = fg__ab_find(ab, rec.seq, FG_AB_STATE_CONFIRMED, FG_AB_ANY_SLOT, &rec);
    }
    return FG_OK;
}

/* Erase the sectors an image of len bytes needs, program it (last unit padded with 0xFF), verify. */
static fg_status_t fg__ab_write_image(fg_ab_t *ab, uint32_t slot, const uint8_t *image, uint32_t len)
{
    const uint32_t base = fg__ab_slot_addr(ab, slot);
    const uint32_t unit = ab->flash->prog_unit;
    const uint32_t whole = len - len % unit;
    uint8_t tail[FG_AB_RECORD_SIZE];
    uint32_t a, i;
    fg_status_t st = fg__ab_void_slot(ab, slot);
    for (a = 0u; st == FG_OK && a < len; a += fg_flash_sector_bytes(ab->flash, base + a)) {
        st = fg__ab_erase(ab, base + a);
    }
    if (st == FG_OK && whole > 0u) {
        st = fg__ab_program(ab, base, image, whole);
    }
    if (st == FG_OK && whole < len) {
        for (i = 0u; i < unit; ++i) {
            tail[i] = (whole + i < len) ? image[whole + i] : 0xFFu;
        }
        st = fg__ab_program(ab, base + whole, tail, unit);
    }
    for (i = 0u; st == FG_OK && i < len; ++i) {
        if (ab->flash->mem[base + i] != image[i]) {
            st = FG_ERR_FLASH;
        }
    }
    return st;
}

/* Whether an image may be installed now (no trial running, counter not exhausted); FG_OK or the status. */
static fg_status_t fg__ab_install_ready(const fg_ab_t *ab)
{
    if (ab->trial != 0u) {
        return FG_ERR_STATE; /* confirm (or reboot) the running trial first */
    }
    if (ab->security_floor == 0xFFFFFFFFu) {
        return FG_ERR_ROLLBACK; /* counter exhausted: nothing can be newer */
    }
    return FG_OK;
}

/* Start fg_ab_install's checks of the len-byte image at img (in RAM, or already in the inactive slot): every
 * blob validated (counter above the floor) and self-tested on the base + the blobs before it; v->rec becomes its
 * TEST record. */
static void fg__ab_check_new_init(const fg_ab_t *ab, const uint8_t *img, uint32_t len, fg_ab_verify_t *v)
{
    fg__ab_verify_init(ab, v, img, len, ab->security_floor + 1u, 0u);
    v->rec.magic = FG_AB_RECORD_MAGIC;
    v->rec.seq = 0u;
    v->rec.slot = (ab->active.slot == 0u) ? (uint32_t)1u : (uint32_t)0u;
    v->rec.state = FG_AB_STATE_TEST;
    v->rec.image_len = len;
    v->rec.image_crc = 0u;
    v->rec.n_blobs = 0u;
    v->rec.security_counter = 0u;
}

static fg_status_t fg__ab_check_new(const fg_ab_t *ab, const uint8_t *img, uint32_t len, fg_ab_verify_t *v)
{
    fg__ab_check_new_init(ab, img, len, v);
    return fg__ab_verify_run(v);
}

/* Record and run as a trial the checked image now in slot v->rec.slot (v->segs point into it). */
static fg_status_t fg__ab_commit(fg_ab_t *ab, fg_ab_verify_t *v)
{
    fg_status_t st;
    v->rec.image_crc = fg_crc32_update(0u, ab->flash->mem + fg__ab_slot_addr(ab, v->rec.slot), v->rec.image_len);
    v->rec.n_blobs = v->n_blobs;
    v->rec.security_counter = v->counter;
    st = fg__ab_record_append(ab, &v->rec);
    if (st != FG_OK) {
        return ab->last_error = st;
    }
    fg__ab_activate(ab, v);
    ab->trial = 1u;
    return FG_OK;
}

fg_status_t fg_ab_install(fg_ab_t *ab, const uint8_t *image, uint32_t len)
{
    fg_ab_verify_t c;
    fg_status_t st;
    if (ab == NULL || ab->flash == NULL || image == NULL) {
        return FG_ERR_NULL;
    }
    st = fg__ab_install_ready(ab);
    if (st == FG_OK && (len == 0u || len > fg__ab_slot_bytes(ab))) {
        st = FG_ERR_BUDGET;
    }
    if (st == FG_OK && ((uintptr_t)image & 3u) != 0u) {
        st = FG_ERR_NULL;
    }
    /* Everything (signatures first) is checked in RAM before the inactive slot is erased, so a
     * refused image never costs the fallback image stored there. */
    if (st == FG_OK) {
        st = fg__ab_check_new(ab, image, len, &c);
    }
    if (st == FG_OK) {
        st = fg__ab_write_image(ab, c.rec.slot, image, len); /* erase, program, read back == image */
    }
    /* The decision is made on the bytes in flash, never on the caller's buffer: the same checks again,
     * so bytes that changed after the RAM check (a transport still filling it, DMA) are refused. */
    if (st == FG_OK) {
        st = fg__ab_check_new(ab, ab->flash->mem + fg__ab_slot_addr(ab, c.rec.slot), len, &c);
    }
    if (st != FG_OK) {
        return ab->last_error = st;
    }
    return fg__ab_commit(ab, &c);
}

/* ------------------------------------------------------------------------------ staging */

static fg_status_t fg__ab_stage_fail(fg_ab_t *ab, fg_ab_stage_t *s, fg_status_t st)
{
    if (s->status == FG_OK) {
        s->status = st;
    }
    s->open = 0u;
    return ab->last_error = s->status;
}

/* Erase the slot's sectors up to image byte end (exclusive). */
static fg_status_t fg__ab_stage_erase_to(fg_ab_t *ab, fg_ab_stage_t *s, uint32_t end)
{
    fg_status_t st = FG_OK;
    if (end > fg__ab_slot_bytes(ab)) {
        return FG_ERR_BUDGET;
    }
    while (st == FG_OK && s->erased < end) {
        const uint32_t at = fg__ab_slot_addr(ab, s->slot) + s->erased;
        st = fg__ab_erase(ab, at);
        s->erased += fg_flash_sector_bytes(ab->flash, at);
    }
    return st;
}

/* Program n bytes (whole units) at image offset off, erasing the sectors they reach first. */
static fg_status_t fg__ab_stage_program(fg_ab_t *ab, fg_ab_stage_t *s, uint32_t off, const uint8_t *src, uint32_t n)
{
    const fg_status_t st = fg__ab_stage_erase_to(ab, s, off + n);
    return (st == FG_OK) ? fg__ab_program(ab, fg__ab_slot_addr(ab, s->slot) + off, src, n) : st;
}

/* FG_OK if s is an open, healthy stage (else its status: sticky). */
static fg_status_t fg__ab_stage_usable(const fg_ab_stage_t *s)
{
    if (s->status != FG_OK) {
        return s->status;
    }
    return (s->open == FG_AB_STAGE_OPEN) ? FG_OK : FG_ERR_STATE;
}

fg_status_t fg_ab_stage_begin(fg_ab_t *ab, fg_ab_stage_t *s)
{
    fg_status_t st;
    if (ab == NULL || ab->flash == NULL || s == NULL) {
        return FG_ERR_NULL;
    }
    s->slot = (ab->active.slot == 0u) ? (uint32_t)1u : (uint32_t)0u; /* the inactive slot */
    s->pos = 0u;
    s->flushed = 0u;
    s->erased = 0u;
    s->hole = 0u;
    s->hole_len = 0u;
    s->open = FG_AB_STAGE_OPEN;
    s->status = FG_OK;
    st = fg__ab_install_ready(ab);
    if (st == FG_OK && ab->flash->prog_unit > FG_AB_STAGE_UNIT_MAX) {
        st = FG_ERR_BUDGET;
    }
    if (st == FG_OK) {
        st = fg__ab_void_slot(ab, s->slot); /* before its first erase: no record vouches for it any more */
    }
    if (st == FG_OK) {
        st = fg__ab_stage_erase_to(ab, s, 1u); /* the first sector: the slot is no longer a fallback */
    }
    return (st == FG_OK) ? FG_OK : fg__ab_stage_fail(ab, s, st);
}

fg_status_t fg_ab_stage_write(fg_ab_t *ab, fg_ab_stage_t *s, const uint8_t *data, uint32_t n)
{
    fg_status_t st;
    uint32_t unit;
    if (ab == NULL || s == NULL || (data == NULL && n > 0u)) {
        return FG_ERR_NULL;
    }
    st = fg__ab_stage_usable(s);
    if (st == FG_OK && n > fg__ab_slot_bytes(ab) - s->pos) {
        st = FG_ERR_BUDGET;
    }
    unit = ab->flash->prog_unit;
    while (st == FG_OK && n > 0u) {
        if (s->pos == s->flushed && n >= unit) { /* whole units straight from the caller's buffer */
            const uint32_t k = n - n % unit;
            st = fg__ab_stage_program(ab, s, s->pos, data, k);
            s->pos += k;
            s->flushed += k;
            data = &data[k];
            n -= k;
        } else {
            s->pend[s->pos - s->flushed] = *data;
            ++data;
            --n;
            ++s->pos;
            if (s->pos - s->flushed == unit) {
                st = fg__ab_stage_program(ab, s, s->flushed, s->pend, unit);
                s->flushed += unit;
            }
        }
    }
    return (st == FG_OK) ? FG_OK : fg__ab_stage_fail(ab, s, st);
}

fg_status_t fg_ab_stage_reserve(fg_ab_t *ab, fg_ab_stage_t *s, uint32_t n)
{
    fg_status_t st;
    if (ab == NULL || s == NULL) {
        return FG_ERR_NULL;
    }
    st = fg__ab_stage_usable(s);
    if (st == FG_OK && (n == 0u || s->pos != s->flushed || n % ab->flash->prog_unit != 0u || s->hole_len != 0u)) {
        st = FG_ERR_STATE;
    }
    if (st == FG_OK && n > fg__ab_slot_bytes(ab) - s->pos) {
        st = FG_ERR_BUDGET;
    }
    if (st == FG_OK) {
        st = fg__ab_stage_erase_to(ab, s, s->pos + n);
    }
    if (st != FG_OK) {
        return fg__ab_stage_fail(ab, s, st);
    }
    s->hole = s->pos;
    s->hole_len = n;
    s->pos += n;
    s->flushed += n;
    return FG_OK;
}

fg_status_t fg_ab_stage_fill(fg_ab_t *ab, fg_ab_stage_t *s, uint32_t off, const uint8_t *data, uint32_t n)
{
    fg_status_t st;
    if (ab == NULL || s == NULL || data == NULL) {
        return FG_ERR_NULL;
    }
    st = fg__ab_stage_usable(s);
    if (st == FG_OK && (s->hole_len == 0u || off != s->hole || n != s->hole_len)) {
        st = FG_ERR_STATE;
    }
    if (st == FG_OK) {
        st = fg__ab_stage_program(ab, s, off, data, n);
    }
    if (st != FG_OK) {
        return fg__ab_stage_fail(ab, s, st);
    }
    s->hole_len = 0u;
    return FG_OK;
}

const uint8_t *fg_ab_stage_bytes(const fg_ab_t *ab, const fg_ab_stage_t *s, uint32_t off, uint32_t *n)
{
    if (off < s->flushed) {
        *n = s->flushed - off;
        return ab->flash->mem + fg__ab_slot_addr(ab, s->slot) + off;
    }
    if (off < s->pos) {
        *n = s->pos - off;
        return &s->pend[off - s->flushed];
    }
    *n = 0u;
    return NULL;
}

fg_status_t fg_ab_stage_verify(fg_ab_t *ab, fg_ab_stage_t *s, fg_ab_verify_t *v)
{
    uint32_t i;
    fg_status_t st;
    if (ab == NULL || ab->flash == NULL || s == NULL || v == NULL) {
        return FG_ERR_NULL;
    }
    v->ab = NULL; /* no job until it is started below */
    st = fg__ab_stage_usable(s);
    if (st == FG_OK && (s->hole_len != 0u || s->pos == 0u || s->slot == ab->active.slot)) {
        st = FG_ERR_STATE; /* a reserved region never programmed, nothing staged, or the slot became active */
    }
    if (st == FG_OK && s->pos > s->flushed) { /* the last unit, padded with 0xFF */
        for (i = s->pos - s->flushed; i < ab->flash->prog_unit; ++i) {
            s->pend[i] = 0xFFu;
        }
        st = fg__ab_stage_program(ab, s, s->flushed, s->pend, ab->flash->prog_unit);
        s->flushed += ab->flash->prog_unit;
    }
    if (st == FG_OK) {
        st = fg__ab_install_ready(ab);
    }
    if (st != FG_OK) {
        return fg__ab_stage_fail(ab, s, st);
    }
    fg__ab_check_new_init(ab, ab->flash->mem + fg__ab_slot_addr(ab, s->slot), s->pos, v); /* on the bytes in flash */
    s->open = FG_AB_STAGE_VERIFYING;
    return FG_OK;
}

fg_status_t fg_ab_stage_finish(fg_ab_t *ab, fg_ab_stage_t *s, fg_ab_verify_t *v)
{
    fg_status_t st;
    if (ab == NULL || ab->flash == NULL || s == NULL || v == NULL) {
        return FG_ERR_NULL;
    }
    st = s->status;
    if (st == FG_OK && (s->open != FG_AB_STAGE_VERIFYING || v->ab != ab || v->phase != FG_AB_VERIFY_DONE ||
                        v->img != ab->flash->mem + fg__ab_slot_addr(ab, s->slot) || v->len != s->pos)) {
        st = FG_ERR_STATE; /* not this stage's finished verification */
    }
    if (st == FG_OK && v->writes != ab->writes) {
        st = FG_ERR_STATE; /* the A/B region was written during the verification: its verdict is void */
    }
    if (st == FG_OK && s->slot == ab->active.slot) {
        st = FG_ERR_STATE;
    }
    if (st == FG_OK) {
        st = fg__ab_install_ready(ab);
    }
    if (st == FG_OK) {
        st = v->status;
    }
    if (st != FG_OK) {
        return fg__ab_stage_fail(ab, s, st);
    }
    s->open = 0u;
    return fg__ab_commit(ab, v);
}

fg_status_t fg_ab_stage_commit(fg_ab_t *ab, fg_ab_stage_t *s)
{
    fg_ab_verify_t v;
    fg_status_t st = fg_ab_stage_verify(ab, s, &v);
    if (st != FG_OK) {
        return st;
    }
    (void)fg__ab_verify_run(&v);
    return fg_ab_stage_finish(ab, s, &v);
}

fg_status_t fg_ab_confirm(fg_ab_t *ab)
{
    fg_ab_record_t rec;
    fg_status_t st;
    if (ab == NULL || ab->flash == NULL) {
        return FG_ERR_NULL;
    }
    if (ab->trial == 0u) {
        return FG_ERR_STATE;
    }
    rec = ab->active;
    rec.state = FG_AB_STATE_CONFIRMED;
    st = fg__ab_record_append(ab, &rec);
    if (st == FG_OK) {
        ab->active = rec;
        ab->trial = 0u;
        ab->security_floor = rec.security_counter; /* > the old floor: install refused anything else */
        /* then the OTP floor, when the release (the high half) rose; a failure here leaves the flash
         * floor, which holds it, and the next confirm catches up */
        (void)fg__ab_otp_raise(ab, rec.security_counter & ~FG_AB_COUNTER_LOCAL_MASK);
    }
    return st;
}

fg_status_t fg_ab_rotate(fg_ab_t *ab, const uint8_t *rec, uint32_t len)
{
    fg_keyset_t next;
    fg_status_t st;
    if (ab == NULL || ab->flash == NULL || rec == NULL) {
        return FG_ERR_NULL;
    }
    if (ab->trial != 0u) {
        return ab->last_error = FG_ERR_STATE; /* confirm (or reboot) the running trial first */
    }
    st = fg_keyset_apply(&ab->abi, rec, len, &next);
    if (st == FG_OK) {
        st = fg__ab_keyset_append(ab, &next);
    }
    if (st != FG_OK) {
        return ab->last_error = st;
    }
    ab->keyset = next;
    return FG_OK;
}

const uint8_t *fg_ab_active_image(const fg_ab_t *ab, uint32_t *len)
{
    if (ab->active.slot == FG_AB_NO_SLOT) {
        *len = 0u;
        return NULL;
    }
    *len = ab->active.image_len;
    return ab->flash->mem + fg__ab_slot_addr(ab, ab->active.slot);
}

int32_t fg_ab_predict(const fg_ab_t *ab, const int16_t *x)
{
    return fg_forest_predict(ab->segs, ab->n_segs, ab->totals.total_weight, x);
}

void fg_ab_view(const fg_ab_t *ab, uint32_t band, fg_ab_view_t *out)
{
    uint32_t i, n = 0u, w = 0u;
    for (i = 0u; i < ab->n_segs; ++i) {
        if (band == FG_BAND_ANY || ab->bands[i] == FG_BAND_ANY || ab->bands[i] == band) {
            out->segs[n] = ab->segs[i];
            w += (uint32_t)ab->segs[i].weight * (uint32_t)ab->segs[i].n_trees;
            ++n;
        }
    }
    out->n_segs = n;
    out->total_weight = w;
    out->band = band;
}

int32_t fg_ab_view_predict(const void *view, const int16_t *x)
{
    const fg_ab_view_t *v = (const fg_ab_view_t *)view;
    return fg_forest_predict(v->segs, v->n_segs, v->total_weight, x);
}
