"""Fixed-point rules and the Python fixed-point reference (``FixedPointForest``).

The rules (each argued in docs/fixed-point.md and enforced by tests/fixed/test_fixedpoint.py):

* inputs: int16 in Q(f_j) per feature, ``clip(rint(x·2^f), -32768, 32767)`` (np.rint: half to even);
* thresholds: float tree sends left iff ``float32(x) <= t``; for int16 ``q`` in Q(f) that is
  ``q <= floor(t·2^f)`` exactly; nodes whose threshold leaves the int16 range always go one way
  and are collapsed into their live child;
* layout: pre-order node words (docs/architecture.md), right offset <= 4095, the canonical form; each
  segment is walked in the pair layout of ``forestgen.fixed.pair`` when it fits (``layout="auto"``), or
  with its complete-enough trees in the heap layout of ``forestgen.fixed.heap`` (``layout="heap"``);
* leaves: int16 in Q(leaf_frac_bits), ``rint``; int32 accumulator bound proven here;
* output: ``floor((2·acc + W) / (2·W))`` in the leaf Q format.
"""

from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..core.errors import DataError, ModelFormatError, QuantizationError
from ..core.version import __version__
from ..forest.trees import TreeArrays
from .heap import heap_check, heap_encode, heap_sums, heap_trees
from .ir import MAX_FEATURES, MAX_WEIGHT, ForestIR, to_ir
from .nodeword import HEAP, LAYOUTS, PAIR, PREORDER, SegmentTables, decode_nodes, encode_nodes
from .pair import pair_check, pair_encode, pair_inputs, pair_sums, pair_unsupported

INT16_MIN, INT16_MAX = -32768, 32767
INT32_MAX = 2**31 - 1
R_MAX = 4095
MAX_INPUT_FRAC_BITS = 15
MAX_LEAF_FRAC_BITS = 14
BYTES_PER_NODE = 4
SEGMENT_STRUCT_BYTES = 28  # sizeof(fg_segment_t) on a 32-bit target (3 pointers, 2×u32, 2×u16, 2×u8, u16)
ROUNDING_RULE = "y = floor((2*acc + W) / (2*W)), acc = sum_s w_s*sum_t leaf_t, W = sum_s w_s*n_s (round half up)"
INPUT_ROUNDING = "q = clip(rint(x*2^f), -32768, 32767), rint = round half to even; saturating"
FORMAT_VERSION = 1
_ROW_CHUNK = 2048


@dataclass(frozen=True, eq=False)
class FixedSegment:
    """One segment in the C layout: pre-order ``nodes`` (uint32 words), ``roots`` (uint32)."""

    nodes: np.ndarray
    roots: np.ndarray
    n_trees: int
    weight: int
    label: str = ""
    path_nodes: np.ndarray = field(default=None, repr=False, compare=False)  # per tree, set by validation

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])


def _path_nodes(nodes: np.ndarray, roots: np.ndarray, where: str) -> np.ndarray:
    """Longest root-to-leaf path (in nodes, leaf included) of each tree; refuses shared nodes."""
    r, _, _ = decode_nodes(nodes)
    longest = np.ones(roots.shape[0], dtype=np.int64)
    frontier, tree = roots.astype(np.int64), np.arange(roots.shape[0])
    depth, visited = 1, roots.shape[0]
    while frontier.size:
        longest[tree] = depth  # every tree in the frontier reaches this depth
        inner = r[frontier] != 0
        frontier, tree = frontier[inner], tree[inner]
        frontier = np.concatenate([frontier + 1, frontier + r[frontier]])
        tree = np.concatenate([tree, tree])
        depth += 1
        visited += frontier.size
        if visited > nodes.shape[0]:
            raise ModelFormatError(f"{where}: nodes are shared between paths or trees (not a forest)")
    return longest


