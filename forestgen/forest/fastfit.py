"""A fast numpy fitter of a bootstrap regression forest on one gait cycle (the update step).

All trees grow level by level at once. Each (tree, in-bag row) pair is an *entry*; for every
feature the entries are kept grouped by their current node and sorted by the feature inside the
node (one presort, then a stable partition per level), so the best split of every node of every
tree, for every feature, comes from one set of prefix sums of bootstrap weight and weight·y.

Split semantics are scikit-learn's (``DecisionTreeRegressor``, criterion 'squared_error'):

* inputs are cast to float32; two consecutive sorted values are distinct iff they differ by more
  than 1e-7 (scikit-learn's ``FEATURE_THRESHOLD``); a candidate threshold is
  ``x_i/2 + x_j/2`` in float64, or ``x_i`` if that rounds to ``x_j``; a row goes left iff
  ``float32(x) <= threshold``;
* the split maximises ``S_L²/W_L + S_R²/W_R`` (weighted sums of y / weights, the proxy of the
  MSE decrease); ties go to the lowest feature index, then the lowest threshold;
* a node is a leaf at ``max_depth``, with fewer than 2 (or ``2·min_samples_leaf``) distinct rows,
  with impurity <= float64 eps, or when no split leaves ``min_samples_leaf`` rows on each side;
* ``max_features`` < n_features draws that many non-constant features per node (fewer when the
  node has fewer non-constant features), as scikit-learn does; the random stream differs.

Nodes are emitted in breadth-first order (parents before children; ``TreeArrays.validate``
passes), leaves have ``feature == -2``, ``threshold == -2.0``, like scikit-learn.

Run ``python -m forestgen.forest.fastfit`` for the benchmark against scikit-learn.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np

from ..core.errors import DataError, ForestgenError
from ..core.timing import median_ms
from .trees import LEAF, TreeArrays

FEATURE_THRESHOLD = 1e-7
EPSILON = float(np.finfo(np.float64).eps)
UNDEFINED = -2


def resolve_max_features(max_features, n_features: int) -> int:
    """Number of features tried per node, with scikit-learn's meaning of ``max_features``."""
    if max_features is None:
        return n_features
    if isinstance(max_features, str):
        if max_features == "sqrt":
            return max(1, int(np.sqrt(n_features)))
        if max_features == "log2":
            return max(1, int(np.log2(n_features)))
    elif isinstance(max_features, numbers.Integral) and not isinstance(max_features, bool):
        if 1 <= max_features <= n_features:
            return int(max_features)
    elif isinstance(max_features, numbers.Real) and 0.0 < max_features <= 1.0:
        return max(1, int(max_features * n_features))
    raise ForestgenError(
        f"max_features must be None, 'sqrt', 'log2', an int in 1..{n_features} or a float in (0, 1], got {max_features!r}"
    )


def _check_inputs(X, y, n_trees, max_depth, min_samples_leaf) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise DataError(f"X must be a non-empty 2-D array (rows × features), got shape {X.shape}")
    if y.shape[0] != X.shape[0]:
        raise DataError(f"y has {y.shape[0]} values but X has {X.shape[0]} rows")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(y))):
        raise DataError("X or y contains NaN or infinity; clean the cycle first")
    for name, value in (("n_trees", n_trees), ("min_samples_leaf", min_samples_leaf)):
        if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
            raise ForestgenError(f"{name} must be a positive integer, got {value!r}")
    if max_depth is not None and (not isinstance(max_depth, numbers.Integral) or max_depth < 0):
        raise ForestgenError(f"max_depth must be None or a non-negative integer, got {max_depth!r}")
    return np.asarray(X, dtype=np.float32).astype(np.float64), y


def _bootstrap_counts(rng: np.random.Generator, n_trees: int, n: int, bootstrap: bool) -> np.ndarray:
    if not bootstrap:
        return np.ones((n_trees, n), dtype=np.int64)
    draws = rng.integers(0, n, size=(n_trees, n)) + (np.arange(n_trees) * n)[:, None]
    return np.bincount(draws.ravel(), minlength=n_trees * n).reshape(n_trees, n)


