"""Node layouts of a segment's tables: the canonical pre-order words and the fast "pair" layout.

The pre-order words (docs/architecture.md) are the canonical form: the quantizer and the fitters
emit them, the model hash and runtime update blobs use them. :func:`pair_encode` converts one
segment to the pair layout walked by ``fg_pair_sum`` in ``fg_runtime.h``; :func:`pair_decode` is its
inverse; :func:`pair_sums` is the Python specification of the C walk (same integer steps);
:func:`pair_check` validates pair tables as strictly as the loader checks pre-order ones.

Pair word (uint32), per tree indices start at 0 at the tree's root::

    bits 31..20  L   index of the left child; the right child is L + 1 (children stored side by side)
    bits 19..4   c   internal: 32767 - T (go left iff x[f] <= T);  leaf: the int16 leaf value
    bits  3..0   f   internal: feature (< n_features <= 15);        leaf: 15, and L = its own index

One step: ``i = (w + xb[w & 15]) >> 20`` with ``xb[j] = (x[j] + 32768) << 4`` and ``xb[15] = 0``:
``(x + 32768) + (32767 - T) >= 65536`` exactly when ``x > T``, so the carry out of the 16-bit field
adds 1 to L; a leaf adds 0 and stays put. ``roots[t] = (start << 8) | levels``: the C walks roots
2k and 2k+1 together for ``levels`` steps, an even number >= the depth of both (the same value in
both root words; an odd last tree alone; the Cortex-M4 schedule walks roots 4g..4g+3 together
for the larger level count of their two pairs — extra steps on a leaf change nothing). Roots are
sorted by depth (stable) so that the trees walked together have about the same depth, while the
trees stay in ``nodes`` in their original order.
"""

from __future__ import annotations

import numpy as np

from ..core.errors import ModelFormatError
from .nodeword import PAIR, SegmentTables, encode_nodes

PAIR_MAX_FEATURES = 15
PAIR_LEAF_F = 15
PAIR_MAX_TREE_NODES = 4096
PAIR_MAX_START = (1 << 24) - 1
PAIR_MAX_LEVELS = 254


def _decode_preorder(words: np.ndarray) -> tuple[list[int], list[int], list[int]]:
    w = np.asarray(words, dtype=np.int64)
    return (w >> 20).tolist(), ((w >> 16) & 0xF).tolist(), (((w & 0xFFFF) ^ 0x8000) - 0x8000).tolist()


def pair_unsupported(nodes: np.ndarray, roots: np.ndarray, n_features: int, path_nodes: np.ndarray) -> str | None:
    """Why a (validated) pre-order segment cannot use the pair layout, or None when it can."""
    if n_features > PAIR_MAX_FEATURES:
        return f"{n_features} features > {PAIR_MAX_FEATURES} (the pair word keeps feature slot 15 for leaves)"
    sizes = np.diff(np.r_[np.sort(roots.astype(np.int64)), nodes.size])
    if sizes.max(initial=0) > PAIR_MAX_TREE_NODES:
        return f"a tree of {int(sizes.max())} nodes > {PAIR_MAX_TREE_NODES} (12-bit child index)"
    if nodes.size - 1 > PAIR_MAX_START or int(path_nodes.max()) - 1 > PAIR_MAX_LEVELS:
        return "segment too large for the 24-bit tree start / 8-bit level count of a root word"
    return None


