/*
 * fg_fit.h - the integer update fitter (C99, header-only, integer only, no malloc, no recursion).
 *
 * Fits one update segment (a bootstrap forest of regression trees) on one gait cycle, on the
 * device, and writes it as pre-order node words (docs/architecture.md). The algorithm is specified
 * in docs/fit-q.md; forestgen.fit_segment_q (forestgen/fixed/fit_q.py) is the Python reference and
 * produces the same node words for every input.
 *
 *   X  int16, row-major n x n_features, in the model's input Q formats
 *   y  int16, n targets in the model's leaf Q format
 *   n  1..FG_FIT_MAX_ROWS (<= 256) rows; n_features 1..FG_FIT_MAX_FEATURES (<= 16)
 *
 * PRNG: xorshift32 per tree, state_t = fmix32(seed + 0x9E3779B9 * (t + 1)) (0 -> 0x6D2B79F5);
 * bootstrap: n draws row = (state * n) >> 32. Split: maximise G = delta^2 / D with
 * delta = S_L * W - S * W_L and D = W_L * W_R (G / W is the weighted variance reduction; docs/fit-q.md
 * names them the same), compared by
 * cross-multiplication in 96 bits; threshold = the lower of two adjacent distinct values (or,
 * with threshold_rule = FG_FIT_THRESHOLD_MID, floor of their mean); ties go to the feature
 * visited first (from a per-node pseudo-random start feature, cyclic), then the lowest threshold. Leaf = floor((2 S + W) / (2 W)).
 * max_features = mf (0 < mf < n_features): each node searches mf features of a per-node shuffle
 * (fg__fit_visit_begin, drawn lazily by fg__fit_visit_at), and more of them, in that order, while none has a split (not scikit-learn's rule: docs/fit-q.md step 4).
 *
 * Speed (docs/fit-q.md, "Measured" and "Speed"): the split scan adds one precomputed term per row
 * (e = cy * W - S * count, so delta = S_L * W - S * W_L is a running sum) and returns the best's W_L
 * and delta (S_L by one exact division); each partition moves the lists from one of two order
 * buffers into the other (ping-pong, no copy back); a two-row node reads its x from X, so its parent
 * moves no list for it. On ARMv7-M (Cortex-M3/M4/M7, GCC or clang) the scan, the stable partition,
 * the children's terms and the bootstrap's gather are hand-written Thumb-2 (fg__fit_scan_t2, which
 * also rejects most candidates with an exact pre-test on the high words before the cross products,
 * fg__fit_split_t2, fg__fit_terms_t2, fg__fit_gather_t2) beside their portable C (fg__fit_scan_c,
 * fg__fit_split_c, fg__fit_terms_c, fg__fit_gather_c: every other target, or -DFG_FIT_PORTABLE);
 * both give the same words.
 *
 * Work buffers are static (one set per translation unit): fg_fit_segment is not reentrant.
 * RAM: 9 * FG_FIT_MAX_FEATURES * FG_FIT_MAX_ROWS + 9 * FG_FIT_MAX_ROWS bytes (FG_FIT_WORK_BYTES).
 */
#ifndef FG_FIT_H
#define FG_FIT_H

#include <stddef.h>
#include <stdint.h>

#include "fg_runtime.h"

#ifndef FG_FIT_MAX_ROWS
#define FG_FIT_MAX_ROWS 256u
#endif
#ifndef FG_FIT_MAX_FEATURES
#define FG_FIT_MAX_FEATURES 16u
#endif
#ifndef FG_FIT_MAX_DEPTH
#define FG_FIT_MAX_DEPTH 16u /* the loader's FG_SEGMENT_MAX_DEPTH */
#endif
#if FG_FIT_MAX_ROWS < 1 || FG_FIT_MAX_ROWS > 256
#error "FG_FIT_MAX_ROWS must be in 1..256 (row ids are uint8_t, the overflow proof assumes n <= 256)"
#endif
#if FG_FIT_MAX_FEATURES < 1 || FG_FIT_MAX_FEATURES > 16
#error "FG_FIT_MAX_FEATURES must be in 1..16 (the node word's feature field has 4 bits)"
#endif
#if FG_FIT_MAX_DEPTH < 1 || FG_FIT_MAX_DEPTH > 16
#error "FG_FIT_MAX_DEPTH must be in 1..16"
#endif

#define FG_FIT_THRESHOLD_LOWER 0u /* t = the lower of the two adjacent distinct values */
#define FG_FIT_THRESHOLD_MID 1u   /* t = floor((lower + upper) / 2) */
#define FG_FIT_SEED_GOLDEN 0x9E3779B9u
#define FG_FIT_SEED_ZERO 0x6D2B79F5u
/* Node words one segment can need: a tree has at most 2 * n - 1 nodes. */
#define FG_FIT_NODES_BOUND(n_trees, n) ((uint32_t)(n_trees) * (2u * (uint32_t)(n) - 1u))
#define FG_FIT_WORK_BYTES (9u * FG_FIT_MAX_FEATURES * FG_FIT_MAX_ROWS + 9u * FG_FIT_MAX_ROWS)

/* What to fit. A zero-initialised config with the five first fields set is valid. */
typedef struct {
    uint16_t n_trees;           /* 1..65535 */
    uint16_t max_depth;         /* 0..FG_FIT_MAX_DEPTH (0: every tree is one leaf) */
    uint16_t n_features;        /* 1..FG_FIT_MAX_FEATURES, columns of X */
    uint16_t min_samples_split; /* a node with fewer distinct in-bag rows is a leaf; 0 and 1 mean 2 */
    uint16_t min_samples_leaf;  /* distinct in-bag rows on each side of a split; 0 means 1 */
    uint16_t threshold_rule;    /* FG_FIT_THRESHOLD_LOWER (0) or FG_FIT_THRESHOLD_MID */
    uint16_t max_features;      /* features drawn per node (fg__fit_visit_begin); 0 or >= n_features: all */
    uint16_t first_tree;        /* the i-th tree fitted is tree first_tree + i of the seed's stream (0: today's) */
    uint16_t keep_sort;         /* 1: reuse the last call's sort of X if X, n, n_features are the same (a fit in
                                   chunks; the caller keeps X unchanged); 0: sort X (the words never differ) */
} fg_fit_config_t;

/* What was fitted. */
typedef struct {
    uint32_t n_nodes;  /* node words written */
    uint32_t n_leaves;
    uint16_t depth;    /* deepest leaf (root = 0) */
    int16_t leaf_min;  /* leaf range, for the blob header */
    int16_t leaf_max;
    uint16_t reserved;
} fg_fit_stats_t;

/* -DFG_FIT_IN_RAM (GCC/clang, a part whose flash has wait states: STM32F4 at 168 MHz has 5): the fitter's
 * code in SRAM (section .ramfunc, copied from flash with .data at start-up by fg_m4.ld / fg_startup.c) and
 * its work buffers in the core-coupled RAM where the board has one (section .ccmbss, zeroed at start-up;
 * else RAM): instruction fetches over the S-bus and data over the D-bus, no flash wait state and no bus
 * contention but the segment's own stores (docs/fit-q.md "Measured"). */
#if defined(FG_FIT_IN_RAM) && defined(__GNUC__)
#define FG_FIT_CODE __attribute__((section(".ramfunc"), noinline))
#define FG_FIT_ENTRY static __attribute__((section(".ramfunc"), noinline, unused))
#define FG_FIT_WORK __attribute__((section(".ccmbss")))
#else
#define FG_FIT_CODE
#define FG_FIT_ENTRY static inline
#define FG_FIT_WORK
#endif

#if defined(__GNUC__)
#define FG_FIT_NOINLINE __attribute__((noinline, unused)) FG_FIT_CODE /* the loops keep their registers */
#else
#define FG_FIT_NOINLINE
#endif

