"""The feature-set ablation: leave-one-subject-out random forest per feature set on the real data."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..core.errors import DataError
from ..core.metrics import r2_score
from ..core.progress import Progress
from ..data.features import FeatureConfig, build_dataset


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
                "importances": self.importances, "feature_config": self.config}


def _fold_importance(forest, X: np.ndarray, y: np.ndarray, kind: str, seed: int) -> np.ndarray:
    if kind == "impurity":
        return forest.feature_importances_
    from sklearn.inspection import permutation_importance

    return permutation_importance(forest, X, y, n_repeats=3, random_state=seed, n_jobs=1).importances_mean


def loso_evaluate(dataset, n_estimators: int = 100, max_depth: int = 6, importance: str = "impurity",
                  seed: int = 0, progress: Progress | None = None, n_jobs: int = 2) -> AblationResult:
    """Leave-one-subject-out RandomForestRegressor on a :class:`~forestgen.data.features.Dataset`."""
    from sklearn.ensemble import RandomForestRegressor

    subjects = dataset.subjects
    if len(subjects) < 2:
        raise DataError(f"leave-one-subject-out needs at least 2 subjects, got {len(subjects)}")
    pred = np.empty_like(dataset.y)
    imps = []
    for s in subjects:
        test = dataset.groups == s
        forest = RandomForestRegressor(n_estimators=n_estimators, max_depth=max_depth, n_jobs=n_jobs,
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
                "causal": cfg.causal, "n_estimators": n_estimators, "max_depth": max_depth, "seed": seed},
    )


def markdown_table(results: Sequence[AblationResult]) -> str:
    """The results as one Markdown table."""
    kind = results[0].importance_kind if results else "impurity"
    lines = [f"| feature set | pooled R² | RMSE (N·m/kg) | median subject R² | worst subject R² | {kind} importances |",
             "| --- | ---: | ---: | ---: | --- | --- |"]
    for r in results:
        ws, wr = r.worst_subject
        imp = ", ".join(f"{k} {v:.2f}" for k, v in r.importances.items())
        lines.append(f"| {r.feature_set} | {r.pooled_r2:.3f} | {r.rmse:.3f} | {r.median_subject_r2:.3f} | "
                     f"{wr:.2f} ({ws}) | {imp} |")
    return "\n".join(lines)


def run_ablation(cycles, feature_sets: Sequence[str], n_estimators: int, max_depth: int, causal: bool = False,
                 importance: str = "impurity", seed: int = 0, show_progress: bool = True) -> list[AblationResult]:
    """Build each feature set's dataset from ``cycles`` and evaluate it leave-one-subject-out."""
    configs = [FeatureConfig(feature_set=fs, causal=causal) for fs in feature_sets]  # validates names first
    n_subjects = len({c.subject for c in cycles})
    results = []
    with Progress(len(configs) * n_subjects, "ablation", enabled=show_progress) as bar:
        for cfg in configs:
            results.append(loso_evaluate(build_dataset(cycles, cfg), n_estimators, max_depth, importance, seed, bar))
    return results
