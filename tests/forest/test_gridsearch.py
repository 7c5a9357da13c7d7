"""Grid search of the base forest, and the ``forestgen train`` command."""

import numpy as np
import pytest

from forestgen.cli import main
from forestgen.core.errors import DataError, ForestgenError
from forestgen.data.features import FEATURE_SETS, FeatureConfig, build_dataset
from forestgen.data.gait import load_cycles
from forestgen.data.synthetic import make_synthetic_cycles
from forestgen.forest.gridsearch import QUICK_GRID, STUDY_GRID, format_table, grid_search_base
from forestgen.forest.modelio import load_model, read_header

SUBJECTS3 = ["2014001", "2014004", "2014007"]


@pytest.fixture(scope="module")
def synth():
    return build_dataset(make_synthetic_cycles(n_subjects=3, seed=1))


def test_grids():
    assert STUDY_GRID == {"max_depth": [4, 6, 10, 20, 50, 100], "n_estimators": [10, 20, 50, 100, 500, 1000]}
    assert set(QUICK_GRID) == {"max_depth", "n_estimators"}


def test_search_table_and_best(synth, capsys):
    grid = {"max_depth": [1, 6], "n_estimators": [3]}
    res = grid_search_base(synth.X, synth.y, synth.groups, grid, n_splits=5, n_jobs=2, progress=True)
    assert res.n_splits == 3  # clipped to the number of subjects
    assert [(r["max_depth"], r["n_estimators"]) for r in res.table] == [(1, 3), (6, 3)]
    by_depth = {r["max_depth"]: r for r in res.table}
    assert by_depth[6]["r2_mean"] > by_depth[1]["r2_mean"] and by_depth[6]["rmse_mean"] < by_depth[1]["rmse_mean"]
    assert res.best_params == {"max_depth": 6, "n_estimators": 3} and res.best_score == by_depth[6]["r2_mean"]
    assert all(r["r2_std"] >= 0 and r["fit_s"] > 0 for r in res.table) and res.elapsed_s > 0
    assert "[grid search] 6/6" in capsys.readouterr().err
    assert "*" in format_table(res).splitlines()[2]
    again = grid_search_base(synth.X, synth.y, synth.groups, grid, n_jobs=1, progress=False)
    assert again.table[1]["r2_mean"] == res.table[1]["r2_mean"]  # deterministic, independent of n_jobs


def test_folds_hold_out_whole_subjects(synth, monkeypatch):
    import forestgen.forest.gridsearch as gs

    seen = []
    real = gs._fit_score

    def spy(params, X, y, train, test, seed):
        seen.append((set(synth.groups[train]), set(synth.groups[test])))
        return real(params, X, y, train, test, seed)

    monkeypatch.setattr(gs, "_fit_score", spy)
    grid_search_base(synth.X, synth.y, synth.groups, {"max_depth": [2], "n_estimators": [2]}, n_jobs=1, progress=False)
    assert len(seen) == 3 and all(not (tr & te) for tr, te in seen)
    assert set().union(*(te for _, te in seen)) == set(synth.groups)


@pytest.mark.parametrize(
    "kwargs, err, match",
    [
        ({"groups": "one"}, DataError, "at least 2 subjects"),
        ({"X": np.zeros((0, 4))}, DataError, "non-empty"),
        ({"nan": True}, DataError, "NaN"),
        ({"grid": {"depth": [3]}}, ForestgenError, "grid must map"),
        ({"grid": {"max_depth": []}}, ForestgenError, "grid must map"),
        ({"n_splits": 1}, ForestgenError, "n_splits"),
    ],
)
def test_errors(synth, kwargs, err, match):
    X, y, groups = synth.X.copy(), synth.y.copy(), synth.groups
    if kwargs.pop("groups", None):
        groups = np.full(groups.shape, "S00")
    if kwargs.pop("nan", False):
        X[5, 1] = np.nan
    X = kwargs.pop("X", X)
    if X.shape[0] == 0:
        y, groups = y[:0], groups[:0]
    args = {"grid": {"max_depth": [2], "n_estimators": [2]}, "progress": False, **kwargs}
    with pytest.raises(err, match=match):
        grid_search_base(X, y, groups, **args)


