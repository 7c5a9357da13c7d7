"""``forestgen target MODEL_OR_EXPORT_DIR``: Cortex-M4 flash/RAM, instructions and cycles."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core import options

HELP = "measure a model on a Cortex-M4F (flash/RAM, emulated instructions, cycle and µs estimates)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, help="an export folder (NAME.h/.c/.json) or a model file")
    p.add_argument("--name", default=None, help="model name inside the export folder (default: the only one)")
    p.add_argument("--variant", choices=("export", "table", "unrolled", "hybrid", "heap", "pair", "preorder", "all"),
                   default="export",
                   help="walk to measure: the one the export holds (default), table (fg_runtime.h), unrolled if/else "
                        "trees, hybrid (unrolled base + update tables), heap (the table walk with complete-enough "
                        "trees in the heap layout), pair (no heap trees), preorder (the table walk over pre-order "
                        "words, the walk before the pair layout), or all side by side")
    p.add_argument("--rows", type=options.int_range(1, 5000), default=100, help="real feature rows to emulate, 1..5000 (default 100)")
    p.add_argument("--flash-kb", type=options.int_range(1, 1 << 16), default=1024, help="flash size of the part in KiB (default 1024)")
    p.add_argument("--ram-kb", type=options.int_range(1, 1 << 16), default=192, help="RAM size of the part in KiB (default 192)")
    p.add_argument("--mhz", type=options.float_range(0.0, 1000.0, lo_open=True), default=168.0,
                   help="core clock in MHz, (0, 1000] (default 168)")
    p.add_argument("--wait-states", type=options.int_range(0, 15), default=5, help="flash wait states (default 5 at 168 MHz)")


def run(args: argparse.Namespace) -> int:
    from ..codegen.export import export_dir_of
    from ..target.cycles import CycleModel
    from ..target.emulator import require_emulator
    from ..target.image import MemoryConfig
    from ..target.measure import format_measurement, measure, real_rows
    from ..target.toolchain import find_toolchain

    if not args.model.is_dir() and not args.model.is_file():
        from ..core.errors import ExportError

        raise ExportError(f"{args.model} is neither an export folder nor a model file")
    find_toolchain()  # both before any export or build: one line with the install hint
    require_emulator()
    export_dir, name, fp = export_dir_of(args.model, args.name)
    Xq = real_rows(fp, args.rows)
    memory = MemoryConfig(flash_size=args.flash_kb * 1024, ram_size=args.ram_kb * 1024)
    cycles = CycleModel(clock_hz=args.mhz * 1e6, flash_wait_states=args.wait_states)
    print(f"model {name}: {fp.n_trees} trees in {len(fp.segments)} segment(s), {fp.n_nodes} nodes; "
          f"part: {args.flash_kb} KiB flash, {args.ram_kb} KiB RAM, {args.mhz:g} MHz, {args.wait_states} WS")
    variants = {"all": ("table", "heap", "pair", "preorder", "unrolled", "hybrid"), "export": (None,)}.get(args.variant, (args.variant,))
    for variant in variants:
        m = measure(export_dir, name, fp, Xq, variant, memory, cycles)
        print(format_measurement(m))
        print(f"[{m.variant}] emulated outputs == predict_q on all {m.rows} rows")
    return 0
