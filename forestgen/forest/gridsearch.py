"""Subject-grouped k-fold grid search of the base forest (the study's hyper-parameter choice).

Every (grid cell, fold) pair is one job: a scikit-learn ``RandomForestRegressor`` (n_jobs=1)
fitted on the training subjects and scored (R², RMSE) on the held-out subjects. Jobs run on
``n_jobs`` threads (tree fitting releases the GIL), or on a dask.distributed cluster, largest first,
with progress on stderr.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
from joblib import Parallel, delayed
from sklearn.ensemble import RandomForestRegressor
from sklearn.model_selection import GroupKFold

from ..core.errors import DataError, ForestgenError
from ..core.metrics import r2_score
from ..core.parallel import in_one_worker, scheduler_context
from ..core.progress import Progress

STUDY_GRID: dict[str, list] = {"max_depth": [4, 6, 10, 20, 50, 100], "n_estimators": [10, 20, 50, 100, 500, 1000]}
QUICK_GRID: dict[str, list] = {"max_depth": [4, 6], "n_estimators": [10, 20]}
GRIDS = {"study": STUDY_GRID, "quick": QUICK_GRID}
TUNABLE = ("max_depth", "n_estimators", "min_samples_leaf", "max_features")


@dataclass(frozen=True)
class GridSearchResult:
    """``table`` has one dict per cell: the params, mean/std of R² and RMSE over folds, fit seconds."""

    best_params: dict[str, Any]
    best_score: float  # mean held-out R² of the best cell
    table: list[dict[str, Any]]
    elapsed_s: float
    n_splits: int


def _check(X, y, groups, grid: Mapping[str, Sequence], n_splits: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    groups = np.asarray(groups)
    if X.ndim != 2 or X.shape[0] == 0:
        raise DataError(f"grid search needs a non-empty 2-D X, got shape {X.shape}")
    if y.shape != (X.shape[0],) or groups.shape != (X.shape[0],):
        raise DataError(f"y and groups need one entry per row of X ({X.shape[0]}), got {y.shape} and {groups.shape}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(y))):
        raise DataError("X or y contains NaN or infinity")
    n_groups = np.unique(groups).shape[0]
    if n_groups < 2:
        raise DataError(f"grid search needs at least 2 subjects for grouped folds, got {n_groups}")
    if not isinstance(n_splits, int) or n_splits < 2:
        raise ForestgenError(f"n_splits must be an integer >= 2, got {n_splits!r}")
    if not grid or any(k not in TUNABLE for k in grid) or any(len(list(v)) == 0 for v in grid.values()):
        raise ForestgenError(f"grid must map some of {', '.join(TUNABLE)} to non-empty lists, got {dict(grid)!r}")
    return X, y, groups, min(n_splits, n_groups)


def _cells(grid: Mapping[str, Sequence]) -> list[dict[str, Any]]:
    keys = sorted(grid)
    return [dict(zip(keys, values)) for values in itertools.product(*(list(grid[k]) for k in keys))]


def _cost(params: dict[str, Any]) -> float:
    depth = params.get("max_depth") or 64
    return params.get("n_estimators", 100) * min(depth, 64)


def _fit_score(params: dict[str, Any], X, y, train, test, seed: int) -> tuple[float, float, float]:
    start = time.perf_counter()
    rf = RandomForestRegressor(**params, n_jobs=1, random_state=seed).fit(X[train], y[train])
    pred = rf.predict(X[test])
    resid = y[test] - pred
    return r2_score(y[test], pred), float(np.sqrt(np.mean(resid**2))), time.perf_counter() - start


def grid_search_base(
    X,
    y,
    groups,
    grid: Mapping[str, Sequence] = STUDY_GRID,
    n_splits: int = 5,
    n_jobs: int = 2,
    progress: bool = True,
    random_state: int = 0,
    scheduler: Any = None,
) -> GridSearchResult:
    """Grouped (by subject) ``n_splits``-fold search; the best cell maximises mean held-out R²
    (ties: the cheaper cell). ``scheduler``: run the jobs on a dask.distributed cluster
    (:func:`forestgen.core.parallel.scheduler_context`) instead of ``n_jobs`` local threads."""
    X, y, groups, n_splits = _check(X, y, groups, grid, n_splits)
    folds = list(GroupKFold(n_splits=n_splits).split(X, y, groups))
    cells = _cells(grid)
    jobs = sorted(((c, f) for c in range(len(cells)) for f in range(n_splits)), key=lambda j: -_cost(cells[j[0]]))
    start = time.perf_counter()
    scores: dict[tuple[int, int], tuple[float, float, float]] = {}
    tasks = (delayed(in_one_worker(_fit_score))(cells[c], X, y, *folds[f], random_state) for c, f in jobs)
    with scheduler_context(scheduler) as cluster_jobs, Progress(len(jobs), "grid search", enabled=progress) as bar:
        runner = Parallel(n_jobs=cluster_jobs or n_jobs, prefer=None if cluster_jobs else "threads", return_as="generator")
        for (c, f), result in zip(jobs, runner(tasks)):
            scores[(c, f)] = result
            bar.step(note=f"{cells[c]}")
    table = [_row(cells[c], [scores[(c, f)] for f in range(n_splits)]) for c in range(len(cells))]
    best = max(range(len(cells)), key=lambda c: (table[c]["r2_mean"], -_cost(cells[c])))
    return GridSearchResult(dict(cells[best]), table[best]["r2_mean"], table, time.perf_counter() - start, n_splits)


def _row(params: dict[str, Any], fold_scores: list[tuple[float, float, float]]) -> dict[str, Any]:
    r2, rmse, secs = (np.array(v) for v in zip(*fold_scores))
    return {**params, "r2_mean": float(r2.mean()), "r2_std": float(r2.std()), "rmse_mean": float(rmse.mean()),
            "rmse_std": float(rmse.std()), "fit_s": float(secs.sum())}


def format_table(result: GridSearchResult) -> str:
    """A plain-text table of the search, best cell marked with '*'."""
    keys = [k for k in TUNABLE if k in result.best_params]
    lines = ["  ".join(f"{k:>12s}" for k in keys) + "     R² mean ±  std   RMSE mean ±  std   fit s"]
    for row in result.table:
        mark = "*" if all(row[k] == result.best_params[k] for k in keys) else " "
        lines.append("  ".join(f"{str(row[k]):>12s}" for k in keys)
                     + f"  {mark} {row['r2_mean']:7.3f} ± {row['r2_std']:.3f}   {row['rmse_mean']:7.3f} ± {row['rmse_std']:.3f}"
                     + f"  {row['fit_s']:6.1f}")
    return "\n".join(lines)
