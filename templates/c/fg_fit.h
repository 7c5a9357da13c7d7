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
 * RAM: FG_FIT_MAX_FEATURES * FG_FIT_MAX_ROWS * 2 + FG_FIT_MAX_ROWS * 8 bytes (FG_FIT_WORK_BYTES).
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
#define FG_FIT_WORK_BYTES (2u * FG_FIT_MAX_FEATURES * FG_FIT_MAX_ROWS + 8u * FG_FIT_MAX_ROWS)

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

typedef struct {
    uint8_t sorted[FG_FIT_MAX_FEATURES][FG_FIT_MAX_ROWS]; /* all rows by (x_f, row), once per call */
    uint8_t order[FG_FIT_MAX_FEATURES][FG_FIT_MAX_ROWS];  /* in-bag rows of the tree, grouped by node */
    int32_t cy[FG_FIT_MAX_ROWS];                           /* count * y */
    uint16_t count[FG_FIT_MAX_ROWS];                       /* bootstrap count */
    uint8_t left[FG_FIT_MAX_ROWS];                         /* 1: row goes to the left child */
    uint8_t tmp[FG_FIT_MAX_ROWS];                          /* stable-partition buffer */
} fg__fit_work_t;

typedef struct {
    uint16_t lo, hi, depth, pad;
    uint32_t parent; /* node index whose right offset points here */
    uint32_t heap;   /* 1 at the root, children 2h and 2h + 1 */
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

/* a2 * db > b2 * da, exactly (a2, b2 < 2^61, da, db <= 2^14: products < 2^75, kept as hi:lo). */
static inline int fg__fit_gain_gt(uint64_t a2, uint32_t db, uint64_t b2, uint32_t da)
{
    uint64_t al = (a2 & 0xFFFFFFFFu) * db;
    uint64_t ah = (a2 >> 32) * db + (al >> 32);
    uint64_t bl = (b2 & 0xFFFFFFFFu) * da;
    uint64_t bh = (b2 >> 32) * da + (bl >> 32);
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
        uint8_t *s = wk->sorted[f];
        for (i = 0; i < n; i++) {
            int16_t xi = X[i * nf + f];
            uint32_t j = i;
            while (j > 0u && X[(uint32_t)s[j - 1u] * nf + f] > xi) {
                s[j] = s[j - 1u];
                j--;
            }
            s[j] = (uint8_t)i;
        }
    }
}

/* Bootstrap counts of one tree, count * y, and the per-feature in-bag orders; returns the
 * number of distinct in-bag rows. */
static inline uint32_t fg__fit_bootstrap(fg__fit_work_t *wk, const int16_t *y, uint32_t n, uint32_t nf,
                                         uint32_t state)
{
    uint32_t i, f, m = 0;
    for (i = 0; i < n; i++) {
        wk->count[i] = 0;
    }
    for (i = 0; i < n; i++) {
        state = fg_fit_xorshift32(state);
        wk->count[(uint32_t)(((uint64_t)state * n) >> 32)]++;
    }
    for (i = 0; i < n; i++) {
        wk->cy[i] = (int32_t)wk->count[i] * (int32_t)y[i];
    }
    for (f = 0; f < nf; f++) {
        const uint8_t *s = wk->sorted[f];
        uint8_t *o = wk->order[f];
        m = 0;
        for (i = 0; i < n; i++) {
            if (wk->count[s[i]] != 0u) {
                o[m++] = s[i];
            }
        }
    }
    return m;
}

typedef struct {
    uint64_t a2;    /* D^2 of the best candidate */
    uint32_t d;     /* W_L * W_R of the best candidate */
    uint32_t pos;   /* last position (in order[f]) of the left child */
    uint32_t f;     /* feature, FG_FIT_MAX_FEATURES when no valid split exists */
    int16_t thr;
} fg__fit_best_t;

