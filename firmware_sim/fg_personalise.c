/* fg_personalise.c - the on-device personalisation task (see fg_personalise.h, docs/personalise.md). */
#include <stddef.h>

#include "fg_hold.h"
#include "fg_personalise.h"

#if defined(FG_NO_DEVICE_MAC)
#error "the personalisation task seals its blobs with the device MAC: build it without FG_NO_DEVICE_MAC"
#endif

#define FG_PERS_D 199u /* FG_PERS_ROWS - 1: the resampling's intervals */
#if FG_PERS_D + 1u != FG_PERS_ROWS
#error "FG_PERS_D must be FG_PERS_ROWS - 1"
#endif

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
            c->speed_aware <= 1u && c->worse_pct <= 1000u && c->rig_torque <= 1u &&
            c->target_measured <= c->rig_torque && c->tau_min <= c->tau_max && c->r2_min_q15 >= -32768 && c->r2_min_q15 <= 32768 &&
            c->fit.n_trees >= 1u && c->fit.n_trees <= FG_PERS_MAX_TREES && c->fit.n_features == c->n_features &&
            c->fit.first_tree == 0u && c->fit.keep_sort == 0u && c->fit.max_depth <= FG_FIT_MAX_DEPTH &&
            c->delta >= 0 && c->delta <= FG_PERS_DELTA_MAX && c->bound_pct <= 100u && c->confirm_mode <= 1u &&
            /* a deferred install holds the motor at zero: the application's consent and a ramp back */
            (c->still_samples == 0u ||
             (c->still_vel >= 0 && c->window_request == 1u && c->release_step >= 1u && c->release_step <= 32767u)))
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
    if (ab->abi.local_key == NULL || ab->abi.device_id == NULL) {
        return FG_ERR_PROVISION; /* no provisioning record: no board key to seal with, no device id to name */
    }
    if (fg__pers_config_ok(cfg) == 0u || ab->abi.n_features != cfg->n_features || ab->flash == NULL) {
        return FG_ERR_STATE;
    }
    {
        /* a tree has at most min(2 ROWS - 1, 2^(depth+1) - 1) nodes: that many trees fit one chunk */
        const uint32_t by_depth = (2u << cfg->fit.max_depth) - 1u;
        const uint32_t per_tree = (by_depth < 2u * FG_PERS_ROWS - 1u) ? by_depth : 2u * FG_PERS_ROWS - 1u;
        /* the new segment's self-tests walk its node words in flash once roots and test inputs follow
         * them: those must fill at least one program unit */
        const uint32_t after_nodes = 4u * cfg->fit.n_trees + ((2u * FG_PERS_N_TESTS * cfg->n_features + 3u) & ~3u);
        if (after_nodes < ab->flash->prog_unit) {
            return FG_ERR_STATE;
        }
        p->chunk_trees = FG_PERS_CHUNK_WORDS / per_tree;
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
    p->swings = 0u;
    p->in_swing = 0u;
    p->ready = 0u;
    p->ready_count = 0u;
    p->ready_long = 0u;
    p->tbad = 0u;
    p->ready_tbad = 0u;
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
    p->still = 0u;
    p->request = 0u;
    p->hold = 0u;
    p->hold_ack = 0u;
    p->pending = 0u;
    p->pending_target = NULL;
    p->deferred = 0u;
    p->held_ticks = 0u;
    p->ramping = 0u;
    p->out_last = 0;
    p->awaiting = 0u;
    p->latched = 0u;
    p->last_beyond = 0u;
    /* the A/B layer lets an erase of the tick's bank run only while this task's output stage holds the
     * motor command at zero (fg_pers_output); without a deferred install, never */
    ab->flash->tick_hold = (cfg->still_samples != 0u) ? &p->hold_ack : NULL;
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

int32_t fg_pers_predict(const void *p, const int16_t *x, int32_t *base)
{
    const fg_ab_view_t *v = fg_pers_model((const fg_pers_t *)p);
    return fg_forest_predict_split(v->segs, v->n_segs, v->total_weight, x, base);
}

/* ------------------------------------------------------------------------------ tick side */

/* The safe window of a deferred install: standing still long enough and, if configured, the
 * application's consent. Read by the tick (fg_pers_output) and by the task. */
static uint32_t fg__pers_window_open(const fg_pers_t *p)
{
    const fg_pers_config_t *c = p->cfg;
    return (c->still_samples != 0u && p->still >= (uint32_t)c->still_samples &&
            (c->window_request == 0u || p->request != 0u))
               ? 1u
               : 0u;
}

int32_t fg_pers_output(fg_pers_t *p, int32_t cmd)
{
    const int32_t step = (int32_t)p->cfg->release_step;
    int32_t out = cmd;
    if (p->hold != 0u) {
        if (p->hold_ack == 0u && fg__pers_window_open(p) != 0u && step != 0 &&
            (p->out_last > step || p->out_last < -step)) {
            /* in the window, not yet at zero: down by step per tick from the last output (the command
             * does not reach the motor any more); the hold is acknowledged only once the output is 0 */
            p->out_last = (p->out_last > 0) ? p->out_last - step : p->out_last + step;
            return p->out_last;
        }
        if (p->hold_ack != 0u || fg__pers_window_open(p) != 0u) {
            p->hold_ack = 1u; /* held at zero, in the window: from now on until the task releases the hold */
            p->held_ticks += 1u;
            p->ramping = (step != 0) ? (uint32_t)1u : (uint32_t)0u;
            p->out_last = 0;
            return 0;
        }
        /* else the window closed before the hold took effect: the task lets go at its next step */
    } else {
        p->hold_ack = 0u;
    }
    if (p->ramping != 0u) { /* back from the hold: at most step per tick towards cmd (|values| < 2^31 - step) */
        out = fg_hold_slew(p->out_last, cmd, step);
        p->ramping = (out == cmd) ? (uint32_t)0u : (uint32_t)1u; /* caught up */
    }
    p->out_last = out;
    return out;
}

void fg_pers_request_install(fg_pers_t *p, uint32_t on) { p->request = (on != 0u) ? (uint32_t)1u : (uint32_t)0u; }

static void fg__pers_push(fg_pers_t *p, const int16_t *x, int32_t tau)
{
    const fg_pers_config_t *c = p->cfg;
    uint32_t f;
    if (p->count >= (uint32_t)c->max_samples) {
        p->overflow = 1u;
        return;
    }
    for (f = 0u; f < (uint32_t)c->n_features; ++f) {
        p->buf[p->fill][p->count][f] = x[f];
    }
    if (c->rig_torque != 0u) { /* saturated into [tau_min, tau_max]; a value outside marks the cycle */
        const int32_t lo = c->tau_min, hi = c->tau_max;
        if (tau < lo || tau > hi) {
            p->tbad = 1u;
        }
        p->tbuf[p->fill][p->count] = (int16_t)((tau < lo) ? lo : ((tau > hi) ? hi : tau));
    }
    ++p->count;
}

void fg_pers_sample(fg_pers_t *p, const int16_t *x) { fg_pers_sample_rig(p, x, FG_PERS_TAU_NONE); }

void fg_pers_sample_rig(fg_pers_t *p, const int16_t *x, int32_t tau)
{
    const fg_pers_config_t *c = p->cfg;
    const int16_t v = x[c->hs_feature];
    const uint32_t keep = (p->phase == 0u) ? (uint32_t)1u : (uint32_t)0u;
    p->phase = (p->phase + 1u >= (uint32_t)c->decimate) ? 0u : p->phase + 1u;
    if (keep == 0u) {
        return;
    }
    if (v >= -c->still_vel && v <= c->still_vel) { /* standing still: the shank does not rotate */
        p->still = (p->still < 0xFFFFu) ? p->still + 1u : p->still;
    } else {
        p->still = 0u;
    }
    if (v > c->hs_arm) { /* a swing (hysteresis: a new one only after falling below hs_arm / 2) */
        if (p->in_swing == 0u) {
            p->in_swing = 1u;
            p->swings = (p->swings < 0xFFFFu) ? p->swings + 1u : p->swings;
        }
    } else if (v < c->hs_arm / 2) {
        p->in_swing = 0u;
    } else {
        /* between the thresholds: the swing state holds */
    }
    if (p->armed == 0u) {
        p->armed = (v > c->hs_arm) ? (uint32_t)1u : (uint32_t)0u;
    } else if (v <= c->hs_fire) { /* heel strike: this sample ends one cycle and starts the next */
        p->armed = 0u;
        if (p->recording != 0u) {
            fg__pers_push(p, x, tau);
            if (p->ready == 0u) {
                p->ready_count = p->count;
                p->ready_long = (p->overflow != 0u || p->swings > 1u) ? (uint32_t)1u : (uint32_t)0u; /* two strides */
                p->ready_tbad = p->tbad;
                p->fill = 1u - p->fill;
                p->ready = 1u; /* hand-over: written last */
            } else {
                p->rejected[FG_PERS_REJ_BUSY] += 1u;
            }
        }
        p->recording = 1u;
        p->count = 0u;
        p->overflow = 0u;
        p->swings = 0u;
        p->tbad = 0u;
    } else {
        /* armed, not yet at the heel strike */
    }
    if (p->recording != 0u) {
        fg__pers_push(p, x, tau);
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
                const uint32_t dr = FG_PERS_D - r;
                const int32_t v = a * (int32_t)dr + (int32_t)in[(i + 1u) * in_stride + f] * (int32_t)r;
                const int32_t sum = v + (32768 * (int32_t)FG_PERS_D);
                const uint32_t q = ((2u * (uint32_t)sum) + FG_PERS_D) / (2u * FG_PERS_D);
                out[j * n_features + f] = (int16_t)((int32_t)q - 32768);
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
        const int64_t dd = d * d;
        const int64_t tt = (int64_t)target[j] * (int64_t)target[j];
        e += (uint64_t)dd;
        s1 += target[j];
        s2 += (uint64_t)tt;
    }
    *sse = (int64_t)e;
    {
        const uint64_t n = FG_PERS_ROWS;
        const int64_t s11 = s1 * s1;
        const uint64_t sst_n = (n * s2) - (uint64_t)s11; /* n * SST >= 0 */
        const int64_t r = 32768 - (int64_t)r2_q15;
        if (sst_n == 0u) {
            return 0u;
        }
        return ((n * e * 32768u) <= ((uint64_t)r * sst_n)) ? (uint32_t)1u : (uint32_t)0u;
    }
}

/* pred[j] = what the loop runs for row j on view v: its output held within delta of the base
 * segment's (fg_control.h step 4); returns the rows that needed the clamp. */
static uint32_t fg__pers_predict(fg_pers_t *p, const fg_ab_view_t *v)
{
    const int32_t delta = p->cfg->delta;
    uint32_t j, beyond = 0u;
    for (j = 0u; j < FG_PERS_ROWS; ++j) {
        int32_t b = 0;
        int32_t y = fg_forest_predict_split(v->segs, v->n_segs, v->total_weight, &p->X[j * p->cfg->n_features], &b);
        if (y > b + delta) { /* |b| <= 2^15, delta <= 2^30 - 1: no overflow */
            y = b + delta;
            beyond += 1u;
        } else if (y < b - delta) {
            y = b - delta;
            beyond += 1u;
        } else {
            /* within the bound */
        }
        p->pred[j] = y;
    }
    return beyond;
}

/* Gates on the raw buffered samples: duration, then per feature range and span, then (rig_torque)
 * the torque channel: every sample valid, span >= tau_span_min. */
static uint32_t fg__pers_gate(const fg_pers_t *p, const int16_t *in, const int16_t *tau, uint32_t m,
                              uint32_t too_long, uint32_t *reason)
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
        int32_t span;
        for (i = 1u; i < m; ++i) {
            const int16_t v = in[i * FG_PERS_MAX_FEATURES + f];
            lo = (v < lo) ? v : lo;
            hi = (v > hi) ? v : hi;
        }
        span = (int32_t)hi - (int32_t)lo;
        if (lo < c->feat_min[f] || hi > c->feat_max[f] || (uint32_t)span < c->span_min[f]) {
            *reason = FG_PERS_REJ_RANGE;
            return 0u;
        }
    }
    if (c->rig_torque != 0u) {
        int16_t lo = tau[0], hi = tau[0];
        int32_t span;
        for (i = 1u; i < m; ++i) {
            lo = (tau[i] < lo) ? tau[i] : lo;
            hi = (tau[i] > hi) ? tau[i] : hi;
        }
        span = (int32_t)hi - (int32_t)lo;
        if (p->ready_tbad != 0u || (uint32_t)span < c->tau_span_min) {
            *reason = FG_PERS_REJ_TORQUE;
            return 0u;
        }
    }
    return 1u;
}

