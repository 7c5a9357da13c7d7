/*
 * fg_ab.h - A/B activation of model-update images over a flash region (MCUboot-style).
 *
 * Flash layout: a map (fg_ab_map_t) of two record sectors and two slots inside the flash region, each
 * on sector boundaries of the flash's geometry (fg_flash.h: uniform sectors, or a part's table such as
 * the STM32F4's 16/64/128 KB sectors), e.g. records in two 16 KB sectors and slots of 128 KB sectors.
 * fg_ab_boot (uniform sectors S, slot_sectors K) uses the map
 *   [record sector 0][record sector 1][slot 0: K sectors][slot 1: K sectors]
 * An update image is one release: its segment blobs back to back (fg_segment.h), seq 1..n_blobs,
 * each naming its predecessor's signature (the release chain), all under one security counter and
 * for this unit. Install checks the image in RAM (so a refused image never erases the fallback in
 * the inactive slot), erases the inactive slot, programs the image, compares the read-back and then
 * decides on the bytes IN FLASH: every blob validated there (running totals from the base model,
 * signatures first), the release whole (FG_ERR_RELEASE: a prefix, a mix, a reordering), each blob's
 * self-tests run against base + blobs so far; only then it appends a commit record {seq, slot, image
 * length, image CRC, security counter, state TEST}; the new model runs as a trial, walked in flash.
 * Before the first erase of a slot that a record still names, an ERASED record for the slot is appended:
 * every older record of that slot is void from then on (its bytes are gone).
 * A buffer that changes after the RAM check (a transport still filling it, DMA) is refused from
 * flash. fg_ab_confirm() appends a CONFIRMED record. At boot the record with the highest seq wins:
 * CONFIRMED -> that image; TEST (not confirmed) -> rolled back to the latest CONFIRMED image that
 * still validates; none -> base model only. Records are CRC'd and written last; a torn record fails
 * its CRC and is ignored. A full record sector is compacted into the other one (erase, copy the
 * latest CONFIRMED record, the ERASED record voiding it if any, and the latest key-set record, then
 * append). Boot never writes flash.
 * Segments point into flash (zero copy); the active slot is never erased while in use.
 *
 * Trusted keys (docs/trust.md): the device starts from the root key of fg_abi_t.public_key (the trust
 * header); fg_ab_rotate() applies a signed rotation record (fg_keyset_apply: signed by an active key
 * and by the new key, for this unit, a higher epoch) and appends a key-set record (160 bytes, five
 * record slots, one CRC: a torn one is ignored, the previous set stays). Boot takes the newest
 * key-set record; every image is validated against that set, so an image signed by a key revoked
 * since it was installed is refused at the next boot (FG_ERR_REVOKED) and the device falls back.
 *
 * Validated once (MCUboot's VALIDATE_PRIMARY_SLOT_ONCE, with the gap it leaves closed for the update path):
 * a commit record that no ERASED record voids names bytes that passed every check, signatures included,
 * when the record was written, and the slot was not erased since; boot then checks the image's CRC-32
 * against the record's, every blob's CRC, header, key (in the current key set: a key revoked since is
 * FG_ERR_REVOKED), counter (the OTP floor), base and unit, its tables and self-tests - everything but the
 * Ed25519 arithmetic (SHA-512 of the blob and the curve check, ~85 % of a validation on an M4,
 * docs/blob-format.md). So boot-to-update is bounded by the CRC pass and the structural checks. What it
 * does not catch: bytes changed in flash behind the firmware's back (a debugger, a code-execution flaw)
 * with both CRCs kept - a writer that could as well change the code; staged bytes never inherit a
 * verdict (their slot's records are void). -DFG_AB_VALIDATE_EVERY_BOOT verifies every signature at every
 * boot (fg_ab_t.boot_presigned says which path the last boot took).
 *
 * Verification in slices (the background loop's resumable API): fg_ab_stage_verify starts the staged
 * image's check, each fg_ab_verify_step does one bounded piece of it - the next blob's framing, at most
 * FG_ED25519_SLICE_BYTES of its SHA-512, its curve check (one double-scalar multiplication, the longest
 * step), its structural checks, or its self-tests - and fg_ab_stage_finish commits on the verdict. Any
 * write to the A/B region between the start and the finish (another stage, a record, a rotation) voids
 * the verdict (FG_ERR_STATE). fg_ab_stage_commit is the three back to back.
 *
 * Staging (fg_ab_stage_*, MCUboot's "write the download into the secondary slot, validate it in
 * place"): an image too large for RAM is streamed into the inactive slot in order (sectors erased as
 * the write reaches them, whole program units programmed as they fill, one region - e.g. a header
 * known last - reserved erased and programmed later), then fg_ab_stage_commit validates it FROM
 * FLASH with exactly fg_ab_install's checks before the TEST record. A refused or interrupted staging
 * leaves the running model unchanged, but it has erased the inactive slot: the older fallback image
 * that slot held is lost (the base model stays the last fallback). fg_ab_install checks in RAM
 * first and never costs it.
 *
 * Flash banks: every erase (slot sectors, and a record sector when the records are compacted) is
 * refused with FG_ERR_BANK, before anything is erased, if its bank is one the tick reads now - the
 * board's fg_flash_t.tick_banks or the active image's slot (fg_flash_sim.h; docs/personalise.md
 * "Flash stalls"), unless fg_flash_t.tick_hold reads nonzero (the tick holds the motor command at zero
 * in the device's safe window: the personaliser's deferred install, the clinic path's standstill hold,
 * fg_hold.h). Programming is not
 * refused: it stalls its bank for one program unit at a time.
 *
 * Anti-rollback: every blob of an image carries the same signed security counter. The highest
 * counter of a CONFIRMED record (security_floor) only rises when a confirm record is complete;
 * install refuses an image whose counter is not above it (FG_ERR_ROLLBACK: an older update, or
 * the same one again), across reboots. A power cut before the CONFIRMED record is complete
 * leaves the floor at the running model's counter. With an OTP area (fg_flash_t.otp), every confirm
 * that raises the release (the counter's high half) also programs an 8-byte OTP floor entry; boot
 * takes the floor as the larger of the two and refuses any image below the OTP floor, so erasing the
 * record sectors does not bring an older release back.
 */
