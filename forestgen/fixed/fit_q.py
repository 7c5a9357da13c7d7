"""The integer update fitter, Python reference of ``templates/runtime/fg_fit.h`` (spec: docs/fit-q.md).

:func:`fit_segment_q` fits a bootstrap forest on one int16 cycle (inputs in the model's input Q
formats, targets in its leaf Q format) with integer rules only and returns the segment as the
C runtime walks it (a :class:`~forestgen.fixed.fixedpoint.FixedSegment`: pre-order node words, roots,
weight). ``fg_fit_segment()`` in C produces the same node words.

The C fits tree by tree, depth first; this reference grows all trees level by level at once
(the entry layout of :mod:`forestgen.forest.fastfit`), which gives the same trees because every node's
split depends only on its own rows. Sums of integers are carried in float64 where numpy needs
it; every such sum stays below 2^53 and is exact (docs/fit-q.md, "No overflow").
"""

from __future__ import annotations

import copy
import numbers
from dataclasses import dataclass
from typing import Any, ClassVar, Sequence

import numpy as np

from ..core.errors import DataError, ForestgenError
from ..forest.fastfit import (
    UNDEFINED,
    Entries,
    assemble_trees,
    drop_entries,
    level_sums,
    number_children,
    partition_entries,
)
from ..forest.trees import LEAF, TreeArrays
from .fixedpoint import FixedSegment, layout_tree, pack_segment, quantize
from .nodeword import decode_nodes

MAX_ROWS = 256  # FG_FIT_MAX_ROWS
MAX_FEATURES = 16  # FG_FIT_MAX_FEATURES
MAX_DEPTH = 16  # FG_FIT_MAX_DEPTH (the loader's FG_SEGMENT_MAX_DEPTH)
THRESHOLD_RULES = {"lower": 0, "mid": 1}  # FG_FIT_THRESHOLD_LOWER / FG_FIT_THRESHOLD_MID
SEED_GOLDEN = 0x9E3779B9
SEED_ZERO = 0x6D2B79F5
_M32 = np.uint64(0xFFFFFFFF)


def mix32(z: np.ndarray) -> np.ndarray:
    """murmur3's 32-bit finaliser (``fg_fit_mix32``), on uint64 arrays holding uint32 values."""
    z = np.asarray(z, dtype=np.uint64) & _M32
    z ^= z >> np.uint64(16)
    z = (z * np.uint64(0x85EBCA6B)) & _M32
    z ^= z >> np.uint64(13)
    z = (z * np.uint64(0xC2B2AE35)) & _M32
    z ^= z >> np.uint64(16)
    return z


def tree_seeds(seed: int, n_trees: int, first_tree: int = 0) -> np.ndarray:
    """The xorshift32 start state of trees ``first_tree ..`` (``fg_fit_tree_seed``), never 0."""
    t = np.arange(first_tree + 1, first_tree + n_trees + 1, dtype=np.uint64)
    s = mix32((np.uint64(seed) + np.uint64(SEED_GOLDEN) * t) & _M32)
    return np.where(s == 0, np.uint64(SEED_ZERO), s)


def node_rotation(state: np.ndarray, heap: np.ndarray, n_features: int) -> np.ndarray:
    """First feature the search of node ``heap`` visits (``fg_fit_node_rotation``)."""
    key = mix32((np.asarray(state, np.uint64) + np.asarray(heap, np.uint64) * np.uint64(0x85EBCA6B)) & _M32)
    return ((key * np.uint64(n_features)) >> np.uint64(32)).astype(np.int64)


