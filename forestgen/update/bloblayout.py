"""Node layouts inside update blobs (docs/blob-format.md, "Layouts"): pair (1) and heap (2) payloads.

:func:`pack_tables` lays a segment's C tables (:class:`forestgen.fixed.pair.SegmentTables`) out as a blob
payload; :func:`check_layout` is the Python mirror of ``fg__blob_check_layout`` in
``templates/runtime/fg_segment.h`` (same checks, same order, same status codes) and returns the tables, and
:func:`canonical` their pre-order words. Header byte 46 is the layout, the word at offset 52
(``layout_info``) holds ``n_heap | heap_depth << 16`` for the heap layout (0 otherwise).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ..fixed.heap import HEAP_KIND, HEAP_MAX_DEPTH, HEAP_MIN_DEPTH, HEAP_PAD_F, PAIR_KIND, heap_decode, heap_stride
from ..fixed.nodeword import HEAP, LAYOUT_CODES, PAIR, PREORDER, SegmentTables
from ..fixed.pair import PAIR_LEAF_F, PAIR_MAX_TREE_NODES, pair_decode

LAYOUT_NAMES = {code: name for name, code in LAYOUT_CODES.items()}
KIND_CODES = {PAIR_KIND: LAYOUT_CODES[PAIR], HEAP_KIND: LAYOUT_CODES[HEAP]}  # per-tree layout table bytes


def _pad4(n: int) -> int:
    return (n + 3) & ~3


def heap_fields(h: dict[str, Any]) -> tuple[int, int]:
    """(n_heap, heap_depth) of a header (0, 0 unless the heap layout)."""
    return h["layout_info"] & 0xFFFF, (h["layout_info"] >> 16) & 0xFF


def heap_fields_bad(h: dict[str, Any]) -> bool:
    """Mirror of ``fg__blob_heap_fields_bad``: impossible heap counts (LENGTH)."""
    if h["layout"] != LAYOUT_CODES[HEAP]:
        return False
    n_heap, d = heap_fields(h)
    if not 1 <= n_heap <= h["n_trees"] or not HEAP_MIN_DEPTH <= d <= HEAP_MAX_DEPTH:
        return True
    return n_heap * heap_stride(d) > h["n_nodes"]


def payload_length(h: dict[str, Any]) -> int:
    """Mirror of ``fg_blob_payload_length``."""
    n_heap, d = heap_fields(h)
    n = 4 * (h["n_nodes"] + h["n_trees"] - n_heap)
    if h["layout"] == LAYOUT_CODES[HEAP]:
        n += _pad4(h["n_trees"]) + _pad4(2 * (n_heap << d))
    return n


def pack_tables(tab: SegmentTables) -> tuple[bytes, int, int]:
    """(payload, layout code, layout_info) of a segment's C tables."""
    payload = np.ascontiguousarray(tab.nodes, dtype="<u4").tobytes() + np.ascontiguousarray(tab.roots, dtype="<u4").tobytes()
    if tab.layout != HEAP:
        return payload, LAYOUT_CODES[tab.layout], 0
    kinds = bytes(KIND_CODES[k] for k in tab.kinds)
    leaves = np.ascontiguousarray(tab.leaves, dtype="<i2").tobytes()
    payload += kinds.ljust(_pad4(len(kinds)), b"\0") + leaves.ljust(_pad4(len(leaves)), b"\0")
    return payload, LAYOUT_CODES[HEAP], int(tab.n_heap) | (int(tab.heap_depth) << 16)


def canonical(tab: SegmentTables) -> tuple[np.ndarray, np.ndarray]:
    """Pre-order (nodes, roots) of validated blob tables."""
    if tab.layout == PAIR:
        return pair_decode(tab.nodes, tab.roots)
    if tab.layout == HEAP:
        return heap_decode(tab)
    return tab.nodes, tab.roots


def _s16(u: int) -> int:
    return ((u & 0xFFFF) ^ 0x8000) - 0x8000


