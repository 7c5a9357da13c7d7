"""ForestIR: which models convert, and the clear refusals."""

from types import SimpleNamespace

import numpy as np
import pytest
from sklearn.ensemble import (
    ExtraTreesRegressor,
    GradientBoostingRegressor,
    RandomForestClassifier,
    RandomForestRegressor,
)
from sklearn.tree import DecisionTreeRegressor

from forestgen.core.errors import ExportError, QuantizationError
from forestgen.fixed.ir import ForestIR, to_ir
from forestgen.forest.trees import TreeArrays, from_sklearn


def _data(n=300, n_features=4, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, n_features)) * 20
    return X, np.tanh(X[:, 0] / 20) + 0.01 * X[:, 1]


def _hybrid(segments, X):
    return SimpleNamespace(
        segments_=[SimpleNamespace(trees=t, weight=w, label=l) for t, w, l in segments],
        n_features_in_=X.shape[1], feature_min_=X.min(axis=0), feature_max_=X.max(axis=0),
        feature_names_in_=np.array([f"f{i}" for i in range(X.shape[1])]),
    )


def test_sklearn_models_convert_and_predict_the_same():
    X, y = _data()
    for est in (DecisionTreeRegressor(max_depth=5), RandomForestRegressor(7, max_depth=4, random_state=0),
                ExtraTreesRegressor(5, max_depth=4, random_state=0)):
        est.fit(X, y)
        ir = to_ir(est)
        assert isinstance(ir, ForestIR) and ir.n_features == 4 and len(ir.segments) == 1
        assert ir.feature_min is None and ir.feature_names == ("x0", "x1", "x2", "x3")
        np.testing.assert_allclose(ir.predict(X), est.predict(X), rtol=0, atol=1e-12)


def test_list_of_estimators_is_one_segment_each_weight_one():
    X, y = _data()
    a = RandomForestRegressor(3, max_depth=3, random_state=0).fit(X, y)
    b = DecisionTreeRegressor(max_depth=4).fit(X, y)
    ir = to_ir([a, b], feature_names=["a", "b", "c", "d"], feature_units=["deg", "deg/s", "deg/s", "deg/s"])
    assert [len(s.trees) for s in ir.segments] == [3, 1] and [s.weight for s in ir.segments] == [1, 1]
    assert ir.total_weight == 4 and ir.feature_units[1] == "deg/s"
    expected = (3 * a.predict(X) + b.predict(X)) / 4
    np.testing.assert_allclose(ir.predict(X), expected, atol=1e-12)


def test_hybrid_duck_type_keeps_weights_names_and_range():
    X, y = _data()
    rf = RandomForestRegressor(4, max_depth=3, random_state=0).fit(X, y)
    trees = [from_sklearn(t) for t in rf.estimators_]
    model = _hybrid([(trees, 1, "base"), (trees[:2], 3, "update1")], X)
    ir = to_ir(model)
    assert [s.weight for s in ir.segments] == [1, 3] and ir.segments[1].label == "update1"
    assert ir.total_weight == 4 + 6 and ir.feature_names[0] == "f0"
    np.testing.assert_array_equal(ir.feature_max, X.max(axis=0))
    per_tree = np.array([t.predict(X) for t in trees])
    np.testing.assert_allclose(ir.predict(X), (per_tree.sum(0) + 3 * per_tree[:2].sum(0)) / 10, atol=1e-12)


@pytest.mark.parametrize(
    "model, match",
    [
        (RandomForestRegressor(3), "not fitted"),
        (DecisionTreeRegressor(), "not fitted"),
        (GradientBoostingRegressor(n_estimators=3), "unsupported estimator"),
        ("a string", "unsupported model"),
        ([], "empty model"),
    ],
)
def test_refusals_export_error(model, match):
    with pytest.raises(ExportError, match=match):
        to_ir(model)


def test_classifier_and_multi_output_are_refused():
    X, y = _data()
    with pytest.raises(ExportError, match="unsupported estimator"):
        to_ir(RandomForestClassifier(2, max_depth=2).fit(X, y > 0))
    with pytest.raises(ExportError, match="multi-output"):
        to_ir(RandomForestRegressor(2, max_depth=2).fit(X, np.c_[y, y]))


def test_empty_hybrid_and_bad_names_are_refused():
    X, _ = _data()
    with pytest.raises(ExportError, match="empty model"):
        to_ir(_hybrid([], X))
    with pytest.raises(ExportError, match="empty model"):
        to_ir(_hybrid([([], 1, "base")], X))
    X2, y2 = _data()
    with pytest.raises(ExportError, match="feature names"):
        to_ir(DecisionTreeRegressor(max_depth=2).fit(X2, y2), feature_names=["a"])


def test_more_than_16_features_is_a_quantization_error():
    X, y = _data(n=100, n_features=17)
    with pytest.raises(QuantizationError, match="17 features"):
        to_ir(DecisionTreeRegressor(max_depth=2).fit(X, y))


def _stump(threshold=0.5, values=(1.0, -1.0)):
    return TreeArrays(np.array([0, -2, -2], np.int32), np.array([threshold, -2.0, -2.0]),
                      np.array([1, -1, -1], np.int32), np.array([2, -1, -1], np.int32),
                      np.array([0.0, *values]))


@pytest.mark.parametrize("tree", [_stump(values=(np.nan, 1.0)), _stump(threshold=np.inf), _stump(values=(np.inf, 0))])
def test_nan_or_inf_thresholds_and_leaves_are_refused(tree):
    X, _ = _data(n=10)
    with pytest.raises(QuantizationError, match="NaN or infinite"):
        to_ir(_hybrid([([tree], 1, "base")], X))


def test_bad_weight_is_refused():
    X, _ = _data(n=10)
    with pytest.raises(QuantizationError, match="weight 0"):
        to_ir(_hybrid([([_stump()], 0, "base")], X))
