/*
 * fg_runtime.h - forestgen fixed-point forest runtime (C99, integer only, no malloc, no recursion).
 *
 * Self-contained: needs only <stdint.h> and <stddef.h> (NULL). Shared by the exported model (NAME.c), the firmware and
 * the runtime update-segment loader (fg_segment.h). Two node layouts (docs/architecture.md), chosen
 * per segment by fg_segment_t.layout:
 *
 * FG_LAYOUT_PREORDER (0, the canonical form, runtime update blobs): trees in pre-order, left child
 * of node i is i + 1:
 *    31            20 19   16 15                0
 *   +----------------+-------+-------------------+
 *   | r (12 bits)    | f (4) | v (int16, 2's c.) |
 *   +----------------+-------+-------------------+
 *   r == 0      : leaf, v = leaf value in the leaf Q format (f == 0)
 *   r in 2..4095: internal, go left (i + 1) iff x[f] <= v, else right (i + r)
 *
 * FG_LAYOUT_PAIR (1, the exporter's default): each tree's nodes indexed from its own start, the
 * two children of a node stored side by side (left at L, right at L + 1), leaves point to themselves:
 *    31            20 19                  4 3     0
 *   +----------------+---------------------+-------+
 *   | L (12 bits)    | c (16 bits)         | f (4) |
 *   +----------------+---------------------+-------+
 *   internal: f < n_features <= 15, c = 32767 - T (T = threshold, go left iff x[f] <= T), L + 1 < tree size
 *   leaf    : f == 15, c = leaf value (int16, 2's c.), L == its own index
 *   one level: i = (w + xb[w & 15]) >> 20 with xb[j] = (x[j] + 32768) << 4 and xb[15] = 0; the 16-bit
 *   sum (x[f] + 32768) + c carries into L exactly when x[f] > T, and a leaf adds 0 (stays put).
 *   roots[t] = (start of the tree in nodes[] << 8) | levels; trees are walked two at a time, `levels`
 *   steps each (even, >= the depth of both trees of the pair, the same for roots 2k and 2k + 1), with
 *   no leaf test; on ARMv7E-M (Cortex-M4/M7) four at a time (roots 4g .. 4g + 3, max of the two pairs'
 *   levels: fg_pair_sum_m4), the rest by the portable loop. Both do a fixed number of steps per tree
 *   (the same work for every input) and reach the same leaves.
 *
 * FG_LAYOUT_HEAP (2, complete-enough trees): n_heap heap trees of one depth d = heap_depth, then pair
 * trees (pair words and roots as above; roots[] holds only the pair trees' roots, their starts counted
 * after the heap words). A heap tree is the complete tree of depth d: S = 2^d - 1 + e words (e = d & 1:
 * an odd depth starts with the pre-root pad, L = its root), pair-format, breadth-first (node q at
 * o + e + q, L = o + e + 2q + 1; a pad below an early leaf: c = 0, f = 15, goes left), and 2^d int16
 * leaves in leaves[]; tree j's words start at j * S, its leaves at j * 2^d; trees 2k, 2k + 1 form a
 * block indexed from its start (o = S for the second tree, else 0). Exactly d + e steps
 * i = (w + xb[w & 15]) >> 20 from i = o, then the leaf leaves[j * 2^d + i - o - S].
 * On ARMv7E-M four heap trees at a time (fg_heap_sum_m4), the rest by the portable loop. A model whose
 * segments are all heap trees defines FG_WALK_HEAP_ONLY (its NAME.c): only the heap walk is compiled
 * (fg_segment.h built with it refuses every other blob).
 *
 * Output: acc = sum_s weight_s * sum_{t in s} leaf_t (int32_t), W = sum_s weight_s * n_trees_s,
 *         y = floor((2 * acc + W) / (2 * W))   (round half up, in the leaf Q format).
 * The exporter proves 2 * sum_s weight_s * n_trees_s * max|leaf_s| + W <= INT32_MAX and
 * 2 * W <= INT32_MAX, so no expression below can overflow for ANY int16 input vector.
 * The hot path does no checks: tables must come from the exporter or a validated blob.
 */
#ifndef FG_RUNTIME_H
#define FG_RUNTIME_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* The runtime's version: every exported NAME.h refuses to compile against another (#error). */
#define FG_RUNTIME_VERSION 3u

/* Storage of the model tables an export places in RAM (--place ram): one section, which the firmware's
 * linker script puts first in RAM and the MPU makes read-only after the start-up copy (fg_fault.c). */
#if defined(__GNUC__) || defined(__clang__)
#define FG_MODEL_RAM __attribute__((section(".fg_model_ram")))
#else
#define FG_MODEL_RAM
#endif

/* The forest walk is inlined into each NAME_predict / NAME_predict_split: with the export's constant
 * segments the compiler keeps only the walks of their layouts (and the worst-case stack is the walk's). */
#if defined(__GNUC__) || defined(__clang__)
#define FG_ALWAYS_INLINE __attribute__((always_inline))
#else
#define FG_ALWAYS_INLINE
#endif

#define FG_NODE_R_SHIFT 20u
#define FG_NODE_R_MAX 4095u
#define FG_NODE_F_SHIFT 16u
#define FG_NODE_F_MASK 0xFu
#define FG_NODE_V_MASK 0xFFFFu
#define FG_MAX_FEATURES 16u