/* The hand-written Thumb-2 loops (scan, gather, partition) on ARMv7-M with GCC or clang; the
 * portable C loops everywhere else or with -DFG_FIT_PORTABLE. */
#if defined(__GNUC__) && defined(__thumb2__) && (defined(__ARM_ARCH_7EM__) || defined(__ARM_ARCH_7M__)) && \
    !defined(FG_FIT_PORTABLE)
#define FG_FIT_SCAN_THUMB2 1
#define FG__FIT_ARG __attribute__((unused)) /* read by the assembly (AAPCS: r0..r3) */
#endif

typedef struct {
    uint8_t sorted[FG_FIT_MAX_FEATURES][FG_FIT_MAX_ROWS]; /* all rows by (x_f, row), once per call */
    uint32_t order[2][FG_FIT_MAX_FEATURES][FG_FIT_MAX_ROWS]; /* in-bag rows of the tree, grouped by node:
                                                                (uint16 x_f << 16) | (count mod 256) << 8 | row;
                                                                two buffers: a node's list of feature f is in
                                                                order[(mask >> f) & 1][f], its partition goes to
                                                                the other buffer (no copy back) */
    int32_t cy[FG_FIT_MAX_ROWS];   /* count * y of each row */
    uint32_t e[FG_FIT_MAX_ROWS];   /* per node: cy * W - S * count (mod 2^32; scratch counts in the bootstrap) */
    uint8_t left[FG_FIT_MAX_ROWS]; /* 1: the row goes to the left child of the node being split */
} fg__fit_work_t;

typedef struct {
    uint16_t lo, hi, mask; /* mask: bit f = the buffer of feature f's list (fg__fit_list) */
    uint8_t depth, pfb;    /* pfb: the parent's split feature (its list is the node's even when the
                              other features were not partitioned) */
    uint32_t parent; /* node index whose right offset points here */
    uint32_t heap;   /* 1 at the root, children 2h and 2h + 1 */
    int32_t w, s;    /* weight (sum of counts) and weighted sum of y of the node */
} fg__fit_pending_t;

/* The node's list of feature f: order[(mask >> f) & 1][f] (the buffer its last partition wrote). */
static inline const uint32_t *fg__fit_list(const fg__fit_work_t *wk, uint32_t mask, uint32_t f)
{
    return wk->order[(mask >> f) & 1u][f];
}

/* murmur3's 32-bit finaliser (a bijection of uint32_t). */
static inline uint32_t fg_fit_mix32(uint32_t z)
{
    z ^= z >> 16;
    z *= 0x85EBCA6Bu;
    z ^= z >> 13;
    z *= 0xC2B2AE35u;
    z ^= z >> 16;
    return z;
}

/* The PRNG state of tree t (never 0). */
static inline uint32_t fg_fit_tree_seed(uint32_t seed, uint32_t t)
{
    uint32_t s = fg_fit_mix32(seed + FG_FIT_SEED_GOLDEN * (t + 1u));
    return s != 0u ? s : FG_FIT_SEED_ZERO;
}

/* The feature the split search of node `heap` (root 1, children 2h, 2h + 1) of the tree with start
 * state `state` visits first: (fmix32(state + heap * 0x85EBCA6B) * nf) >> 32. */
static inline uint32_t fg_fit_node_rotation(uint32_t state, uint32_t heap, uint32_t nf)
{
    return (uint32_t)(((uint64_t)fg_fit_mix32(state + heap * 0x85EBCA6Bu) * nf) >> 32);
}

/* (a * b) >> 32 (the Thumb-2 build: one UMULL; GCC otherwise widens a loop counter b to 64 bits). */
static inline uint32_t fg__fit_mulhi(uint32_t a, uint32_t b)
{
#if defined(FG_FIT_SCAN_THUMB2)
    uint32_t lo, hi;
    __asm__("umull %0, %1, %2, %3" : "=r"(lo), "=r"(hi) : "r"(a), "r"(b));
    (void)lo;
    return hi;
#else
    return (uint32_t)(((uint64_t)a * b) >> 32);
#endif
}

/* xorshift32 (Marsaglia 13/17/5): the next state. */
static inline uint32_t fg_fit_xorshift32(uint32_t x)
{
    x ^= x << 13;
    x ^= x >> 17;
    x ^= x << 5;
    return x;
}

/* The order in which the split search of node `heap` visits the features, drawn lazily: the search
 * reads position i of it (fg__fit_visit_at) only after positions 0..i-1, and a position is drawn when
 * it is first read, so a node that stops after two features draws two. The order is that of the
 * specification either way (docs/fit-q.md step 4): all features (mf 0 or >= nf): rot, rot + 1, ...,
 * cyclic (fg_fit_node_rotation), read from cyc = 0..nf-1 written twice, nothing to draw. Else a
 * Fisher-Yates shuffle of 0..nf-1 from z = fmix32(state + heap * 0x85EBCA6B): for i = 0..nf-2,
 * z = xorshift32(z), j = i + ((z * (nf - i)) >> 32), swap visit[i] and visit[j]; step i fixes
 * position i. */
typedef struct {
    uint8_t *at;          /* position 0 of the order */
    const uint8_t *limit; /* positions from here on are final (at + nf - 1 for a shuffle, else at) */
    uint32_t z;           /* the shuffle's xorshift32 state */
} fg__fit_visit_t;

#define FG__FIT_VISIT_WORDS ((FG_FIT_MAX_FEATURES + 3u) / 4u)

/* Starts node `heap`'s visit order in *v (buf: the caller's, for a shuffle); returns how many
 * features the search must visit before it may stop (nf, or mf when 0 < mf < nf). */
static inline uint32_t fg__fit_visit_begin(fg__fit_visit_t *v, uint32_t state, uint32_t heap, uint32_t nf, uint32_t mf,
                                           uint8_t *cyc, uint32_t buf[FG__FIT_VISIT_WORDS])
{
    uint8_t *b = (uint8_t *)buf;
    uint32_t i;
    if (mf == 0u || mf >= nf) {
        v->at = cyc + fg_fit_node_rotation(state, heap, nf);
        v->limit = v->at;
        v->z = 0;
        return nf;
    }
#if defined(FG_FIT_SCAN_THUMB2) && !defined(__ARM_BIG_ENDIAN)
    for (i = 0; 4u * i < nf; i++) { /* bytes 4i .. 4i + 3 = 4i .. 4i + 3, a word at a time */
        buf[i] = 0x03020100u + 0x04040404u * i;
    }
#else
    for (i = 0; i < nf; i++) {
        b[i] = (uint8_t)i;
    }
#endif
    v->at = b;
    v->limit = b + nf - 1u;
    v->z = fg_fit_mix32(state + heap * 0x85EBCA6Bu);
    return mf;
}

/* The feature at position p of the order (p: at + i, read after positions 0..i-1): step i of the
 * shuffle when p is before limit. The Thumb-2 scan does the same steps inline. */
static inline uint32_t fg__fit_visit_at(uint8_t *p, const uint8_t *limit, uint32_t *z)
{
    if (p < limit) {
        const ptrdiff_t left = limit - p;
        uint32_t d;
        uint8_t f;
        *z = fg_fit_xorshift32(*z);
        d = fg__fit_mulhi(*z, (uint32_t)left + 1u); /* j - i, k = nf - i */
        f = p[d];
        p[d] = p[0];
        p[0] = f;
    }
    return p[0];
}

/* a2 * db > b2 * da, exactly (a2, b2 <= 2^60, da, db <= 2^14: products < 2^74). When both a2 and
 * b2 are below 2^50 the products fit uint64; otherwise they are formed as 96-bit hi:lo pairs. */