/* Best split of the node [lo, hi) with weight w and weighted sum s (see the header comment). */
static inline void fg__fit_search(const fg__fit_work_t *wk, const int16_t *X, uint32_t nf, uint32_t lo,
                                  uint32_t hi, int32_t w, int32_t s, uint32_t msl, uint32_t mid, uint32_t rot,
                                  fg__fit_best_t *best)
{
    uint32_t i, f, k;
    best->f = FG_FIT_MAX_FEATURES;
    best->a2 = 0;
    best->d = 1;
    best->pos = 0;
    best->thr = 0;
    for (i = 0, f = rot; i < nf; i++, f = (f + 1u < nf) ? f + 1u : 0u) { /* features from rot, cyclic */
        const uint8_t *o = wk->order[f];
        int32_t wl = 0, sl = 0;
        uint32_t first = lo + msl - 1u, last = hi - msl; /* candidate k: rows lo..k go left */
        for (k = lo; k < first; k++) {
            wl += (int32_t)wk->count[o[k]];
            sl += wk->cy[o[k]];
        }
        for (k = first; k < last; k++) {
            uint32_t r = o[k];
            int16_t xk = X[r * nf + f], xn = X[(uint32_t)o[k + 1u] * nf + f];
            wl += (int32_t)wk->count[r];
            sl += wk->cy[r];
            if (xk != xn) {
                /* |sl * w|, |s * wl| < 2^31 and |delta| <= 2^14 * 65535 (docs/fit-q.md, "No overflow") */
                int32_t delta = sl * w - s * wl;
                uint32_t mag = delta < 0 ? (uint32_t)(-delta) : (uint32_t)delta;
                uint64_t a2 = (uint64_t)mag * mag;
                uint32_t d = (uint32_t)wl * (uint32_t)(w - wl);
                if (best->f == FG_FIT_MAX_FEATURES || fg__fit_gain_gt(a2, best->d, best->a2, d)) {
                    best->a2 = a2;
                    best->d = d;
                    best->pos = k;
                    best->f = f;
                    /* xn > xk: floor((xk + xn) / 2) = xk + (xn - xk) / 2, no negative shift */
                    best->thr = mid ? (int16_t)(xk + (int32_t)((uint32_t)((int32_t)xn - (int32_t)xk) >> 1)) : xk;
                }
            }
        }
    }
}

/* Stable partition of every feature's order[lo, hi) into the rows of the left child, then the
 * right; the chosen feature fb is already partitioned (sorted by it). */
static inline void fg__fit_partition(fg__fit_work_t *wk, uint32_t nf, uint32_t lo, uint32_t mid, uint32_t hi,
                                     uint32_t fb)
{
    uint32_t f, k;
    const uint8_t *ob = wk->order[fb];
    for (k = lo; k < hi; k++) {
        wk->left[ob[k]] = (uint8_t)(k < mid);
    }
    for (f = 0; f < nf; f++) {
        uint8_t *o = wk->order[f];
        uint32_t i = lo, j = 0;
        if (f == fb) {
            continue;
        }
        for (k = lo; k < hi; k++) {
            uint8_t r = o[k];
            if (wk->left[r]) {
                o[i++] = r;
            } else {
                wk->tmp[j++] = r;
            }
        }
        for (k = 0; k < j; k++) {
            o[i + k] = wk->tmp[k];
        }
    }
}

/* Fit cfg->n_trees trees on (X, y) into nodes[0..nodes_cap) (pre-order node words, trees one
 * after the other) and roots[0..n_trees). Returns FG_OK, FG_ERR_NULL, FG_ERR_LENGTH (n outside
 * 1..FG_FIT_MAX_ROWS), FG_ERR_FEATURE (n_features), FG_ERR_WEIGHT (n_trees == 0), FG_ERR_DEPTH
 * (max_depth), FG_ERR_STATE (reserved field set, unknown threshold_rule) or FG_ERR_BUDGET (nodes_cap too small; the
 * bound FG_FIT_NODES_BOUND always suffices). `out` may be NULL. */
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
        hi = fg__fit_bootstrap(&wk, y, n, nf, state);
        roots[t] = pos;
        for (;;) {
            uint32_t idx = pos, k, pure = 1;
            int32_t w = 0, s = 0;
            int16_t y0 = y[wk.order[0][lo]];
            fg__fit_best_t best;
            if (idx >= nodes_cap) {
                return FG_ERR_BUDGET;
            }
            pos++;
            if (parent != UINT32_MAX) {
                nodes[parent] |= (idx - parent) << FG_NODE_R_SHIFT;
            }
            for (k = lo; k < hi; k++) {
                uint8_t r = wk.order[0][k];
                w += (int32_t)wk.count[r];
                s += wk.cy[r];
                pure &= (uint32_t)(y[r] == y0);
            }
            best.f = FG_FIT_MAX_FEATURES;
            if (depth < cfg->max_depth && hi - lo >= split_min && !pure) {
                fg__fit_search(&wk, X, nf, lo, hi, w, s, msl, cfg->threshold_rule,
                               fg_fit_node_rotation(state, heap, nf), &best);
            }
            if (best.f != FG_FIT_MAX_FEATURES) {
                nodes[idx] = FG_NODE_WORD(0u, best.f, (uint16_t)best.thr);
                fg__fit_partition(&wk, nf, lo, best.pos + 1u, hi, best.f);
                stack[sp].lo = (uint16_t)(best.pos + 1u);
                stack[sp].hi = (uint16_t)hi;
                stack[sp].depth = (uint16_t)(depth + 1u);
                stack[sp].parent = idx;
                stack[sp].heap = 2u * heap + 1u;
                sp++;
                hi = best.pos + 1u;
                depth++;
                heap = 2u * heap;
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