/* Descriptor of a pre-order segment: header fields from h, node words at nodes, roots at roots. */
static fg_segment_t fg__pers_segment(const uint8_t *h, const uint32_t *nodes, const uint32_t *roots)
{
    fg_segment_t s;
    s.n_nodes = fg_le32_read(h + FG_BLOB_OFF_N_NODES);
    s.nodes = nodes;
    s.roots = roots;
    s.n_trees = fg_le16_read(h + FG_BLOB_OFF_N_TREES);
    s.weight = fg_le16_read(h + FG_BLOB_OFF_WEIGHT);
    s.layout = (uint8_t)FG_LAYOUT_PREORDER;
    s.n_features = h[FG_BLOB_OFF_N_FEATURES];
    s.n_heap = 0u;
    s.leaves = NULL;
    s.heap_depth = 0u;
    return s;
}

/* Append segment s to view v (the model after the segment's activation). */
static void fg__pers_view_add(fg_ab_view_t *v, const fg_segment_t *s)
{
    v->segs[v->n_segs] = *s;
    v->total_weight += (uint32_t)s->weight * (uint32_t)s->n_trees;
    v->n_segs += 1u;
}

/* Self-test outputs: the nt inputs at tx (int16 LE, nt x nf) through v, as int32 LE into y. */
static void fg__pers_tests_y(const fg_ab_view_t *v, const uint8_t *tx, uint32_t nt, uint32_t nf, uint8_t *y)
{
    int16_t x[FG_PERS_MAX_FEATURES];
    uint32_t k, f;
    for (k = 0u; k < nt; ++k) {
        for (f = 0u; f < nf; ++f) {
            x[f] = fg_s16_from_u16(fg_le16_read(tx + 2u * (k * nf + f)));
        }
        fg__pers_le32(y + 4u * k, (uint32_t)fg_ab_view_predict(v, x));
    }
}

