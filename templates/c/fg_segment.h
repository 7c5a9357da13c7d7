/*
 * fg_segment.h - loader of runtime model-update blobs (C99, integer only, no malloc, no recursion).
 *
 * A blob (docs/blob-format.md) carries one update segment: a 64-byte little-endian header, the
 * node words + roots that fg_runtime.h walks, optional self-test vectors and an integrity trailer
 * (optional SHA-256, then CRC-32). fg_segment_validate() checks EVERYTHING once, before use, and
 * returns the FIRST failed check; on success the returned fg_segment_t points into the blob
 * (zero copy), so the hot path fg_forest_predict() stays check-free. The validator reads the blob
 * byte by byte and never outside [blob, blob + len) for any input bytes (fuzzed under ASan/UBSan).
 * forestgen.blob.validate_blob() is the Python mirror: same checks, same order, same codes.
 *
 * Check order (first failure wins):
 *   NULL     blob/abi/totals/out NULL, or blob not 4-byte aligned
 *   LENGTH   len < 68 (header + CRC)
 *   MAGIC    bytes 0..3 != "FGSB"
 *   VERSION  format version != 1
 *   LENGTH   header_size != 64 or total_len != len
 *   CRC      CRC-32 (IEEE, as zlib) of bytes [0, len-4) != last 4 bytes
 *   VERSION  unknown integrity kind / flags, non-zero reserved bytes
 *   LENGTH   SHA-256 trailer declared but len < 100;  HASH  SHA-256 of [0, len-36) mismatch
 *   ABI      abi_id or n_features differ from the base model's, or host is not little-endian
 *   WEIGHT   n_trees == 0 or weight == 0
 *   LENGTH   n_nodes < n_trees, payload/tests/trailer lengths inconsistent with len
 *   DEPTH    declared max depth > min(abi->max_depth, FG_SEGMENT_MAX_DEPTH)
 *   LEAF     leaf_min > leaf_max
 *   BUDGET   n_nodes > abi->max_nodes, or total trees after > abi->max_total_trees
 *   OVERFLOW 2 * (mass + w*n*max|leaf|) + W_after > INT32_MAX (architecture.md accumulator bound)
 *   ROOT     roots[0] != 0, roots not strictly increasing, or a root >= n_nodes
 *   per tree, node by node in pre-order: FEATURE (internal f >= n_features or leaf f != 0),
 *            DEPTH (node below the depth limit), CHILD (r < 2, right child outside its own tree,
 *            not exactly after the left subtree, or nodes left unreachable), LEAF (leaf value
 *            outside [leaf_min, leaf_max]).
 */
#ifndef FG_SEGMENT_H
#define FG_SEGMENT_H

#include <stdint.h>

#include "fg_runtime.h"

#define FG_BLOB_MAGIC 0x42534746u /* "FGSB" read as a little-endian uint32 */
#define FG_BLOB_VERSION 1u
#define FG_BLOB_HEADER_SIZE 64u
#define FG_BLOB_CRC_SIZE 4u
#define FG_BLOB_SHA_SIZE 32u
#define FG_BLOB_INTEGRITY_CRC32 1u
#define FG_BLOB_INTEGRITY_CRC32_SHA256 2u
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
#define FG_BLOB_OFF_N_NODES 20u
#define FG_BLOB_OFF_PAYLOAD_LEN 24u
#define FG_BLOB_OFF_N_TREES 28u
#define FG_BLOB_OFF_WEIGHT 30u
#define FG_BLOB_OFF_LEAF_MIN 32u
#define FG_BLOB_OFF_LEAF_MAX 34u
#define FG_BLOB_OFF_MAX_DEPTH 36u
#define FG_BLOB_OFF_N_FEATURES 37u
#define FG_BLOB_OFF_INTEGRITY 38u
#define FG_BLOB_OFF_FLAGS 39u
#define FG_BLOB_OFF_N_TESTS 40u
#define FG_BLOB_OFF_RESERVED0 42u
#define FG_BLOB_OFF_TESTS_LEN 44u
#define FG_BLOB_OFF_RESERVED 48u

/* What the device accepts: the base model's ABI id and feature count, plus budgets. */
typedef struct {
    uint32_t abi_id;          /* forestgen.blob.BaseAbi.abi_id of the compiled-in base model */
    uint32_t n_features;      /* inputs of the base model (1..16) */
    uint32_t max_depth;       /* deepest tree accepted (capped at FG_SEGMENT_MAX_DEPTH) */
    uint32_t max_nodes;       /* memory budget: node words of one segment */
    uint32_t max_total_trees; /* tree budget of the whole forest after activation */
} fg_abi_t;

