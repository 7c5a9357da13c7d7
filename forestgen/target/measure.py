"""One-call measurement of an exported model on the Cortex-M4: build, size, emulate real rows,
count instructions, estimate cycles (used by ``forestgen target`` and the docs' numbers).

:func:`measure` builds the walk the export holds (its manifest's ``walk``: table, unrolled or
hybrid), or another walk of the same forest when ``variant`` names one (re-exported into the build
folder, so the export is never touched)."""

from __future__ import annotations

import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..codegen.export import export_forest, read_manifest, validate_walk
from ..core.errors import DataError, VerificationError
from ..data.features import FEATURE_SETS, FeatureConfig, build_dataset
from ..data.gait import load_cycles
from ..fixed.nodeword import decode_nodes
from .cycles import CycleModel, estimate_cycles
from .emulator import Emulator
from .image import MemoryConfig, build_model_image
from .stack import worst_stack

VARIANTS = ("table", "unrolled", "hybrid", "preorder")  # preorder = the table walk over pre-order words


def visited_nodes(forest: Any, Xq: np.ndarray) -> np.ndarray:
    """Nodes visited per row (leaves included) by a walk of all trees (vectorised over rows × trees)."""
    Xq = np.asarray(Xq, dtype=np.int64)
    total = np.zeros(Xq.shape[0], dtype=np.int64)
    rows = np.arange(Xq.shape[0])[:, None]
    for seg in forest.segments:
        r, f, v = decode_nodes(seg.nodes)
        node = np.broadcast_to(seg.roots.astype(np.int64), (Xq.shape[0], seg.n_trees)).copy()
        total += seg.n_trees
        for _ in range(int(seg.path_nodes.max()) - 1):
            inner = r[node] != 0
            step = np.where(Xq[rows, f[node]] <= v[node], 1, r[node])
            node += np.where(inner, step, 0)
            total += inner.sum(axis=1)
    return total


@dataclass(frozen=True)
class Measurement:
    """Sizes, instruction counts and cycle estimates of one variant of a model on the M4."""

    variant: str
    flash_bytes: int
    ram_bytes: int
    model_code_bytes: int
    model_table_bytes: int
    n_nodes: int
    n_trees: int
    rows: int
    instructions_mean: float
    instructions_worst: int
    visited_mean: float
    cycles_min: float
    cycles_typical: float
    cycles_max: float
    cycles_flash_typical: float  # typical + flash wait states (simulated ART I and D caches)
    static_worst_instructions: float  # max instructions/visited-node ratio × max_path_nodes
    max_path_nodes: int
    clock_hz: float
    stack_bytes: int = 0  # worst-case stack of NAME_predict, naked walks included (forestgen.target.stack)

    @property
    def model_bytes(self) -> int:
        return self.model_code_bytes + self.model_table_bytes

    @property
    def bytes_per_node(self) -> float:
        return self.model_bytes / self.n_nodes

    @property
    def cycles_per_visited_node(self) -> float:
        return self.cycles_typical / self.visited_mean

    @property
    def comparisons_mean(self) -> float:
        """Internal nodes visited per call (the visited nodes minus one leaf per tree)."""
        return self.visited_mean - self.n_trees

    @property
    def instructions_per_comparison(self) -> float:
        return self.instructions_mean / self.comparisons_mean

    @property
    def cycles_per_comparison(self) -> float:
        return self.cycles_typical / self.comparisons_mean

    def us(self, cycles: float) -> float:
        return cycles / self.clock_hz * 1e6


def _emulate_checked(image: Any, name: str, forest: Any, Xq: np.ndarray, variant: str) -> tuple[list, Emulator]:
    """Per-call stats with flash reads; outputs checked == predict_q on a run WITHOUT the read hook.

    unicorn's UC_HOOK_MEM_READ (``collect_flash_reads``) corrupts r0 of the unrolled code on a few
    rows (same executed blocks, wrong sum), so the outputs come from a plain run and the hooked run
    only supplies the addresses; both runs must execute the same instructions."""
    plain_em = Emulator(image, f"{name}_predict")
    out, plain = plain_em.run(Xq)
    ref = forest.predict_q(Xq)
    if not np.array_equal(out, ref):
        bad = int(np.nonzero(out != ref)[0][0])
        raise VerificationError(f"{variant}: emulated M4 output {out[bad]} != predict_q {ref[bad]} on row {bad}")
    from unicorn import UcError  # here, not at import: without unicorn Emulator() raised ToolchainError above

    em = Emulator(image, f"{name}_predict", collect_flash_reads=True)
    try:
        _, stats = em.run(Xq)
        same = [s.instructions for s in stats] == [s.instructions for s in plain]
    except UcError:
        same = False
    if same:
        return stats, em
    if variant in ("table", "preorder"):
        raise VerificationError(f"{variant}: the emulator executed different code with the flash-read hook")
    # The hook also fails outright on some unrolled images ("invalid instruction"). Unrolled trees
    # keep thresholds as immediates and read only the RAM inputs, so their data-side flash reads
    # are taken as none (literal-pool loads, if any, are not charged wait states).
    # A hybrid's update tables do read flash: without the addresses every load is charged (bound).
    warnings.warn(f"{variant}: unicorn's memory-read hook failed; data-side flash reads "
                  + ("assumed none" if variant == "unrolled" else "charged as all missing (upper bound)"))
    for st in plain:
        st.flash_reads = [] if variant == "unrolled" else None
    return plain, plain_em


