"""HybridForestRegressor: fit, adapt, weighted prediction, validation, scikit-learn conventions."""

import warnings

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.ensemble import RandomForestRegressor
from sklearn.exceptions import NotFittedError

from forestgen.core.errors import DataError, ForestgenError
from forestgen.forest.hybrid import HybridForestRegressor, ModelNotFittedError, Segment, UpdateReport
from forestgen.forest.policies import AlwaysUpdate, Compose, DropOldest, ThresholdPolicy, TreeBudget, WeightedSegments


def _cycle(rng, shift=0.0, gain=1.0, n=200):
    """A gait-like cycle: 4 features (angle, velocity, ...), torque-like target."""
    t = np.linspace(0, 1, n)
    X = np.column_stack([
        20 * np.sin(2 * np.pi * t) + rng.normal(0, 1, n),
        200 * np.cos(2 * np.pi * t) + rng.normal(0, 10, n),
        t * 100 + rng.normal(0, 1, n),
        rng.normal(0, 1, n),
    ])
    y = gain * np.clip(np.sin(np.pi * (t - 0.1) / 0.6), 0, None) * 1.5 + shift + 0.02 * rng.normal(size=n)
    return X, y


def _base_data(seed=0, n_cycles=4):
    rng = np.random.default_rng(seed)
    parts = [_cycle(rng) for _ in range(n_cycles)]
    return np.vstack([p[0] for p in parts]), np.concatenate([p[1] for p in parts]), rng


def _model(**kw):
    params = {"n_estimators": 10, "max_depth": 6, "update_n_estimators": 10, "random_state": 0}
    return HybridForestRegressor(**{**params, **kw})


def test_base_equals_random_forest():
    X, y, _ = _base_data()
    m = _model().fit(X, y)
    rf = RandomForestRegressor(10, max_depth=6, random_state=0).fit(X, y)
    np.testing.assert_allclose(m.predict(X), rf.predict(X), rtol=0, atol=1e-12)
    assert m.n_trees_ == 10 and m.n_nodes_ == sum(e.tree_.node_count for e in rf.estimators_)
    assert [s.label for s in m.segments_] == ["base"] and m.segments_[0].seq == 0
    np.testing.assert_array_equal(m.feature_min_, X.min(axis=0))
    np.testing.assert_array_equal(m.feature_max_, X.max(axis=0))


@pytest.mark.parametrize("fitter", ["fast", "sklearn"])
def test_adapt_threshold_updates_only_when_r2_low(fitter):
    X, y, rng = _base_data()
    m = _model(fitter=fitter, policy=ThresholdPolicy(0.9)).fit(X, y)
    Xs, ys = _cycle(rng)
    rep = m.adapt(Xs, ys)  # same gait: R² high, no update
    assert isinstance(rep, UpdateReport) and not rep.updated and rep.r2_before >= 0.9
    assert rep.added_seq is None and m.n_trees_ == 10 and "no update" in rep.reason
    Xu, yu = _cycle(rng, shift=0.4, gain=0.6)  # a different user: R² low
    rep = m.adapt(Xu, yu)
    assert rep.updated and rep.r2_before < 0.9 and rep.added_seq == 1 and rep.fit_time_s > 0
    assert rep.n_trees == m.n_trees_ == 20 and rep.n_nodes == m.n_nodes_
    assert [(s.label, s.seq, s.max_depth) for s in m.segments_] == [("base", 0, 6), ("update-1", 1, 10)]
    r2_after = m.adapt(Xu, yu).r2_before
    assert r2_after > rep.r2_before + 0.2  # the update moved the model towards the user
    assert len(m.update_log_) == 3


def test_adapt_widens_feature_range():
    X, y, rng = _base_data()
    m = _model(policy=AlwaysUpdate()).fit(X, y)
    Xu, yu = _cycle(rng)
    Xu[:, 0] += 100.0
    m.adapt(Xu, yu)
    assert m.feature_max_[0] == Xu[:, 0].max() and m.feature_min_[0] == min(X[:, 0].min(), Xu[:, 0].min())