/* Running totals of the active forest (base + validated segments). */
typedef struct {
    uint32_t n_trees;      /* sum of n_trees */
    uint32_t total_weight; /* W = sum of weight * n_trees */
    uint32_t leaf_mass;    /* sum of weight * n_trees * max|leaf| */
} fg_totals_t;

/* Parsed header of a blob (filled by fg_blob_header_read; meaningful after validation). */
typedef struct {
    uint32_t total_len, abi_id, seq, n_nodes, payload_len, tests_len;
    uint16_t version, header_size, n_trees, weight, n_tests, reserved0;
    int16_t leaf_min, leaf_max;
    uint8_t max_depth, n_features, integrity, flags;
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

/* ---------------------------------------------------------------- SHA-256 (FIPS 180-4) */

typedef struct {
    uint32_t state[8];
    uint32_t total_lo, total_hi; /* message length in bytes */
    uint8_t buf[64];
    uint32_t used;
} fg_sha256_t;

static inline uint32_t fg__ror32(uint32_t x, uint32_t n) { return (x >> n) | (x << (32u - n)); }

static inline void fg__sha256_block(uint32_t st[8], const uint8_t *blk)
{
    static const uint32_t k[64] = {
        0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u, 0x923f82a4u, 0xab1c5ed5u,
        0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u, 0x72be5d74u, 0x80deb1feu, 0x9bdc06a7u, 0xc19bf174u,
        0xe49b69c1u, 0xefbe4786u, 0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu, 0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau,
        0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u, 0xc6e00bf3u, 0xd5a79147u, 0x06ca6351u, 0x14292967u,
        0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu, 0x53380d13u, 0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u,
        0xa2bfe8a1u, 0xa81a664bu, 0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u,
        0x19a4c116u, 0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au, 0x5b9cca4fu, 0x682e6ff3u,
        0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u, 0x90befffau, 0xa4506cebu, 0xbef9a3f7u, 0xc67178f2u};
    uint32_t w[64], v[8], t1, t2;
    uint32_t i;
    for (i = 0u; i < 16u; ++i) {
        w[i] = ((uint32_t)blk[4u * i] << 24) | ((uint32_t)blk[4u * i + 1u] << 16) |
               ((uint32_t)blk[4u * i + 2u] << 8) | (uint32_t)blk[4u * i + 3u];
    }
    for (i = 16u; i < 64u; ++i) {
        uint32_t s0 = fg__ror32(w[i - 15u], 7u) ^ fg__ror32(w[i - 15u], 18u) ^ (w[i - 15u] >> 3);
        uint32_t s1 = fg__ror32(w[i - 2u], 17u) ^ fg__ror32(w[i - 2u], 19u) ^ (w[i - 2u] >> 10);
        w[i] = w[i - 16u] + s0 + w[i - 7u] + s1;
    }
    for (i = 0u; i < 8u; ++i) {
        v[i] = st[i];
    }
    for (i = 0u; i < 64u; ++i) {
        t1 = v[7] + (fg__ror32(v[4], 6u) ^ fg__ror32(v[4], 11u) ^ fg__ror32(v[4], 25u)) +
             ((v[4] & v[5]) ^ (~v[4] & v[6])) + k[i] + w[i];
        t2 = (fg__ror32(v[0], 2u) ^ fg__ror32(v[0], 13u) ^ fg__ror32(v[0], 22u)) +
             ((v[0] & v[1]) ^ (v[0] & v[2]) ^ (v[1] & v[2]));
        v[7] = v[6];
        v[6] = v[5];
        v[5] = v[4];
        v[4] = v[3] + t1;
        v[3] = v[2];
        v[2] = v[1];
        v[1] = v[0];
        v[0] = t1 + t2;
    }
    for (i = 0u; i < 8u; ++i) {
        st[i] += v[i];
    }
}

static inline void fg_sha256_init(fg_sha256_t *c)
{
    static const uint32_t iv[8] = {0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
                                   0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u};
    uint32_t i;
    for (i = 0u; i < 8u; ++i) {
        c->state[i] = iv[i];
    }
    c->total_lo = 0u;
    c->total_hi = 0u;
    c->used = 0u;
}

static inline void fg_sha256_update(fg_sha256_t *c, const uint8_t *p, uint32_t n)
{
    uint32_t i;
    for (i = 0u; i < n; ++i) {
        c->buf[c->used++] = p[i];
        if (c->used == 64u) {
            fg__sha256_block(c->state, c->buf);
            c->used = 0u;
        }
    }
    c->total_lo += n;
    if (c->total_lo < n) {
        c->total_hi += 1u;
    }
}

static inline void fg_sha256_final(fg_sha256_t *c, uint8_t digest[32])
{
    const uint32_t bits_hi = (c->total_hi << 3) | (c->total_lo >> 29);
    const uint32_t bits_lo = c->total_lo << 3;
    uint32_t i;
    c->buf[c->used++] = 0x80u;
    if (c->used > 56u) {
        while (c->used < 64u) {
            c->buf[c->used++] = 0u;
        }
        fg__sha256_block(c->state, c->buf);
        c->used = 0u;
    }
    while (c->used < 56u) {
        c->buf[c->used++] = 0u;
    }
    for (i = 0u; i < 4u; ++i) {
        c->buf[56u + i] = (uint8_t)(bits_hi >> (24u - 8u * i));
        c->buf[60u + i] = (uint8_t)(bits_lo >> (24u - 8u * i));
    }
    fg__sha256_block(c->state, c->buf);
    for (i = 0u; i < 32u; ++i) {
        digest[i] = (uint8_t)(c->state[i / 4u] >> (24u - 8u * (i % 4u)));
    }
}

/* ---------------------------------------------------------------- header */

/* Declared total length of the blob starting at p (0 if fewer than 12 bytes are available). */
static inline uint32_t fg_blob_length(const uint8_t *p, uint32_t avail)
{
    return (p != 0 && avail >= 12u) ? fg_le32_read(p + FG_BLOB_OFF_TOTAL_LEN) : 0u;
}

/* Decode the header fields of a blob of at least FG_BLOB_HEADER_SIZE bytes (no checks). */
static inline void fg_blob_header_read(const uint8_t *p, fg_blob_header_t *h)
{
    h->version = fg_le16_read(p + FG_BLOB_OFF_VERSION);
    h->header_size = fg_le16_read(p + FG_BLOB_OFF_HEADER_SIZE);
    h->total_len = fg_le32_read(p + FG_BLOB_OFF_TOTAL_LEN);
    h->abi_id = fg_le32_read(p + FG_BLOB_OFF_ABI_ID);
    h->seq = fg_le32_read(p + FG_BLOB_OFF_SEQ);
    h->n_nodes = fg_le32_read(p + FG_BLOB_OFF_N_NODES);
    h->payload_len = fg_le32_read(p + FG_BLOB_OFF_PAYLOAD_LEN);
    h->n_trees = fg_le16_read(p + FG_BLOB_OFF_N_TREES);
    h->weight = fg_le16_read(p + FG_BLOB_OFF_WEIGHT);
    h->leaf_min = fg_s16_from_u16(fg_le16_read(p + FG_BLOB_OFF_LEAF_MIN));
    h->leaf_max = fg_s16_from_u16(fg_le16_read(p + FG_BLOB_OFF_LEAF_MAX));
    h->max_depth = p[FG_BLOB_OFF_MAX_DEPTH];
    h->n_features = p[FG_BLOB_OFF_N_FEATURES];
    h->integrity = p[FG_BLOB_OFF_INTEGRITY];
    h->flags = p[FG_BLOB_OFF_FLAGS];
    h->n_tests = fg_le16_read(p + FG_BLOB_OFF_N_TESTS);
    h->reserved0 = fg_le16_read(p + FG_BLOB_OFF_RESERVED0);
    h->tests_len = fg_le32_read(p + FG_BLOB_OFF_TESTS_LEN);
}

/* Bytes of the self-test section: int16 inputs padded to 4, then int32 outputs. */
static inline uint64_t fg_blob_tests_length(uint32_t n_tests, uint32_t n_features)
{
    const uint64_t x_bytes = 2u * (uint64_t)n_tests * n_features;
    return ((x_bytes + 3u) & ~(uint64_t)3u) + 4u * (uint64_t)n_tests;
}

/* ---------------------------------------------------------------- validation steps */

/* Length, magic, version, CRC-32, integrity kind and SHA-256; fills *h. */
static inline fg_status_t fg__blob_check_envelope(const uint8_t *blob, uint32_t len, fg_blob_header_t *h)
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
    if ((h->integrity != FG_BLOB_INTEGRITY_CRC32 && h->integrity != FG_BLOB_INTEGRITY_CRC32_SHA256) ||
        ((uint32_t)h->flags & ~FG_BLOB_FLAG_SELFTEST) != 0u || h->reserved0 != 0u) {
        return FG_ERR_VERSION;
    }
    for (i = FG_BLOB_OFF_RESERVED; i < FG_BLOB_HEADER_SIZE; ++i) {
        if (blob[i] != 0u) {
            return FG_ERR_VERSION;
        }
    }
    if (h->integrity == FG_BLOB_INTEGRITY_CRC32_SHA256) {
        fg_sha256_t sha;
        uint8_t digest[32];
        uint32_t end;
        if (len < FG_BLOB_HEADER_SIZE + FG_BLOB_SHA_SIZE + FG_BLOB_CRC_SIZE) {
            return FG_ERR_LENGTH;
        }
        end = len - FG_BLOB_CRC_SIZE - FG_BLOB_SHA_SIZE;
        fg_sha256_init(&sha);
        fg_sha256_update(&sha, blob, end);
        fg_sha256_final(&sha, digest);
        for (i = 0u; i < FG_BLOB_SHA_SIZE; ++i) {
            if (digest[i] != blob[end + i]) {
                return FG_ERR_HASH;
            }
        }
    }
    return FG_OK;
}