/* Stage n bytes and add them to the blob's MAC and CRC (a blob whose header is known first). */
static fg_status_t fg__pers_emit(fg_pers_t *p, crypto_blake2b_ctx *mac, uint32_t *crc, const uint8_t *data, uint32_t n)
{
    crypto_blake2b_update(mac, data, n);
    *crc = fg_crc32_update(*crc, data, n);
    return fg_ab_stage_write(p->ab, &p->stage, data, n);
}

/* Stage the MAC (the 64 bytes after the sealed bytes) and the CRC trailer of a blob; its first half is
 * the link the next blob of the image names it by (prev_sig). */
static fg_status_t fg__pers_seal_trailer(fg_pers_t *p, crypto_blake2b_ctx *mac, uint32_t crc)
{
    uint8_t t[FG_BLOB_SIG_SIZE + FG_BLOB_CRC_SIZE];
    uint32_t i;
    crypto_blake2b_final(mac, t);
    for (i = 0u; i < FG_BLOB_LINK_SIZE; ++i) {
        p->link[i] = t[i];
    }
    crc = fg_crc32_update(crc, t, FG_BLOB_SIG_SIZE);
    fg__pers_le32(t + FG_BLOB_SIG_SIZE, crc);
    return fg_ab_stage_write(p->ab, &p->stage, t, (uint32_t)sizeof t);
}

/* The signature (kind 1: the clinic's, strict Ed25519, a key still trusted) or the board's MAC (kind 2,
 * and its carried segment's clinic key still trusted) of blob b (blen bytes, in the active slot),
 * checked again on the bytes in the slot now: FG_OK, or KEY / REVOKED / SIGNATURE / LENGTH. */
