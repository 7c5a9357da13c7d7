"""emlearn as a peer: the stand-in, its conversion, the M4 build and emulation, the timeout, ratios."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor as SkForest

from forestgen.core.errors import DataError, ExportError
from forestgen.fixed.fixedpoint import quantize
from forestgen.forest.hybrid import HybridForestRegressor, Segment
from forestgen.forest.trees import from_sklearn
from forestgen.study.peers import (
    PeerMeasurement,
    PeerTimeout,
    RandomForestRegressor,
    _build_host,
    _convert,
    _write_sources,
    compare,
    emlearn_forest_from,
    measure_emlearn,
)
from forestgen.target.measure import visited_nodes

if importlib.util.find_spec("emlearn") is None:  # not importorskip: importing emlearn changes numpy.seterr
    pytest.skip("emlearn is not installed (pip install emlearn)", allow_module_level=True)



@pytest.fixture(scope="module")
def tiny():
    """5 trees of depth 3 on 4 seeded features, quantized; held-out rows."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(500, 4)) * [10.0, 50.0, 5.0, 100.0]
    y = 0.1 * X[:, 0] + np.sin(X[:, 1] / 20.0) + 0.01 * X[:, 3]
    rf = SkForest(n_estimators=5, max_depth=3, random_state=0, n_jobs=1).fit(X[:400], y[:400])
    fp = quantize(rf, X_train=X[:400])
    return rf, fp, fp.quantize_inputs(X[400:])


def at_thresholds(standin: RandomForestRegressor, base: np.ndarray) -> np.ndarray:
    """Rows that put one feature exactly on each int16 threshold emlearn compares against."""
    rows = []
    for j, ts in enumerate(standin.thresholds_at()):
        for k, t in enumerate(ts):
            r = base[k % base.shape[0]].copy()
            r[j] = t
            rows.append(r)
    return np.array(rows, dtype=np.int16)


def off_thresholds(standin: RandomForestRegressor, Xq: np.ndarray) -> np.ndarray:
    """The rows of Xq whose features sit on no threshold (there < and <= route alike)."""
    on = np.zeros(Xq.shape[0], dtype=bool)
    for j, ts in enumerate(standin.thresholds_at()):
        on |= np.isin(Xq[:, j], ts)
    return Xq[~on]


@pytest.fixture(scope="module")
def converted(tiny, tmp_path_factory):
    """emlearn's C for the stand-in (both threshold modes), compiled on the host."""
    rf, fp, _ = tiny
    out = {}
    for mode in ("emlearn", "exact"):
        work = tmp_path_factory.mktemp(mode)
        standin = emlearn_forest_from(rf, fp, mode)
        report = _convert(standin, work, "loadable", timeout_s=60)
        assert report is not None
        _write_sources(work, fp.n_features)
        out[mode] = (standin, _build_host(work, fp.n_features), report)
    return out


# ---------------------------------------------------------------------------- the stand-in


def test_standin_is_our_model_in_the_int16_domain(tiny):
    rf, fp, Xq = tiny
    standin = emlearn_forest_from(rf, fp)
    assert type(standin).__name__ == "RandomForestRegressor" and standin.n_estimators == 5
    np.testing.assert_allclose(standin.predict(Xq), rf.predict(fp.dequantize_inputs(Xq)), rtol=0, atol=1e-12)
    tree = standin.estimators_[0].tree_
    inner = tree.children_left != -1
    src = from_sklearn(rf.estimators_[0])
    np.testing.assert_array_equal(tree.threshold[inner],
                                  src.threshold[inner] * 2.0 ** fp.input_frac_bits[src.feature[inner]])
    assert tree.value.shape == (tree.node_count, 1, 1)


def test_emlearn_accepts_standin_and_matches_off_thresholds(tiny, converted):
    rf, fp, Xq = tiny
    standin, host, report = converted["emlearn"]
    assert report["decision_nodes"] == sum(int((e.tree_.children_left != -1).sum()) for e in standin.estimators_)
    rows = off_thresholds(standin, Xq)
    assert rows.shape[0] > 50
    y = host.predict_batch(rows).view(np.float32)
    np.testing.assert_allclose(y, rf.predict(fp.dequantize_inputs(rows)), rtol=0, atol=1e-5)


def test_threshold_rows_differ_unless_exact(tiny, converted):
    rf, fp, Xq = tiny
    standin, host, _ = converted["emlearn"]
    rows = at_thresholds(standin, Xq)
    want = rf.predict(fp.dequantize_inputs(rows))
    naive = np.abs(host.predict_batch(rows).view(np.float32) - want) > 1e-5
    assert naive.sum() > 0  # emlearn's x < trunc(t) is not x <= t on the threshold itself
    ex_standin, ex_host, _ = converted["exact"]
    rows = np.concatenate([rows, at_thresholds(ex_standin, Xq)])
    want = rf.predict(fp.dequantize_inputs(rows))
    np.testing.assert_allclose(ex_host.predict_batch(rows).view(np.float32), want, rtol=0, atol=1e-5)