def node_visit_rank(state: np.ndarray, heap: np.ndarray, n_features: int, max_features: int = 0) -> np.ndarray:
    """(nodes, F): the position of each feature in the visit order of each node (``fg_fit_node_visit``).

    All features (``max_features`` 0 or >= F): from :func:`node_rotation` on, cyclic. Else a
    Fisher-Yates shuffle from z = fmix32(state + heap · 0x85EBCA6B): for i = 0..F-2, z = xorshift32(z),
    j = i + ((z · (F − i)) >> 32), swap positions i and j of 0..F-1.
    """
    f = np.arange(n_features, dtype=np.int64)
    if max_features == 0 or max_features >= n_features:
        return (f[None, :] - node_rotation(state, heap, n_features)[:, None]) % n_features
    z = mix32((np.asarray(state, np.uint64) + np.asarray(heap, np.uint64) * np.uint64(0x85EBCA6B)) & _M32)
    visit = np.tile(f, (z.shape[0], 1))
    rows = np.arange(z.shape[0])
    for i in range(n_features - 1):
        z ^= (z << np.uint64(13)) & _M32
        z ^= z >> np.uint64(17)
        z ^= (z << np.uint64(5)) & _M32
        j = i + ((z * np.uint64(n_features - i)) >> np.uint64(32)).astype(np.int64)
        vi = visit[:, i].copy()
        visit[:, i] = visit[rows, j]
        visit[rows, j] = vi
    rank = np.empty_like(visit)
    rank[rows[:, None], visit] = f[None, :]
    return rank


def bootstrap_counts_q(seed: int, n_trees: int, n: int, first_tree: int = 0) -> np.ndarray:
    """(n_trees, n) bootstrap counts: n xorshift32 draws per tree, row = (state · n) >> 32."""
    state = tree_seeds(seed, n_trees, first_tree)
    counts = np.zeros((n_trees, n), dtype=np.int64)
    trees = np.arange(n_trees)
    for _ in range(n):
        state ^= (state << np.uint64(13)) & _M32
        state ^= state >> np.uint64(17)
        state ^= (state << np.uint64(5)) & _M32
        counts[trees, ((state * np.uint64(n)) >> np.uint64(32)).astype(np.int64)] += 1
    return counts