#: ``measure`` variants that re-export the table walk in another node layout: ``heap`` (complete-enough
#: trees in the heap layout), ``pair`` (no heap trees) and ``preorder`` (the canonical pre-order walk).
LAYOUT_VARIANTS = {
    "heap": lambda fp: "heap",
    "pair": lambda fp: ["pair" if lay == "heap" else lay for lay in fp.layouts],
    "preorder": lambda fp: "preorder",
}


def measure(export_dir: Path | str, name: str, forest: Any, Xq: np.ndarray, variant: str | None = None,
            memory: MemoryConfig = MemoryConfig(), cycle_model: CycleModel = CycleModel(),
            build_dir: Path | str | None = None) -> Measurement:
    """Build the export's walk (``variant=None``, read from the manifest) or the walk ``variant`` of
    ``forest``, emulate it on rows ``Xq`` and check == predict_q."""
    build = Path(build_dir) if build_dir else Path(tempfile.mkdtemp(prefix="fg_measure_"))
    manifest = read_manifest(export_dir, name)
    if manifest["model_hash"] != forest.model_hash:
        raise VerificationError(f"{export_dir}: the export holds model {manifest['model_hash'][:16]}, not the "
                                f"forest given ({forest.model_hash[:16]}); pass the forest of that export")
    exported, place = manifest["walk"], manifest.get("place", "flash")
    if variant in LAYOUT_VARIANTS:  # the table walk with every segment in an earlier layout (same model)
        export_dir = export_forest(forest.with_layout(LAYOUT_VARIANTS[variant](forest)), build / f"{variant}_export",
                                   name, "table", place=place).out_dir
    elif variant is not None and validate_walk(variant) != exported:  # another walk of the same forest
        export_dir = export_forest(forest, build / f"{variant}_export", name, variant, place=place).out_dir
    variant = exported if variant is None else variant
    image = build_model_image(export_dir, name, build / variant, memory=memory)
    stats, em = _emulate_checked(image, name, forest, Xq, variant)
    est = [estimate_cycles(em, s, cycle_model, flash_reads=s.flash_reads) for s in stats]
    ins = np.array([s.instructions for s in stats], dtype=np.float64)
    visited = visited_nodes(forest, Xq)
    sizes = image.bytes_of(name)
    return Measurement(
        variant=variant, flash_bytes=image.flash_bytes, ram_bytes=image.ram_bytes,
        model_code_bytes=sizes["code"], model_table_bytes=sizes["rodata"] + sizes["data"],
        n_nodes=forest.n_nodes, n_trees=forest.n_trees, rows=int(Xq.shape[0]),
        instructions_mean=float(ins.mean()), instructions_worst=int(ins.max()), visited_mean=float(visited.mean()),
        cycles_min=float(np.mean([e.min for e in est])), cycles_typical=float(np.mean([e.typical for e in est])),
        cycles_max=float(np.mean([e.max for e in est])),
        cycles_flash_typical=float(np.mean([e.typical_flash for e in est])),
        static_worst_instructions=float((ins / visited).max() * forest.max_path_nodes()),
        max_path_nodes=forest.max_path_nodes(), clock_hz=cycle_model.clock_hz,
        stack_bytes=worst_stack(image, f"{name}_predict"),
    )


def format_measurement(m: Measurement) -> str:
    """Human-readable lines for the CLI."""
    mhz = m.clock_hz / 1e6
    return "\n".join([
        f"[{m.variant}] flash {m.flash_bytes} B (model {m.model_bytes} B = {m.bytes_per_node:.2f} B/node: "
        f"code {m.model_code_bytes} B, tables {m.model_table_bytes} B), RAM {m.ram_bytes} B",
        f"[{m.variant}] instructions/call over {m.rows} real rows: mean {m.instructions_mean:.0f}, worst "
        f"{m.instructions_worst}; static worst ≈ {m.static_worst_instructions:.0f} "
        f"({m.max_path_nodes} nodes on the longest paths); {m.visited_mean:.0f} nodes visited on average",
        f"[{m.variant}] cycles/call (zero wait) min {m.cycles_min:.0f} / typical {m.cycles_typical:.0f} / max "
        f"{m.cycles_max:.0f} = {m.us(m.cycles_typical):.1f} µs typical at {mhz:.0f} MHz; with flash wait states "
        f"(ART I/D caches simulated) {m.cycles_flash_typical:.0f} = {m.us(m.cycles_flash_typical):.1f} µs; "
        f"{m.cycles_per_visited_node:.2f} cycles per visited node",
        f"[{m.variant}] per comparison (internal node visited, {m.comparisons_mean:.0f} per call): "
        f"{m.instructions_per_comparison:.2f} instructions, {m.cycles_per_comparison:.2f} cycles zero-wait, "
        f"{m.cycles_flash_typical / m.comparisons_mean:.2f} with flash wait states",
        f"[{m.variant}] stack of one call: {m.stack_bytes} B worst case (the naked M4 walk's own pushes included: "
        f"-fstack-usage shows 0 for it)",
    ])


def real_rows(forest: Any, n_rows: int) -> np.ndarray:
    """Quantized real feature rows (every k-th row of the bundled cycles) for the model's feature set."""
    names = tuple(forest.feature_names)
    match = [k for k, v in FEATURE_SETS.items() if v == names]
    if not match:
        raise DataError(f"no bundled feature set has the model's features {names}; cannot pick real rows")
    ds = build_dataset(load_cycles(), FeatureConfig(match[0]))
    step = max(1, ds.X.shape[0] // max(n_rows, 1))
    return forest.quantize_inputs(ds.X[::step][:n_rows])
