/*
 * fg_fuzz.c - seeded mutation fuzzer of fg_segment_validate(), fg_keyset_apply() and fg_provision_read()
 * (build with ASan + UBSan, see run.py).
 *
 *   fg_fuzz ITERATIONS SEED KEYSEED_HEX NEWKEYSEED_HEX DEVICE_ID_HEX BOARD_KEY_HEX seed1.fgsb [...]
 *
 * Seeds ending in .fgrr are key-rotation records, in .fgpr provisioning records, the others blobs.
 * Each input is a valid seed blob mutated 1..8 times (bit flips, bytes, words, node fields,
 * header fields, truncation, extension, deletion, duplication, splicing), then usually
 * "resealed": total_len fixed, the Ed25519 signature recomputed with the test key (KEYSEED_HEX,
 * the 32-byte seed of fuzz/seeds.py test_key(); RFC 8032 signing from Monocypher's low-level
 * scalar functions and fg_sha512.h) and the CRC-32 recomputed, so the fuzzer gets past the
 * signature to the semantic and structural checks; a device-local blob (sig_kind 2) is resealed with
 * the board key (BOARD_KEY_HEX) when the device has one. The device is the unit DEVICE_ID_HEX, of a
 * random class, trusting the base identity of fuzz/seeds.py (SMALL_BASE_ID = bytes 0..31) and a key set
 * where the test key is active, revoked or absent (or the root key alone), with a random counter floor.
 * Rotation records are resealed with the test key (the signer) and NEWKEYSEED's key (the new key);
 * provisioning records get their CRC recomputed.
 * The input sits in a malloc'd buffer of exactly its length, so any read outside it is an ASan
 * error. For every accepted blob an independent oracle (a visited-bitmap walk, not the
 * validator's pre-order stack) re-checks the trees, then the model is run on random inputs and
 * the self-tests are executed: a validated blob must be safe to walk. Findings abort; at the end
 * a summary line "inputs N accepted A findings 0 codes c0 c1 ..." is printed.
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fg_segment.h"

#define MAX_SEEDS 64u
#define MAX_LEN (1u << 20)
#define N_CODES FG_STATUS_COUNT

typedef struct {
    uint8_t a[32], prefix[32], pub[32];
} fz_key_t;

static fz_key_t test_key, new_key;
static uint8_t base_id[32], device_id[16], board_key[32];

static void sha512(uint8_t out[64], const uint8_t *a, uint32_t na, const uint8_t *b, uint32_t nb, const uint8_t *c,
                   uint32_t nc)
{
    fg_sha512_t h;
    fg_sha512_init(&h);
    fg_sha512_update(&h, a, na);
    fg_sha512_update(&h, b, nb);
    fg_sha512_update(&h, c, nc);
    fg_sha512_final(&h, out);
}

/* RFC 8032 key expansion of a 32-byte seed: a = clamp(H(seed)[0..32)), prefix, A = [a]B. */
static void key_init(fz_key_t *k, const uint8_t seed[32])
{
    uint8_t h[64];
    sha512(h, seed, 32u, seed, 0u, seed, 0u);
    crypto_eddsa_trim_scalar(k->a, h);
    memcpy(k->prefix, h + 32, 32u);
    crypto_eddsa_scalarbase(k->pub, k->a);
}

/* RFC 8032 signature of m[0..n): r = H(prefix || m) mod L, R = [r]B, S = H(R || A || m) * a + r. */
static void sign(const fz_key_t *k, uint8_t sig[64], const uint8_t *m, uint32_t n)
{
    uint8_t h[64], r[32], hram[32];
    sha512(h, k->prefix, 32u, m, n, m, 0u);
    crypto_eddsa_reduce(r, h);
    crypto_eddsa_scalarbase(sig, r);
    sha512(h, sig, 32u, k->pub, 32u, m, n);
    crypto_eddsa_reduce(hram, h);
    crypto_eddsa_mul_add(sig + 32, hram, k->a, r);
}

static void hex_bytes(const char *hex, uint8_t *out, uint32_t n)
{
    uint32_t k;
    for (k = 0u; k < n; ++k) {
        char two[3] = {hex[2u * k], hex[2u * k + 1u], 0};
        out[k] = (uint8_t)strtoul(two, NULL, 16);
    }
}

typedef struct {
    uint8_t *data;
    uint32_t len;
} seed_t;

static uint64_t rng_state;