def test_hybrid_model_and_weighted_refusal(tiny):
    rf, fp, Xq = tiny
    trees = [from_sklearn(e) for e in rf.estimators_]
    model = HybridForestRegressor()
    model.n_features_in_ = 4
    model.segments_ = [Segment(trees[:3]), Segment(trees[3:], weight=1, label="update-1", seq=1)]
    np.testing.assert_allclose(emlearn_forest_from(model, fp).predict(Xq), emlearn_forest_from(rf, fp).predict(Xq))
    model.segments_[1].weight = 3
    with pytest.raises(ExportError, match="different weights"):
        emlearn_forest_from(model, fp)


def test_bad_inputs_are_refused(tiny):
    rf, fp, Xq = tiny
    with pytest.raises(ExportError, match="threshold_mode"):
        emlearn_forest_from(rf, fp, "round")
    with pytest.raises(ExportError, match="not the one fp was quantized from"):
        emlearn_forest_from(SkForest(n_estimators=2, max_depth=2).fit(np.zeros((4, 4)), np.arange(4.0)), fp)
    with pytest.raises(DataError, match="timeout_s"):
        measure_emlearn(rf, fp, Xq, timeout_s=0)
    with pytest.raises(DataError, match="int16"):
        measure_emlearn(rf, fp, Xq.astype(np.float64) + 0.5)
    with pytest.raises(ExportError, match="method"):
        measure_emlearn(rf, fp, Xq, method="jit")


# ---------------------------------------------------------------------------- measurement


def test_timeout_returns_peer_timeout(tiny, tmp_path):
    rf, fp, Xq = tiny
    res = measure_emlearn(rf, fp, Xq, timeout_s=0.01, workdir=tmp_path)
    assert isinstance(res, PeerTimeout) and res.timeout_s == 0.01 and res.n_trees == 5
    assert not (tmp_path / "emlm.h").exists()
    with pytest.raises(DataError, match="PeerMeasurement"):
        compare({"flash_bytes": 1, "instructions_mean": 1, "host_ns_per_row": 1}, res)


@pytest.fixture(scope="module")
def measured(tiny, tmp_path_factory):
    rf, fp, Xq = tiny
    return measure_emlearn(rf, fp, Xq, timeout_s=60, workdir=tmp_path_factory.mktemp("m4"))


@pytest.mark.target
def test_m4_build_and_emulation(tiny, measured):
    rf, fp, Xq = tiny
    m = measured
    assert isinstance(m, PeerMeasurement) and m.rows == Xq.shape[0] and m.peer.startswith("emlearn ")
    assert 0 < m.model_bytes < m.flash_bytes
    # the same trees: emlearn's node count is scikit-learn's, its walk a few instructions per visited node
    assert m.decision_nodes == sum(int((e.tree_.children_left >= 0).sum()) for e in rf.estimators_)
    assert m.leaves <= sum(int(e.tree_.n_leaves) for e in rf.estimators_)
    visited = visited_nodes(fp, Xq)
    assert 4 * visited.mean() <= m.instructions_mean <= 40 * visited.mean()
    assert m.instructions_mean <= m.instructions_worst <= 40 * visited.max()
    assert m.instructions_mean <= m.cycles_typical <= 3 * m.instructions_mean  # M4: 1..3 cycles per instruction
    assert 0 < m.host_ns_per_row < 1e5 and m.convert_seconds > 0
    # held-out rows never sit exactly on a threshold: emlearn == ours within the leaf rounding
    assert m.n_differ == 0 and m.n_differ_float == 0 and m.max_abs_diff <= m.tolerance


@pytest.mark.target
def test_compare_ratios(measured):
    ours = {"flash_bytes": 1000, "model_bytes": 100, "instructions_mean": 200.0, "host_ns_per_row": 10.0}
    r = compare(ours, measured)
    assert r["flash_bytes_ratio"] == pytest.approx(measured.flash_bytes / 1000)
    assert r["model_bytes_ratio"] == pytest.approx(measured.model_bytes / 100)
    assert r["instructions_mean_ratio"] == pytest.approx(measured.instructions_mean / 200.0)
    assert r["host_ns_per_row_ratio"] == pytest.approx(measured.host_ns_per_row / 10.0)
    assert "cycles_typical_ratio" not in r
    with pytest.raises(DataError, match="lacks"):
        compare({"flash_bytes": 1}, measured)
    with pytest.raises(DataError, match="positive"):
        compare(dict(ours, host_ns_per_row=0), measured)


def test_importing_emlearn_leaves_numpy_error_state_alone():
    from forestgen.study.peers import _import_emlearn

    before = np.geterr()
    _import_emlearn()
    assert np.geterr() == before
