"""The fixed-point rules of docs/fixed-point.md, each enforced here."""

from fractions import Fraction

import numpy as np
import pytest

from forestgen.core.errors import DataError, ModelFormatError, QuantizationError
from forestgen.fixed.fixedpoint import FixedPointForest, input_frac_bits_for, quantize, threshold_ints
from forestgen.fixed.nodeword import decode_nodes, encode_nodes
from forestgen.forest.trees import TreeArrays

from helpers import gait_like, hybrid, leaf_tree, sk_trees


@pytest.fixture(scope="module")
def data():
    return gait_like()


# ---------------------------------------------------------------- thresholds: exhaustive routing


def _with_ids(tree):
    """Same tree, leaf value = its own node id (so predict_q returns the leaf reached)."""
    return TreeArrays(tree.feature, tree.threshold, tree.left, tree.right, np.arange(tree.node_count, dtype=float))


@pytest.mark.parametrize("frac_bits", [[8, 4, 4, 5], [13, 7, 7, 7], [0, 0, 0, 0]])
def test_integer_routing_equals_float_routing_for_every_int16(data, frac_bits):
    X, y = data
    rf, trees = sk_trees(X, y, n=3, depth=8)
    q = np.arange(-32768, 32768, dtype=np.int64)
    collapsed = 0
    for est, tree in zip(rf.estimators_, trees):
        fp = quantize(hybrid([([_with_ids(tree)], 1, "t")], X), input_frac_bits=frac_bits, leaf_frac_bits=0,
                      allow_collapse=True)
        collapsed += tree.node_count - fp.n_nodes
        base = fp.quantize_inputs(X[:1])[0]
        for j in np.unique(tree.feature[~tree.is_leaf]):
            Xq = np.tile(base, (q.size, 1)).astype(np.int64)
            Xq[:, j] = q
            ours = fp.predict_q(Xq)
            Xf = fp.dequantize_inputs(Xq)
            np.testing.assert_array_equal(ours, est.apply(Xf.astype(np.float32)))
            np.testing.assert_array_equal(ours, tree.apply(Xf))
    if frac_bits[0] == 13:  # hip angle ±25 deg in Q2.13 overflows: nodes must have been collapsed
        assert collapsed > 0


def test_threshold_floor_is_exact_at_and_around_representable_points():
    f = np.array([8])
    for t, expect in [(3 / 256, 3), (3 / 256 - 1e-12, 2), (-2.5 / 256, -3), (-3 / 256, -3), (0.0, 0), (-1e-300, -1)]:
        tree = TreeArrays(np.array([0, -2, -2], np.int32), np.array([t, -2, -2.0]), np.array([1, -1, -1], np.int32),
                          np.array([2, -1, -1], np.int32), np.zeros(3))
        T = int(threshold_ints(tree, f)[0])
        assert T == expect
        assert (T * 2.0**-8 <= t) and not ((T + 1) * 2.0**-8 <= t)


def test_stored_thresholds_can_go_both_ways_and_collapse_keeps_predictions(data):
    X, y = data
    _, trees = sk_trees(X, y, n=5, depth=6)
    with pytest.raises(QuantizationError, match=r"would collapse \d+ of \d+ nodes.*x0 \[.*Q1\.14"):
        quantize(hybrid([(trees, 1, "base")], X), input_frac_bits=[14, 6, 6, 6])  # refused by default
    fp = quantize(hybrid([(trees, 1, "base")], X), input_frac_bits=[14, 6, 6, 6], allow_collapse=True)
    assert fp.n_nodes < sum(t.node_count for t in trees)  # feature 0 range ±25 deg overflows Q1.14
    r, _, v = decode_nodes(fp.segments[0].nodes)
    assert v[r != 0].min() >= -32768 and v[r != 0].max() <= 32766
    Xq = fp.quantize_inputs(X)
    ref = fp.ir.predict(fp.dequantize_inputs(Xq))
    assert np.abs(fp.dequantize(fp.predict_q(Xq)) - ref).max() <= fp.error_bound()