def test_train_command_fixed_params(tmp_path, capsys):
    out = tmp_path / "base.npz"
    assert main(["train", "--subjects", *SUBJECTS3, "--n-estimators", "12", "--max-depth", "5",
                 "--quiet", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    model = load_model(out)
    info = read_header(out)
    data = build_dataset(load_cycles(SUBJECTS3), FeatureConfig(**info["provenance"]["feature_config"]))
    pred = model.predict(data.X)
    r2 = 1 - np.sum((data.y - pred) ** 2) / np.sum((data.y - data.y.mean()) ** 2)  # by hand
    assert 0.8 < r2 < 1.0
    assert "n_estimators=12, max_depth=5" in text and f"training R² {r2:.3f};" in text
    assert model.n_trees_ == 12 and model.segments_[0].max_depth == 5 and model.n_features_in_ == 4
    info = read_header(out)
    assert info["feature_names"] == list(FEATURE_SETS["study4"])
    assert info["feature_units"] == ["deg", "deg/s", "deg/s", "deg/s"]
    assert info["provenance"]["subjects"] == SUBJECTS3 and info["provenance"]["n_cycles"] == 12
    assert info["provenance"]["feature_config"]["feature_set"] == "study4"


def test_train_command_quick_grid_and_exclude(tmp_path, capsys, monkeypatch):
    import forestgen.forest.gridsearch as gs

    monkeypatch.setitem(gs.GRIDS, "quick", {"max_depth": [2, 5], "n_estimators": [4]})
    from forestgen.data.gait import list_subjects

    exclude = [s for s in list_subjects() if s not in SUBJECTS3]
    out = tmp_path / "grid.npz"
    assert main(["train", "--exclude-subjects", *exclude, "--grid", "quick", "--quiet", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "grid search (quick, 3 subject-grouped folds): best {'max_depth': 5, 'n_estimators': 4}" in text
    info = read_header(out)
    assert info["provenance"]["grid_search"]["best_params"] == {"max_depth": 5, "n_estimators": 4}
    assert info["provenance"]["subjects"] == SUBJECTS3 and load_model(out).n_trees_ == 4


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--subjects", "2014001"], "at least 2 subjects"),
        (["--subjects", "nobody", "2014001"], "unknown subject"),
        (["--exclude-subjects", "nobody"], "unknown subject"),
        (["--subjects", *SUBJECTS3, "--feature-set", "nope"], "unknown feature set"),
        (["--subjects", *SUBJECTS3, "--policy", "never"], "unknown policy rule"),
    ],
)
def test_train_command_errors_keep_existing_file(tmp_path, capsys, argv, match):
    out = tmp_path / "model.npz"
    out.write_bytes(b"previous model")
    assert main(["train", *argv, "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1
    assert out.read_bytes() == b"previous model"


def test_train_command_missing_folder(tmp_path, capsys):
    assert main(["train", "--subjects", *SUBJECTS3, "--out", str(tmp_path / "no" / "m.npz")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_grid_search_on_a_dask_cluster_equals_the_local_search():
    """The grid's (cell, subject-grouped fold) jobs on a dask.distributed cluster: the same table."""
    distributed = pytest.importorskip("distributed")
    from forestgen.data.features import FeatureConfig, build_dataset
    from forestgen.data.synthetic import make_synthetic_cycles
    from forestgen.forest.gridsearch import grid_search_base

    d = build_dataset(make_synthetic_cycles(n_subjects=4, seed=0), FeatureConfig("thigh4", n_samples=40))
    grid = {"max_depth": [2, 4], "n_estimators": [3, 5]}
    local = grid_search_base(d.X, d.y, d.groups, grid, n_splits=2, n_jobs=1, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        with distributed.get_task_stream(client) as stream:
            remote = grid_search_base(d.X, d.y, d.groups, grid, n_splits=2, progress=False, scheduler=client)
    keys = [str(t["key"]) for t in stream.data]
    assert sum("fit_score" in k for k in keys) >= 1 and not any("build_trees" in k for k in keys)  # cells on the cluster

    def strip(t):
        return [{k: v for k, v in r.items() if k != "fit_s"} for r in t]

    assert strip(remote.table) == strip(local.table) and remote.best_params == local.best_params