/* Little-endian host check: the magic bytes read natively must give FG_BLOB_MAGIC. */
static inline int fg__host_is_little_endian(const uint8_t *blob)
{
    return *(const uint32_t *)(const void *)blob == FG_BLOB_MAGIC;
}

/* ABI, layout, budgets and the accumulator bound; *depth_limit = depth accepted per tree. */
static inline fg_status_t fg__blob_check_header(const uint8_t *blob, uint32_t len, const fg_blob_header_t *h,
                                                const fg_abi_t *abi, const fg_totals_t *before,
                                                uint32_t *depth_limit)
{
    const uint64_t trailer = FG_BLOB_CRC_SIZE + ((h->integrity == FG_BLOB_INTEGRITY_CRC32_SHA256) ? FG_BLOB_SHA_SIZE : 0u);
    const uint32_t cap = (abi->max_depth < FG_SEGMENT_MAX_DEPTH) ? abi->max_depth : FG_SEGMENT_MAX_DEPTH;
    uint64_t wn, m, mass;
    if (h->abi_id != abi->abi_id || (uint32_t)h->n_features != abi->n_features ||
        !fg__host_is_little_endian(blob)) {
        return FG_ERR_ABI;
    }
    if (h->n_trees == 0u || h->weight == 0u) {
        return FG_ERR_WEIGHT;
    }
    if (h->n_nodes < (uint32_t)h->n_trees ||
        (uint64_t)h->payload_len != 4u * ((uint64_t)h->n_nodes + h->n_trees) ||
        (((uint32_t)h->flags & FG_BLOB_FLAG_SELFTEST) != 0u) != (h->n_tests > 0u) ||
        (uint64_t)h->tests_len != fg_blob_tests_length(h->n_tests, h->n_features) ||
        FG_BLOB_HEADER_SIZE + (uint64_t)h->payload_len + h->tests_len + trailer != (uint64_t)len) {
        return FG_ERR_LENGTH;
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
    if (2u * mass + (uint64_t)before->total_weight + wn > (uint64_t)INT32_MAX) {
        return FG_ERR_OVERFLOW;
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
    if (blob == 0 || abi == 0 || totals == 0 || out == 0 || ((uintptr_t)blob & 3u) != 0u) {
        return FG_ERR_NULL;
    }
    st = fg__blob_check_envelope(blob, len, &h);
    if (st == FG_OK) {
        st = fg__blob_check_header(blob, len, &h, abi, totals, &depth_limit);
    }
    if (st != FG_OK) {
        return st;
    }
    nodes = blob + FG_BLOB_HEADER_SIZE;
    roots = nodes + 4u * h.n_nodes;
    st = fg__blob_check_roots(roots, h.n_trees, h.n_nodes);
    for (t = 0u; st == FG_OK && t < (uint32_t)h.n_trees; ++t) {
        const uint32_t end = (t + 1u < (uint32_t)h.n_trees) ? fg_le32_read(roots + 4u * (t + 1u)) : h.n_nodes;
        st = fg__blob_check_tree(nodes, fg_le32_read(roots + 4u * t), end, &h, depth_limit);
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
    out->nodes = (const uint32_t *)(const void *)nodes;
    out->roots = (const uint32_t *)(const void *)roots;
    out->n_nodes = h.n_nodes;
    out->n_trees = h.n_trees;
    out->weight = h.weight;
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

/* Sequence number of a blob (header field; meaningful after validation). */
static inline uint32_t fg_blob_seq(const uint8_t *blob) { return fg_le32_read(blob + FG_BLOB_OFF_SEQ); }

/* Add a trusted segment (e.g. the compiled-in base forest) to *totals; scans its leaves once. */
static inline void fg_totals_add_segment(fg_totals_t *totals, const fg_segment_t *seg)
{
    uint32_t i, m = 0u;
    const uint32_t wn = (uint32_t)seg->weight * (uint32_t)seg->n_trees;
    for (i = 0u; i < seg->n_nodes; ++i) {
        const uint32_t w = seg->nodes[i];
        if (fg_node_offset(w) == 0u) {
            const int32_t v = fg_node_value(w);
            const uint32_t a = (uint32_t)((v < 0) ? -v : v);
            m = (a > m) ? a : m;
        }
    }
    totals->n_trees += seg->n_trees;
    totals->total_weight += wn;
    totals->leaf_mass += wn * m;
}

#endif /* FG_SEGMENT_H */