/* Node layouts of a segment (fg_segment_t.layout). */
#define FG_LAYOUT_PREORDER 0u
#define FG_LAYOUT_PAIR 1u
#define FG_PAIR_L_SHIFT 20u
#define FG_PAIR_C_SHIFT 4u
#define FG_PAIR_F_MASK 0xFu
#define FG_PAIR_LEAF_F 15u       /* feature slot of a leaf: xb[15] == 0 */
#define FG_PAIR_MAX_FEATURES 15u /* inputs a pair-layout segment may use */
#define FG_PAIR_MAX_TREE_NODES 4096u
#define FG_PAIR_START_SHIFT 8u    /* roots[t] = (start << 8) | levels */
#define FG_PAIR_LEVELS_MASK 0xFFu /* levels walked: even, >= the tree's depth, equal for trees 2k, 2k+1 */
#define FG_LAYOUT_HEAP 2u
#define FG_HEAP_MIN_DEPTH 2u
#define FG_HEAP_MAX_DEPTH 10u   /* L = size + 2q + 1 fits 12 bits */
#define FG_HEAP_PAD_F 15u       /* feature slot of a pad: xb[15] == 0, always left */

/* Build a node word from an offset r, feature f and int16 value v (v may be negative). */
#define FG_NODE_WORD(r, f, v)                                                      \
    ((((uint32_t)(r) & FG_NODE_R_MAX) << FG_NODE_R_SHIFT) |                       \
     (((uint32_t)(f) & FG_NODE_F_MASK) << FG_NODE_F_SHIFT) | ((uint32_t)(v) & FG_NODE_V_MASK))

/* Build a pair-layout word from a child-pair index L, a 16-bit field c and a feature slot f. */
#define FG_PAIR_WORD(l, c, f)                                                      \
    ((((uint32_t)(l) & 0xFFFu) << FG_PAIR_L_SHIFT) | (((uint32_t)(c) & 0xFFFFu) << FG_PAIR_C_SHIFT) | \
     ((uint32_t)(f) & FG_PAIR_F_MASK))

/* One segment of trees (the base forest or one update), with an integer weight >= 1. */
typedef struct {
    const uint32_t *nodes; /* node words of all trees of the segment, in `layout` */
    const uint32_t *roots; /* PREORDER: index of each tree's root; PAIR and HEAP: pair roots (tree start << 8) | levels
                              (HEAP: of its n_trees - n_heap pair trees, starts after the heap words) */
    uint32_t n_nodes;
    uint16_t n_trees;
    uint16_t weight;
    uint8_t layout;        /* FG_LAYOUT_PREORDER (0), FG_LAYOUT_PAIR (1) or FG_LAYOUT_HEAP (2) */
    uint8_t n_features;    /* inputs x[0..n_features) the PAIR/HEAP walk biases (<= 15); unused by PREORDER */
    uint16_t n_heap;       /* HEAP: trees in the heap layout (no root words: uniform stride); else 0 */
    const int16_t *leaves; /* HEAP: the heap trees' leaves (n_heap * 2^heap_depth); else NULL */
    uint32_t heap_depth;   /* HEAP: depth of every heap tree (2..10); else 0 */
} fg_segment_t;

/* Status codes of the loaders and validators (fg_segment.h, fg_ab.h). A fixed-size integer, not an
 * enum (whose size differs between compilers: 1 byte with gcc -fshort-enums, 4 with clang): the
 * type sits in structs shared across toolchains. Values are stable (forestgen.update.wireformat.Status: the block below is generated from it). */
/* BEGIN GENERATED status (forestgen.update.wireformat: python -m forestgen.update.wireformat --write) */
typedef int32_t fg_status_t;
#define FG_OK ((fg_status_t)0)
#define FG_ERR_NULL ((fg_status_t)1) /* a required pointer is NULL, or the blob is not 4-byte aligned */
#define FG_ERR_LENGTH ((fg_status_t)2) /* buffer too short / length fields inconsistent */
#define FG_ERR_MAGIC ((fg_status_t)3) /* not a forestgen blob or record */
#define FG_ERR_VERSION ((fg_status_t)4) /* unsupported format version, field or flag */
#define FG_ERR_ABI ((fg_status_t)5) /* built for other input/leaf Q formats or feature set */
#define FG_ERR_CRC ((fg_status_t)6) /* CRC-32 mismatch (corrupt bytes) */
#define FG_ERR_SIGNATURE ((fg_status_t)7) /* Ed25519 signature or device MAC invalid: forged or altered (strict rules) */
#define FG_ERR_ROOT ((fg_status_t)8) /* a root index outside nodes[] */
#define FG_ERR_CHILD ((fg_status_t)9) /* a child offset outside its tree, backwards or shared */
#define FG_ERR_FEATURE ((fg_status_t)10) /* a feature index >= n_features */
#define FG_ERR_DEPTH ((fg_status_t)11) /* a tree deeper than allowed */
#define FG_ERR_LEAF ((fg_status_t)12) /* a leaf value outside the declared range */
#define FG_ERR_OVERFLOW ((fg_status_t)13) /* the int32 accumulator bound would not hold */
#define FG_ERR_BUDGET ((fg_status_t)14) /* memory / tree / node budget exceeded */
#define FG_ERR_WEIGHT ((fg_status_t)15) /* weight == 0 or n_trees == 0 */
#define FG_ERR_SELFTEST ((fg_status_t)16) /* self-tests missing (signed blob) or not reproduced */
#define FG_ERR_FLASH ((fg_status_t)17) /* flash erase/program failed */
#define FG_ERR_STATE ((fg_status_t)18) /* operation not allowed in the current state */
#define FG_ERR_KEY ((fg_status_t)19) /* signed with a key the device does not trust */
#define FG_ERR_BASE ((fg_status_t)20) /* segment made for another base model */
#define FG_ERR_ROLLBACK ((fg_status_t)21) /* security counter or key epoch not above the device's */
#define FG_ERR_UNSIGNED ((fg_status_t)22) /* unsigned blob (accepted only with -DFG_ALLOW_UNSIGNED_DEV) */
#define FG_ERR_BANK ((fg_status_t)23) /* erase refused: the tick reads that flash bank (it would stall) */
#define FG_ERR_DEVICE ((fg_status_t)24) /* made for another unit or device class (or the unit is not provisioned) */
#define FG_ERR_RELEASE ((fg_status_t)25) /* not a whole release: a prefix, a mix or a reordering of its blobs */
#define FG_ERR_REVOKED ((fg_status_t)26) /* signed with (or carrying a segment of) a revoked key */
#define FG_ERR_KEYSET ((fg_status_t)27) /* key rotation refused: bad new key, unknown key to revoke, or no free key slot */
#define FG_ERR_PROVISION ((fg_status_t)28) /* no valid provisioning record (device id, board key) */
#define FG_ERR_RANGE ((fg_status_t)29) /* an argument outside its range (a conversion's den or Q format) */
#define FG_STATUS_COUNT 30u