static fg_status_t fg__pers_reverify(const fg_pers_t *p, const uint8_t *b, uint32_t blen)
{
    const fg_abi_t *abi = &p->ab->abi;
    const uint8_t *key = NULL;
    uint32_t end;
    fg_status_t st;
    if (blen < FG_BLOB_HEADER_SIZE + FG_BLOB_SIGNED_TRAILER) {
        return FG_ERR_LENGTH;
    }
    end = blen - FG_BLOB_SIGNED_TRAILER;
    if (b[FG_BLOB_OFF_SIG_KIND] == FG_BLOB_SIG_ED25519) {
        st = fg_keyset_find(abi, b + FG_BLOB_OFF_KEY_ID, &key);
        return (st == FG_OK) ? fg_ed25519_verify(b + end, key, b, end) : st;
    }
    st = fg_blob_local_verify(b + end, abi->local_key, b, end);
    if (st == FG_OK && fg__bytes_zero(b + FG_BLOB_OFF_ORIGIN_KEY_ID, FG_BLOB_KEY_ID_SIZE) == 0u) {
        st = fg_keyset_find(abi, b + FG_BLOB_OFF_ORIGIN_KEY_ID, &key);
    }
    return st;
}

/* Carry one blob b (blen bytes, validated, in the active slot; seg = its validated descriptor) into the
 * image at seq: the same bytes (node words, layout tables, self-test inputs) as a device-local blob
 * (sig_kind 2, the board's key id, origin_key_id = the clinic key that signed the segment) at its place
 * in the new image (seq, n_blobs, prev_sig) under the new counter, its self-test outputs recomputed on
 * v + its segment (walked in the active slot), re-sealed: MAC and CRC run as it is streamed. Its
 * signature (or MAC) is first checked again on the bytes in the slot (fg__pers_reverify): the device
 * seals only what was signed. */
static fg_status_t fg__pers_carry_one(fg_pers_t *p, const uint8_t *b, uint32_t blen, const fg_segment_t *seg,
                                      uint32_t seq, fg_ab_view_t *v)
{
    uint8_t *h = (uint8_t *)(void *)p->hdr;
    const uint32_t nf = b[FG_BLOB_OFF_N_FEATURES], nt = fg_le16_read(b + FG_BLOB_OFF_N_TESTS);
    const uint32_t payload = fg_le32_read(b + FG_BLOB_OFF_PAYLOAD_LEN);
    const uint32_t x_end = FG_BLOB_HEADER_SIZE + payload + ((2u * nt * nf + 3u) & ~3u);
    crypto_blake2b_ctx mac;
    uint32_t crc = 0u, i;
    fg_status_t st;
    if (nf > FG_PERS_MAX_FEATURES || x_end > blen || blen - x_end != 4u * nt + FG_BLOB_SIGNED_TRAILER) {
        return FG_ERR_LENGTH; /* cannot happen for a validated blob */
    }
    st = fg__pers_reverify(p, b, blen);
    if (st != FG_OK) {
        return st;
    }
    for (i = 0u; i < FG_BLOB_HEADER_SIZE; ++i) {
        h[i] = b[i];
    }
    if (b[FG_BLOB_OFF_SIG_KIND] == FG_BLOB_SIG_ED25519) {
        for (i = 0u; i < FG_BLOB_KEY_ID_SIZE; ++i) {
            h[FG_BLOB_OFF_ORIGIN_KEY_ID + i] = b[FG_BLOB_OFF_KEY_ID + i]; /* revoking that key drops the segment */
        }
    }
    h[FG_BLOB_OFF_SIG_KIND] = (uint8_t)FG_BLOB_SIG_LOCAL;
    fg_blob_local_key_id(p->ab->abi.local_key, h + FG_BLOB_OFF_KEY_ID);
    fg__pers_le32(h + FG_BLOB_OFF_SEQ, seq);
    fg__pers_le32(h + FG_BLOB_OFF_SECURITY_COUNTER, p->ab->security_floor + 1u);
    fg__pers_le16(h + FG_BLOB_OFF_N_BLOBS, p->n_image);
    for (i = 0u; i < FG_BLOB_LINK_SIZE; ++i) {
        h[FG_BLOB_OFF_PREV_SIG + i] = p->link[i];
    }
    fg__pers_view_add(v, seg);
    crypto_blake2b_keyed_init(&mac, FG_BLOB_SIG_SIZE, p->ab->abi.local_key, FG_LOCAL_KEY_SIZE);
    st = fg__pers_emit(p, &mac, &crc, h, FG_BLOB_HEADER_SIZE);
    if (st == FG_OK) {
        st = fg__pers_emit(p, &mac, &crc, b + FG_BLOB_HEADER_SIZE, x_end - FG_BLOB_HEADER_SIZE);
    }
    for (i = 0u; st == FG_OK && i < nt; ++i) { /* one output at a time: any number of self-tests */
        uint8_t y[4];
        fg__pers_tests_y(v, b + FG_BLOB_HEADER_SIZE + payload + 2u * i * nf, 1u, nf, y);
        st = fg__pers_emit(p, &mac, &crc, y, 4u);
    }
    if (st == FG_OK) {
        st = fg__pers_seal_trailer(p, &mac, crc);
    }
    crypto_wipe(&mac, sizeof mac);
    return st;
}