def _check_heap_tree(w: list[int], base: int, lv: list[int], k: int, d: int, h: dict[str, Any],
                     fail: Callable[[str, str], None]) -> None:
    """Mirror of ``fg__blob_check_heap_tree`` (words from ``w[base]``, leaves ``lv``)."""
    e, n_int = d & 1, (1 << d) - 1
    o = (heap_stride(d) if k & 1 else 0) + e
    q0 = base + e
    if e and w[base] != ((o << 20) | HEAP_PAD_F):
        fail("CHILD", f"heap tree {k}: the pre-root word is not the pad to its root")
    last_real = False
    for q in range(n_int):
        x = w[q0 + q]
        f = x & 0xF
        if x >> 20 != o + 2 * q + 1:
            fail("CHILD", f"heap tree {k} node {q}: children not at o+2q+1, o+2q+2")
        if f == HEAP_PAD_F:
            if x & 0xFFFF0:
                fail("FEATURE", f"heap tree {k} node {q}: a pad with a non-zero c field")
        else:
            if f >= h["n_features"]:
                fail("FEATURE", f"heap tree {k} node {q}: feature {f} >= n_features {h['n_features']}")
            if q > 0 and (w[q0 + (q - 1) // 2] & 0xF) == HEAP_PAD_F:
                fail("CHILD", f"heap tree {k} node {q}: a real node below a pad (unreachable)")
            if 2 * q + 1 >= n_int:
                last_real = True
    if not last_real:
        fail("DEPTH", f"heap tree {k}: no real node on its last level (not of depth {d})")
    for j in range(n_int + 1):
        v = lv[j]
        if not h["leaf_min"] <= v <= h["leaf_max"]:
            fail("LEAF", f"heap tree {k} leaf {j}: {v} outside [{h['leaf_min']}, {h['leaf_max']}]")
        a = n_int + j
        while a > 0 and (w[q0 + (a - 1) // 2] & 0xF) == HEAP_PAD_F:
            a = (a - 1) // 2
        while a < n_int:
            a = 2 * a + 1
        if lv[a - n_int] != v:
            fail("LEAF", f"heap tree {k} leaf {j}: differs from the leaf it repeats below a pad")


def _check_pair_tree(w: list[int], s: int, h: dict[str, Any], depth_limit: int,
                     fail: Callable[[str, str], None]) -> tuple[int, int]:
    """Mirror of ``fg__blob_check_pair_tree``: (size, depth) of the canonical pair tree at word s."""
    n_nodes = h["n_nodes"]
    stack: list[tuple[int, int]] = []
    i = dep = j = maxd = 0
    while True:
        if i >= n_nodes - s:
            fail("CHILD", f"pair tree at {s}: a child index past the node table")
        x = w[s + i]
        f, lc = x & 0xF, x >> 20
        if f != PAIR_LEAF_F:
            if f >= h["n_features"]:
                fail("FEATURE", f"pair tree at {s} node {i}: feature {f} >= n_features {h['n_features']}")
            if dep >= depth_limit:
                fail("DEPTH", f"pair tree at {s}: deeper than {depth_limit}")
            if lc != 2 * j + 1 or j >= PAIR_MAX_TREE_NODES // 2:
                fail("CHILD", f"pair tree at {s} node {i}: children at {lc}, not the canonical {2 * j + 1}")
            j += 1
            stack.append((lc + 1, dep + 1))
            i, dep = lc, dep + 1
            continue
        if lc != i:
            fail("CHILD", f"pair tree at {s} node {i}: a leaf that does not point to itself")
        v = _s16(x >> 4)
        if not h["leaf_min"] <= v <= h["leaf_max"]:
            fail("LEAF", f"pair tree at {s} node {i}: leaf {v} outside [{h['leaf_min']}, {h['leaf_max']}]")
        maxd = max(maxd, dep)
        if not stack:
            return 2 * j + 1, maxd
        i, dep = stack.pop()


def _check_pair_trees(w: list[int], roots: list[int], first: int, h: dict[str, Any], depth_limit: int,
                      fail: Callable[[str, str], None]) -> None:
    """Mirror of ``fg__blob_check_pair_trees`` (tiling, then the root table)."""
    trees, at = [], first
    for _ in roots:
        size, dep = _check_pair_tree(w, at, h, depth_limit, fail)
        trees.append((at, size, dep))
        at += size
    if at != h["n_nodes"]:
        fail("CHILD", f"{h['n_nodes'] - at} node words belong to no tree")
    depths = sorted(dep for _, _, dep in trees)  # the walk order's depths
    seen: dict[int, int] = {}
    for start, size, dep in trees:
        p = depths.index(dep) + seen.get(dep, 0)
        seen[dep] = seen.get(dep, 0) + 1
        partner = p ^ 1
        dmax = max(depths[partner] if partner < len(roots) else 0, dep, 1)
        levels = 2 * ((dmax + 1) // 2)
        if start > 0xFFFFFF or roots[p] != (start << 8) | levels:
            fail("ROOT", f"pair root {p} is {roots[p]:#x}, the tree at {start} (depth {dep}) needs {(start << 8) | levels:#x}")


def check_layout(data: bytes, h: dict[str, Any], depth_limit: int, fail: Callable[[str, str], None],
                 offset: int) -> SegmentTables:
    """Mirror of ``fg__blob_check_layout`` for the payload at ``offset``; the validated tables."""
    n_heap, d = heap_fields(h)
    n_nodes, n_trees = h["n_nodes"], h["n_trees"]
    n_roots = n_trees - n_heap
    words = np.frombuffer(data, dtype="<u4", count=n_nodes + n_roots, offset=offset)
    nodes, roots = words[:n_nodes], words[n_nodes:]
    w = nodes.astype(np.int64).tolist()
    kinds, leaves = "", None
    if h["layout"] == LAYOUT_CODES[HEAP]:
        at = offset + 4 * (n_nodes + n_roots)
        table = data[at : at + _pad4(n_trees)]
        codes = {v: k for k, v in KIND_CODES.items()}
        if any(b not in codes for b in table[:n_trees]) or any(table[n_trees:]):
            fail("ROOT", "the per-tree layout table holds a byte other than 1 (pair) or 2 (heap), or padding")
        kinds = "".join(codes[b] for b in table[:n_trees])
        if kinds.count(HEAP_KIND) != n_heap:
            fail("ROOT", f"the per-tree layout table names {kinds.count(HEAP_KIND)} heap trees, the header {n_heap}")
        if d > depth_limit:
            fail("DEPTH", f"heap depth {d} exceeds the depth limit {depth_limit}")
        leaves = np.frombuffer(data, dtype="<i2", count=n_heap << d, offset=at + _pad4(n_trees))
        lv = leaves.astype(np.int64).tolist()
        st = heap_stride(d)
        for k in range(n_heap):
            _check_heap_tree(w, k * st, lv[k << d : (k + 1) << d], k, d, h, fail)
    _check_pair_trees(w, roots.astype(np.int64).tolist(), n_heap * heap_stride(d) if n_heap else 0, h,
                      depth_limit, fail)
    layout = LAYOUT_NAMES[h["layout"]]
    if layout == HEAP:
        return SegmentTables(HEAP, nodes.astype(np.uint32), roots.astype(np.uint32), leaves.astype(np.int16), n_heap,
                             kinds, d)
    return SegmentTables(layout, nodes.astype(np.uint32), roots.astype(np.uint32))


__all__ = ["pack_tables", "check_layout", "canonical", "payload_length", "heap_fields_bad", "PREORDER"]