/* Name of a status code ("OK", "ERR_CRC", ...; "ERR_UNKNOWN" for any other value). */
static inline const char *fg_status_str(fg_status_t st)
{
    static const char *const names[FG_STATUS_COUNT] = {
        "OK", "ERR_NULL", "ERR_LENGTH", "ERR_MAGIC", "ERR_VERSION", "ERR_ABI", "ERR_CRC", "ERR_SIGNATURE",
        "ERR_ROOT", "ERR_CHILD", "ERR_FEATURE", "ERR_DEPTH", "ERR_LEAF", "ERR_OVERFLOW", "ERR_BUDGET",
        "ERR_WEIGHT", "ERR_SELFTEST", "ERR_FLASH", "ERR_STATE", "ERR_KEY", "ERR_BASE", "ERR_ROLLBACK",
        "ERR_UNSIGNED", "ERR_BANK", "ERR_DEVICE", "ERR_RELEASE", "ERR_REVOKED", "ERR_KEYSET", "ERR_PROVISION",
        "ERR_RANGE"
    };
    return (st >= 0 && (uint32_t)st < FG_STATUS_COUNT) ? names[(uint32_t)st] : "ERR_UNKNOWN";
}
/* END GENERATED status */

/* Right-child offset r of a node word (0 for a leaf). */
static inline uint32_t fg_node_offset(uint32_t w) { return w >> FG_NODE_R_SHIFT; }

/* Feature index f of a node word. */
static inline uint32_t fg_node_feature(uint32_t w) { return (w >> FG_NODE_F_SHIFT) & FG_NODE_F_MASK; }

/* Sign-extended value v of a node word, without implementation-defined conversions.
 * Equal to (int32_t)(w & 0xFFFFu) - (int32_t)((w & 0x8000u) << 1) (docs/architecture.md); this
 * form compiles to a single SXTH on Cortex-M4 (the other needs four instructions). */
static inline int32_t fg_node_value(uint32_t w)
{
    const uint32_t biased = (w & 0xFFFFu) ^ 0x8000u; /* v + 32768, in 0..65535 */
    return (int32_t)biased - 32768;
}

/* Leaf value reached by x in the tree whose root is nodes[root]. */
static inline int32_t fg_tree_predict(const uint32_t *nodes, uint32_t root, const int16_t *x)
{
    uint32_t i = root;
    uint32_t w = nodes[i];
    while ((w >> FG_NODE_R_SHIFT) != 0u) {
        if ((int32_t)x[(w >> FG_NODE_F_SHIFT) & FG_NODE_F_MASK] <= fg_node_value(w)) {
            i += 1u;
        } else {
            i += w >> FG_NODE_R_SHIFT;
        }
        w = nodes[i];
    }
    return fg_node_value(w);
}

/* Leaf value (int16, sign-extended) of a pair-layout leaf word. */
static inline int32_t fg_pair_leaf(uint32_t w)
{
    const uint32_t u = ((w >> FG_PAIR_C_SHIFT) & 0xFFFFu) ^ 0x8000u;
    return (int32_t)u - 32768;
}

/* Biased inputs of the pair walk: xb[j] = (x[j] + 32768) << 4 for j < n (n <= 15), else 0. */
static inline void fg_pair_inputs(const int16_t *x, uint32_t n, uint32_t xb[FG_PAIR_F_MASK + 1u])
{
    uint32_t j;
    for (j = 0u; j <= FG_PAIR_F_MASK; ++j) {
        const int32_t v = (j < n && j < FG_PAIR_MAX_FEATURES) ? ((int32_t)x[j] + 32768) : 0;
        xb[j] = (uint32_t)v << FG_PAIR_C_SHIFT;
    }
}

/* One pair-layout step of the tree at t from node i (a leaf stays put). */
#define FG_PAIR_STEP(t, i) ((t)[i] + xb[(t)[i] & FG_PAIR_F_MASK]) >> FG_PAIR_L_SHIFT

/* Leaf value reached by one pair-layout tree (root word r of the roots table). */
static inline int32_t fg_pair_tree(const uint32_t *nodes, uint32_t r, const uint32_t *xb)
{
    const uint32_t *ta = nodes + (r >> FG_PAIR_START_SHIFT);
    uint32_t a = 0u, k = (r & FG_PAIR_LEVELS_MASK) >> 1;
    do {
        a = FG_PAIR_STEP(ta, a);
        a = FG_PAIR_STEP(ta, a);
    } while (--k != 0u);
    return fg_pair_leaf(ta[a]);
}

