"""The node word every layout starts from, and the names of the layouts.

A pre-order node word (``uint32``, docs/architecture.md "The node word")::

    bits 31..20  r   0: leaf; 2..4095: internal, the right child is at i + r (the left at i + 1)
    bits 19..16  f   the feature (< n_features <= 16); 0 on a leaf
    bits 15..0   v   int16 (two's complement): the threshold (go left iff x[f] <= v) or the leaf value

The pre-order words are the canonical form: the quantizer and the fitters emit them, the model hash
and the update blobs use them; :mod:`forestgen.fixed.pair` and :mod:`forestgen.fixed.heap` convert
them to the layouts the C walks (:class:`SegmentTables`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PREORDER, PAIR, HEAP = "preorder", "pair", "heap"
LAYOUTS = (PREORDER, PAIR, HEAP)
LAYOUT_CODES = {PREORDER: 0, PAIR: 1, HEAP: 2}  # fg_segment_t.layout (FG_LAYOUT_*); heap: forestgen.fixed.heap


def encode_nodes(r: np.ndarray, f: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pack offset r, feature f and int16 value v into uint32 node words."""
    r, f, v = (np.asarray(a, dtype=np.int64) for a in (r, f, v))
    return ((r << 20) | ((f & 0xF) << 16) | (v & 0xFFFF)).astype(np.uint32)


def decode_nodes(words: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(r, f, v) of node words as int64 arrays; v sign-extended from 16 bits."""
    w = np.asarray(words, dtype=np.int64)
    return w >> 20, (w >> 16) & 0xF, ((w & 0xFFFF) ^ 0x8000) - 0x8000


@dataclass(frozen=True, eq=False)
class SegmentTables:
    """The words and roots of one segment as the C walks them, and their layout name. The heap layout
    (:mod:`forestgen.fixed.heap`) adds ``leaves`` (int16, apart), ``n_heap`` heap trees of depth
    ``heap_depth`` (no root words; ``roots`` are the pair trees') and ``kinds`` (per tree in the
    canonical order: "h" heap or "p" pair)."""

    layout: str
    nodes: np.ndarray
    roots: np.ndarray
    leaves: np.ndarray | None = None
    n_heap: int = 0
    kinds: str = ""
    heap_depth: int = 0

    @property
    def table_bytes(self) -> int:
        """Bytes of the C tables: node words, roots and the int16 leaves (padded to 4)."""
        n_leaves = 0 if self.leaves is None else int(self.leaves.size)
        return 4 * int(self.nodes.size) + 4 * int(self.roots.size) + 4 * ((n_leaves + 1) // 2)


__all__ = ["PREORDER", "PAIR", "HEAP", "LAYOUTS", "LAYOUT_CODES", "SegmentTables", "encode_nodes", "decode_nodes"]