static inline int fg__fit_gain_gt(uint64_t a2, uint32_t db, uint64_t b2, uint32_t da)
{
    uint64_t al, ah, bl, bh;
    if (((a2 | b2) >> 50) == 0u) {
        return a2 * db > b2 * da;
    }
    al = (a2 & 0xFFFFFFFFu) * db;
    ah = (a2 >> 32) * db + (al >> 32);
    bl = (b2 & 0xFFFFFFFFu) * da;
    bh = (b2 >> 32) * da + (bl >> 32);
    return ah > bh || (ah == bh && (uint32_t)al > (uint32_t)bl);
}

/* floor((2 s + w) / (2 w)) for w >= 1 (round half up; C division truncates toward zero). */
static inline int16_t fg__fit_leaf(int32_t s, int32_t w)
{
    int32_t num = 2 * s + w;
    int32_t den = 2 * w;
    int32_t q = num / den;
    if (num % den != 0 && num < 0) {
        q -= 1;
    }
    return (int16_t)q;
}

/* The rows sorted by (x_f, row) for every feature, once per call: the keys (x_f + 32768) << 8 | row
 * (distinct) by a bottom-up merge sort in e and cy (scratch until the first tree's bootstrap). */
static inline void fg__fit_presort(fg__fit_work_t *wk, const int16_t *X, uint32_t n, uint32_t nf)
{
    uint32_t f, i, run;
    for (f = 0; f < nf; f++) {
        uint32_t *src = wk->e, *dst = (uint32_t *)wk->cy, *t;
        for (i = 0; i < n; i++) {
            const int32_t key = (int32_t)X[i * nf + f] + 32768;
            src[i] = ((uint32_t)key << 8) | i;
        }
        for (run = 1; run < n; run *= 2u) {
            for (i = 0; i < n; i += 2u * run) {
                uint32_t a = i, am = i + run < n ? i + run : n, b = am, bm = i + 2u * run < n ? i + 2u * run : n;
                uint32_t *o = dst + i;
                while (a < am && b < bm) {
                    *o++ = src[a] < src[b] ? src[a++] : src[b++];
                }
                while (a < am) {
                    *o++ = src[a++];
                }
                while (b < bm) {
                    *o++ = src[b++];
                }
            }
            t = src;
            src = dst;
            dst = t;
        }
        for (i = 0; i < n; i++) {
            wk->sorted[f][i] = (uint8_t)src[i];
        }
    }
}

/* One feature's column for fg__fit_gather: the tree's bootstrap counts by row, X + f and the byte
 * stride of X's rows (the Thumb-2 gather reads the fields at these offsets). */
typedef struct {
    const uint32_t *count; /* 0 */
    const int16_t *xf;     /* 4 */
    uint32_t stride;       /* 8: 2 * n_features */
} fg__fit_gather_t;

/* The in-bag rows of srt[0, end) (all rows, sorted by x_f) as order words
 * x_f << 16 | (count mod 256) << 8 | row, in that order; returns how many. */
static inline uint32_t fg__fit_gather_c(uint32_t *o, const uint8_t *srt, const uint8_t *end, const fg__fit_gather_t *g)
{
    const uint32_t *start = o;
    for (; srt < end; srt++) {
        uint32_t r = *srt, c = g->count[r];
        if (c != 0u) {
            *o++ = ((uint32_t)(uint16_t)g->xf[r * (g->stride / 2u)] << 16) | ((c & 0xFFu) << 8) | r;
        }
    }
    {
        const ptrdiff_t n = o - start;
        return (uint32_t)n;
    }
}

/* Stack the naked Thumb-2 loops push themselves (-fstack-usage reports 0 for them; forestgen.target.stack
 * reads them from the code): add them to fg_fit_segment's compiled frame for a static stack analysis. */
#define FG_FIT_GATHER_T2_STACK_BYTES 24u
#define FG_FIT_SCAN_T2_STACK_BYTES 84u
#define FG_FIT_TERMS_T2_STACK_BYTES 40u
#define FG_FIT_SPLIT_T2_STACK_BYTES 36u

#if defined(FG_FIT_SCAN_THUMB2)
/* fg__fit_gather_c by hand (r0 o, r1 srt, r2 end, r3 g). */
__attribute__((naked, noinline)) FG_FIT_CODE static uint32_t fg__fit_gather_t2(FG__FIT_ARG uint32_t *o, FG__FIT_ARG const uint8_t *srt,
                                                                   FG__FIT_ARG const uint8_t *end,
                                                                   FG__FIT_ARG const fg__fit_gather_t *g)
{
    __asm__ volatile(
        "push   {r4-r8, lr}\n\t"
        "ldr    r7, [r3, #0]\n\t"
        "ldr    r8, [r3, #4]\n\t"
        "ldr    lr, [r3, #8]\n\t"
        "mov    r12, r0\n\t"
        "cmp    r1, r2\n\t"
        "bhs    9f\n"
        "1:\n\t"
        "ldrb   r5, [r1], #1\n\t"        /* row */
        "ldr    r4, [r7, r5, lsl #2]\n\t" /* its count */
        "cbz    r4, 2f\n\t"              /* out of the bag */
        "mul    r6, r5, lr\n\t"
        "ldrh   r6, [r8, r6]\n\t"        /* x_f */
        "uxtb   r4, r4\n\t"
        "orr    r4, r5, r4, lsl #8\n\t"
        "orr    r4, r4, r6, lsl #16\n\t"
        "str    r4, [r0], #4\n"
        "2:\n\t"
        "cmp    r1, r2\n\t"
        "blo    1b\n"
        "9:\n\t"
        "sub    r0, r0, r12\n\t"
        "lsrs   r0, r0, #2\n\t"
        "pop    {r4-r8, pc}\n");
}
#define FG__FIT_GATHER fg__fit_gather_t2
#else
#define FG__FIT_GATHER fg__fit_gather_c
#endif

/* Bootstrap counts of one tree, count * y, and the per-feature in-bag orders; returns the
 * number of distinct in-bag rows and the weighted sum of y in *s. */
static FG_FIT_NOINLINE uint32_t fg__fit_bootstrap(fg__fit_work_t *wk, const int16_t *X, const int16_t *y, uint32_t n,
                                         uint32_t nf, uint32_t state, int32_t *s)
{
    uint32_t i, f, m = 0;
    int32_t sum = 0;
    uint32_t *count = wk->e; /* scratch until the first node's search */
    for (i = 0; i < n; i++) {
        count[i] = 0;
    }
    for (i = 0; i < n; i++) {
        state = fg_fit_xorshift32(state);
        count[(uint32_t)(((uint64_t)state * n) >> 32)]++;
    }
    for (i = 0; i < n; i++) {
        wk->cy[i] = (int32_t)count[i] * (int32_t)y[i];
        sum += wk->cy[i];
    }
    for (f = 0; f < nf; f++) {
        fg__fit_gather_t g;
        g.count = count;
        g.xf = X + f;
        g.stride = 2u * nf;
        m = FG__FIT_GATHER(wk->order[0][f], wk->sorted[f], wk->sorted[f] + n, &g);
    }
    *s = sum;
    return m;
}

/* x_f of an order word, sign-extended without implementation-defined conversions. */
static inline int32_t fg__fit_x(uint32_t word)
{
    const uint32_t u = (word >> 16) ^ 0x8000u;
    return (int32_t)u - 32768;
}

/* The bootstrap count of an order word's row. The word keeps it mod 256: a count of 256 means all
 * n = 256 draws hit one row, a one-row tree whose counts are never read (a node of two or more
 * rows has every count <= 255; the root's W and S come from the bootstrap itself). */
static inline uint32_t fg__fit_count(uint32_t word)
{
    return (word >> 8) & 0xFFu;
}

/* A node's split search (the Thumb-2 scan reads the fields at these offsets): the features visit[0, nf)
 * in that order, until at least mf = nf - stop of them are visited and a candidate was found. Feature
 * f's list at the node's first row is fg__fit_list(wk, mask, f) + lo (in bytes: base + f * stride, plus
 * half when bit f of mask is set; found only for the features visited); in each feature the first msl - 1 rows only enter the
 * sums, the candidates are the positions p in [msl - 1, hi - lo - msl) (rows up to p go left; the row
 * after p is still in the node). */