#ifndef FG_AB_H
#define FG_AB_H

#include <stdint.h>

#include "fg_flash_sim.h"
#include "fg_runtime.h"
#include "fg_segment.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifndef FG_AB_MAX_SEGS
#define FG_AB_MAX_SEGS 16u /* base segments + update segments held in RAM descriptors */
#endif

/* BEGIN GENERATED records (forestgen.update.wireformat: python -m forestgen.update.wireformat --write) */
/* A/B commit record: 32 bytes, little-endian (forestgen.update.wireformat). */
#define FG_AB_REC_SIZE 32u
#define FG_AB_REC_OFF_MAGIC 0u /* 4 B u32: "FGCR" read as a little-endian uint32 */
#define FG_AB_REC_OFF_SEQ 4u /* 4 B u32: record sequence number (commit and key-set records share it) */
#define FG_AB_REC_OFF_IMAGE_LEN 8u /* 4 B u32: bytes of the image in the slot */
#define FG_AB_REC_OFF_IMAGE_CRC 12u /* 4 B u32: CRC-32 of the image */
#define FG_AB_REC_OFF_SLOT 16u /* 1 B u8: 0 or 1 */
#define FG_AB_REC_OFF_STATE 17u /* 1 B u8: 1 TEST, 2 CONFIRMED, 3 ERASED (older records of the slot are void) */
#define FG_AB_REC_OFF_N_BLOBS 18u /* 2 B u16: blobs of the image */
#define FG_AB_REC_OFF_SECURITY_COUNTER 20u /* 4 B u32: of every blob of the image */
#define FG_AB_REC_OFF_RESERVED 24u /* 4 B u32: 0 */
#define FG_AB_REC_OFF_CRC 28u /* 4 B u32: CRC-32 of bytes [0, 28) */

/* A/B key-set record: 160 bytes, little-endian (forestgen.update.wireformat). */
#define FG_AB_KS_SIZE 160u
#define FG_AB_KS_OFF_MAGIC 0u /* 4 B u32: "FGKS" read as a little-endian uint32 */
#define FG_AB_KS_OFF_SEQ 4u /* 4 B u32: record sequence number */
#define FG_AB_KS_OFF_EPOCH 8u /* 4 B u32: key-set epoch (0: the trust header's root key alone) */
#define FG_AB_KS_OFF_STATES 12u /* 4 B bytes: per key slot: 0 empty, 1 active, 2 revoked */
#define FG_AB_KS_OFF_RESERVED 16u /* 12 B bytes: 0 */
#define FG_AB_KS_OFF_CRC 28u /* 4 B u32: CRC-32 of bytes [0, 28) and [32, 160) */
#define FG_AB_KS_OFF_KEYS 32u /* 128 B bytes: the Ed25519 keys of the slots (empty slot: 0) */

