/*
 * fg_fit.h - the integer update fitter (C99, header-only, integer only, no malloc, no recursion).
 *
 * Fits one update segment (a bootstrap forest of regression trees) on one gait cycle, on the
 * device, and writes it as pre-order node words (docs/architecture.md). The algorithm is specified
 * in docs/fit-q.md; forestgen.fit_segment_q (forestgen/fit_q.py) is the Python reference and
 * produces the same node words for every input.
 *
 *   X  int16, row-major n x n_features, in the model's input Q formats
 *   y  int16, n targets in the model's leaf Q format
 *   n  1..FG_FIT_MAX_ROWS (<= 256) rows; n_features 1..FG_FIT_MAX_FEATURES (<= 16)
 *
 * PRNG: xorshift32 per tree, state_t = fmix32(seed + 0x9E3779B9 * (t + 1)) (0 -> 0x6D2B79F5);
 * bootstrap: n draws row = (state * n) >> 32. Split: maximise G = D^2 / (W_L * W_R) with
 * D = S_L * W - S * W_L (exactly the weighted variance reduction times W), compared by
 * cross-multiplication in 96 bits; threshold = the lower of two adjacent distinct values (or,
 * with threshold_rule = FG_FIT_THRESHOLD_MID, floor of their mean); ties go to the feature
 * visited first (from a per-node pseudo-random start feature, cyclic), then the lowest threshold. Leaf = floor((2 S + W) / (2 W)).
 *
 * Work buffers are static (one set per translation unit): fg_fit_segment is not reentrant.
 * RAM: 5 * FG_FIT_MAX_FEATURES * FG_FIT_MAX_ROWS + 12 * FG_FIT_MAX_ROWS bytes (FG_FIT_WORK_BYTES).
 */
#ifndef FG_FIT_H
#define FG_FIT_H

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
#define FG_FIT_WORK_BYTES (5u * FG_FIT_MAX_FEATURES * FG_FIT_MAX_ROWS + 12u * FG_FIT_MAX_ROWS)