def test_a_root_that_always_goes_one_way_collapses_to_a_leaf():
    tree = TreeArrays(np.array([0, -2, -2], np.int32), np.array([1e6, 0, 0.0]), np.array([1, -1, -1], np.int32),
                      np.array([2, -1, -1], np.int32), np.array([0, 0.25, -0.5]))
    X = np.array([[1.0], [-1.0]])
    fp = quantize(hybrid([([tree], 1, "t")], X), input_frac_bits=[0], leaf_frac_bits=2)
    assert fp.n_nodes == 1 and fp.predict_q([[32767], [-32768]]).tolist() == [1, 1]


# ---------------------------------------------------------------- layout


def test_layout_is_preorder_with_implicit_left_child(data):
    X, y = data
    _, trees = sk_trees(X, y, n=2, depth=5)
    # a level-order copy (children not at i+1) must be re-emitted in pre-order
    t = trees[0]
    order = [0]
    for i in order:
        if t.left[i] != -1:
            order += [int(t.left[i]), int(t.right[i])]
    new_id = np.empty(len(order), int)
    new_id[order] = np.arange(len(order))
    o = np.array(order)
    remap = lambda c: np.where(c[o] == -1, -1, new_id[np.maximum(c[o], 0)]).astype(np.int32)  # noqa: E731
    level = TreeArrays(t.feature[o], t.threshold[o], remap(t.left), remap(t.right), t.value[o])
    level.validate(4)
    fa = quantize(hybrid([([t], 1, "a")], X), X_train=X)
    fb = quantize(hybrid([([level], 1, "b")], X), X_train=X)
    np.testing.assert_array_equal(fa.segments[0].nodes, fb.segments[0].nodes)
    assert fa.max_path_nodes() == t.depth() + 1
    assert fa.with_layout("pair").table_bytes == 4 * fa.n_nodes + 4 * 1 + 28  # + sizeof(fg_segment_t)
    fh = fa.with_layout("heap")  # complete enough: depth 5 (+ the pre-root pad), no root word
    assert fa.layouts == ["pair"] and fh.layouts == ["heap"] and fh.table_bytes == 4 * 32 + 2 * 32 + 28


def _left_comb(m):
    """m internal nodes in a left chain, each with a leaf right child (pre-order ids)."""
    n = 2 * m + 1
    left = np.full(n, -1, np.int32)
    right = np.full(n, -1, np.int32)
    left[:m] = np.arange(1, m + 1)
    right[:m] = 2 * m - np.arange(m)
    feature = np.where(np.arange(n) < m, 0, -2).astype(np.int32)
    threshold = np.where(np.arange(n) < m, 3000.0 - np.arange(n), -2.0)
    return TreeArrays(feature, threshold, left, right, np.linspace(-1, 1, n))


def test_right_offset_over_4095_is_refused_with_the_fix():
    X = np.array([[-4000.0], [4000.0]])
    ok = quantize(hybrid([([_left_comb(2047)], 1, "base")], X), input_frac_bits=[0])
    assert ok.n_nodes == 4095 and ok.predict_q([[3000 - 2046]]).dtype == np.int32
    with pytest.raises(QuantizationError, match=r"segment 0 \(base\) tree 1: right-child offset 4098 exceeds 4095.*max_depth"):
        quantize(hybrid([([_left_comb(3), _left_comb(2049)], 1, "base")], X), input_frac_bits=[0])


# ---------------------------------------------------------------- inputs


def test_input_frac_bits_from_range_with_headroom():
    np.testing.assert_array_equal(input_frac_bits_for(np.array([20.0, 400.0, 0.0, 1e6, 0.5])), [9, 5, 15, 0, 14])
    np.testing.assert_array_equal(input_frac_bits_for(np.array([20.0]), headroom=1.0), [10])
    with pytest.raises(QuantizationError, match="headroom"):
        input_frac_bits_for(np.array([1.0]), headroom=0)


