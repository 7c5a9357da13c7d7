/* fg_personalise.c - the on-device personalisation task (see fg_personalise.h, docs/personalise.md). */
#include <stddef.h>

#include "fg_personalise.h"

#define FG_PERS_D (FG_PERS_ROWS - 1u)

static void fg__pers_le16(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static void fg__pers_le32(uint8_t *p, uint32_t v)
{
    fg__pers_le16(p, v);
    fg__pers_le16(p + 2, v >> 16);
}

static uint32_t fg__pers_config_ok(const fg_pers_config_t *c)
{
    return (c->n_features >= 1u && c->n_features <= FG_PERS_MAX_FEATURES && c->hs_feature < c->n_features &&
            c->decimate >= 1u && c->min_samples >= 2u && c->min_samples <= c->max_samples &&
            c->max_samples <= FG_PERS_MAX_SAMPLES && c->confirm_cycles >= 1u && c->weight >= 1u &&
            c->speed_aware <= 1u && c->worse_pct <= 1000u && c->r2_min_q15 >= -32768 && c->r2_min_q15 <= 32768 &&
            c->fit.n_trees >= 1u && c->fit.n_trees <= FG_PERS_MAX_TREES && c->fit.n_features == c->n_features)
               ? 1u
               : 0u;
}

/* Views of the running model: base only, and the one the loop runs (double-buffered). */
static void fg__pers_refresh(fg_pers_t *p)
{
    const uint32_t next = 1u - p->view;
    const uint32_t band = (p->cfg->speed_aware != 0u) ? p->band : FG_BAND_ANY;
    fg_ab_view(p->ab, band, &p->views[next]); /* the view the loop is not reading */
    p->view = next;                            /* publish: one aligned store */
}

fg_status_t fg_pers_init(fg_pers_t *p, const fg_pers_config_t *cfg, fg_ab_t *ab, const int16_t *normative)
{
    uint32_t i;
    if (p == NULL || cfg == NULL || ab == NULL || normative == NULL) {
        return FG_ERR_NULL;
    }
    if (fg__pers_config_ok(cfg) == 0u || ab->abi.local_key == NULL || ab->abi.n_features != cfg->n_features) {
        return FG_ERR_STATE;
    }
    p->cfg = cfg;
    p->ab = ab;
    p->normative = normative;
    p->phase = 0u;
    p->armed = 0u;
    p->recording = 0u;
    p->fill = 0u;
    p->count = 0u;
    p->overflow = 0u;
    p->ready = 0u;
    p->ready_count = 0u;
    p->ready_long = 0u;
    p->band = FG_BAND_ANY;
    p->trial_band = FG_BAND_ANY;
    p->good = 0u;
    p->cycles = 0u;
    for (i = 0u; i < FG_PERS_N_REASONS; ++i) {
        p->rejected[i] = 0u;
    }
    p->skipped = 0u;
    p->fitted = 0u;
    p->installed = 0u;
    p->confirmed = 0u;
    p->rolled_back = 0u;
    p->failed = 0u;
    p->last_reason = 0u;
    p->last_status = FG_OK;
    p->last_len = 0u;
    p->last_sse_base = 0;
    p->last_sse_active = 0;
    p->base_view.n_segs = ab->n_base;
    p->base_view.total_weight = ab->base_totals.total_weight;
    p->base_view.band = FG_BAND_ANY;
    for (i = 0u; i < ab->n_base; ++i) {
        p->base_view.segs[i] = ab->segs[i];
    }
    p->view = 1u;
    fg__pers_refresh(p);
    return FG_OK;
}

const fg_ab_view_t *fg_pers_model(const fg_pers_t *p) { return &p->views[p->view]; }

int32_t fg_pers_predict(const void *p, const int16_t *x)
{
    return fg_ab_view_predict(fg_pers_model((const fg_pers_t *)p), x);
}

/* ------------------------------------------------------------------------------ tick side */

static void fg__pers_push(fg_pers_t *p, const int16_t *x)
{
    uint32_t f;
    if (p->count >= (uint32_t)p->cfg->max_samples) {
        p->overflow = 1u;
        return;
    }
    for (f = 0u; f < (uint32_t)p->cfg->n_features; ++f) {
        p->buf[p->fill][p->count][f] = x[f];
    }
    ++p->count;
}

void fg_pers_sample(fg_pers_t *p, const int16_t *x)
{
    const fg_pers_config_t *c = p->cfg;
    const int16_t v = x[c->hs_feature];
    const uint32_t keep = (p->phase == 0u) ? 1u : 0u;
    p->phase = (p->phase + 1u >= (uint32_t)c->decimate) ? 0u : p->phase + 1u;
    if (keep == 0u) {
        return;
    }
    if (p->armed == 0u) {
        p->armed = (v > c->hs_arm) ? 1u : 0u;
    } else if (v <= c->hs_fire) { /* heel strike: this sample ends one cycle and starts the next */
        p->armed = 0u;
        if (p->recording != 0u) {
            fg__pers_push(p, x);
            if (p->ready == 0u) {
                p->ready_count = p->count;
                p->ready_long = p->overflow;
                p->fill = 1u - p->fill;
                p->ready = 1u; /* hand-over: written last */
            } else {
                p->rejected[FG_PERS_REJ_BUSY] += 1u;
            }
        }
        p->recording = 1u;
        p->count = 0u;
        p->overflow = 0u;
    }
    if (p->recording != 0u) {
        fg__pers_push(p, x);
    }
}

/* ------------------------------------------------------------------------------ task side */

void fg_pers_resample(const int16_t *in, uint32_t in_stride, uint32_t m, uint32_t n_features, int16_t *out)
{
    uint32_t j, f;
    for (j = 0u; j < FG_PERS_ROWS; ++j) {
        const uint32_t num = j * (m - 1u);
        const uint32_t i = num / FG_PERS_D;
        const uint32_t r = num % FG_PERS_D;
        for (f = 0u; f < n_features; ++f) {
            const int32_t a = in[i * in_stride + f];
            if (r == 0u) {
                out[j * n_features + f] = (int16_t)a;
            } else {
                /* v + 32768 D >= 0: the division truncates a non-negative numerator (= floor) */
                const int32_t v = a * (int32_t)(FG_PERS_D - r) + (int32_t)in[(i + 1u) * in_stride + f] * (int32_t)r;
                const uint32_t biased = (uint32_t)(v + 32768 * (int32_t)FG_PERS_D);
                out[j * n_features + f] = (int16_t)((int32_t)((2u * biased + FG_PERS_D) / (2u * FG_PERS_D)) - 32768);
            }
        }
    }
}

uint32_t fg_pers_r2_at_least(const int32_t *pred, const int16_t *target, int32_t r2_q15, int64_t *sse)
{
    uint64_t e = 0u, s2 = 0u;
    int64_t s1 = 0;
    uint32_t j;
    for (j = 0u; j < FG_PERS_ROWS; ++j) {
        const int64_t d = (int64_t)pred[j] - (int64_t)target[j];
        e += (uint64_t)(d * d);
        s1 += target[j];
        s2 += (uint64_t)((int64_t)target[j] * (int64_t)target[j]);
    }
    *sse = (int64_t)e;
    {
        const uint64_t n = FG_PERS_ROWS;
        const uint64_t sst_n = n * s2 - (uint64_t)(s1 * s1); /* n * SST >= 0 */
        if (sst_n == 0u) {
            return 0u;
        }
        return (n * e * 32768u <= (uint64_t)(32768 - (int64_t)r2_q15) * sst_n) ? 1u : 0u;
    }
}

static void fg__pers_predict(fg_pers_t *p, const fg_ab_view_t *v)
{
    uint32_t j;
    for (j = 0u; j < FG_PERS_ROWS; ++j) {
        p->pred[j] = fg_ab_view_predict(v, &p->X[j * p->cfg->n_features]);
    }
}

/* Gates on the raw buffered samples: duration, then per feature range and span. */
static uint32_t fg__pers_gate(const fg_pers_t *p, const int16_t *in, uint32_t m, uint32_t too_long,
                              uint32_t *reason)
{
    const fg_pers_config_t *c = p->cfg;
    uint32_t f, i;
    if (too_long != 0u) {
        *reason = FG_PERS_REJ_LONG;
        return 0u;
    }
    if (m < (uint32_t)c->min_samples) {
        *reason = FG_PERS_REJ_SHORT;
        return 0u;
    }
    for (f = 0u; f < (uint32_t)c->n_features; ++f) {
        int16_t lo = in[f], hi = in[f];
        for (i = 1u; i < m; ++i) {
            const int16_t v = in[i * FG_PERS_MAX_FEATURES + f];
            lo = (v < lo) ? v : lo;
            hi = (v > hi) ? v : hi;
        }
        if (lo < c->feat_min[f] || hi > c->feat_max[f] || (uint32_t)((int32_t)hi - (int32_t)lo) < c->span_min[f]) {
            *reason = FG_PERS_REJ_RANGE;
            return 0u;
        }
    }
    return 1u;
}

/* Descriptor of the pre-order segment whose blob header is at b (node words follow it). */
static fg_segment_t fg__pers_segment(const uint32_t *b)
{
    const uint8_t *h = (const uint8_t *)(const void *)b;
    fg_segment_t s;
    s.n_nodes = fg_le32_read(h + FG_BLOB_OFF_N_NODES);
    s.nodes = b + FG_BLOB_HEADER_SIZE / 4u;
    s.roots = b + FG_BLOB_HEADER_SIZE / 4u + s.n_nodes;
    s.n_trees = fg_le16_read(h + FG_BLOB_OFF_N_TREES);
    s.weight = fg_le16_read(h + FG_BLOB_OFF_WEIGHT);
    s.layout = (uint8_t)FG_LAYOUT_PREORDER;
    s.n_features = h[FG_BLOB_OFF_N_FEATURES];
    s.n_heap = 0u;
    s.leaves = NULL;
    s.heap_depth = 0u;
    return s;
}

/* Append the segment of the blob at b to view v (the model after the blob's activation). */
static void fg__pers_view_add(fg_ab_view_t *v, const uint32_t *b)
{
    v->segs[v->n_segs] = fg__pers_segment(b);
    v->total_weight += (uint32_t)v->segs[v->n_segs].weight * (uint32_t)v->segs[v->n_segs].n_trees;
    v->n_segs += 1u;
}

/* Seq, counter, self-test outputs (the blob's inputs through v) and seal of the len-byte blob at b. */
static void fg__pers_blob_finish(fg_pers_t *p, uint32_t *b, uint32_t len, uint32_t seq, const fg_ab_view_t *v)
{
    uint8_t *h = (uint8_t *)(void *)b;
    const uint32_t nf = h[FG_BLOB_OFF_N_FEATURES], nt = fg_le16_read(h + FG_BLOB_OFF_N_TESTS);
    const uint32_t x_bytes = (2u * nt * nf + 3u) & ~3u;
    const uint8_t *tx = h + FG_BLOB_HEADER_SIZE + fg_le32_read(h + FG_BLOB_OFF_PAYLOAD_LEN);
    int16_t x[FG_PERS_MAX_FEATURES];
    uint32_t k, f;
    fg__pers_le32(h + FG_BLOB_OFF_SEQ, seq);
    fg__pers_le32(h + FG_BLOB_OFF_COUNTER, p->ab->security_floor + 1u);
    for (k = 0u; k < nt; ++k) {
        for (f = 0u; f < nf; ++f) {
            x[f] = fg_s16_from_u16(fg_le16_read(tx + 2u * (k * nf + f)));
        }
        fg__pers_le32(h + (tx - h) + x_bytes + 4u * k, (uint32_t)fg_ab_view_predict(v, x));
    }
    fg_blob_local_seal(h, len, p->ab->abi.local_key);
}

/* Copy the running image's local segments of the other speed band (validated when installed or
 * booted) to the start of the image buffer, re-sequenced under the new counter, their self-tests
 * recomputed on base + the carried ones; v = that model. Returns the words used. */
static uint32_t fg__pers_carry(fg_pers_t *p, fg_ab_view_t *v, uint32_t *seq)
{
    uint32_t len = 0u, off = 0u, used = 0u, i;
    const uint8_t *img = fg_ab_active_image(p->ab, &len);
    while (img != NULL && off + FG_BLOB_HEADER_SIZE <= len) {
        const uint8_t *b = img + off;
        const uint32_t blen = fg_blob_length(b, len - off);
        const uint32_t band = fg_blob_band(b);
        if (blen < FG_BLOB_HEADER_SIZE || blen > len - off) {
            break; /* cannot happen for a validated image */
        }
        if (b[FG_BLOB_OFF_SIG_KIND] == FG_BLOB_SIG_LOCAL && band != FG_BAND_ANY && band != p->band &&
            used + blen / 4u + FG_PERS_BLOB_WORDS <= FG_PERS_IMAGE_WORDS) {
            uint8_t *dst = (uint8_t *)(void *)(p->blob + used);
            for (i = 0u; i < blen; ++i) {
                dst[i] = b[i];
            }
            fg__pers_view_add(v, p->blob + used);
            *seq += 1u;
            fg__pers_blob_finish(p, p->blob + used, blen, *seq, v);
            used += blen / 4u;
        }
        off += blen;
    }
    return used;
}

/* Header, roots and self-test inputs of the new blob at w, whose nodes fg_fit_segment wrote at
 * w + 128 bytes; then its seq, self-test outputs (through v + this segment) and seal. */
static uint32_t fg__pers_blob_write(fg_pers_t *p, uint32_t *w, const fg_fit_stats_t *st, uint32_t seq,
                                    fg_ab_view_t *v)
{
    const fg_pers_config_t *c = p->cfg;
    uint8_t *b = (uint8_t *)(void *)w;
    const uint32_t nf = c->n_features, nt = c->fit.n_trees;
    const uint32_t payload = 4u * (st->n_nodes + nt);
    const uint32_t x_bytes = (2u * FG_PERS_N_TESTS * nf + 3u) & ~3u;
    const uint32_t tests = x_bytes + 4u * FG_PERS_N_TESTS;
    const uint32_t len = FG_BLOB_HEADER_SIZE + payload + tests + FG_BLOB_SIGNED_TRAILER;
    uint8_t *tx = b + FG_BLOB_HEADER_SIZE + payload;
    uint32_t i, t, f;
    for (i = 0u; i < FG_BLOB_HEADER_SIZE; ++i) {
        b[i] = 0u;
    }
    fg__pers_le32(b, FG_BLOB_MAGIC);
    fg__pers_le16(b + FG_BLOB_OFF_VERSION, FG_BLOB_VERSION);
    fg__pers_le16(b + FG_BLOB_OFF_HEADER_SIZE, FG_BLOB_HEADER_SIZE);
    fg__pers_le32(b + FG_BLOB_OFF_TOTAL_LEN, len);
    fg__pers_le32(b + FG_BLOB_OFF_ABI_ID, p->ab->abi.abi_id);
    fg__pers_le32(b + FG_BLOB_OFF_N_NODES, st->n_nodes);
    fg__pers_le32(b + FG_BLOB_OFF_PAYLOAD_LEN, payload);
    fg__pers_le16(b + FG_BLOB_OFF_N_TREES, nt);
    fg__pers_le16(b + FG_BLOB_OFF_WEIGHT, c->weight);
    fg__pers_le16(b + FG_BLOB_OFF_LEAF_MIN, (uint32_t)(uint16_t)st->leaf_min);
    fg__pers_le16(b + FG_BLOB_OFF_LEAF_MAX, (uint32_t)(uint16_t)st->leaf_max);
    b[FG_BLOB_OFF_MAX_DEPTH] = (uint8_t)st->depth;
    b[FG_BLOB_OFF_N_FEATURES] = (uint8_t)nf;
    b[FG_BLOB_OFF_SIG_KIND] = (uint8_t)FG_BLOB_SIG_LOCAL;
    b[FG_BLOB_OFF_FLAGS] = (uint8_t)FG_BLOB_FLAG_SELFTEST;
    fg__pers_le16(b + FG_BLOB_OFF_N_TESTS, FG_PERS_N_TESTS);
    b[FG_BLOB_OFF_BAND] = (uint8_t)p->band;
    fg__pers_le32(b + FG_BLOB_OFF_TESTS_LEN, tests);
    for (i = 0u; i < FG_BLOB_BASE_ID_SIZE; ++i) {
        b[FG_BLOB_OFF_BASE_ID + i] = p->ab->abi.base_id[i];
    }
    for (t = 0u; t < nt; ++t) {
        fg__pers_le32(b + FG_BLOB_HEADER_SIZE + 4u * (st->n_nodes + t), p->roots[t]);
    }
    for (i = 0u; i < tests + FG_BLOB_SIGNED_TRAILER; ++i) {
        tx[i] = 0u;
    }
    for (i = 0u; i < FG_PERS_N_TESTS; ++i) { /* rows 0, 25, ..., 175 of the fitted cycle */
        const uint32_t row = i * (FG_PERS_ROWS / FG_PERS_N_TESTS);
        for (f = 0u; f < nf; ++f) {
            fg__pers_le16(tx + 2u * (i * nf + f), (uint32_t)(uint16_t)p->X[row * nf + f]);
        }
    }
    fg__pers_view_add(v, w);
    fg__pers_blob_finish(p, w, len, seq, v);
    return len;
}

/* Fit the cycle in X against target, build and seal the image (the other band's running local
 * segment, then the new one), install it as a trial. */
static uint32_t fg__pers_fit_install(fg_pers_t *p, const int16_t *target)
{
    const fg_pers_config_t *c = p->cfg;
    fg_fit_stats_t st;
    fg_status_t s;
    fg_ab_view_t v = p->base_view;
    uint32_t seq = 0u;
    uint32_t used;
    if ((p->ab->security_floor & FG_PERS_COUNTER_LOCAL_MASK) == FG_PERS_COUNTER_LOCAL_MASK) {
        p->last_status = FG_ERR_ROLLBACK; /* this release's local counters are used up: the next is the clinic's */
        p->failed += 1u;
        return FG_PERS_EV_FAILED;
    }
    used = fg__pers_carry(p, &v, &seq);
    s = fg_fit_segment(p->X, target, (uint16_t)FG_PERS_ROWS, &c->fit, c->seed + p->fitted,
                       p->blob + used + FG_BLOB_HEADER_SIZE / 4u, FG_PERS_NODES_CAP, p->roots, &st);
    if (s != FG_OK) {
        p->last_status = s;
        p->failed += 1u;
        return FG_PERS_EV_FAILED;
    }
    p->fitted += 1u;
    p->last_len = 4u * used + fg__pers_blob_write(p, p->blob + used, &st, seq + 1u, &v);
    s = fg_ab_install(p->ab, (const uint8_t *)(const void *)p->blob, p->last_len);
    p->last_status = s;
    if (s != FG_OK) {
        p->failed += 1u;
        return FG_PERS_EV_FAILED;
    }
    p->installed += 1u;
    p->trial_band = p->band;
    p->good = 0u;
    fg__pers_refresh(p);
    return FG_PERS_EV_INSTALLED;
}

/* Roll the running trial back: the boot rule (newest CONFIRMED image that validates, else base). */
static void fg__pers_rollback(fg_pers_t *p)
{
    fg_ab_t *ab = p->ab;
    fg_abi_t abi = ab->abi;
    fg_segment_t base[FG_AB_MAX_SEGS];
    uint32_t i;
    const uint32_t n_base = ab->n_base;
    for (i = 0u; i < n_base; ++i) {
        base[i] = ab->segs[i];
    }
    p->last_status = fg_ab_boot(ab, ab->flash, ab->slot_sectors, &abi, base, n_base);
    p->rolled_back += 1u;
    p->good = 0u;
    fg__pers_refresh(p);
}

/* A cycle of the trial's band: good (trial error <= base error * (1 + worse_pct/100), no envelope
 * fallback) or not. SSE <= 200 * 2^32 < 2^40: the products fit uint64. */
static uint32_t fg__pers_trial_cycle(fg_pers_t *p, int64_t sse_base, uint32_t envelope_fallback)
{
    int64_t sse;
    const int16_t *target = p->normative + (size_t)(p->band - 1u) * FG_PERS_ROWS;
    fg__pers_predict(p, &p->views[p->view]);
    (void)fg_pers_r2_at_least(p->pred, target, 0, &sse);
    p->last_sse_active = sse;
    if (envelope_fallback != 0u ||
        (uint64_t)sse * 100u > (uint64_t)sse_base * (100u + (uint64_t)p->cfg->worse_pct)) {
        fg__pers_rollback(p);
        return FG_PERS_EV_ROLLED_BACK;
    }
    p->good += 1u;
    if (p->good < (uint32_t)p->cfg->confirm_cycles) {
        return FG_PERS_EV_GOOD;
    }
    p->last_status = fg_ab_confirm(p->ab);
    if (p->last_status != FG_OK) {
        fg__pers_rollback(p);
        return FG_PERS_EV_ROLLED_BACK;
    }
    p->confirmed += 1u;
    return FG_PERS_EV_CONFIRMED;
}

uint32_t fg_pers_step(fg_pers_t *p, uint32_t envelope_fallback)
{
    const fg_pers_config_t *c = p->cfg;
    const int16_t *target;
    const int16_t *src;
    uint32_t m, reason = 0u, band;
    int64_t sse;
    if (p->ready == 0u) {
        return FG_PERS_EV_NONE;
    }
    src = &p->buf[1u - p->fill][0][0]; /* fill changes only while ready == 0 */
    m = p->ready_count;
    p->cycles += 1u;
    if (fg__pers_gate(p, src, m, p->ready_long, &reason) == 0u) {
        p->ready = 0u;
        p->rejected[reason] += 1u;
        p->last_reason = reason;
        return FG_PERS_EV_REJECTED;
    }
    fg_pers_resample(src, FG_PERS_MAX_FEATURES, m, c->n_features, p->X);
    p->ready = 0u; /* the buffer is free again: the tick side may hand over the next cycle */
    band = (m - 1u < (uint32_t)c->fast_below) ? FG_BAND_FAST : FG_BAND_COMFORTABLE;
    if (band != p->band) {
        p->band = band;
        fg__pers_refresh(p);
    }
    target = p->normative + (size_t)(band - 1u) * FG_PERS_ROWS;
    fg__pers_predict(p, &p->base_view);
    if (fg_pers_r2_at_least(p->pred, target, c->r2_min_q15, &sse) == 0u) {
        p->last_sse_base = sse;
        p->rejected[FG_PERS_REJ_FIT] += 1u;
        p->last_reason = FG_PERS_REJ_FIT;
        return FG_PERS_EV_REJECTED;
    }
    p->last_sse_base = sse;
    if (p->ab->trial != 0u) {
        if (band != p->trial_band) {
            fg__pers_rollback(p); /* a trial is judged on consecutive cycles of its band */
            return FG_PERS_EV_OTHER_BAND;
        }
        return fg__pers_trial_cycle(p, sse, envelope_fallback);
    }
    if (c->r2_skip_q15 <= 32768) {
        int64_t sse_active;
        fg__pers_predict(p, &p->views[p->view]);
        if (fg_pers_r2_at_least(p->pred, target, c->r2_skip_q15, &sse_active) != 0u) {
            p->last_sse_active = sse_active;
            p->skipped += 1u;
            return FG_PERS_EV_SKIPPED;
        }
    }
    return fg__pers_fit_install(p, target);
}