/* What to fit. A zero-initialised config with the five first fields set is valid. */
typedef struct {
    uint16_t n_trees;           /* 1..65535 */
    uint16_t max_depth;         /* 0..FG_FIT_MAX_DEPTH (0: every tree is one leaf) */
    uint16_t n_features;        /* 1..FG_FIT_MAX_FEATURES, columns of X */
    uint16_t min_samples_split; /* a node with fewer distinct in-bag rows is a leaf; 0 and 1 mean 2 */
    uint16_t min_samples_leaf;  /* distinct in-bag rows on each side of a split; 0 means 1 */
    uint16_t threshold_rule;    /* FG_FIT_THRESHOLD_LOWER (0) or FG_FIT_THRESHOLD_MID */
    uint16_t reserved;          /* 0 */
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

#if defined(__GNUC__)
#define FG_FIT_NOINLINE __attribute__((noinline, unused)) /* the scan loop keeps its registers to itself */
#else
#define FG_FIT_NOINLINE
#endif

typedef struct {
    int32_t cy;     /* count * y */
    uint16_t count; /* bootstrap count */
    uint8_t left;   /* 1: the row goes to the left child of the node being split */
    uint8_t pad;
} fg__fit_row_t;

typedef struct {
    uint8_t sorted[FG_FIT_MAX_FEATURES][FG_FIT_MAX_ROWS]; /* all rows by (x_f, row), once per call */
    uint32_t order[FG_FIT_MAX_FEATURES][FG_FIT_MAX_ROWS]; /* in-bag rows of the tree, grouped by node:
                                                             (uint16 x_f << 16) | (count - 1) << 8 | row */
    fg__fit_row_t rows[FG_FIT_MAX_ROWS];
    uint32_t tmp[FG_FIT_MAX_ROWS]; /* stable-partition buffer */
} fg__fit_work_t;

typedef struct {
    uint16_t lo, hi, depth, pad;
    uint32_t parent; /* node index whose right offset points here */
    uint32_t heap;   /* 1 at the root, children 2h and 2h + 1 */
    int32_t w, s;    /* weight (sum of counts) and weighted sum of y of the node */
} fg__fit_pending_t;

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

/* xorshift32 (Marsaglia 13/17/5): the next state. */
static inline uint32_t fg_fit_xorshift32(uint32_t x)
{
    x ^= x << 13;
    x ^= x >> 17;
    x ^= x << 5;
    return x;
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

/* Insertion sort of the rows by (x_f, row): stable, in place, once per call. */
static inline void fg__fit_presort(fg__fit_work_t *wk, const int16_t *X, uint32_t n, uint32_t nf)
{
    uint32_t f, i;
    for (f = 0; f < nf; f++) {
        uint8_t *srt = wk->sorted[f];
        for (i = 0; i < n; i++) {
            int16_t xi = X[i * nf + f];
            uint32_t j = i;
            while (j > 0u && X[(uint32_t)srt[j - 1u] * nf + f] > xi) {
                srt[j] = srt[j - 1u];
                j--;
            }
            srt[j] = (uint8_t)i;
        }
    }
}

/* Bootstrap counts of one tree, count * y, and the per-feature in-bag orders; returns the
 * number of distinct in-bag rows and the weighted sum of y in *s. */
static inline uint32_t fg__fit_bootstrap(fg__fit_work_t *wk, const int16_t *X, const int16_t *y, uint32_t n,
                                         uint32_t nf, uint32_t state, int32_t *s)
{
    uint32_t i, f, m = 0;
    int32_t sum = 0;
    for (i = 0; i < n; i++) {
        wk->rows[i].count = 0;
    }
    for (i = 0; i < n; i++) {
        state = fg_fit_xorshift32(state);
        wk->rows[(uint32_t)(((uint64_t)state * n) >> 32)].count++;
    }
    for (i = 0; i < n; i++) {
        wk->rows[i].cy = (int32_t)wk->rows[i].count * (int32_t)y[i];
        sum += wk->rows[i].cy;
    }
    for (f = 0; f < nf; f++) {
        const uint8_t *srt = wk->sorted[f];
        uint32_t *o = wk->order[f];
        m = 0;
        for (i = 0; i < n; i++) {
            uint32_t r = srt[i];
            if (wk->rows[r].count != 0u) {
                o[m++] = ((uint32_t)(uint16_t)X[r * nf + f] << 16) | ((uint32_t)(wk->rows[r].count - 1u) << 8) | r;
            }
        }
    }
    *s = sum;
    return m;
}

typedef struct {
    uint64_t a2;         /* D^2 of the best candidate (0: none yet) */
    uint32_t d;          /* W_L * W_R of the best candidate */
    const uint32_t *at;  /* its position in order[f]: the last row of the left child */
} fg__fit_best_t;

/* x_f of an order word, sign-extended without implementation-defined conversions. */
static inline int32_t fg__fit_x(uint32_t word)
{
    return (int32_t)((word >> 16) ^ 0x8000u) - 32768;
}

/* One feature's candidates: positions o[0..end) of the node's order, with the prefix sums wl, sl
 * of the rows before o[0]. Keeps the best in *best (strictly greater gain only: the first
 * candidate of the visit order wins ties). */
static FG_FIT_NOINLINE void fg__fit_scan(const uint32_t *o, const uint32_t *end, const fg__fit_row_t *rows,
                                         int32_t w, int32_t s, int32_t wl, int32_t sl, fg__fit_best_t *best)
{
    uint64_t b2 = best->a2;
    uint32_t bd = best->d;
    uint32_t word = o[0];
    for (; o < end; o++) {
        uint32_t next = o[1];
        wl += (int32_t)((word >> 8) & 0xFFu) + 1; /* count: 1..256 in-bag draws */
        sl += rows[word & 0xFFu].cy;
        if ((word ^ next) >> 16) { /* x differs from the next row's */
            /* |sl * w|, |s * wl| < 2^31 and |delta| <= 2^14 * 65535 (docs/fit-q.md, "No overflow") */
            int32_t delta = sl * w - s * wl;
            uint32_t mag = delta < 0 ? (uint32_t)(-delta) : (uint32_t)delta;
            uint64_t a2 = (uint64_t)mag * mag;
            uint32_t d = (uint32_t)wl * (uint32_t)(w - wl);
            if (fg__fit_gain_gt(a2, bd, b2, d)) {
                b2 = a2;
                bd = d;
                best->at = o;
            }
        }
        word = next;
    }
    best->a2 = b2;
    best->d = bd;
}

/* Stable partition of every feature's order[lo, hi) into the rows of the left child (the first
 * mid - lo rows of order[fb], which is sorted by feature fb), then the right; returns the left
 * child's weight and weighted sum in *wl, *sl. */
static inline void fg__fit_partition(fg__fit_work_t *wk, uint32_t nf, uint32_t lo, uint32_t mid, uint32_t hi,
                                     uint32_t fb, int32_t *wl, int32_t *sl)
{
    uint32_t f, k;
    const uint32_t *ob = wk->order[fb];
    int32_t w = 0, s = 0;
    for (k = lo; k < mid; k++) {
        fg__fit_row_t *r = &wk->rows[ob[k] & 0xFFu];
        r->left = 1u;
        w += (int32_t)r->count;
        s += r->cy;
    }
    for (k = mid; k < hi; k++) {
        wk->rows[ob[k] & 0xFFu].left = 0u;
    }
    for (f = 0; f < nf; f++) {
        uint32_t *o = wk->order[f];
        uint32_t i = lo, j = 0;
        if (f == fb) {
            continue;
        }
        for (k = lo; k < hi; k++) {
            uint32_t word = o[k];
            if (wk->rows[word & 0xFFu].left) {
                o[i++] = word;
            } else {
                wk->tmp[j++] = word;
            }
        }
        for (k = 0; k < j; k++) {
            o[i + k] = wk->tmp[k];
        }
    }
    *wl = w;
    *sl = s;
}

/* Fit cfg->n_trees trees on (X, y) into nodes[0..nodes_cap) (pre-order node words, trees one
 * after the other) and roots[0..n_trees). Returns FG_OK, FG_ERR_NULL, FG_ERR_LENGTH (n outside
 * 1..FG_FIT_MAX_ROWS), FG_ERR_FEATURE (n_features), FG_ERR_WEIGHT (n_trees == 0), FG_ERR_DEPTH
 * (max_depth), FG_ERR_STATE (reserved field set, unknown threshold_rule) or FG_ERR_BUDGET
 * (nodes_cap too small; FG_FIT_NODES_BOUND always suffices). `out` may be NULL. */
static inline fg_status_t fg_fit_segment(const int16_t *X, const int16_t *y, uint16_t n, const fg_fit_config_t *cfg,
                                         uint32_t seed, uint32_t *nodes, uint32_t nodes_cap, uint32_t *roots,
                                         fg_fit_stats_t *out)
{
    static fg__fit_work_t wk;
    fg__fit_pending_t stack[FG_FIT_MAX_DEPTH + 1u];
    uint32_t nf, t, pos = 0, n_leaves = 0, deepest = 0, msl, split_min;
    int16_t leaf_min = INT16_MAX, leaf_max = INT16_MIN;
    if (X == 0 || y == 0 || cfg == 0 || nodes == 0 || roots == 0) {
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
    if (cfg->reserved != 0u || cfg->threshold_rule > FG_FIT_THRESHOLD_MID) {
        return FG_ERR_STATE;
    }
    msl = cfg->min_samples_leaf > 0u ? cfg->min_samples_leaf : 1u;
    split_min = cfg->min_samples_split > 2u ? cfg->min_samples_split : 2u;
    if (split_min < 2u * msl) {
        split_min = 2u * msl;
    }
    fg__fit_presort(&wk, X, n, nf);
    for (t = 0; t < cfg->n_trees; t++) {
        uint32_t sp = 0, lo = 0, hi, depth = 0, parent = UINT32_MAX, heap = 1, state = fg_fit_tree_seed(seed, t);
        int32_t w = (int32_t)n, s;
        hi = fg__fit_bootstrap(&wk, X, y, n, nf, state, &s);
        roots[t] = pos;
        for (;;) {
            uint32_t idx = pos, fb = FG_FIT_MAX_FEATURES;
            fg__fit_best_t best;
            if (idx >= nodes_cap) {
                return FG_ERR_BUDGET;
            }
            pos++;
            if (parent != UINT32_MAX) {
                nodes[parent] |= (idx - parent) << FG_NODE_R_SHIFT;
            }
            best.a2 = 0; /* a split must have D != 0 (reduce the impurity) */
            best.d = 1;
            best.at = 0;
            if (depth < cfg->max_depth && hi - lo >= split_min) {
                uint32_t i, f = fg_fit_node_rotation(state, heap, nf);
                for (i = 0; i < nf; i++, f = (f + 1u < nf) ? f + 1u : 0u) { /* features from the rotation, cyclic */
                    const uint32_t *o = wk.order[f];
                    const uint32_t *at = best.at;
                    int32_t wl = 0, sl = 0;
                    uint32_t k;
                    for (k = lo; k + 1u < lo + msl; k++) { /* rows lo..k go left: k >= lo + msl - 1 */
                        wl += (int32_t)wk.rows[o[k] & 0xFFu].count;
                        sl += wk.rows[o[k] & 0xFFu].cy;
                    }
                    fg__fit_scan(o + k, o + (hi - msl), wk.rows, w, s, wl, sl, &best);
                    if (best.at != at) {
                        fb = f;
                    }
                }
            }
            if (fb != FG_FIT_MAX_FEATURES) {
                const uint32_t *ob = wk.order[fb];
                uint32_t mid = (uint32_t)(best.at - ob) + 1u;
                int32_t lower = fg__fit_x(ob[mid - 1u]), upper = fg__fit_x(ob[mid]);
                /* upper > lower: floor((lower + upper) / 2) = lower + (upper - lower) / 2, no negative shift */
                int16_t thr = (int16_t)(cfg->threshold_rule == FG_FIT_THRESHOLD_MID
                                            ? lower + (int32_t)((uint32_t)(upper - lower) >> 1)
                                            : lower);
                int32_t wl, sl;
                nodes[idx] = FG_NODE_WORD(0u, fb, (uint16_t)thr);
                fg__fit_partition(&wk, nf, lo, mid, hi, fb, &wl, &sl);
                stack[sp].lo = (uint16_t)mid;
                stack[sp].hi = (uint16_t)hi;
                stack[sp].depth = (uint16_t)(depth + 1u);
                stack[sp].parent = idx;
                stack[sp].heap = 2u * heap + 1u;
                stack[sp].w = w - wl;
                stack[sp].s = s - sl;
                sp++;
                hi = mid;
                depth++;
                heap = 2u * heap;
                w = wl;
                s = sl;
                parent = UINT32_MAX; /* the left child is idx + 1 */
                continue;
            }
            {
                int16_t v = fg__fit_leaf(s, w);
                nodes[idx] = FG_NODE_WORD(0u, 0u, (uint16_t)v);
                n_leaves++;
                leaf_min = v < leaf_min ? v : leaf_min;
                leaf_max = v > leaf_max ? v : leaf_max;
                deepest = depth > deepest ? depth : deepest;
            }
            if (sp == 0u) {
                break;
            }
            sp--;
            lo = stack[sp].lo;
            hi = stack[sp].hi;
            depth = stack[sp].depth;
            parent = stack[sp].parent;
            heap = stack[sp].heap;
            w = stack[sp].w;
            s = stack[sp].s;
        }
    }
    if (out != 0) {
        out->n_nodes = pos;
        out->n_leaves = n_leaves;
        out->depth = (uint16_t)deepest;
        out->leaf_min = leaf_min;
        out->leaf_max = leaf_max;
        out->reserved = 0;
    }
    return FG_OK;
}

#endif /* FG_FIT_H */