def pair_encode(nodes: np.ndarray, roots: np.ndarray, path_nodes: np.ndarray) -> SegmentTables:
    """Pair-layout tables of a validated pre-order segment (see the module doc), vectorised.

    Within a tree, the children of the j-th internal node (in pre-order) are placed at 2j+1 and
    2j+2: the pairs follow their parents' pre-order, so the leftmost path is sequential."""
    w = np.asarray(nodes, dtype=np.int64)
    r, f, v = w >> 20, (w >> 16) & 0xF, ((w & 0xFFFF) ^ 0x8000) - 0x8000
    order = np.argsort(roots, kind="stable")
    starts = np.asarray(roots, dtype=np.int64)[order]
    tree = np.searchsorted(starts, np.arange(w.size), side="right") - 1
    internal = r != 0
    rank = np.cumsum(internal) - internal  # internal nodes before each node in the segment ...
    rank -= np.r_[0, np.cumsum(internal)][starts][tree]  # ... and in its tree
    pos = np.full(w.size, -1, dtype=np.int64)
    pos[starts] = 0
    ii = np.nonzero(internal)[0]
    if ii.size and (np.any(ii + 1 >= w.size) or np.any(ii + r[ii] >= w.size)):
        raise ModelFormatError("a child offset points past the node table; cannot convert to the pair layout")
    pos[ii + 1] = 2 * rank[ii] + 1
    pos[ii + r[ii]] = 2 * rank[ii] + 2
    if np.any(pos < 0) or np.any(tree < 0):
        raise ModelFormatError("segment has nodes that belong to no tree; cannot convert to the pair layout")
    word = np.where(internal, ((2 * rank + 1) << 20) | (((32767 - v) & 0xFFFF) << 4) | f,
                    (pos << 20) | ((v & 0xFFFF) << 4) | PAIR_LEAF_F)
    out = np.zeros(w.size, dtype=np.uint32)
    out[starts[tree] + pos] = word
    new_start = np.empty(roots.size, dtype=np.int64)
    new_start[order] = starts
    depth = np.asarray(path_nodes, dtype=np.int64) - 1
    walk_order = np.argsort(depth, kind="stable")
    packed = ((new_start[walk_order] << 8) | walk_levels(depth[walk_order])).astype(np.uint32)
    return SegmentTables(PAIR, out, packed)