/* 1 if blob b of the running image is carried into the new one: a clinic segment (any band; signed by the
 * clinic, or carried before: it names its clinic key), or a local segment of the other speed band. */
static uint32_t fg__pers_carried(const fg_pers_t *p, const uint8_t *b)
{
    const uint32_t band = fg_blob_band(b), kind = b[FG_BLOB_OFF_SIG_KIND];
    const uint32_t clinic = (kind == FG_BLOB_SIG_ED25519 ||
                             fg__bytes_zero(b + FG_BLOB_OFF_ORIGIN_KEY_ID, FG_BLOB_KEY_ID_SIZE) == 0u)
                                ? (uint32_t)1u : (uint32_t)0u;
    return (clinic != 0u || (kind == FG_BLOB_SIG_LOCAL && band != FG_BAND_ANY && band != p->band)) ? (uint32_t)1u
                                                                                                      : (uint32_t)0u;
}

/* Carry after the new blob (seq 2, ...) the blobs of the running image fg__pers_carried picks (count_only:
 * only count them into *n). */
static fg_status_t fg__pers_carry(fg_pers_t *p, fg_ab_view_t *v, uint32_t count_only, uint32_t *n)
{
    uint32_t len = 0u, off = 0u, j = 0u;
    fg_status_t st = FG_OK;
    const uint8_t *img = fg_ab_active_image(p->ab, &len);
    *n = 0u;
    while (st == FG_OK && img != NULL && off + FG_BLOB_HEADER_SIZE <= len && p->ab->n_base + j < p->ab->n_segs) {
        const uint8_t *b = img + off;
        const uint32_t blen = fg_blob_length(b, len - off);
        if (blen < FG_BLOB_HEADER_SIZE || blen > len - off) {
            break; /* cannot happen for a validated image */
        }
        if (fg__pers_carried(p, b) != 0u) {
            *n += 1u;
            if (count_only == 0u) {
                st = fg__pers_carry_one(p, b, blen, &p->ab->segs[p->ab->n_base + j], 1u + *n, v);
            }
        }
        off += blen;
        j += 1u;
    }
    return st;
}

/* Fit the segment in chunks of chunk_trees trees into p->chunk and stream each chunk's node words
 * to the stage (image offset 128 on); roots[t] and the stats of the whole segment. */
static fg_status_t fg__pers_fit_stream(fg_pers_t *p, const int16_t *target, fg_fit_stats_t *all)
{
    const fg_pers_config_t *c = p->cfg;
    fg_fit_config_t fc = c->fit;
    uint32_t t0, i;
    fg_status_t st = FG_OK;
    all->n_nodes = 0u;
    all->n_leaves = 0u;
    all->depth = 0u;
    all->leaf_min = INT16_MAX;
    all->leaf_max = INT16_MIN;
    for (t0 = 0u; st == FG_OK && t0 < (uint32_t)c->fit.n_trees; t0 += p->chunk_trees) {
        const uint32_t k = ((uint32_t)c->fit.n_trees - t0 < p->chunk_trees) ? (uint32_t)c->fit.n_trees - t0
                                                                               : p->chunk_trees;
        fg_fit_stats_t one;
        fc.n_trees = (uint16_t)k;
        fc.first_tree = (uint16_t)t0; /* the trees depend only on (seed, tree index) */
        fc.keep_sort = (t0 > 0u) ? (uint16_t)1u : (uint16_t)0u; /* the same X: sort it once per fit */
        st = fg_fit_segment(p->X, target, (uint16_t)FG_PERS_ROWS, &fc, c->seed + p->fitted, p->chunk,
                            FG_PERS_CHUNK_WORDS, p->roots + t0, &one);
        if (st == FG_OK) { /* node words are little-endian uint32 (the loader refuses other hosts) */
            st = fg_ab_stage_write(p->ab, &p->stage, (const uint8_t *)(const void *)p->chunk, 4u * one.n_nodes);
        }
        if (st == FG_OK) {
            for (i = 0u; i < k; ++i) {
                p->roots[t0 + i] += all->n_nodes;
            }
            all->n_nodes += one.n_nodes;
            all->n_leaves += one.n_leaves;
            all->depth = (one.depth > all->depth) ? one.depth : all->depth;
            all->leaf_min = (one.leaf_min < all->leaf_min) ? one.leaf_min : all->leaf_min;
            all->leaf_max = (one.leaf_max > all->leaf_max) ? one.leaf_max : all->leaf_max;
        }
    }
    return st;
}