def test_input_format_sources_and_errors(data):
    X, y = data
    rf, trees = sk_trees(X, y, n=2, depth=3)
    assert quantize(hybrid([(trees, 1, "b")], X)).input_frac_bits.tolist() == [9, 5, 5, 6]
    assert quantize(rf, X_train=X).input_frac_bits.tolist() == [9, 5, 5, 6]
    assert quantize(rf, input_frac_bits=[1, 2, 3, 4]).input_frac_bits.tolist() == [1, 2, 3, 4]
    with pytest.raises(QuantizationError, match="X_train .* or input_frac_bits"):
        quantize(rf)
    with pytest.raises(QuantizationError, match="0..15"):
        quantize(rf, input_frac_bits=[16, 0, 0, 0])
    with pytest.raises(QuantizationError, match="4 integers"):
        quantize(rf, input_frac_bits=[1, 2])
    with pytest.raises(DataError, match="NaN"):
        quantize(rf, X_train=np.full((3, 4), np.nan))


def test_quantize_inputs_rounds_half_to_even_and_saturates(data):
    X, y = data
    rf, _ = sk_trees(X, y, n=1, depth=2)
    fp = quantize(rf, input_frac_bits=[1, 0, 0, 0])
    q = fp.quantize_inputs([[0.25, 0.5, 1.5, -2.5], [1e9, -1e9, 32767.4, -32768.6]])
    assert q.dtype == np.int16
    assert q.tolist() == [[0, 0, 2, -2], [32767, -32768, 32767, -32768]]
    with pytest.raises(DataError, match="leaves its Q14.1 range"):
        fp.quantize_inputs([[1e9, 0, 0, 0]], strict=True)
    with pytest.raises(DataError, match="NaN"):
        fp.quantize_inputs([[np.nan, 0, 0, 0]])
    with pytest.raises(DataError, match="4 features"):
        fp.quantize_inputs([[0, 0]])
    with pytest.raises(DataError, match="int16 range"):
        fp.predict_q([[40000, 0, 0, 0]])


# ---------------------------------------------------------------- leaves, accumulator, output


def test_leaf_format_is_the_largest_that_fits(data):
    X, y = data
    rf, trees = sk_trees(X, y, n=3, depth=4)
    fp = quantize(rf, X_train=X)
    peak = max(np.abs(t.value[t.is_leaf]).max() for t in trees)
    assert fp.leaf_frac_bits == min(14, int(np.floor(np.log2(32767 / peak))))
    assert fp.output_frac_bits == fp.leaf_frac_bits
    with pytest.raises(QuantizationError, match="leaf_frac_bits=14: max"):
        quantize(_scaled(trees, 4.0, X), leaf_frac_bits=14)


def _scaled(trees, k, X):
    return hybrid([([TreeArrays(t.feature, t.threshold, t.left, t.right, t.value * k) for t in trees], 1, "s")], X)



def test_accumulator_overflow_is_proven_at_quantize_time():
    X = np.zeros((2, 1))
    big = hybrid([([leaf_tree(1.0)] * 200, 60000, "heavy")], X)
    with pytest.raises(QuantizationError, match=r"accumulator bound 2·Σ w·n·max\|leaf\| \+ W = \d+"):
        quantize(big, leaf_frac_bits=14)
    assert quantize(big).leaf_frac_bits == 6  # 2·200·60000·2^6 + W < 2^31 <= 2·200·60000·2^7
    with pytest.raises(QuantizationError, match="no leaf Q format fits"):
        quantize(hybrid([([leaf_tree(30000.0)] * 300, 65535, "x")], X))
    with pytest.raises(QuantizationError, match="int32 accumulator overflow"):
        FixedPointForest.from_words([(encode_nodes([0] * 300, [0] * 300, [30000] * 300), np.arange(300), 65535)], [0], 0)


def test_output_rounding_is_floor_half_up_for_negative_and_ties():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n_seg = rng.integers(1, 4)
        segs = []
        for _s in range(n_seg):
            leaves = rng.integers(-40, 40, size=rng.integers(1, 5))
            nodes = encode_nodes(np.zeros(leaves.size), np.zeros(leaves.size), leaves)
            segs.append((nodes, np.arange(leaves.size), int(rng.integers(1, 4)), leaves))
        fp = FixedPointForest.from_words([s[:3] for s in segs], [0], 0)
        acc = sum(w * int(lv.sum()) for _, _, w, lv in segs)
        W = sum(w * lv.size for _, _, w, lv in segs)
        expect = int(np.floor(Fraction(acc, W) + Fraction(1, 2)))
        assert fp.predict_q([[0]]).tolist() == [expect]
    two = FixedPointForest.from_words([(encode_nodes([0, 0], [0, 0], [-3, 0]), [0, 1], 1)], [0], 0)
    assert two.predict_q([[0]]).tolist() == [-1]  # -1.5 -> -1 (half up)
    two = FixedPointForest.from_words([(encode_nodes([0, 0], [0, 0], [-5, 0]), [0, 1], 1)], [0], 0)
    assert two.predict_q([[0]]).tolist() == [-2]  # -2.5 -> -2


