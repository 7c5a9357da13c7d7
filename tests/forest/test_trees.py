"""TreeArrays: scikit-learn routing, depth, validation, packed prediction."""

import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor
from sklearn.tree import DecisionTreeRegressor

from forestgen.core.errors import ModelFormatError
from forestgen.forest.trees import TreeArrays, from_sklearn, pack, predict_packed


@pytest.fixture(scope="module")
def forest():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(400, 3)).astype(np.float32)
    y = np.sin(X[:, 0]) + X[:, 1] * X[:, 2]
    return RandomForestRegressor(n_estimators=7, max_depth=None, random_state=0).fit(X, y), rng.normal(size=(300, 3))


def test_apply_predict_and_depth_match_sklearn(forest):
    rf, Xt = forest
    for est in rf.estimators_:
        t = from_sklearn(est)
        t.validate(3)
        np.testing.assert_array_equal(t.apply(Xt), est.apply(Xt.astype(np.float32)))
        np.testing.assert_array_equal(t.predict(Xt), est.predict(Xt))
        assert t.depth() == est.get_depth()
    single = from_sklearn(DecisionTreeRegressor().fit([[0.0]], [1.0]))
    assert single.depth() == 0 and single.n_leaves == 1


def test_packed_prediction_equals_each_tree(forest):
    rf, Xt = forest
    trees = [from_sklearn(e) for e in rf.estimators_]
    per_tree = predict_packed(pack(trees), Xt)
    assert per_tree.shape == (300, 7)
    for j, e in enumerate(rf.estimators_):
        np.testing.assert_array_equal(per_tree[:, j], e.predict(Xt))
    np.testing.assert_allclose(per_tree.mean(axis=1), rf.predict(Xt), rtol=0, atol=1e-12)


def _stump(**changes):
    base = dict(
        feature=np.array([0, -2, -2], np.int32),
        threshold=np.array([0.5, -2.0, -2.0]),
        left=np.array([1, -1, -1], np.int32),
        right=np.array([2, -1, -1], np.int32),
        value=np.array([0.0, 1.0, 2.0]),
    )
    base.update(changes)
    return TreeArrays(**base)


@pytest.mark.parametrize(
    "changes, message",
    [
        (dict(left=np.array([1, -1, 2], np.int32)), "exactly one child"),
        (dict(right=np.array([5, -1, -1], np.int32)), "out of range"),
        (dict(right=np.array([1, -1, -1], np.int32)), "shared or unreachable"),
        (dict(feature=np.array([3, -2, -2], np.int32)), "feature index"),
        (dict(threshold=np.array([np.nan, -2.0, -2.0])), "NaN or infinite"),
        (dict(value=np.array([0.0, np.inf, 2.0])), "NaN or infinite"),
        (dict(value=np.array([0.0, 1.0])), "unequal length"),
    ],
)
def test_validate_rejects_malformed_trees(changes, message):
    _stump().validate(1)
    with pytest.raises(ModelFormatError, match=message):
        _stump(**changes).validate(1)


def test_pack_rejects_empty():
    with pytest.raises(ModelFormatError):
        pack([])