#if defined(__ARM_ARCH_7EM__) && defined(__thumb2__) && defined(__GNUC__) && !defined(FG_PORTABLE_WALK)
#define FG_WALK_M4 1
#if !defined(FG_WALK_HEAP_ONLY)
#define FG_PAIR_SUM_M4 1
#endif
/* One level of trees a..d in the pair word format (pair and heap layouts): the next indices r0-r3 from
 * the node words r4-r7 and xb (r12), then the next words from the trees' tables. Loads grouped by four
 * so that three of them pipeline. */
#define FG_INDEX_M4                                                                                    \
    "and r0, r4, #15\n\tand r1, r5, #15\n\tand r2, r6, #15\n\tand r3, r7, #15\n\t"                      \
    "ldr r0, [r12, r0, lsl #2]\n\tldr r1, [r12, r1, lsl #2]\n\t"                                         \
    "ldr r2, [r12, r2, lsl #2]\n\tldr r3, [r12, r3, lsl #2]\n\t"                                         \
    "add r0, r4\n\tadd r1, r5\n\tadd r2, r6\n\tadd r3, r7\n\t"                                           \
    "lsrs r0, r0, #20\n\tlsrs r1, r1, #20\n\tlsrs r2, r2, #20\n\tlsrs r3, r3, #20\n\t"
/* The next node words of trees a..d, from the tables b0..b3 (registers). */
#define FG_WORDS_M4(b0, b1, b2, b3)                                                                     \
    "ldr r4, [" b0 ", r0, lsl #2]\n\tldr r5, [" b1 ", r1, lsl #2]\n\t"                                   \
    "ldr r6, [" b2 ", r2, lsl #2]\n\tldr r7, [" b3 ", r3, lsl #2]\n\t"
#define FG_PAIR_LEVEL_M4 FG_INDEX_M4 FG_WORDS_M4("r8", "r9", "r10", "r11")

/* Cortex-M4 (ARMv7E-M) schedule of fg_pair_sum for n_groups >= 1 groups of four trees (roots[0 ..
 * 4 n_groups)): the same steps as the portable loop below, four trees in flight so that the node-word
 * and input loads issue back to back, max(levels of roots 4g, 4g + 2) steps per group (extra steps on a
 * leaf are no-ops), the root word loaded before the loop and the leaf word by its last step. Register
 * use is fixed (r0-r12, lr), hence a naked function (AAPCS: r0 = nodes, r1 = roots, r2 = n_groups,
 * r3 = xb, returns the leaf sum in r0; r4-r11 saved). tests/target/test_target.py checks it == predict_q in
 * the emulator; -DFG_PORTABLE_WALK builds the portable C instead. */
#define FG_ASM_ARG __attribute__((unused)) /* read from r0-r3 by the asm */
/* Stack the naked M4 walks push themselves (-fstack-usage reports 0 for a naked function; a static stack
 * analysis must add these: forestgen.target.stack reads them from the code and the tests check both). */
#define FG_PAIR_SUM_M4_STACK_BYTES 56u /* push {r4-r11, lr}, sub sp, #20 */
#define FG_HEAP_SUM_M4_STACK_BYTES 56u
#if defined(FG_PAIR_SUM_M4)
__attribute__((naked, unused)) static int32_t fg_pair_sum_m4(FG_ASM_ARG const uint32_t *nodes,
                                                            FG_ASM_ARG const uint32_t *roots,
                                                            FG_ASM_ARG uint32_t n_groups, FG_ASM_ARG const uint32_t *xb)
{
    __asm__ volatile(
        "push {r4-r11, lr}\n\t"
        "sub sp, #20\n\t"
        "add r2, r1, r2, lsl #4\n\t" /* end of the group roots */
        "str r0, [sp]\n\t"
        "str r2, [sp, #8]\n\t"
        "movs r2, #0\n\t"
        "str r2, [sp, #12]\n\t" /* leaf sum */
        "mov r12, r3\n\t"
        "1:\n\t"
        "ldm r1!, {r4-r7}\n\t"
        "str r1, [sp, #4]\n\t"
        "usub8 lr, r6, r4\n\t" /* byte 0: levels of roots 4g + 2 and 4g; k = max / 2 */
        "sel lr, r6, r4\n\t"
        "ubfx lr, lr, #1, #7\n\t"
        "ldr r0, [sp]\n\t"
        "lsrs r4, r4, #8\n\tadd r8, r0, r4, lsl #2\n\t"
        "lsrs r5, r5, #8\n\tadd r9, r0, r5, lsl #2\n\t"
        "lsrs r6, r6, #8\n\tadd r10, r0, r6, lsl #2\n\t"
        "lsrs r7, r7, #8\n\tadd r11, r0, r7, lsl #2\n\t"
        "ldr r4, [r8]\n\tldr r5, [r9]\n\tldr r6, [r10]\n\tldr r7, [r11]\n\t"
        "2:\n\t" FG_PAIR_LEVEL_M4 FG_PAIR_LEVEL_M4
        "subs lr, lr, #1\n\t"
        "bne 2b\n\t"
        "sbfx r4, r4, #4, #16\n\tsbfx r5, r5, #4, #16\n\tsbfx r6, r6, #4, #16\n\tsbfx r7, r7, #4, #16\n\t"
        "add r4, r5\n\tadd r6, r7\n\tadd r4, r6\n\t"
        "ldr r0, [sp, #12]\n\t"
        "add r0, r4\n\t"
        "str r0, [sp, #12]\n\t"
        "ldr r1, [sp, #4]\n\t"
        "ldr r2, [sp, #8]\n\t"
        "cmp r1, r2\n\t"
        "bne 1b\n\t"
        "add sp, #20\n\t"
        "pop {r4-r11, pc}\n\t");
}
#endif /* FG_PAIR_SUM_M4 */
#endif /* FG_WALK_M4 */

