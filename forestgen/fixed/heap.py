"""The heap node layout: complete-enough trees breadth-first, leaves apart (``fg_heap_sum`` in fg_runtime.h).

A segment in the heap layout holds, per tree, either a **heap** tree or a **pair** tree
(:mod:`forestgen.fixed.pair`). All heap trees of a segment have one depth ``d`` (``heap_depth``, chosen
per segment, see :func:`heap_trees`) and are stored as the complete binary tree of that depth:
``2^d - 1`` internal words in breadth-first order (node ``q`` has children ``2q+1`` and ``2q+2``) and
``2^d`` int16 leaves in a separate array. The trees are walked two at a time: trees ``2k`` and
``2k+1`` form a block of ``2·S`` words indexed from the block's start (``o`` = 0 for the first
tree and a last odd tree, ``S`` for the second). An internal word has the pair word's fields::

    bits 31..20  L = o + e + 2q + 1   (the left child's index in the block; the right child is L + 1)
    bits 19..4   c            real node: 32767 - T (go left iff x[f] <= T);  pad: 0
    bits  3..0   f            real node: feature (< n_features <= 15);       pad: 15

so one step is the pair walk's ``i = (w + xb[w & 15]) >> 20`` (xb[15] = 0: a pad goes left). A leaf
of the pre-order tree above depth ``d`` becomes a pad node whose subtree is pads and whose ``2^m``
leaf slots all hold its value (only the leftmost is reached). With ``e = d & 1`` and the stride
``S = 2^d - 1 + e`` (words per tree), node ``q`` sits at ``o + e + q`` and has ``L = o + e + 2q + 1``;
after exactly ``d + e`` steps from ``i = o`` heap tree ``j``'s leaf is ``leaves[j·2^d + i - o - S]``.
A tree of odd depth starts with one more pad word, the
pre-root (``L`` = its root), so every walk takes an even number of steps (two levels per loop pass,
no odd case). One depth per segment gives every heap tree the same stride: the walk reads no root word (C:
``heap_depth`` in ``fg_segment_t``), the two trees walked together have the same depth, and one base
pointer serves both (one register less in the loop: no spills at -Os).

A tree is a heap tree when its depth is the segment's ``d`` and its padding costs less than it saves:
``4·S + 2·2^d`` bytes (words + leaves) ``<= 4·n`` bytes in the pair layout (n = its nodes); ``d``
(2..10: ``L`` fits 12 bits) is the depth that saves the most bytes. Tables:

* ``nodes``: the heap trees' internal words (canonical tree order), then the pair trees' words;
* ``roots``: only the pair trees' roots (``pair_encode``; starts counted in ``nodes``, after the heap words);
* ``leaves``: int16, ``2^d`` per heap tree in order;
* ``kinds``: one letter per tree in the canonical order, ``h`` heap, ``p`` pair (manifest, blobs).

:func:`heap_encode` builds the tables from the canonical pre-order words, :func:`heap_decode` is its
exact inverse, :func:`heap_check` validates hand-made tables as strictly as ``pair_check``, and
:func:`heap_sums` is the specification of the C walk (same integer steps).
"""

from __future__ import annotations

import numpy as np

from ..core.errors import ModelFormatError
from .nodeword import HEAP, PAIR, SegmentTables, decode_nodes, encode_nodes
from .pair import PAIR_LEAF_F, pair_check, pair_decode, pair_encode, pair_sums

HEAP_MIN_DEPTH, HEAP_MAX_DEPTH = 2, 10
HEAP_PAD_F = PAIR_LEAF_F  # the pad's feature slot (xb[15] = 0: always the left child)
HEAP_KIND, PAIR_KIND = "h", "p"


def heap_stride(d: int | np.ndarray) -> int | np.ndarray:
    """Words per heap tree of depth d: 2^d - 1 internal words, + the pre-root pad when d is odd."""
    return (1 << d) - 1 + (d & 1)


def heap_tree_bytes(depth: np.ndarray) -> np.ndarray:
    """Bytes of heap trees of these depths: 4·stride words + 2·2^d int16 leaves."""
    d = np.asarray(depth, dtype=np.int64)
    return 4 * heap_stride(d) + 2 * (np.int64(1) << d)


def block_offset(j: int, d: int) -> int:
    """Index of heap tree j's first word in its two-tree block: the stride for the second tree, else 0."""
    return heap_stride(d) if j % 2 else 0


def pad_word(q: int, o: int = 0) -> int:
    """The pad word at heap index q of a tree at block offset o: left child o + 2q + 1, c = 0, slot 15."""
    return ((o + 2 * q + 1) << 20) | HEAP_PAD_F