typedef struct {
    uint32_t w;                  /* 0: W of the node */
    const uint32_t *e;           /* 4: the node's terms e[row] */
    const uint32_t *base;        /* 8: wk->order[0][0] + lo */
    uint32_t span;               /* 12: 4 * (hi - lo - msl): bytes from list[f] to its end of candidates */
    uint32_t prefix;             /* 16: msl - 1 */
    uint8_t *visit;              /* 20: the node's visit order (fg__fit_visit_t.at; drawn lazily) */
    uint32_t nf;                 /* 24: features */
    uint32_t stop;               /* 28: nf - mf: once this few are left and a best exists, stop */
    const uint32_t *at;          /* 32: out: the best position (0: none) */
    uint32_t hit;                /* 36: out: its feature */
    uint32_t wl;                 /* 40: out: W_L of the best */
    uint32_t delta;              /* 44: out: delta of the best */
    uint32_t stride;             /* 48: bytes of one wk->order[b][f] */
    uint32_t mask;               /* 52: the node's mask (fg__fit_list) */
    uint32_t half;               /* 56: bytes of one wk->order[b] */
    const fg__fit_work_t *wk;    /* 60: (the C scan) */
    uint32_t lo;                 /* 64: (the C scan) */
    const uint8_t *limit;        /* 68: fg__fit_visit_t.limit */
    uint32_t z;                  /* 72: fg__fit_visit_t.z (the scan advances it) */
} fg__fit_job_t;

/* The candidates of every feature in visit order. e[row] = cy * W - S * count (mod 2^32), so after
 * row p delta = S_L * W - S * W_L, exact although the terms wrap: |S_L * W - S * W_L| < 2^30
 * (docs/fit-q.md, "No overflow"). A candidate (x differs from the next row's) replaces the best only
 * if its gain is strictly greater (the first candidate of the visit order wins ties). */
static inline void fg__fit_scan_c(fg__fit_job_t *job)
{
    const uint32_t w = job->w, *e = job->e;
    uint32_t i, k, bd = 1;
    uint64_t b2 = 0; /* a split must have delta != 0 (reduce the impurity) */
    job->at = NULL;
    job->hit = 0;
    job->wl = 0;
    job->delta = 0;
    for (i = 0; i < job->nf; i++) {
        const uint32_t f = fg__fit_visit_at(job->visit + i, job->limit, &job->z);
        const uint32_t *o = fg__fit_list(job->wk, job->mask, f) + job->lo, *end = o + job->span / 4u;
        uint32_t wl = 0, delta = 0;
        for (k = 0; k < job->prefix; k++, o++) {
            wl += fg__fit_count(*o);
            delta += e[*o & 0xFFu];
        }
        for (; o < end; o++) {
            uint32_t word = o[0];
            wl += fg__fit_count(word);
            delta += e[word & 0xFFu];
            if (((word ^ o[1]) >> 16) != 0u) { /* x differs from the next row's */
                uint32_t mag = (delta & 0x80000000u) != 0u ? 0u - delta : delta;
                uint64_t a2 = (uint64_t)mag * mag;
                uint32_t d = wl * (w - wl);
                if (fg__fit_gain_gt(a2, bd, b2, d) != 0) {
                    b2 = a2;
                    bd = d;
                    job->at = o;
                    job->hit = f;
                    job->wl = wl;
                    job->delta = delta;
                }
            }
        }
        if (job->nf - 1u - i <= job->stop && job->at != NULL) {
            break; /* mf features visited and a split found */
        }
    }
}

#if defined(FG_FIT_SCAN_THUMB2)
typedef char fg__fit_job_layout[(sizeof(void *) == 4u && offsetof(fg__fit_job_t, delta) == 44u &&
                                  offsetof(fg__fit_job_t, z) == 72u) ? 1 : -1];
/* One position of the scan (r9 = the word at p, r0 = p + 1): the running sums, then the pre-test.
 * The inner loop is this body twice (an end check between). */
#define FG__FIT_SCAN_STEP \
    "uxtb   r11, r9\n\t" \
    "uxtab  r4, r4, r9, ror #8\n\t"  /* wl += count */ \
    "ldr    r11, [r2, r11, lsl #2]\n\t" \
    "ldr    r9, [r0], #4\n\t"        /* the next word (at most the node's last row) */ \
    "add    r5, r5, r11\n\t"         /* delta += e[row] */ \
    "smull  r10, r11, r5, r5\n\t"    /* a2 = delta^2 = A * 2^32 + a (r11:r10) */ \
    "sub    r12, r3, r4\n\t" \
    "mul    r12, r12, r4\n\t"        /* d = wl * (w - wl) */ \
    "orrs   lr, r11, r7\n\t" \
    "beq    10f\n\t"                 /* both squares below 2^32: 64-bit products */ \
    "add    lr, r11, #1\n\t"         /* exact pre-test: a2 * bd < (A + 1) * bd * 2^32 and */ \
    "umull  r10, r11, lr, r8\n\t"    /* b2 * d >= B * d * 2^32 (b2 = B * 2^32 + b), so */ \
    "umull  lr, r12, r7, r12\n\t"    /* B * d >= (A + 1) * bd means not better */ \
    "cmp    lr, r10\n\t" \
    "sbcs   r12, r12, r11\n\t" \
    "blo    6f\n"                    /* maybe better: the exact comparison */
/* fg__fit_scan_c by hand for ARMv7-M (Cortex-M3/M4/M7): every value of the inner loop in a register.
 * The same result: delta^2 by SMULL (= |delta|^2); both squares below 2^32: the 64-bit cross products;
 * else an exact pre-test on the high words (below), and the candidates it passes get the 64-bit cross
 * products when both squares are below 2^50, else the 96-bit hi:lo comparison of fg__fit_gain_gt.
 * The inner loop does not compare x with the next row's: only a candidate that beats the best checks
 * it (an equal x is no candidate: it is skipped there, the same result). Build with -DFG_FIT_PORTABLE
 * for the C loop (both are checked word for word against fit_segment_q in tests/fixed/test_fit_q.py).
 * r0 p, r1 end, r2 e, r3 w, r4 wl, r5 delta, r6:r7 best D^2, r8 best W_L * W_R;
 * [sp] at, [sp+4] hit, [sp+8] feature, [sp+12] features left, [sp+16] job, [sp+20] next visit entry,
 * [sp+24] wl and [sp+28] delta of the best. */