def _validate_segment(seg: FixedSegment, n_features: int, where: str) -> FixedSegment:
    """Check a segment's words structurally (ModelFormatError) and attach per-tree path lengths."""
    nodes = np.ascontiguousarray(seg.nodes, dtype=np.uint32)
    roots = np.ascontiguousarray(seg.roots, dtype=np.uint32)
    if nodes.ndim != 1 or roots.ndim != 1 or nodes.size == 0 or roots.size == 0:
        raise ModelFormatError(f"{where}: nodes and roots must be non-empty 1-D arrays")
    if roots.size != seg.n_trees or not 1 <= seg.n_trees <= 0xFFFF:
        raise ModelFormatError(f"{where}: n_trees={seg.n_trees} but {roots.size} roots (1..65535 allowed)")
    if not 1 <= int(seg.weight) <= MAX_WEIGHT:
        raise ModelFormatError(f"{where}: weight {seg.weight} is outside 1..{MAX_WEIGHT}")
    if np.any(roots >= nodes.size):
        raise ModelFormatError(f"{where}: a root index is >= n_nodes ({nodes.size})")
    r, f, _ = decode_nodes(nodes)
    idx = np.arange(nodes.size)
    internal = r != 0
    if np.any(r == 1) or np.any(idx[internal] + r[internal] >= nodes.size):
        raise ModelFormatError(f"{where}: a right-child offset is 1 or points past the node table")
    if np.any(f[internal] >= n_features) or np.any(f[~internal] != 0):
        raise ModelFormatError(f"{where}: a feature index is >= {n_features} (or a leaf has f != 0)")
    path = _path_nodes(nodes, roots, where)
    return FixedSegment(nodes, roots, int(seg.n_trees), int(seg.weight), str(seg.label), path)


# ---------------------------------------------------------------------------- the reference


def _auto_heap(heap: np.ndarray, depth: int) -> bool:
    """``layout="auto"`` walks a segment in the heap layout when every tree is a heap tree and the M4
    four-tree schedule walks them (depth >= 3, >= 4 trees): smaller tables, faster than the pair walk,
    and an all-heap model links only the heap walk (FG_WALK_HEAP_ONLY); else the pair layout."""
    return bool(heap.size >= 4 and heap.all() and depth >= 3)


