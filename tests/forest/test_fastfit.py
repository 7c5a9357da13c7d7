"""fastfit: scikit-learn CART semantics, bootstrap forests, speed."""


import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor
from sklearn.metrics import r2_score
from sklearn.tree import DecisionTreeRegressor

from forestgen.core.errors import DataError, ForestgenError
from forestgen.forest.fastfit import fit_forest, resolve_max_features
from forestgen.forest.trees import pack, predict_packed


def _data(seed: int, n: int = 200, p: int = 4, noise: float = 0.3):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, p)) * np.array([1.0, 30.0, 200.0, 0.5])[:p]  # deg, deg/s-like scales
    y = np.sin(X[:, 0]) + (X[:, 1] / 30.0 if p > 1 else 0) + noise * rng.normal(size=n)
    return X, y, rng


def _forest_mean(trees, X):
    return predict_packed(pack(trees), X).mean(axis=1)


@pytest.mark.parametrize("depth", [1, 3, 6, 10])
def test_single_feature_equals_sklearn_tree_exactly(depth):
    X, y, rng = _data(depth, p=1)
    ours = fit_forest(X, y, 1, depth, rng, bootstrap=False)[0]
    ref = DecisionTreeRegressor(max_depth=depth).fit(X, y)
    Xt = rng.normal(size=(2000, 1)) * 1.5
    ours.validate(1)
    assert ours.node_count == ref.tree_.node_count
    assert ours.depth() == ref.get_depth()
    # Same thresholds (bit for bit): the split points are computed as scikit-learn does.
    internal = ours.left != -1
    assert np.array_equal(np.sort(ours.threshold[internal]), np.sort(ref.tree_.threshold[ref.tree_.children_left != -1]))
    for Z in (X, Xt):
        np.testing.assert_allclose(ours.predict(Z), ref.predict(Z), rtol=0, atol=1e-12)


def test_multi_feature_train_partition_equals_sklearn():
    """With several features, equal-gain partitions (tiny nodes) are broken by scikit-learn's random
    feature order; the training partition, node count and leaf values must still be identical."""
    for seed in range(3):
        X, y, rng = _data(seed)
        ours = fit_forest(X, y, 1, 10, rng, bootstrap=False)[0]
        ref = DecisionTreeRegressor(max_depth=10, random_state=seed).fit(X, y)
        assert ours.node_count == ref.tree_.node_count
        np.testing.assert_allclose(ours.predict(X), ref.predict(X), rtol=0, atol=1e-12)
        leaf_o = np.sort(ours.value[ours.left == -1])
        leaf_r = np.sort(ref.tree_.value.ravel()[ref.tree_.children_left == -1])
        np.testing.assert_allclose(leaf_o, leaf_r, rtol=0, atol=1e-12)


def test_multi_feature_equals_sklearn_on_test_points_when_sklearn_is_order_independent():
    """Where scikit-learn's own result does not depend on its feature order (5 random_states agree
    on random test points), ours must equal it on those test points."""
    checked = 0
    for seed in range(8):
        for depth, msl in ((2, 1), (4, 1), (8, 8), (10, 5)):
            X, y, rng = _data(100 + seed)
            Xt = rng.normal(size=(1000, 4)) * np.array([1.5, 45.0, 300.0, 0.75])
            refs = [DecisionTreeRegressor(max_depth=depth, min_samples_leaf=msl, random_state=r).fit(X, y).predict(Xt)
                    for r in range(5)]
            if any(np.abs(refs[0] - r).max() > 1e-12 for r in refs[1:]):
                continue
            ours = fit_forest(X, y, 1, depth, rng, bootstrap=False, min_samples_leaf=msl)[0]
            np.testing.assert_allclose(ours.predict(Xt), refs[0], rtol=0, atol=1e-12)
            checked += 1
    assert checked >= 20  # 26 of 32 cases are order-independent with these seeds


def test_min_samples_leaf_and_depth_respected():
    X, y, rng = _data(3)
    for tree in fit_forest(X, y, 10, 10, rng, min_samples_leaf=5):
        tree.validate(4)
        assert tree.depth() <= 10
        leaves = tree.apply(X)
        distinct_rows_per_leaf = np.bincount(leaves, minlength=tree.node_count)[tree.left == -1]
        # in-bag distinct rows >= 5; with out-of-bag rows the count on X can only be larger
        assert distinct_rows_per_leaf.min() >= 5