/* OTP floor entry: 8 bytes, little-endian (forestgen.update.wireformat). */
#define FG_AB_OTP_SIZE 8u
#define FG_AB_OTP_OFF_COUNTER 0u /* 4 B u32: a confirmed release's security counter (low half 0) */
#define FG_AB_OTP_OFF_CHECK 4u /* 4 B u32: ~counter (a torn entry does not match) */
/* END GENERATED records */

#define FG_AB_RECORD_SIZE FG_AB_REC_SIZE /* one record slot of a record sector */
#define FG_AB_RECORD_MAGIC 0x52434746u /* "FGCR" */
#define FG_AB_KEYSET_MAGIC 0x534B4746u /* "FGKS" */
#define FG_AB_KEYSET_SLOTS (FG_AB_KS_SIZE / FG_AB_REC_SIZE) /* record slots a key-set record spans */
#define FG_AB_STATE_TEST 1u
#define FG_AB_STATE_CONFIRMED 2u
#define FG_AB_STATE_ERASED 3u /* the slot was erased: every older record of it is void */
#define FG_AB_NO_SLOT 0xFFFFFFFFu
#define FG_AB_COUNTER_LOCAL_MASK 0xFFFFu /* the security counter's low half: the device's own fits */

/* How the last boot chose its model. */
typedef enum {
    FG_AB_BOOT_BASE = 0,      /* no usable record: base model only */
    FG_AB_BOOT_CONFIRMED = 1, /* newest record is CONFIRMED and its image validated */
    FG_AB_BOOT_ROLLBACK = 2,  /* newest record was an unconfirmed TEST: older image (or base) */
    FG_AB_BOOT_FALLBACK = 3   /* newest CONFIRMED image failed validation: older image (or base) */
} fg_ab_boot_t;

typedef struct {
    uint32_t magic, seq, image_len, image_crc;
    uint32_t slot, state, n_blobs;
    uint32_t security_counter; /* of every blob in the image */
} fg_ab_record_t;

/* Where the records and slots are: offsets from fg_flash_t.mem. record[0], record[1] start one sector each
 * (both of the same size, a multiple of FG_AB_RECORD_SIZE); slot[0], slot[1] start runs of whole sectors of
 * exactly slot_bytes each; the four do not overlap (checked by fg_ab_boot_map: FG_ERR_BUDGET otherwise). */
typedef struct {
    uint32_t record[2];
    uint32_t slot[2];
    uint32_t slot_bytes;
} fg_ab_map_t;

typedef struct {
    fg_flash_t *flash;
    uint32_t slot_sectors; /* fg_ab_boot's K (0 after fg_ab_boot_map) */
    fg_ab_map_t map;
    uint32_t record_bytes; /* bytes of one record sector */
    fg_abi_t abi; /* its public_key, base_id, device_id and local_key must stay valid (static arrays, the
                   * provisioning area); abi.keyset points to keyset below (do not copy an fg_ab_t) */
    fg_segment_t segs[FG_AB_MAX_SEGS]; /* base segments, then the active image's segments */
    uint32_t n_base, n_segs;
    fg_totals_t base_totals, totals;
    fg_ab_record_t active; /* record of the running image; slot == FG_AB_NO_SLOT for base only */
    uint32_t trial;        /* 1 while running an installed image that is not confirmed */
    uint32_t next_seq;     /* seq of the next commit record */
    fg_ab_boot_t boot;     /* how the last boot chose */
    fg_status_t last_error; /* status of the last rejected image (boot or install) */
    uint32_t security_floor; /* highest security counter of a CONFIRMED record (0: none) */
    uint8_t bands[FG_AB_MAX_SEGS]; /* speed band of each segment (FG_BAND_*; base segments: FG_BAND_ANY) */
    fg_keyset_t keyset;      /* the trusted keys: the newest key-set record, else the root key */
    uint32_t otp_floor;      /* highest release counter of a valid OTP floor entry (0: none / no OTP) */
    uint32_t boot_presigned; /* 1: the last boot ran an image validated once (its signatures not verified again) */
    uint32_t writes;         /* erase and program operations so far (a verification spanning one is void) */
} fg_ab_t;

