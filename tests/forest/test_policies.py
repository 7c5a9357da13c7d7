"""Update policies: triggers, shapes, drops, budgets, composition, spec strings."""

import numpy as np
import pytest

from forestgen.forest.hybrid import Segment
from forestgen.forest.policies import (
    DEFAULT_ZETA,
    AlwaysUpdate,
    Compose,
    Consolidate,
    DropMostRedundant,
    DropOldest,
    NodeBudget,
    PolicyError,
    SegmentShape,
    ThresholdPolicy,
    TreeBudget,
    WeightedSegments,
    as_policy,
    consolidation,
    policy_from_spec,
    pool_strides,
)
from forestgen.forest.trees import TreeArrays


def _stump(n_nodes: int = 1) -> TreeArrays:
    """A valid chain tree with ``n_nodes`` (odd) nodes: node 2i splits into leaf 2i+1 and node 2i+2."""
    left = np.full(n_nodes, -1, dtype=np.int32)
    right = np.full(n_nodes, -1, dtype=np.int32)
    internal = np.arange(0, n_nodes - 1, 2)
    left[internal], right[internal] = internal + 1, internal + 2
    return TreeArrays(np.zeros(n_nodes, np.int32), np.zeros(n_nodes), left, right, np.zeros(n_nodes))


def _seg(seq: int, n_trees: int, weight: int = 1, nodes_per_tree: int = 1) -> Segment:
    label = "base" if seq == 0 else f"update-{seq}"
    return Segment([_stump(nodes_per_tree) for _ in range(n_trees)], weight, label, seq)


def _no_means():
    raise AssertionError("segment predictions are not needed by this policy")


def test_threshold_and_always():
    assert ThresholdPolicy(0.9).should_update(0.89)[0]
    assert not ThresholdPolicy(0.9).should_update(0.9)[0]
    assert not ThresholdPolicy(0.9).should_update(0.95)[0]
    assert ThresholdPolicy(1.0).should_update(0.999)[0]
    assert AlwaysUpdate().should_update(1.0)[0]
    assert "ζ" in ThresholdPolicy(0.9).should_update(0.95)[1]
    assert Compose(WeightedSegments(20, 5)).trigger == ThresholdPolicy(DEFAULT_ZETA)
    assert as_policy(None) == ThresholdPolicy(DEFAULT_ZETA)


def test_weighted_segments_shape():
    assert WeightedSegments(20, 5).segment_shape(100, 10) == SegmentShape(20, 10, 5)
    assert WeightedSegments(20, 5, max_depth=8).segment_shape(100, 10) == SegmentShape(20, 8, 5)
    assert ThresholdPolicy(0.9).segment_shape(100, 10) == SegmentShape(100, 10, 1)


def test_drop_oldest_keeps_newest_updates_and_base():
    segs = [_seg(0, 10), _seg(1, 5), _seg(2, 5), _seg(4, 5), _seg(5, 5)]
    out = DropOldest(2).settle(segs, 5, _no_means)
    assert out.accepted and [s.seq for s in out.segments] == [0, 4, 5]
    assert out.dropped_seqs == (1, 2)
    assert "dropped update-1" in out.reason
    out = DropOldest(1).settle(segs[:1] + segs[-1:], 5, _no_means)  # only base + new: nothing to drop
    assert out.accepted and out.dropped_seqs == ()


def test_tree_budget_refuses_without_drop_rule():
    segs = [_seg(0, 100), _seg(1, 100), _seg(2, 100)]
    out = TreeBudget(250).settle(segs, 2, _no_means)
    assert not out.accepted and out.segments == segs and out.dropped_seqs == ()
    assert "tree budget 250 exceeded (300 trees)" in out.reason and "refused" in out.reason
    assert TreeBudget(300).settle(segs, 2, _no_means).accepted


def test_tree_budget_with_drop_rule_drops_until_it_fits():
    segs = [_seg(0, 100), _seg(1, 20), _seg(2, 20), _seg(3, 20), _seg(4, 20)]
    out = (TreeBudget(150) & DropOldest(10)).settle(segs, 4, _no_means)
    assert out.accepted and [s.seq for s in out.segments] == [0, 3, 4]
    assert out.dropped_seqs == (1, 2) and "tree budget 150 exceeded" in out.reason
    out = (TreeBudget(110) & DropOldest(10)).settle(segs, 4, _no_means)  # base + new = 120 > 110
    assert not out.accepted and out.segments == segs
    assert "only base + new segment" in out.reason


def test_node_budget_counts_nodes():
    segs = [_seg(0, 2, nodes_per_tree=7), _seg(1, 2, nodes_per_tree=5), _seg(2, 2, nodes_per_tree=5)]
    assert NodeBudget(34).settle(segs, 2, _no_means).accepted  # 14 + 10 + 10
    out = NodeBudget(33).settle(segs, 2, _no_means)
    assert not out.accepted and "node budget 33 exceeded (34 nodes)" in out.reason
    out = Compose(NodeBudget(33), DropOldest(5)).settle(segs, 2, _no_means)
    assert out.accepted and out.dropped_seqs == (1,)


def test_drop_most_redundant_drops_the_copy():
    x = np.linspace(0, 1, 50)
    segs = [_seg(0, 10), _seg(1, 10), _seg(2, 10), _seg(3, 10)]
    means = {0: np.sin(6 * x), 1: np.cos(9 * x), 2: np.sin(6 * x) + 0.01 * x, 3: np.cos(3 * x)}
    calls = []

    def seg_means():
        calls.append(1)
        return means

    out = DropMostRedundant(2).settle(segs, 3, seg_means)
    # update-2 duplicates the base: it correlates most with the mean of the rest
    assert out.accepted and out.dropped_seqs == (2,) and calls
    means[2] = np.full(50, 0.3)  # a constant segment is fully redundant
    means[1] = np.sin(6 * x)
    assert DropMostRedundant(2).settle(segs, 3, lambda: means).dropped_seqs == (2,)