/* Unweighted leaf sum of a pair-layout segment: two trees in flight (roots t and t + 1 carry the same
 * even level count), two levels per loop pass, no branch inside a
 * tree (extra steps on a leaf are no-ops). One step is ldr, and, ldr, add, lsr on the Cortex-M4
 * (tests/target/test_target.py counts the loop). */
static inline int32_t fg_pair_sum(const fg_segment_t *seg, const uint32_t *xb)
{
    const uint32_t *nodes = seg->nodes;
    const uint32_t *roots = seg->roots;
    const uint32_t n = seg->n_trees;
    int32_t acc = 0;
    uint32_t t = 0u;
#if defined(FG_PAIR_SUM_M4)
    if (n >= 4u) {
        acc = fg_pair_sum_m4(nodes, roots, n >> 2, xb);
        t = n & ~3u;
    }
#endif
    for (; t + 1u < n; t += 2u) {
        const uint32_t ra = roots[t];
        const uint32_t *ta = nodes + (ra >> FG_PAIR_START_SHIFT);
        const uint32_t *tb = nodes + (roots[t + 1u] >> FG_PAIR_START_SHIFT);
        uint32_t a = 0u, b = 0u, k = (ra & FG_PAIR_LEVELS_MASK) >> 1;
        do { /* written out (not FG_PAIR_STEP) so that GCC keeps the two trees' loads close: -5 % cycles */
            uint32_t wa = ta[a];
            uint32_t wb = tb[b];
            uint32_t xa = xb[wa & FG_PAIR_F_MASK];
            uint32_t xc = xb[wb & FG_PAIR_F_MASK];
            a = (wa + xa) >> FG_PAIR_L_SHIFT;
            b = (wb + xc) >> FG_PAIR_L_SHIFT;
            wa = ta[a];
            wb = tb[b];
            xa = xb[wa & FG_PAIR_F_MASK];
            xc = xb[wb & FG_PAIR_F_MASK];
            a = (wa + xa) >> FG_PAIR_L_SHIFT;
            b = (wb + xc) >> FG_PAIR_L_SHIFT;
        } while (--k != 0u);
        acc += fg_pair_leaf(ta[a]) + fg_pair_leaf(tb[b]);
    }
    if (t < n) {
        acc += fg_pair_tree(nodes, roots[t], xb);
    }
    return acc;
}

/* ---------------------------------------------------------------- heap layout */

/* One level of two heap trees of a block (indices i, j from the block's base t), the two word loads
 * first, then the two input loads, so that the compiler keeps each pair of loads together. */
#define FG_HEAP_STEP2(t, i, j)                                                                     \
    do {                                                                                           \
        const uint32_t wi_ = (t)[i];                                                               \
        const uint32_t wj_ = (t)[j];                                                               \
        const uint32_t xi_ = xb[wi_ & FG_PAIR_F_MASK];                                             \
        const uint32_t xj_ = xb[wj_ & FG_PAIR_F_MASK];                                             \
        (i) = (wi_ + xi_) >> FG_PAIR_L_SHIFT;                                                      \
        (j) = (wj_ + xj_) >> FG_PAIR_L_SHIFT;                                                      \
    } while (0)

/* One heap step (a pair step: L = 2q + 1 in the word). */
#define FG_HEAP_STEP(t, i) (((t)[i] + xb[(t)[i] & FG_PAIR_F_MASK]) >> FG_PAIR_L_SHIFT)

#if defined(FG_WALK_M4)
/* Cortex-M4 (ARMv7E-M) schedule of the heap walk for n_groups >= 1 groups of four heap trees of depth d
 * (3..10: at least two passes; `gd` = n_groups << 4 | d) from nodes[0] and leaves[0]: the same steps as
 * the portable loop below, four trees in flight (two blocks: bases r8, r9), the pair walk's level
 * (FG_INDEX_M4), d + (d & 1) steps, the first word of each tree loaded before the loop, the last step
 * computes the leaf index only (no word read past the tree) and the leaf is read from leaves[]. No
 * root words (the stride S is fixed), no IT block. AAPCS: r0 = nodes, r1 = leaves, r2 = gd, r3 = xb,
 * returns the leaf sum in r0; r4-r11 saved. Stack: [0] groups left, [4] passes - 1, [8] 1 - (d & 1)
 * (the second tree's leaf offset), [12] 4 * 2^d (bytes from a block's leaves to the next's), [16] sum.
 * tests/fixed/test_heap_layout.py checks it == predict_q in the emulator; -DFG_PORTABLE_WALK builds the C. */
