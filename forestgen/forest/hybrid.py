"""The hybrid incremental forest (Dey et al.): a base forest plus per-user update segments.

``fit`` trains the base segment (a scikit-learn ``RandomForestRegressor``, converted to
:class:`~forestgen.forest.trees.TreeArrays`). ``adapt`` looks at one gait cycle: if the policy says so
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
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.ensemble import RandomForestRegressor
from sklearn.exceptions import NotFittedError
from sklearn.utils.validation import validate_data

from ..core.errors import DataError, ForestgenError
from ..core.metrics import r2_score
from .fastfit import fit_forest, resolve_max_features
from .policies import SegmentShape, as_policy, consolidation, pool_strides
from .trees import PackedTrees, TreeArrays, from_sklearn, pack, predict_packed

FITTERS = ("fast", "sklearn")  # by name; any object with fit_trees() is a fitter too (forestgen.fixed.fit_q.IntegerFitter)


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
    band: str = ""  # speed band the update was fitted on ('' = every band: the base, untagged updates)

    _cache: tuple | None = field(default=None, init=False, repr=False)

    @property
    def n_trees(self) -> int:
        return len(self.trees)

    def packed(self) -> PackedTrees:
        """The trees packed for vectorised prediction (cached; rebuilt if ``trees`` changes)."""
        key = tuple(map(id, self.trees))
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, pack(self.trees))
        return self._cache[1]

    def tree_sum(self, X: np.ndarray) -> np.ndarray:
        """Σ over this segment's trees of the prediction for each row of X."""
        return predict_packed(self.packed(), X).sum(axis=1)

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


def _is_int(v: object) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