def test_prediction_is_convex_combination_of_segments():
    X, y, rng = _base_data()
    m = _model(policy=AlwaysUpdate() & WeightedSegments(4, 3)).fit(X, y)
    m.adapt(*_cycle(rng, shift=0.3))
    m.adapt(*_cycle(rng, gain=0.5))
    m.segments_[1].weight = 1  # mix of weights 1 (base), 1 and 3
    Xt = _cycle(rng)[0]
    f = m.segment_predictions(Xt)
    n = np.array([s.n_trees for s in m.segments_], float)
    w = np.array([s.weight for s in m.segments_], float)
    alpha = w * n / (w * n).sum()
    np.testing.assert_allclose(m.predict(Xt), alpha @ f, rtol=1e-12)
    all_trees = np.stack([t.predict(Xt) for s in m.segments_ for t in s.trees])
    tree_w = np.concatenate([np.full(s.n_trees, s.weight) for s in m.segments_])
    np.testing.assert_allclose(m.predict(Xt), tree_w @ all_trees / tree_w.sum(), rtol=1e-12)
    # the unweighted study case: α_k = n_k / Σ n_i, i.e. the plain mean over all trees
    for s in m.segments_:
        s.weight = 1
    np.testing.assert_allclose(m.predict(Xt), all_trees.mean(axis=0), rtol=1e-12)


def test_policy_drop_and_budget_through_adapt():
    X, y, rng = _base_data()
    pol = Compose(AlwaysUpdate(), WeightedSegments(5, 2), TreeBudget(22), DropOldest(5))
    m = _model(policy=pol).fit(X, y)
    reps = [m.adapt(*_cycle(rng, shift=0.1 * k)) for k in range(4)]
    assert [r.added_seq for r in reps] == [1, 2, 3, 4]
    assert reps[2].dropped_seqs == (1,) and "tree budget 22 exceeded" in reps[2].reason
    assert [s.seq for s in m.segments_] == [0, 3, 4] and m.n_trees_ == 20
    m.set_params(policy=Compose(AlwaysUpdate(), TreeBudget(20)))
    rep = m.adapt(*_cycle(rng))
    assert not rep.updated and "refused" in rep.reason and m.n_trees_ == 20
    m.set_params(policy="always")  # spec strings work as policies
    assert m.adapt(*_cycle(rng)).added_seq == 5  # refused updates do not consume a seq


@pytest.mark.parametrize("fitter", ["fast", "integer"])
def test_consolidation_refits_one_segment_on_the_last_strides(fitter, tmp_path):
    """consolidate:2 — after every update the model is the base plus one segment fitted on the last 2
    strides (pooled within the fitter's rows: the integer fitter takes 256), whatever the number of
    updates; the stored strides survive a model file and the next update is the same after it."""
    from forestgen.fixed.fit_q import IntegerFitter
    from forestgen.forest.fastfit import fit_forest
    from forestgen.forest.modelio import load_model, save_model
    from forestgen.forest.policies import Consolidate, pool_strides

    X, y, rng = _base_data()
    fit = IntegerFitter("mid") if fitter == "integer" else "fast"
    m = _model(policy="always,consolidate:2", update_max_depth=8, fitter=fit).fit(X, y)
    cycles = [_cycle(rng, shift=0.1 * k) for k in range(4)]
    for k, c in enumerate(cycles[:3], start=1):
        rep = m.adapt(*c, band="fast" if k == 3 else "")
        assert rep.updated and [s.seq for s in m.segments_] == [0, k] and rep.dropped_seqs == ((k - 1,) if k > 1 else ())
        assert [len(b) for _, b, _ in m.strides_] == [200] * min(k, 2)
        assert m.segments_[1].n_nodes <= Consolidate.max_nodes(10, 8, 400)
    assert m.segments_[1].band == ""  # strides of two bands: untagged
    np.testing.assert_array_equal(m.strides_[1][0], cycles[2][0])
    Xp, yp = pool_strides([s[:2] for s in m.strides_], 256 if fitter == "integer" else None)
    assert len(yp) == (256 if fitter == "integer" else 400)
    if fitter == "fast":  # the segment is the fast fitter's forest on the pooled rows, seeded as every update
        trees = fit_forest(Xp, yp, 10, 8, np.random.default_rng([m.seed_, 3]))
        np.testing.assert_allclose(m.segments_[1].tree_sum(X), sum(t.predict(X) for t in trees), atol=1e-12)
        path = save_model(m, tmp_path / "c.npz")
        again = load_model(path)
        assert [(len(b), band) for _, b, band in again.strides_] == [(200, ""), (200, "fast")]
        m.adapt(*cycles[3])
        again.adapt(*cycles[3])
        np.testing.assert_array_equal(again.predict(X), m.predict(X))