def walk_levels(depth: np.ndarray) -> np.ndarray:
    """Steps the C walks each tree (in walk order): the pair's larger depth rounded up to even, >= 2."""
    d = np.maximum(np.asarray(depth, dtype=np.int64), 1)
    pair_max, n2 = d.copy(), d.size // 2 * 2
    pair_max[0:n2:2] = pair_max[1:n2:2] = np.maximum(d[0:n2:2], d[1:n2:2])
    return 2 * ((pair_max + 1) // 2)


def pair_decode(words: np.ndarray, roots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Canonical pre-order (nodes, roots) of pair tables (inverse of :func:`pair_encode`)."""
    w = np.asarray(words, dtype=np.int64).tolist()
    starts = sorted(int(x) >> 8 for x in np.asarray(roots, dtype=np.int64).tolist())
    r: list[int] = []
    f: list[int] = []
    v: list[int] = []
    out_roots = []
    for s in starts:
        out_roots.append(len(r))
        stack = [(0, -1)]
        while stack:
            k, parent = stack.pop()
            if parent >= 0:
                r[parent] = len(r) - parent
            x = w[s + k]
            c = (x >> 4) & 0xFFFF
            if (x & 0xF) == PAIR_LEAF_F:
                r.append(0), f.append(0), v.append(((c ^ 0x8000) - 0x8000))
            else:
                r.append(0), f.append(x & 0xF), v.append(32767 - c)
                stack += [((x >> 20) + 1, len(r) - 1), (x >> 20, -1)]

    return encode_nodes(np.array(r), np.array(f), np.array(v)), np.array(out_roots, dtype=np.uint32)


def pair_check(tables: SegmentTables, n_features: int, where: str) -> np.ndarray:
    """Validate pair tables (ModelFormatError): trees tile the node table, every child pair inside
    its own tree, every node reached exactly once from its root (no sharing, no cycles), self-loops
    only on leaves, level counts = :func:`walk_levels` of the depths. Returns the depths (vectorised
    over the segment: one pass per tree level)."""
    w = np.asarray(tables.nodes, dtype=np.int64)
    packed = np.asarray(tables.roots, dtype=np.int64)
    starts, levels = packed >> 8, packed & 0xFF
    order = np.argsort(starts, kind="stable")
    s_sorted = starts[order]
    ends = np.r_[s_sorted[1:], w.size]
    if s_sorted[0] != 0 or np.any(ends <= s_sorted):
        raise ModelFormatError(f"{where}: pair roots must start the trees at 0 and tile the node table")
    sizes = ends - s_sorted
    if sizes.max() > PAIR_MAX_TREE_NODES:
        raise ModelFormatError(f"{where}: a tree has {int(sizes.max())} nodes > {PAIR_MAX_TREE_NODES}")
    rank_of = np.empty(starts.size, dtype=np.int64)
    rank_of[order] = np.arange(starts.size)  # root index -> position in start order
    tree = np.searchsorted(s_sorted, np.arange(w.size), side="right") - 1  # start-order tree of each node
    local = np.arange(w.size) - s_sorted[tree]
    f, idx = w & 0xF, w >> 20
    leaf = f == PAIR_LEAF_F
    if np.any(f[~leaf] >= n_features):
        raise ModelFormatError(f"{where}: a feature index is >= {n_features}")
    if np.any(idx[leaf] != local[leaf]):
        raise ModelFormatError(f"{where}: a leaf does not point to itself")
    if np.any(idx[~leaf] < 1) or np.any(idx[~leaf] + 1 >= sizes[tree[~leaf]]):
        raise ModelFormatError(f"{where}: a child pair lies outside its tree")
    seen = np.zeros(w.size, dtype=np.int64)
    seen[s_sorted] = 1
    frontier, depth_sorted, level = s_sorted.copy(), np.zeros(starts.size, dtype=np.int64), 0
    while True:
        frontier = frontier[~leaf[frontier]]
        if not frontier.size:
            break
        level += 1
        depth_sorted[tree[frontier]] = level
        child = s_sorted[tree[frontier]] + idx[frontier]
        frontier = np.concatenate([child, child + 1])
        np.add.at(seen, frontier, 1)
        if seen.max() > 1 or level > PAIR_MAX_TREE_NODES:
            raise ModelFormatError(f"{where}: a node is reached twice (shared node or cycle)")
    if not np.all(seen == 1):
        raise ModelFormatError(f"{where}: nodes unreachable from their tree's root")
    depths = depth_sorted[rank_of]
    if not np.array_equal(levels, walk_levels(depths)):
        raise ModelFormatError(f"{where}: pair root level counts are not the pairs' depths rounded up to even")
    return depths


def pair_inputs(Xq: np.ndarray) -> np.ndarray:
    """Biased inputs of the pair walk per row: xb[j] = (x[j] + 32768) << 4, xb[15 ..] = 0 (16 slots)."""
    xb = np.zeros((Xq.shape[0], PAIR_LEAF_F + 1), dtype=np.int64)
    xb[:, : Xq.shape[1]] = (Xq.astype(np.int64) + 32768) << 4
    return xb


def pair_sums(tables: SegmentTables, xb: np.ndarray) -> np.ndarray:
    """Leaf sum per row of a pair segment: the C walk's integer steps, vectorised over rows x trees."""
    w = np.asarray(tables.nodes, dtype=np.int64)
    packed = np.asarray(tables.roots, dtype=np.int64)
    start, levels = packed >> 8, packed & 0xFF
    n_rows = xb.shape[0]
    i = np.zeros((n_rows, start.size), dtype=np.int64)
    rows = np.arange(n_rows)[:, None]
    for step in range(int(levels.max())):
        word = w[start + i]
        nxt = (word + xb[rows, word & 0xF]) >> 20
        i = np.where(step < levels, nxt, i)
    c = (w[start + i] >> 4) & 0xFFFF
    return ((c ^ 0x8000) - 0x8000).sum(axis=1)