__attribute__((naked, unused)) static int32_t fg_heap_sum_m4(FG_ASM_ARG const uint32_t *nodes,
                                                            FG_ASM_ARG const int16_t *leaves, FG_ASM_ARG uint32_t gd,
                                                            FG_ASM_ARG const uint32_t *xb)
{
    __asm__ volatile(
        "push {r4-r11, lr}\n\t"
        "sub sp, #20\n\t"
        "mov r12, r3\n\t"
        "and r4, r2, #15\n\t" /* d */
        "lsrs r2, r2, #4\n\t"
        "str r2, [sp]\n\t"
        "movs r5, #1\n\t"
        "lsls r5, r4\n\t"     /* 2^d */
        "and r6, r4, #1\n\t"  /* e */
        "add r11, r5, r6\n\t"
        "subs r11, r11, #1\n\t" /* S = 2^d - 1 + e */
        "add r7, r4, r6\n\t"
        "lsrs r7, r7, #1\n\t"
        "subs r7, r7, #1\n\t"
        "str r7, [sp, #4]\n\t" /* (d + e) / 2 - 1 passes before the last two levels */
        "eor r6, r6, #1\n\t"
        "str r6, [sp, #8]\n\t"
        "lsls r5, r5, #2\n\t"
        "str r5, [sp, #12]\n\t"
        "sub r10, r1, r11, lsl #1\n\t" /* leaves - S: leaf of tree 1 = [r10 + 2 i] */
        "movs r5, #0\n\t"
        "str r5, [sp, #16]\n\t"
        "mov r8, r0\n\t"
        "1:\n\t"
        "add r9, r8, r11, lsl #3\n\t" /* the second block: 2 S words on */
        "ldr r4, [r8]\n\tldr r5, [r8, r11, lsl #2]\n\tldr r6, [r9]\n\tldr r7, [r9, r11, lsl #2]\n\t"
        "ldr lr, [sp, #4]\n\t"
        "2:\n\t" FG_INDEX_M4 FG_WORDS_M4("r8", "r8", "r9", "r9") FG_INDEX_M4 FG_WORDS_M4("r8", "r8", "r9", "r9")
        "subs lr, lr, #1\n\t"
        "bne 2b\n\t"
        FG_INDEX_M4 FG_WORDS_M4("r8", "r8", "r9", "r9") FG_INDEX_M4
        "add r8, r9, r11, lsl #3\n\t" /* the next group */
        "ldr lr, [sp, #8]\n\t"
        "ldr r9, [sp, #12]\n\t"
        "ldrsh r4, [r10, r0, lsl #1]\n\t"
        "add r1, lr\n\t"
        "ldrsh r5, [r10, r1, lsl #1]\n\t"
        "add r10, r9\n\t"
        "ldrsh r6, [r10, r2, lsl #1]\n\t"
        "add r3, lr\n\t"
        "ldrsh r7, [r10, r3, lsl #1]\n\t"
        "add r10, r9\n\t"
        "add r4, r5\n\tadd r6, r7\n\tadd r4, r6\n\t"
        "ldr r0, [sp, #16]\n\t"
        "add r0, r4\n\t"
        "str r0, [sp, #16]\n\t"
        "ldr r1, [sp]\n\t"
        "subs r1, r1, #1\n\t"
        "str r1, [sp]\n\t"
        "bne 1b\n\t"
        "add sp, #20\n\t"
        "pop {r4-r11, pc}\n\t");
}
#endif

/* Leaf sum of a heap-layout segment: its n_heap heap trees of depth d = heap_depth (2..10) stored back
 * to back, S = 2^d - 1 + (d & 1) words each (an odd depth starts with the pre-root pad), leaves 2^d each;
 * walked two at a time from one base pointer (trees 2k, 2k + 1 form a block; the second tree's indices
 * count from the block: it starts at S), two levels per loop pass, exactly d + (d & 1) branchless steps
 * (the first tree's index stays below S until the leaf level); then its pair trees (all of roots[]). */
static inline int32_t fg_heap_sum(const fg_segment_t *seg, const uint32_t *xb)
{
    const uint32_t d = seg->heap_depth;
    const uint32_t stride = ((uint32_t)1u << d) - 1u + (d & 1u);
    const uint32_t *t = seg->nodes;
    const int16_t *leaves = seg->leaves;
    const uint32_t boff = 1u - (d & 1u); /* = 2^d - S: tree 2's leaves follow tree 1's 2^d, its index counts from S */
    uint32_t lb = 0u - stride; /* leaves[lb + i] = leaf of index i of the block's first tree (modulo 2^32) */
    uint32_t m = seg->n_heap;
    int32_t acc = 0;
#if defined(FG_WALK_M4)
    if (m >= 4u && d >= 3u) { /* groups of four by the M4 schedule, the rest below */
        const uint32_t g = m & ~3u;
        acc = fg_heap_sum_m4(t, leaves, ((m >> 2) << 4) | d, xb);
        t += g * stride;
        lb += g << d;
        m -= g;
    }
#endif
    for (; m >= 2u; m -= 2u) {
        uint32_t i = 0u, j = stride; /* tree 1 at 0, tree 2 at S */
        do { /* two levels of both trees per pass, their loads side by side */
            FG_HEAP_STEP2(t, i, j);
            FG_HEAP_STEP2(t, i, j);
        } while (i < stride);
        acc += (int32_t)leaves[lb + i] + (int32_t)leaves[(lb + j) + boff];
        t += 2u * stride;
        lb += (uint32_t)2u << d;
    }
    if (m != 0u) { /* a last odd tree alone */
        uint32_t i = 0u;
        do {
            i = FG_HEAP_STEP(t, i);
            i = FG_HEAP_STEP(t, i);
        } while (i < stride);
        acc += (int32_t)leaves[lb + i];
    }
#if !defined(FG_WALK_HEAP_ONLY)
    if (seg->n_heap < seg->n_trees) {
        fg_segment_t pair = *seg; /* the pair trees: every root */
        pair.n_trees = (uint16_t)((uint32_t)seg->n_trees - (uint32_t)seg->n_heap);
        pair.layout = (uint8_t)FG_LAYOUT_PAIR;
        acc += fg_pair_sum(&pair, xb);
    }
#endif
    return acc;
}