static uint32_t rnd(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (uint32_t)(rng_state >> 16);
}

static uint32_t below(uint32_t n) { return (n == 0u) ? 0u : rnd() % n; }

static void put32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static uint32_t interesting32(uint32_t len)
{
    static const uint32_t v[] = {0u, 1u, 2u, 3u, 4u, 0x7Fu, 0x80u, 0xFFu, 0x7FFFu, 0x8000u, 0xFFFFu,
                                 0x10000u, 0x7FFFFFFFu, 0x80000000u, 0xFFFFFFFFu, 0xFFFFFFFEu};
    const uint32_t k = below(20u);
    if (k < 16u) {
        return v[k];
    }
    return (k == 16u) ? len : (k == 17u) ? len / 4u : rnd();
}

/* One mutation of buf[0..*len) in place (buf has MAX_LEN bytes of room). */
static void mutate(uint8_t *buf, uint32_t *len, const seed_t *seeds, uint32_t n_seeds)
{
    const uint32_t n = *len;
    const uint32_t n_nodes = (n >= FG_BLOB_HEADER_SIZE) ? fg_le32_read(buf + FG_BLOB_OFF_N_NODES) : 0u;
    uint32_t a, b, i;
    switch (below(13u)) {
    case 0: /* bit flip */
        if (n > 0u) {
            a = below(8u * n);
            buf[a / 8u] = (uint8_t)(buf[a / 8u] ^ (1u << (a % 8u)));
        }
        break;
    case 1: /* random byte */
        if (n > 0u) {
            buf[below(n)] = (uint8_t)rnd();
        }
        break;
    case 2: /* interesting word at an aligned offset */
        if (n >= 4u) {
            put32(buf + 4u * below(n / 4u), interesting32(n));
        }
        break;
    case 3: /* header field: small or interesting value (the release fields as often as the others) */
        if (n >= FG_BLOB_HEADER_SIZE) {
            a = (below(3u) == 0u) ? FG_BLOB_OFF_DEVICE_CLASS + 4u * below(3u) : below(14u) * 4u;
            put32(buf + a, (below(2u) == 0u) ? below(40u) : interesting32(n));
        }
        break;
    case 4: /* one byte of the header (mostly the fields before the key id and base id), or one less declared depth */
        if (n >= FG_BLOB_HEADER_SIZE && below(4u) == 0u) {
            buf[FG_BLOB_OFF_MAX_DEPTH] = (uint8_t)(buf[FG_BLOB_OFF_MAX_DEPTH] - 1u);
        } else if (n >= FG_BLOB_HEADER_SIZE) {
            buf[below(below(4u) == 0u ? FG_BLOB_HEADER_SIZE : 56u)] = (uint8_t)((below(2u) == 0u) ? below(20u) : rnd());
        }
        break;
    case 10: /* the release chain, the origin key id or the device id: zero, copied from a key id, or a bit */
        if (n >= FG_BLOB_HEADER_SIZE) {
            static const uint32_t offs[3] = {FG_BLOB_OFF_PREV_SIG, FG_BLOB_OFF_ORIGIN_KEY_ID, FG_BLOB_OFF_DEVICE_ID};
            const uint32_t o = offs[below(3u)], len8 = (o == FG_BLOB_OFF_PREV_SIG) ? 32u : (o == FG_BLOB_OFF_DEVICE_ID) ? 16u : 8u;
            b = below(3u);
            if (b == 0u) {
                memset(buf + o, 0, len8);
            } else if (b == 1u) {
                memcpy(buf + o, (below(2u) == 0u) ? test_key.pub : new_key.pub, 8u);
            } else {
                a = below(8u * len8);
                buf[o + a / 8u] = (uint8_t)(buf[o + a / 8u] ^ (1u << (a % 8u)));
            }
        }
        break;
    case 5: /* a node word: new r, f or v */
        if (n >= FG_BLOB_HEADER_SIZE && n_nodes > 0u && n_nodes < (n - FG_BLOB_HEADER_SIZE) / 4u) {
            uint8_t *p = buf + FG_BLOB_HEADER_SIZE + 4u * below(n_nodes);
            uint32_t w = fg_le32_read(p);
            b = below(3u);
            if (b == 0u) {
                w = (w & 0x000FFFFFu) | ((below(4u) == 0u ? below(4096u) : below(12u)) << 20);
            } else if (b == 1u) {
                w = (w & 0xFFF0FFFFu) | (below(16u) << 16);
            } else {
                w = (w & 0xFFFF0000u) | (interesting32(n) & 0xFFFFu);
            }
            put32(p, w);
        }
        break;
    case 11: /* a root: near n_nodes, near its neighbours, or anything */
        if (n_nodes > 0u && n >= FG_BLOB_HEADER_SIZE) {
            const uint32_t n_trees = fg_le16_read(buf + FG_BLOB_OFF_N_TREES);
            if (n_trees > 0u && FG_BLOB_HEADER_SIZE + 4u * ((uint64_t)n_nodes + n_trees) <= n) {
                uint8_t *p = buf + FG_BLOB_HEADER_SIZE + 4u * (n_nodes + below(n_trees));
                const uint32_t r = fg_le32_read(p);
                b = below(4u);
                put32(p, (b == 0u) ? n_nodes - 1u + below(3u) : (b == 1u) ? r + below(5u) - 2u
                                                                      : (b == 2u) ? interesting32(n) : rnd());
            }
        }
        break;
    case 6: /* truncate */
        *len = below(n + 1u);
        break;
    case 7: /* extend with random bytes */
        b = 1u + below(64u);
        if (n + b <= MAX_LEN) {
            for (i = 0u; i < b; ++i) {
                buf[n + i] = (uint8_t)rnd();
            }
            *len = n + b;
        }
        break;
    case 8: /* delete a chunk */
        if (n > 1u) {
            a = below(n);
            b = 1u + below(n - a);
            memmove(buf + a, buf + a + b, n - a - b);
            *len = n - b;
        }
        break;
    case 9: /* duplicate a chunk */
        if (n > 1u) {
            a = below(n);
            b = 1u + below(((n - a) < 64u) ? (n - a) : 64u);
            if (n + b <= MAX_LEN) {
                memmove(buf + a + b, buf + a, n - a);
                *len = n + b;
            }
        }
        break;
    default: { /* splice: tail from another seed */
        const seed_t *s = &seeds[below(n_seeds)];
        a = below(n + 1u);
        b = below(s->len + 1u);
        if (a + (s->len - b) <= MAX_LEN) {
            memcpy(buf + a, s->data + b, s->len - b);
            *len = a + (s->len - b);
        }
        break;
    }
    }
}

