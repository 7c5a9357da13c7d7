"""The hybrid incremental forest (Dey et al.): a base forest plus per-user update segments.

``fit`` trains the base segment (a scikit-learn ``RandomForestRegressor``, converted to
:class:`~forestgen.trees.TreeArrays`). ``adapt`` looks at one gait cycle: if the policy says so
(default: the study's rule, update iff R² < ζ), it fits a new segment of deep trees on that cycle
alone and adds it; the policy may drop older segments or refuse the update (budgets).

Prediction is the weighted mean over all trees::

    f(x) = Σ_s w_s Σ_{t∈s} tree_t(x) / Σ_s w_s n_s

which equals the study's convex combination Σ_k α_k f_k(x) of per-segment means f_k with
α_k = w_k n_k / Σ_i w_i n_i (w = 1 in the study).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.ensemble import RandomForestRegressor
from sklearn.exceptions import NotFittedError

from .errors import DataError, ForestgenError
from .policies import SegmentShape, as_policy
from .trees import TreeArrays, from_sklearn, pack, predict_packed

FITTERS = ("fast", "sklearn")


class ModelNotFittedError(ForestgenError, NotFittedError):
    """The model is used (predict, adapt, save) before ``fit``."""


@dataclass(eq=False)
class Segment:
    """A group of trees added together: the base forest or one update (compared by identity)."""

    trees: list[TreeArrays]
    weight: int = 1
    label: str = "base"  # 'base', 'update-1', ...
    seq: int = 0  # 0 for the base, k for the k-th update ever applied (never reused)
    max_depth: int = 6

    @property
    def n_trees(self) -> int:
        return len(self.trees)

    @property
    def n_nodes(self) -> int:
        return sum(t.node_count for t in self.trees)


@dataclass(frozen=True)
class UpdateReport:
    """What :meth:`HybridForestRegressor.adapt` did with one cycle."""

    updated: bool
    r2_before: float
    rmse_before: float
    fit_time_s: float
    reason: str
    added_seq: int | None
    dropped_seqs: tuple[int, ...]
    n_trees: int  # after the step
    n_nodes: int  # after the step


@dataclass
class _Packed:
    key: tuple
    packed: object
    tree_weight: np.ndarray  # weight of each tree's segment
    bounds: np.ndarray  # start index of each segment in the packed tree order
    extra: dict = field(default_factory=dict)


def _segments_key(segments: list[Segment]) -> tuple:
    return tuple((id(s), s.weight, s.n_trees, id(s.trees[0]) if s.trees else 0) for s in segments)


class HybridForestRegressor(RegressorMixin, BaseEstimator):
    """Adaptive random forest: base segment from ``fit``, update segments from ``adapt``.

    Parameters follow scikit-learn's ``RandomForestRegressor`` for the base forest;
    ``update_n_estimators`` / ``update_max_depth`` shape the update segments (a
    :class:`~forestgen.policies.WeightedSegments` rule in ``policy`` overrides them).
    ``policy`` is a rule from :mod:`forestgen.policies`, a spec string, or None (update iff
    R² < 0.95). ``fitter`` is 'fast' (:func:`forestgen.fastfit.fit_forest`) or 'sklearn'.
    """

    def __init__(
        self,
        n_estimators: int = 100,
        max_depth: int | None = 6,
        update_n_estimators: int = 100,
        update_max_depth: int = 10,
        policy=None,
        min_samples_leaf: int = 1,
        max_features=1.0,
        bootstrap: bool = True,
        fitter: str = "fast",
        n_jobs: int | None = 1,
        random_state=None,
    ) -> None:
        self.n_estimators = n_estimators
        self.max_depth = max_depth
        self.update_n_estimators = update_n_estimators
        self.update_max_depth = update_max_depth
        self.policy = policy
        self.min_samples_leaf = min_samples_leaf
        self.max_features = max_features
        self.bootstrap = bootstrap
        self.fitter = fitter
        self.n_jobs = n_jobs
        self.random_state = random_state

    # ------------------------------------------------------------------ validation
    def _check_fitted(self) -> None:
        if not hasattr(self, "segments_"):
            raise ModelNotFittedError(
                f"this {type(self).__name__} is not fitted yet; call fit(X, y) (or load_model) first"
            )

    def _check_X(self, X, reset: bool) -> np.ndarray:
        names = getattr(X, "columns", None)
        try:
            arr = np.asarray(X, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"X must be a numeric 2-D array: {exc}") from None
        if arr.ndim != 2:
            raise DataError(f"X must be 2-D (rows × features), got shape {arr.shape}; reshape(-1, 1) a single feature")
        if arr.shape[0] == 0 or arr.shape[1] == 0:
            raise DataError(f"X is empty (shape {arr.shape}); need at least one row and one feature")
        if not np.all(np.isfinite(arr)):
            raise DataError("X contains NaN or infinity; clean or interpolate the input first")
        if reset:
            self.n_features_in_ = arr.shape[1]
            if names is not None and all(isinstance(n, str) for n in names):
                self.feature_names_in_ = np.asarray(list(names), dtype=object)
            elif hasattr(self, "feature_names_in_"):
                del self.feature_names_in_
        elif arr.shape[1] != self.n_features_in_:
            raise DataError(
                f"X has {arr.shape[1]} features, but {type(self).__name__} is expecting "
                f"{self.n_features_in_} features as input"
            )
        return arr

    @staticmethod
    def _check_y(y, n_rows: int) -> np.ndarray:
        try:
            arr = np.asarray(y, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(f"y must be a numeric 1-D array: {exc}") from None
        if arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        if arr.ndim != 1 or arr.shape[0] != n_rows:
            raise DataError(f"y must be 1-D with one value per row of X ({n_rows}), got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise DataError("y contains NaN or infinity; clean or interpolate the target first")
        return arr

    def _check_params(self) -> None:
        if self.fitter not in FITTERS:
            raise ForestgenError(f"fitter must be one of {FITTERS}, got {self.fitter!r}")
        for name in ("n_estimators", "update_n_estimators", "update_max_depth", "min_samples_leaf"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ForestgenError(f"{name} must be a positive integer, got {value!r}")
        as_policy(self.policy)

    # ------------------------------------------------------------------ fitting
    def fit(self, X, y) -> "HybridForestRegressor":
        """Fit the base segment on (X, y); forgets all updates."""
        self._check_params()
        X = self._check_X(X, reset=True)
        y = self._check_y(y, X.shape[0])
        self.seed_ = self._root_seed()
        base = RandomForestRegressor(
            n_estimators=self.n_estimators,
            max_depth=self.max_depth,
            min_samples_leaf=self.min_samples_leaf,
            max_features=self.max_features,
            bootstrap=self.bootstrap,
            n_jobs=self.n_jobs,
            random_state=self.seed_,
        ).fit(X, y)
        depth = self.max_depth if self.max_depth is not None else max(e.get_depth() for e in base.estimators_)
        self.segments_ = [Segment([from_sklearn(e) for e in base.estimators_], 1, "base", 0, int(depth))]
        self.feature_min_ = X.min(axis=0)
        self.feature_max_ = X.max(axis=0)
        self.last_seq_ = 0
        self.update_log_: list[UpdateReport] = []
        return self

    def _root_seed(self) -> int:
        rs = self.random_state
        if rs is None:
            return int(np.random.SeedSequence().entropy % (2**31))
        if isinstance(rs, (int, np.integer)) and not isinstance(rs, bool):
            return int(rs)
        if isinstance(rs, np.random.RandomState):
            return int(rs.randint(2**31))
        raise ForestgenError(f"random_state must be None, an int or a numpy RandomState, got {rs!r}")

    def _fit_segment_trees(self, X: np.ndarray, y: np.ndarray, shape: SegmentShape, seq: int) -> list[TreeArrays]:
        rng = np.random.default_rng([self.seed_, seq])
        if self.fitter == "fast":
            from .fastfit import fit_forest

            return fit_forest(
                X, y, shape.n_trees, shape.max_depth, rng,
                bootstrap=self.bootstrap, max_features=self.max_features, min_samples_leaf=self.min_samples_leaf,
            )
        rf = RandomForestRegressor(
            n_estimators=shape.n_trees,
            max_depth=shape.max_depth,
            min_samples_leaf=self.min_samples_leaf,
            max_features=self.max_features,
            bootstrap=self.bootstrap,
            n_jobs=1,
            random_state=int(rng.integers(2**31)),
        ).fit(X, y)
        return [from_sklearn(e) for e in rf.estimators_]

    def adapt(self, X, y) -> UpdateReport:
        """Show the model one gait cycle; add an update segment if the policy says so."""
        self._check_fitted()
        self._check_params()
        X = self._check_X(X, reset=False)
        y = self._check_y(y, X.shape[0])
        if X.shape[0] < 2:
            raise DataError("adapt needs at least 2 rows (one gait cycle) to compute R²")
        policy = as_policy(self.policy)
        pred = self.predict(X)
        r2, rmse = _r2(y, pred), float(np.sqrt(np.mean((y - pred) ** 2)))
        go, reason = policy.should_update(r2)
        if not go:
            return self._log(False, r2, rmse, 0.0, reason, None, ())
        shape = policy.segment_shape(self.update_n_estimators, self.update_max_depth)
        seq = self.last_seq_ + 1
        start = time.perf_counter()
        trees = self._fit_segment_trees(X, y, shape, seq)
        fit_time = time.perf_counter() - start
        new = Segment(trees, shape.weight, f"update-{seq}", seq, shape.max_depth)
        candidate = [*self.segments_, new]
        outcome = policy.settle(candidate, seq, lambda: _segment_means(candidate, X))
        reason = "; ".join(r for r in (reason, outcome.reason) if r)
        if not outcome.accepted:
            return self._log(False, r2, rmse, fit_time, reason, None, ())
        self.segments_ = list(outcome.segments)
        self.last_seq_ = seq
        self.feature_min_ = np.minimum(self.feature_min_, X.min(axis=0))
        self.feature_max_ = np.maximum(self.feature_max_, X.max(axis=0))
        return self._log(True, r2, rmse, fit_time, reason, seq, outcome.dropped_seqs)

    def _log(self, updated, r2, rmse, fit_time, reason, seq, dropped) -> UpdateReport:
        report = UpdateReport(updated, r2, rmse, fit_time, reason, seq, tuple(dropped), self.n_trees_, self.n_nodes_)
        self.update_log_.append(report)
        return report

    # ------------------------------------------------------------------ prediction
    def _packed(self) -> _Packed:
        key = _segments_key(self.segments_)
        cached = getattr(self, "_pack_cache", None)
        if cached is None or cached.key != key:
            cached = _pack_segments(self.segments_, key)
            self._pack_cache = cached
        return cached

    def predict(self, X) -> np.ndarray:
        """Weighted mean over all trees of all segments."""
        self._check_fitted()
        X = self._check_X(X, reset=False)
        p = self._packed()
        per_tree = predict_packed(p.packed, X)
        return per_tree @ p.tree_weight / p.tree_weight.sum()

    def segment_predictions(self, X) -> np.ndarray:
        """Mean prediction of each segment, shape (n_segments, n_rows)."""
        self._check_fitted()
        X = self._check_X(X, reset=False)
        return _segment_means_of(self._packed(), self.segments_, X)

    # ------------------------------------------------------------------ size
    @property
    def n_trees_(self) -> int:
        self._check_fitted()
        return sum(s.n_trees for s in self.segments_)

    @property
    def n_nodes_(self) -> int:
        self._check_fitted()
        return sum(s.n_nodes for s in self.segments_)

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.input_tags.allow_nan = False
        return tags


def _r2(y: np.ndarray, pred: np.ndarray) -> float:
    """R² as scikit-learn's r2_score (constant y: 1.0 if perfectly predicted, else 0.0)."""
    ss_res = float(np.sum((y - pred) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    if ss_tot == 0.0:
        return 1.0 if ss_res == 0.0 else 0.0
    return 1.0 - ss_res / ss_tot


def _pack_segments(segments: list[Segment], key: tuple = ()) -> _Packed:
    trees = [t for s in segments for t in s.trees]
    weights = np.concatenate([np.full(s.n_trees, float(s.weight)) for s in segments])
    bounds = np.concatenate([[0], np.cumsum([s.n_trees for s in segments])[:-1]]).astype(np.int64)
    return _Packed(key, pack(trees), weights, bounds)


def _segment_means(segments: list[Segment], X: np.ndarray) -> dict[int, np.ndarray]:
    """Per-segment mean prediction on X, keyed by segment seq (for redundancy rules)."""
    means = _segment_means_of(_pack_segments(segments), segments, X)
    return {s.seq: means[i] for i, s in enumerate(segments)}


def _segment_means_of(p: _Packed, segments: list[Segment], X: np.ndarray) -> np.ndarray:
    sums = np.add.reduceat(predict_packed(p.packed, X), p.bounds, axis=1)
    counts = np.array([s.n_trees for s in segments], dtype=np.float64)
    return (sums / counts).T


__all__ = ["HybridForestRegressor", "Segment", "UpdateReport", "ModelNotFittedError", "FITTERS"]