def _int(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= value <= hi:
        raise ForestgenError(f"{name} must be an integer in {lo}..{hi}, got {value!r}")
    return int(value)


def _check(Xq: Any, yq: Any, n_features: int | None) -> tuple[np.ndarray, np.ndarray]:
    X, y = np.asarray(Xq), np.asarray(yq)
    if X.ndim != 2 or not 1 <= X.shape[0] <= MAX_ROWS or not 1 <= X.shape[1] <= MAX_FEATURES:
        raise DataError(f"Xq must be (n, F) with n in 1..{MAX_ROWS} and F in 1..{MAX_FEATURES}, got {X.shape}")
    if n_features is not None and n_features != X.shape[1]:
        raise DataError(f"n_features={n_features} but Xq has {X.shape[1]} columns")
    if y.shape != (X.shape[0],):
        raise DataError(f"yq must hold one value per row of Xq ({X.shape[0]}), got shape {y.shape}")
    for name, a in (("Xq", X), ("yq", y)):
        if not np.issubdtype(a.dtype, np.integer) or a.min() < -32768 or a.max() > 32767:
            raise DataError(f"{name} must be int16 values (quantize the cycle with the model's Q formats first)")
    return X.astype(np.int64), y.astype(np.int64)


def _best_splits_q(ent: Entries, W: np.ndarray, S: np.ndarray, C: np.ndarray, rank: np.ndarray, msl: int,
                   mid: bool, mf: int):
    """Best split of every node in ``ent.perm``: node ids, feature, threshold, ok.

    Maximises G = D²/(W_L·W_R), D = S_L·W − S·W_L, exactly: G = q + rem/d with
    q = D² // d (int64) and rem/d in float64, which ranks rem/d exactly (denominators
    <= 2^14, so distinct fractions differ by >= 2^-28 and equal ones round equally).
    Ties: the feature visited first (``rank[node, f]``, :func:`node_visit_rank`), then the lowest
    position (= lowest threshold). With ``mf`` (0 < mf < F) a node searches the features of rank
    < max(mf, j + 1), j = the lowest rank of a feature that has a candidate.
    """
    lv = level_sums(ent)
    p, m, nd, starts, last, seg_of, starts_f = lv.p, lv.m, lv.nd, lv.starts, lv.last, lv.seg_of, lv.starts_f
    wl, sl, cl, xs = lv.wl.astype(np.int64), lv.wyl.astype(np.int64), lv.cl, lv.xs
    node_of = lv.node_of
    n_seg = starts.shape[0]
    w, s = W.take(node_of), S.take(node_of)
    cr = C.take(node_of) - cl
    valid = np.zeros((p, m), dtype=bool)
    np.greater(xs[:, 1:], xs[:, :-1], out=valid[:, :-1])
    valid[:, last] = False
    delta = sl * w - s * wl
    a2 = delta * delta  # <= 2^60
    valid &= (cl >= msl) & (cr >= msl) & (a2 > 0)  # a split must reduce the impurity (G > 0)
    seg_rank = rank.take(nd.take(starts), axis=0)  # (n_seg, p): each node's rank of each feature
    visit = seg_rank.T.take(seg_of, axis=1)  # (p, m)
    if 0 < mf < p:  # the features of rank < max(mf, first rank with a candidate + 1)
        has = np.maximum.reduceat(valid.ravel().astype(np.int8), starts_f).reshape(p, n_seg) > 0
        j = np.where(has, seg_rank.T, p).min(axis=0)
        valid &= visit < np.maximum(mf, j + 1).take(seg_of)[None, :]
    d = np.where(valid, wl * (w - wl), 1)
    q = np.where(valid, a2 // d, -1)
    rem = a2 - (a2 // d) * d

    def per_node_max(v: np.ndarray) -> np.ndarray:
        return np.maximum.reduceat(v.ravel(), starts_f).reshape(p, n_seg).max(axis=0).take(seg_of)

    top = valid & (q == per_node_max(q))
    frac = np.where(top, rem / d, -1.0)
    win = top & (frac == per_node_max(frac))
    key = np.where(win, visit * m + np.arange(m), p * m)
    first = np.minimum.reduceat(key.ravel(), starts_f).reshape(p, n_seg).min(axis=0)
    ok = first < p * m
    first = np.where(ok, first, 0)
    feat = np.argmax(seg_rank == (first // m)[:, None], axis=1)
    at = first % m
    lower = xs.ravel().take(feat * m + at)
    if mid:  # floor of the mean of the two adjacent distinct values (at + 1 is inside the node)
        lower = np.floor_divide(lower + xs.ravel().take(feat * m + np.minimum(at + 1, m - 1)), 2)
    return nd.take(starts), feat, lower, ok


def _grow(X: np.ndarray, y: np.ndarray, counts: np.ndarray, states: np.ndarray, max_depth: int, mss: int, msl: int,
          mid: bool, mf: int = 0) -> list[TreeArrays]:
    """All trees level by level (the loop of fastfit.fit_forest with the integer rules);
    ``states`` are the trees' start states (for the per-node feature order), ``mf`` max_features."""
    n_trees = counts.shape[0]
    heap = np.ones(n_trees, dtype=np.int64)
    ent = Entries(counts, X.astype(np.float64), y.astype(np.float64))
    node_tree = np.arange(n_trees)
    node_id = np.zeros(n_trees, dtype=np.int64)
    next_id = np.ones(n_trees, dtype=np.int64)
    levels, depth = [], 0
    while node_tree.size:
        k = node_tree.shape[0]
        e = ent.perm[0]
        nd = ent.node.take(e)
        W = np.bincount(nd, ent.w.take(e), minlength=k).astype(np.int64)  # exact: integers < 2^53
        S = np.bincount(nd, ent.wy.take(e), minlength=k).astype(np.int64)
        C = np.bincount(nd, minlength=k)
        value = np.floor_divide(2 * S + W, 2 * W)
        can = (C >= mss) & (depth < max_depth)  # a pure node has no split with D != 0: a leaf
        feat = np.full(k, UNDEFINED, dtype=np.int64)
        thr = np.full(k, float(UNDEFINED))
        if can.any():
            ent.perm = drop_entries(ent.perm, can.take(nd))
            rank = node_visit_rank(states.take(node_tree), heap, X.shape[1], mf)
            seg_node, f, t, ok = _best_splits_q(ent, W, S, C, rank, msl, mid, mf)
            feat[seg_node[ok]] = f[ok]
            thr[seg_node[ok]] = t[ok]
        left, sk, s_tree = number_children(node_tree, feat, next_id)
        levels.append((node_tree, node_id, feat, thr, value.astype(np.float64), left))
        if not sk.size:
            break
        ent.perm = partition_entries(ent, feat, thr, sk)
        node_tree = np.repeat(s_tree, 2)
        node_id = np.stack([left[sk], left[sk] + 1], axis=1).ravel()
        heap = np.stack([2 * heap[sk], 2 * heap[sk] + 1], axis=1).ravel()
        depth += 1
    return assemble_trees(levels, next_id)


def fit_segment_q(
    Xq: Any,
    yq: Any,
    n_trees: int,
    max_depth: int,
    seed: int,
    *,
    n_features: int | None = None,
    min_samples_split: int = 2,
    min_samples_leaf: int = 1,
    threshold: str = "lower",
    max_features: int = 0,
    weight: int = 1,
    label: str = "update-q",
    first_tree: int = 0,
    threshold_rule: int | None = None,
) -> FixedSegment:
    """Fit one update segment in integer arithmetic (docs/fit-q.md); same words as ``fg_fit_segment``.

    ``Xq`` int16 (n × F, the model's input Q formats), ``yq`` int16 (leaf Q format), n <= 256,
    F <= 16. ``min_samples_split`` 0/1 mean 2, ``min_samples_leaf`` 0 means 1 (as the C config).
    ``threshold`` 'lower' (the lower of the two adjacent distinct values, the default) or 'mid'
    (floor of their mean; ``threshold_rule = FG_FIT_THRESHOLD_MID``); ``threshold_rule`` 0 / 1, the C
    config's field (FG_FIT_THRESHOLD_LOWER / _MID), is the same choice by number (not both). ``max_features`` 0 (or >= F):
    every node searches all features; else that many of a per-node shuffle, and more while none splits.
    ``first_tree`` (``fg_fit_config_t.first_tree``): fit trees ``first_tree .. first_tree + n_trees - 1``
    of the seed's stream (each tree depends only on (seed, tree index): a segment fitted in chunks
    concatenates to the one fitted at once). Returns a :class:`~forestgen.fixed.fixedpoint.FixedSegment`
    (``.nodes`` uint32 pre-order node words, ``.roots``, ``.n_trees``, ``.weight``) for ``FixedPointForest.from_words``/``export_blobs``.
    """
    n_trees = _int("n_trees", n_trees, 1, 0xFFFF)
    max_depth = _int("max_depth", max_depth, 0, MAX_DEPTH)
    seed = _int("seed", seed, 0, 0xFFFFFFFF)
    msl = max(_int("min_samples_leaf", min_samples_leaf, 0, 0xFFFF), 1)
    mss = max(_int("min_samples_split", min_samples_split, 0, 0xFFFF), 2, 2 * msl)
    weight = _int("weight", weight, 1, 0xFFFF)
    mf = _int("max_features", max_features, 0, 0xFFFF)
    first = _int("first_tree", first_tree, 0, 0xFFFF)
    if threshold_rule is not None:
        rule = _int("threshold_rule", threshold_rule, 0, max(THRESHOLD_RULES.values()))
        if threshold != "lower":
            raise ForestgenError("give threshold= or threshold_rule=, not both")
        threshold = {v: k for k, v in THRESHOLD_RULES.items()}[rule]
    if threshold not in THRESHOLD_RULES:
        raise ForestgenError(f"threshold must be one of {sorted(THRESHOLD_RULES)}, got {threshold!r}")
    X, y = _check(Xq, yq, n_features)
    counts = bootstrap_counts_q(seed, n_trees, X.shape[0], first)
    trees = _grow(X, y, counts, tree_seeds(seed, n_trees, first), max_depth, mss, msl, threshold == "mid", mf)
    zero = np.zeros(X.shape[1], dtype=np.int64)
    laid = [layout_tree(t, zero, f"{label} tree {i}") for i, t in enumerate(trees)]
    return pack_segment(laid, weight, label, 0)


def segment_trees(segment: Any, input_frac_bits: Sequence[int], leaf_frac_bits: int) -> list[TreeArrays]:
    """The float trees of an integer segment, for :class:`~forestgen.forest.hybrid.Segment`.

    Threshold ``(v + 0.5)·2^-f`` and leaf ``v·2^-fl``: ``quantize(..., input_frac_bits,
    leaf_frac_bits)`` of a model holding these trees gives back exactly the same node words, and
    on raw float inputs the float tree routes like ``rint(x·2^f) <= v`` (up to the tie at .5).
    """
    nodes = np.asarray(segment.nodes, dtype=np.uint32)
    roots = [int(r) for r in np.asarray(segment.roots)] + [nodes.size]
    ifb = np.asarray(input_frac_bits, dtype=np.int64)
    out = []
    for a, b in zip(roots[:-1], roots[1:]):
        r, f, v = decode_nodes(nodes[a:b])
        idx = np.arange(b - a)
        inner = r != 0
        out.append(TreeArrays(
            feature=np.where(inner, f, UNDEFINED).astype(np.int32),
            threshold=np.where(inner, np.ldexp(v + 0.5, -ifb[f]), float(UNDEFINED)),
            left=np.where(inner, idx + 1, LEAF).astype(np.int32),
            right=np.where(inner, idx + r, LEAF).astype(np.int32),
            value=np.ldexp(v.astype(np.float64), -int(leaf_frac_bits)),
        ))
    return out





def base_fixed_point(model: Any) -> Any:
    """The base segment of a hybrid model quantized as its export has it (``quantize`` of the base
    alone: the device's input and leaf Q formats); cached on the model as ``q_base_``."""
    fp = getattr(model, "q_base_", None)
    if fp is None:
        base = copy.copy(model)
        base.segments_ = model.segments_[:1]
        fp = model.q_base_ = quantize(base)
    return fp


def fit_trees_q(model: Any, X: np.ndarray, y: np.ndarray, n_trees: int, max_depth: int, seed: int,
                threshold: str = "lower", max_features: int = 0) -> list[TreeArrays]:
    """Float trees of an integer-fitted update of ``model`` on one float cycle (the 'integer' fitter
    of HybridForestRegressor): quantize the cycle with the base formats (targets saturate to int16),
    :func:`fit_segment_q`, back to float trees (:func:`segment_trees`)."""
    fp = base_fixed_point(model)
    yq = np.clip(np.rint(np.asarray(y, dtype=np.float64) * 2.0**fp.leaf_frac_bits), -32768, 32767).astype(np.int16)
    seg = fit_segment_q(fp.quantize_inputs(X), yq, n_trees, max_depth, seed,
                        min_samples_leaf=int(model.min_samples_leaf), threshold=threshold, max_features=max_features)
    return segment_trees(seg, fp.input_frac_bits, fp.leaf_frac_bits)



@dataclass(frozen=True)
class IntegerFitter:
    """The device's integer fitter as a :class:`~forestgen.forest.hybrid.HybridForestRegressor` update
    fitter (``HybridForestRegressor(fitter=IntegerFitter("mid"))``): each update is
    :func:`fit_trees_q` with threshold rule ``threshold``; its name is 'integer' (lower rule) or
    'integer-<rule>'."""

    threshold: str = "lower"
    max_rows: ClassVar[int] = MAX_ROWS  # rows one fit takes (FG_FIT_MAX_ROWS; a consolidation pools at most these)

    def __post_init__(self) -> None:
        if self.threshold not in THRESHOLD_RULES:
            raise ForestgenError(f"threshold must be one of {sorted(THRESHOLD_RULES)}, got {self.threshold!r}")

    def __str__(self) -> str:
        return "integer" if self.threshold == "lower" else f"integer-{self.threshold}"

    def fit_trees(self, model: Any, X: np.ndarray, y: np.ndarray, n_trees: int, max_depth: int, seed: int,
                  max_features: int = 0) -> list[TreeArrays]:
        """The update's float trees (:func:`fit_trees_q`)."""
        return fit_trees_q(model, X, y, n_trees, max_depth, seed, threshold=self.threshold, max_features=max_features)


__all__ = ["IntegerFitter", "fit_segment_q", "segment_trees", "fit_trees_q", "base_fixed_point", "bootstrap_counts_q", "tree_seeds", "mix32",
           "node_visit_rank"]
