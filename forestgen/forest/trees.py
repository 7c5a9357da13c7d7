"""Plain-array regression trees: the one tree representation every other module uses.

A :class:`TreeArrays` follows scikit-learn's ``tree_`` conventions exactly:

* node 0 is the root; ``left[i] == right[i] == -1`` marks a leaf;
* an internal node sends a row left iff ``float32(x[feature[i]]) <= threshold[i]``
  (``threshold`` is float64, as in scikit-learn, and the comparison is done in float64
  after the float32 cast of the input);
* ``value[i]`` is the mean target of the training rows in node ``i`` (float64).

Trees fitted by scikit-learn convert with :func:`from_sklearn`; trees fitted by forestgen's
own fitter are built directly. Prediction over many trees is vectorised with numpy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.errors import ModelFormatError

LEAF = -1


@dataclass(frozen=True)
class TreeArrays:
    """One fitted regression tree as flat arrays (scikit-learn layout, see module doc)."""

    feature: np.ndarray  # int32, -2 (or any) at leaves
    threshold: np.ndarray  # float64
    left: np.ndarray  # int32, -1 at leaves
    right: np.ndarray  # int32, -1 at leaves
    value: np.ndarray  # float64

    @property
    def node_count(self) -> int:
        return int(self.left.shape[0])

    @property
    def is_leaf(self) -> np.ndarray:
        return self.left == LEAF

    @property
    def n_leaves(self) -> int:
        return int(np.count_nonzero(self.is_leaf))

    def depth(self) -> int:
        """Length of the longest root-to-leaf path (a single leaf has depth 0)."""
        level = np.zeros(1, dtype=np.int64)
        depth = -1
        while level.size:  # breadth-first, one numpy step per level
            depth += 1
            inner = level[self.left[level] != LEAF]
            level = np.concatenate([self.left[inner], self.right[inner]])
        return depth

    def validate(self, n_features: int) -> None:
        """Raise ModelFormatError unless this is a well-formed tree over ``n_features`` inputs."""
        n = self.node_count
        arrays = (self.feature, self.threshold, self.left, self.right, self.value)
        if n == 0 or any(a.ndim != 1 or a.shape[0] != n for a in arrays):
            raise ModelFormatError("tree arrays are empty or of unequal length")
        internal = ~self.is_leaf
        if np.any((self.left == LEAF) != (self.right == LEAF)):
            raise ModelFormatError("a node has exactly one child")
        idx = np.arange(n)
        for child in (self.left, self.right):
            c = child[internal]
            if np.any(c <= idx[internal]) or np.any(c >= n):
                raise ModelFormatError("a child index is out of range or not after its parent")
        counts = np.bincount(np.concatenate([self.left[internal], self.right[internal]]), minlength=n)
        if counts[0] != 0 or np.any(counts[1:] != 1):
            raise ModelFormatError("nodes are shared or unreachable (not a tree)")
        f = self.feature[internal]
        if np.any(f < 0) or np.any(f >= n_features):
            raise ModelFormatError(f"a feature index is outside 0..{n_features - 1}")
        if not np.all(np.isfinite(self.threshold[internal])) or not np.all(np.isfinite(self.value[~internal])):
            raise ModelFormatError("a threshold or leaf value is NaN or infinite")

    def apply(self, X: np.ndarray) -> np.ndarray:
        """Leaf index reached by each row of X (same routing as scikit-learn's ``apply``)."""
        Xf = np.asarray(X, dtype=np.float32).astype(np.float64)
        node = np.zeros(Xf.shape[0], dtype=np.int64)
        rows = np.arange(Xf.shape[0])
        active = self.left[node] != LEAF
        while np.any(active):
            n = node[active]
            go_left = Xf[rows[active], self.feature[n]] <= self.threshold[n]
            node[active] = np.where(go_left, self.left[n], self.right[n])
            active = self.left[node] != LEAF
        return node

    def predict(self, X: np.ndarray) -> np.ndarray:
        return self.value[self.apply(X)]


def from_sklearn(tree) -> TreeArrays:
    """Convert a fitted scikit-learn ``DecisionTreeRegressor`` (or its ``tree_``) to TreeArrays."""
    t = getattr(tree, "tree_", tree)
    if t.n_outputs != 1:
        raise ModelFormatError("only single-output regression trees are supported")
    return TreeArrays(
        feature=np.asarray(t.feature, dtype=np.int32).copy(),
        threshold=np.asarray(t.threshold, dtype=np.float64).copy(),
        left=np.asarray(t.children_left, dtype=np.int32).copy(),
        right=np.asarray(t.children_right, dtype=np.int32).copy(),
        value=np.asarray(t.value, dtype=np.float64).reshape(-1).copy(),
    )


@dataclass(frozen=True)
class PackedTrees:
    """Many trees concatenated into flat arrays, for fast vectorised prediction."""

    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray  # absolute indices into the packed arrays; -1 at leaves
    right: np.ndarray
    value: np.ndarray
    roots: np.ndarray  # int64, absolute index of each tree's root
    max_depth: int


def pack(trees: Sequence[TreeArrays]) -> PackedTrees:
    """Concatenate trees, shifting child indices, so all trees are walked in one numpy loop."""
    if not trees:
        raise ModelFormatError("no trees to pack")
    sizes = np.array([t.node_count for t in trees], dtype=np.int64)
    roots = np.concatenate([[0], np.cumsum(sizes)[:-1]])

    def shifted(arrs, offs):
        return np.concatenate([np.where(a == LEAF, LEAF, a + o) for a, o in zip(arrs, offs)])

    return PackedTrees(
        feature=np.concatenate([np.where(t.is_leaf, 0, t.feature) for t in trees]).astype(np.int64),
        threshold=np.concatenate([t.threshold for t in trees]),
        left=shifted([t.left for t in trees], roots),
        right=shifted([t.right for t in trees], roots),
        value=np.concatenate([t.value for t in trees]),
        roots=roots,
        max_depth=max(t.depth() for t in trees),
    )


def predict_packed(packed: PackedTrees, X: np.ndarray) -> np.ndarray:
    """Per-tree predictions, shape (n_rows, n_trees), scikit-learn routing semantics."""
    Xf = np.asarray(X, dtype=np.float32).astype(np.float64)
    n_rows = Xf.shape[0]
    node = np.broadcast_to(packed.roots, (n_rows, packed.roots.shape[0])).copy()
    rows = np.arange(n_rows)[:, None]
    for _ in range(packed.max_depth):
        f = packed.feature[node]
        go_left = Xf[rows, f] <= packed.threshold[node]
        nxt = np.where(go_left, packed.left[node], packed.right[node])
        node = np.where(nxt == LEAF, node, nxt)
    return packed.value[node]