class FixedPointForest:
    """The integer-only model: the exact Python reference of the exported C."""

    def __init__(
        self,
        segments: Sequence[FixedSegment],
        input_frac_bits: Sequence[int],
        leaf_frac_bits: int,
        feature_names: Sequence[str] | None = None,
        feature_units: Sequence[str] | None = None,
        target_name: str = "ankle_torque",
        target_unit: str = "N·m/kg",
        ir: ForestIR | None = None,
        layout: str | Sequence[str] = "auto",
    ) -> None:
        ifb = np.asarray(input_frac_bits, dtype=np.int64).reshape(-1)
        if not 1 <= ifb.size <= MAX_FEATURES or np.any(ifb < 0) or np.any(ifb > MAX_INPUT_FRAC_BITS):
            raise QuantizationError(
                f"input_frac_bits must be 1..{MAX_FEATURES} values in 0..{MAX_INPUT_FRAC_BITS}, got {ifb.tolist()}"
            )
        if not 0 <= int(leaf_frac_bits) <= MAX_LEAF_FRAC_BITS:
            raise QuantizationError(f"leaf_frac_bits {leaf_frac_bits} is outside 0..{MAX_LEAF_FRAC_BITS}")
        if not segments:
            raise ModelFormatError("a fixed-point forest needs at least one segment")
        self.n_features = int(ifb.size)
        self.input_frac_bits = ifb
        self.leaf_frac_bits = int(leaf_frac_bits)
        self.segments = [
            _validate_segment(s, self.n_features, f"segment {k} ({s.label})") for k, s in enumerate(segments)
        ]
        self.feature_names = tuple(feature_names) if feature_names is not None else tuple(
            f"x{i}" for i in range(self.n_features)
        )
        self.feature_units = tuple(feature_units) if feature_units is not None else ("",) * self.n_features
        if len(self.feature_names) != self.n_features or len(self.feature_units) != self.n_features:
            raise QuantizationError("feature_names/feature_units do not match the number of input formats")
        self.target_name, self.target_unit, self.ir = target_name, target_unit, ir
        check_accumulator(self.segments)
        self._decoded = [np.asarray(s.nodes, dtype=np.int64) for s in self.segments]
        per_segment = [layout] * len(self.segments) if isinstance(layout, str) else list(layout)
        if len(per_segment) != len(self.segments):
            raise QuantizationError(f"{len(per_segment)} layouts given for {len(self.segments)} segments")
        self.tables = [self._tables(s, lay) for s, lay in zip(self.segments, per_segment)]

    def _tables(self, seg: FixedSegment, layout: str) -> SegmentTables:
        """The tables the C walks for one segment: ``auto``: the heap layout when every tree is complete
        enough (_auto_heap), else the pair layout when it fits, else pre-order; ``heap``: the heap layout
        when a tree is complete enough, else as ``auto``; ``pair``/``preorder`` as asked."""
        if layout not in ("auto", *LAYOUTS):
            raise QuantizationError(f"unknown node layout {layout!r}; choose auto, {' or '.join(LAYOUTS)}")
        why = pair_unsupported(seg.nodes, seg.roots, self.n_features, seg.path_nodes)
        if layout == PAIR and why:
            raise QuantizationError(f"segment {seg.label!r} cannot use the {layout} layout: {why}")
        if layout == PREORDER or why:
            return SegmentTables(PREORDER, seg.nodes, seg.roots)
        heap, depth = heap_trees(seg.nodes, seg.roots, seg.path_nodes)
        if (layout == HEAP and heap.any()) or (layout == "auto" and _auto_heap(heap, depth)):
            tables = heap_encode(seg.nodes, seg.roots, seg.path_nodes)
            heap_check(tables, self.n_features, f"segment {seg.label!r}")  # the encoder is checked every time
            return tables
        tables = pair_encode(seg.nodes, seg.roots, seg.path_nodes)
        pair_check(tables, self.n_features, f"segment {seg.label!r}")  # the encoder is checked every time
        return tables

    def with_layout(self, layout: str | Sequence[str]) -> "FixedPointForest":
        """The same model (same hash, same outputs) with its C tables in ``layout`` (auto, heap, pair,
        preorder; or one per segment)."""
        return FixedPointForest(self.segments, self.input_frac_bits, self.leaf_frac_bits, self.feature_names,
                                self.feature_units, self.target_name, self.target_unit, ir=self.ir, layout=layout)

    @property
    def layouts(self) -> list[str]:
        """Node layout of each segment's C tables ("heap", "pair" or "preorder")."""
        return [t.layout for t in self.tables]

    @classmethod
    def from_words(
        cls,
        segments: Sequence[tuple[Any, Any, int] | tuple[Any, Any, int, str] | FixedSegment],
        input_frac_bits: Sequence[int],
        leaf_frac_bits: int,
        **metadata: Any,
    ) -> "FixedPointForest":
        """Rebuild from raw tables: each segment is a FixedSegment or ``(nodes, roots, weight[, label])``."""
        segs = []
        for k, s in enumerate(segments):
            if not isinstance(s, FixedSegment):
                nodes, roots, weight, *label = s
                roots = np.asarray(roots, dtype=np.uint32).reshape(-1)
                s = FixedSegment(np.asarray(nodes, dtype=np.uint32).reshape(-1), roots, int(roots.size),
                                 int(weight), label[0] if label else f"seg{k}")
            segs.append(s)
        return cls(segs, input_frac_bits, leaf_frac_bits, **metadata)

    # -- sizes --------------------------------------------------------------------------
    @property
    def output_frac_bits(self) -> int:
        return self.leaf_frac_bits

    @property
    def total_weight(self) -> int:
        return sum(s.weight * s.n_trees for s in self.segments)

    @property
    def n_trees(self) -> int:
        return sum(s.n_trees for s in self.segments)

    @property
    def n_nodes(self) -> int:
        return sum(s.n_nodes for s in self.segments)

    @property
    def bytes_per_node(self) -> int:
        return BYTES_PER_NODE

    @property
    def table_bytes(self) -> int:
        """Flash bytes of the C tables in their layouts (node words, roots, heap leaves) + one fg_segment_t
        (32-bit target) per segment."""
        return sum(t.table_bytes for t in self.tables) + SEGMENT_STRUCT_BYTES * len(self.segments)

    def max_path_nodes(self) -> int:
        """Worst-case nodes visited by one prediction: longest path (leaf included) per tree, summed."""
        return int(sum(int(s.path_nodes.sum()) for s in self.segments))

    # -- numbers ------------------------------------------------------------------------
    def quantize_inputs(self, X: Any, strict: bool = False) -> np.ndarray:
        """Float features -> int16 in each feature's Q format (half-to-even, saturating)."""
        X = np.asarray(X, dtype=np.float64)
        X = X.reshape(1, -1) if X.ndim == 1 else X
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise DataError(f"expected rows of {self.n_features} features, got shape {X.shape}")
        if not np.all(np.isfinite(X)):
            raise DataError("input features contain NaN or infinite values")
        q = np.rint(X * np.ldexp(1.0, self.input_frac_bits))
        bad = (q < INT16_MIN) | (q > INT16_MAX)
        if strict and np.any(bad):
            j = int(np.nonzero(bad.any(axis=0))[0][0])
            lim = INT16_MAX / 2.0 ** self.input_frac_bits[j]
            raise DataError(
                f"feature {self.feature_names[j]} leaves its Q{15 - self.input_frac_bits[j]}.{self.input_frac_bits[j]} range ±{lim:g}; "
                "use fewer input_frac_bits or strict=False (saturate)"
            )
        return np.clip(q, INT16_MIN, INT16_MAX).astype(np.int16)

    def dequantize(self, yq: Any) -> np.ndarray:
        """int outputs in Q(output_frac_bits) -> float64."""
        return np.asarray(yq, dtype=np.float64) / 2.0**self.output_frac_bits

    def dequantize_inputs(self, Xq: Any) -> np.ndarray:
        """int16 inputs -> the float values they represent (q·2^-f, exact in float32)."""
        return np.asarray(Xq, dtype=np.float64) / np.ldexp(1.0, self.input_frac_bits)

    def error_bound(self) -> float:
        """Bound on |dequantize(predict_q(q)) - float model(q·2^-f)|: leaf + output rounding, 2^-fl."""
        return 2.0 ** -(self.leaf_frac_bits + 1) + 2.0 ** -(self.leaf_frac_bits + 1)

    def _check_q(self, Xq: Any) -> np.ndarray:
        Xq = np.asarray(Xq)
        Xq = Xq.reshape(1, -1) if Xq.ndim == 1 else Xq
        if Xq.ndim != 2 or Xq.shape[1] != self.n_features:
            raise DataError(f"expected int16 rows of {self.n_features} features, got shape {Xq.shape}")
        if Xq.size and (not np.issubdtype(Xq.dtype, np.integer) or Xq.min() < INT16_MIN or Xq.max() > INT16_MAX):
            raise DataError("quantized inputs must be integers in the int16 range (use quantize_inputs)")
        return Xq.astype(np.int64)

    def segment_sums(self, Xq: Any) -> np.ndarray:
        """Unweighted leaf sums per segment, shape (n_segments, n_rows), int64 (fg_segment_sum)."""
        Xq = self._check_q(Xq)
        out = np.empty((len(self.segments), Xq.shape[0]), dtype=np.int64)
        for lo in range(0, Xq.shape[0], _ROW_CHUNK):
            chunk = Xq[lo : lo + _ROW_CHUNK]
            xb = pair_inputs(chunk)
            for k, (seg, words, tab) in enumerate(zip(self.segments, self._decoded, self.tables)):
                walk = {PAIR: pair_sums, HEAP: heap_sums}.get(tab.layout)
                out[k, lo : lo + chunk.shape[0]] = walk(tab, xb) if walk else _walk(words, seg, chunk)
        return out

    def predict_q(self, Xq: Any) -> np.ndarray:
        """Exact integer prediction (int32), identical to ``fg_forest_predict`` in C."""
        sums = self.segment_sums(Xq)
        weights = np.array([s.weight for s in self.segments], dtype=np.int64)
        acc = weights @ sums if sums.shape[1] else np.zeros(0, dtype=np.int64)
        W = self.total_weight
        return np.floor_divide(2 * acc + W, 2 * W).astype(np.int32)

    @property
    def base_weight(self) -> int:
        """W of the base segment alone (segment 0): its weight × n_trees."""
        return int(self.segments[0].weight) * int(self.segments[0].n_trees)

    def predict_q_base(self, Xq: Any) -> np.ndarray:
        """The base segment's output alone (int32), as ``fg_forest_predict_split`` writes it to ``*base``:
        the reference of the do-no-harm bound (forestgen.device.envelope)."""
        s0 = self.segment_sums(Xq)[0] * int(self.segments[0].weight)
        W0 = self.base_weight
        return np.floor_divide(2 * s0 + W0, 2 * W0).astype(np.int32)

    def predict(self, X: Any) -> np.ndarray:
        """Float in, float out through the fixed-point model (quantize, predict_q, dequantize)."""
        return self.dequantize(self.predict_q(self.quantize_inputs(X)))

    # -- identity -----------------------------------------------------------------------
    @property
    def model_hash(self) -> str:
        """SHA-256 (hex) of the formats and the tables (labels and names excluded)."""
        h = hashlib.sha256(b"forestgen-fixed-point-v%d" % FORMAT_VERSION)
        h.update(struct.pack("<BB", self.n_features, self.leaf_frac_bits))
        h.update(self.input_frac_bits.astype(np.uint8).tobytes())
        for s in self.segments:
            h.update(struct.pack("<IHH", s.n_nodes, s.n_trees, s.weight))
            h.update(s.nodes.astype("<u4").tobytes())
            h.update(s.roots.astype("<u4").tobytes())
        return h.hexdigest()

    def leaf_range(self) -> tuple[int, int]:
        """(min, max) leaf value over all segments, in Q(leaf_frac_bits)."""
        lo, hi = zip(*(_leaf_min_max(s) for s in self.segments))
        return int(min(lo)), int(max(hi))

    def to_manifest(self) -> dict[str, Any]:
        """JSON-ready description of formats, sizes and identity (written next to the C)."""
        acc = check_accumulator(self.segments)
        return {
            "format_version": FORMAT_VERSION,
            "forestgen_version": __version__,
            "model_hash": self.model_hash,
            "n_features": self.n_features,
            "features": [
                {"index": i, "name": n, "unit": u, "frac_bits": int(f), "q_format": f"Q{15 - int(f)}.{int(f)}"}
                for i, (n, u, f) in enumerate(zip(self.feature_names, self.feature_units, self.input_frac_bits))
            ],
            "input_rounding": INPUT_ROUNDING,
            "target": {"name": self.target_name, "unit": self.target_unit},
            "leaf_frac_bits": self.leaf_frac_bits,
            "output_frac_bits": self.output_frac_bits,
            "rounding_rule": ROUNDING_RULE,
            "error_bound": self.error_bound(),
            "n_segments": len(self.segments),
            "n_trees": self.n_trees,
            "n_nodes": self.n_nodes,
            "total_weight": self.total_weight,
            "base_weight": self.base_weight,
            "bytes_per_node": BYTES_PER_NODE,
            "table_bytes": self.table_bytes,
            "max_path_nodes": self.max_path_nodes(),
            "leaf_range": list(self.leaf_range()),
            "accumulator": acc,
            "segments": [
                {"label": s.label, "n_trees": s.n_trees, "n_nodes": s.n_nodes, "weight": s.weight,
                 "max_path_nodes": int(s.path_nodes.max()), "leaf_range": list(_leaf_min_max(s)), "layout": t.layout,
                 **({"tree_layouts": t.kinds, "n_heap": t.n_heap, "heap_depth": t.heap_depth} if t.layout == HEAP else {})}
                for s, t in zip(self.segments, self.tables)
            ],
        }