class Entries:
    """The (tree, in-bag row) pairs with their weight and targets.

    ``perm`` (n_features, n_active) holds, per feature, the ids of the entries of the nodes still
    being split, grouped by node (same node order in every row) and sorted by the feature inside.
    """

    def __init__(self, counts: np.ndarray, X: np.ndarray, y: np.ndarray) -> None:
        self.tree, self.row = np.nonzero(counts)
        n_entries = self.tree.shape[0]
        self.w = counts[self.tree, self.row].astype(np.float64)
        self.wy = self.w * y[self.row]
        self.wy2 = self.wy * y[self.row]
        self.node = self.tree.copy()  # level-local node index; root of tree t is node t
        self.xT = np.ascontiguousarray(X[self.row].T).ravel()  # x[f, e] at f * n_entries + e
        self.feature_offset = (np.arange(X.shape[1]) * n_entries)[:, None]
        eid = np.full(counts.shape, -1, dtype=np.int64)
        eid[self.tree, self.row] = np.arange(n_entries)
        order = np.argsort(X, axis=0, kind="stable")
        self.perm = np.stack([eid[:, order[:, f]][counts[:, order[:, f]] > 0] for f in range(X.shape[1])])


def _segments(nd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Starts, last index and segment number of each position of a sorted node-id array."""
    is_start = np.empty(nd.shape[0], dtype=bool)
    is_start[0] = True
    np.not_equal(nd[1:], nd[:-1], out=is_start[1:])
    starts = np.flatnonzero(is_start)
    last = np.append(starts[1:], nd.shape[0]) - 1
    return starts, last, np.cumsum(is_start) - 1


def _left_sums(values: np.ndarray, starts_flat: np.ndarray, seg_of_flat: np.ndarray) -> np.ndarray:
    """Within-segment inclusive prefix sums of a flat array made of consecutive segments."""
    c = np.cumsum(values)
    before = np.concatenate(([0.0], c)).take(starts_flat)
    return c - before.take(seg_of_flat)


@dataclass(frozen=True)
class Level:
    """Per (feature, position) prefix sums of the entries of one level, grouped by node."""

    p: int  # features
    m: int  # entries (positions per feature)
    nd: np.ndarray  # node of each position (row 0's order; the same in every row)
    starts: np.ndarray  # first position of each node segment
    last: np.ndarray  # last position of each node segment
    seg_of: np.ndarray  # segment of each position
    starts_f: np.ndarray  # segment starts in the flattened (p × m) array
    node_of: np.ndarray  # node id of each position
    wl: np.ndarray  # (p, m) left weight if the split is after this position
    wyl: np.ndarray  # (p, m) left weighted sum of y
    cl: np.ndarray  # (m,) left rows
    xs: np.ndarray  # (p, m) feature values in the sorted order


def level_sums(ent: Entries) -> Level:
    """The prefix sums of every node and feature of ``ent.perm`` (shared with forestgen.fixed.fit_q)."""
    P = ent.perm
    p, m = P.shape
    nd = ent.node[P[0]]
    starts, last, seg_of = _segments(nd)
    n_seg = starts.shape[0]
    starts_f = (starts[None, :] + (np.arange(p) * m)[:, None]).ravel()
    seg_of_f = (seg_of[None, :] + (np.arange(p) * n_seg)[:, None]).ravel()
    flat = P.ravel()
    wl = _left_sums(ent.w.take(flat), starts_f, seg_of_f).reshape(p, m)
    wyl = _left_sums(ent.wy.take(flat), starts_f, seg_of_f).reshape(p, m)
    return Level(p, m, nd, starts, last, seg_of, starts_f, nd.take(starts).take(seg_of), wl, wyl,
                  np.arange(1, m + 1) - starts.take(seg_of), ent.xT.take(P + ent.feature_offset))


def _best_splits(ent: Entries, totals, mf: int, msl: int, rng) -> tuple:
    """Best (feature, threshold) of every node present in ``ent.perm``; returns node ids,
    feature, threshold and ok (a valid split exists)."""
    Wn, WYn, Cn = totals
    lv = level_sums(ent)
    p, m, nd, starts, last, seg_of, starts_f = lv.p, lv.m, lv.nd, lv.starts, lv.last, lv.seg_of, lv.starts_f
    wl, wyl, node_of, cl, xs = lv.wl, lv.wyl, lv.node_of, lv.cl, lv.xs
    n_seg = starts.shape[0]
    wr = Wn.take(node_of) - wl
    wyr = WYn.take(node_of) - wyl
    cr = Cn.take(node_of) - cl
    valid = np.zeros((p, m), dtype=bool)
    np.greater(xs[:, 1:], xs[:, :-1] + FEATURE_THRESHOLD, out=valid[:, :-1])
    valid[:, last] = False
    valid &= (cl >= msl) & (cr >= msl)
    with np.errstate(divide="ignore", invalid="ignore"):
        proxy = wyl * wyl / wl + wyr * wyr / wr
    np.copyto(proxy, -np.inf, where=~valid)
    seg_best = np.maximum.reduceat(proxy.ravel(), starts_f).reshape(p, n_seg)
    if mf < p:
        seg_best = _mask_features(seg_best, xs, starts, last, mf, rng)
    feat = np.argmax(seg_best, axis=0)
    best = seg_best.max(axis=0)
    at = np.arange(m)
    chosen = proxy.ravel().take(feat.take(seg_of) * m + at)
    first = np.maximum.reduceat(np.where(chosen == best.take(seg_of), m - at, 0), starts)
    pos = np.minimum(m - first, m - 2)
    xsf = xs.ravel()
    xi, xj = xsf.take(feat * m + pos), xsf.take(feat * m + pos + 1)
    thr = xi / 2.0 + xj / 2.0
    thr = np.where((thr == xj) | ~np.isfinite(thr), xi, thr)
    return nd.take(starts), feat, thr, best > -np.inf


def _mask_features(seg_best, xs, starts, last, mf, rng) -> np.ndarray:
    """Keep, per node, ``mf`` random features among the non-constant ones (scikit-learn's draw)."""
    constant = xs[:, last] <= xs[:, starts] + FEATURE_THRESHOLD
    keys = rng.random(seg_best.shape)
    keys[constant] = np.inf
    rank = np.argsort(np.argsort(keys, axis=0), axis=0)
    return np.where(rank < mf, seg_best, -np.inf)


def fit_forest(
    X,
    y,
    n_trees: int,
    max_depth: int | None,
    rng,
    bootstrap: bool = True,
    max_features=None,
    min_samples_leaf: int = 1,
) -> list[TreeArrays]:
    """Fit ``n_trees`` regression trees (bootstrap counts as sample weights) with scikit-learn's
    CART semantics; ``rng`` is a ``numpy.random.Generator`` or a seed."""
    X, y = _check_inputs(X, y, n_trees, max_depth, min_samples_leaf)
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    n, p = X.shape
    mf = resolve_max_features(max_features, p)
    msl = int(min_samples_leaf)
    ent = Entries(_bootstrap_counts(rng, n_trees, n, bootstrap), X, y)
    node_tree = np.arange(n_trees)
    node_id = np.zeros(n_trees, dtype=np.int64)
    next_id = np.ones(n_trees, dtype=np.int64)
    levels = []
    depth = 0
    while node_tree.size:
        k = node_tree.shape[0]
        e = ent.perm[0]
        nd = ent.node.take(e)
        Wn = np.bincount(nd, ent.w.take(e), minlength=k)
        WYn = np.bincount(nd, ent.wy.take(e), minlength=k)
        value = WYn / Wn
        impurity = np.bincount(nd, ent.wy2.take(e), minlength=k) / Wn - value * value
        Cn = np.bincount(nd, minlength=k)
        can = (Cn >= max(2, 2 * msl)) & (impurity > EPSILON)
        if max_depth is not None and depth >= max_depth:
            can[:] = False
        feat = np.full(k, UNDEFINED, dtype=np.int64)
        thr = np.full(k, float(UNDEFINED))
        if can.any():
            ent.perm = drop_entries(ent.perm, can.take(nd))
            seg_node, f, t, ok = _best_splits(ent, (Wn, WYn, Cn), mf, msl, rng)
            feat[seg_node[ok]] = f[ok]
            thr[seg_node[ok]] = t[ok]
        left, sk, s_tree = number_children(node_tree, feat, next_id)
        levels.append((node_tree, node_id, feat, thr, value, left))
        if not sk.size:
            break
        ent.perm = partition_entries(ent, feat, thr, sk)
        node_tree = np.repeat(s_tree, 2)
        node_id = np.stack([left[sk], left[sk] + 1], axis=1).ravel()
        depth += 1
    return assemble_trees(levels, next_id)


def number_children(node_tree: np.ndarray, feat: np.ndarray, next_id: np.ndarray):
    """Per-tree ids of the children of this level's split nodes (left = id, right = id + 1);
    advances ``next_id`` in place. Returns (left id per node or LEAF, split nodes, their trees)."""
    left = np.full(node_tree.shape[0], LEAF, dtype=np.int64)
    sk = np.flatnonzero(feat != UNDEFINED)
    s_tree = node_tree[sk]
    rank = np.arange(sk.shape[0]) - np.searchsorted(s_tree, s_tree, side="left")
    left[sk] = next_id[s_tree] + 2 * rank
    next_id += 2 * np.bincount(s_tree, minlength=next_id.shape[0])
    return left, sk, s_tree


def drop_entries(perm: np.ndarray, keep_first_row: np.ndarray) -> np.ndarray:
    """Keep the entries flagged in row 0's order (every row holds the same entries)."""
    if keep_first_row.all():
        return perm
    keep_ids = np.zeros(perm.max() + 1, dtype=bool)
    keep_ids[perm[0][keep_first_row]] = True
    return perm[keep_ids[perm]].reshape(perm.shape[0], -1)


def partition_entries(ent: Entries, feat, thr, sk) -> np.ndarray:
    """Send entries to their child (new level-local node index) and regroup each feature's order."""
    child_rank = np.full(feat.shape[0], -1, dtype=np.int64)
    child_rank[sk] = 2 * np.arange(sk.shape[0])
    e = ent.perm[0]
    node = ent.node.take(e)
    f = np.maximum(feat.take(node), 0)
    go_right = ent.xT.take(f * ent.node.shape[0] + e) > thr.take(node)
    rank = child_rank.take(node)
    new_node = np.full(ent.node.shape[0], -1, dtype=np.int64)
    new_node[e] = np.where(rank >= 0, rank + go_right, -1)
    ent.node = new_node
    perm = drop_entries(ent.perm, new_node.take(e) >= 0)
    if not perm.size:
        return perm
    key = new_node.take(perm)
    key = key.astype(np.uint16) if key.max() < 65536 else key
    order = np.argsort(key, axis=1, kind="stable")
    return perm.ravel().take(order + (np.arange(perm.shape[0]) * perm.shape[1])[:, None])


def assemble_trees(levels, sizes: np.ndarray) -> list[TreeArrays]:
    """Scatter the per-level node records into per-tree breadth-first arrays."""
    tree, nid, feat, thr, value, left = (np.concatenate(c) for c in zip(*levels))
    offsets = np.concatenate(([0], np.cumsum(sizes)))
    at = offsets.take(tree) + nid
    total = int(offsets[-1])
    cols = {name: np.empty(total, dtype=dt) for name, dt in
            (("feature", np.int32), ("threshold", np.float64), ("left", np.int32), ("right", np.int32), ("value", np.float64))}
    cols["feature"][at] = feat
    cols["threshold"][at] = thr
    cols["left"][at] = left
    cols["right"][at] = np.where(left == LEAF, LEAF, left + 1)
    cols["value"][at] = value
    bounds = list(zip(offsets[:-1].tolist(), offsets[1:].tolist()))
    return [TreeArrays(**{k: v[a:b] for k, v in cols.items()}) for a, b in bounds]


# ---------------------------------------------------------------------- benchmark
def benchmark(n_rows: int = 200, n_features: int = 4, n_trees: int = 100, max_depth: int = 10,
              repeats: int = 7, seed: int = 0) -> dict[str, float]:
    """Median ms of one update (``n_trees`` trees, depth ``max_depth``, one 200-sample cycle)."""
    from sklearn.ensemble import RandomForestRegressor
    from sklearn.tree import DecisionTreeRegressor

    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n_rows, n_features))
    y = np.sin(X[:, 0]) + 0.5 * X[:, 1] * X[:, 2] + 0.1 * rng.normal(size=n_rows)

    def loop():
        counts = _bootstrap_counts(rng, n_trees, n_rows, True)
        for c in counts:
            DecisionTreeRegressor(max_depth=max_depth, random_state=0).fit(X, y, sample_weight=c.astype(float))

    fit_forest(X, y, n_trees, max_depth, rng)  # warm-up
    return {
        "fastfit": median_ms(lambda: fit_forest(X, y, n_trees, max_depth, rng), repeats),
        "sklearn_rf": median_ms(lambda: RandomForestRegressor(n_trees, max_depth=max_depth, n_jobs=1).fit(X, y), repeats),
        "sklearn_tree_loop": median_ms(loop, repeats),
    }


def main() -> int:
    res = benchmark()
    print("one update: 100 trees, depth 10, 200 rows x 4 features (median of 7, ms)")
    for name, ms in res.items():
        print(f"  {name:18s} {ms:8.1f} ms")
    print(f"  speed-up vs RandomForestRegressor.fit: {res['sklearn_rf'] / res['fastfit']:.1f}x")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