/* One model to walk: the active forest, or its base + the segments of one speed band. A view is a
 * copy of descriptors: it stays valid while the slot it points into is not erased (the next install
 * erases the other slot, so a view of the running image survives the install of its successor). */
typedef struct {
    fg_segment_t segs[FG_AB_MAX_SEGS];
    uint32_t n_segs, total_weight, band;
} fg_ab_view_t;

/* Boot: choose and validate the image to run (never writes flash). A usable model (at worst
 * the base) is always active afterwards; returns FG_ERR_NULL/BUDGET on a bad configuration (a record
 * sector must hold FG_AB_KEYSET_SLOTS + 3 records; an OTP area's program unit must divide 8). */
fg_status_t fg_ab_boot(fg_ab_t *ab, fg_flash_t *flash, uint32_t slot_sectors, const fg_abi_t *abi,
                       const fg_segment_t *base, uint32_t n_base);

/* fg_ab_boot over any map of the flash region (its geometry's sectors; see fg_ab_map_t). */
fg_status_t fg_ab_boot_map(fg_ab_t *ab, fg_flash_t *flash, const fg_ab_map_t *map, const fg_abi_t *abi,
                           const fg_segment_t *base, uint32_t n_base);

/* Install an image of len bytes into the inactive slot and run it as a trial (see above): checked in
 * RAM, written, and decided on the bytes in flash. On any failure the running model is unchanged and
 * the error is returned (a failure found only in flash has erased the inactive slot). */
fg_status_t fg_ab_install(fg_ab_t *ab, const uint8_t *image, uint32_t len);

/* Apply a key-rotation record (fg_keyset_apply) and store the new key set (a key-set record). FG_ERR_STATE
 * during a trial; on any failure the key set is unchanged. Blobs signed by a key it revokes are refused
 * from now on; the running image stays until the next boot. */
fg_status_t fg_ab_rotate(fg_ab_t *ab, const uint8_t *rec, uint32_t len);

#ifndef FG_AB_STAGE_UNIT_MAX
#define FG_AB_STAGE_UNIT_MAX 32u /* largest flash program unit staging supports */
#endif

/* An image being streamed into the inactive slot (fg_ab_stage_*). Image bytes [0, flushed) are
 * programmed (or reserved, still erased), [flushed, pos) wait in pend for their unit to fill. */
typedef struct {
    uint32_t slot;    /* the inactive slot being written */
    uint32_t pos;     /* image bytes written or reserved so far */
    uint32_t flushed; /* a multiple of the program unit */
    uint32_t erased;  /* slot bytes erased so far (whole sectors) */
    uint32_t hole, hole_len; /* the reserved region still to program (hole_len 0: none) */
    uint32_t open;    /* FG_AB_STAGE_OPEN from fg_ab_stage_begin, FG_AB_STAGE_VERIFYING from fg_ab_stage_verify
                       * (writes refused) to fg_ab_stage_finish, 0 closed */
    fg_status_t status; /* first failure (sticky: every later call returns it) */
    uint8_t pend[FG_AB_STAGE_UNIT_MAX];
} fg_ab_stage_t;

#define FG_AB_STAGE_OPEN 1u
#define FG_AB_STAGE_VERIFYING 2u

/* A verification of an image in progress (fg_ab_stage_verify, fg_ab_verify_step; ~1 KB: static storage). */
#define FG_AB_VERIFY_NEXT 0u  /* the next blob's framing, or the end of the image */
#define FG_AB_VERIFY_SIG 1u   /* its Ed25519 job */
#define FG_AB_VERIFY_CHECK 2u /* its checks with the verdict (fg_segment_validate_signed), the release rules */
#define FG_AB_VERIFY_TEST 3u  /* its self-tests */
#define FG_AB_VERIFY_DONE 4u
typedef struct {
    const fg_ab_t *ab;
    const uint8_t *img;
    uint32_t len;
    uint32_t off, blen;        /* the blob being checked: offset, length */
    uint32_t prev_len, release; /* the blob before it, the release's n_blobs */
    uint32_t counter, n_blobs; /* security counter of the release, blobs accepted */
    uint32_t presigned;        /* 1: signatures verified when the image was committed (boot, validated once) */
    uint32_t phase;            /* FG_AB_VERIFY_* */
    uint32_t steps;            /* slices run */
    uint32_t writes;           /* ab->writes at the start */
    fg_status_t status;        /* the verdict once phase is DONE */
    fg_abi_t abi;              /* the A/B layer's trust with this check's counter floor */
    fg_ed25519_job_t sig;
    fg_ab_record_t rec;        /* the record the image gets (install) or has (boot) */
    fg_segment_t segs[FG_AB_MAX_SEGS]; /* base segments, then the image's */
    uint8_t bands[FG_AB_MAX_SEGS];
    fg_totals_t totals;
} fg_ab_verify_t;