/* Fix total_len, the signature (or the board MAC of a sig_kind 2 blob) and CRC-32 so the mutated blob gets
 * past the envelope checks. */
static void reseal(uint8_t *buf, uint32_t len)
{
    if (len >= 12u) {
        put32(buf + FG_BLOB_OFF_TOTAL_LEN, len);
    }
    if (len >= FG_BLOB_HEADER_SIZE + FG_BLOB_SIG_SIZE + FG_BLOB_CRC_SIZE && buf[FG_BLOB_OFF_SIG_KIND] == FG_BLOB_SIG_ED25519) {
        const uint32_t end = len - FG_BLOB_CRC_SIZE - FG_BLOB_SIG_SIZE;
        sign(&test_key, buf + end, buf, end);
    }
    if (len >= FG_BLOB_HEADER_SIZE + FG_BLOB_SIG_SIZE + FG_BLOB_CRC_SIZE && buf[FG_BLOB_OFF_SIG_KIND] == FG_BLOB_SIG_LOCAL) {
        fg_blob_local_seal(buf, len, board_key); /* key id, MAC, CRC */
    }
    if (len >= 4u) {
        put32(buf + len - 4u, fg_crc32_update(0u, buf, len - 4u));
    }
}

/* Reseal a rotation record: both signatures over its signed bytes, then the CRC. */
static void reseal_rotation(uint8_t *buf, uint32_t len)
{
    if (len == FG_ROT_SIZE) {
        sign(&test_key, buf + FG_ROT_OFF_SIGNER_SIG, buf, FG_ROT_SIGNED_BYTES);
        sign(&new_key, buf + FG_ROT_OFF_NEW_SIG, buf, FG_ROT_SIGNED_BYTES);
        put32(buf + FG_ROT_OFF_CRC, fg_crc32_update(0u, buf, FG_ROT_OFF_CRC));
    }
}

static void finding(const char *what, const uint8_t *p, uint32_t len)
{
    FILE *f = fopen("fg_fuzz_finding.bin", "wb");
    if (f != NULL) {
        fwrite(p, 1u, len, f);
        fclose(f);
    }
    fprintf(stderr, "FINDING: %s (input written to fg_fuzz_finding.bin, %u bytes)\n", what, (unsigned)len);
    abort();
}

