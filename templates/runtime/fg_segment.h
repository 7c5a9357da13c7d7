/*
 * fg_segment.h - loader of runtime model-update blobs (C99, integer only, no malloc, no recursion).
 *
 * A blob (docs/blob-format.md, format version 3) carries one update segment: a 160-byte
 * little-endian header, the node words + roots that fg_runtime.h walks, self-test vectors, an
 * Ed25519 signature (RFC 8032, over header + payload + self-tests) and a CRC-32 trailer.
 * fg_segment_validate() checks EVERYTHING once, before use, and returns the FIRST failed check;
 * the signature is verified right after the fixed header and the CRC, before any other field is
 * trusted. On success the returned fg_segment_t points into the blob (zero copy), so the hot path
 * fg_forest_predict() stays check-free. forestgen.update.blob.validate_blob() is the Python mirror:
 * same checks, same order, same codes. The byte layouts (blob header, provisioning and rotation
 * records) are generated from forestgen.update.wireformat (the block marked below).
 *
 * Memory rule: the validator reads the blob only with byte loads (no alignment or aliasing
 * assumption, never outside [blob, blob + len) for any input bytes; fuzzed under ASan/UBSan). The
 * runtime walk then reads the node words in place as const uint32_t, so the blob must sit at a
 * 4-byte-aligned address in memory that may be read as uint32_t: a uint32_t array, or flash /
 * memory with no declared type (FG_ERR_NULL if misaligned).
 *
 * Signatures: Ed25519 verification uses Monocypher 4.0.3 (monocypher.c/.h next to this header,
 * fetched by install.sh, exported with the model) for the curve arithmetic and fg_sha512.h for the
 * hash, under strict rules (fg_ed25519_verify: canonical A, R and S, neither A nor R of small order,
 * the cofactored equation). The device trusts a key set (fg_keyset_t: the trust header's root key,
 * then the keys of signed rotation records, fg_ab.h); a blob names its key by id, a revoked key's
 * blobs are FG_ERR_REVOKED. Unsigned blobs (sig_kind 0) are refused with FG_ERR_UNSIGNED unless the
 * loader is compiled with -DFG_ALLOW_UNSIGNED_DEV (development builds only). Segments the device
 * fitted itself (sig_kind 2, docs/personalise.md) carry a keyed BLAKE2b-512 MAC (Monocypher
 * crypto_blake2b_keyed) under the board's secret 32-byte key (fg_abi_t.local_key: from the unit's
 * provisioning record, never in the image, never in a blob) in the same 64-byte trailer field,
 * checked at the same step as a signature. Every blob names the unit it is for (device_id, and
 * optionally its device class) and its release (n_blobs, seq, prev_sig: docs/blob-format.md).
 *
 * Check order (first failure wins):
 *   NULL      blob/abi/totals/out NULL, or blob not 4-byte aligned
 *   LENGTH    len < 164 (header + CRC)
 *   MAGIC     bytes 0..3 != "FGSB"
 *   VERSION   format version != 3
 *   LENGTH    header_size != 160 or total_len != len
 *   CRC       CRC-32 (IEEE, as zlib) of bytes [0, len-4) != last 4 bytes
 *   VERSION   unknown sig_kind / flags, layout > 2, layout_info != 0 unless layout 2 (or its top
 *             byte), band > 2, non-zero reserved bytes, origin_key_id set on a blob not of kind 2;
 *             built with FG_WALK_HEAP_ONLY (fg_runtime.h: no pair/pre-order walk): any blob that is
 *             not layout 2 with n_heap == n_trees
 *   UNSIGNED  sig_kind 0 and not built with FG_ALLOW_UNSIGNED_DEV
 *   LENGTH    signed (kind 1 or 2) but len < 228
 *   KEY       kind 1: key_id names no key of the trusted set (or the set holds no valid key);
 *             kind 2: no local key or key_id != fg_blob_local_key_id(local key)
 *   REVOKED   kind 1: key_id names a revoked key of the set
 *   SIGNATURE kind 1: strict Ed25519 check of the 64 bytes before the CRC over [0, len-68) fails;
 *             kind 2: those 64 bytes != keyed BLAKE2b-512 of [0, len-68) (constant-time compare)
 *   KEY / REVOKED  kind 2 with origin_key_id set: it names no key of the set / a revoked one
 *   ABI       abi_id or n_features differ from the base model's
 *   BASE      base_id differs from the compiled-in base model's identity
 *   DEVICE    the unit has no device id (not provisioned), device_id differs from it, or
 *             device_class is neither 0 nor the unit's class
 *   ROLLBACK  security_counter < max(1, abi->min_security_counter)
 *   RELEASE   n_blobs == 0, seq outside 1..n_blobs, or prev_sig zero iff seq != 1
 *   WEIGHT    n_trees == 0 or weight == 0
 *   LENGTH    n_nodes < n_trees, layout 2 with n_heap outside 1..n_trees, heap depth outside 2..10 or
 *             fewer words than the heap trees need, payload/tests/trailer lengths inconsistent with len
 *   SELFTEST  signed (kind 1 or 2) blob without self-test vectors
 *   DEPTH     declared max depth > min(abi->max_depth, FG_SEGMENT_MAX_DEPTH)
 *   LEAF      leaf_min > leaf_max
 *   BUDGET    n_nodes > abi->max_nodes, or total trees after > abi->max_total_trees
 *   OVERFLOW  2 * (mass + w*n*max|leaf|) + W_after > INT32_MAX or 2 * W_after > INT32_MAX
 *   layout 0 (pre-order):
 *   ROOT      roots[0] != 0, roots not strictly increasing, or a root >= n_nodes
 *   per tree, node by node in pre-order: FEATURE (internal f >= n_features or leaf f != 0),
 *             DEPTH (node below the depth limit), CHILD (r < 2, right child outside its own tree,
 *             not exactly after the left subtree, or nodes left unreachable), LEAF (leaf value
 *             outside [leaf_min, leaf_max]).
 *   layouts 1 (pair) and 2 (heap), exactly the exporter's encoding (docs/blob-format.md, "Layouts"):
 *   ROOT      layout 2: a per-tree layout byte not 1 or 2, non-zero padding, or not n_heap heap bytes
 *   DEPTH     layout 2: heap depth > the depth limit
 *   per heap tree, word by word: CHILD (pre-root, L != o + e + 2q + 1, a real node below a pad),
 *             FEATURE (a pad with c != 0, f >= n_features), DEPTH (no real node on the last level),
 *             then per leaf slot LEAF (out of range, or not the leaf it repeats below a pad)
 *   per pair tree in storage order, node by node in pre-order: CHILD (past the table, L != 2j + 1,
 *             a leaf not pointing to itself), FEATURE, DEPTH, LEAF; CHILD (words left after the
 *             trees); then ROOT (a pair root is not (start << 8) | levels of its walk position:
 *             roots sorted by depth, stable; levels = the pair's depth rounded up to even, >= 2).
 * An image (several blobs, one release) is checked by the A/B layer (fg_ab.c): RELEASE when the
 * blobs are not exactly seq 1..n_blobs of one release, each naming its predecessor's signature.
 */
#ifndef FG_SEGMENT_H
#define FG_SEGMENT_H

#include <stddef.h>
#include <stdint.h>

#include "fg_runtime.h"
#include "fg_sha512.h"
#include "monocypher.h"

