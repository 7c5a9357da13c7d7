"""``forestgen inspect BLOB``: print and validate a runtime update blob (or an A/B image)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..blob import AbiRef, BlobInfo, LoaderLimits, Status, Totals, read_blob, split_image, validate_blob
from .. import options
from ..errors import ModelFormatError
from ..outputs import read_bounded

MAX_IMAGE_BYTES = 64 << 20  # far above any A/B slot image

HELP = "print the header of an update blob (or image of blobs) and validate it like the C loader"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("blob", type=Path, help="segment blob (.fgsb) or an update image (blobs back to back)")
    parser.add_argument("--abi-id", type=options.int_range(0, 2**32 - 1), default=None,
                        help="base model ABI id to check against (e.g. 0x1234abcd); default: the blob's own")
    parser.add_argument("--max-depth", type=options.int_range(0, 255), default=LoaderLimits.max_depth, help="loader depth limit")
    parser.add_argument("--max-nodes", type=options.int_range(0, 2**32 - 1), default=LoaderLimits.max_nodes, help="node budget per segment")
    parser.add_argument("--max-trees", type=options.int_range(0, 2**32 - 1), default=LoaderLimits.max_total_trees, help="total tree budget")


def _describe(k: int, info: BlobInfo) -> str:
    h = info.header
    kind = "CRC-32 + SHA-256" if h["integrity"] == 2 else "CRC-32"
    return "\n".join([
        f"blob {k}: seq {h['seq']}, {h['total_len']} bytes (payload {info.sizes['payload']}, "
        f"self-tests {info.sizes['tests']}, overhead {info.overhead})",
        f"  format v{h['version']}, ABI {h['abi_id']:#010x}, {h['n_features']} features, integrity {kind}",
        f"  {h['n_trees']} trees, {h['n_nodes']} nodes, max depth {h['max_depth']}, weight {h['weight']}, "
        f"leaves [{h['leaf_min']}, {h['leaf_max']}], {h['n_tests']} self-test vectors",
        f"  forest after: {info.totals.n_trees} trees, W = {info.totals.total_weight}, "
        f"leaf mass {info.totals.leaf_mass}",
    ])


def run(args: argparse.Namespace) -> int:
    data = read_bounded(args.blob, MAX_IMAGE_BYTES, "update blob", ModelFormatError)
    limits = LoaderLimits(args.max_depth, args.max_nodes, args.max_trees)
    totals = Totals()
    for k, blob in enumerate(split_image(data)):
        declared = read_blob(blob).header
        abi = AbiRef(declared["abi_id"] if args.abi_id is None else args.abi_id, declared["n_features"])
        info = validate_blob(blob, abi, limits, totals)
        totals = info.totals
        print(_describe(k, info))
    note = "" if args.abi_id is not None else " (ABI not checked: pass --abi-id)"
    print(f"{args.blob}: {Status.OK.name}{note}")
    return 0

