/*
 * fg_segment.h - loader of runtime model-update blobs (C99, integer only, no malloc, no recursion).
 *
 * A blob (docs/blob-format.md, format version 2) carries one update segment: a 128-byte
 * little-endian header, the node words + roots that fg_runtime.h walks, self-test vectors, an
 * Ed25519 signature (RFC 8032, over header + payload + self-tests) and a CRC-32 trailer.
 * fg_segment_validate() checks EVERYTHING once, before use, and returns the FIRST failed check;
 * the signature is verified right after the fixed header and the CRC, before any other field is
 * trusted. On success the returned fg_segment_t points into the blob (zero copy), so the hot path
 * fg_forest_predict() stays check-free. forestgen.update.blob.validate_blob() is the Python mirror:
 * same checks, same order, same codes.
 *
 * Memory rule: the validator reads the blob only with byte loads (no alignment or aliasing
 * assumption, never outside [blob, blob + len) for any input bytes; fuzzed under ASan/UBSan). The
 * runtime walk then reads the node words in place as const uint32_t, so the blob must sit at a
 * 4-byte-aligned address in memory that may be read as uint32_t: a uint32_t array, or flash /
 * memory with no declared type (FG_ERR_NULL if misaligned).
 *
 * Signatures: Ed25519 verification uses Monocypher 4.0.3 (monocypher.c/.h next to this header,
 * fetched by install.sh, exported with the model) for the curve arithmetic and fg_sha512.h for the
 * hash. Unsigned blobs (sig_kind 0) are refused with FG_ERR_UNSIGNED unless the loader is compiled
 * with -DFG_ALLOW_UNSIGNED_DEV (development builds only). Segments the device fitted itself
 * (sig_kind 2, docs/personalise.md) carry a keyed BLAKE2b-512 MAC (Monocypher crypto_blake2b_keyed)
 * under the board's secret 32-byte key (fg_abi_t.local_key, never exported, never in a blob) in the
 * same 64-byte trailer field, checked at the same step as a signature: a forged or other-device
 * local blob fails KEY / SIGNATURE before any other field is read. Header byte 47 is the speed band
 * the segment was fitted on (0 any, 1 comfortable, 2 fast).
 *
 * Check order (first failure wins):
 *   NULL      blob/abi/totals/out NULL, or blob not 4-byte aligned
 *   LENGTH    len < 132 (header + CRC)
 *   MAGIC     bytes 0..3 != "FGSB"
 *   VERSION   format version != 2
 *   LENGTH    header_size != 128 or total_len != len
 *   CRC       CRC-32 (IEEE, as zlib) of bytes [0, len-4) != last 4 bytes
 *   VERSION   unknown sig_kind / flags, layout > 2, layout_info != 0 unless layout 2 (or its top
 *             byte), band > 2, non-zero reserved bytes; built with FG_WALK_HEAP_ONLY (fg_runtime.h: no
 *             pair/pre-order walk): any blob that is not layout 2 with n_heap == n_trees
 *   UNSIGNED  sig_kind 0 and not built with FG_ALLOW_UNSIGNED_DEV
 *   LENGTH    signed (kind 1 or 2) but len < 196
 *   KEY       kind 1: no trusted key or key_id != its first 8 bytes;
 *             kind 2: no local key or key_id != fg_blob_local_key_id(local key)
 *   SIGNATURE kind 1: Ed25519 check of the 64 bytes before the CRC over [0, len-68) fails;
 *             kind 2: those 64 bytes != keyed BLAKE2b-512 of [0, len-68) (constant-time compare)
 *   ABI       abi_id or n_features differ from the base model's
 *   BASE      base_id differs from the compiled-in base model's identity
 *   ROLLBACK  security_counter < max(1, abi->min_security_counter)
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

#define FG_BLOB_MAGIC 0x42534746u /* "FGSB" read as a little-endian uint32 */
#define FG_BLOB_VERSION 2u
#define FG_BLOB_HEADER_SIZE 128u
#define FG_BLOB_CRC_SIZE 4u
#define FG_BLOB_SIG_SIZE 64u
#define FG_BLOB_SIGNED_TRAILER 68u /* signature + CRC */
#define FG_BLOB_KEY_ID_SIZE 8u
#define FG_BLOB_BASE_ID_SIZE 32u
#define FG_ED25519_KEY_SIZE 32u
#define FG_BLOB_SIG_NONE 0u    /* unsigned: development builds only */
#define FG_BLOB_SIG_ED25519 1u /* Ed25519 (RFC 8032, SHA-512) */
#define FG_BLOB_SIG_LOCAL 2u   /* device-local: keyed BLAKE2b-512 MAC under the board's secret key */
#define FG_LOCAL_KEY_SIZE 32u
#define FG_BAND_ANY 0u         /* header byte 47: speed band the segment was fitted on */
#define FG_BAND_COMFORTABLE 1u
#define FG_BAND_FAST 2u
#define FG_BAND_MAX 2u
#define FG_BLOB_FLAG_SELFTEST 0x01u
#ifndef FG_SEGMENT_MAX_DEPTH
#define FG_SEGMENT_MAX_DEPTH 16u /* size of the validator's explicit stack (words on the C stack) */
#endif