def test_bootstrap_forest_comparable_to_random_forest():
    X, y, rng = _data(7, n=400)
    Xtr, ytr, Xva, yva = X[:200], y[:200], X[200:], y[200:]
    ours = fit_forest(Xtr, ytr, 100, 10, rng)
    ref = RandomForestRegressor(100, max_depth=10, random_state=0).fit(Xtr, ytr)
    mse_o = np.mean((_forest_mean(ours, Xtr) - ytr) ** 2)
    mse_r = np.mean((ref.predict(Xtr) - ytr) ** 2)
    r2_o, r2_r = r2_score(yva, _forest_mean(ours, Xva)), r2_score(yva, ref.predict(Xva))
    assert 0.7 * mse_r < mse_o < 1.3 * mse_r
    assert abs(r2_o - r2_r) < 0.03
    # trees differ from each other (bootstrap) and the same seed reproduces the forest
    assert len({t.node_count for t in ours}) > 1
    again = fit_forest(Xtr, ytr, 100, 10, np.random.default_rng(5))
    same = fit_forest(Xtr, ytr, 100, 10, np.random.default_rng(5))
    assert all(np.array_equal(a.threshold, b.threshold) for a, b in zip(again, same))


def test_max_features_draws_subsets():
    X, y, rng = _data(11)
    trees = fit_forest(X, y, 30, 6, rng, max_features=1)
    used = {int(f) for t in trees for f in t.feature[t.left != -1]}
    assert used == {0, 1, 2, 3}  # a single feature per node, drawn at random
    all_f = fit_forest(X, y, 30, 6, rng, bootstrap=False)
    preds = predict_packed(pack(all_f), X)  # no randomness left: every tree partitions X alike
    np.testing.assert_allclose(preds, preds[:, :1].repeat(30, axis=1), rtol=0, atol=1e-12)
    assert resolve_max_features("sqrt", 16) == 4 and resolve_max_features(0.5, 4) == 2
    assert resolve_max_features(None, 4) == 4 and resolve_max_features(3, 4) == 3


def test_constant_target_and_constant_feature_give_leaves():
    X = np.column_stack([np.ones(50), np.arange(50.0)])
    trees = fit_forest(X, np.full(50, 2.5), 3, 10, 0)
    assert all(t.node_count == 1 and t.value[0] == 2.5 for t in trees)
    y = np.arange(50.0) % 7
    tree = fit_forest(X, y, 1, 3, 0, bootstrap=False)[0]
    assert set(tree.feature[tree.left != -1]) == {1}  # feature 0 is constant: never split on


def test_close_float32_values_count_as_ties():
    """Values closer than scikit-learn's 1e-7 are not split apart (FEATURE_THRESHOLD)."""
    x = np.array([0.1, 0.1 + 5e-8, 0.3, 0.3 + 5e-8], dtype=np.float32).astype(np.float64)
    y = np.array([0.0, 1.0, 2.0, 3.0])
    ours = fit_forest(x[:, None], y, 1, 3, 0, bootstrap=False)[0]
    ref = DecisionTreeRegressor(max_depth=3).fit(x[:, None], y)
    assert ours.node_count == ref.tree_.node_count == 3
    np.testing.assert_allclose(ours.predict(x[:, None]), ref.predict(x[:, None]))


@pytest.mark.parametrize(
    "X, y, kwargs, err",
    [
        (np.zeros((0, 3)), np.zeros(0), {}, DataError),
        (np.array([[np.nan, 1.0], [0.0, 1.0]]), np.zeros(2), {}, DataError),
        (np.zeros((3, 2)), np.array([0.0, np.inf, 1.0]), {}, DataError),
        (np.zeros((3, 2)), np.zeros(4), {}, DataError),
        (np.zeros((3, 2)), np.zeros(3), {"n_trees": 0}, ForestgenError),
        (np.zeros((3, 2)), np.zeros(3), {"min_samples_leaf": 0}, ForestgenError),
        (np.zeros((3, 2)), np.zeros(3), {"max_features": 3}, ForestgenError),
        (np.zeros((3, 2)), np.zeros(3), {"max_depth": -1}, ForestgenError),
    ],
)
def test_bad_input(X, y, kwargs, err):
    args = {"n_trees": 2, "max_depth": 3, "rng": 0, **kwargs}
    with pytest.raises(err):
        fit_forest(X, y, **args)