#ifdef __cplusplus
extern "C" {
#endif

/* ---------------------------------------------------------------- little-endian reads */

static inline uint32_t fg_le32_read(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static inline uint16_t fg_le16_read(const uint8_t *p) { return (uint16_t)((uint32_t)p[0] | ((uint32_t)p[1] << 8)); }

/* Two's-complement int16 from its 16-bit pattern, without implementation-defined conversion. */
static inline int16_t fg_s16_from_u16(uint16_t u)
{
    return (int16_t)((int32_t)u - (int32_t)(((uint32_t)u & 0x8000u) << 1));
}

/* BEGIN GENERATED formats (forestgen.update.wireformat: python -m forestgen.update.wireformat --write) */
/* blob header (format version 3): 160 bytes, little-endian (forestgen.update.wireformat). */
#define FG_BLOB_SIZE 160u
#define FG_BLOB_OFF_MAGIC 0u /* 4 B bytes: "FGSB" */
#define FG_BLOB_OFF_VERSION 4u /* 2 B u16: format version: 3 */
#define FG_BLOB_OFF_HEADER_SIZE 6u /* 2 B u16: 160 */
#define FG_BLOB_OFF_TOTAL_LEN 8u /* 4 B u32: whole blob, trailer included */
#define FG_BLOB_OFF_ABI_ID 12u /* 4 B u32: BaseAbi.abi_id of the base model (Q formats, features) */
#define FG_BLOB_OFF_SEQ 16u /* 4 B u32: position of the blob in its release, 1..n_blobs */
#define FG_BLOB_OFF_SECURITY_COUNTER 20u /* 4 B u32: anti-rollback counter (release << 16 | local), the same for every blob of a release */
#define FG_BLOB_OFF_N_NODES 24u /* 4 B u32: node words */
#define FG_BLOB_OFF_PAYLOAD_LEN 28u /* 4 B u32: node words, roots and layout tables in bytes */
#define FG_BLOB_OFF_N_TREES 32u /* 2 B u16: >= 1 */
#define FG_BLOB_OFF_WEIGHT 34u /* 2 B u16: >= 1 */
#define FG_BLOB_OFF_LEAF_MIN 36u /* 2 B i16: lowest leaf value (leaf Q format) */
#define FG_BLOB_OFF_LEAF_MAX 38u /* 2 B i16: highest leaf value */
#define FG_BLOB_OFF_MAX_DEPTH 40u /* 1 B u8: deepest tree (a lone leaf has depth 0) */
#define FG_BLOB_OFF_N_FEATURES 41u /* 1 B u8: = the base model's */
#define FG_BLOB_OFF_SIG_KIND 42u /* 1 B u8: 1 Ed25519 (clinic), 2 device-local MAC, 0 unsigned (dev builds only) */
#define FG_BLOB_OFF_FLAGS 43u /* 1 B u8: bit 0: self-tests present (others 0) */
#define FG_BLOB_OFF_N_TESTS 44u /* 2 B u16: self-test vectors (>= 1 when signed) */
#define FG_BLOB_OFF_LAYOUT 46u /* 1 B u8: node layout: 0 pre-order, 1 pair, 2 heap (+ pair trees) */
#define FG_BLOB_OFF_BAND 47u /* 1 B u8: speed band fitted on: 0 any, 1 comfortable, 2 fast */
#define FG_BLOB_OFF_TESTS_LEN 48u /* 4 B u32: self-test bytes: pad4(2 n_tests n_features) + 4 n_tests */
#define FG_BLOB_OFF_LAYOUT_INFO 52u /* 4 B u32: layout 2: n_heap | heap_depth << 16 (top byte 0); else 0 */
#define FG_BLOB_OFF_KEY_ID 56u /* 8 B bytes: kind 1: first 8 bytes of the signing key; kind 2: the board key's id; 0 unsigned */
#define FG_BLOB_OFF_BASE_ID 64u /* 32 B bytes: identity of the base model (base_identity) */
#define FG_BLOB_OFF_DEVICE_ID 96u /* 16 B bytes: the unit the blob is for (its provisioning record's device id) */
#define FG_BLOB_OFF_DEVICE_CLASS 112u /* 4 B u32: 0: any class, else the unit's provisioned device class */
#define FG_BLOB_OFF_N_BLOBS 116u /* 2 B u16: blobs in the release (its manifest: count) */
#define FG_BLOB_OFF_RESERVED 118u /* 2 B u16: 0 */
#define FG_BLOB_OFF_ORIGIN_KEY_ID 120u /* 8 B bytes: kind 2 carrying a clinic segment: the clinic key that signed it; else 0 */
#define FG_BLOB_OFF_PREV_SIG 128u /* 32 B bytes: first 32 bytes of the previous blob's signature / MAC (seq 1: 0): the release chain */

/* The numeric header fields (fg_blob_header_read; meaningful after validation). */
typedef struct {
    uint32_t total_len, abi_id, seq, security_counter, n_nodes, payload_len, tests_len, layout_info, device_class;
    uint16_t version, header_size, n_trees, weight, n_tests, n_blobs;
    int16_t leaf_min, leaf_max;
    uint8_t max_depth, n_features, sig_kind, flags, layout, band;
} fg_blob_header_t;

/* Decode the numeric header fields of a blob of at least 160 bytes (no checks). */
static inline void fg_blob_header_read(const uint8_t *p, fg_blob_header_t *h)
{
    h->version = fg_le16_read(p + FG_BLOB_OFF_VERSION);
    h->header_size = fg_le16_read(p + FG_BLOB_OFF_HEADER_SIZE);
    h->total_len = fg_le32_read(p + FG_BLOB_OFF_TOTAL_LEN);
    h->abi_id = fg_le32_read(p + FG_BLOB_OFF_ABI_ID);
    h->seq = fg_le32_read(p + FG_BLOB_OFF_SEQ);
    h->security_counter = fg_le32_read(p + FG_BLOB_OFF_SECURITY_COUNTER);
    h->n_nodes = fg_le32_read(p + FG_BLOB_OFF_N_NODES);
    h->payload_len = fg_le32_read(p + FG_BLOB_OFF_PAYLOAD_LEN);
    h->n_trees = fg_le16_read(p + FG_BLOB_OFF_N_TREES);
    h->weight = fg_le16_read(p + FG_BLOB_OFF_WEIGHT);
    h->leaf_min = fg_s16_from_u16(fg_le16_read(p + FG_BLOB_OFF_LEAF_MIN));
    h->leaf_max = fg_s16_from_u16(fg_le16_read(p + FG_BLOB_OFF_LEAF_MAX));
    h->max_depth = p[FG_BLOB_OFF_MAX_DEPTH];
    h->n_features = p[FG_BLOB_OFF_N_FEATURES];
    h->sig_kind = p[FG_BLOB_OFF_SIG_KIND];
    h->flags = p[FG_BLOB_OFF_FLAGS];
    h->n_tests = fg_le16_read(p + FG_BLOB_OFF_N_TESTS);
    h->layout = p[FG_BLOB_OFF_LAYOUT];
    h->band = p[FG_BLOB_OFF_BAND];
    h->tests_len = fg_le32_read(p + FG_BLOB_OFF_TESTS_LEN);
    h->layout_info = fg_le32_read(p + FG_BLOB_OFF_LAYOUT_INFO);
    h->device_class = fg_le32_read(p + FG_BLOB_OFF_DEVICE_CLASS);
    h->n_blobs = fg_le16_read(p + FG_BLOB_OFF_N_BLOBS);
}

/* provisioning record: 96 bytes, little-endian (forestgen.update.wireformat). */
#define FG_PROV_SIZE 96u
#define FG_PROV_OFF_MAGIC 0u /* 4 B bytes: "FGPR" */
#define FG_PROV_OFF_VERSION 4u /* 2 B u16: 1 */
#define FG_PROV_OFF_SIZE 6u /* 2 B u16: 96 */
#define FG_PROV_OFF_DEVICE_CLASS 8u /* 4 B u32: device class of the unit (hardware revision; 0: none) */
#define FG_PROV_OFF_FLAGS 12u /* 4 B u32: 0 */
#define FG_PROV_OFF_DEVICE_ID 16u /* 16 B bytes: the unit's id (not 0): every update names it */
#define FG_PROV_OFF_BOARD_KEY 32u /* 32 B bytes: the unit's secret MAC key (sig_kind 2 blobs) */
#define FG_PROV_OFF_RESERVED 64u /* 28 B bytes: 0 */
#define FG_PROV_OFF_CRC 92u /* 4 B u32: CRC-32 of bytes [0, 92) */

/* key-rotation record: 228 bytes, little-endian (forestgen.update.wireformat). */
#define FG_ROT_SIZE 228u
#define FG_ROT_OFF_MAGIC 0u /* 4 B bytes: "FGRR" */
#define FG_ROT_OFF_VERSION 4u /* 2 B u16: 1 */
#define FG_ROT_OFF_SIZE 6u /* 2 B u16: 228 */
#define FG_ROT_OFF_EPOCH 8u /* 4 B u32: key-set epoch after the rotation (> the device's) */
#define FG_ROT_OFF_N_REVOKE 12u /* 1 B u8: key ids in revoke (0..3) */
#define FG_ROT_OFF_RESERVED 13u /* 3 B bytes: 0 */
#define FG_ROT_OFF_DEVICE_ID 16u /* 16 B bytes: the unit the rotation is for */
#define FG_ROT_OFF_NEW_KEY 32u /* 32 B bytes: Ed25519 key added to the set */
#define FG_ROT_OFF_SIGNER_KEY_ID 64u /* 8 B bytes: id of the active key that signed the rotation */
#define FG_ROT_OFF_REVOKE 72u /* 24 B bytes: ids of the active keys revoked (n_revoke of them, rest 0) */
#define FG_ROT_OFF_SIGNER_SIG 96u /* 64 B bytes: Ed25519 signature of bytes [0, 96) by the signer */
#define FG_ROT_OFF_NEW_SIG 160u /* 64 B bytes: Ed25519 signature of bytes [0, 96) by new_key (possession of the new key) */
#define FG_ROT_OFF_CRC 224u /* 4 B u32: CRC-32 of bytes [0, 224) */
#define FG_ROT_SIGNED_BYTES 96u /* the bytes both signatures cover */
#define FG_KEYSET_MAX 4u /* keys the device trusts at once (active or revoked) */
#define FG_ROT_MAX_REVOKE 3u
/* END GENERATED formats */

#define FG_BLOB_MAGIC 0x42534746u /* "FGSB" read as a little-endian uint32 */
#define FG_BLOB_VERSION 3u
#define FG_BLOB_HEADER_SIZE FG_BLOB_SIZE
#define FG_BLOB_CRC_SIZE 4u
#define FG_BLOB_SIG_SIZE 64u
#define FG_BLOB_SIGNED_TRAILER 68u /* signature + CRC */
#define FG_BLOB_KEY_ID_SIZE 8u
#define FG_BLOB_BASE_ID_SIZE 32u
#define FG_BLOB_LINK_SIZE 32u /* prev_sig: the release chain */
#define FG_DEVICE_ID_SIZE 16u
#define FG_ED25519_KEY_SIZE 32u
#define FG_BLOB_SIG_NONE 0u    /* unsigned: development builds only */
#define FG_BLOB_SIG_ED25519 1u /* Ed25519 (RFC 8032, SHA-512) */
#define FG_BLOB_SIG_LOCAL 2u   /* device-local: keyed BLAKE2b-512 MAC under the board's secret key */
#define FG_LOCAL_KEY_SIZE 32u
#define FG_BAND_ANY 0u         /* header field band: speed band the segment was fitted on */
#define FG_BAND_COMFORTABLE 1u
#define FG_BAND_FAST 2u
#define FG_BAND_MAX 2u
#define FG_BLOB_FLAG_SELFTEST 0x01u
#define FG_PROV_MAGIC 0x52504746u /* "FGPR" */
#define FG_PROV_VERSION 1u
#define FG_ROT_MAGIC 0x52524746u /* "FGRR" */
#define FG_ROT_VERSION 1u
#define FG_KEY_EMPTY 0u   /* fg_keyset_t.state */
#define FG_KEY_ACTIVE 1u
#define FG_KEY_REVOKED 2u
#ifndef FG_SEGMENT_MAX_DEPTH
#define FG_SEGMENT_MAX_DEPTH 16u /* size of the validator's explicit stack (words on the C stack) */
#endif

/* The Ed25519 keys the device trusts: epoch 0 is the trust header's root key alone; every signed
 * rotation record (fg_ab_rotate) adds a key, may revoke others and raises the epoch. A revoked key
 * keeps its slot (its blobs are FG_ERR_REVOKED) until a rotation needs the slot. */
typedef struct {
    uint32_t epoch;
    uint8_t state[FG_KEYSET_MAX]; /* FG_KEY_EMPTY / FG_KEY_ACTIVE / FG_KEY_REVOKED */
    uint8_t keys[FG_KEYSET_MAX][FG_ED25519_KEY_SIZE];
} fg_keyset_t;

/* What the device accepts: the base model's ABI, identity and trusted keys, the unit's identity, budgets. */
typedef struct {
    uint32_t abi_id;               /* forestgen.update.blob.BaseAbi.abi_id of the compiled-in base model */
    uint32_t n_features;           /* inputs of the base model (1..16) */
    uint32_t max_depth;            /* deepest tree accepted (capped at FG_SEGMENT_MAX_DEPTH) */
    uint32_t max_nodes;            /* memory budget: node words of one segment */
    uint32_t max_total_trees;      /* tree budget of the whole forest after activation */
    const uint8_t *public_key;     /* 32-byte root Ed25519 key (NAME_TRUSTED_KEY; NULL: none); used when keyset is NULL */
    const uint8_t *base_id;        /* 32-byte identity of the compiled-in base (NAME_BASE_ID) */
    uint32_t min_security_counter; /* lowest security counter accepted (A/B: highest confirmed + 1) */
    const uint8_t *local_key;      /* 32-byte board key for sig_kind 2, from the provisioning record (NULL: refused) */
    const fg_keyset_t *keyset;     /* the trusted key set (the A/B layer's); NULL: public_key alone */
    const uint8_t *device_id;      /* 16-byte id of this unit, from the provisioning record (NULL: not provisioned) */
    uint32_t device_class;         /* the unit's device class (provisioning record) */
} fg_abi_t;

/* Running totals of the active forest (base + validated segments). */
typedef struct {
    uint32_t n_trees;      /* sum of n_trees */
    uint32_t total_weight; /* W = sum of weight * n_trees */
    uint32_t leaf_mass;    /* sum of weight * n_trees * max|leaf| */
} fg_totals_t;

/* 1 if n bytes at a equal those at b (constant time in n). */
static inline uint32_t fg__bytes_equal(const uint8_t *a, const uint8_t *b, uint32_t n)
{
    uint32_t i, diff = 0u;
    for (i = 0u; i < n; ++i) {
        diff |= (uint32_t)a[i] ^ (uint32_t)b[i];
    }
    return (diff == 0u) ? 1u : 0u;
}

/* 1 if the n bytes at a are all zero. */
static inline uint32_t fg__bytes_zero(const uint8_t *a, uint32_t n)
{
    uint32_t i, any = 0u;
    for (i = 0u; i < n; ++i) {
        any |= a[i];
    }
    return (any == 0u) ? 1u : 0u;
}

/* ---------------------------------------------------------------- CRC-32 (IEEE 802.3, as zlib) */

/* CRC-32: fg_crc32_update (fg_runtime.h). */

/* ---------------------------------------------------------------- Ed25519 (RFC 8032, strict) */

/* 1 if p is the canonical encoding of a curve y coordinate: y < 2^255 - 19, and no sign bit on
 * the two points with x = 0 (y = 1, y = p - 1). Monocypher accepts non-canonical A and R. */
static inline uint32_t fg__ed25519_canonical(const uint8_t p[32])
{
    uint32_t i, ones = 1u, zeros = 1u;
    for (i = 1u; i < 31u; ++i) {
        ones &= (p[i] == 0xFFu) ? 1u : 0u;
        zeros &= (p[i] == 0u) ? 1u : 0u;
    }
    if (ones != 0u && (p[31] & 0x7Fu) == 0x7Fu) {
        if (p[0] >= 0xEDu) {
            return 0u; /* y >= p */
        }
        if (p[0] == 0xECu && (p[31] & 0x80u) != 0u) {
            return 0u; /* y = p - 1 (x = 0) with the sign bit set */
        }
    }
    if (zeros != 0u && p[31] == 0x80u && p[0] == 1u) {
        return 0u; /* y = 1 (x = 0) with the sign bit set */
    }
    return 1u;
}

/* 1 if the canonical encoding p is one of the 8 points of small order (the torsion subgroup: the
 * identity y = 1, y = p - 1 of order 2, y = 0 of order 4 (two signs), and the four of order 8);
 * compared without the sign bit: 5 y coordinates. */
static inline uint32_t fg__ed25519_small_order(const uint8_t p[32])
{
    static const uint8_t ys[5][32] = {
        {0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u,
         0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u},
        {0x01u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u,
         0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u, 0x00u},
        {0xECu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu,
         0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0xFFu, 0x7Fu},
        {0x26u, 0xE8u, 0x95u, 0x8Fu, 0xC2u, 0xB2u, 0x27u, 0xB0u, 0x45u, 0xC3u, 0xF4u, 0x89u, 0xF2u, 0xEFu, 0x98u, 0xF0u,
         0xD5u, 0xDFu, 0xACu, 0x05u, 0xD3u, 0xC6u, 0x33u, 0x39u, 0xB1u, 0x38u, 0x02u, 0x88u, 0x6Du, 0x53u, 0xFCu, 0x05u},
        {0xC7u, 0x17u, 0x6Au, 0x70u, 0x3Du, 0x4Du, 0xD8u, 0x4Fu, 0xBAu, 0x3Cu, 0x0Bu, 0x76u, 0x0Du, 0x10u, 0x67u, 0x0Fu,
         0x2Au, 0x20u, 0x53u, 0xFAu, 0x2Cu, 0x39u, 0xCCu, 0xC6u, 0x4Eu, 0xC7u, 0xFDu, 0x77u, 0x92u, 0xACu, 0x03u, 0x7Au}};
    uint32_t k, i, diff;
    for (k = 0u; k < 5u; ++k) {
        diff = ((uint32_t)p[31] & 0x7Fu) ^ (uint32_t)ys[k][31];
        for (i = 0u; i < 31u; ++i) {
            diff |= (uint32_t)p[i] ^ (uint32_t)ys[k][i];
        }
        if (diff == 0u) {
            return 1u;
        }
    }
    return 0u;
}

/* 1 if pub may be trusted as an Ed25519 key: canonical and not of small order (the identity included). */
static inline uint32_t fg_ed25519_key_ok(const uint8_t pub[32])
{
    return (fg__ed25519_canonical(pub) != 0u && fg__ed25519_small_order(pub) == 0u) ? 1u : 0u;
}

/* Strict Ed25519 verification in bounded steps (the background loop's resumable check, fg_ab.h
 * "Verification in slices"): fg_ed25519_job_begin checks A and R (canonical, not of small order) and
 * starts h = SHA-512(R || A || M); each fg_ed25519_job_step hashes at most FG_ED25519_SLICE_BYTES of M,
 * the step after the last byte reduces h mod L (RFC 8032 section 5.1.7) and Monocypher checks the
 * cofactored equation [8][S]B = [8]R + [8][h]A - the one step that cannot be cut (one double-scalar
 * multiplication, ~2.4 M cycles on an M4, docs/blob-format.md). A step returns 1 once the verdict is in
 * job->status (FG_OK or FG_ERR_SIGNATURE); S >= L and points off the curve are refused by Monocypher. msg
 * must not change between the steps. */
#ifndef FG_ED25519_SLICE_BYTES
#define FG_ED25519_SLICE_BYTES 4096u /* message bytes hashed per step (~0.6 M cycles on an M4) */
#endif
#define FG_ED25519_JOB_HASH 0u
#define FG_ED25519_JOB_CURVE 1u
#define FG_ED25519_JOB_DONE 2u

typedef struct {
    fg_sha512_t sha;
    const uint8_t *sig; /* R || S */
    const uint8_t *pub;
    const uint8_t *msg;
    uint32_t len, done; /* message bytes, and those hashed so far */
    uint32_t phase;     /* FG_ED25519_JOB_* */
    fg_status_t status; /* the verdict once phase is DONE (FG_ERR_SIGNATURE until then: fails closed) */
} fg_ed25519_job_t;

static inline void fg_ed25519_job_begin(fg_ed25519_job_t *job, const uint8_t sig[64], const uint8_t pub[32],
                                        const uint8_t *msg, uint32_t len)
{
    job->sig = sig;
    job->pub = pub;
    job->msg = msg;
    job->len = len;
    job->done = 0u;
    job->status = FG_ERR_SIGNATURE;
    job->phase = FG_ED25519_JOB_DONE;
    if (fg_ed25519_key_ok(sig) != 0u && fg_ed25519_key_ok(pub) != 0u) {
        fg_sha512_init(&job->sha);
        fg_sha512_update(&job->sha, sig, 32u);
        fg_sha512_update(&job->sha, pub, 32u);
        job->phase = FG_ED25519_JOB_HASH;
    }
}

static inline uint32_t fg_ed25519_job_step(fg_ed25519_job_t *job)
{
    if (job->phase == FG_ED25519_JOB_HASH) {
        const uint32_t left = job->len - job->done;
        const uint32_t n = (left < FG_ED25519_SLICE_BYTES) ? left : FG_ED25519_SLICE_BYTES;
        fg_sha512_update(&job->sha, job->msg + job->done, n);
        job->done += n;
        if (job->done == job->len) {
            job->phase = FG_ED25519_JOB_CURVE;
        }
    } else if (job->phase == FG_ED25519_JOB_CURVE) {
        uint8_t digest[64];
        uint8_t h_ram[32];
        fg_sha512_final(&job->sha, digest);
        crypto_eddsa_reduce(h_ram, digest);
        job->status = (crypto_eddsa_check_equation(job->sig, job->pub, h_ram) == 0) ? FG_OK : FG_ERR_SIGNATURE;
        job->phase = FG_ED25519_JOB_DONE;
    } else {
        /* done: the verdict stays */
    }
    return (job->phase == FG_ED25519_JOB_DONE) ? 1u : 0u;
}

/* Strict Ed25519 verification of sig (R || S) over msg[0..len) with public key pub, in one call (the steps
 * above back to back): FG_OK or FG_ERR_SIGNATURE (forestgen.update.signing.verify is the same rule in
 * Python). */
static inline fg_status_t fg_ed25519_verify(const uint8_t sig[64], const uint8_t pub[32], const uint8_t *msg,
                                            uint32_t len)
{
    fg_ed25519_job_t job;
    fg_ed25519_job_begin(&job, sig, pub, msg, len);
    while (fg_ed25519_job_step(&job) == 0u) {
    }
    return job.status;
}

/* The trusted key whose first 8 bytes are id: FG_OK and *key (an active key of abi->keyset, or the root
 * key abi->public_key when there is no key set), FG_ERR_REVOKED (a revoked key of the set) or FG_ERR_KEY
 * (none, or the root key is not a valid key). */
static inline fg_status_t fg_keyset_find(const fg_abi_t *abi, const uint8_t id[8], const uint8_t **key)
{
    uint32_t i;
    if (abi->keyset == NULL) {
        if (abi->public_key != NULL && fg_ed25519_key_ok(abi->public_key) != 0u &&
            fg__bytes_equal(id, abi->public_key, FG_BLOB_KEY_ID_SIZE) != 0u) {
            *key = abi->public_key;
            return FG_OK;
        }
        return FG_ERR_KEY;
    }
    for (i = 0u; i < FG_KEYSET_MAX; ++i) {
        if (abi->keyset->state[i] != FG_KEY_EMPTY &&
            fg__bytes_equal(id, abi->keyset->keys[i], FG_BLOB_KEY_ID_SIZE) != 0u) {
            if (abi->keyset->state[i] != FG_KEY_ACTIVE) {
                return FG_ERR_REVOKED;
            }
            *key = abi->keyset->keys[i];
            return FG_OK;
        }
    }
    return FG_ERR_KEY;
}

/* ---------------------------------------------------------------- device-local MAC (sig_kind 2) */
/* -DFG_NO_DEVICE_MAC: a loader that accepts only the clinic's Ed25519 blobs - sig_kind 2 is FG_ERR_KEY and
 * BLAKE2b is not linked (docs/blob-format.md "Footprint"; the personalising task needs the MAC). */
#if !defined(FG_NO_DEVICE_MAC)

/* Key id of a local key: the first 8 bytes of BLAKE2b-512 keyed with it over "fgkeyid1" (names the
 * key without revealing it). */
static inline void fg_blob_local_key_id(const uint8_t key[32], uint8_t id[8])
{
    static const uint8_t label[8] = {0x66u, 0x67u, 0x6Bu, 0x65u, 0x79u, 0x69u, 0x64u, 0x31u}; /* "fgkeyid1" */
    uint8_t digest[64];
    uint32_t i;
    crypto_blake2b_keyed(digest, 64u, key, FG_LOCAL_KEY_SIZE, label, 8u);
    for (i = 0u; i < FG_BLOB_KEY_ID_SIZE; ++i) {
        id[i] = digest[i];
    }
    crypto_wipe(digest, sizeof digest);
}

/* Local MAC check: FG_OK iff mac == keyed BLAKE2b-512(key, msg[0..len)) (constant-time compare). */
static inline fg_status_t fg_blob_local_verify(const uint8_t mac[64], const uint8_t key[32], const uint8_t *msg,
                                               uint32_t len)
{
    uint8_t want[64];
    int diff;
    crypto_blake2b_keyed(want, 64u, key, FG_LOCAL_KEY_SIZE, msg, len);
    diff = crypto_verify64(want, mac);
    crypto_wipe(want, sizeof want);
    return (diff == 0) ? FG_OK : FG_ERR_SIGNATURE;
}

/* Seal a local blob in place (len bytes, header and sections written, sig_kind 2): its key id,
 * the MAC of [0, len-68) and the CRC-32 trailer. The device's only signing operation. */
static inline void fg_blob_local_seal(uint8_t *blob, uint32_t len, const uint8_t key[32])
{
    const uint32_t end = len - FG_BLOB_SIGNED_TRAILER;
    uint32_t crc, i;
    fg_blob_local_key_id(key, blob + FG_BLOB_OFF_KEY_ID);
    crypto_blake2b_keyed(blob + end, 64u, key, FG_LOCAL_KEY_SIZE, blob, end);
    crc = fg_crc32_update(0u, blob, len - FG_BLOB_CRC_SIZE);
    for (i = 0u; i < 4u; ++i) {
        blob[len - FG_BLOB_CRC_SIZE + i] = (uint8_t)(crc >> (8u * i));
    }
}
#endif /* FG_NO_DEVICE_MAC */

/* ---------------------------------------------------------------- provisioning record */

/*
 * Read the unit's provisioning record (FG_PROV_SIZE bytes at area: a dedicated flash / OTP area no
 * update erases, written once by `forestgen provision` at manufacturing; docs/trust.md) into abi:
 * device_id and local_key point into the area (the board key is never copied into the image),
 * device_class is copied. FG_OK, or FG_ERR_PROVISION (no record, bad magic / version / size / CRC,
 * non-zero reserved bytes, a zero device id): then device_id and local_key are NULL, so the unit
 * refuses every blob (FG_ERR_DEVICE) and cannot fit or seal.
 */
static inline fg_status_t fg_provision_read(const uint8_t *area, uint32_t len, fg_abi_t *abi)
{
    abi->device_id = NULL;
    abi->local_key = NULL;
    abi->device_class = 0u;
    if (area == NULL || len < FG_PROV_SIZE || fg_le32_read(area) != FG_PROV_MAGIC ||
        fg_le16_read(area + FG_PROV_OFF_VERSION) != FG_PROV_VERSION ||
        fg_le16_read(area + FG_PROV_OFF_SIZE) != FG_PROV_SIZE ||
        fg_crc32_update(0u, area, FG_PROV_OFF_CRC) != fg_le32_read(area + FG_PROV_OFF_CRC) ||
        fg_le32_read(area + FG_PROV_OFF_FLAGS) != 0u ||
        fg__bytes_zero(area + FG_PROV_OFF_RESERVED, FG_PROV_OFF_CRC - FG_PROV_OFF_RESERVED) == 0u ||
        fg__bytes_zero(area + FG_PROV_OFF_DEVICE_ID, FG_DEVICE_ID_SIZE) != 0u) {
        return FG_ERR_PROVISION;
    }
    abi->device_id = area + FG_PROV_OFF_DEVICE_ID;
    abi->local_key = area + FG_PROV_OFF_BOARD_KEY;
    abi->device_class = fg_le32_read(area + FG_PROV_OFF_DEVICE_CLASS);
    return FG_OK;
}

/* ---------------------------------------------------------------- header */

/* Declared total length of the blob starting at p (0 if fewer than 12 bytes are available). */
static inline uint32_t fg_blob_length(const uint8_t *p, uint32_t avail)
{
    return (p != NULL && avail >= 12u) ? fg_le32_read(p + FG_BLOB_OFF_TOTAL_LEN) : 0u;
}

/* The 32 bytes a blob's successor names it by (its prev_sig): the first half of the signature / MAC of a
 * signed blob (kind 1 or 2), the CRC-32 trailer zero-extended for an unsigned development blob. len is
 * the blob's validated length. */
static inline void fg_blob_link(const uint8_t *blob, uint32_t len, uint8_t link[FG_BLOB_LINK_SIZE])
{
    uint32_t i, n = FG_BLOB_LINK_SIZE, at = len - FG_BLOB_SIGNED_TRAILER;
    if (blob[FG_BLOB_OFF_SIG_KIND] == FG_BLOB_SIG_NONE) {
        n = FG_BLOB_CRC_SIZE;
        at = len - FG_BLOB_CRC_SIZE;
    }
    for (i = 0u; i < FG_BLOB_LINK_SIZE; ++i) {
        link[i] = 0u;
        if (i < n) {
            link[i] = blob[at + i];
        }
    }
}

/* Bytes of the self-test section: int16 inputs padded to 4, then int32 outputs. */
static inline uint64_t fg_blob_tests_length(uint32_t n_tests, uint32_t n_features)
{
    const uint64_t x_bytes = 2u * (uint64_t)n_tests * n_features;
    return ((x_bytes + 3u) & ~(uint64_t)3u) + 4u * (uint64_t)n_tests;
}

/* ---------------------------------------------------------------- node layouts (docs/blob-format.md) */

/* Heap trees, their depth and the pair roots of a blob's segment (layout_info; 0 unless FG_LAYOUT_HEAP). */
static inline uint32_t fg__blob_n_heap(const fg_blob_header_t *h) { return h->layout_info & 0xFFFFu; }
static inline uint32_t fg__blob_heap_depth(const fg_blob_header_t *h) { return (h->layout_info >> 16) & 0xFFu; }

/* Words per heap tree of depth d: 2^d - 1, + the pre-root pad when d is odd. */
static inline uint32_t fg_heap_stride(uint32_t d) { return ((uint32_t)1u << d) - 1u + (d & 1u); }

/* 1 when a heap segment's counts are impossible: n_heap outside 1..n_trees, depth outside 2..10 or
 * fewer node words than the heap trees need (checked before the payload length uses them). */
static inline uint32_t fg__blob_heap_fields_bad(const fg_blob_header_t *h)
{
    const uint32_t n_heap = fg__blob_n_heap(h), d = fg__blob_heap_depth(h);
    if (h->layout != FG_LAYOUT_HEAP) {
        return 0u;
    }
    if (n_heap == 0u || n_heap > (uint32_t)h->n_trees || d < FG_HEAP_MIN_DEPTH || d > FG_HEAP_MAX_DEPTH) {
        return 1u;
    }
    return ((uint64_t)n_heap * fg_heap_stride(d) > (uint64_t)h->n_nodes) ? 1u : 0u;
}

/* Payload bytes: node words and roots (pre-order, pair: one root per tree; heap: one per pair tree),
 * then for the heap layout the per-tree layout table (n_trees bytes) and the int16 leaves, each
 * padded to 4. */
static inline uint64_t fg_blob_payload_length(const fg_blob_header_t *h)
{
    const uint64_t n_heap = fg__blob_n_heap(h);
    uint64_t n = 4u * ((uint64_t)h->n_nodes + h->n_trees - n_heap);
    if (h->layout == FG_LAYOUT_HEAP) {
        n += (((uint64_t)h->n_trees + 3u) & ~(uint64_t)3u) + (((2u * (n_heap << fg__blob_heap_depth(h))) + 3u) & ~(uint64_t)3u);
    }
    return n;
}

/* ---------------------------------------------------------------- validation steps */

/* Length, magic, version, CRC-32, field/flag kinds, the key and the signature; fills *h. */
static inline fg_status_t fg__blob_check_envelope(const uint8_t *blob, uint32_t len, const fg_abi_t *abi,
                                                  fg_blob_header_t *h, const fg_status_t *signature)
{
    const uint8_t *key = NULL;
    fg_status_t st;
    if (len < FG_BLOB_HEADER_SIZE + FG_BLOB_CRC_SIZE) {
        return FG_ERR_LENGTH;
    }
    if (fg_le32_read(blob) != FG_BLOB_MAGIC) {
        return FG_ERR_MAGIC;
    }
    fg_blob_header_read(blob, h);
    if (h->version != FG_BLOB_VERSION) {
        return FG_ERR_VERSION;
    }
    if (h->header_size != FG_BLOB_HEADER_SIZE || h->total_len != len) {
        return FG_ERR_LENGTH;
    }
    if (fg_crc32_update(0u, blob, len - FG_BLOB_CRC_SIZE) != fg_le32_read(blob + len - FG_BLOB_CRC_SIZE)) {
        return FG_ERR_CRC;
    }
    if (h->sig_kind > FG_BLOB_SIG_LOCAL || ((uint32_t)h->flags & ~FG_BLOB_FLAG_SELFTEST) != 0u ||
        h->layout > FG_LAYOUT_HEAP || (h->layout != FG_LAYOUT_HEAP && h->layout_info != 0u) ||
        (h->layout_info >> 24) != 0u || h->band > FG_BAND_MAX || fg_le16_read(blob + FG_BLOB_OFF_RESERVED) != 0u ||
        (h->sig_kind != FG_BLOB_SIG_LOCAL && fg__bytes_zero(blob + FG_BLOB_OFF_ORIGIN_KEY_ID, FG_BLOB_KEY_ID_SIZE) == 0u)) {
        return FG_ERR_VERSION;
    }
#if defined(FG_WALK_HEAP_ONLY) /* a heap-only walk (fg_runtime.h) has no pair or pre-order walk: refuse such blobs */
    if (h->layout != FG_LAYOUT_HEAP || fg__blob_n_heap(h) != (uint32_t)h->n_trees) {
        return FG_ERR_VERSION;
    }
#endif
    if (h->sig_kind == FG_BLOB_SIG_NONE) {
#if defined(FG_ALLOW_UNSIGNED_DEV)
        return FG_OK;
#else
        return FG_ERR_UNSIGNED;
#endif
    }
    if (len < FG_BLOB_HEADER_SIZE + FG_BLOB_SIG_SIZE + FG_BLOB_CRC_SIZE) {
        return FG_ERR_LENGTH;
    }
    if (h->sig_kind == FG_BLOB_SIG_LOCAL) {
#if defined(FG_NO_DEVICE_MAC)
        return FG_ERR_KEY; /* this loader takes no device-sealed blob */
#else
        uint8_t id[FG_BLOB_KEY_ID_SIZE];
        const uint32_t end = len - FG_BLOB_CRC_SIZE - FG_BLOB_SIG_SIZE;
        if (abi->local_key == NULL) {
            return FG_ERR_KEY;
        }
        fg_blob_local_key_id(abi->local_key, id);
        if (fg__bytes_equal(blob + FG_BLOB_OFF_KEY_ID, id, FG_BLOB_KEY_ID_SIZE) == 0u) {
            return FG_ERR_KEY;
        }
        st = fg_blob_local_verify(blob + end, abi->local_key, blob, end);
        if (st == FG_OK && fg__bytes_zero(blob + FG_BLOB_OFF_ORIGIN_KEY_ID, FG_BLOB_KEY_ID_SIZE) == 0u) {
            st = fg_keyset_find(abi, blob + FG_BLOB_OFF_ORIGIN_KEY_ID, &key); /* a carried clinic segment */
        }
        return st;
#endif
    }
    st = fg_keyset_find(abi, blob + FG_BLOB_OFF_KEY_ID, &key);
    if (st == FG_OK) {
        const uint32_t end = len - FG_BLOB_CRC_SIZE - FG_BLOB_SIG_SIZE;
        st = (signature != NULL) ? *signature : fg_ed25519_verify(blob + end, key, blob, end);
    }
    return st;
}

/* 1 on a little-endian host (the blob's node words are walked in place as native uint32_t). */
static inline uint32_t fg__host_is_little_endian(void)
{
    const uint32_t one = 1u;
    return (*(const unsigned char *)(const void *)&one == 1u) ? 1u : 0u; /* character access: no aliasing issue */
}

/* ABI, base identity, counter, layout, budgets and the accumulator bound; *depth_limit = depth
 * accepted per tree. Only reached for a blob whose signature verified (or a dev build). */
static inline fg_status_t fg__blob_check_header(const uint8_t *blob, uint32_t len, const fg_blob_header_t *h,
                                                const fg_abi_t *abi, const fg_totals_t *before,
                                                uint32_t *depth_limit)
{
    uint32_t trailer = FG_BLOB_CRC_SIZE;
    const uint32_t cap = (abi->max_depth < FG_SEGMENT_MAX_DEPTH) ? abi->max_depth : FG_SEGMENT_MAX_DEPTH;
    const uint32_t min_counter = (abi->min_security_counter > 1u) ? abi->min_security_counter : 1u;
    uint64_t wn, m, mass, w_after;
    if (h->sig_kind != FG_BLOB_SIG_NONE) {
        trailer = FG_BLOB_SIGNED_TRAILER;
    }
    if (h->abi_id != abi->abi_id || (uint32_t)h->n_features != abi->n_features || fg__host_is_little_endian() == 0u) {
        return FG_ERR_ABI;
    }
    if (abi->base_id == NULL || fg__bytes_equal(blob + FG_BLOB_OFF_BASE_ID, abi->base_id, FG_BLOB_BASE_ID_SIZE) == 0u) {
        return FG_ERR_BASE;
    }
    if (abi->device_id == NULL || fg__bytes_zero(abi->device_id, FG_DEVICE_ID_SIZE) != 0u ||
        fg__bytes_equal(blob + FG_BLOB_OFF_DEVICE_ID, abi->device_id, FG_DEVICE_ID_SIZE) == 0u ||
        (h->device_class != 0u && h->device_class != abi->device_class)) {
        return FG_ERR_DEVICE;
    }
    if (h->security_counter < min_counter) {
        return FG_ERR_ROLLBACK;
    }
    if (h->n_blobs == 0u || h->seq == 0u || h->seq > (uint32_t)h->n_blobs ||
        (h->seq == 1u) != (fg__bytes_zero(blob + FG_BLOB_OFF_PREV_SIG, FG_BLOB_LINK_SIZE) != 0u)) {
        return FG_ERR_RELEASE; /* not a position of a release (its manifest: n_blobs, seq, prev_sig) */
    }
    if (h->n_trees == 0u || h->weight == 0u) {
        return FG_ERR_WEIGHT;
    }
    if (h->n_nodes < (uint32_t)h->n_trees || fg__blob_heap_fields_bad(h) != 0u ||
        (uint64_t)h->payload_len != fg_blob_payload_length(h) ||
        (((uint32_t)h->flags & FG_BLOB_FLAG_SELFTEST) != 0u) != (h->n_tests > 0u) ||
        (uint64_t)h->tests_len != fg_blob_tests_length(h->n_tests, h->n_features) ||
        FG_BLOB_HEADER_SIZE + (uint64_t)h->payload_len + h->tests_len + trailer != (uint64_t)len) {
        return FG_ERR_LENGTH;
    }
    if (h->sig_kind != FG_BLOB_SIG_NONE && h->n_tests == 0u) {
        return FG_ERR_SELFTEST; /* self-tests are mandatory for signed blobs */
    }
    if ((uint32_t)h->max_depth > cap) {
        return FG_ERR_DEPTH;
    }
    if (h->leaf_min > h->leaf_max) {
        return FG_ERR_LEAF;
    }
    if (h->n_nodes > abi->max_nodes || (uint64_t)before->n_trees + h->n_trees > (uint64_t)abi->max_total_trees) {
        return FG_ERR_BUDGET;
    }
    wn = (uint64_t)h->weight * h->n_trees;
    m = (uint64_t)((h->leaf_max > -h->leaf_min) ? (int32_t)h->leaf_max : -(int32_t)h->leaf_min);
    mass = (uint64_t)before->leaf_mass + wn * m;
    w_after = (uint64_t)before->total_weight + wn;
    if (2u * mass + w_after > (uint64_t)INT32_MAX || 2u * w_after > (uint64_t)INT32_MAX) {
        return FG_ERR_OVERFLOW; /* fg_output_round computes 2 * acc + W and 2 * W in int32_t */
    }
    *depth_limit = h->max_depth;
    return FG_OK;
}

/* roots[0] == 0, strictly increasing, all < n_nodes. */
static inline fg_status_t fg__blob_check_roots(const uint8_t *roots, uint32_t n_trees, uint32_t n_nodes)
{
    uint32_t t, r, prev = 0u;
    for (t = 0u; t < n_trees; ++t) {
        r = fg_le32_read(roots + 4u * t);
        if ((t == 0u && r != 0u) || (t > 0u && r <= prev) || r >= n_nodes) {
            return FG_ERR_ROOT;
        }
        prev = r;
    }
    return FG_OK;
}

/* One pre-order tree in nodes [start, end): shape, features, depth and leaf range. */
static inline fg_status_t fg__blob_check_tree(const uint8_t *nodes, uint32_t start, uint32_t end,
                                              const fg_blob_header_t *h, uint32_t depth_limit)
{
    uint32_t pend[FG_SEGMENT_MAX_DEPTH];  /* pending right-child index per open internal node */
    uint32_t pdepth[FG_SEGMENT_MAX_DEPTH]; /* depth of that right child */
    uint32_t sp = 0u, i = start, depth = 0u;
    for (;;) {
        const uint32_t w = fg_le32_read(nodes + 4u * i);
        const uint32_t r = fg_node_offset(w);
        const uint32_t f = fg_node_feature(w);
        if (r != 0u) {
            if (f >= (uint32_t)h->n_features) {
                return FG_ERR_FEATURE;
            }
            if (depth >= depth_limit) {
                return FG_ERR_DEPTH;
            }
            if (r < 2u || r >= end - i) {
                return FG_ERR_CHILD;
            }
            pend[sp] = i + r;
            pdepth[sp] = depth + 1u;
            ++sp;
            ++i;
            ++depth;
            continue;
        }
        if (f != 0u) {
            return FG_ERR_FEATURE;
        }
        if (fg_node_value(w) < (int32_t)h->leaf_min || fg_node_value(w) > (int32_t)h->leaf_max) {
            return FG_ERR_LEAF;
        }
        if (sp == 0u) {
            return (i + 1u == end) ? FG_OK : FG_ERR_CHILD;
        }
        --sp;
        if (pend[sp] != i + 1u) {
            return FG_ERR_CHILD;
        }
        i = pend[sp];
        depth = pdepth[sp];
    }
}

/* 1 if word q of the heap tree whose node 0 is at t is a pad. */
static inline uint32_t fg__heap_is_pad(const uint8_t *t, uint32_t q)
{
    return ((fg_le32_read(t + 4u * q) & FG_PAIR_F_MASK) == FG_HEAP_PAD_F) ? 1u : 0u;
}

/* Heap tree k of a heap segment (words t = its first word, leaves lv = its first leaf, depth d): the
 * pre-root pad (odd d) and every word's child index (CHILD), pads exact and real features (FEATURE),
 * no real node below a pad (CHILD), a real node on the last internal level (DEPTH), every leaf slot
 * in range and equal to the leaf it repeats below a pad (LEAF). */
static inline fg_status_t fg__blob_check_heap_tree(const uint8_t *t, const uint8_t *lv, uint32_t k, uint32_t d,
                                                   const fg_blob_header_t *h)
{
    const uint32_t e = d & 1u, n_int = ((uint32_t)1u << d) - 1u;
    const uint32_t o = (((k & 1u) != 0u) ? fg_heap_stride(d) : 0u) + e; /* index of node 0 in the block */
    const uint8_t *q0 = t + 4u * e;                                     /* node 0's word */
    uint32_t q, last_real = 0u;
    if (e != 0u && fg_le32_read(t) != ((o << FG_PAIR_L_SHIFT) | FG_HEAP_PAD_F)) {
        return FG_ERR_CHILD;
    }
    for (q = 0u; q < n_int; ++q) {
        const uint32_t w = fg_le32_read(q0 + 4u * q);
        const uint32_t f = w & FG_PAIR_F_MASK;
        if ((w >> FG_PAIR_L_SHIFT) != o + 2u * q + 1u) {
            return FG_ERR_CHILD;
        }
        if (f == FG_HEAP_PAD_F) {
            if ((w & 0xFFFF0u) != 0u) {
                return FG_ERR_FEATURE; /* a pad's c field is 0 */
            }
        } else {
            if (f >= (uint32_t)h->n_features) {
                return FG_ERR_FEATURE;
            }
            if (q > 0u && fg__heap_is_pad(q0, (q - 1u) >> 1) != 0u) {
                return FG_ERR_CHILD; /* a real node below a pad: unreachable */
            }
            if (2u * q + 1u >= n_int) {
                last_real = 1u;
            }
        }
    }
    if (last_real == 0u) {
        return FG_ERR_DEPTH; /* the tree is not of the declared depth */
    }
    for (q = 0u; q <= n_int; ++q) {
        const int32_t v = (int32_t)fg_s16_from_u16(fg_le16_read(lv + 2u * q));
        uint32_t a = n_int + q;
        if (v < (int32_t)h->leaf_min || v > (int32_t)h->leaf_max) {
            return FG_ERR_LEAF;
        }
        while (a > 0u && fg__heap_is_pad(q0, (a - 1u) >> 1) != 0u) {
            a = (a - 1u) >> 1;
        }
        while (a < n_int) {
            a = 2u * a + 1u;
        }
        if ((int32_t)fg_s16_from_u16(fg_le16_read(lv + 2u * (a - n_int))) != v) {
            return FG_ERR_LEAF; /* a repeated slot below a pad differs from the leaf the walk reads */
        }
    }
    return FG_OK;
}

/* One pair tree starting at word s (exactly the canonical pair encoding: the children of the j-th
 * internal node in pre-order at 2j + 1, 2j + 2, leaves pointing to themselves), node by node in
 * pre-order: CHILD (a word past the table, L != 2j + 1, more than 2048 internal nodes, a leaf not
 * pointing to itself), FEATURE, DEPTH (an internal node at the depth limit), LEAF (range). Its size
 * and depth in *size, *depth. Every index it reads is below n_nodes. */
static inline fg_status_t fg__blob_check_pair_tree(const uint8_t *nodes, uint32_t s, uint32_t n_nodes,
                                                   const fg_blob_header_t *h, uint32_t depth_limit,
                                                   uint32_t *size, uint32_t *depth)
{
    uint32_t pend[FG_SEGMENT_MAX_DEPTH];   /* pending right child (local index) per open internal node */
    uint32_t pdepth[FG_SEGMENT_MAX_DEPTH]; /* its depth */
    uint32_t sp = 0u, i = 0u, dep = 0u, j = 0u, maxd = 0u;
    for (;;) {
        uint32_t w, f, l;
        if (i >= n_nodes - s) {
            return FG_ERR_CHILD;
        }
        w = fg_le32_read(nodes + 4u * (s + i));
        f = w & FG_PAIR_F_MASK;
        l = w >> FG_PAIR_L_SHIFT;
        if (f != FG_PAIR_LEAF_F) {
            if (f >= (uint32_t)h->n_features) {
                return FG_ERR_FEATURE;
            }
            if (dep >= depth_limit) {
                return FG_ERR_DEPTH;
            }
            if (l != 2u * j + 1u || j >= FG_PAIR_MAX_TREE_NODES / 2u) {
                return FG_ERR_CHILD;
            }
            ++j;
            pend[sp] = l + 1u;
            pdepth[sp] = dep + 1u;
            ++sp;
            i = l;
            ++dep;
            continue;
        }
        if (l != i) {
            return FG_ERR_CHILD;
        }
        {
            const int32_t v = (int32_t)fg_s16_from_u16((uint16_t)((w >> FG_PAIR_C_SHIFT) & 0xFFFFu));
            if (v < (int32_t)h->leaf_min || v > (int32_t)h->leaf_max) {
                return FG_ERR_LEAF;
            }
        }
        maxd = (dep > maxd) ? dep : maxd;
        if (sp == 0u) {
            break;
        }
        --sp;
        i = pend[sp];
        dep = pdepth[sp];
    }
    *size = 2u * j + 1u;
    *depth = maxd;
    return FG_OK;
}

/* Depth of the tree at walk position p of n pair roots sorted by depth, from the depth histogram's
 * running sums base[d] (trees shallower than d). */
static inline uint32_t fg__pair_depth_at(const uint32_t *base, uint32_t p)
{
    uint32_t d = 0u;
    while (d < FG_SEGMENT_MAX_DEPTH && base[d + 1u] <= p) {
        ++d;
    }
    return d;
}

/* The pair trees of a pair or heap segment, stored from word first (after the heap words) in the
 * canonical order: pass 1 checks each tree (fg__blob_check_pair_tree) where the previous one ends and
 * that they end at n_nodes (CHILD); pass 2 walks them again and checks the root table: the tree of
 * storage rank m of depth d sits at walk position base[d] + (trees of depth d before it) (roots
 * sorted by depth, stable), its root word is (start << 8) | levels with levels = the larger depth of
 * it and its walk partner (position ^ 1) rounded up to even, >= 2 (ROOT). */
static inline fg_status_t fg__blob_check_pair_trees(const uint8_t *nodes, const uint8_t *roots, uint32_t first,
                                                    uint32_t n_roots, const fg_blob_header_t *h,
                                                    uint32_t depth_limit)
{
    uint32_t hist[FG_SEGMENT_MAX_DEPTH + 2u];
    uint32_t seen[FG_SEGMENT_MAX_DEPTH + 1u];
    uint32_t m, d, at = first, size = 0u, dep = 0u, pass;
    fg_status_t st;
    for (d = 0u; d <= FG_SEGMENT_MAX_DEPTH + 1u; ++d) {
        hist[d] = 0u;
    }
    for (m = 0u; m < n_roots; ++m) {
        st = fg__blob_check_pair_tree(nodes, at, h->n_nodes, h, depth_limit, &size, &dep);
        if (st != FG_OK) {
            return st;
        }
        hist[dep + 1u] += 1u; /* dep < depth_limit <= FG_SEGMENT_MAX_DEPTH */
        at += size;
    }
    if (at != h->n_nodes) {
        return FG_ERR_CHILD; /* node words that belong to no tree */
    }
    for (d = 0u; d <= FG_SEGMENT_MAX_DEPTH; ++d) {
        hist[d + 1u] += hist[d]; /* now base[d] = hist[d]: trees shallower than d */
        seen[d] = 0u;
    }
    at = first;
    for (pass = 0u; pass < n_roots; ++pass) {
        uint32_t p, partner, dmax, levels;
        (void)fg__blob_check_pair_tree(nodes, at, h->n_nodes, h, depth_limit, &size, &dep); /* checked above */
        p = hist[dep] + seen[dep];
        seen[dep] += 1u;
        partner = p ^ 1u;
        dmax = (partner < n_roots) ? fg__pair_depth_at(hist, partner) : 0u;
        dmax = (dmax > dep) ? dmax : dep;
        dmax = (dmax > 1u) ? dmax : 1u;
        levels = 2u * ((dmax + 1u) >> 1);
        if (at > 0xFFFFFFu || fg_le32_read(roots + 4u * p) != ((at << FG_PAIR_START_SHIFT) | levels)) {
            return FG_ERR_ROOT;
        }
        at += size;
    }
    return FG_OK;
}

/* The tables of a pair (1) or heap (2) segment: the per-tree layout table (ROOT: each byte 1 = pair
 * or 2 = heap, n_heap heap bytes, zero padding), the heap depth within the limit (DEPTH), each heap
 * tree (fg__blob_check_heap_tree), then the pair trees (fg__blob_check_pair_trees). */
static inline fg_status_t fg__blob_check_layout(const uint8_t *nodes, const fg_blob_header_t *h, uint32_t depth_limit)
{
    const uint32_t n_heap = fg__blob_n_heap(h), d = fg__blob_heap_depth(h);
    const uint32_t n_roots = (uint32_t)h->n_trees - n_heap;
    const uint8_t *roots = nodes + 4u * h->n_nodes;
    const uint8_t *kinds = roots + 4u * n_roots;
    const uint32_t kinds_len = ((uint32_t)h->n_trees + 3u) & ~3u;
    const uint8_t *lv = kinds + kinds_len;
    uint32_t k, heaps = 0u;
    fg_status_t st = FG_OK;
    if (h->layout == FG_LAYOUT_HEAP) {
        for (k = 0u; k < kinds_len; ++k) {
            const uint32_t b = kinds[k];
            if (k >= (uint32_t)h->n_trees) {
                if (b != 0u) {
                    return FG_ERR_ROOT; /* padding */
                }
            } else if (b != FG_LAYOUT_PAIR && b != FG_LAYOUT_HEAP) {
                return FG_ERR_ROOT;
            } else {
                /* a pair or heap tree */
            }
            heaps += (b == FG_LAYOUT_HEAP) ? 1u : 0u;
        }
        if (heaps != n_heap) {
            return FG_ERR_ROOT;
        }
        if (d > depth_limit) {
            return FG_ERR_DEPTH;
        }
        for (k = 0u; st == FG_OK && k < n_heap; ++k) {
            st = fg__blob_check_heap_tree(nodes + 4u * k * fg_heap_stride(d), lv + 2u * (k << d), k, d, h);
        }
    }
    if (st == FG_OK) {
        st = fg__blob_check_pair_trees(nodes, roots, n_heap * fg_heap_stride(d), n_roots, h, depth_limit);
    }
    return st;
}

/* fg_segment_validate, with the Ed25519 verdict taken from *signature when it is not NULL. */
static inline fg_status_t fg__segment_validate(const uint8_t *blob, uint32_t len, const fg_abi_t *abi,
                                               fg_totals_t *totals, fg_segment_t *out, const fg_status_t *signature)
{
    fg_blob_header_t h;
    fg_status_t st;
    uint32_t t, depth_limit = 0u;
    const uint8_t *nodes;
    const uint8_t *roots;
    if (blob == NULL || abi == NULL || totals == NULL || out == NULL || ((uintptr_t)blob & 3u) != 0u) {
        return FG_ERR_NULL;
    }
    st = fg__blob_check_envelope(blob, len, abi, &h, signature);
    if (st == FG_OK) {
        st = fg__blob_check_header(blob, len, &h, abi, totals, &depth_limit);
    }
    if (st != FG_OK) {
        return st;
    }
    nodes = blob + FG_BLOB_HEADER_SIZE;
    roots = nodes + 4u * h.n_nodes;
    if (h.layout == FG_LAYOUT_PREORDER) {
        st = fg__blob_check_roots(roots, h.n_trees, h.n_nodes);
        for (t = 0u; st == FG_OK && t < (uint32_t)h.n_trees; ++t) {
            const uint32_t end = (t + 1u < (uint32_t)h.n_trees) ? fg_le32_read(roots + 4u * (t + 1u)) : h.n_nodes;
            st = fg__blob_check_tree(nodes, fg_le32_read(roots + 4u * t), end, &h, depth_limit);
        }
    } else {
        st = fg__blob_check_layout(nodes, &h, depth_limit);
    }
    if (st != FG_OK) {
        return st;
    }
    {
        const uint32_t wn = (uint32_t)h.weight * (uint32_t)h.n_trees;
        const uint32_t m = (uint32_t)((h.leaf_max > -h.leaf_min) ? (int32_t)h.leaf_max : -(int32_t)h.leaf_min);
        totals->n_trees += h.n_trees;
        totals->total_weight += wn;
        totals->leaf_mass += wn * m;
    }
    /* In-place walk of the node words (alignment checked above; see the memory rule at the top). */
    out->nodes = (const uint32_t *)(const void *)nodes;
    out->roots = (const uint32_t *)(const void *)roots;
    out->n_nodes = h.n_nodes;
    out->n_trees = h.n_trees;
    out->weight = h.weight;
    out->layout = h.layout;
    out->n_features = (uint8_t)h.n_features;
    out->n_heap = (uint16_t)fg__blob_n_heap(&h);
    out->heap_depth = fg__blob_heap_depth(&h);
    out->leaves = NULL;
    if (h.layout == FG_LAYOUT_HEAP) { /* int16 leaves after the per-tree layout table (4-byte aligned) */
        const uint32_t off = 4u * (h.n_nodes + (uint32_t)h.n_trees - (uint32_t)out->n_heap) +
                             (((uint32_t)h.n_trees + 3u) & ~3u);
        out->leaves = (const int16_t *)(const void *)(nodes + off);
    }
    return FG_OK;
}

/*
 * Validate a blob of len bytes for the base model described by abi, given the totals of the
 * forest it will join (*totals: base + segments already accepted). On FG_OK, *out points into
 * blob (which must stay mapped and unchanged) and *totals is updated to include the segment;
 * on failure neither is touched. Returns the first failed check (see the list at the top).
 */
static inline fg_status_t fg_segment_validate(const uint8_t *blob, uint32_t len, const fg_abi_t *abi,
                                              fg_totals_t *totals, fg_segment_t *out)
{
    return fg__segment_validate(blob, len, abi, totals, out, NULL);
}

/* The Ed25519 check fg_segment_validate would make of a blob (sig_kind 1: the 64 bytes before the CRC over
 * [0, len - 68), under the trusted key its key_id names), begun as a job to run in steps
 * (fg_ed25519_job_step). A blob fg_segment_validate would refuse before its signature (too short, not
 * kind 1, no such key) gets a job that is done at once with FG_ERR_SIGNATURE: the verdict is then never
 * used (validation stops at the earlier check) and a verdict is never FG_OK unless the curve said so. */
static inline void fg_segment_signature_begin(fg_ed25519_job_t *job, const uint8_t *blob, uint32_t len,
                                              const fg_abi_t *abi)
{
    const uint8_t *key = NULL;
    job->phase = FG_ED25519_JOB_DONE;
    job->status = FG_ERR_SIGNATURE;
    if (blob != NULL && abi != NULL && len >= FG_BLOB_HEADER_SIZE + FG_BLOB_SIG_SIZE + FG_BLOB_CRC_SIZE &&
        blob[FG_BLOB_OFF_SIG_KIND] == FG_BLOB_SIG_ED25519 &&
        fg_keyset_find(abi, blob + FG_BLOB_OFF_KEY_ID, &key) == FG_OK) {
        const uint32_t end = len - FG_BLOB_CRC_SIZE - FG_BLOB_SIG_SIZE;
        fg_ed25519_job_begin(job, blob + end, key, blob, end);
    }
}

/* fg_segment_validate of a blob whose Ed25519 signature was checked apart: `signature` is the verdict of
 * fg_segment_signature_begin's job run to its end over these very bytes (FG_OK or FG_ERR_SIGNATURE), or
 * FG_OK from the A/B layer for an image whose signatures it verified when it committed it (fg_ab.h
 * "Validated once"). Every other check runs, in the same order, with the same first failure; a blob of
 * sig_kind 2 has its MAC computed here as always. */
static inline fg_status_t fg_segment_validate_signed(const uint8_t *blob, uint32_t len, const fg_abi_t *abi,
                                                     fg_totals_t *totals, fg_segment_t *out, fg_status_t signature)
{
    return fg__segment_validate(blob, len, abi, totals, out, &signature);
}

/*
 * Run the self-test vectors embedded in a VALIDATED blob against the model segs[0..n_segs)
 * (which must include the blob's own segment) with total weight W. FG_OK when every expected
 * output is reproduced bit for bit (or the blob has no self-tests), else FG_ERR_SELFTEST.
 */
static inline fg_status_t fg_segment_selftest(const uint8_t *blob, const fg_segment_t *segs, uint32_t n_segs,
                                              uint32_t total_weight)
{
    fg_blob_header_t h;
    int16_t x[FG_MAX_FEATURES];
    const uint8_t *tx;
    const uint8_t *ty;
    uint32_t k, f;
    fg_blob_header_read(blob, &h);
    tx = blob + FG_BLOB_HEADER_SIZE + h.payload_len;
    ty = tx + ((2u * (uint32_t)h.n_tests * h.n_features + 3u) & ~3u);
    for (k = 0u; k < (uint32_t)h.n_tests; ++k) {
        for (f = 0u; f < (uint32_t)h.n_features; ++f) {
            x[f] = fg_s16_from_u16(fg_le16_read(tx + 2u * (k * h.n_features + f)));
        }
        if ((uint32_t)fg_forest_predict(segs, n_segs, total_weight, x) != fg_le32_read(ty + 4u * k)) {
            return FG_ERR_SELFTEST;
        }
    }
    return FG_OK;
}

/* Sequence number of a blob in its image (header field; meaningful after validation). */
static inline uint32_t fg_blob_seq(const uint8_t *blob) { return fg_le32_read(blob + FG_BLOB_OFF_SEQ); }

/* Speed band a blob's segment was fitted on (FG_BAND_*; meaningful after validation). */
static inline uint32_t fg_blob_band(const uint8_t *blob) { return blob[FG_BLOB_OFF_BAND]; }

/* Security counter of a blob (header field; meaningful after validation). */
static inline uint32_t fg_blob_counter(const uint8_t *blob) { return fg_le32_read(blob + FG_BLOB_OFF_SECURITY_COUNTER); }

/* Blobs in the release a blob belongs to (header field; meaningful after validation). */
static inline uint32_t fg_blob_n_blobs(const uint8_t *blob) { return fg_le16_read(blob + FG_BLOB_OFF_N_BLOBS); }

/* ---------------------------------------------------------------- key rotation */

/* The key set a device without rotations trusts: the root key abi->public_key in slot 0 (if it is a
 * valid Ed25519 key), epoch 0. */
static inline void fg_keyset_root(const fg_abi_t *abi, fg_keyset_t *ks)
{
    uint32_t i, k;
    ks->epoch = 0u;
    for (k = 0u; k < FG_KEYSET_MAX; ++k) {
        ks->state[k] = FG_KEY_EMPTY;
        for (i = 0u; i < FG_ED25519_KEY_SIZE; ++i) {
            ks->keys[k][i] = 0u;
        }
    }
    if (abi->public_key != NULL && fg_ed25519_key_ok(abi->public_key) != 0u) {
        ks->state[0] = FG_KEY_ACTIVE;
        for (i = 0u; i < FG_ED25519_KEY_SIZE; ++i) {
            ks->keys[0][i] = abi->public_key[i];
        }
    }
}

/* Slot of the key set whose key has id (first 8 bytes), or FG_KEYSET_MAX. */
static inline uint32_t fg__keyset_slot(const fg_keyset_t *ks, const uint8_t *id)
{
    uint32_t k;
    for (k = 0u; k < FG_KEYSET_MAX; ++k) {
        if (ks->state[k] != FG_KEY_EMPTY && fg__bytes_equal(ks->keys[k], id, FG_BLOB_KEY_ID_SIZE) != 0u) {
            return k;
        }
    }
    return FG_KEYSET_MAX;
}

/*
 * Check a key-rotation record (len bytes at rec, docs/trust.md) against the unit's trusted key set
 * (abi->keyset, or the root key alone) and identity, and compute the key set after it in *next.
 * First failure wins: NULL; LENGTH (len or size field != 228); MAGIC; VERSION; CRC; VERSION (non-zero
 * reserved bytes, n_revoke > 3, a revoke entry past n_revoke not 0); KEY / REVOKED (the signer is no
 * key of the set / a revoked one); SIGNATURE (the signer's strict Ed25519 signature of bytes [0, 96));
 * KEYSET (new_key not a valid key: non-canonical, small order); SIGNATURE (new_key's own signature of
 * the same bytes: the new key's holder took part); DEVICE (another unit, or not provisioned); ROLLBACK
 * (epoch not above the set's); KEYSET (new_key's id already in the set, a revoked id that names no
 * active key or twice, no empty or revoked slot left for the new key). The new key takes the first
 * empty slot, else the first revoked one.
 */
static inline fg_status_t fg_keyset_apply(const fg_abi_t *abi, const uint8_t *rec, uint32_t len, fg_keyset_t *next)
{
    const uint8_t *signer = NULL;
    const uint8_t *new_key;
    uint32_t k, j, n_revoke, slot = FG_KEYSET_MAX;
    fg_status_t st;
    if (abi == NULL || rec == NULL || next == NULL) {
        return FG_ERR_NULL;
    }
    if (len != FG_ROT_SIZE) {
        return FG_ERR_LENGTH;
    }
    if (fg_le32_read(rec) != FG_ROT_MAGIC) {
        return FG_ERR_MAGIC;
    }
    if (fg_le16_read(rec + FG_ROT_OFF_VERSION) != FG_ROT_VERSION) {
        return FG_ERR_VERSION;
    }
    if (fg_le16_read(rec + FG_ROT_OFF_SIZE) != FG_ROT_SIZE) {
        return FG_ERR_LENGTH;
    }
    if (fg_crc32_update(0u, rec, FG_ROT_OFF_CRC) != fg_le32_read(rec + FG_ROT_OFF_CRC)) {
        return FG_ERR_CRC;
    }
    n_revoke = rec[FG_ROT_OFF_N_REVOKE];
    if (fg__bytes_zero(rec + FG_ROT_OFF_RESERVED, 3u) == 0u || n_revoke > FG_ROT_MAX_REVOKE ||
        fg__bytes_zero(rec + FG_ROT_OFF_REVOKE + 8u * n_revoke, 8u * (FG_ROT_MAX_REVOKE - n_revoke)) == 0u) {
        return FG_ERR_VERSION;
    }
    if (abi->keyset != NULL) {
        *next = *abi->keyset;
    } else {
        fg_keyset_root(abi, next);
    }
    {
        fg_abi_t cur = *abi;
        cur.keyset = next; /* the set as it is now (a copy) */
        st = fg_keyset_find(&cur, rec + FG_ROT_OFF_SIGNER_KEY_ID, &signer);
    }
    if (st == FG_OK) {
        signer = next->keys[fg__keyset_slot(next, rec + FG_ROT_OFF_SIGNER_KEY_ID)];
        st = fg_ed25519_verify(rec + FG_ROT_OFF_SIGNER_SIG, signer, rec, FG_ROT_SIGNED_BYTES);
    }
    new_key = rec + FG_ROT_OFF_NEW_KEY;
    if (st == FG_OK && fg_ed25519_key_ok(new_key) == 0u) {
        st = FG_ERR_KEYSET;
    }
    if (st == FG_OK) {
        st = fg_ed25519_verify(rec + FG_ROT_OFF_NEW_SIG, new_key, rec, FG_ROT_SIGNED_BYTES);
    }
    if (st == FG_OK && (abi->device_id == NULL || fg__bytes_zero(abi->device_id, FG_DEVICE_ID_SIZE) != 0u ||
                        fg__bytes_equal(rec + FG_ROT_OFF_DEVICE_ID, abi->device_id, FG_DEVICE_ID_SIZE) == 0u)) {
        st = FG_ERR_DEVICE;
    }
    if (st == FG_OK && fg_le32_read(rec + FG_ROT_OFF_EPOCH) <= next->epoch) {
        st = FG_ERR_ROLLBACK;
    }
    if (st == FG_OK && fg__keyset_slot(next, new_key) != FG_KEYSET_MAX) {
        st = FG_ERR_KEYSET;
    }
    for (j = 0u; st == FG_OK && j < n_revoke; ++j) {
        k = fg__keyset_slot(next, rec + FG_ROT_OFF_REVOKE + 8u * j);
        if (k == FG_KEYSET_MAX || next->state[k] != FG_KEY_ACTIVE) {
            st = FG_ERR_KEYSET; /* unknown, already revoked, or named twice */
        } else {
            next->state[k] = FG_KEY_REVOKED;
        }
    }
    for (k = 0u; st == FG_OK && k < FG_KEYSET_MAX && slot == FG_KEYSET_MAX; ++k) {
        slot = (next->state[k] == FG_KEY_EMPTY) ? k : slot;
    }
    for (k = 0u; st == FG_OK && k < FG_KEYSET_MAX && slot == FG_KEYSET_MAX; ++k) {
        slot = (next->state[k] == FG_KEY_REVOKED) ? k : slot;
    }
    if (st == FG_OK && slot == FG_KEYSET_MAX) {
        st = FG_ERR_KEYSET; /* every slot holds an active key: revoke one */
    }
    if (st != FG_OK) {
        return st;
    }
    next->state[slot] = FG_KEY_ACTIVE;
    for (j = 0u; j < FG_ED25519_KEY_SIZE; ++j) {
        next->keys[slot][j] = new_key[j];
    }
    next->epoch = fg_le32_read(rec + FG_ROT_OFF_EPOCH);
    return FG_OK;
}

/* Add a trusted segment (e.g. the compiled-in base forest) to *totals; scans its leaves once. */
static inline void fg_totals_add_segment(fg_totals_t *totals, const fg_segment_t *seg)
{
    const uint32_t m = fg_segment_leaf_max_abs(seg); /* either node layout */
    const uint32_t wn = (uint32_t)seg->weight * (uint32_t)seg->n_trees;
    totals->n_trees += seg->n_trees;
    totals->total_weight += wn;
    totals->leaf_mass += wn * m;
}

#ifdef __cplusplus
}
#endif

#endif /* FG_SEGMENT_H */
