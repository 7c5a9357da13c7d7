"""``forestgen inspect BLOB [--pubkey KEY.pub] [--base DIR]``: print and check an update blob (or image)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core import options
from ..core.errors import ModelFormatError
from ..core.outputs import read_bounded
from ..update.blob import (
    SIG_ED25519,
    AbiRef,
    BaseAbi,
    BlobError,
    BlobInfo,
    LoaderLimits,
    Status,
    Totals,
    Trust,
    base_identity,
    read_blob,
    split_image,
    validate_blob,
    validate_image,
)

MAX_IMAGE_BYTES = 64 << 20  # far above any A/B slot image

HELP = ("print an update blob (or an image of blobs) and check it like the device loader: signature "
        "(--pubkey), base identity, counter and totals (--base export folder)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("blob", type=Path, help="segment blob (.fgsb) or an update image (blobs back to back)")
    parser.add_argument("--pubkey", type=Path, default=None, metavar="KEY.pub",
                        help="Ed25519 public key the device trusts (default: the --base export's, if it has one)")
    parser.add_argument("--base", type=Path, default=None, metavar="DIR",
                        help="export folder of the base model (forestgen export): checks ABI, base identity, "
                             "accumulator totals and self-tests against it")
    parser.add_argument("--name", default=None, help="model name in --base (default: the only one)")
    parser.add_argument("--abi-id", type=options.int_range(0, 2**32 - 1), default=None,
                        help="without --base: base model ABI id to check against (e.g. 0x1234abcd)")
    parser.add_argument("--min-counter", type=options.int_range(0, 2**32 - 1), default=0,
                        help="lowest security counter the device accepts (its highest confirmed + 1)")
    parser.add_argument("--allow-unsigned", action="store_true",
                        help="check as a -DFG_ALLOW_UNSIGNED_DEV (development) loader: accept unsigned blobs")
    parser.add_argument("--max-depth", type=options.int_range(0, 255), default=LoaderLimits.max_depth, help="loader depth limit")
    parser.add_argument("--max-nodes", type=options.int_range(0, 2**32 - 1), default=LoaderLimits.max_nodes, help="node budget per segment")
    parser.add_argument("--max-trees", type=options.int_range(0, 2**32 - 1), default=LoaderLimits.max_total_trees, help="total tree budget")


def _describe(k: int, info: BlobInfo, checked: dict[str, str]) -> str:
    h = info.header
    if h["sig_kind"] == SIG_ED25519:
        sig = f"Ed25519, key id {h['key_id'].hex()} ({checked['signature']})"
    else:
        sig = "UNSIGNED: accepted only by firmware built with -DFG_ALLOW_UNSIGNED_DEV (development)"
    return "\n".join([
        f"blob {k}: seq {h['seq']}, security counter {h['security_counter']}, {h['total_len']} bytes "
        f"(payload {info.sizes['payload']}, self-tests {info.sizes['tests']}, overhead {info.overhead})",
        f"  format v{h['version']}, ABI {h['abi_id']:#010x}, {h['n_features']} features",
        f"  signature: {sig}",
        f"  base identity {h['base_id'].hex()[:16]}… ({checked['base']})",
        f"  {h['n_trees']} trees, {h['n_nodes']} nodes ({_layout(info)} words), max depth {h['max_depth']}, "
        f"weight {h['weight']}, "
        f"leaves [{h['leaf_min']}, {h['leaf_max']}], {h['n_tests']} self-test vectors",
        f"  forest after: {info.totals.n_trees} trees, W = {info.totals.total_weight}, "
        f"leaf mass {info.totals.leaf_mass}",
    ])


def _layout(info) -> str:
    """The blob's node layout, with its heap trees."""
    t = info.tables
    if t is None:
        return "pre-order"
    return t.layout if t.layout != "heap" else f"heap: {t.n_heap} trees of depth {t.heap_depth}, the rest pair"


def run(args: argparse.Namespace) -> int:
    from ..codegen.export import load_export, read_manifest
    from ..update.signing import load_public_key

    data = read_bounded(args.blob, MAX_IMAGE_BYTES, "update blob", ModelFormatError)
    if not data:
        raise ModelFormatError(f"{args.blob} is empty (0 bytes): not an update blob")
    limits = LoaderLimits(args.max_depth, args.max_nodes, args.max_trees)
    key = load_public_key(args.pubkey) if args.pubkey is not None else None
    base = []
    if args.base is not None:
        fp = load_export(args.base, args.name)
        abi: BaseAbi | AbiRef = BaseAbi.from_forest(fp)
        base = list(fp.segments[:1])
        manifest_key = (read_manifest(args.base, args.name).get("trust") or {}).get("public_key")
        if key is None and manifest_key:
            key = bytes.fromhex(manifest_key)
    checked = {"signature": "verified" if key is not None else "NOT CHECKED: pass --pubkey",
               "base": f"matches {args.base}" if base else "NOT CHECKED: pass --base"}
    blobs = split_image(data)
    for k, blob in enumerate(blobs):  # structure first, so a bad blob is still described
        declared = read_blob(blob).header
        if not base:
            abi = AbiRef(declared["abi_id"] if args.abi_id is None else args.abi_id, declared["n_features"])
        if base and key is None and declared["base_id"] != base_identity(base, abi):  # type: ignore[arg-type]
            raise BlobError(Status.BASE, f"blob {k} was made for another base model than {args.base}")
    trust = Trust(key, base_identity(base, abi) if base else None, args.min_counter,  # type: ignore[arg-type]
                  args.allow_unsigned, verify=key is not None)
    if base:
        infos = validate_image(data, abi, limits, base, trust)
    else:
        infos, totals = [], Totals()
        for blob in blobs:
            own = Trust(key, read_blob(blob).header["base_id"], args.min_counter, args.allow_unsigned, key is not None)
            infos.append(validate_blob(blob, abi, limits, totals, own))
            totals = infos[-1].totals
    for k, info in enumerate(infos):
        print(_describe(k, info, checked))
    missing = [n for n, v in checked.items() if "NOT CHECKED" in v]
    if args.abi_id is None and not base:
        missing.append("ABI")
    note = f" (not checked: {', '.join(missing)})" if missing else " (signature, base identity, totals, self-tests)"
    print(f"{args.blob}: {Status.OK.name}{note}")
    return 0