def _walk(words: np.ndarray, seg: FixedSegment, Xq: np.ndarray) -> np.ndarray:
    """Sum over the segment's trees of the leaf each row reaches (vectorised over rows × trees)."""
    n_rows, n_feat = Xq.shape
    node = np.broadcast_to(seg.roots.astype(np.int64), (n_rows, seg.n_trees)).copy()
    flat = Xq.reshape(-1)
    base = (np.arange(n_rows, dtype=np.int64) * n_feat)[:, None]
    for _ in range(int(seg.path_nodes.max()) - 1):
        r, f, v = decode_nodes(words[node])
        node += np.where(flat[base + f] <= v, r != 0, r)
    return decode_nodes(words[node])[2].sum(axis=1)


def _leaf_min_max(seg: FixedSegment) -> tuple[int, int]:
    r, _, v = decode_nodes(seg.nodes)
    leaves = v[r == 0]
    return int(leaves.min()), int(leaves.max())


def check_accumulator(segments: Sequence[FixedSegment]) -> dict[str, int]:
    """Prove the int32 bound 2·Σ w_s n_s max|leaf_s| + W <= 2^31-1 (and 2W <= 2^31-1), or raise."""
    W = sum(int(s.weight) * int(s.n_trees) for s in segments)
    bound = 2 * sum(int(s.weight) * int(s.n_trees) * max(abs(x) for x in _leaf_min_max(s)) for s in segments) + W
    if bound > INT32_MAX or 2 * W > INT32_MAX:
        raise QuantizationError(
            f"int32 accumulator overflow: 2·Σ w·n·max|leaf| + W = {bound} (W = {W}) exceeds {INT32_MAX}; "
            "use fewer leaf_frac_bits, fewer trees or smaller segment weights"
        )
    return {"total_weight": W, "bound": bound, "int32_max": INT32_MAX}


