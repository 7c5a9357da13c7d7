"""The pair layout (forestgen.fixed.pair): exact inverse of the pre-order words, same outputs on every
input, strict validation of hand-broken tables, fallback to pre-order where it cannot apply."""

import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor

from forestgen.core.errors import ModelFormatError, QuantizationError
from forestgen.fixed.fixedpoint import FixedPointForest, quantize
from forestgen.fixed.nodeword import SegmentTables, encode_nodes
from forestgen.fixed.pair import PAIR_LEAF_F, pair_check, pair_decode, pair_encode, walk_levels

from helpers import edge_rows


@pytest.fixture(scope="module")
def forest():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(500, 5)) * [1, 50, 200, 5, 30]
    y = np.sin(X[:, 0]) + X[:, 1] / 50 + 0.1 * rng.normal(size=500)
    a = RandomForestRegressor(9, max_depth=7, random_state=0).fit(X, y)  # odd tree count: the lone last tree
    b = RandomForestRegressor(6, max_depth=3, min_samples_leaf=40, random_state=1).fit(X, y)  # mixed depths
    return quantize([a, b], X_train=X, layout="pair"), X  # heap trees: tests/fixed/test_heap_layout.py



def test_pair_tables_round_trip_and_walk_like_preorder(forest):
    fp, _ = forest
    assert fp.layouts == ["pair", "pair"]
    pre = fp.with_layout("preorder")
    assert pre.layouts == ["preorder", "preorder"] and pre.model_hash == fp.model_hash
    for seg, tab in zip(fp.segments, fp.tables):
        nodes, roots = pair_decode(tab.nodes, tab.roots)
        np.testing.assert_array_equal(nodes, seg.nodes)
        np.testing.assert_array_equal(roots, seg.roots)
        assert tab.nodes.size == seg.n_nodes and tab.roots.size == seg.n_trees  # no padding: same bytes
    Xq = edge_rows(fp, np.random.default_rng(1))
    np.testing.assert_array_equal(fp.segment_sums(Xq), pre.segment_sums(Xq))


def test_extreme_words_convert_exactly():
    # thresholds -32768 and 32767 (always left), leaves -32768 and 32767, 15 features (slot 14 used)
    nodes = encode_nodes([2, 0, 2, 0, 0], [14, 0, 3, 0, 0], [-32768, -32768, 32767, 32767, 0])
    fp = FixedPointForest.from_words([(nodes, [0], 1)], [0] * 15, 0, layout="pair")
    assert fp.layouts == ["pair"]
    Xq = np.zeros((4, 15), np.int16)
    Xq[:, 14] = [-32768, -32767, 0, 32767]
    Xq[:, 3] = [0, 32767, -32768, 32767]
    ref = fp.with_layout("preorder").segment_sums(Xq)
    np.testing.assert_array_equal(fp.segment_sums(Xq), ref)
    assert ref[0].tolist() == [-32768, 32767, 32767, 32767]


def test_sixteen_features_fall_back_to_preorder():
    nodes = encode_nodes([2, 0, 0], [15, 0, 0], [5, 1, 2])
    fp = FixedPointForest.from_words([(nodes, [0], 1)], [0] * 16, 0)
    assert fp.layouts == ["preorder"]
    with pytest.raises(QuantizationError, match="16 features > 15"):
        fp.with_layout("pair")
    with pytest.raises(QuantizationError, match="unknown node layout"):
        fp.with_layout("heap2")


def test_walk_levels_pair_depths_rounded_up_to_even():
    assert walk_levels(np.array([1, 3, 6, 6, 9])).tolist() == [4, 4, 6, 6, 10]
    assert walk_levels(np.array([0])).tolist() == [2]


def _broken(tab: SegmentTables, k: int, word: int | None = None, roots=None) -> SegmentTables:
    nodes = tab.nodes.copy()
    if word is not None:
        nodes[k] = word
    return SegmentTables("pair", nodes, tab.roots if roots is None else np.asarray(roots, np.uint32))


def test_pair_check_refuses_every_broken_table(forest):
    fp, _ = forest
    tab = fp.tables[0]
    n0 = int(np.sort(tab.roots >> 8)[1])  # size of the first tree in nodes[]
    w = tab.nodes.astype(np.int64)
    root = int(w[0])
    leaf = int(np.nonzero((w[:n0] & 0xF) == PAIR_LEAF_F)[0][0])
    assert root >> 20 == 1 and (w[1:3] & 0xF != PAIR_LEAF_F).all()  # root's children 1, 2 are internal
    cases = {
        "outside its tree": _broken(tab, 0, (root & 0xFFFFF) | ((n0 - 1) << 20)),
        "point to itself": _broken(tab, leaf, (int(w[leaf]) & 0xFFFFF) | (((leaf + 1) % n0) << 20)),
        "feature index": _broken(tab, 0, (root & ~0xF) | 5),
        "reached twice": _broken(tab, 2, (int(w[2]) & 0xFFFFF) | (int(w[1]) >> 20 << 20)),  # 1 and 2 share children
        "level counts": _broken(tab, 0, roots=tab.roots ^ 2),
        "tile the node table": _broken(tab, 0, roots=tab.roots + (1 << 8)),
        "unreachable": _broken(tab, 0, (root & 0xFFFFF) | (int(w[1]) >> 20 << 20)),  # root adopts 1's children
    }
    pair_check(tab, fp.n_features, "ok")
    for why, bad in cases.items():
        with pytest.raises(ModelFormatError, match=why):
            pair_check(bad, fp.n_features, "t")


def test_cycle_through_a_child_is_refused():
    nodes = encode_nodes([2, 0, 0], [1, 0, 0], [5, 1, 2])
    tab = pair_encode(nodes, np.array([0], np.uint32), np.array([2]))
    bad = tab.nodes.copy()
    bad[1] = (1 << 20) | (7 << 4) | 1  # the left child becomes internal with children 1 (itself) and 2
    with pytest.raises(ModelFormatError, match="reached twice"):
        pair_check(SegmentTables("pair", bad, tab.roots), 2, "t")