/* Unweighted sum of the leaves reached by x over the trees of one segment (any layout). */
static inline int32_t fg_segment_sum(const fg_segment_t *seg, const int16_t *x)
{
    int32_t acc = 0;
    uint32_t t;
    if (seg->layout == FG_LAYOUT_PAIR || seg->layout == FG_LAYOUT_HEAP) {
        uint32_t xb[FG_PAIR_F_MASK + 1u];
        fg_pair_inputs(x, seg->n_features, xb);
        return (seg->layout == FG_LAYOUT_HEAP) ? fg_heap_sum(seg, xb) : fg_pair_sum(seg, xb);
    }
    for (t = 0u; t < (uint32_t)seg->n_trees; ++t) {
        acc += fg_tree_predict(seg->nodes, seg->roots[t], x);
    }
    return acc;
}

/* Largest |leaf value| of a segment (any layout), for the accumulator bound of fg_segment.h. */
static inline uint32_t fg_segment_leaf_max_abs(const fg_segment_t *seg)
{
    uint32_t i, m = 0u;
    const uint32_t layout = seg->layout;
    uint32_t first = 0u; /* HEAP: the heap words (no leaves there); their leaves are in leaves[] */
    if (layout == FG_LAYOUT_HEAP) {
        const uint32_t n_leaves = (uint32_t)seg->n_heap << seg->heap_depth;
        first = (uint32_t)seg->n_heap * (((uint32_t)1u << seg->heap_depth) - 1u + (seg->heap_depth & 1u)); /* heap words */
        for (i = 0u; i < n_leaves; ++i) {
            const int32_t v = (int32_t)seg->leaves[i];
            const uint32_t a = (uint32_t)((v < 0) ? -v : v);
            m = (a > m) ? a : m;
        }
    }
    for (i = first; i < seg->n_nodes; ++i) {
        const uint32_t w = seg->nodes[i];
        int32_t v = 0; /* internal nodes count as 0 */
        uint32_t a;
        if (layout != FG_LAYOUT_PREORDER) {
            if ((w & FG_PAIR_F_MASK) == FG_PAIR_LEAF_F) {
                v = fg_pair_leaf(w);
            }
        } else if (fg_node_offset(w) == 0u) {
            v = fg_node_value(w);
        } else {
            /* pre-order internal node */
        }
        a = (uint32_t)((v < 0) ? -v : v);
        m = (a > m) ? a : m;
    }
    return m;
}

/* floor((2 * acc + W) / (2 * W)): C '/' truncates toward zero, so correct negative quotients. */
static inline int32_t fg_output_round(int32_t acc, uint32_t total_weight)
{
    const int32_t w = (int32_t)total_weight;
    const int32_t num = 2 * acc + w;
    const int32_t den = 2 * w;
    int32_t q;
    if (total_weight == 0u) {
        return 0;
    }
    q = num / den;
    if ((num % den != 0) && (num < 0)) {
        q -= 1;
    }
    return q;
}

/* Weighted leaf sum acc = sum_s weight_s * sum_{t in s} leaf_t over n_segs segments. The pair walk's
 * biased inputs are built once per call (again only if a segment declares other n_features). */
FG_ALWAYS_INLINE static inline int32_t fg_forest_acc(const fg_segment_t *segs, uint32_t n_segs, const int16_t *x)
{
    int32_t acc = 0;
    uint32_t s, xb_n = 0xFFFFFFFFu;
    uint32_t xb[FG_PAIR_F_MASK + 1u];
    for (s = 0u; s < n_segs; ++s) {
        int32_t sum;
#if defined(FG_WALK_HEAP_ONLY) /* every segment all heap trees: the exporter's image, or fg_segment.h refused it */
        if ((uint32_t)segs[s].n_features != xb_n) {
            xb_n = segs[s].n_features;
            fg_pair_inputs(x, xb_n, xb);
        }
        sum = fg_heap_sum(&segs[s], xb);
#else
        if (segs[s].layout == FG_LAYOUT_PAIR || segs[s].layout == FG_LAYOUT_HEAP) {
            if ((uint32_t)segs[s].n_features != xb_n) {
                xb_n = segs[s].n_features;
                fg_pair_inputs(x, xb_n, xb);
            }
            sum = (segs[s].layout == FG_LAYOUT_HEAP) ? fg_heap_sum(&segs[s], xb) : fg_pair_sum(&segs[s], xb);
        } else {
            sum = fg_segment_sum(&segs[s], x);
        }
#endif
        acc += (int32_t)segs[s].weight * sum;
    }
    return acc;
}

/* Weighted mean over all trees of all segments, rounded half up, in the leaf Q format. */
static inline int32_t fg_forest_predict(const fg_segment_t *segs, uint32_t n_segs, uint32_t total_weight,
                                        const int16_t *x)
{
    return fg_output_round(fg_forest_acc(segs, n_segs, x), total_weight);
}

/* fg_forest_predict of all n_segs segments (returned) and of the base segment segs[0] alone (*base), from
 * one walk: the base's leaf sum is the first term of the whole forest's (n_segs >= 1). The base's output
 * is the reference of the do-no-harm bound (fg_control.h); with one segment both are equal. */
static inline int32_t fg_forest_predict_split(const fg_segment_t *segs, uint32_t n_segs, uint32_t total_weight,
                                              const int16_t *x, int32_t *base)
{
    const int32_t acc0 = fg_forest_acc(segs, 1u, x);
    const uint32_t w0 = (uint32_t)segs[0].weight * (uint32_t)segs[0].n_trees;
    *base = fg_output_round(acc0, w0);
    return (n_segs > 1u) ? fg_output_round(acc0 + fg_forest_acc(&segs[1], n_segs - 1u, x), total_weight) : *base;
}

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

