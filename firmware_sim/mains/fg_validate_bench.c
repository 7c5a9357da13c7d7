/* Measurement image of the update-blob loader (forestgen.target.blobcost): the emulator calls
 * fg_vb_validate() / fg_vb_selftest() on the RAM buffer fg_bench_input, which holds
 *
 *   word  0      blob length in bytes
 *   words 1..5   fg_abi_t (abi_id, n_features, max_depth, max_nodes, max_total_trees)
 *   words 6..8   fg_totals_t of the forest the blob joins (n_trees, total_weight, leaf_mass)
 *   words 9..11  base segment for the self-test: n_nodes, n_trees (0 = none), weight
 *   word  12     fg_abi_t.min_security_counter
 *   word  13     1 if bytes 64..95 hold the trusted Ed25519 public key (else none)
 *   word  14     the unit's device class
 *   word  15     0
 *   bytes 64..95 trusted public key, bytes 96..127 base identity, bytes 128..143 the unit's device id,
 *   bytes 144..159 0
 *   byte  160    the blob, zero-padded to 4 bytes, then the base node words and roots.
 *
 * fg_vb_validate() returns fg_segment_validate()'s status, fg_vb_validate_once() the status of the check a boot
 * makes of an image validated once (fg_segment_validate_signed with the verdict FG_OK: every check but the
 * Ed25519 arithmetic; fg_ab.h "Validated once"); fg_vb_selftest() runs
 * fg_segment_selftest() of the (validated) blob against base + its segment. Each call stands
 * alone (no state between calls), so each can run in its own emulator.
 * Build with -DFG_VB_INPUT_BYTES=<multiple of 4, at least 128> (and Monocypher's monocypher.c). */
#include <stddef.h>
#include <stdint.h>

#include "fg_runtime.h"
#include "fg_segment.h"

#ifndef FG_VB_INPUT_BYTES
#error "define FG_VB_INPUT_BYTES (size of the input buffer in bytes)"
#endif
#if (FG_VB_INPUT_BYTES % 4) != 0 || FG_VB_INPUT_BYTES < 160
#error "FG_VB_INPUT_BYTES must be a multiple of 4 and at least 160"
#endif

#define FG_VB_PARAM_BYTES 160u

/* int16 view for the emulator, word view for the loader (4-byte aligned). */
union fg_vb_buffer {
    int16_t h[FG_VB_INPUT_BYTES / 2];
    uint32_t w[FG_VB_INPUT_BYTES / 4];
};

/* The image links no C library: memset/memcpy come from firmware_sim/fg_mem.c. */

union fg_vb_buffer fg_bench_input;
volatile int32_t fg_bench_output;

static const uint32_t *fg_vb_words(const int16_t *in) { return (const uint32_t *)(const void *)in; }

static const uint8_t *fg_vb_blob(const uint32_t *p) { return (const uint8_t *)(const void *)(p + FG_VB_PARAM_BYTES / 4u); }

/* The base segment of the buffer into *seg; returns 1, or 0 when the buffer has none. */
static uint32_t fg_vb_base(const uint32_t *p, fg_segment_t *seg)
{
    const uint32_t *base = p + (FG_VB_PARAM_BYTES + ((p[0] + 3u) & ~3u)) / 4u;
    if (p[10] == 0u) {
        return 0u;
    }
    seg->nodes = base;
    seg->roots = base + p[9];
    seg->n_nodes = p[9];
    seg->n_trees = (uint16_t)p[10];
    seg->weight = (uint16_t)p[11];
    seg->layout = (uint8_t)FG_LAYOUT_PREORDER; /* blobcost passes pre-order base words */
    seg->n_features = (uint8_t)p[2];
    seg->n_heap = 0u;
    seg->leaves = NULL;
    seg->heap_depth = 0u;
    return 1u;
}

/* The ABI and the totals of the forest the blob joins, from the parameter block. */
static void fg_vb_abi(const uint32_t *p, fg_abi_t *abi, fg_totals_t *totals)
{
    abi->abi_id = p[1];
    abi->n_features = p[2];
    abi->max_depth = p[3];
    abi->max_nodes = p[4];
    abi->max_total_trees = p[5];
    abi->min_security_counter = p[12];
    abi->public_key = (p[13] != 0u) ? (const uint8_t *)(const void *)(p + 16) : 0;
    abi->base_id = (const uint8_t *)(const void *)(p + 24);
    abi->local_key = 0;
    abi->keyset = 0;
    abi->device_id = (const uint8_t *)(const void *)(p + 32);
    abi->device_class = p[14];
    totals->n_trees = p[6];
    totals->total_weight = p[7];
    totals->leaf_mass = p[8];
}

/* The buffer's blob validated as a fresh blob (once == 0: fg_segment_validate) or as the A/B boot checks a blob
 * validated once (fg_segment_validate_signed with the verdict FG_OK): its status. */
static int32_t fg_vb_check(const int16_t *in, uint32_t once)
{
    const uint32_t *p = fg_vb_words(in);
    fg_abi_t abi;
    fg_totals_t totals;
    fg_segment_t seg;
    fg_vb_abi(p, &abi, &totals);
    return (int32_t)((once != 0u) ? fg_segment_validate_signed(fg_vb_blob(p), p[0], &abi, &totals, &seg, FG_OK)
                                  : fg_segment_validate(fg_vb_blob(p), p[0], &abi, &totals, &seg));
}

int32_t fg_vb_validate(const int16_t *in)
{
    return fg_vb_check(in, 0u);
}

int32_t fg_vb_validate_once(const int16_t *in)
{
    return fg_vb_check(in, 1u);
}

/* fg_segment_selftest() of the buffer's blob, which must have passed fg_vb_validate(), against
 * base + its segment (the descriptor fg_segment_validate() returns, in the blob's node layout). */
int32_t fg_vb_selftest(const int16_t *in)
{
    const uint32_t *p = fg_vb_words(in);
    const uint8_t *blob = fg_vb_blob(p);
    fg_segment_t segs[2];
    fg_blob_header_t h;
    fg_abi_t abi;
    fg_totals_t totals;
    const uint32_t n = fg_vb_base(p, &segs[0]);
    fg_blob_header_read(blob, &h);
    fg_vb_abi(p, &abi, &totals);
    if (fg_segment_validate(blob, p[0], &abi, &totals, &segs[n]) != FG_OK) {
        return (int32_t)FG_ERR_STATE;
    }
    return (int32_t)fg_segment_selftest(blob, segs, n + 1u, p[7] + (uint32_t)h.weight * h.n_trees);
}

int main(void)
{
    for (;;) {
        fg_bench_output = fg_vb_validate(fg_bench_input.h);
        fg_bench_output = fg_vb_validate_once(fg_bench_input.h);
        fg_bench_output = fg_vb_selftest(fg_bench_input.h);
    }
}