def test_redundancy_uses_weighted_mean_of_rest():
    x = np.linspace(0, 1, 40)
    a, b = np.sin(5 * x), np.cos(7 * x)
    # base pulls towards a, heavy update-2 towards b; update-1 ~ b is redundant only with the weight
    segs = [_seg(0, 10), _seg(1, 10), _seg(2, 10, weight=50), _seg(3, 10)]
    means = {0: a, 1: b + 0.05 * a, 2: b, 3: a + 0.05 * b}
    assert DropMostRedundant(2).settle(segs, 3, lambda: means).dropped_seqs == (1,)


def test_compose_rules_and_operator():
    pol = ThresholdPolicy(0.9) & WeightedSegments(20, 5) & TreeBudget(600) & DropOldest(3)
    assert isinstance(pol, Compose) and len(pol.rules) == 4
    assert pol == Compose(ThresholdPolicy(0.9), WeightedSegments(20, 5), TreeBudget(600), DropOldest(3))
    assert pol.segment_shape(100, 10) == SegmentShape(20, 10, 5)
    assert pol.should_update(0.5)[0] and not pol.should_update(0.95)[0]
    with pytest.raises(PolicyError, match="only one trigger"):
        ThresholdPolicy(0.9) & AlwaysUpdate()
    with pytest.raises(PolicyError, match="only one drop"):
        Compose(DropOldest(2), DropMostRedundant(2))
    with pytest.raises(PolicyError):
        ThresholdPolicy(0.9) & 3


@pytest.mark.parametrize(
    "spec",
    [
        "threshold:0.95",
        "always",
        "weighted:20x5",
        "weighted:20x5d8",
        "threshold:0.95,weighted:20x5,tree-budget:600,drop-oldest:3",
        "always,node-budget:40000,drop-redundant:4",
        "threshold:1.0,consolidate:3",
        "always,weighted:50x2d8,consolidate:4r256,node-budget:60000",
    ],
)
def test_spec_round_trip(spec):
    pol = policy_from_spec(spec)
    assert pol.spec == spec
    assert policy_from_spec(pol.spec) == pol


def test_spec_values():
    pol = policy_from_spec("threshold:0.8, weighted:10x3 ,tree-budget:300")
    assert pol == Compose(ThresholdPolicy(0.8), WeightedSegments(10, 3), TreeBudget(300))
    assert policy_from_spec("weighted:20") == WeightedSegments(20, 1)


@pytest.mark.parametrize(
    "spec, match",
    [
        ("", "empty"),
        ("sometimes", "unknown policy rule"),
        ("threshold", "missing or extra"),
        ("always:3", "missing or extra"),
        ("threshold:abc", "bad argument"),
        ("tree-budget:0", "positive integer"),
        ("weighted:20x0", "positive integer"),
        ("weighted:20x70000", "uint16"),
        ("drop-oldest:-1", "positive integer"),
        ("threshold:nan", "finite"),
        ("threshold:0.9,always", "only one trigger"),
        ("consolidate:0", "positive integer"),
        ("consolidate:3r5", "fewer than 2 per stride"),
        ("drop-oldest:1,consolidate:3", "only one drop rule"),
    ],
)
def test_bad_specs(spec, match):
    with pytest.raises(PolicyError, match=match):
        policy_from_spec(spec)


def test_as_policy_rejects_other_types():
    with pytest.raises(PolicyError, match="policy must be"):
        as_policy(0.95)
    assert as_policy("always") == AlwaysUpdate()


def test_consolidate_drops_every_earlier_update_and_bounds_the_segment():
    pol = policy_from_spec("threshold:1.0,consolidate:3")
    assert consolidation(pol) == Consolidate(3) and consolidation(ThresholdPolicy(0.9)) is None
    segs = [_seg(0, 4), _seg(1, 2), _seg(2, 2), _seg(3, 2)]
    out = pol.settle(segs, 3, _no_means)
    assert out.accepted and [s.seq for s in out.segments] == [0, 3] and out.dropped_seqs == (1, 2)
    assert Consolidate.max_nodes(100, 10, 256) == 100 * 511 and Consolidate.max_nodes(100, 6, 256) == 100 * 127
    assert Consolidate(3, 256).row_cap(None) == 256 and Consolidate(3).row_cap(256) == 256
    assert Consolidate(3, 600).row_cap(256) == 256 and Consolidate(3).row_cap(None) is None


def test_pool_strides_keeps_everything_or_an_even_share_of_each_stride():
    a = (np.arange(20.0).reshape(10, 2), np.arange(10.0))
    b = (100 + np.arange(12.0).reshape(6, 2), 100 + np.arange(6.0))
    X, y = pool_strides([a, b])
    assert X.shape == (16, 2) and y.tolist() == list(range(10)) + [100 + v for v in range(6)]
    X, y = pool_strides([a, b], max_rows=8)
    assert y.tolist() == [0.0, 3.0, 6.0, 9.0, 100.0, 102.0, 103.0, 105.0]  # 4 each, first and last included
    assert np.array_equal(X[:, 1] - 1, X[:, 0]) and len(y) <= 8
    with pytest.raises(PolicyError, match="keep fewer strides"):
        pool_strides([a, b, a, b, a], max_rows=8)