__attribute__((naked, noinline)) FG_FIT_CODE static void fg__fit_scan_t2(FG__FIT_ARG fg__fit_job_t *job)
{
    __asm__ volatile(
        "push   {r4-r11, lr}\n\t"
        "sub    sp, sp, #32\n\t"
        "movs   r4, #0\n\t"
        "str    r4, [sp]\n\t"
        "str    r4, [sp, #4]\n\t"
        "str    r4, [sp, #24]\n\t"
        "str    r4, [sp, #28]\n\t"
        "str    r0, [sp, #16]\n\t"
        "ldr    r3, [r0, #0]\n\t"
        "ldr    r2, [r0, #4]\n\t"
        "ldr    r9, [r0, #24]\n\t"
        "str    r9, [sp, #12]\n\t"
        "ldr    r9, [r0, #20]\n\t"
        "str    r9, [sp, #20]\n\t"
        "movs   r6, #0\n\t"              /* best D^2 = 0, W_L * W_R = 1: a split needs delta != 0 */
        "movs   r7, #0\n\t"
        "mov    r8, #1\n"
        "ldr    r9, [r0, #28]\n"         /* stop (kept in r9 at 0) */
        "0:\n\t"                         /* the next feature */
        "ldr    r11, [sp, #12]\n\t"
        "subs   r11, r11, #1\n\t"
        "blo    9f\n\t"
        "str    r11, [sp, #12]\n\t"
        "ldr    r10, [sp, #16]\n\t"
        "ldr    r12, [sp, #20]\n\t"
        "cmp    r9, #0\n\t"
        "bne    13f\n"                   /* stop != 0: mf < nf, a shuffle: draw this position */
        "12:\n\t"
        "ldrb   r11, [r12], #1\n\t"     /* f = *visit++ */
        "str    r12, [sp, #20]\n\t"
        "str    r11, [sp, #8]\n\t"
        "ldr    r12, [r10, #48]\n\t"
        "ldr    r0, [r10, #8]\n\t"
        "mla    r0, r11, r12, r0\n\t"    /* base + f * stride */
        "ldr    r12, [r10, #52]\n\t"
        "lsr    r12, r12, r11\n\t"
        "lsls   r12, r12, #31\n\t"      /* bit f of the mask */
        "itt    ne\n\t"
        "ldrne  r12, [r10, #56]\n\t"
        "addne  r0, r0, r12\n\t"        /* the other buffer */
        "ldr    r1, [r10, #12]\n\t"
        "ldr    lr, [r10, #16]\n\t"
        "add    r1, r0, r1\n\t"          /* end */
        "movs   r4, #0\n\t"
        "movs   r5, #0\n\t"
        "cmp    lr, #0\n\t"
        "beq    2f\n"
        "8:\n\t"                         /* the msl - 1 rows that must go left */
        "ldr    r9, [r0], #4\n\t"
        "uxtb   r11, r9\n\t"
        "ldr    r11, [r2, r11, lsl #2]\n\t"
        "uxtab  r4, r4, r9, ror #8\n\t"
        "add    r5, r5, r11\n\t"
        "subs   lr, lr, #1\n\t"
        "bne    8b\n\t"
        "2:\n\t"
        "ldr    r9, [r0], #4\n\t"        /* the first candidate's word; r0 -> the next row */
        ".p2align 2\n"
        "1:\n\t"                         /* r9 = the word at p, r0 = p + 1 */
        FG__FIT_SCAN_STEP
        "cmp    r0, r1\n\t"              /* (unrolled twice: the same body for the next position) */
        "bhi    7f\n\t"
        FG__FIT_SCAN_STEP
        "3:\n\t"
        "cmp    r0, r1\n\t"
        "bls    1b\n"
        "7:\n\t"                         /* stop once mf features are visited and a best exists */
        "ldr    r10, [sp, #16]\n\t"
        "ldr    r9, [r10, #28]\n\t"
        "ldr    r11, [sp, #12]\n\t"
        "cmp    r11, r9\n\t"
        "bhi    0b\n\t"
        "ldr    r11, [sp]\n\t"
        "cmp    r11, #0\n\t"
        "beq    0b\n"
        "9:\n\t"
        "ldr    r0, [sp, #16]\n\t"
        "ldr    r1, [sp]\n\t"
        "str    r1, [r0, #32]\n\t"
        "ldr    r1, [sp, #4]\n\t"
        "str    r1, [r0, #36]\n\t"
        "ldr    r1, [sp, #24]\n\t"
        "str    r1, [r0, #40]\n\t"
        "ldr    r1, [sp, #28]\n\t"
        "str    r1, [r0, #44]\n\t"
        "add    sp, sp, #32\n\t"
        "pop    {r4-r11, pc}\n"
        ".p2align 2\n"
        "10:\n\t"                        /* Q = b2 * d, P = a2 * bd in 64 bits (both squares < 2^32) */
        "umull  lr, r11, r6, r12\n\t"
        "umull  r10, r12, r10, r8\n\t"
        "cmp    lr, r10\n\t"
        "sbcs   r11, r11, r12\n\t"
        "blo    4f\n\t"                  /* Q < P: a better candidate */
        "cmp    r0, r1\n\t"
        "bls    1b\n\t"
        "b      7b\n"
        ".p2align 2\n"
        "4:\n\t"                         /* better, if x differs from the next row's (else no candidate) */
        "ldr    r9, [r0, #-4]\n\t"       /* the next word (again: the slow paths use r9) */
        "ldr    r10, [r0, #-8]\n\t"
        "eor    r10, r10, r9\n\t"
        "cmp    r10, #0x10000\n\t"
        "blo    3b\n\t"
        "smull  r6, r7, r5, r5\n\t"      /* the best = this candidate (recomputed: its registers are gone) */
        "sub    r8, r3, r4\n\t"
        "mul    r8, r8, r4\n\t"
        "sub    r10, r0, #8\n\t"
        "str    r10, [sp]\n\t"
        "ldr    r10, [sp, #8]\n\t"
        "str    r10, [sp, #4]\n\t"
        "str    r4, [sp, #24]\n\t"
        "str    r5, [sp, #28]\n\t"
        "b      3b\n"
        ".p2align 2\n"
        "11:\n\t"                        /* not better (from the slow paths): the next word again */
        "ldr    r9, [r0, #-4]\n\t"
        "b      3b\n"
        ".p2align 2\n"
        "6:\n\t"
        "smull  r9, r10, r5, r5\n\t"     /* a2 and d again (r9: scratch here) */
        "sub    r11, r3, r4\n\t"
        "mul    r11, r11, r4\n\t"
        "orr    r12, r10, r7\n\t"
        "cmp    r12, #0x40000\n\t"
        "bhs    5f\n\t"                  /* a square >= 2^50: 96-bit products */
        "umull  r12, lr, r6, r11\n\t"
        "mla    lr, r7, r11, lr\n\t"     /* Q = b2 * d (lr:r12) */
        "umull  r9, r11, r9, r8\n\t"
        "mla    r11, r10, r8, r11\n\t"   /* P = a2 * bd (r11:r9) */
        "cmp    r12, r9\n\t"
        "sbcs   lr, lr, r11\n\t"
        "blo    4b\n\t"                  /* Q < P: a better candidate */
        "b      11b\n"
        ".p2align 2\n"
        "5:\n\t"                         /* P = a2 * bd, Q = b2 * d as (64-bit hi) : (32-bit lo) */
        "push   {r0-r3}\n\t"
        "umull  r0, r1, r9, r8\n\t"
        "umull  r2, r3, r10, r8\n\t"
        "adds   r2, r2, r1\n\t"
        "adc    r3, r3, #0\n\t"          /* P = r3:r2:r0 */
        "umull  r12, lr, r6, r11\n\t"
        "umull  r1, r9, r7, r11\n\t"
        "adds   r1, r1, lr\n\t"
        "adc    r9, r9, #0\n\t"          /* Q = r9:r1:r12 */
        "cmp    r12, r0\n\t"
        "sbcs   r1, r1, r2\n\t"
        "sbcs   r9, r9, r3\n\t"
        "pop    {r0-r3}\n\t"             /* (flags kept) */
        "blo    4b\n\t"
        "b      11b\n"
        ".p2align 2\n"
        "13:\n\t"                        /* step i of the shuffle (fg__fit_visit_at), k = nf - i = r11 + 1; */
        "ldr    r5, [r10, #72]\n\t"      /* at the last position k = 1: no swap (z is not read after) */
        "eor    r5, r5, r5, lsl #13\n\t"
        "eor    r5, r5, r5, lsr #17\n\t"
        "eor    r5, r5, r5, lsl #5\n\t"
        "str    r5, [r10, #72]\n\t"
        "adds   r4, r11, #1\n\t"
        "umull  r0, r4, r5, r4\n\t"      /* j - i */
        "ldrb   r0, [r12]\n\t"
        "ldrb   r5, [r12, r4]\n\t"
        "strb   r0, [r12, r4]\n\t"
        "strb   r5, [r12]\n\t"
        "b      12b\n");
}
#undef FG__FIT_SCAN_STEP
#define FG__FIT_SCAN fg__fit_scan_t2
#else
#define FG__FIT_SCAN fg__fit_scan_c
#endif