/* Independent check of an accepted pair/heap blob's tables (fg_runtime.h, not the loader's code): every
 * heap tree's paths stay inside its block for its d + (d & 1) steps and end on its own leaves; every
 * pair tree's nodes are reached once (a global bitmap: no sharing within or across trees), leaves point
 * to themselves, children inside the table, depth <= its level count; all leaves in range. */
static void oracle_layout(const uint8_t *blob, uint32_t len, const fg_segment_t *seg, const fg_abi_t *abi,
                          const fg_blob_header_t *h, uint8_t *seen)
{
    static uint32_t stack[2u * MAX_LEN / 4u];
    const uint32_t d = seg->heap_depth, n_heap = seg->n_heap;
    const uint32_t stride = (n_heap != 0u) ? ((1u << d) - 1u + (d & 1u)) : 0u;
    uint32_t k, t, i;
    memset(seen, 0, seg->n_nodes);
    for (k = 0u; k < n_heap; ++k) { /* heap trees: expand every path level by level */
        const uint32_t base = (k & ~1u) * stride, o = (k & 1u) * stride;
        uint32_t lo = o, hi = o + 1u, step;
        for (step = 0u; step < d + (d & 1u); ++step) {
            uint32_t nlo = 0xFFFFFFFFu, nhi = 0u;
            for (i = lo; i < hi; ++i) {
                uint32_t w, l;
                if (i < o || i >= o + stride || base + i >= seg->n_nodes) {
                    finding("accepted heap tree reads outside its block", blob, len);
                }
                w = seg->nodes[base + i];
                l = w >> FG_PAIR_L_SHIFT;
                const uint32_t reach = ((w & FG_PAIR_F_MASK) == FG_HEAP_PAD_F) ? 1u : 2u; /* a pad goes left */
                nlo = (l < nlo) ? l : nlo;
                nhi = (l + reach > nhi) ? l + reach : nhi;
            }
            lo = nlo;
            hi = nhi;
        }
        if (lo < o + stride || hi > o + stride + (1u << d)) {
            finding("accepted heap tree ends outside its leaves", blob, len);
        }
        for (i = 0u; i < (1u << d); ++i) {
            const int32_t v = seg->leaves[(k << d) + i];
            if (v < h->leaf_min || v > h->leaf_max) {
                finding("accepted heap leaf out of range", blob, len);
            }
        }
    }
    for (t = 0u; t + n_heap < seg->n_trees; ++t) { /* pair trees */
        const uint32_t r = seg->roots[t], start = r >> FG_PAIR_START_SHIFT, levels = r & FG_PAIR_LEVELS_MASK;
        uint32_t sp = 0u;
        if (start < n_heap * stride || start >= seg->n_nodes || levels < 2u || (levels & 1u) != 0u) {
            finding("accepted blob with a bad pair root", blob, len);
        }
        stack[sp++] = 0u; /* local index, depth in the high half */
        seen[start] = 1u;
        while (sp != 0u) {
            const uint32_t e = stack[--sp], li = e & 0xFFFFu, dep = e >> 16;
            const uint32_t w = seg->nodes[start + li], l = w >> FG_PAIR_L_SHIFT;
            if ((w & FG_PAIR_F_MASK) == FG_PAIR_LEAF_F) {
                const int32_t v = fg_pair_leaf(w);
                if (l != li || v < h->leaf_min || v > h->leaf_max) {
                    finding("accepted pair leaf that moves or is out of range", blob, len);
                }
                continue;
            }
            if ((w & FG_PAIR_F_MASK) >= abi->n_features || dep >= levels || dep >= h->max_depth ||
                start + l + 1u >= seg->n_nodes || seen[start + l] != 0u || seen[start + l + 1u] != 0u) {
                finding("accepted pair node with a bad or shared child pair", blob, len);
            }
            seen[start + l] = 1u;
            seen[start + l + 1u] = 1u;
            stack[sp++] = l | ((dep + 1u) << 16);
            stack[sp++] = (l + 1u) | ((dep + 1u) << 16);
        }
    }
    for (i = n_heap * stride; i < seg->n_nodes; ++i) {
        if (seen[i] != 1u) {
            finding("accepted pair table with an unreachable word", blob, len);
        }
    }
}