def test_seeded_updates_are_reproducible():
    X, y, rng = _base_data()
    cyc = _cycle(rng, shift=0.3)
    preds = []
    for _ in range(2):
        m = _model(policy="always").fit(X, y)
        m.adapt(*cyc)
        preds.append(m.predict(X))
    np.testing.assert_array_equal(preds[0], preds[1])


def test_prediction_cache_follows_segment_changes():
    X, y, rng = _base_data()
    m = _model(policy="always").fit(X, y)
    before = m.predict(X)
    m.adapt(*_cycle(rng, shift=1.0))
    after = m.predict(X)
    assert np.abs(after - before).max() > 0.1
    m.segments_ = m.segments_[:1]
    np.testing.assert_array_equal(m.predict(X), before)


def test_sklearn_conventions():
    m = _model(policy=ThresholdPolicy(0.8))
    params = m.get_params()
    assert params["policy"] == ThresholdPolicy(0.8) and params["fitter"] == "fast"
    c = clone(m)
    assert c.get_params() == params and c is not m
    c.set_params(update_max_depth=8, policy="always")
    assert c.update_max_depth == 8 and m.update_max_depth == 10
    X, y, _ = _base_data()
    assert 0.9 < _model().fit(X, y).score(X, y) <= 1.0


def test_sklearn_estimator_checks():
    from sklearn.utils.estimator_checks import check_estimator

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        results = check_estimator(_model(n_estimators=5, max_depth=3, update_n_estimators=5), on_fail=None)
    failed = [(r["check_name"], str(r["exception"])[:200]) for r in results if r["status"] == "failed"]
    assert not failed
    assert sum(r["status"] == "passed" for r in results) > 40


def test_segment_properties():
    X, y, _ = _base_data()
    seg = _model().fit(X, y).segments_[0]
    assert isinstance(seg, Segment) and seg.n_trees == 10
    assert seg.n_nodes == sum(t.node_count for t in seg.trees)


def test_errors():
    X, y, rng = _base_data()
    m = _model()
    with pytest.raises(ModelNotFittedError, match="not fitted"):
        m.predict(X)
    with pytest.raises(NotFittedError):
        m.adapt(X, y)
    bad = X.copy()
    bad[3, 1] = np.nan
    with pytest.raises(DataError, match="NaN"):
        m.fit(bad, y)
    ybad = y.copy()
    ybad[0] = np.inf
    with pytest.raises(DataError, match="infinity"):
        m.fit(X, ybad)
    with pytest.raises(DataError):
        m.fit(np.zeros((0, 4)), np.zeros(0))
    with pytest.raises(DataError):
        m.fit(X, y[:-1])
    m.fit(X, y)
    with pytest.raises(DataError, match="expecting 4 features"):
        m.predict(X[:, :3])
    with pytest.raises(DataError, match="expecting 4 features"):
        m.adapt(X[:10, :3], y[:10])
    with pytest.raises(DataError, match="at least 2 rows"):
        m.adapt(X[:1], y[:1])
    with pytest.raises(DataError, match="NaN"):
        m.adapt(bad[:200], y[:200])
    with pytest.raises(ForestgenError, match="fitter"):
        _model(fitter="gpu").fit(X, y)
    with pytest.raises(ForestgenError, match="update_n_estimators"):
        _model(update_n_estimators=0).fit(X, y)
    with pytest.raises(ForestgenError, match="policy"):
        _model(policy="bogus:1").fit(X, y)