/* The node word of a leaf of weight w, sum s (fg__fit_leaf), widening [*lo, *hi] to its value. */
static inline uint32_t fg__fit_leaf_word(int32_t s, int32_t w, int16_t *lo, int16_t *hi)
{
    const int16_t v = fg__fit_leaf(s, w);
    *lo = v < *lo ? v : *lo;
    *hi = v > *hi ? v : *hi;
    return FG_NODE_WORD(0u, 0u, (uint16_t)v);
}

/* The search of a node of two rows a, b (msl = 1): on every feature whose x differs, the one
 * candidate puts one row left, with delta = +-c_a * c_b * (y_a - y_b) and D = c_a * c_b either way,
 * so all such candidates tie and the first feature of the visit order whose x differs wins (no
 * candidate if y_a = y_b: delta = 0; the search visits features until it has found one, so mf does
 * not matter). The same result as fg__fit_search, without the scan. o: the node's two order words in
 * any list (the parent's split feature's: the only one kept when the parent moved no list); the x
 * values come from X. Returns the feature (nf: none) and the lower and upper x, the left row's count
 * and count * y. */
static inline uint32_t fg__fit_pair(const fg__fit_work_t *wk, const int16_t *X, const int16_t *y, uint32_t nf,
                                    const uint32_t *o, fg__fit_visit_t *visit, int32_t *lower, int32_t *upper,
                                    int32_t *wl, int32_t *sl)
{
    uint32_t i;
    const uint32_t a = o[0] & 0xFFu, b = o[1] & 0xFFu;
    if (y[a] == y[b]) {
        return nf;
    }
    for (i = 0; i < nf; i++) {
        const uint32_t f = fg__fit_visit_at(visit->at + i, visit->limit, &visit->z);
        const int32_t xa = X[a * nf + f], xb = X[b * nf + f];
        if (xa != xb) {
            const uint32_t first = xa < xb ? o[0] : o[1]; /* the left row */
            *lower = xa < xb ? xa : xb;
            *upper = xa < xb ? xb : xa;
            *wl = (int32_t)fg__fit_count(first);
            *sl = wk->cy[first & 0xFFu];
            return f;
        }
    }
    return nf;
}

/* int32 of a uint32 bit pattern (two's complement), without implementation-defined conversions. */
static inline int32_t fg__fit_s32(uint32_t u)
{
    const uint32_t nu = ~u;
    return u < 0x80000000u ? (int32_t)u : -(int32_t)nu - 1;
}

/* The best split of the node [lo, hi) (weight w, sum s; wk->e holds its rows' terms; mask names its
 * lists' buffers): the features visit[0, nf) in that order, at least mf of them and then until a
 * candidate is found. Returns the feature (nf: none), in *at the position of the left child's last row
 * in the feature's list, and the left child's weight and sum in *wl, *sl (S_L = (delta + S * W_L) / W,
 * exact: |S_L * W| < 2^31). */
static inline uint32_t fg__fit_search(const fg__fit_work_t *wk, uint32_t nf, uint32_t lo, uint32_t hi, uint32_t msl,
                                      const fg__fit_visit_t *visit, uint32_t mf, uint32_t mask, int32_t w, int32_t s,
                                      uint32_t *at, int32_t *wl, int32_t *sl)
{
    fg__fit_job_t job;
    job.w = (uint32_t)w;
    job.e = wk->e;
    job.base = wk->order[0][0] + lo;
    job.stride = (uint32_t)sizeof(wk->order[0][0]);
    job.mask = mask;
    job.half = (uint32_t)sizeof(wk->order[0]);
    job.wk = wk;
    job.lo = lo;
    job.span = 4u * (hi - lo - msl);
    job.prefix = msl - 1u;
    job.visit = visit->at;
    job.limit = visit->limit;
    job.z = visit->z;
    job.nf = nf;
    job.stop = nf - mf;
    FG__FIT_SCAN(&job);
    if (job.at == NULL) {
        return nf;
    }
    {
        const ptrdiff_t k = job.at - fg__fit_list(wk, mask, job.hit);
        *at = (uint32_t)k;
    }
    *wl = (int32_t)job.wl;
    *sl = fg__fit_s32(job.delta + (uint32_t)s * job.wl) / w;
    return job.hit;
}

/* What fg__fit_terms writes for the rows of the two children of a node (the Thumb-2 loop reads the
 * fields at these offsets): e[row] = cy * w - s * count (mod 2^32) with the child's w and s, and
 * left[row] = 1 in the left child, 0 in the right. */
typedef struct {
    const int32_t *cy; /* 0: count * y of each row */
    uint32_t *e;       /* 4: out */
    uint8_t *left;     /* 8: out */
    uint32_t wl, sl;   /* 12, 16: the left child's weight and sum (mod 2^32) */
    uint32_t wr, sr;   /* 20, 24: the right child's */
} fg__fit_terms_t;

/* The terms and marks of the left child's rows o[0, nl) and the right child's o[nl, nl + nr). */
static inline void fg__fit_terms_c(const uint32_t *o, uint32_t nl, const fg__fit_terms_t *t, uint32_t nr)
{
    const uint32_t *end = o + nl;
    for (; o < end; o++) {
        uint32_t word = *o, r = word & 0xFFu;
        t->left[r] = 1u;
        t->e[r] = (uint32_t)t->cy[r] * t->wl - t->sl * fg__fit_count(word);
    }
    end = o + nr;
    for (; o < end; o++) {
        uint32_t word = *o, r = word & 0xFFu;
        t->left[r] = 0u;
        t->e[r] = (uint32_t)t->cy[r] * t->wr - t->sr * fg__fit_count(word);
    }
}

#if defined(FG_FIT_SCAN_THUMB2)
typedef char fg__fit_terms_layout[(sizeof(void *) == 4u && offsetof(fg__fit_terms_t, sr) == 24u) ? 1 : -1];
/* fg__fit_terms_c by hand (r0 o, r1 nl, r2 t, r3 nr; two rows per step, the left rows then the right). */
__attribute__((naked, noinline)) FG_FIT_CODE static void fg__fit_terms_t2(FG__FIT_ARG const uint32_t *o, FG__FIT_ARG uint32_t nl,
                                                              FG__FIT_ARG const fg__fit_terms_t *t, FG__FIT_ARG uint32_t nr)
{
    __asm__ volatile(
        "push   {r2, r4-r11, lr}\n\t"
        "ldm    r2, {r4-r8}\n\t"         /* cy, e, left, wl, sl */
        "movs   r9, #1\n\t"              /* side */
        "add    lr, r0, r1, lsl #2\n\t"
        "mov    r1, r3\n"
        "0:\n\t"
        "sub    lr, lr, #4\n\t"
        "b      5f\n"
        "1:\n\t"
        "ldr    r2, [r0], #4\n\t"
        "ldr    r3, [r0], #4\n\t"
        "uxtb   r10, r2\n\t"
        "uxtb   r11, r3\n\t"
        "ldr    r12, [r4, r10, lsl #2]\n\t"
        "strb   r9, [r6, r10]\n\t"
        "ubfx   r2, r2, #8, #8\n\t"
        "mul    r12, r12, r7\n\t"
        "mls    r12, r8, r2, r12\n\t"
        "str    r12, [r5, r10, lsl #2]\n\t"
        "ldr    r12, [r4, r11, lsl #2]\n\t"
        "strb   r9, [r6, r11]\n\t"
        "ubfx   r3, r3, #8, #8\n\t"
        "mul    r12, r12, r7\n\t"
        "mls    r12, r8, r3, r12\n\t"
        "str    r12, [r5, r11, lsl #2]\n"
        "5:\n\t"
        "cmp    r0, lr\n\t"
        "blo    1b\n\t"
        "bne    8f\n\t"                  /* r0 == end - 4: the last row of an odd count */
        "ldr    r2, [r0], #4\n\t"
        "uxtb   r10, r2\n\t"
        "ldr    r12, [r4, r10, lsl #2]\n\t"
        "strb   r9, [r6, r10]\n\t"
        "ubfx   r2, r2, #8, #8\n\t"
        "mul    r12, r12, r7\n\t"
        "mls    r12, r8, r2, r12\n\t"
        "str    r12, [r5, r10, lsl #2]\n"
        "8:\n\t"
        "cmp    r9, #0\n\t"
        "beq    9f\n\t"
        "movs   r9, #0\n\t"              /* the right child's rows */
        "ldr    r2, [sp]\n\t"
        "ldrd   r7, r8, [r2, #20]\n\t"
        "add    lr, r0, r1, lsl #2\n\t"
        "b      0b\n"
        "9:\n\t"
        "pop    {r2, r4-r11, pc}\n");
}
#define FG__FIT_TERMS fg__fit_terms_t2
#else
#define FG__FIT_TERMS fg__fit_terms_c
#endif