/* The new blob's header (everything but the seal) in p->hdr, from the fitted segment's stats. */
static void fg__pers_header(fg_pers_t *p, const fg_fit_stats_t *st, uint32_t len, uint32_t tests)
{
    const fg_pers_config_t *c = p->cfg;
    uint8_t *b = (uint8_t *)(void *)p->hdr;
    uint32_t i;
    for (i = 0u; i < FG_BLOB_HEADER_SIZE; ++i) {
        b[i] = 0u;
    }
    fg__pers_le32(b, FG_BLOB_MAGIC);
    fg__pers_le16(b + FG_BLOB_OFF_VERSION, FG_BLOB_VERSION);
    fg__pers_le16(b + FG_BLOB_OFF_HEADER_SIZE, FG_BLOB_HEADER_SIZE);
    fg__pers_le32(b + FG_BLOB_OFF_TOTAL_LEN, len);
    fg__pers_le32(b + FG_BLOB_OFF_ABI_ID, p->ab->abi.abi_id);
    fg__pers_le32(b + FG_BLOB_OFF_SEQ, 1u);
    fg__pers_le32(b + FG_BLOB_OFF_SECURITY_COUNTER, p->ab->security_floor + 1u);
    fg__pers_le32(b + FG_BLOB_OFF_N_NODES, st->n_nodes);
    fg__pers_le32(b + FG_BLOB_OFF_PAYLOAD_LEN, 4u * (st->n_nodes + (uint32_t)c->fit.n_trees));
    fg__pers_le16(b + FG_BLOB_OFF_N_TREES, c->fit.n_trees);
    fg__pers_le16(b + FG_BLOB_OFF_WEIGHT, c->weight);
    fg__pers_le16(b + FG_BLOB_OFF_LEAF_MIN, (uint32_t)(uint16_t)st->leaf_min);
    fg__pers_le16(b + FG_BLOB_OFF_LEAF_MAX, (uint32_t)(uint16_t)st->leaf_max);
    b[FG_BLOB_OFF_MAX_DEPTH] = (uint8_t)st->depth;
    b[FG_BLOB_OFF_N_FEATURES] = (uint8_t)c->n_features;
    b[FG_BLOB_OFF_SIG_KIND] = (uint8_t)FG_BLOB_SIG_LOCAL;
    b[FG_BLOB_OFF_FLAGS] = (uint8_t)FG_BLOB_FLAG_SELFTEST;
    fg__pers_le16(b + FG_BLOB_OFF_N_TESTS, FG_PERS_N_TESTS);
    b[FG_BLOB_OFF_BAND] = (uint8_t)p->band;
    fg__pers_le32(b + FG_BLOB_OFF_TESTS_LEN, tests);
    fg_blob_local_key_id(p->ab->abi.local_key, b + FG_BLOB_OFF_KEY_ID);
    for (i = 0u; i < FG_BLOB_BASE_ID_SIZE; ++i) {
        b[FG_BLOB_OFF_BASE_ID + i] = p->ab->abi.base_id[i];
    }
    for (i = 0u; i < FG_DEVICE_ID_SIZE; ++i) {
        b[FG_BLOB_OFF_DEVICE_ID + i] = p->ab->abi.device_id[i]; /* device_class 0: this unit, any class */
    }
    fg__pers_le16(b + FG_BLOB_OFF_N_BLOBS, p->n_image); /* seq 1, prev_sig 0 */
}

/* The new blob, first in the image (seq 1): its header reserved (known only after the fit), the
 * node words streamed chunk by chunk, roots, self-test inputs (rows 0, 25, ..., 175 of the cycle) and
 * outputs (base + the segment, walked in flash), then the header, MAC and CRC from one pass over
 * the staged bytes. v gets the segment. */
static fg_status_t fg__pers_new_blob(fg_pers_t *p, const int16_t *target, fg_ab_view_t *v)
{
    const fg_pers_config_t *c = p->cfg;
    const uint32_t nf = c->n_features, nt = c->fit.n_trees;
    const uint32_t x_bytes = (2u * FG_PERS_N_TESTS * nf + 3u) & ~3u;
    const uint32_t tests = x_bytes + 4u * FG_PERS_N_TESTS;
    uint8_t tx[((2u * FG_PERS_N_TESTS * FG_PERS_MAX_FEATURES + 3u) & ~3u) + 4u * FG_PERS_N_TESTS];
    const uint8_t *at;
    crypto_blake2b_ctx mac;
    fg_fit_stats_t fs;
    fg_segment_t seg;
    uint32_t i, f, n = 0u, off, crc = 0u, end;
    fg_status_t st = fg_ab_stage_reserve(p->ab, &p->stage, FG_BLOB_HEADER_SIZE);
    if (st == FG_OK) {
        st = fg__pers_fit_stream(p, target, &fs);
    }
    if (st != FG_OK) {
        return st;
    }
    p->fitted += 1u;
    st = fg_ab_stage_write(p->ab, &p->stage, (const uint8_t *)(const void *)p->roots, 4u * nt);
    for (i = 0u; i < sizeof tx; ++i) {
        tx[i] = 0u;
    }
    for (i = 0u; i < FG_PERS_N_TESTS; ++i) {
        const uint32_t row = i * (FG_PERS_ROWS / FG_PERS_N_TESTS);
        for (f = 0u; f < nf; ++f) {
            fg__pers_le16(tx + 2u * (i * nf + f), (uint32_t)(uint16_t)p->X[row * nf + f]);
        }
    }
    if (st == FG_OK) {
        st = fg_ab_stage_write(p->ab, &p->stage, tx, x_bytes);
    }
    end = FG_BLOB_HEADER_SIZE + 4u * (fs.n_nodes + nt) + tests; /* the sealed bytes */
    fg__pers_header(p, &fs, end + FG_BLOB_SIGNED_TRAILER, tests);
    at = fg_ab_stage_bytes(p->ab, &p->stage, FG_BLOB_HEADER_SIZE, &n);
    if (st == FG_OK && (at == NULL || n < 4u * fs.n_nodes)) {
        st = FG_ERR_STATE; /* node words not yet in flash: see fg_pers_init's program-unit rule */
    }
    if (st != FG_OK) {
        return st;
    }
    seg = fg__pers_segment((const uint8_t *)(const void *)p->hdr, (const uint32_t *)(const void *)at, p->roots);
    fg__pers_view_add(v, &seg);
    fg__pers_tests_y(v, tx, FG_PERS_N_TESTS, nf, tx + x_bytes);
    st = fg_ab_stage_write(p->ab, &p->stage, tx + x_bytes, 4u * FG_PERS_N_TESTS);
    crypto_blake2b_keyed_init(&mac, FG_BLOB_SIG_SIZE, p->ab->abi.local_key, FG_LOCAL_KEY_SIZE);
    crypto_blake2b_update(&mac, (const uint8_t *)(const void *)p->hdr, FG_BLOB_HEADER_SIZE);
    crc = fg_crc32_update(crc, (const uint8_t *)(const void *)p->hdr, FG_BLOB_HEADER_SIZE);
    for (off = FG_BLOB_HEADER_SIZE; st == FG_OK && off < end; off += n) { /* read back what was staged */
        at = fg_ab_stage_bytes(p->ab, &p->stage, off, &n);
        if (at == NULL) {
            st = FG_ERR_STATE;
        } else {
            n = (n < end - off) ? n : end - off;
            crypto_blake2b_update(&mac, at, n);
            crc = fg_crc32_update(crc, at, n);
        }
    }
    if (st == FG_OK) {
        st = fg__pers_seal_trailer(p, &mac, crc);
    }
    crypto_wipe(&mac, sizeof mac);
    if (st == FG_OK) {
        st = fg_ab_stage_fill(p->ab, &p->stage, 0u, (const uint8_t *)(const void *)p->hdr, FG_BLOB_HEADER_SIZE);
    }
    return st;
}

