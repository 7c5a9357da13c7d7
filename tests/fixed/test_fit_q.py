"""The integer update fitter: fg_fit.h (cffi and ASan/UBSan builds) gives the same node words as
forestgen.fit_segment_q on real cycles and adversarial ones, and the segment works everywhere a
quantized segment does (predict_q, export_blobs, quantize of the float trees)."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

import forestgen
from forestgen.core.errors import DataError, ForestgenError
from forestgen.fixed.fit_q import (
    bootstrap_counts_q,
    fit_segment_q,
    mix32,
    node_rotation,
    node_visit_rank,
    segment_trees,
    tree_seeds,
)
from forestgen.fixed.fixedpoint import FixedPointForest, quantize
from forestgen.fixed.nodeword import decode_nodes
from forestgen.update.blob import BaseAbi, LoaderLimits, Totals, Trust, export_blobs, validate_blob

FG_OK, FG_ERR_LENGTH, FG_ERR_FEATURE, FG_ERR_DEPTH, FG_ERR_BUDGET = 0, 2, 10, 11, 14


@pytest.fixture(scope="module")
def real():
    """A small base model on 3 subjects, its Q formats, and 2 cycles of a 4th subject quantized with them."""
    from forestgen.data.features import FeatureConfig, build_dataset
    from forestgen.data.gait import list_subjects, load_cycles
    from forestgen.forest.hybrid import HybridForestRegressor

    subjects = list_subjects()[:4]
    config = FeatureConfig(feature_set="thigh4")
    train = build_dataset(load_cycles(subjects[:3]), config)
    test = build_dataset(load_cycles(subjects[3:4]), config)
    model = HybridForestRegressor(n_estimators=10, max_depth=4, random_state=0).fit(train.X, train.y)
    fp = quantize(model, X_train=train.X)
    cycles = []
    for k in range(2):
        rows = test.cycle_id == k
        yq = np.clip(np.rint(test.y[rows] * 2.0**fp.leaf_frac_bits), -32768, 32767).astype(np.int16)
        cycles.append((fp.quantize_inputs(test.X[rows]), yq))
    return model, fp, cycles


def same(c, X, y, n_trees, max_depth, seed, sanitized=False, **kw):
    seg = fit_segment_q(X, y, n_trees, max_depth, seed, **kw)
    st, nodes, roots = c.fit(X, y, n_trees, max_depth, seed, **kw)
    assert st == FG_OK
    assert np.array_equal(nodes, seg.nodes) and np.array_equal(roots, seg.roots)
    if sanitized:
        st, nodes, roots = c.fit_sanitized(X, y, n_trees, max_depth, seed, **kw)
        assert st == FG_OK and np.array_equal(nodes, seg.nodes) and np.array_equal(roots, seg.roots)
    return seg


def test_prng_reference_values():
    # fmix32 and xorshift32 are standard: fmix32(1) = 0x514E28B7, and the first xorshift32 step of 1 is 270369
    assert int(mix32(np.array([1]))[0]) == 0x514E28B7
    assert int(mix32(np.array([0]))[0]) == 0
    assert tree_seeds(0, 3).min() > 0
    counts = bootstrap_counts_q(7, 5, 200)
    assert counts.shape == (5, 200) and np.all(counts.sum(axis=1) == 200)
    assert 0.55 < np.mean(counts > 0) < 0.72  # ~63% distinct rows in a bootstrap
    assert not np.array_equal(counts[0], counts[1])


def test_real_cycles_are_bit_exact_and_the_segment_works_everywhere(c, real, tmp_path):
    model, fp, cycles = real
    for k, (X, y) in enumerate(cycles):
        seg = same(c, X, y, 20, 10, 1000 + k, sanitized=(k == 0))
        assert seg.n_trees == 20 and max(decode_nodes(seg.nodes)[0]) > 0
        for mf in (1, 2, 3, 4):  # per-node feature subsampling (4 = all: the same words as 0)
            sub = same(c, X, y, 20, 10, 1000 + k, max_features=mf)
            assert np.array_equal(sub.nodes, seg.nodes) == (mf == 4)
    # predict_q / export_blobs take it as a segment
    forest = FixedPointForest.from_words([fp.segments[0], seg], fp.input_frac_bits, fp.leaf_frac_bits)
    X, y = cycles[1]
    alone = FixedPointForest.from_words([seg], fp.input_frac_bits, fp.leaf_frac_bits).predict_q(X)
    assert np.corrcoef(alone, y)[0, 1] > 0.95
    # a device-fitted segment is not signed by the clinic: the loader's structural checks
    # (Trust(verify=False): everything but signature, base identity, unit and counter) accept it
    (path,) = export_blobs(forest, tmp_path, security_counter=1, device_id=bytes(range(1, 17)))
    info = validate_blob(path.read_bytes(), BaseAbi.from_forest(fp), LoaderLimits(), Totals.of_segments(fp.segments[:1]),
                         Trust(verify=False))
    assert np.array_equal(info.nodes, seg.nodes)
    # quantize of the float trees gives back the same words, and the float trees predict like predict_q
    from forestgen.forest.hybrid import Segment

    model.segments_.append(Segment(segment_trees(seg, fp.input_frac_bits, fp.leaf_frac_bits), 1, "update-1", 1, 10))
    again = quantize(model, input_frac_bits=fp.input_frac_bits, leaf_frac_bits=fp.leaf_frac_bits)
    assert np.array_equal(again.segments[1].nodes, seg.nodes) and np.array_equal(again.segments[1].roots, seg.roots)
    assert np.array_equal(again.predict_q(X), forest.predict_q(X))
    float_pred = model.segments_[1].tree_sum(fp.dequantize_inputs(X)) / 20
    assert np.max(np.abs(float_pred - fp.dequantize(alone))) <= 2.0 ** -fp.leaf_frac_bits
    model.segments_.pop()


def test_public_name():
    assert forestgen.fit_segment_q is fit_segment_q


def test_keywords_match_the_c_config():
    """The issue: the Python function takes the C config's parameters as keywords (threshold_rule by
    number, as fg_fit_config_t has it, beside threshold= by name)."""
    rng = np.random.default_rng(5)
    X, y = rng.integers(-500, 500, size=(40, 3)).astype(np.int16), rng.integers(-900, 900, size=40).astype(np.int16)
    kw = dict(n_trees=3, max_depth=5, seed=2, n_features=3, min_samples_split=2, min_samples_leaf=1)
    mid, lower = fit_segment_q(X, y, threshold="mid", **kw), fit_segment_q(X, y, **kw)
    assert not np.array_equal(mid.nodes, lower.nodes)
    assert np.array_equal(fit_segment_q(X, y, threshold_rule=1, **kw).nodes, mid.nodes)
    assert np.array_equal(fit_segment_q(X, y, threshold_rule=0, **kw).nodes, lower.nodes)
    with pytest.raises(ForestgenError, match="not both"):
        fit_segment_q(X, y, threshold="mid", threshold_rule=1, **kw)
    with pytest.raises(ForestgenError, match="threshold_rule"):
        fit_segment_q(X, y, threshold_rule=2, **kw)


@pytest.mark.parametrize("case", ["equal-features", "duplicated-rows", "constant-target", "int16-extremes",
                                  "n1", "n2", "n256", "min-samples", "depth0", "few-values", "mid-threshold",
                                  "max-features-1", "max-features-2-min-samples"])
def test_adversarial_cycles_are_bit_exact_under_sanitizers(c, case):
    rng = np.random.default_rng(zlib.crc32(case.encode()))
    n, kw, depth = 64, {}, 10
    X = rng.integers(-2000, 2000, size=(n, 3))
    y = rng.integers(-30000, 30000, size=n)
    if case == "equal-features":
        X[:] = 17
    elif case == "duplicated-rows":
        X, y = np.repeat(X[:8], 8, axis=0), np.repeat(y[:8], 8)
    elif case == "constant-target":
        y[:] = -5
    elif case == "int16-extremes":
        n = 256
        X = rng.choice([-32768, -32767, 0, 32766, 32767], size=(n, 4))
        y = rng.choice([-32768, 32767], size=n)
    elif case in ("n1", "n2", "n256"):
        n = int(case[1:])
        X, y = rng.integers(-32768, 32768, size=(n, 16)), rng.integers(-32768, 32768, size=n)
    elif case == "min-samples":
        kw = {"min_samples_split": 9, "min_samples_leaf": 3}
    elif case == "depth0":
        depth = 0
    elif case == "few-values":
        X = rng.integers(0, 3, size=(n, 5))
    elif case == "mid-threshold":
        X = rng.choice([-32768, -32767, -1, 0, 1, 32766, 32767], size=(n, 6))
        kw = {"threshold": "mid"}
    elif case == "max-features-1":  # few values and two constant columns: the search must go on past mf
        X = rng.integers(0, 3, size=(n, 5))
        X[:, 1:3] = 4
        kw = {"max_features": 1}
    elif case == "max-features-2-min-samples":
        X = rng.integers(0, 4, size=(n, 4))
        kw = {"max_features": 2, "min_samples_split": 9, "min_samples_leaf": 3}
    X, y = X.astype(np.int16), y.astype(np.int16)
    seg = same(c, X, y, 12, depth, 99, sanitized=True, **kw)
    r, _, v = decode_nodes(seg.nodes)
    if case in ("equal-features", "constant-target", "n1", "depth0"):
        assert np.all(r == 0)  # every tree is one leaf
    if case == "constant-target":
        assert np.all(v == -5)
    if case == "int16-extremes":
        assert v[r != 0].max() <= 32766  # a threshold is the lower of two distinct values
        assert v[r == 0].min() >= -32768 and v[r == 0].max() <= 32767


def test_exact_criterion_ties_and_leaf_rounding():
    # two rows: both features separate them equally well -> the root's first visited feature
    # (node_rotation), threshold = the lower value (or the floor of the mean)
    X2 = np.array([[5, 9], [7, 1]], np.int16)
    for rule, thr in (("lower", (5, 1)), ("mid", (6, 5))):
        seg = fit_segment_q(X2, np.array([3, 4], np.int16), 30, 3, 5, threshold=rule)
        r, f, v = decode_nodes(seg.nodes)
        split = r[seg.roots] != 0
        want = node_rotation(tree_seeds(5, 30), np.ones(30, np.int64), 2)
        assert split.sum() > 5 and set(want.tolist()) == {0, 1}
        assert np.array_equal(f[seg.roots][split], want[split])
        assert np.array_equal(v[seg.roots][split], np.where(want[split] == 0, thr[0], thr[1]))
    # leaves are floor((2S + W) / (2W)): the mean of {-3, -2} (one draw each) is -2.5 -> -2
    counts = bootstrap_counts_q(5, 30, 2)
    both = np.flatnonzero((counts[:, 0] > 0) & (counts[:, 1] > 0))
    t = int(both[0])
    one = fit_segment_q(np.array([[0], [0]], np.int16), np.array([-3, -2], np.int16), 30, 3, 5)
    w0, w1 = counts[t]
    assert decode_nodes(one.nodes)[2][t] == (2 * (-3 * w0 - 2 * w1) + (w0 + w1)) // (2 * (w0 + w1))


def test_max_features_draws_a_per_node_shuffle_and_searches_on_until_a_split():
    # the visit order is a permutation per node, the same for 0 and F (the rotation), a shuffle otherwise
    state, heap = tree_seeds(3, 40), np.arange(1, 41, dtype=np.int64)
    rot = node_visit_rank(state, heap, 5, 0)
    assert np.array_equal(rot, node_visit_rank(state, heap, 5, 5))
    shuf = node_visit_rank(state, heap, 5, 2)
    assert np.all(np.sort(shuf, axis=1) == np.arange(5)) and not np.array_equal(shuf, rot)
    # feature 0 constant, mf = 1: a root that drew feature 0 first searches feature 1 as well, so every
    # root splits on feature 1 (stopping after mf features would leave about half of them leaves)
    rng = np.random.default_rng(4)
    X = np.stack([np.full(60, 7), rng.integers(-500, 500, 60)], axis=1).astype(np.int16)
    y = rng.integers(-999, 999, 60).astype(np.int16)
    seg = fit_segment_q(X, y, 30, 1, 2, max_features=1)
    r, f, _ = decode_nodes(seg.nodes)
    assert np.all(r[seg.roots] != 0) and np.all(f[seg.roots] == 1)


def test_errors_are_clear_and_the_c_refuses_the_same(c):
    X, y = np.zeros((4, 2), np.int16), np.zeros(4, np.int16)
    with pytest.raises(DataError, match="int16"):
        fit_segment_q(X.astype(np.int64) + 40000, y, 1, 2, 0)
    with pytest.raises(DataError, match="n in 1..256"):
        fit_segment_q(np.zeros((257, 2), np.int16), np.zeros(257, np.int16), 1, 2, 0)
    with pytest.raises(ForestgenError, match="max_depth"):
        fit_segment_q(X, y, 1, 17, 0)
    with pytest.raises(DataError, match="n_features"):
        fit_segment_q(X, y, 1, 2, 0, n_features=3)
    with pytest.raises(ForestgenError, match="max_features"):
        fit_segment_q(X, y, 1, 2, 0, max_features=-1)
    assert c.fit(X, y, 1, 17, 0)[0] == FG_ERR_DEPTH
    assert c.fit(np.zeros((0, 2), np.int16), np.zeros(0, np.int16), 1, 2, 0, nodes_cap=4)[0] == FG_ERR_LENGTH
    assert c.fit(np.zeros((4, 0), np.int16), y, 1, 2, 0)[0] == FG_ERR_FEATURE
    rng = np.random.default_rng(3)
    Xr, yr = rng.integers(-99, 99, size=(50, 2)).astype(np.int16), rng.integers(-99, 99, size=50).astype(np.int16)
    need = fit_segment_q(Xr, yr, 4, 8, 1).n_nodes
    assert c.fit_sanitized(Xr, yr, 4, 8, 1, nodes_cap=need - 1)[0] == FG_ERR_BUDGET
    assert c.fit_sanitized(Xr, yr, 4, 8, 1, nodes_cap=need)[0] == FG_OK
    # every capacity short of the need is refused without a write past it (the buffer is exactly
    # nodes_cap words under ASan): the fitter writes nodes in three places (a searched node, a leaf
    # child written beside its parent, a leaf)
    Xs, ys = Xr[:14], yr[:14]
    need = fit_segment_q(Xs, ys, 1, 4, 2).n_nodes
    assert [c.fit_sanitized(Xs, ys, 1, 4, 2, nodes_cap=cap)[0] for cap in range(1, need)] == [FG_ERR_BUDGET] * (need - 1)


@pytest.mark.target
@pytest.mark.parametrize("portable", [False, True], ids=["thumb2", "portable-c"])
def test_m4_build_writes_the_same_words_without_fpu_instructions(portable):
    # the default M4 build runs fg_fit.h's Thumb-2 scan and partition, -DFG_FIT_PORTABLE its C loops:
    # both must write fit_segment_q's words (measure_m4 raises otherwise) on full-range int16 values
    # (the 96-bit comparison), few distinct values (ties, equal x) and min-samples limits (the prefix)
    from forestgen.study.fitcost import measure_m4

    rng = np.random.default_rng(11)
    X = rng.integers(-32768, 32768, size=(200, 4)).astype(np.int16)
    y = rng.integers(-32768, 32768, size=200).astype(np.int16)
    few = rng.integers(0, 3, size=(200, 4)).astype(np.int16)
    # an outlier at the top of every feature: splitting it off alone would win, but min_samples_leaf = 2
    # forbids it (the scan must stop one position before the end of each list)
    top, ytop = X.copy(), (y // 256).astype(np.int16)
    top[7], ytop[7] = 32767, 32767
    cases = [(X, y, "lower", {}), (X, y, "mid", {}), (few, y, "lower", {}),
             (top, ytop, "lower", {"min_samples_leaf": 2}),
             (X, (y // 64).astype(np.int16), "lower", {"min_samples_split": 9, "min_samples_leaf": 3}),
             # per-node feature subsampling: the drawn subset, and the search past it when it has no split
             (X, y, "mid", {"max_features": 1}), (few, y, "lower", {"max_features": 2}),
             (X, (y // 64).astype(np.int16), "lower", {"max_features": 3, "min_samples_split": 9, "min_samples_leaf": 3})]
    for Xc, yc, threshold, kw in cases:
        m = measure_m4(Xc, yc, n_trees=4, max_depth=10, seed=3, threshold=threshold, portable=portable, **kw)
        assert m["n_nodes"] == fit_segment_q(Xc, yc, 4, 10, 3, threshold=threshold, **kw).n_nodes > 4
        assert m["scan"] == ("c" if portable else "thumb2")
        assert "fpu" not in m["mix"] and m["instructions"] > 0
        # the per-function profile (fitbench's table) adds up to the call's cycles, the scan in its own function
        assert abs(sum(m["profile"].values()) - m["cycles"]) < 1 and ("fg__fit_scan_t2" in m["profile"]) != portable
        assert 0 < m["work_bytes"] <= 16 * 1024 and 0 < m["stack_bytes"] < 4096


@pytest.mark.target
def test_m4_fitter_in_sram_waits_for_no_flash():
    """-DFG_FIT_IN_RAM (the STM32F4 firmware's placement): the fitter's code in SRAM (.ramfunc), its work
    buffers in the CCM; the same words, the same instructions, and at 5 flash wait states only the S-bus
    accesses to SRAM added (< 2 %), where the flash build pays the ART misses of its node loop."""
    from forestgen.study.fitcost import fit_bench, measure_m4

    rng = np.random.default_rng(12)
    X = rng.integers(-3000, 3000, size=(200, 4)).astype(np.int16)
    y = rng.integers(-3000, 3000, size=200).astype(np.int16)
    flash = measure_m4(X, y, n_trees=8, max_depth=10, seed=3, threshold="mid", max_features=2)
    ram = measure_m4(X, y, n_trees=8, max_depth=10, seed=3, threshold="mid", max_features=2, in_ram=True)
    assert ram["n_nodes"] == flash["n_nodes"] and abs(ram["instructions"] - flash["instructions"]) <= 8
    assert ram["cycles_5ws"] < 1.02 * ram["cycles"] and flash["cycles_5ws"] > 1.08 * flash["cycles"]
    image, _ = fit_bench(in_ram=True)
    syms = image.symbols
    assert image.memory.in_ram(syms["fg__fit_scan_t2"].address) and syms["fg__fit_scan_t2"].address >= 0x20000000
    assert [s for n, s in syms.items() if n.startswith("wk.")][0].address >> 24 == 0x10  # the CCM


@pytest.mark.parametrize("max_features, want", [(1.0, 0), (4, 0), (2, 2), ("sqrt", 2)])
def test_hybrid_passes_max_features_to_the_integer_fitter(monkeypatch, max_features, want):
    # HybridForestRegressor(fitter=IntegerFitter("mid")).max_features (scikit-learn meaning) becomes the
    # integer fitter's max_features (all features -> 0, the default words); F = 4, sqrt(4) = 2 -> 2
    import forestgen.fixed.fit_q as fq
    from forestgen.forest.hybrid import HybridForestRegressor

    seen = []
    real_fit = fq.fit_segment_q
    monkeypatch.setattr(fq, "fit_segment_q", lambda *a, **kw: seen.append(kw["max_features"]) or real_fit(*a, **kw))
    rng = np.random.default_rng(0)
    X, y = rng.normal(size=(80, 4)), rng.normal(size=80)
    model = HybridForestRegressor(n_estimators=3, max_depth=3, update_n_estimators=3, update_max_depth=3,
                                  policy="threshold:1.0", random_state=0).fit(X, y)
    model.fitter, model.max_features = fq.IntegerFitter("mid"), max_features
    assert model.adapt(X[:40], y[:40]).updated
    assert seen == [want]


def test_first_tree_fits_a_segment_in_chunks_of_trees(c):
    """Trees depend only on (seed, tree index): chunks fitted with first_tree = 0, 3, 5 concatenate to the
    segment fitted at once, node for node, in C (later chunks with keep_sort) and Python (the device
    streams a large segment this way)."""
    rng = np.random.default_rng(3)
    X = rng.integers(-3000, 3000, size=(120, 3)).astype(np.int16)
    y = rng.integers(-2000, 2000, size=120).astype(np.int16)
    whole = fit_segment_q(X, y, 7, 5, 11)
    parts = [fit_segment_q(X, y, k, 5, 11, first_tree=t0) for t0, k in ((0, 3), (3, 2), (5, 2))]
    assert np.array_equal(np.concatenate([p.nodes for p in parts]), whole.nodes)
    c_parts = [c.fit(X, y, k, 5, 11, first_tree=t0, keep_sort=int(t0 > 0)) for t0, k in ((0, 3), (3, 2), (5, 2))]
    assert all(st == 0 for st, _, _ in c_parts)
    assert np.array_equal(np.concatenate([n for _, n, _ in c_parts]), whole.nodes)
    # keep_sort reuses the sort only for the same rows: other X (or fewer rows) right after is sorted anew
    X2 = X[::-1].copy()
    assert np.array_equal(c.fit(X2, y, 2, 5, 11, keep_sort=1)[1], fit_segment_q(X2, y, 2, 5, 11).nodes)
    assert np.array_equal(c.fit(X2[:60], y[:60], 2, 5, 11, keep_sort=1)[1], fit_segment_q(X2[:60], y[:60], 2, 5, 11).nodes)
    assert not np.array_equal(parts[1].nodes, fit_segment_q(X, y, 2, 5, 11).nodes)  # tree 3 is not tree 0


@pytest.mark.target
def test_m4_thumb2_build_at_other_feature_counts():
    """The Thumb-2 build at F = 1 and F = 16 (the header's range; the device has 4), and a 16-feature
    build fitting fewer features (n_features < FG_FIT_MAX_FEATURES: the stride of the order buffers is the
    build's): the words equal fit_segment_q's (measure_m4 raises otherwise)."""
    from forestgen.study.fitcost import measure_m4

    rng = np.random.default_rng(12)
    for nf, build in ((1, None), (16, None), (5, 16), (1, 16)):
        X = rng.integers(-32768, 32768, size=(64, nf)).astype(np.int16)
        X[::5, 0] = X[0, 0]  # some equal values
        y = rng.integers(-30000, 30000, size=64).astype(np.int16)
        for threshold, mf in (("lower", 0), ("mid", min(2, nf))):
            m = measure_m4(X, y, 3, 10, seed=9, threshold=threshold, max_features=mf, build_features=build)
            assert m["scan"] == "thumb2" and m["n_nodes"] > 3, (nf, build)


@pytest.mark.target
def test_m4_thumb2_build_on_the_issues_adversarial_cycles():
    """The Thumb-2 build (what the device runs) on adversarial cycles — all-equal features,
    duplicated rows, constant target, int16 extremes, n = 1 / 2 / 256 — at the issue's rule (lower
    threshold, all features) and at the device's default (mid threshold, 2 features per node):
    measure_m4 raises unless the emulator's node words equal fit_segment_q's."""
    from forestgen.study.fitcost import measure_m4

    rng = np.random.default_rng(11)
    X, y = rng.integers(-2000, 2000, size=(64, 4)), rng.integers(-30000, 30000, size=64)
    ends = [-32768, -32767, 0, 32766, 32767]
    cases = {
        "equal-features": (np.full((64, 4), 17), y),
        "duplicated-rows": (np.repeat(X[:8], 8, axis=0), np.repeat(y[:8], 8)),
        "constant-target": (X, np.full(64, -5)),
        "int16-extremes": (rng.choice(ends, size=(256, 4)), rng.choice([-32768, 32767], size=256)),
        "n1": (rng.integers(-32768, 32768, size=(1, 4)), rng.integers(-32768, 32768, size=1)),
        "n2": (rng.integers(-32768, 32768, size=(2, 4)), rng.integers(-32768, 32768, size=2)),
        "n256": (rng.integers(-32768, 32768, size=(256, 4)), rng.integers(-32768, 32768, size=256)),
    }
    for name, (Xc, yc) in cases.items():
        for threshold, mf in (("lower", 0), ("mid", 2)):
            m = measure_m4(Xc.astype(np.int16), yc.astype(np.int16), 4, 10, seed=5, threshold=threshold, max_features=mf)
            assert m["scan"] == "thumb2", name
            leaves_only = name in ("equal-features", "constant-target", "n1")
            assert (m["n_nodes"] == 4) == leaves_only, name  # one leaf per tree exactly when nothing can split