/* Independent check of an accepted blob: every node of every tree reached exactly once. */
static void oracle(const uint8_t *blob, uint32_t len, const fg_segment_t *seg, const fg_abi_t *abi)
{
    static uint8_t depth_of[MAX_LEN / 4u];
    static uint8_t seen[MAX_LEN / 4u];
    fg_blob_header_t h;
    uint32_t t, i;
    fg_blob_header_read(blob, &h);
    if (seg->n_nodes != h.n_nodes || FG_BLOB_HEADER_SIZE + 4u * ((uint64_t)h.n_nodes + h.n_trees) > len ||
        seg->layout != h.layout) {
        finding("accepted blob with inconsistent node count", blob, len);
    }
#if !defined(FG_ALLOW_UNSIGNED_DEV)
    if (h.sig_kind == FG_BLOB_SIG_NONE || h.n_tests == 0u) {
        finding("production loader accepted an unsigned blob or one without self-tests", blob, len);
    }
#endif
    if (memcmp(blob + FG_BLOB_OFF_BASE_ID, base_id, 32u) != 0 || h.security_counter < abi->min_security_counter ||
        h.security_counter == 0u) {
        finding("accepted blob for another base or below the security counter", blob, len);
    }
    if (memcmp(blob + FG_BLOB_OFF_DEVICE_ID, device_id, 16u) != 0 ||
        (h.device_class != 0u && h.device_class != abi->device_class)) {
        finding("accepted blob for another unit or device class", blob, len);
    }
    if (h.n_blobs == 0u || h.seq == 0u || h.seq > h.n_blobs) {
        finding("accepted blob outside its release", blob, len);
    }
    {
        /* the signing key (kind 1) or the carried segment's clinic key (kind 2) is an active key of the set */
        const uint8_t *id = (h.sig_kind == FG_BLOB_SIG_ED25519) ? blob + FG_BLOB_OFF_KEY_ID
                                                                : blob + FG_BLOB_OFF_ORIGIN_KEY_ID;
        uint8_t zero[8] = {0u};
        if (h.sig_kind == FG_BLOB_SIG_LOCAL && memcmp(id, zero, 8u) == 0) {
            id = NULL; /* the device's own fit */
        }
        if (id != NULL && h.sig_kind != FG_BLOB_SIG_NONE) {
            uint32_t slot, active = 0u;
            if (abi->keyset == NULL) {
                active = (memcmp(id, abi->public_key, 8u) == 0) ? 1u : 0u;
            }
            for (slot = 0u; abi->keyset != NULL && slot < FG_KEYSET_MAX; ++slot) {
                active |= (abi->keyset->state[slot] == FG_KEY_ACTIVE && memcmp(id, abi->keyset->keys[slot], 8u) == 0)
                              ? 1u : 0u;
            }
            if (active == 0u) {
                finding("accepted blob of a key that is not an active key of the set", blob, len);
            }
        }
    }
    if (seg->layout != FG_LAYOUT_PREORDER) {
        oracle_layout(blob, len, seg, abi, &h, seen);
        return;
    }
    memset(seen, 0, h.n_nodes);
    for (t = 0u; t < seg->n_trees; ++t) {
        const uint32_t start = seg->roots[t];
        const uint32_t end = (t + 1u < seg->n_trees) ? seg->roots[t + 1u] : seg->n_nodes;
        if (start >= end || end > seg->n_nodes) {
            finding("accepted blob with bad roots", blob, len);
        }
        seen[start] = 1u;
        depth_of[start] = 0u;
        for (i = start; i < end; ++i) { /* children come after parents: one forward sweep */
            const uint32_t w = seg->nodes[i];
            const uint32_t r = fg_node_offset(w);
            if (seen[i] != 1u) {
                finding("accepted blob with an unreachable or shared node", blob, len);
            }
            if (r == 0u) {
                if (fg_node_value(w) < h.leaf_min || fg_node_value(w) > h.leaf_max) {
                    finding("accepted blob with a leaf out of range", blob, len);
                }
                continue;
            }
            if (fg_node_feature(w) >= abi->n_features || depth_of[i] >= h.max_depth || i + r >= end ||
                seen[i + 1u] != 0u || seen[i + r] != 0u || r < 2u) {
                finding("accepted blob with a bad internal node", blob, len);
            }
            seen[i + 1u] = 1u;
            seen[i + r] = 1u;
            depth_of[i + 1u] = (uint8_t)(depth_of[i] + 1u);
            depth_of[i + r] = (uint8_t)(depth_of[i] + 1u);
        }
    }
}