class HybridForestRegressor(RegressorMixin, BaseEstimator):
    """Adaptive random forest: base segment from ``fit``, update segments from ``adapt``.

    Parameters follow scikit-learn's ``RandomForestRegressor`` for the base forest;
    ``update_n_estimators`` / ``update_max_depth`` shape the update segments (a
    :class:`~forestgen.forest.policies.WeightedSegments` rule in ``policy`` overrides them).
    ``policy`` is a rule from :mod:`forestgen.forest.policies`, a spec string, or None (update iff
    R² < 0.95). ``fitter`` is 'fast' (:func:`forestgen.forest.fastfit.fit_forest`), 'sklearn', or a
    fitter object whose ``fit_trees(model, X, y, n_trees, max_depth, seed, max_features)`` returns the
    update's trees (``max_features``: the resolved per-node subset, 0 = all features), such as
    :class:`forestgen.fixed.fit_q.IntegerFitter`, the device's integer fitter (``bootstrap`` does
    not apply to it).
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
        fitter: Any = "fast",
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
        """X as a finite float64 2-D array (scikit-learn's validation, errors as DataError)."""
        return self._validate(X, None, reset)[0]

    def _check_Xy(self, X, y, reset: bool) -> tuple[np.ndarray, np.ndarray]:
        return self._validate(X, y, reset)

    def _validate(self, X, y, reset: bool):
        kwargs = {"dtype": np.float64, "ensure_all_finite": True, "reset": reset}
        try:
            if y is None and not reset:
                return validate_data(self, X, **kwargs), None
            X, y = validate_data(self, X, y, y_numeric=True, **kwargs)
        except ValueError as exc:
            if isinstance(exc, DataError):
                raise
            raise DataError(f"{exc} (clean, interpolate or reshape the input)") from None
        return X, y

    def _check_params(self) -> None:
        if isinstance(self.fitter, str) and self.fitter not in FITTERS or not isinstance(self.fitter, str) and not callable(
                getattr(self.fitter, "fit_trees", None)):
            raise ForestgenError(f"fitter must be one of {FITTERS} or an object with fit_trees(), got {self.fitter!r}")
        for name in ("n_estimators", "update_n_estimators", "update_max_depth", "min_samples_leaf"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ForestgenError(f"{name} must be a positive integer, got {value!r}")
        for name, ok, what in (("max_depth", lambda v: v is None or _is_int(v) and v >= 1, "None or an integer >= 1"),
                               ("n_jobs", lambda v: v is None or _is_int(v) and (v >= 1 or v == -1),
                                "None, -1 or an integer >= 1"),
                               ("random_state", lambda v: v is None or isinstance(v, np.random.RandomState)
                                or _is_int(v) and 0 <= v < 2**32, "None, a RandomState or an integer 0..2**32-1")):
            if not ok(getattr(self, name)):
                raise ForestgenError(f"{name} must be {what}, got {getattr(self, name)!r}")
        as_policy(self.policy)

    # ------------------------------------------------------------------ fitting
    def fit(self, X, y) -> "HybridForestRegressor":
        """Fit the base segment on (X, y); forgets all updates."""
        self._check_params()
        X, y = self._check_Xy(X, y, reset=True)
        self.seed_ = self._root_seed()
        trees = self._sklearn_trees(X, y, self.n_estimators, self.max_depth, self.n_jobs, self.seed_)
        depth = self.max_depth if self.max_depth is not None else max(t.depth() for t in trees)
        self.segments_ = [Segment(trees, 1, "base", 0, int(depth))]
        self.q_base_ = None  # the base in fixed point, for an integer fitter (forestgen.fixed.fit_q.base_fixed_point)
        self.feature_min_ = X.min(axis=0)
        self.feature_max_ = X.max(axis=0)
        self.last_seq_ = 0
        self.update_log_: list[UpdateReport] = []
        self.strides_: list[tuple[np.ndarray, np.ndarray, str]] = []  # a consolidating policy's stored strides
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
        if not isinstance(self.fitter, str):
            mf = resolve_max_features(self.max_features, X.shape[1])
            return self.fitter.fit_trees(self, X, y, shape.n_trees, shape.max_depth, int(rng.integers(2**32)),
                                         0 if mf >= X.shape[1] else mf)
        if self.fitter == "fast":
            return fit_forest(
                X, y, shape.n_trees, shape.max_depth, rng,
                bootstrap=self.bootstrap, max_features=self.max_features, min_samples_leaf=self.min_samples_leaf,
            )
        return self._sklearn_trees(X, y, shape.n_trees, shape.max_depth, 1, int(rng.integers(2**31)))

    def _sklearn_trees(self, X, y, n_trees: int, max_depth, n_jobs: int, seed: int) -> list[TreeArrays]:
        """A scikit-learn RandomForestRegressor with this estimator's tree parameters, as TreeArrays."""
        rf = RandomForestRegressor(
            n_estimators=n_trees,
            max_depth=max_depth,
            min_samples_leaf=self.min_samples_leaf,
            max_features=self.max_features,
            bootstrap=self.bootstrap,
            n_jobs=n_jobs,
            random_state=seed,
        ).fit(X, y)
        return [from_sklearn(e) for e in rf.estimators_]

    def adapt(self, X, y, band: str = "") -> UpdateReport:
        """Show the model one gait cycle; add an update segment if the policy says so (a consolidating
        policy refits one segment on the stored strides of its last updates, this one included).

        ``band`` tags the new segment with the speed band of the cycle (:func:`forestgen.data.normative.speed_band` of its
        stride time); ``predict(X, band=...)`` can then use the base plus that band's segments."""
        self._check_fitted()
        self._check_params()
        X, y = self._check_Xy(X, y, reset=False)
        if X.shape[0] < 2:
            raise DataError("adapt needs at least 2 rows (one gait cycle) to compute R²")
        policy = as_policy(self.policy)
        pred = self.predict(X)
        r2, rmse = r2_score(y, pred), float(np.sqrt(np.mean((y - pred) ** 2)))
        go, reason = policy.should_update(r2)
        if not go:
            return self._log(False, r2, rmse, 0.0, reason, None, ())
        shape = policy.segment_shape(self.update_n_estimators, self.update_max_depth)
        seq = self.last_seq_ + 1
        cons = consolidation(policy)
        stored = None if cons is None else [*getattr(self, "strides_", []), (X, y, str(band))][-cons.strides:]
        fit_X, fit_y = (X, y) if stored is None else pool_strides(
            [(a, b) for a, b, _ in stored], cons.row_cap(getattr(self.fitter, "max_rows", None)))
        start = time.perf_counter()
        trees = self._fit_segment_trees(fit_X, fit_y, shape, seq)
        fit_time = time.perf_counter() - start
        seg_band = str(band) if stored is None else (stored[0][2] if len({b for *_, b in stored}) == 1 else "")
        new = Segment(trees, shape.weight, f"update-{seq}", seq, shape.max_depth, seg_band)
        candidate = [*self.segments_, new]
        outcome = policy.settle(candidate, seq, lambda: _segment_means(candidate, X))
        reason = "; ".join(r for r in (reason, outcome.reason) if r)
        if not outcome.accepted:
            return self._log(False, r2, rmse, fit_time, reason, None, ())
        self.segments_ = list(outcome.segments)
        self.last_seq_ = seq
        if stored is not None:
            self.strides_ = stored
        self.feature_min_ = np.minimum(self.feature_min_, X.min(axis=0))
        self.feature_max_ = np.maximum(self.feature_max_, X.max(axis=0))
        return self._log(True, r2, rmse, fit_time, reason, seq, outcome.dropped_seqs)

    def _log(self, updated, r2, rmse, fit_time, reason, seq, dropped) -> UpdateReport:
        report = UpdateReport(updated, r2, rmse, fit_time, reason, seq, tuple(dropped), self.n_trees_, self.n_nodes_)
        self.update_log_.append(report)
        return report

    # ------------------------------------------------------------------ prediction
    def predict(self, X, band: str | None = None) -> np.ndarray:
        """Weighted mean over all trees of all segments (``band``: only the untagged segments, the
        base among them, and those fitted in that speed band)."""
        self._check_fitted()
        segments = self.segments_ if band is None else [s for s in self.segments_ if s.band in ("", band)]
        return _weighted_mean(segments, self._check_X(X, reset=False))

    def segment_predictions(self, X) -> np.ndarray:
        """Mean prediction of each segment, shape (n_segments, n_rows)."""
        self._check_fitted()
        X = self._check_X(X, reset=False)
        return np.stack([s.tree_sum(X) / s.n_trees for s in self.segments_])

    # ------------------------------------------------------------------ size
    @property
    def n_trees_(self) -> int:
        self._check_fitted()
        return sum(s.n_trees for s in self.segments_)

    @property
    def n_nodes_(self) -> int:
        self._check_fitted()
        return sum(s.n_nodes for s in self.segments_)


def _weighted_mean(segments: list[Segment], X: np.ndarray) -> np.ndarray:
    """Σ_s w_s Σ_{t∈s} tree_t(x) / Σ_s w_s n_s."""
    total = sum(float(s.weight) * s.tree_sum(X) for s in segments)
    return total / float(sum(s.weight * s.n_trees for s in segments))


def _segment_means(segments: list[Segment], X: np.ndarray) -> dict[int, np.ndarray]:
    """Per-segment mean prediction on X, keyed by segment seq (for redundancy rules)."""
    return {s.seq: s.tree_sum(X) / s.n_trees for s in segments}


__all__ = ["HybridForestRegressor", "Segment", "UpdateReport", "ModelNotFittedError", "FITTERS"]
