"""``forestgen export MODEL --out DIR --name NAME [--walk table|unrolled|hybrid]``: write the fixed-point C model."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ..core import options

HELP = "export a model file to integer-only C (NAME.h, NAME.c, fg_runtime.h, NAME.json)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, help="model file written by forestgen train/adapt")
    p.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")
    p.add_argument("--name", default="model", help="C prefix of the generated symbols (default: model)")
    p.add_argument("--input-frac-bits", default=None, metavar="F0,F1,...",
                   help="fractional bits of each int16 input (the firmware's sensor formats); "
                        "default: from the training range with --headroom")
    p.add_argument("--headroom", type=options.float_range(0.0, 1e6, lo_open=True), default=2.0,
                   help="input range headroom factor, (0, 1e6] (default 2.0; below 1 inputs of the training "
                        "range saturate and the export is refused unless --allow-collapse)")
    p.add_argument("--leaf-frac-bits", type=options.int_range(0, 15), default=None, help="leaf/output fractional bits (default: largest that fits)")
    p.add_argument("--walk", choices=("table", "unrolled", "hybrid", "auto"), default="table",
                   help="table: node-word tables (4 B/node, smallest); unrolled: every tree as if/else code "
                        "(~5x faster on the M4, ~7.5 B/node); hybrid: base unrolled, update segments as tables "
                        "(default: table; sizes and cycles: forestgen target DIR); auto: build and emulate every "
                        "walk/placement on the M4 and keep the fastest within --flash-budget-kb and --latency-us")
    p.add_argument("--flash-budget-kb", type=options.float_range(0.0, 1e6, lo_open=True), default=None,
                   help="--walk auto: model flash budget in KiB (default: the previous manifest's, else 256)")
    p.add_argument("--latency-us", type=options.float_range(0.0, 1e6, lo_open=True), default=None,
                   help="--walk auto: µs per call with flash wait states at 168 MHz (default: the previous "
                        "manifest's, else 200 = 20 %% of a 1 kHz tick)")
    p.add_argument("--allow-collapse", action="store_true",
                   help="export even if the input formats do not cover the training range and nodes collapse "
                        "(default: refused with the number of nodes lost; docs/fixed-point.md)")
    p.add_argument("--layout", choices=("auto", "heap", "pair", "preorder"), default="auto",
                   help="node layout of the tables: auto (default: heap for a segment of heap trees only, else "
                        "pair), heap (complete-enough trees breadth-first with int16 leaves, the rest pair: fewer "
                        "bytes, docs/architecture.md), pair, preorder")
    p.add_argument("--place", default="flash", metavar="flash|ram|ram:KIB",
                   help="where the tables live at run time: flash (default), or ram: the resident segments, base "
                        "first, while they fit KIB (default 112) are copied to RAM at boot and read with no flash "
                        "wait states (costs that RAM; the flash copy stays)")
    p.add_argument("--blob", action="store_true", help="also write one update blob per update segment (NAME_blobs/, part of the set)")
    p.add_argument("--allow-zero-phase", action="store_true",
                   help="export a model trained on zero-phase features (or one that does not record its feature "
                        "pipeline) although the device computes causal ones")
    p.add_argument("--sign", type=Path, default=None, metavar="KEY.pem",
                   help="Ed25519 private key (forestgen keygen): sign every blob and make NAME_trust.h trust its "
                        "public key (without: unsigned blobs, accepted only by -DFG_ALLOW_UNSIGNED_DEV builds)")
    p.add_argument("--device-id", default=None, metavar="HEX",
                   help="with --blob: the unit the release is for (32 hex digits: forestgen provision prints it); "
                        "a device refuses another unit's release")
    p.add_argument("--device-class", type=options.int_range(0, 2**32 - 1), default=0, metavar="N",
                   help="with --blob: also bind the release to this device class (0, the default: any class)")
    p.add_argument("--security-counter", type=int, default=None, metavar="N",
                   help="release number N (1..65535) of the blobs: their anti-rollback counter is N << 16, the low "
                        "half being the device's own fits (default: the number of updates in the model's "
                        "history; a device refuses a counter not above the highest it confirmed)")


def parse_frac_bits(text: str | None) -> list[int] | None:
    """``"9,5,5,6"`` -> ``[9, 5, 5, 6]`` (ExportError on anything else)."""
    from ..core.errors import ExportError

    if text is None:
        return None
    try:
        bits = [int(v) for v in text.split(",")]
    except ValueError:
        raise ExportError(f"--input-frac-bits takes comma-separated integers, got {text!r}") from None
    if not all(0 <= b <= 15 for b in bits):
        raise ExportError(f"--input-frac-bits: each value must be 0..15 (int16 inputs), got {text!r}")
    return bits


def walk_summary(fp: Any, walk: str, name: str) -> str:
    """One line on what the walk compiles in (tables vs code) and where its sizes come from."""
    from ..codegen.export import walk_manifest

    resident = walk_manifest(fp, walk)["resident_table_bytes"]
    if walk == "table":
        return f"tables {resident} B (all segments; {name}_segments defined)"
    coded = "all trees" if walk == "unrolled" else "the base segment"
    return (f"{coded} as code (flash known after compiling: forestgen target DIR), resident tables {resident} B; "
            f"{name}_segments only with -D{name.upper()}_WITH_SEGMENTS (+{fp.table_bytes - resident} B)")


def previous_budget(args: argparse.Namespace) -> dict:
    """``--walk auto``'s budget of the previous export in ``--out`` (its manifest's ``walk_choice.budget``);
    ExportError (one line) on a stale field of the wrong type."""
    from ..core.errors import ExportError

    previous: Any = {}
    try:
        previous = (json.loads((args.out / f"{args.name}.json").read_text(encoding="utf-8")).get("walk_choice")
                    or {}).get("budget") or {}
    except (OSError, ValueError, AttributeError):
        previous = {}
    if not isinstance(previous, dict):
        previous = {}
    for field in ("flash_bytes", "latency_us", "ram_kib"):
        v = previous.get(field)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < 1e12):
            raise ExportError(f"{args.out / (args.name + '.json')}: walk_choice.budget.{field} = {v!r} is not a "
                              "positive number; pass the budget on the command line or remove the stale folder")
    return previous


def auto_walk(args: argparse.Namespace, model: Any, frac_bits: list[int] | None,
              previous: dict) -> tuple[str, str, str, dict]:
    """``--walk auto``: measure the candidates (forestgen.target.autowalk) on real rows, print the choice, return
    (walk, place, layout, manifest fields); BudgetError when nothing fits. ``previous``: :func:`previous_budget`."""
    import numpy as np

    from ..codegen.export import model_metadata
    from ..core.errors import BudgetError, DataError
    from ..fixed.fixedpoint import quantize
    from ..target.autowalk import WalkBudget, choose_walk
    from ..target.measure import real_rows

    mode, _, kib = str(args.place).partition(":")
    budget = WalkBudget(
        flash_bytes=int(1024 * (args.flash_budget_kb if args.flash_budget_kb is not None else
                                previous.get("flash_bytes", 256 * 1024) / 1024)),
        latency_us=float(args.latency_us if args.latency_us is not None else previous.get("latency_us", 200.0)),
        ram_kib=int(kib) if mode == "ram" and kib.isdigit() else int(previous.get("ram_kib", 112)))
    fp = quantize(model, input_frac_bits=frac_bits, headroom=args.headroom, leaf_frac_bits=args.leaf_frac_bits,
                  allow_collapse=args.allow_collapse, layout=args.layout, **model_metadata(model))
    try:
        rows = real_rows(fp, 24)
    except DataError:  # features of no bundled set: the training range's corners and centre
        rows = fp.quantize_inputs(np.linspace(fp.ir.feature_min, fp.ir.feature_max, 24))
    choice = choose_walk(fp, args.name, budget, rows, layout=args.layout)
    for line in choice.lines():
        print(line)
    if choice.walk is None:
        raise BudgetError(f"--walk auto: {choice.why}")
    return choice.walk, choice.place, str(choice.layout), {"walk_choice": choice.to_manifest()}


def run(args: argparse.Namespace) -> int:
    from ..codegen.export import export, model_metadata, security_counter_of, validate_name
    from ..core.errors import ExportError
    from ..core.outputs import check_set_dir
    from ..forest.modelio import check_device_pipeline, load_model
    from ..update.provision import parse_device_id
    from ..update.signing import load_signing_key

    validate_name(args.name)
    frac_bits = parse_frac_bits(args.input_frac_bits)
    key = load_signing_key(args.sign) if args.sign is not None else None
    if args.security_counter is not None and not args.blob:
        raise ExportError("--security-counter needs --blob (it is the counter of the blobs)")
    if (args.device_id is not None or args.device_class) and not args.blob:
        raise ExportError("--device-id and --device-class need --blob (they name the unit of the blobs)")
    if args.blob and args.device_id is None:
        raise ExportError("--blob needs --device-id HEX: a release names the unit it is for (forestgen provision)")
    device_id = parse_device_id(args.device_id) if args.device_id is not None else None
    check_set_dir(args.out, [f"{args.name}.h", f"{args.name}.c", f"{args.name}.json"]
                  + ([f"{args.name}_blobs/x"] if args.blob else []))
    previous = previous_budget(args) if args.walk == "auto" else {}
    model = load_model(args.model)
    check_device_pipeline(model.model_info_.get("feature_pipeline"), f"model {args.model}", args.allow_zero_phase)
    counter = security_counter_of(model, args.security_counter) if args.blob else None
    walk, place, layout, extra = args.walk, args.place, args.layout, None
    if walk == "auto":
        walk, place, layout, extra = auto_walk(args, model, frac_bits, previous)
    result = export(model, args.out, name=args.name, walk=walk, blobs=args.blob, key=key, security_counter=counter,
                    device_id=device_id, device_class=args.device_class,
                    place=place, extra_manifest=extra, layout=layout,
                    input_frac_bits=frac_bits, headroom=args.headroom,
                    leaf_frac_bits=args.leaf_frac_bits, allow_collapse=args.allow_collapse, **model_metadata(model))
    fp = result.forest
    print(f"exported {fp.n_trees} trees in {len(fp.segments)} segment(s), {fp.n_nodes} nodes, "
          f"{walk} walk, in {result.seconds:.2f} s")
    print(walk_summary(fp, walk, args.name))
    ram = json.loads(result.manifest.read_text(encoding="utf-8"))
    if ram["ram_segments"]:
        print(f"tables in RAM (copied at boot): segments {ram['ram_segments']}, {ram['ram_table_bytes']} B")
    print("inputs Q formats: " + ", ".join(f"{n} Q{15 - f}.{f}" for n, f in zip(fp.feature_names, fp.input_frac_bits)))
    pipeline = model.model_info_.get("feature_pipeline")
    print("feature pipeline: " + ("not recorded" if pipeline is None else
                                  f"{pipeline['mode']}, {pipeline['filter']['order']}-pole Butterworth "
                                  f"{pipeline['filter']['cutoff_hz']:g} Hz ({pipeline['feature_set']})"))
    print(f"output Q{31 - fp.output_frac_bits}.{fp.output_frac_bits}; error bound {fp.error_bound():.3g}; "
          f"hash {fp.model_hash[:16]}")
    for path in result.files:
        print(f"  {path}")
    if args.blob:
        source = "--security-counter" if args.security_counter is not None else "the model's update history"
        signed = f"signed (Ed25519, key id {key.key_id.hex()})" if key else \
            "UNSIGNED (accepted only by firmware built with -DFG_ALLOW_UNSIGNED_DEV)"
        print(f"update blobs ({args.name}_blobs/): {signed}, security counter {counter} = release {counter >> 16} << 16 (from {source})")
        print(f"  for unit {device_id.hex()}" + (f", device class {args.device_class}" if args.device_class else
                                                  " (any device class)") + ": no other unit installs them")
    return 0