/* Independent check of an accepted rotation: the signer was active, the record names this unit and a
 * higher epoch, the new key is active exactly once, each revoked id now names a revoked key, and no other
 * slot changed state except a revoked or empty slot taken by the new key. */
static void oracle_rotation(const uint8_t *rec, uint32_t len, const fg_keyset_t *before, const fg_keyset_t *after)
{
    uint32_t k, j, found = 0u;
    if (len != FG_ROT_SIZE || memcmp(rec + FG_ROT_OFF_DEVICE_ID, device_id, 16u) != 0 ||
        after->epoch != fg_le32_read(rec + FG_ROT_OFF_EPOCH) || after->epoch <= before->epoch) {
        finding("accepted rotation for another unit or without a higher epoch", rec, len);
    }
    for (k = 0u; k < FG_KEYSET_MAX; ++k) {
        if (before->state[k] == FG_KEY_ACTIVE && memcmp(before->keys[k], rec + FG_ROT_OFF_SIGNER_KEY_ID, 8u) == 0) {
            found = 1u;
        }
    }
    if (found == 0u || rec[FG_ROT_OFF_N_REVOKE] > FG_ROT_MAX_REVOKE) {
        finding("accepted rotation not signed by an active key", rec, len);
    }
    found = 0u;
    for (k = 0u; k < FG_KEYSET_MAX; ++k) {
        const uint32_t is_new = (memcmp(after->keys[k], rec + FG_ROT_OFF_NEW_KEY, 32u) == 0) ? 1u : 0u;
        found += (is_new != 0u && after->state[k] == FG_KEY_ACTIVE) ? 1u : 0u;
        if (is_new == 0u && after->state[k] != before->state[k] &&
            !(before->state[k] == FG_KEY_ACTIVE && after->state[k] == FG_KEY_REVOKED)) {
            finding("accepted rotation changed a slot it does not name", rec, len);
        }
        if (is_new != 0u && before->state[k] == FG_KEY_ACTIVE) {
            finding("accepted rotation overwrote an active key", rec, len);
        }
    }
    for (j = 0u; j < rec[FG_ROT_OFF_N_REVOKE]; ++j) {
        for (k = 0u; k < FG_KEYSET_MAX; ++k) {
            if (memcmp(after->keys[k], rec + FG_ROT_OFF_REVOKE + 8u * j, 8u) == 0 && after->state[k] == FG_KEY_ACTIVE) {
                finding("accepted rotation left a revoked key active", rec, len);
            }
        }
    }
    if (found != 1u) {
        finding("accepted rotation without its new key active exactly once", rec, len);
    }
}

static uint8_t *read_file(const char *path, uint32_t *len)
{
    FILE *f = fopen(path, "rb");
    uint8_t *p;
    long n;
    if (f == NULL || fseek(f, 0, SEEK_END) != 0 || (n = ftell(f)) <= 0 || n > (long)MAX_LEN) {
        fprintf(stderr, "cannot read seed %s\n", path);
        exit(2);
    }
    rewind(f);
    p = malloc((size_t)n);
    if (p == NULL || fread(p, 1u, (size_t)n, f) != (size_t)n) {
        exit(2);
    }
    fclose(f);
    *len = (uint32_t)n;
    return p;
}