/* The terms and marks of the children [0, nl) (weight wl, sum sl) and [nl, m) (the rest of w, s) of
 * the node o[0, m) (fg__fit_terms_t; nl = 0: the node's own terms). */
static inline void fg__fit_terms(fg__fit_work_t *wk, const uint32_t *o, uint32_t nl, uint32_t m, int32_t w, int32_t s,
                                 int32_t wl, int32_t sl)
{
    fg__fit_terms_t t;
    t.cy = wk->cy;
    t.e = wk->e;
    t.left = wk->left;
    t.wl = (uint32_t)wl;
    t.sl = (uint32_t)sl;
    {
        const int32_t wr = w - wl, sr = s - sl;
        t.wr = (uint32_t)wr;
        t.sr = (uint32_t)sr;
    }
    FG__FIT_TERMS(o, nl, &t, m - nl);
}

/* Stable partition of one feature's src[0, m) by left[row] into the other buffer: the left rows
 * to dl, the right rows to dr (= dl + the left child's row count). */
static inline void fg__fit_split_c(const uint32_t *src, uint32_t m, const uint8_t *left, uint32_t *dl, uint32_t *dr)
{
    const uint32_t *end = src + m;
    for (; src < end; src++) {
        uint32_t word = *src;
        if (left[word & 0xFFu] != 0u) {
            *dl++ = word;
        } else {
            *dr++ = word;
        }
    }
}

#if defined(FG_FIT_SCAN_THUMB2)
/* fg__fit_split_c by hand (r0 src, r1 m, r2 left, r3 dl, [sp] dr; four rows per step, the flags in low
 * registers so that each compare is 16-bit and its IT folds). */
__attribute__((naked, noinline)) FG_FIT_CODE static void fg__fit_split_t2(FG__FIT_ARG const uint32_t *src, FG__FIT_ARG uint32_t m,
                                                              FG__FIT_ARG const uint8_t *left, FG__FIT_ARG uint32_t *dl,
                                                              FG__FIT_ARG uint32_t *dr)
{
    __asm__ volatile(
        "push   {r4-r11, lr}\n\t"
        "ldr    r4, [sp, #36]\n\t"       /* dr */
        "add    lr, r0, r1, lsl #2\n\t"  /* end */
        "sub    r12, lr, #12\n\t"        /* four rows left while r0 < end - 12 */
        "b      5f\n"
        "1:\n\t"
        "ldm    r0!, {r8-r11}\n\t"
        "uxtb   r1, r8\n\t"
        "uxtb   r5, r9\n\t"
        "uxtb   r6, r10\n\t"
        "uxtb   r7, r11\n\t"
        "ldrb   r1, [r2, r1]\n\t"
        "ldrb   r5, [r2, r5]\n\t"
        "ldrb   r6, [r2, r6]\n\t"
        "ldrb   r7, [r2, r7]\n\t"
        "cmp    r1, #0\n\t"
        "ite    ne\n\t"
        "strne  r8, [r3], #4\n\t"
        "streq  r8, [r4], #4\n\t"
        "cmp    r5, #0\n\t"
        "ite    ne\n\t"
        "strne  r9, [r3], #4\n\t"
        "streq  r9, [r4], #4\n\t"
        "cmp    r6, #0\n\t"
        "ite    ne\n\t"
        "strne  r10, [r3], #4\n\t"
        "streq  r10, [r4], #4\n\t"
        "cmp    r7, #0\n\t"
        "ite    ne\n\t"
        "strne  r11, [r3], #4\n\t"
        "streq  r11, [r4], #4\n"
        "5:\n\t"
        "cmp    r0, r12\n\t"
        "blo    1b\n\t"
        "b      6f\n"
        "2:\n\t"                         /* the last 0..3 rows one at a time */
        "ldr    r6, [r0], #4\n\t"
        "uxtb   r7, r6\n\t"
        "ldrb   r7, [r2, r7]\n\t"
        "cmp    r7, #0\n\t"
        "ite    ne\n\t"
        "strne  r6, [r3], #4\n\t"
        "streq  r6, [r4], #4\n"
        "6:\n\t"
        "cmp    r0, lr\n\t"
        "blo    2b\n\t"
        "pop    {r4-r11, pc}\n");
}
#define FG__FIT_SPLIT fg__fit_split_t2
#else
#define FG__FIT_SPLIT fg__fit_split_c
#endif

/* Stable partition of every feature's list [lo, hi) into the rows of the left child (the first
 * mid - lo rows of feature fb's list, which is sorted by feature fb), then the right, and the terms e
 * of both children (weights and sums wl, sl and w - wl, s - sl; the rows of the two children are
 * disjoint, so the right child's terms survive the left subtree). Each list but fb's goes from the
 * buffer `mask` names into the other one at the same [lo, hi) (the left subtree only writes inside
 * [lo, mid) of either buffer, so the right child's lists survive it); returns the children's mask
 * (fb's bit kept). Called only when a child will be searched (a leaf needs only its sums). */
static inline uint32_t fg__fit_partition(fg__fit_work_t *wk, uint32_t nf, uint32_t lo, uint32_t mid,
                                                  uint32_t hi, uint32_t fb, uint32_t mask, int32_t w, int32_t s,
                                                  int32_t wl, int32_t sl)
{
    uint32_t f;
    const uint32_t *ob = fg__fit_list(wk, mask, fb) + lo;
    fg__fit_terms(wk, ob, mid - lo, hi - lo, w, s, wl, sl);
    for (f = 0; f < nf; f++) {
        if (f != fb) {
            const uint32_t b = (mask >> f) & 1u;
            uint32_t *dst = wk->order[b ^ 1u][f] + lo;
            FG__FIT_SPLIT(wk->order[b][f] + lo, hi - lo, wk->left, dst, dst + (mid - lo));
        }
    }
    return mask ^ (((1u << nf) - 1u) & ~(1u << fb));
}

/* Fit cfg->n_trees trees on (X, y) into nodes[0..nodes_cap) (pre-order node words, trees one
 * after the other) and roots[0..n_trees). Returns FG_OK, FG_ERR_NULL, FG_ERR_LENGTH (n outside
 * 1..FG_FIT_MAX_ROWS), FG_ERR_FEATURE (n_features), FG_ERR_WEIGHT (n_trees == 0), FG_ERR_DEPTH
 * (max_depth), FG_ERR_STATE (unknown threshold_rule) or FG_ERR_BUDGET
 * (nodes_cap too small; FG_FIT_NODES_BOUND always suffices). `out` may be NULL. */