/* Fit the cycle in X against target and stage the image straight into the inactive slot (the new
 * segment, then the running local segment of the other band), validate it there and run it as a
 * trial. */
static uint32_t fg__pers_fit_install(fg_pers_t *p, const int16_t *target)
{
    fg_status_t s;
    fg_ab_view_t v;
    uint32_t n_carried = 0u;
    const uint32_t running = (p->ab->active.slot == FG_AB_NO_SLOT) ? 0u : p->ab->active.security_counter;
    v = p->base_view;
    if (((p->ab->security_floor & FG_PERS_COUNTER_LOCAL_MASK) == FG_PERS_COUNTER_LOCAL_MASK) ||
        (running < p->ab->security_floor)) {
        /* this release's local counters are used up (the next number is the clinic's), or the running
         * image is older than the floor (a fallback): sealing it under floor + 1 would launder it */
        p->last_status = FG_ERR_ROLLBACK;
        p->failed += 1u;
        return FG_PERS_EV_FAILED;
    }
    (void)fg__pers_carry(p, &v, 1u, &n_carried);
    p->n_image = 1u + n_carried;
    s = fg_ab_stage_begin(p->ab, &p->stage);
    if (s == FG_ERR_BANK && p->cfg->still_samples != 0u && p->hold == 0u) {
        /* the tick reads the bank (a single-bank part): nothing erased, nothing fitted yet; keep the
         * gated cycle (X, tq, band stay: later cycles are not taken while pending) for the window */
        p->last_status = s;
        p->pending = 1u;
        p->pending_target = target;
        p->deferred += 1u;
        return FG_PERS_EV_DEFERRED;
    }
    if (s == FG_OK) {
        s = fg__pers_new_blob(p, target, &v);
    }
    if (s == FG_OK) {
        s = fg__pers_carry(p, &v, 0u, &n_carried);
    }
    p->last_len = p->stage.pos;
    if (s == FG_OK) {
        s = fg_ab_stage_commit(p->ab, &p->stage);
    }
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
    fg_ab_map_t map;
    fg_segment_t base[FG_AB_MAX_SEGS];
    uint32_t i;
    const uint32_t n_base = ab->n_base;
    map = ab->map; /* the struct with arrays assigned, not initialised from another (9.3) */
    for (i = 0u; i < n_base; ++i) {
        base[i] = ab->segs[i];
    }
    p->last_status = fg_ab_boot_map(ab, ab->flash, &map, &abi, base, n_base);
    p->rolled_back += 1u;
    p->good = 0u;
    p->awaiting = 0u;
    fg__pers_refresh(p);
}

/* A cycle of the trial's band: good (trial error <= base error * (1 + worse_pct/100) on target, the
 * cycle's measured torque on a rig, else the normative one; no envelope fallback) or not.
 * SSE <= 200 * 2^32 < 2^40: the products fit uint64. */
static uint32_t fg__pers_trial_cycle(fg_pers_t *p, const int16_t *target, int64_t sse_base)
{
    int64_t sse;
    const uint32_t beyond = fg__pers_predict(p, &p->views[p->view]);
    (void)fg_pers_r2_at_least(p->pred, target, 0, &sse);
    p->last_sse_active = sse;
    p->last_beyond = beyond;
    if (beyond * 100u > (uint32_t)p->cfg->bound_pct * FG_PERS_ROWS ||
        (uint64_t)sse * 100u > (uint64_t)sse_base * (100u + (uint64_t)p->cfg->worse_pct)) {
        fg__pers_rollback(p);
        return FG_PERS_EV_ROLLED_BACK;
    }
    p->good += 1u;
    if (p->good < (uint32_t)p->cfg->confirm_cycles || p->awaiting != 0u) {
        return FG_PERS_EV_GOOD;
    }
    if (p->cfg->confirm_mode == FG_PERS_CONFIRM_CLINIC) {
        p->awaiting = 1u; /* the trial keeps running; the clinic confirms it (a reboot rolls it back) */
        return FG_PERS_EV_AWAITING;
    }
    p->last_status = fg_ab_confirm(p->ab);
    if (p->last_status != FG_OK) {
        fg__pers_rollback(p);
        return FG_PERS_EV_ROLLED_BACK;
    }
    p->confirmed += 1u;
    return FG_PERS_EV_CONFIRMED;
}