int main(int argc, char **argv)
{
    static uint8_t work[MAX_LEN + 64u];
    seed_t seeds[MAX_SEEDS];
    uint64_t codes[N_CODES + 1u] = {0u};
    uint64_t iters, it, accepted = 0u;
    uint32_t n_seeds = 0u, k;
    int a;
    static seed_t rots[MAX_SEEDS], provs[MAX_SEEDS];
    uint32_t n_rots = 0u, n_provs = 0u, rot_ok = 0u, prov_ok = 0u;
    if (argc < 8 || strlen(argv[3]) != 64u || strlen(argv[4]) != 64u || strlen(argv[5]) != 32u || strlen(argv[6]) != 64u) {
        fprintf(stderr, "usage: %s ITERATIONS SEED KEYSEED_HEX NEWKEYSEED_HEX DEVICE_ID_HEX BOARD_KEY_HEX seed...\n", argv[0]);
        return 2;
    }
    iters = strtoull(argv[1], NULL, 10);
    rng_state = strtoull(argv[2], NULL, 10) * 0x9E3779B97F4A7C15ull + 1u;
    {
        uint8_t key_seed[32];
        hex_bytes(argv[3], key_seed, 32u);
        key_init(&test_key, key_seed);
        hex_bytes(argv[4], key_seed, 32u);
        key_init(&new_key, key_seed);
        hex_bytes(argv[5], device_id, 16u);
        hex_bytes(argv[6], board_key, 32u);
        for (k = 0u; k < 32u; ++k) {
            base_id[k] = (uint8_t)k; /* fuzz/seeds.py SMALL_BASE_ID */
        }
    }
    for (a = 7; a < argc; ++a) {
        const size_t nl = strlen(argv[a]);
        seed_t *into = (nl > 5u && strcmp(argv[a] + nl - 5u, ".fgrr") == 0) ? &rots[n_rots++]
                       : (nl > 5u && strcmp(argv[a] + nl - 5u, ".fgpr") == 0) ? &provs[n_provs++] : &seeds[n_seeds++];
        into->data = read_file(argv[a], &into->len);
        if (n_seeds >= MAX_SEEDS || n_rots >= MAX_SEEDS || n_provs >= MAX_SEEDS) {
            break;
        }
    }
    for (it = 0u; it < iters; ++it) {
        const seed_t *s = &seeds[below(n_seeds)];
        fg_abi_t abi;
        fg_keyset_t keys;
        fg_totals_t totals = {0u, 0u, 0u};
        fg_segment_t seg;
        uint32_t len = s->len, m, n_mut = 1u + below(8u), mode = below(16u);
        uint8_t *input;
        fg_status_t st;
        abi.abi_id = fg_le32_read(s->data + FG_BLOB_OFF_ABI_ID);
        abi.n_features = s->data[FG_BLOB_OFF_N_FEATURES];
        abi.max_depth = 4u + below(14u);
        abi.max_nodes = (below(4u) == 0u) ? below(64u) : 0xFFFFFFFFu;
        abi.max_total_trees = 0xFFFFFFFFu;
        abi.public_key = test_key.pub;
        abi.base_id = base_id;
        abi.local_key = (below(2u) == 0u) ? board_key : NULL; /* without it local (sig_kind 2) blobs are KEY */
        abi.min_security_counter = (below(4u) == 0u) ? below(12u) : 0u;
        abi.device_id = (below(32u) == 0u) ? NULL : device_id;
        abi.device_class = (below(4u) == 0u) ? below(3u) : 0u;
        abi.keyset = NULL;
        if (below(2u) == 0u) { /* a key set: the test key active (or revoked, or absent), the new key active or not */
            memset(&keys, 0, sizeof keys);
            keys.epoch = below(4u);
            keys.state[0] = (below(4u) == 0u) ? (uint8_t)below(3u) : (uint8_t)FG_KEY_ACTIVE; /* mostly trusted */
            memcpy(keys.keys[0], test_key.pub, (keys.state[0] != FG_KEY_EMPTY) ? 32u : 0u);
            keys.state[1] = (uint8_t)(below(2u) == 0u ? FG_KEY_ACTIVE : FG_KEY_EMPTY);
            memcpy(keys.keys[1], new_key.pub, (keys.state[1] != FG_KEY_EMPTY) ? 32u : 0u);
            abi.keyset = &keys;
        }
        if (mode == 0u && n_rots > 0u) { /* a rotation record */
            const seed_t *r = &rots[below(n_rots)];
            fg_keyset_t next, before;
            uint32_t rl = r->len;
            memcpy(work, r->data, rl);
            for (m = 0u; m < n_mut; ++m) {
                mutate(work, &rl, rots, n_rots);
            }
            if (below(8u) != 0u) {
                reseal_rotation(work, rl);
            }
            input = malloc(rl ? rl : 1u);
            if (input == NULL) {
                return 2;
            }
            memcpy(input, work, rl);
            if (abi.keyset != NULL) {
                before = keys;
            } else {
                fg_keyset_root(&abi, &before);
            }
            st = fg_keyset_apply(&abi, input, rl, &next);
            codes[((uint32_t)st <= N_CODES) ? (uint32_t)st : N_CODES] += 1u;
            if (st == FG_OK) {
                ++rot_ok;
                oracle_rotation(input, rl, &before, &next);
            }
            free(input);
            continue;
        }
        if (mode == 1u && n_provs > 0u) { /* a provisioning record */
            const seed_t *r = &provs[below(n_provs)];
            fg_abi_t pa;
            uint32_t rl = r->len;
            memcpy(work, r->data, rl);
            for (m = 0u; m < n_mut; ++m) {
                mutate(work, &rl, provs, n_provs);
            }
            if (below(8u) != 0u && rl >= FG_PROV_SIZE) {
                put32(work + FG_PROV_OFF_CRC, fg_crc32_update(0u, work, FG_PROV_OFF_CRC));
            }
            input = malloc(rl ? rl : 1u);
            if (input == NULL) {
                return 2;
            }
            memcpy(input, work, rl);
            st = fg_provision_read(input, rl, &pa);
            codes[((uint32_t)st <= N_CODES) ? (uint32_t)st : N_CODES] += 1u;
            if (st == FG_OK) {
                uint8_t zero[16] = {0u};
                ++prov_ok;
                if (rl < FG_PROV_SIZE || pa.device_id != input + FG_PROV_OFF_DEVICE_ID ||
                    memcmp(pa.device_id, zero, 16u) == 0 || pa.local_key != input + FG_PROV_OFF_BOARD_KEY ||
                    fg_crc32_update(0u, input, FG_PROV_OFF_CRC) != fg_le32_read(input + FG_PROV_OFF_CRC)) {
                    finding("accepted a provisioning record that is not whole or names no unit", input, rl);
                }
            } else if (pa.device_id != NULL || pa.local_key != NULL) {
                finding("a refused provisioning record left a device id or key", input, rl);
            }
            free(input);
            continue;
        }
        if (below(16u) == 0u) {
            totals.leaf_mass = rnd() >> 1;
            totals.total_weight = rnd() >> 8;
        }
        memcpy(work, s->data, len);
        for (m = 0u; m < n_mut; ++m) {
            mutate(work, &len, seeds, n_seeds);
        }
        m = below(16u);
        if (m >= 3u) {
            reseal(work, len); /* signature and CRC */
        } else if (m == 2u && len >= 4u) {
            put32(work + len - 4u, fg_crc32_update(0u, work, len - 4u)); /* CRC only: reaches the signature check */
        }
        input = malloc(len ? len : 1u); /* exact size: any overread is an ASan error */
        if (input == NULL) {
            return 2;
        }
        memcpy(input, work, len);
        st = fg_segment_validate(input, len, &abi, &totals, &seg);
        codes[((uint32_t)st <= N_CODES) ? (uint32_t)st : N_CODES] += 1u;
        if (st == FG_OK) {
            int16_t x[FG_MAX_FEATURES];
            ++accepted;
            oracle(input, len, &seg, &abi);
            if (2u * (uint64_t)totals.leaf_mass + totals.total_weight > (uint64_t)INT32_MAX ||
                2u * (uint64_t)totals.total_weight > (uint64_t)INT32_MAX) {
                finding("accepted blob breaks the accumulator bound", input, len);
            }
            for (k = 0u; k < 4u; ++k) {
                uint32_t f;
                for (f = 0u; f < FG_MAX_FEATURES; ++f) {
                    x[f] = (int16_t)((int32_t)below(65536u) - 32768);
                }
                (void)fg_forest_predict(&seg, 1u, totals.total_weight, x);
            }
            (void)fg_segment_selftest(input, &seg, 1u, totals.total_weight);
        }
        free(input);
        if ((it + 1u) % 200000u == 0u) {
            fprintf(stderr, "[fuzz] %llu/%llu inputs, %llu accepted\n", (unsigned long long)(it + 1u),
                    (unsigned long long)iters, (unsigned long long)accepted);
        }
    }
    printf("inputs %llu accepted %llu findings 0 rotations_accepted %u provisions_accepted %u codes",
           (unsigned long long)iters, (unsigned long long)accepted, (unsigned)rot_ok, (unsigned)prov_ok);
    for (k = 0u; k <= N_CODES; ++k) {
        printf(" %llu", (unsigned long long)codes[k]);
    }
    printf("\n");
    for (k = 0u; k < n_seeds; ++k) {
        free(seeds[k].data);
    }
    for (k = 0u; k < n_rots; ++k) {
        free(rots[k].data);
    }
    for (k = 0u; k < n_provs; ++k) {
        free(provs[k].data);
    }
    return 0;
}
