"""The feature-set ablation: leave-one-subject-out random forest per feature set on the real data.

With ``depth_grid`` the forest's depth is chosen inside each fold (nested): a subject-grouped 5-fold
grid search on the training subjects only (:func:`forestgen.forest.gridsearch.grid_search_base`), so no
test subject takes part in the choice."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..core.errors import DataError
from ..core.metrics import r2_score
from ..core.progress import Progress
from ..data.features import FeatureConfig, build_dataset
from ..forest.gridsearch import grid_search_base


@dataclass(frozen=True)
class AblationResult:
    """Out-of-fold scores of one feature set (leave-one-subject-out)."""

    feature_set: str
    features: tuple[str, ...]
    pooled_r2: float
    rmse: float  # N·m/kg, pooled
    subject_r2: dict[str, float]
    importances: dict[str, float]  # mean over folds
    importance_kind: str = "impurity"
    config: dict = field(default_factory=dict)
    cycle_r2: dict[str, float] = field(default_factory=dict)  # per held-out cycle (subject/trial/side)
    chosen_depths: dict[str, int] = field(default_factory=dict)  # nested: the depth each fold chose

    @property
    def median_cycle_r2(self) -> float:
        return float(np.median(list(self.cycle_r2.values()))) if self.cycle_r2 else float("nan")

    @property
    def median_subject_r2(self) -> float:
        return float(np.median(list(self.subject_r2.values())))

    @property
    def worst_subject(self) -> tuple[str, float]:
        s = min(self.subject_r2, key=self.subject_r2.get)
        return s, self.subject_r2[s]

    def to_json(self) -> dict:
        return {"feature_set": self.feature_set, "features": list(self.features), "pooled_r2": self.pooled_r2,
                "rmse_Nm_kg": self.rmse, "median_subject_r2": self.median_subject_r2,
                "subject_r2": self.subject_r2, "importance_kind": self.importance_kind,
                "importances": self.importances, "feature_config": self.config, "cycle_r2": self.cycle_r2,
                "median_cycle_r2": self.median_cycle_r2, "chosen_depths": self.chosen_depths}


def _fold_importance(forest, X: np.ndarray, y: np.ndarray, kind: str, seed: int) -> np.ndarray:
    if kind == "impurity":
        return forest.feature_importances_
    from sklearn.inspection import permutation_importance

    return permutation_importance(forest, X, y, n_repeats=3, random_state=seed, n_jobs=1).importances_mean


def loso_evaluate(dataset, n_estimators: int = 100, max_depth: int = 6, importance: str = "impurity",
                  seed: int = 0, progress: Progress | None = None, n_jobs: int = 2,
                  depth_grid: Sequence[int] | None = None) -> AblationResult:
    """Leave-one-subject-out RandomForestRegressor on a :class:`~forestgen.data.features.Dataset`
    (``depth_grid``: each fold's depth chosen on its training subjects, the module doc)."""
    from sklearn.ensemble import RandomForestRegressor

    subjects = dataset.subjects
    if len(subjects) < 2:
        raise DataError(f"leave-one-subject-out needs at least 2 subjects, got {len(subjects)}")
    pred = np.empty_like(dataset.y)
    imps = []
    chosen: dict[str, int] = {}
    for s in subjects:
        test = dataset.groups == s
        depth = max_depth
        if depth_grid:
            inner = grid_search_base(dataset.X[~test], dataset.y[~test], dataset.groups[~test],
                                     {"max_depth": list(depth_grid), "n_estimators": [n_estimators]}, n_jobs=n_jobs,
                                     progress=False, random_state=seed)
            depth = chosen[s] = int(inner.best_params["max_depth"])
        forest = RandomForestRegressor(n_estimators=n_estimators, max_depth=depth, n_jobs=n_jobs,
                                       random_state=seed).fit(dataset.X[~test], dataset.y[~test])
        pred[test] = forest.predict(dataset.X[test])
        imps.append(_fold_importance(forest, dataset.X[test], dataset.y[test], importance, seed))
        if progress is not None:
            progress.step(note=f"{dataset.config.feature_set} {s}")
    cfg = dataset.config
    return AblationResult(
        feature_set=cfg.feature_set, features=cfg.names, pooled_r2=r2_score(dataset.y, pred),
        rmse=float(np.sqrt(np.mean((dataset.y - pred) ** 2))),
        subject_r2={s: r2_score(dataset.y[dataset.groups == s], pred[dataset.groups == s]) for s in subjects},
        importances=dict(zip(cfg.names, map(float, np.mean(imps, axis=0)))), importance_kind=importance,
        config={"n_samples": cfg.n_samples, "cutoff_hz": cfg.cutoff_hz, "filter_order": cfg.filter_order,
                "causal": cfg.causal, "n_estimators": n_estimators, "max_depth": max_depth, "seed": seed,
                "depth_grid": list(depth_grid) if depth_grid else None},
        cycle_r2={dataset.cycles[c].key: r2_score(dataset.y[dataset.cycle_id == c], pred[dataset.cycle_id == c])
                  for c in range(dataset.n_cycles)},
        chosen_depths=chosen,
    )


def markdown_table(results: Sequence[AblationResult]) -> str:
    """The results as one Markdown table."""
    kind = results[0].importance_kind if results else "impurity"
    nested = any(r.chosen_depths for r in results)
    head = (f"| feature set | pooled R² | RMSE (N·m/kg) | median subject R² | median cycle R² | worst subject R² | "
            f"{kind} importances |" + (" depths chosen (folds) |" if nested else ""))
    lines = [head, "|" + " --- |" * (head.count("|") - 1)]
    for r in results:
        ws, wr = r.worst_subject
        imp = ", ".join(f"{k} {v:.2f}" for k, v in r.importances.items())
        line = (f"| {r.feature_set} | {r.pooled_r2:.3f} | {r.rmse:.3f} | {r.median_subject_r2:.3f} | "
                f"{r.median_cycle_r2:.3f} | {wr:.2f} ({ws}) | {imp} |")
        if nested:
            counts = {d: list(r.chosen_depths.values()).count(d) for d in sorted(set(r.chosen_depths.values()))}
            line += " " + ", ".join(f"{d}: {n}" for d, n in counts.items()) + " |"
        lines.append(line)
    return "\n".join(lines)


def run_ablation(cycles, feature_sets: Sequence[str], n_estimators: int, max_depth: int, causal: bool = True,
                 importance: str = "impurity", seed: int = 0, show_progress: bool = True,
                 depth_grid: Sequence[int] | None = None) -> list[AblationResult]:
    """Build each feature set's dataset from ``cycles`` and evaluate it leave-one-subject-out."""
    configs = [FeatureConfig(feature_set=fs, causal=causal) for fs in feature_sets]  # validates names first
    n_subjects = len({c.subject for c in cycles})
    results = []
    with Progress(len(configs) * n_subjects, "ablation", enabled=show_progress) as bar:
        for cfg in configs:
            results.append(loso_evaluate(build_dataset(cycles, cfg), n_estimators, max_depth, importance, seed, bar,
                                         depth_grid=depth_grid))
    return results