/* Start staging an image into the inactive slot (erases its first sector). FG_ERR_STATE during a
 * trial, FG_ERR_ROLLBACK when the counter is exhausted, FG_ERR_BUDGET if the program unit is larger
 * than FG_AB_STAGE_UNIT_MAX. */
fg_status_t fg_ab_stage_begin(fg_ab_t *ab, fg_ab_stage_t *s);

/* Append n bytes to the image (FG_ERR_BUDGET past the slot, FG_ERR_FLASH on a flash failure). */
fg_status_t fg_ab_stage_write(fg_ab_t *ab, fg_ab_stage_t *s, const uint8_t *data, uint32_t n);

/* Append n bytes left erased, to be programmed later with fg_ab_stage_fill (one region per image;
 * the image position and n must be multiples of the program unit: FG_ERR_STATE otherwise). */
fg_status_t fg_ab_stage_reserve(fg_ab_t *ab, fg_ab_stage_t *s, uint32_t n);

/* Program the reserved region (off, n must be exactly it). */
fg_status_t fg_ab_stage_fill(fg_ab_t *ab, fg_ab_stage_t *s, uint32_t off, const uint8_t *data, uint32_t n);

/* The staged bytes readable at image offset off (in flash, or still in the pending unit): a pointer
 * and *n contiguous bytes (NULL, 0 past the end). Reserved bytes read as erased until filled. */
const uint8_t *fg_ab_stage_bytes(const fg_ab_t *ab, const fg_ab_stage_t *s, uint32_t off, uint32_t *n);

/* Program the last unit (padded with 0xFF) and start validating the whole image from flash as fg_ab_install
 * does, into *v (writes to the stage are refused from now on). FG_OK, or the failure (the stage is closed). */
fg_status_t fg_ab_stage_verify(fg_ab_t *ab, fg_ab_stage_t *s, fg_ab_verify_t *v);

/* One bounded piece of a verification (see "Verification in slices"): 1 when the verdict is in v->status. */
uint32_t fg_ab_verify_step(fg_ab_verify_t *v);

/* After the last step: on a good verdict append the TEST record and run the image as a trial. On any failure
 * (the verdict, the A/B region written meanwhile, a trial started) the running model is unchanged and the
 * error is returned; the stage is closed either way. */
fg_status_t fg_ab_stage_finish(fg_ab_t *ab, fg_ab_stage_t *s, fg_ab_verify_t *v);

/* fg_ab_stage_verify, every step and fg_ab_stage_finish in one call. */
fg_status_t fg_ab_stage_commit(fg_ab_t *ab, fg_ab_stage_t *s);

/* Confirm the trial image (appends a CONFIRMED record); FG_ERR_STATE if there is no trial. */
fg_status_t fg_ab_confirm(fg_ab_t *ab);

/* The running image in flash (NULL and *len = 0 when only the base model runs). */
const uint8_t *fg_ab_active_image(const fg_ab_t *ab, uint32_t *len);

/* Output of the active model for one int16 input vector (check-free hot path). */
int32_t fg_ab_predict(const fg_ab_t *ab, const int16_t *x);

/* The active model for speed band `band`: base + the segments tagged `band` or FG_BAND_ANY;
 * band FG_BAND_ANY selects every segment (plain averaging, = fg_ab_predict). A subset of validated
 * segments keeps the accumulator bound (its W and leaf mass are at most the whole forest's). */
void fg_ab_view(const fg_ab_t *ab, uint32_t band, fg_ab_view_t *out);

/* Output of a view (an fg_control_model_t: pass the view as ctx to fg_control_set_model). */
int32_t fg_ab_view_predict(const void *view, const int16_t *x);

#ifdef __cplusplus
}
#endif

#endif /* FG_AB_H */