/* Header byte offsets (all fields little-endian). */
#define FG_BLOB_OFF_VERSION 4u
#define FG_BLOB_OFF_HEADER_SIZE 6u
#define FG_BLOB_OFF_TOTAL_LEN 8u
#define FG_BLOB_OFF_ABI_ID 12u
#define FG_BLOB_OFF_SEQ 16u
#define FG_BLOB_OFF_COUNTER 20u
#define FG_BLOB_OFF_N_NODES 24u
#define FG_BLOB_OFF_PAYLOAD_LEN 28u
#define FG_BLOB_OFF_N_TREES 32u
#define FG_BLOB_OFF_WEIGHT 34u
#define FG_BLOB_OFF_LEAF_MIN 36u
#define FG_BLOB_OFF_LEAF_MAX 38u
#define FG_BLOB_OFF_MAX_DEPTH 40u
#define FG_BLOB_OFF_N_FEATURES 41u
#define FG_BLOB_OFF_SIG_KIND 42u
#define FG_BLOB_OFF_FLAGS 43u
#define FG_BLOB_OFF_N_TESTS 44u
#define FG_BLOB_OFF_LAYOUT 46u /* node layout of the segment: FG_LAYOUT_PREORDER, _PAIR or _HEAP */
#define FG_BLOB_OFF_BAND 47u /* speed band (FG_BAND_*) */
#define FG_BLOB_OFF_TESTS_LEN 48u
#define FG_BLOB_OFF_LAYOUT_INFO 52u /* layout 2: n_heap | heap_depth << 16 (bits 24..31 zero); else 0 */
#define FG_BLOB_OFF_KEY_ID 56u
#define FG_BLOB_OFF_BASE_ID 64u
#define FG_BLOB_OFF_RESERVED 96u

/* What the device accepts: the base model's ABI, identity and trusted key, plus budgets. */
typedef struct {
    uint32_t abi_id;               /* forestgen.update.blob.BaseAbi.abi_id of the compiled-in base model */
    uint32_t n_features;           /* inputs of the base model (1..16) */
    uint32_t max_depth;            /* deepest tree accepted (capped at FG_SEGMENT_MAX_DEPTH) */
    uint32_t max_nodes;            /* memory budget: node words of one segment */
    uint32_t max_total_trees;      /* tree budget of the whole forest after activation */
    const uint8_t *public_key;     /* 32-byte Ed25519 key blobs must be signed with (NULL: none) */
    const uint8_t *base_id;        /* 32-byte identity of the compiled-in base (NAME_BASE_ID) */
    uint32_t min_security_counter; /* lowest security counter accepted (A/B: highest confirmed + 1) */
    const uint8_t *local_key;      /* 32-byte secret of this board for sig_kind 2 (NULL: local blobs refused) */
} fg_abi_t;

/* Running totals of the active forest (base + validated segments). */
typedef struct {
    uint32_t n_trees;      /* sum of n_trees */
    uint32_t total_weight; /* W = sum of weight * n_trees */
    uint32_t leaf_mass;    /* sum of weight * n_trees * max|leaf| */
} fg_totals_t;