/* CRC-32 of a forest's constants - every segment's nodes, roots and (heap) leaves in order, the bytes as
 * they are stored (little-endian on the Cortex-M and on x86) - in slices of at most `budget` bytes per call,
 * so that a device can check its model in the background (IEC 60730 class B: invariable memory). Start
 * with a zeroed fg_tables_crc_t; a call returns 1 when it ended a pass (the CRC of the whole forest in
 * s->last, the next call starts again), else 0. NAME_TABLES_CRC32 of the export is the value to expect. */
typedef struct {
    uint32_t seg;  /* segment being read */
    uint32_t part; /* 0 nodes, 1 roots, 2 leaves */
    uint32_t off;  /* bytes of that part read */
    uint32_t crc;  /* of the pass so far */
    uint32_t last; /* of the last complete pass */
} fg_tables_crc_t;

static inline uint32_t fg_tables_crc_step(fg_tables_crc_t *s, const fg_segment_t *segs, uint32_t n_segs,
                                          uint32_t budget)
{
    uint32_t left = budget, ended = 0u;
    if (n_segs == 0u) {
        s->last = 0u;
        return 1u;
    }
    while (left > 0u && ended == 0u) {
        const fg_segment_t *g = &segs[s->seg];
        const uint8_t *p = (const uint8_t *)(const void *)g->nodes;
        uint32_t bytes = 4u * g->n_nodes, n;
        if (s->part == 1u) {
            p = (const uint8_t *)(const void *)g->roots;
            bytes = 4u * ((g->layout == FG_LAYOUT_HEAP) ? ((uint32_t)g->n_trees - g->n_heap) : (uint32_t)g->n_trees);
        } else if (s->part == 2u) {
            p = (const uint8_t *)(const void *)g->leaves;
            bytes = (g->layout == FG_LAYOUT_HEAP) ? (2u * ((uint32_t)g->n_heap << g->heap_depth)) : 0u;
        } else {
            /* the nodes */
        }
        n = (bytes - s->off < left) ? (bytes - s->off) : left;
        if (n > 0u && p != NULL) {
            s->crc = fg_crc32_update(s->crc, &p[s->off], n);
        }
        s->off += n;
        left -= n;
        if (s->off >= bytes) {
            s->off = 0u;
            s->part += 1u;
            if (s->part > 2u) {
                s->part = 0u;
                s->seg += 1u;
                if (s->seg >= n_segs) {
                    s->seg = 0u;
                    s->last = s->crc;
                    s->crc = 0u;
                    ended = 1u;
                }
            }
        }
    }
    return ended;
}

/* The int16 input for the physical value v / den in Q(15-f).f (den 1..65535, frac_bits 0..15; else 0):
 * round(v * 2^f / den) exactly, ties to even (as FixedPointForest.quantize_inputs), saturated to
 * [-32768, 32767]. Integer only: |v| <= (2^31 - 1) >> f keeps v * 2^f in int32; a larger |v| gives
 * |v * 2^f / den| > 32767.5 for every den <= 65535, so it saturates. */
static inline int16_t fg_q16_from_scaled(int32_t v, uint32_t den, uint32_t frac_bits)
{
    int32_t q = 0;
    if ((den != 0u) && (den <= 65535u) && (frac_bits <= 15u)) {
        const uint32_t ulim = 0x7FFFFFFFu >> frac_bits;
        const uint32_t uscale = (uint32_t)1u << frac_bits;
        const int32_t lim = (int32_t)ulim;
        if (v > lim) {
            q = INT16_MAX;
        } else if (v < -lim) {
            q = INT16_MIN;
        } else {
            const int32_t p = v * (int32_t)uscale;
            const int32_t d = (int32_t)den;
            const int32_t r = p % d;
            const int32_t twice = (r < 0) ? (-2 * r) : (2 * r);
            q = p / d;
            if ((twice > d) || ((twice == d) && ((q % 2) != 0))) {
                q += (p < 0) ? -1 : 1;
            }
            q = (q > INT16_MAX) ? INT16_MAX : ((q < INT16_MIN) ? INT16_MIN : q);
        }
    }
    return (int16_t)q;
}

/* fg_q16_from_scaled with a status: FG_OK and *out = the value; FG_ERR_OVERFLOW and *out = the saturated
 * value (-32768 or 32767) when v / den is outside the Q format's range; FG_ERR_RANGE and *out = 0 when den is
 * outside 1..65535 or frac_bits > 15; FG_ERR_NULL when out is NULL. */
static inline fg_status_t fg_q16_from_scaled_status(int32_t v, uint32_t den, uint32_t frac_bits, int16_t *out)
{
    fg_status_t st = FG_OK;
    if (out == NULL) {
        st = FG_ERR_NULL;
    } else if ((den == 0u) || (den > 65535u) || (frac_bits > 15u)) {
        *out = 0;
        st = FG_ERR_RANGE;
    } else {
        const int16_t q = fg_q16_from_scaled(v, den, frac_bits);
        *out = q;
        if ((q == INT16_MAX) || (q == INT16_MIN)) {
            /* at an extreme: saturated when v * 2^f / den rounds (half to even) outside [-32768, 32767],
             * i.e. it is >= 32767.5 or < -32768.5 (diff = v * 2^f - q * den, exact in int64) */
            const uint32_t uscale = (uint32_t)1u << frac_bits;
            const int64_t scale = (int64_t)uscale;
            const int64_t diff = ((int64_t)v * scale) - ((int64_t)q * (int64_t)den);
            if (((q == INT16_MAX) && (2 * diff >= (int64_t)den)) || ((q == INT16_MIN) && (-2 * diff > (int64_t)den))) {
                st = FG_ERR_OVERFLOW;
            }
        }
    }
    return st;
}

#ifdef __cplusplus
}
#endif

#endif /* FG_RUNTIME_H */
