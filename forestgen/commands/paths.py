"""``forestgen paths``: where the installed forestgen keeps its C, firmware and data."""

from __future__ import annotations

import argparse
import json

HELP = "print the include, template, runtime, firmware and example folders (for a firmware build outside forestgen)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    what = p.add_mutually_exclusive_group()
    what.add_argument("--include", action="store_true",
                      help="only the -I flags of a firmware build (runtime headers, firmware_sim, the A/B loader, "
                           "Monocypher), on one line: CFLAGS += $(shell forestgen paths --include)")
    what.add_argument("--json", action="store_true", help="every folder as one JSON object")


def _folders() -> dict[str, str]:
    from ..core import paths
    from ..core.errors import ToolchainError

    out = {"package": paths.PACKAGE_DIR, "templates": paths.templates_dir(), "runtime": paths.runtime_dir(),
           "firmware": paths.firmware_dir(), "mains": paths.mains_dir(), "example": paths.example_dir(),
           "datasets": paths.datasets_dir(), "cache": paths.cache_dir("")}
    try:
        out["monocypher"] = paths.monocypher_dir()
    except ToolchainError:
        out["monocypher"] = "missing: python3 -m forestgen.core.vendor (or set FORESTGEN_MONOCYPHER_DIR)"
    return {k: str(v) for k, v in out.items()}


def run(args: argparse.Namespace) -> int:
    from ..core import paths

    if args.include:
        print(" ".join(f"-I{d}" for d in paths.include_dirs()))
        return 0
    folders = _folders()
    if args.json:
        print(json.dumps(folders, indent=2))
        return 0
    width = max(map(len, folders))
    for k, v in folders.items():
        print(f"{k:<{width}}  {v}")
    return 0
