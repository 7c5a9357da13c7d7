"""``ForestIR``: the quantizable description of a forest (segments of trees + integer weights).

:func:`to_ir` accepts forestgen's ``HybridForestRegressor`` (any object with ``segments_`` whose
items have ``trees``, ``weight`` and ``label``), a fitted scikit-learn ``DecisionTreeRegressor``,
``RandomForestRegressor`` or ``ExtraTreesRegressor``, or a list of those (one segment each, weight 1).
The IR keeps the float trees exactly; :mod:`forestgen.fixed.fixedpoint` turns it into fixed point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..core.errors import ExportError, ModelFormatError, QuantizationError
from ..data.features import FEATURE_UNITS
from ..forest.trees import TreeArrays, from_sklearn, pack, predict_packed

MAX_FEATURES = 16
MAX_WEIGHT = 0xFFFF


@dataclass(frozen=True)
class IRSegment:
    """One segment: trees sharing one integer weight (the base forest or one update)."""

    trees: tuple[TreeArrays, ...]
    weight: int
    label: str


@dataclass(frozen=True)
class ForestIR:
    """A forest of weighted segments over ``n_features`` inputs; prediction = weighted tree mean."""

    segments: tuple[IRSegment, ...]
    n_features: int
    feature_names: tuple[str, ...]
    feature_units: tuple[str, ...]
    target_name: str = "ankle_torque"
    target_unit: str = "N·m/kg"
    feature_min: np.ndarray | None = None
    feature_max: np.ndarray | None = None

    @property
    def n_trees(self) -> int:
        return sum(len(s.trees) for s in self.segments)

    @property
    def total_weight(self) -> int:
        return sum(s.weight * len(s.trees) for s in self.segments)

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Float prediction Σ_s w_s Σ_t tree_t(x) / Σ_s w_s n_s (scikit-learn routing)."""
        X = np.asarray(X, dtype=np.float64)
        acc = np.zeros(X.shape[0])
        for seg in self.segments:
            acc += seg.weight * predict_packed(pack(seg.trees), X).sum(axis=1)
        return acc / self.total_weight


def _default_units(names: Sequence[str]) -> tuple[str, ...]:
    return tuple(str(FEATURE_UNITS.get(n, "")) for n in names)


def _sklearn_segment(est: Any, label: str) -> tuple[list[TreeArrays], int]:
    """Trees and n_features of one fitted scikit-learn regressor (refuse anything else)."""
    from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor
    from sklearn.tree import DecisionTreeRegressor

    if isinstance(est, DecisionTreeRegressor):
        trees = [est]
    elif isinstance(est, (RandomForestRegressor, ExtraTreesRegressor)):
        trees = getattr(est, "estimators_", None)
    else:
        raise ExportError(
            f"{label}: unsupported estimator {type(est).__name__}; export supports "
            "HybridForestRegressor, DecisionTreeRegressor, RandomForestRegressor, ExtraTreesRegressor"
        )
    if not trees or not hasattr(trees[0], "tree_"):
        raise ExportError(f"{label}: {type(est).__name__} is not fitted; call fit() before export")
    if int(getattr(est, "n_outputs_", 1)) != 1:
        raise ExportError(f"{label}: multi-output regressors are not supported (n_outputs_={est.n_outputs_})")
    try:
        converted = [from_sklearn(t) for t in trees]
    except ModelFormatError as exc:
        raise ExportError(f"{label}: {exc}") from exc
    return converted, int(est.n_features_in_)


def _segments_of(model: Any) -> tuple[list[IRSegment], int, Any]:
    """(segments, n_features, object carrying names/range) of any supported model."""
    if hasattr(model, "segments_"):
        segs = [IRSegment(tuple(s.trees), int(s.weight), str(s.label)) for s in model.segments_]
        return segs, int(model.n_features_in_), model
    if isinstance(model, (list, tuple)):
        if not model:
            raise ExportError("empty model: the list of estimators is empty")
        segs, n_feat = [], set()
        for k, est in enumerate(model):
            trees, nf = _sklearn_segment(est, f"estimator {k}")
            segs.append(IRSegment(tuple(trees), 1, f"seg{k}"))
            n_feat.add(nf)
        if len(n_feat) != 1:
            raise ExportError(f"the estimators use different feature counts {sorted(n_feat)}")
        return segs, n_feat.pop(), model[0]
    if not hasattr(model, "fit"):
        raise ExportError(f"unsupported model of type {type(model).__name__}")
    trees, nf = _sklearn_segment(model, "model")
    return [IRSegment(tuple(trees), 1, "base")], nf, model


def _check(segments: Sequence[IRSegment], n_features: int) -> None:
    if not segments or all(len(s.trees) == 0 for s in segments):
        raise ExportError("empty model: it has no trees (fit it first)")
    if n_features > MAX_FEATURES:
        raise QuantizationError(
            f"{n_features} features, but the node word has a 4-bit feature index (at most {MAX_FEATURES}); "
            "select fewer features"
        )
    for k, seg in enumerate(segments):
        if not 1 <= seg.weight <= MAX_WEIGHT:
            raise QuantizationError(f"segment {k} ({seg.label}): weight {seg.weight} is outside 1..{MAX_WEIGHT}")
        for t, tree in enumerate(seg.trees):
            internal = ~tree.is_leaf
            if not np.all(np.isfinite(tree.threshold[internal])) or not np.all(np.isfinite(tree.value[~internal])):
                raise QuantizationError(
                    f"segment {k} ({seg.label}) tree {t}: NaN or infinite threshold/leaf value; refit on finite data"
                )
            try:
                tree.validate(n_features)
            except ModelFormatError as exc:
                raise ExportError(f"segment {k} ({seg.label}) tree {t}: {exc}") from exc


def to_ir(
    model: Any,
    feature_names: Sequence[str] | None = None,
    feature_units: Sequence[str] | None = None,
    target_name: str = "ankle_torque",
    target_unit: str = "N·m/kg",
) -> ForestIR:
    """Convert a supported fitted model to a :class:`ForestIR` (ExportError/QuantizationError if not)."""
    segments, n_features, meta = _segments_of(model)
    _check(segments, n_features)
    names = feature_names if feature_names is not None else getattr(meta, "feature_names_in_", None)
    names = tuple(str(n) for n in names) if names is not None else tuple(f"x{i}" for i in range(n_features))
    if len(names) != n_features:
        raise ExportError(f"{len(names)} feature names given for a model with {n_features} features")
    units = tuple(str(u) for u in feature_units) if feature_units is not None else _default_units(names)
    if len(units) != n_features:
        raise ExportError(f"{len(units)} feature units given for a model with {n_features} features")
    fmin, fmax = getattr(meta, "feature_min_", None), getattr(meta, "feature_max_", None)
    if fmin is not None and fmax is not None:
        fmin, fmax = np.asarray(fmin, dtype=np.float64), np.asarray(fmax, dtype=np.float64)
    else:
        fmin = fmax = None
    return ForestIR(tuple(segments), n_features, names, units, target_name, target_unit, fmin, fmax)
