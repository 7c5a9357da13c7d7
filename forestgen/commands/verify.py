"""``forestgen verify MODEL``: exported C == Python fixed-point reference, bit for bit."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ..core import options

HELP = "compile the exported C on the host and check it bit-exact against the fixed-point reference"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, help="model file (forestgen train/adapt) or an export folder")
    p.add_argument("--export-dir", type=Path, default=None, help="where to export a model file (default: temporary)")
    p.add_argument("--name", default="model", help="C prefix (default: model; for an export folder: its NAME.json)")
    p.add_argument("--subject", default=None, help="use only this subject's real rows (default: all subjects)")
    p.add_argument("--data", type=Path, default=None, metavar="TABLE",
                   help="real rows from your own gait table (docs/data-table.md; default: the bundled data)")
    p.add_argument("--random", type=options.int_range(0, 10_000_000), default=20000, metavar="N", help="random int16 rows (default 20000)")
    p.add_argument("--seed", type=options.seed, default=0, help="seed of the random rows (default 0)")
    p.add_argument("--sanitize", action="store_true", help="also run an ASan+UBSan build on every row")
    p.add_argument("--walk", choices=("table", "unrolled", "hybrid"), default=None,
                   help="walk to export a model file with (default table); an export folder's walk is read "
                        "from its manifest")
    p.add_argument("--input-frac-bits", default=None, metavar="F0,F1,...", help="as for forestgen export")
    p.add_argument("--allow-collapse", action="store_true", help="as for forestgen export")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def feature_set_for(names: tuple[str, ...] | list[str], info: dict[str, Any] | None = None) -> str | None:
    """The bundled feature set whose columns are ``names`` (or the one recorded in the model file)."""
    from ..data.features import FEATURE_SETS

    recorded = ((info or {}).get("metadata") or {}).get("feature_set")
    if recorded in FEATURE_SETS:
        return recorded
    return next((k for k, v in FEATURE_SETS.items() if tuple(v) == tuple(names)), None)


def real_rows(names: list[str], info: dict[str, Any] | None, subject: str | None, data: Path | None = None):
    """(X, y, note) of the real data (bundled, or the table ``data``) in the model's feature set (None, None,
    why if impossible)."""
    from ..core.errors import DataError
    from ..data.features import FeatureConfig, build_dataset
    from ..data.table import load_gait

    fset = feature_set_for(names, info)
    if fset is None:
        return None, None, f"features {list(names)} match no bundled feature set: real rows skipped"
    cycles = load_gait(data, subjects=[subject] if subject else None)
    stored = ((info or {}).get("provenance") or {}).get("feature_config")
    config = FeatureConfig(**stored) if isinstance(stored, dict) and stored.get("feature_set") == fset else FeatureConfig(feature_set=fset)
    data = build_dataset(cycles, config)
    if data.X.shape[0] == 0:
        raise DataError(f"no real rows for subject {subject}")
    return data.X, data.y, f"real rows: {data.X.shape[0]} ({fset}{', causal' if config.causal else ''}, {subject or 'all subjects'})"


def run(args: argparse.Namespace) -> int:
    from ..codegen.export import model_metadata, read_manifest
    from ..codegen.harness import verify
    from ..core.errors import VerificationError
    from .export import parse_frac_bits

    if args.export_dir is not None:
        from ..core.outputs import check_set_dir

        check_set_dir(args.export_dir)
    if args.model.is_dir():
        manifest = read_manifest(args.model, None if args.name == "model" else args.name)
        model, info, names, kwargs = args.model, None, [f["name"] for f in manifest["features"]], {}
        name = manifest["name"]
    else:
        from ..forest.modelio import load_model

        model = load_model(args.model)
        info, kwargs, name = getattr(model, "model_info_", None), model_metadata(model), args.name
        names = kwargs.get("feature_names") or list(getattr(model, "feature_names_in_", []))
        kwargs["input_frac_bits"] = parse_frac_bits(args.input_frac_bits)
        kwargs["allow_collapse"] = args.allow_collapse
    X, y, note = real_rows(names, info, args.subject, args.data)
    report = verify(model, X_real=X, y_real=y, n_random=args.random, seed=args.seed, sanitize=args.sanitize,
                    export_dir=args.export_dir, name=name, progress=not args.quiet, walk=args.walk, **kwargs)
    report.notes.insert(0, note)
    print(report.format())
    try:
        report.raise_on_mismatch()
    except VerificationError as exc:
        print(f"forestgen verify: error: {exc}", file=sys.stderr)
        return 1
    return 0