/* Parsed header of a blob (filled by fg_blob_header_read; meaningful after validation). */
typedef struct {
    uint32_t total_len, abi_id, seq, security_counter, n_nodes, payload_len, tests_len, layout_info;
    uint16_t version, header_size, n_trees, weight, n_tests;
    int16_t leaf_min, leaf_max;
    uint8_t max_depth, n_features, sig_kind, flags, layout, band;
} fg_blob_header_t;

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

/* ---------------------------------------------------------------- CRC-32 (IEEE 802.3, as zlib) */

/* Continue a CRC-32: start with crc = 0; nibble table (64 bytes of flash). */
static inline uint32_t fg_crc32_update(uint32_t crc, const uint8_t *p, uint32_t n)
{
    static const uint32_t tab[16] = {0x00000000u, 0x1DB71064u, 0x3B6E20C8u, 0x26D930ACu,
                                     0x76DC4190u, 0x6B6B51F4u, 0x4DB26158u, 0x5005713Cu,
                                     0xEDB88320u, 0xF00F9344u, 0xD6D6A3E8u, 0xCB61B38Cu,
                                     0x9B64C2B0u, 0x86D3D2D4u, 0xA00AE278u, 0xBDBDF21Cu};
    uint32_t i;
    crc = ~crc;
    for (i = 0u; i < n; ++i) {
        crc ^= p[i];
        crc = (crc >> 4) ^ tab[crc & 0xFu];
        crc = (crc >> 4) ^ tab[crc & 0xFu];
    }
    return ~crc;
}

/* ---------------------------------------------------------------- Ed25519 (RFC 8032) */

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

/* Ed25519 verification of sig (R || S) over msg[0..len) with public key pub: FG_OK or
 * FG_ERR_SIGNATURE. S >= L and points off the curve are refused by Monocypher, non-canonical
 * encodings of R and A here; h = SHA-512(R || A || M) mod L (RFC 8032 section 5.1.7; Monocypher
 * checks the cofactored equation [8][S]B = [8]R + [8][h]A). */
static inline fg_status_t fg_ed25519_verify(const uint8_t sig[64], const uint8_t pub[32], const uint8_t *msg,
                                            uint32_t len)
{
    fg_sha512_t sha;
    uint8_t digest[64];
    uint8_t h_ram[32];
    if (fg__ed25519_canonical(sig) == 0u || fg__ed25519_canonical(pub) == 0u) {
        return FG_ERR_SIGNATURE;
    }
    fg_sha512_init(&sha);
    fg_sha512_update(&sha, sig, 32u);
    fg_sha512_update(&sha, pub, 32u);
    fg_sha512_update(&sha, msg, len);
    fg_sha512_final(&sha, digest);
    crypto_eddsa_reduce(h_ram, digest);
    return (crypto_eddsa_check_equation(sig, pub, h_ram) == 0) ? FG_OK : FG_ERR_SIGNATURE;
}

/* ---------------------------------------------------------------- device-local MAC (sig_kind 2) */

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

/* ---------------------------------------------------------------- header */

/* Declared total length of the blob starting at p (0 if fewer than 12 bytes are available). */
static inline uint32_t fg_blob_length(const uint8_t *p, uint32_t avail)
{
    return (p != NULL && avail >= 12u) ? fg_le32_read(p + FG_BLOB_OFF_TOTAL_LEN) : 0u;
}

/* Decode the header fields of a blob of at least FG_BLOB_HEADER_SIZE bytes (no checks). */
static inline void fg_blob_header_read(const uint8_t *p, fg_blob_header_t *h)
{
    h->version = fg_le16_read(p + FG_BLOB_OFF_VERSION);
    h->header_size = fg_le16_read(p + FG_BLOB_OFF_HEADER_SIZE);
    h->total_len = fg_le32_read(p + FG_BLOB_OFF_TOTAL_LEN);
    h->abi_id = fg_le32_read(p + FG_BLOB_OFF_ABI_ID);
    h->seq = fg_le32_read(p + FG_BLOB_OFF_SEQ);
    h->security_counter = fg_le32_read(p + FG_BLOB_OFF_COUNTER);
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
}