fg_status_t fg_pers_clinic_confirm(fg_pers_t *p, const fg_latch_t *latch, const uint8_t sig[FG_CLINIC_SIG_SIZE])
{
    fg_status_t st = (p->awaiting != 0u) ? fg_clinic_confirm(latch, p->ab, sig) : FG_ERR_STATE;
    if (st == FG_OK) {
        p->awaiting = 0u;
        p->confirmed += 1u;
    }
    p->last_status = st;
    return st;
}

/* The loop's fallback is latched: roll a trial back, drop a pending install, take a finished cycle
 * unused; nothing is fitted or installed. */
static uint32_t fg__pers_latched_step(fg_pers_t *p)
{
    if (p->ab->trial != 0u) {
        fg__pers_rollback(p);
        return FG_PERS_EV_ROLLED_BACK;
    }
    if (p->pending != 0u) {
        p->pending = 0u;
        p->hold = 0u;
        p->latched += 1u;
        return FG_PERS_EV_LATCHED;
    }
    if (p->ready != 0u) {
        p->ready = 0u;
        p->cycles += 1u;
        p->latched += 1u;
        return FG_PERS_EV_LATCHED;
    }
    return FG_PERS_EV_NONE;
}

/* A pending install: a cycle that ends meanwhile is taken and counted BUSY (the pending one is kept);
 * in the safe window the tick is asked to hold the motor command at zero, and once it has acknowledged
 * the hold (hold_ack) the segment is fitted and installed - the erase stalls the tick, which commands
 * no torque - and the hold is released. */
static uint32_t fg__pers_pending_step(fg_pers_t *p)
{
    uint32_t ev;
    if (p->ready != 0u) {
        p->ready = 0u;
        p->cycles += 1u;
        p->rejected[FG_PERS_REJ_BUSY] += 1u;
        p->last_reason = FG_PERS_REJ_BUSY;
        return FG_PERS_EV_REJECTED;
    }
    if (p->hold_ack == 0u) {
        p->hold = fg__pers_window_open(p); /* ask the tick to hold (or let go if the window closed) */
        return FG_PERS_EV_NONE;
    }
    ev = fg__pers_fit_install(p, p->pending_target);
    p->pending = 0u;
    p->hold = 0u; /* the next tick commands torque again (through the envelope), on the trial if installed */
    p->hold_ack = 0u;
    return ev;
}

uint32_t fg_pers_step(fg_pers_t *p, uint32_t envelope_fallback)
{
    const fg_pers_config_t *c = p->cfg;
    const int16_t *target, *judge, *norm;
    const int16_t *src, *tsrc;
    uint32_t m, reason = 0u, band;
    int64_t sse;
    if (envelope_fallback != 0u) {
        return fg__pers_latched_step(p);
    }
    if (p->pending != 0u) {
        return fg__pers_pending_step(p);
    }
    if (p->ready == 0u) {
        return FG_PERS_EV_NONE;
    }
    src = &p->buf[1u - p->fill][0][0]; /* fill changes only while ready == 0 */
    tsrc = &p->tbuf[1u - p->fill][0];
    m = p->ready_count;
    p->cycles += 1u;
    if (fg__pers_gate(p, src, tsrc, m, p->ready_long, &reason) == 0u) {
        p->ready = 0u;
        p->rejected[reason] += 1u;
        p->last_reason = reason;
        return FG_PERS_EV_REJECTED;
    }
    fg_pers_resample(src, FG_PERS_MAX_FEATURES, m, c->n_features, p->X);
    if (c->rig_torque != 0u) {
        fg_pers_resample(tsrc, 1u, m, 1u, p->tq); /* the same rows, the same rule */
    }
    p->ready = 0u; /* the buffer is free again: the tick side may hand over the next cycle */
    band = (m - 1u < (uint32_t)c->fast_below) ? (uint32_t)FG_BAND_FAST : (uint32_t)FG_BAND_COMFORTABLE;
    if (band != p->band) {
        p->band = band;
        fg__pers_refresh(p);
    }
    norm = p->normative + ((size_t)band - 1u) * FG_PERS_ROWS;
    target = (c->target_measured != 0u) ? p->tq : norm; /* what the fit and the gates use */
    judge = (c->rig_torque != 0u) ? p->tq : norm;       /* what a trial cycle is judged on */
    (void)fg__pers_predict(p, &p->base_view);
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
        if (judge != target) {
            (void)fg_pers_r2_at_least(p->pred, judge, 0, &sse);
            p->last_sse_base = sse;
        }
        return fg__pers_trial_cycle(p, judge, sse);
    }
    if (c->r2_skip_q15 <= 32768) {
        int64_t sse_active;
        (void)fg__pers_predict(p, &p->views[p->view]);
        if (fg_pers_r2_at_least(p->pred, target, c->r2_skip_q15, &sse_active) != 0u) {
            p->last_sse_active = sse_active;
            p->skipped += 1u;
            return FG_PERS_EV_SKIPPED;
        }
    }
    return fg__pers_fit_install(p, target);
}