# ---------------------------------------------------------------------- the adapt command
from forestgen.cli import main  # noqa: E402
from forestgen.forest.modelio import load_model, read_header  # noqa: E402


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    path = tmp_path_factory.mktemp("adapt") / "base.npz"
    argv = ["train", "--subjects", "2014001", "2014004", "2014007", "--n-estimators", "10", "--max-depth", "4",
            "--update-n-estimators", "8", "--update-max-depth", "6", "--quiet", "--out", str(path)]
    assert main(argv) == 0
    return path


def test_adapt_command_own_torque(trained, tmp_path, capsys):
    out = tmp_path / "a.npz"
    assert main(["adapt", str(trained), "--subject", "2014014", "--policy", "always", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 5 and lines[0].startswith("2014014/C4_05/r") and "updated" in lines[0]
    assert "trees    18" in lines[0] and " ms " in lines[0] and "4 of 4 cycles updated" in lines[-1]
    model = load_model(out)
    assert [s.seq for s in model.segments_] == [0, 1, 2, 3, 4] and model.n_trees_ == 10 + 4 * 8
    info = read_header(out)
    assert info["policy"] == "always" and info["feature_names"] == read_header(trained)["feature_names"]
    step = info["provenance"]["adaptations"][0]
    assert step["subject"] == "2014014" and [c["cycle"][8:] for c in step["cycles"]][:1] == ["C4_05/r"]
    assert info["provenance"]["subjects"] == ["2014001", "2014004", "2014007"]


def test_adapt_command_cycles_normative_and_budget(trained, tmp_path, capsys):
    out = tmp_path / "n.npz"
    argv = ["adapt", str(trained), "--subject", "2014014", "--cycles", "C5/l,C4/r,C4/l", "--normative",
            "--policy", "always,tree-budget:26,drop-oldest:4", "--out", str(out)]
    assert main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split()[0] for ln in lines[:3]] == ["2014014/C5_04/l", "2014014/C4_05/r", "2014014/C4_05/l"]
    assert "dropped update-1 (tree budget 26 exceeded (34 trees))" in lines[2]
    model = load_model(out)
    assert model.n_trees_ == 26 and [s.seq for s in model.segments_] == [0, 2, 3]
    # the normative target differs from the subject's own torque: the R² before differs
    own = tmp_path / "own.npz"
    assert main(["adapt", str(trained), "--subject", "2014014", "--cycles", "C5/l", "--out", str(own)]) == 0
    own_r2 = capsys.readouterr().out.split()[2]
    assert own_r2 != lines[0].split()[2]


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--subject", "0000000"], "unknown subject"),
        (["--subject", "2014014", "--cycles", "C9/r"], "matches no cycle"),
        (["--subject", "2014014", "--cycles", "C4/x"], "matches no cycle"),
        (["--subject", "2014014", "--policy", "threshold:x"], "bad argument"),
    ],
)
def test_adapt_command_errors(trained, tmp_path, capsys, argv, match):
    out = tmp_path / "x.npz"
    assert main(["adapt", str(trained), *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_adapt_command_bad_model_file(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"nope")
    assert main(["adapt", str(bad), "--subject", "2014014", "--out", str(tmp_path / "o.npz")]) == 2
    assert "not a forestgen model file" in capsys.readouterr().err