/* Bytes of the self-test section: int16 inputs padded to 4, then int32 outputs. */
static inline uint64_t fg_blob_tests_length(uint32_t n_tests, uint32_t n_features)
{
    const uint64_t x_bytes = 2u * (uint64_t)n_tests * n_features;
    return ((x_bytes + 3u) & ~(uint64_t)3u) + 4u * (uint64_t)n_tests;
}

/* 1 if n bytes at a equal those at b. */
static inline uint32_t fg__bytes_equal(const uint8_t *a, const uint8_t *b, uint32_t n)
{
    uint32_t i, diff = 0u;
    for (i = 0u; i < n; ++i) {
        diff |= (uint32_t)a[i] ^ (uint32_t)b[i];
    }
    return (diff == 0u) ? 1u : 0u;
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

/* Length, magic, version, CRC-32, field/flag kinds and the signature; fills *h. */
static inline fg_status_t fg__blob_check_envelope(const uint8_t *blob, uint32_t len, const fg_abi_t *abi,
                                                  fg_blob_header_t *h)
{
    uint32_t i;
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
        (h->layout_info >> 24) != 0u || h->band > FG_BAND_MAX) {
        return FG_ERR_VERSION;
    }
#if defined(FG_WALK_HEAP_ONLY) /* a heap-only walk (fg_runtime.h) has no pair or pre-order walk: refuse such blobs */
    if (h->layout != FG_LAYOUT_HEAP || fg__blob_n_heap(h) != (uint32_t)h->n_trees) {
        return FG_ERR_VERSION;
    }
#endif
    for (i = FG_BLOB_OFF_RESERVED; i < FG_BLOB_HEADER_SIZE; ++i) {
        if (blob[i] != 0u) {
            return FG_ERR_VERSION;
        }
    }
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
        uint8_t id[FG_BLOB_KEY_ID_SIZE];
        const uint32_t end = len - FG_BLOB_CRC_SIZE - FG_BLOB_SIG_SIZE;
        if (abi->local_key == NULL) {
            return FG_ERR_KEY;
        }
        fg_blob_local_key_id(abi->local_key, id);
        if (fg__bytes_equal(blob + FG_BLOB_OFF_KEY_ID, id, FG_BLOB_KEY_ID_SIZE) == 0u) {
            return FG_ERR_KEY;
        }
        return fg_blob_local_verify(blob + end, abi->local_key, blob, end);
    }
    if (abi->public_key == NULL || fg__bytes_equal(blob + FG_BLOB_OFF_KEY_ID, abi->public_key, FG_BLOB_KEY_ID_SIZE) == 0u) {
        return FG_ERR_KEY;
    }
    {
        const uint32_t end = len - FG_BLOB_CRC_SIZE - FG_BLOB_SIG_SIZE;
        return fg_ed25519_verify(blob + end, abi->public_key, blob, end);
    }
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
    if (h->security_counter < min_counter) {
        return FG_ERR_ROLLBACK;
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

/*
 * Validate a blob of len bytes for the base model described by abi, given the totals of the
 * forest it will join (*totals: base + segments already accepted). On FG_OK, *out points into
 * blob (which must stay mapped and unchanged) and *totals is updated to include the segment;
 * on failure neither is touched. Returns the first failed check (see the list at the top).
 */
static inline fg_status_t fg_segment_validate(const uint8_t *blob, uint32_t len, const fg_abi_t *abi,
                                              fg_totals_t *totals, fg_segment_t *out)
{
    fg_blob_header_t h;
    fg_status_t st;
    uint32_t t, depth_limit = 0u;
    const uint8_t *nodes;
    const uint8_t *roots;
    if (blob == NULL || abi == NULL || totals == NULL || out == NULL || ((uintptr_t)blob & 3u) != 0u) {
        return FG_ERR_NULL;
    }
    st = fg__blob_check_envelope(blob, len, abi, &h);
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
static inline uint32_t fg_blob_counter(const uint8_t *blob) { return fg_le32_read(blob + FG_BLOB_OFF_COUNTER); }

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