def _tree_spans(nodes: np.ndarray, roots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    starts = np.sort(np.asarray(roots, dtype=np.int64))
    return starts, np.r_[starts[1:], np.asarray(nodes).size]


def heap_trees(nodes: np.ndarray, roots: np.ndarray, path_nodes: np.ndarray) -> tuple[np.ndarray, int]:
    """(per tree in the canonical order: heap or not, the segment's heap depth): the depth 2..11 whose
    complete-enough trees (heap bytes <= pair bytes) save the most bytes; (all False, 0) if none."""
    starts, ends = _tree_spans(nodes, roots)
    depth = np.asarray(path_nodes, dtype=np.int64)[np.argsort(np.asarray(roots, dtype=np.int64), kind="stable")] - 1
    ok = (depth >= HEAP_MIN_DEPTH) & (depth <= HEAP_MAX_DEPTH)
    saved = np.where(ok, 4 * (ends - starts) - heap_tree_bytes(np.clip(depth, 0, HEAP_MAX_DEPTH)), -1)
    best, best_saved = 0, -1
    for d in range(HEAP_MIN_DEPTH, HEAP_MAX_DEPTH + 1):
        total = int(saved[(depth == d) & (saved >= 0)].sum()) if np.any((depth == d) & (saved >= 0)) else -1
        if total > best_saved:
            best, best_saved = d, total
    if best_saved < 0:
        return np.zeros(depth.size, dtype=bool), 0
    return (depth == best) & (saved >= 0), best


def _encode_tree(w: list[int], d: int, o: int) -> tuple[list[int], list[int]]:
    """(words, leaves) of one pre-order tree (local words ``w``) as a complete tree of depth d at block
    offset o: the pre-root pad when d is odd, then the breadth-first internal words."""
    e = d & 1
    o += e  # node q sits at o + q
    n_int = (1 << d) - 1
    words, leaves = [0] * n_int, [0] * (1 << d)
    todo = [(0, 0, 0)]  # (pre-order index, heap index, level)
    while todo:
        p, q, level = todo.pop()
        x = w[p]
        r, f, v = x >> 20, (x >> 16) & 0xF, ((x & 0xFFFF) ^ 0x8000) - 0x8000
        if r:
            words[q] = ((o + 2 * q + 1) << 20) | (((32767 - v) & 0xFFFF) << 4) | f
            todo += [(p + 1, 2 * q + 1, level + 1), (p + r, 2 * q + 2, level + 1)]
            continue
        for k in range(d - level):  # pads below an early leaf, level by level
            lo = (q + 1 << k) - 1
            for qq in range(lo, lo + (1 << k)):
                words[qq] = pad_word(qq, o)
        m = d - level
        lo = ((q + 1) << m) - 1 - n_int
        leaves[lo : lo + (1 << m)] = [v] * (1 << m)
    return [(o << 20) | HEAP_PAD_F] * e + words, leaves  # the pre-root pad: its left child is the root, at o


def heap_encode(nodes: np.ndarray, roots: np.ndarray, path_nodes: np.ndarray) -> SegmentTables:
    """Heap-layout tables of a validated pre-order segment (module doc; ModelFormatError when no tree
    qualifies). The pair trees are encoded by ``pair_encode``."""
    w = np.asarray(nodes, dtype=np.int64)
    starts, ends = _tree_spans(w, roots)
    depth = np.asarray(path_nodes, dtype=np.int64)[np.argsort(np.asarray(roots, dtype=np.int64), kind="stable")] - 1
    heap, d = heap_trees(w, roots, path_nodes)
    if not heap.any():
        raise ModelFormatError("no tree is complete enough for the heap layout")
    words: list[int] = []
    leaves: list[int] = []
    for j, (s, e) in enumerate(zip(starts[heap].tolist(), ends[heap].tolist())):
        tw, tl = _encode_tree(w[s:e].tolist(), d, block_offset(j, d))
        words += tw
        leaves += tl
    pair_nodes, pair_roots = np.zeros(0, np.uint32), np.zeros(0, np.uint32)
    if not heap.all():
        keep = ~heap
        sub = np.concatenate([w[s:e] for s, e in zip(starts[keep], ends[keep])])
        sizes = (ends - starts)[keep]
        sub_roots = np.r_[0, np.cumsum(sizes)[:-1]].astype(np.uint32)
        tab = pair_encode(sub.astype(np.uint32), sub_roots, depth[keep] + 1)
        pair_nodes = tab.nodes
        pair_roots = (tab.roots.astype(np.int64) + (len(words) << 8)).astype(np.uint32)
    return SegmentTables(HEAP, np.concatenate([np.array(words, dtype=np.uint32), pair_nodes]), pair_roots,
                         np.array(leaves, dtype=np.int16), int(heap.sum()),
                         "".join(HEAP_KIND if h else PAIR_KIND for h in heap.tolist()), d)


def _heap_words(tables: SegmentTables) -> int:
    """Words of the heap trees (the pair trees' words start there)."""
    return int(tables.n_heap) * heap_stride(int(tables.heap_depth))


def _pair_part(tables: SegmentTables) -> SegmentTables:
    """The pair trees of a heap segment as pair tables of their own (starts from 0)."""
    h = _heap_words(tables)
    return SegmentTables(PAIR, tables.nodes[h:], tables.roots.astype(np.int64) - (h << 8))


def _decode_tree(words: np.ndarray, leaves: np.ndarray, d: int) -> tuple[list[int], list[int], list[int]]:
    n_int = (1 << d) - 1
    wl, ll = words.tolist(), leaves.tolist()
    r: list[int] = []
    f: list[int] = []
    v: list[int] = []
    stack = [(0, -1)]
    while stack:
        q, parent = stack.pop()
        if parent >= 0:
            r[parent] = len(r) - parent
        if q < n_int and (wl[q] & 0xF) != HEAP_PAD_F:
            r.append(0), f.append(wl[q] & 0xF), v.append(32767 - ((wl[q] >> 4) & 0xFFFF))
            stack += [(2 * q + 2, len(r) - 1), (2 * q + 1, -1)]
            continue
        while q < n_int:  # an early leaf: its value sits in the leftmost slot below the pads
            q = 2 * q + 1
        r.append(0), f.append(0), v.append(int(ll[q - n_int]))
    return r, f, v


def heap_decode(tables: SegmentTables) -> tuple[np.ndarray, np.ndarray]:
    """Canonical pre-order (nodes, roots) of heap tables (inverse of :func:`heap_encode`)."""
    d = int(tables.heap_depth)
    st, e = heap_stride(d), d & 1
    heap_trees_words = [_decode_tree(tables.nodes[k * st + e : (k + 1) * st], tables.leaves[k << d : (k + 1) << d], d)
                        for k in range(tables.n_heap)]
    pair_trees = []
    if tables.roots.size:
        pn, pr = pair_decode(*_as_pair(_pair_part(tables)))
        r, f, v = decode_nodes(pn)
        bounds = np.r_[pr.astype(np.int64), pn.size]
        pair_trees = [(r[a:b].tolist(), f[a:b].tolist(), v[a:b].tolist()) for a, b in zip(bounds[:-1], bounds[1:])]
    hi, pi = iter(heap_trees_words), iter(pair_trees)
    r_all: list[int] = []
    f_all: list[int] = []
    v_all: list[int] = []
    roots = []
    for kind in tables.kinds:
        tr, tf, tv = next(hi) if kind == HEAP_KIND else next(pi)
        roots.append(len(r_all))
        r_all += tr
        f_all += tf
        v_all += tv
    return encode_nodes(np.array(r_all), np.array(f_all), np.array(v_all)), np.array(roots, dtype=np.uint32)


def _as_pair(tab: SegmentTables) -> tuple[np.ndarray, np.ndarray]:
    return tab.nodes, tab.roots


def heap_check(tables: SegmentTables, n_features: int, where: str) -> None:
    """Validate heap tables (ModelFormatError): the heap depth in 2..11, n_heap >= 1, every word's
    L = o + 2q + 1, pads exactly ``pad_word(q, o)`` and only below pads, real features < n_features, a real
    node on the last internal level (the depth is the tree's), every leaf slot below a pad equal to the
    leaf it repeats, n_heap·2^d leaves, kinds consistent; the pair trees with ``pair_check``."""
    n_heap, d = int(tables.n_heap), int(tables.heap_depth)
    kinds = tables.kinds
    if (len(kinds) != n_heap + tables.roots.size or set(kinds) - {HEAP_KIND, PAIR_KIND}
            or kinds.count(HEAP_KIND) != n_heap or n_heap < 1):
        raise ModelFormatError(f"{where}: the per-tree kinds do not match {n_heap} heap + {tables.roots.size} pair trees")
    if not HEAP_MIN_DEPTH <= d <= HEAP_MAX_DEPTH:
        raise ModelFormatError(f"{where}: heap depth {d} outside {HEAP_MIN_DEPTH}..{HEAP_MAX_DEPTH}")
    if n_features > HEAP_PAD_F:
        raise ModelFormatError(f"{where}: {n_features} features > {HEAP_PAD_F} (slot 15 is the pads')")
    w = np.asarray(tables.nodes, dtype=np.int64)
    leaves = np.asarray(tables.leaves if tables.leaves is not None else np.zeros(0), dtype=np.int64)
    st, h = heap_stride(d), _heap_words(tables)
    if h > w.size or leaves.size != n_heap << d:
        raise ModelFormatError(f"{where}: {w.size} words / {leaves.size} leaves, {n_heap} heap trees of depth {d} "
                               f"need {h} / {n_heap << d}")
    for k in range(n_heap):
        _check_heap_tree(w[k * st : (k + 1) * st], leaves[k << d : (k + 1) << d], d, block_offset(k, d),
                         n_features, f"{where} heap tree {k}")
    if tables.roots.size:
        if np.any((tables.roots.astype(np.int64) >> 8) < h):
            raise ModelFormatError(f"{where}: a pair tree starts inside the heap words")
        pair_check(_pair_part(tables), n_features, where)
    elif h != w.size:
        raise ModelFormatError(f"{where}: {w.size - h} node words belong to no tree")


def _check_heap_tree(words: np.ndarray, leaves: np.ndarray, d: int, o: int, n_features: int, where: str) -> None:
    n_int, e = (1 << d) - 1, d & 1
    if e and int(words[0]) != ((o + 1) << 20) | HEAP_PAD_F:
        raise ModelFormatError(f"{where}: the pre-root word of an odd-depth tree is not the pad to its root")
    words, o = words[e:], o + e
    q = np.arange(n_int)
    f = words & 0xF
    pad = f == HEAP_PAD_F
    if np.any((words >> 20) != o + 2 * q + 1):
        raise ModelFormatError(f"{where}: a node's children are not at o+2q+1, o+2q+2 (o = {o})")
    if np.any(words[pad] != (((o + 2 * q[pad] + 1) << 20) | HEAP_PAD_F)) or np.any(f[~pad] >= n_features):
        raise ModelFormatError(f"{where}: a feature index is >= {n_features} (or a pad word is not exact)")
    inner = q[: (n_int - 1) // 2]  # nodes whose children are internal slots
    if np.any(pad[inner] & ~(pad[2 * inner + 1] & pad[2 * inner + 2])):
        raise ModelFormatError(f"{where}: a real node below a pad (unreachable)")
    last = q[(n_int - 1) // 2 :]
    if pad[last].all():
        raise ModelFormatError(f"{where}: no real node on the last level: the tree is not of depth {d}")
    rep = _representative(pad, d)
    if np.any(leaves != leaves[rep]):
        raise ModelFormatError(f"{where}: a leaf slot below a pad differs from the leaf it repeats")


def _representative(pad: np.ndarray, d: int) -> np.ndarray:
    """Per leaf slot, the slot the walk reads for its pre-order leaf (leftmost below the highest pad)."""
    n_int = (1 << d) - 1
    out = np.empty(1 << d, dtype=np.int64)
    for j in range(1 << d):
        a = n_int + j
        while a > 0 and pad[(a - 1) // 2]:
            a = (a - 1) // 2
        while a < n_int:
            a = 2 * a + 1
        out[j] = a - n_int
    return out


def heap_sums(tables: SegmentTables, xb: np.ndarray) -> np.ndarray:
    """Leaf sum per row of a heap segment: the C walk's integer steps, vectorised over rows x trees."""
    w = np.asarray(tables.nodes, dtype=np.int64)
    d, n_heap = int(tables.heap_depth), int(tables.n_heap)
    st = heap_stride(d)
    j = np.arange(n_heap, dtype=np.int64)
    o = (j % 2) * st  # the second tree of a block: its indices count from the block's start
    block = (j - j % 2) * st
    rows = np.arange(xb.shape[0])[:, None]
    i = np.broadcast_to(o, (xb.shape[0], n_heap)).copy()
    for _ in range(d + (d & 1)):  # an odd depth starts at the pre-root pad: an even step count
        word = w[block + i]
        i = (word + xb[rows, word & 0xF]) >> 20
    leaves = np.asarray(tables.leaves, dtype=np.int64)
    out = leaves[(j << d) + i - o - st].sum(axis=1)
    if tables.roots.size:
        out += pair_sums(SegmentTables(PAIR, tables.nodes, tables.roots), xb)
    return out