FG_FIT_ENTRY fg_status_t fg_fit_segment(const int16_t *X, const int16_t *y, uint16_t n, const fg_fit_config_t *cfg,
                                        uint32_t seed, uint32_t *nodes, uint32_t nodes_cap, uint32_t *roots,
                                        fg_fit_stats_t *out)
{
    static FG_FIT_WORK fg__fit_work_t wk;
    static const int16_t *sorted_x;    /* the rows wk.sorted was sorted for (keep_sort) */
    static uint32_t sorted_shape;      /* their n | n_features << 16 */
    fg__fit_pending_t stack[FG_FIT_MAX_DEPTH + 1u];
    uint8_t cyc[2u * FG_FIT_MAX_FEATURES]; /* 0..nf-1 twice: the visit order from any rotation */
    uint32_t nf, t, pos = 0, deepest = 0, msl, split_min;
    int16_t leaf_min = INT16_MAX, leaf_max = INT16_MIN;
    if (X == NULL || y == NULL || cfg == NULL || nodes == NULL || roots == NULL) {
        return FG_ERR_NULL;
    }
    nf = cfg->n_features;
    if (n < 1u || n > FG_FIT_MAX_ROWS) {
        return FG_ERR_LENGTH;
    }
    if (nf < 1u || nf > FG_FIT_MAX_FEATURES) {
        return FG_ERR_FEATURE;
    }
    if (cfg->n_trees == 0u) {
        return FG_ERR_WEIGHT;
    }
    if (cfg->max_depth > FG_FIT_MAX_DEPTH) {
        return FG_ERR_DEPTH;
    }
    if (cfg->threshold_rule > FG_FIT_THRESHOLD_MID) {
        return FG_ERR_STATE;
    }
    msl = cfg->min_samples_leaf > 0u ? cfg->min_samples_leaf : 1u;
    split_min = cfg->min_samples_split > 2u ? cfg->min_samples_split : 2u;
    if (split_min < 2u * msl) {
        split_min = 2u * msl;
    }
    if (cfg->keep_sort == 0u || sorted_x != X || sorted_shape != (n | (nf << 16))) {
        fg__fit_presort(&wk, X, n, nf);
        sorted_x = X;
        sorted_shape = n | (nf << 16);
    }
    for (t = 0; t < 2u * nf; t++) {
        cyc[t] = (uint8_t)(t < nf ? t : t - nf);
    }
    for (t = 0; t < cfg->n_trees; t++) {
        uint32_t sp = 0, lo = 0, hi, depth = 0, parent = UINT32_MAX, heap = 1, mask = 0, pfb = 0;
        uint32_t state = fg_fit_tree_seed(seed, cfg->first_tree + t); /* tree first_tree + t of the stream */
        int32_t w = (int32_t)n, s;
        hi = fg__fit_bootstrap(&wk, X, y, n, nf, state, &s);
        fg__fit_terms(&wk, wk.order[0][0], 0u, hi, w, s, 0, 0);
        roots[t] = pos;
        for (;;) {
            uint32_t idx = pos, fb = nf, at = 0;
            int32_t wl = 0, sl = 0, lower = 0, upper = 0;
            if (idx >= nodes_cap) {
                return FG_ERR_BUDGET;
            }
            pos++;
            if (parent != UINT32_MAX) {
                nodes[parent] |= (idx - parent) << FG_NODE_R_SHIFT;
            }
            if (depth < cfg->max_depth && hi - lo >= split_min) {
                uint32_t buf[FG__FIT_VISIT_WORDS];
                fg__fit_visit_t visit;
                const uint32_t mf = fg__fit_visit_begin(&visit, state, heap, nf, cfg->max_features, cyc, buf);
                if (hi - lo == 2u) { /* a third of the searched nodes */
                    fb = fg__fit_pair(&wk, X, y, nf, fg__fit_list(&wk, mask, pfb) + lo, &visit, &lower, &upper, &wl, &sl);
                    at = lo;
                } else {
                    fb = fg__fit_search(&wk, nf, lo, hi, msl, &visit, mf, mask, w, s, &at, &wl, &sl);
                    if (fb != nf) {
                        const uint32_t *ob = fg__fit_list(&wk, mask, fb);
                        lower = fg__fit_x(ob[at]);
                        upper = fg__fit_x(ob[at + 1u]);
                    }
                }
            }
            if (fb != nf) {
                uint32_t mid = at + 1u;
                /* upper > lower: floor((lower + upper) / 2) = lower + (upper - lower) / 2, no negative shift */
                const int32_t gap = upper - lower;
                const uint32_t half = (uint32_t)gap >> 1;
                int16_t thr = (int16_t)(cfg->threshold_rule == FG_FIT_THRESHOLD_MID ? lower + (int32_t)half : lower);
                nodes[idx] = FG_NODE_WORD(0u, fb, (uint16_t)thr);
                /* a child is searched iff it is below max_depth and has split_min rows; one of two rows
                 * (fg__fit_pair) needs only the list of fb, which stays where it is */
                if (depth + 1u < cfg->max_depth && ((mid - lo >= split_min && mid - lo > 2u) ||
                                                   (hi - mid >= split_min && hi - mid > 2u))) {
                    mask = fg__fit_partition(&wk, nf, lo, mid, hi, fb, mask, w, s, wl, sl);
                }
                if (depth + 1u >= cfg->max_depth || mid - lo < split_min) {
                    /* the left child is a leaf: written here (idx + 1); the right child is next
                     * (idx + 2), without a pending entry */
                    if (pos >= nodes_cap) {
                        return FG_ERR_BUDGET;
                    }
                    nodes[pos++] = fg__fit_leaf_word(sl, wl, &leaf_min, &leaf_max);
                    depth++;
                    deepest = depth > deepest ? depth : deepest;
                    if (depth >= cfg->max_depth || hi - mid < split_min) { /* and the right child too */
                        if (pos >= nodes_cap) {
                            return FG_ERR_BUDGET;
                        }
                        nodes[idx] |= (uint32_t)2u << FG_NODE_R_SHIFT;
                        nodes[pos++] = fg__fit_leaf_word(s - sl, w - wl, &leaf_min, &leaf_max);
                        goto pop;
                    }
                    lo = mid;
                    heap = 2u * heap + 1u;
                    pfb = fb;
                    w -= wl;
                    s -= sl;
                    parent = idx;
                    continue;
                }
                stack[sp].lo = (uint16_t)mid;
                stack[sp].mask = (uint16_t)mask;
                stack[sp].hi = (uint16_t)hi;
                stack[sp].depth = (uint8_t)(depth + 1u);
                stack[sp].pfb = (uint8_t)fb;
                stack[sp].parent = idx;
                stack[sp].heap = 2u * heap + 1u;
                stack[sp].w = w - wl;
                stack[sp].s = s - sl;
                sp++;
                hi = mid;
                depth++;
                heap = 2u * heap;
                pfb = fb;
                w = wl;
                s = sl;
                parent = UINT32_MAX; /* the left child is idx + 1 */
                continue;
            }
            nodes[idx] = fg__fit_leaf_word(s, w, &leaf_min, &leaf_max);
            deepest = depth > deepest ? depth : deepest;
        pop:
            if (sp == 0u) {
                break;
            }
            sp--;
            lo = stack[sp].lo;
            hi = stack[sp].hi;
            mask = stack[sp].mask;
            depth = stack[sp].depth;
            pfb = stack[sp].pfb;
            parent = stack[sp].parent;
            heap = stack[sp].heap;
            w = stack[sp].w;
            s = stack[sp].s;
        }
    }
    if (out != NULL) {
        out->n_nodes = pos;
        out->n_leaves = (pos + cfg->n_trees) / 2u; /* a tree of L leaves has 2 L - 1 nodes */
        out->depth = (uint16_t)deepest;
        out->leaf_min = leaf_min;
        out->leaf_max = leaf_max;
        out->reserved = 0;
    }
    return FG_OK;
}

#endif /* FG_FIT_H */