# ---------------------------------------------------------------------------- quantization


def input_frac_bits_for(max_abs: np.ndarray, headroom: float = 2.0) -> np.ndarray:
    """Largest f in 0..15 with max|x|·headroom·2^f <= 32767, per feature."""
    if not headroom > 0 or not math.isfinite(headroom):
        raise QuantizationError(f"headroom must be a positive finite number, got {headroom}")
    out = np.zeros(len(max_abs), dtype=np.int64)
    for j, m in enumerate(np.asarray(max_abs, dtype=np.float64)):
        if not math.isfinite(m):
            raise DataError(f"feature {j}: training range is NaN or infinite")
        out[j] = next((f for f in range(MAX_INPUT_FRAC_BITS, -1, -1) if m * headroom * 2.0**f <= INT16_MAX), 0)
    return out


def _choose_input_frac_bits(ir: ForestIR, X_train: Any, input_frac_bits: Any, headroom: float) -> np.ndarray:
    if input_frac_bits is not None:
        ifb = np.asarray(input_frac_bits).reshape(-1)
        if ifb.size != ir.n_features or not np.issubdtype(ifb.dtype, np.integer):
            raise QuantizationError(f"input_frac_bits must be {ir.n_features} integers, got {ifb.tolist()}")
        if np.any(ifb < 0) or np.any(ifb > MAX_INPUT_FRAC_BITS):
            raise QuantizationError(f"input_frac_bits must be in 0..{MAX_INPUT_FRAC_BITS}, got {ifb.tolist()}")
        return ifb.astype(np.int64)
    if X_train is not None:
        X = np.asarray(X_train, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != ir.n_features or X.shape[0] == 0:
            raise DataError(f"X_train must be a non-empty (n, {ir.n_features}) array, got shape {X.shape}")
        if not np.all(np.isfinite(X)):
            raise DataError("X_train contains NaN or infinite values")
        return input_frac_bits_for(np.abs(X).max(axis=0), headroom)
    if ir.feature_min is not None and ir.feature_max is not None:
        return input_frac_bits_for(np.maximum(np.abs(ir.feature_min), np.abs(ir.feature_max)), headroom)
    raise QuantizationError(
        "the model carries no training range: pass X_train (the training inputs) or input_frac_bits (the sensor formats)"
    )


@dataclass(frozen=True)
class LaidTree:
    order: np.ndarray  # original node ids in pre-order
    r: np.ndarray  # right offset per emitted node, 0 at leaves
    f: np.ndarray  # feature per emitted node, 0 at leaves
    thr: np.ndarray  # int threshold per emitted node, 0 at leaves
    value: np.ndarray  # float leaf value per emitted node (ignored at internal nodes)


def threshold_ints(tree: TreeArrays, frac_bits: np.ndarray) -> np.ndarray:
    """floor(t·2^f) per node as float64 (exact: scaling by 2^f only changes the exponent)."""
    feat = np.where(tree.is_leaf, 0, tree.feature)
    return np.floor(tree.threshold * np.ldexp(1.0, frac_bits[feat]))


def layout_tree(tree: TreeArrays, frac_bits: np.ndarray, where: str) -> LaidTree:
    """Collapse one-way nodes and emit the tree in pre-order with implicit left children."""
    T = threshold_ints(tree, frac_bits)
    internal = ~tree.is_leaf
    way = np.where(internal & (T >= INT16_MAX), 1, np.where(internal & (T < INT16_MIN), 2, 0))  # 1 left, 2 right
    idx = np.arange(tree.node_count)
    if not way.any() and np.all(tree.left[internal] == idx[internal] + 1):
        order, r = idx, np.where(internal, tree.right - idx, 0)
    else:
        order, r = _preorder(tree, way)
    if r.max(initial=0) > R_MAX:
        raise QuantizationError(
            f"{where}: right-child offset {int(r.max())} exceeds {R_MAX} (the node word's 12 bits); "
            "limit max_depth to 11 or fewer (or max_leaf_nodes) and refit"
        )
    live_internal = r != 0
    thr = np.where(live_internal, np.clip(T[order], INT16_MIN, INT16_MAX), 0).astype(np.int64)
    f = np.where(live_internal, tree.feature[order], 0).astype(np.int64)
    return LaidTree(order, r.astype(np.int64), f, thr, tree.value[order])


def _preorder(tree: TreeArrays, way: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """General pre-order emission (explicit stack) skipping collapsed nodes."""
    left, right, leaf = tree.left.tolist(), tree.right.tolist(), tree.is_leaf.tolist()
    way_l = way.tolist()
    order: list[int] = []
    r: list[int] = []
    stack = [(0, -1)]
    while stack:
        node, parent = stack.pop()
        while way_l[node]:
            node = left[node] if way_l[node] == 1 else right[node]
        pos = len(order)
        if parent >= 0:
            r[parent] = pos - parent
        order.append(node)
        r.append(0)
        if not leaf[node]:
            stack.append((right[node], pos))
            stack.append((left[node], -1))
    return np.array(order, dtype=np.int64), np.array(r, dtype=np.int64)


def _leaf_bits_ok(laid: list[list[LaidTree]], weights: list[int], fl: int) -> tuple[bool, int, float]:
    """(fits, accumulator bound, max |leaf|·2^fl) for leaf Q format fl."""
    W = sum(w * len(ts) for w, ts in zip(weights, laid))
    bound, peak = W, 0.0
    for w, ts in zip(weights, laid):
        m = max(float(np.abs(np.rint(t.value[t.r == 0] * 2.0**fl)).max()) for t in ts)
        bound += 2 * w * len(ts) * int(m)
        peak = max(peak, m)
    return peak <= INT16_MAX and bound <= INT32_MAX and 2 * W <= INT32_MAX, bound, peak


def _choose_leaf_frac_bits(laid: list[list[LaidTree]], weights: list[int], requested: int | None) -> int:
    if requested is not None:
        if not 0 <= int(requested) <= MAX_LEAF_FRAC_BITS:
            raise QuantizationError(f"leaf_frac_bits {requested} is outside 0..{MAX_LEAF_FRAC_BITS}")
        ok, bound, peak = _leaf_bits_ok(laid, weights, int(requested))
        if not ok:
            raise QuantizationError(
                f"leaf_frac_bits={requested}: max |leaf|·2^f = {peak:.0f} (int16 max {INT16_MAX}), accumulator bound "
                f"2·Σ w·n·max|leaf| + W = {bound} (int32 max {INT32_MAX}); choose fewer leaf_frac_bits"
            )
        return int(requested)
    for fl in range(MAX_LEAF_FRAC_BITS, -1, -1):
        ok, bound, peak = _leaf_bits_ok(laid, weights, fl)
        if ok:
            return fl
    raise QuantizationError(
        f"no leaf Q format fits: even with 0 fractional bits max |leaf| = {peak:.0f} and the accumulator bound "
        f"2·Σ w·n·max|leaf| + W = {bound} exceeds int16/int32 ({INT16_MAX}/{INT32_MAX}); "
        "use fewer trees, smaller weights or rescale the target"
    )


def _training_range(ir: ForestIR, X_train: Any) -> tuple[np.ndarray, np.ndarray] | None:
    if X_train is not None:
        X = np.asarray(X_train, dtype=np.float64)
        return X.min(axis=0), X.max(axis=0)
    if ir.feature_min is not None and ir.feature_max is not None:
        return np.asarray(ir.feature_min, np.float64), np.asarray(ir.feature_max, np.float64)
    return None


def _check_collapse(ir: ForestIR, laid: list[list[LaidTree]], ifb: np.ndarray, X_train: Any) -> None:
    """Refuse collapsed nodes unless the input formats cover the training range (then every collapsed
    node goes one way for every training input too: the documented always-left/always-right rule)."""
    total = sum(tree.node_count for seg in ir.segments for tree in seg.trees)
    kept = sum(t.order.size for ts in laid for t in ts)
    if kept == total:
        return
    rng = _training_range(ir, X_train)
    scale = np.ldexp(1.0, -ifb.astype(np.int64))
    if rng is not None:
        outside = (rng[0] < INT16_MIN * scale) | (rng[1] > INT16_MAX * scale)
        if not outside.any():
            return
        names = ir.feature_names or [f"x{j}" for j in range(ir.n_features)]
        why = "the input formats do not cover the training range of " + ", ".join(
            f"{names[j]} [{rng[0][j]:.3g}, {rng[1][j]:.3g}] (Q{15 - ifb[j]}.{ifb[j]}: ±{32768 * scale[j]:.3g})"
            for j in np.nonzero(outside)[0])
    else:
        why = "the model carries no training range to show the collapsed nodes are one-way"
    raise QuantizationError(
        f"quantization would collapse {total - kept} of {total} nodes ({total} -> {kept}): {why}; choose fewer "
        "input fractional bits or a larger headroom, or allow it explicitly (--allow-collapse, allow_collapse=True)")


def pack_segment(trees: list[LaidTree], weight: int, label: str, fl: int) -> FixedSegment:
    sizes = np.array([t.order.size for t in trees], dtype=np.int64)
    roots = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.uint32)
    r = np.concatenate([t.r for t in trees])
    f = np.concatenate([t.f for t in trees])
    leaf_q = np.rint(np.concatenate([t.value for t in trees]) * 2.0**fl).astype(np.int64)
    v = np.where(r != 0, np.concatenate([t.thr for t in trees]), leaf_q)
    return FixedSegment(encode_nodes(r, f, v), roots, len(trees), int(weight), label)


def quantize(
    model: Any,
    X_train: Any = None,
    input_frac_bits: Sequence[int] | None = None,
    headroom: float = 2.0,
    leaf_frac_bits: int | None = None,
    feature_names: Sequence[str] | None = None,
    feature_units: Sequence[str] | None = None,
    allow_collapse: bool = False,
    layout: str = "auto",
) -> FixedPointForest:
    """Quantize a supported model (or a ForestIR) to the fixed-point reference (see module doc).

    QuantizationError when the input formats do not cover the training range and nodes collapse
    (the model's structure would change for training inputs; docs/fixed-point.md, "Collapse"),
    unless ``allow_collapse``. ``layout`` = "auto" or "pair" (pair layout per segment when it fits),
    "heap" (complete-enough trees in the heap layout: fewer bytes; segments without such a tree as
    "auto") or "preorder" (the C tables' node layout; the model and its hash are the same)."""
    ir = model if isinstance(model, ForestIR) else to_ir(model, feature_names, feature_units)
    ifb = _choose_input_frac_bits(ir, X_train, input_frac_bits, headroom)
    laid = [
        [layout_tree(tree, ifb, f"segment {k} ({seg.label}) tree {t}") for t, tree in enumerate(seg.trees)]
        for k, seg in enumerate(ir.segments)
    ]
    if not allow_collapse:
        _check_collapse(ir, laid, ifb, X_train)
    weights = [seg.weight for seg in ir.segments]
    fl = _choose_leaf_frac_bits(laid, weights, leaf_frac_bits)
    segments = [pack_segment(ts, seg.weight, seg.label, fl) for ts, seg in zip(laid, ir.segments)]
    return FixedPointForest(
        segments, ifb, fl, ir.feature_names, ir.feature_units, ir.target_name, ir.target_unit, ir=ir, layout=layout
    )