def test_error_bound_holds_and_real_error_is_reported(data):
    X, y = data
    rf, _ = sk_trees(X, y, n=20, depth=8)
    fp = quantize(rf, X_train=X)
    Xq = fp.quantize_inputs(X)
    err = np.abs(fp.dequantize(fp.predict_q(Xq)) - rf.predict(fp.dequantize_inputs(Xq)))
    assert fp.error_bound() == 2.0**-fp.leaf_frac_bits
    assert err.max() <= fp.error_bound() and err.max() > 0


# ---------------------------------------------------------------- speed, identity, words


def test_predict_q_handles_800_trees(data):
    X, y = data
    _, trees = sk_trees(X[:200], y[:200], n=100, depth=10)
    model = hybrid([(trees, 1, f"s{k}") for k in range(8)], X)
    fp = quantize(model)
    assert fp.n_trees == 800
    Xq = fp.quantize_inputs(np.tile(X, (5, 1)))  # 2000 rows
    yq = fp.predict_q(Xq)
    np.testing.assert_array_equal(yq.reshape(5, -1), np.tile(yq[:len(X)], (5, 1)))  # same rows, same outputs
    assert yq.dtype == np.int32 and yq.shape == (2000,)


def test_from_words_round_trip_and_hash(data):
    X, y = data
    _, trees = sk_trees(X, y, n=4, depth=5)
    fp = quantize(hybrid([(trees[:3], 1, "base"), (trees[3:], 2, "u1")], X))
    again = FixedPointForest.from_words([(s.nodes, s.roots, s.weight, s.label) for s in fp.segments],
                                        fp.input_frac_bits, fp.leaf_frac_bits)
    Xq = fp.quantize_inputs(X)
    np.testing.assert_array_equal(again.predict_q(Xq), fp.predict_q(Xq))
    assert again.model_hash == fp.model_hash and len(fp.model_hash) == 64
    assert again.max_path_nodes() == fp.max_path_nodes() == sum(t.depth() + 1 for t in trees)
    other = FixedPointForest.from_words([(s.nodes, s.roots, s.weight) for s in fp.segments],
                                        fp.input_frac_bits + 1, fp.leaf_frac_bits)
    assert other.model_hash != fp.model_hash
    m = fp.to_manifest()
    assert m["bytes_per_node"] == 4 and m["table_bytes"] == fp.table_bytes and m["model_hash"] == fp.model_hash
    assert [s["weight"] for s in m["segments"]] == [1, 2] and m["features"][0]["frac_bits"] == 9


@pytest.mark.parametrize(
    "nodes, roots, match",
    [
        (encode_nodes([2, 0], [0, 0], [5, 1]), [0], "past the node table"),
        (encode_nodes([1, 0, 0], [0, 0, 0], [5, 1, 2]), [0], "offset is 1"),
        (encode_nodes([2, 0, 0], [3, 0, 0], [5, 1, 2]), [0], "feature index"),
        (encode_nodes([0], [0], [1]), [4], "root index"),
        (encode_nodes([0], [0], [1]), [], "non-empty"),
    ],
)
def test_from_words_refuses_corrupt_tables(nodes, roots, match):
    with pytest.raises(ModelFormatError, match=match):
        FixedPointForest.from_words([(nodes, roots, 1)], [0, 0], 0)


def test_from_words_refuses_shared_nodes():
    nodes = encode_nodes([2, 0, 0], [0, 0, 0], [0, 1, 2])
    with pytest.raises(ModelFormatError, match="shared"):
        FixedPointForest.from_words([(nodes, [0, 0, 0], 1)], [0], 0)
