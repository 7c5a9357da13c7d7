"""``forestgen inspect BLOB [--pubkey KEY.pub] [--base DIR] [--device-id HEX | --provision UNIT.fgpr]``: print and
check an update blob (or an image of blobs, one release) like the device loader."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core import options
from ..core.errors import ModelFormatError
from ..core.outputs import read_bounded
from ..update.blob import (
    SIG_ED25519,
    SIG_LOCAL,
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
        "(--pubkey), base identity, counter and totals (--base export folder), the unit it is for "
        "(--device-id, or --provision: also the board MAC of a device-sealed blob), the whole release")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("blob", type=Path, help="segment blob (.fgsb) or an update image (blobs back to back)")
    parser.add_argument("--pubkey", type=Path, default=None, metavar="KEY.pub",
                        help="Ed25519 public key the device trusts (default: the --base export's, if it has one)")
    parser.add_argument("--base", type=Path, default=None, metavar="DIR",
                        help="export folder of the base model (forestgen export): checks ABI, base identity, "
                             "accumulator totals and self-tests against it")
    parser.add_argument("--name", default=None, help="model name in --base (default: the only one)")
    parser.add_argument("--device-id", default=None, metavar="HEX",
                        help="the unit the device is (32 hex digits): a blob for another unit is DEVICE")
    parser.add_argument("--device-class", type=options.int_range(0, 2**32 - 1), default=0, metavar="N",
                        help="with --device-id: the unit's device class")
    parser.add_argument("--provision", type=Path, default=None, metavar="UNIT.fgpr",
                        help="the unit's provisioning record (forestgen provision): its device id and class, and "
                             "its board key, which checks the MAC of a device-sealed blob (sig_kind 2)")
    parser.add_argument("--abi-id", type=options.int_range(0, 2**32 - 1), default=None,
                        help="without --base: base model ABI id to check against (e.g. 0x1234abcd)")
    parser.add_argument("--min-counter", type=options.int_range(0, 2**32 - 1), default=0,
                        help="lowest security counter the device accepts (its highest confirmed + 1)")
    parser.add_argument("--allow-unsigned", action="store_true",
                        help="check as a -DFG_ALLOW_UNSIGNED_DEV (development) loader: accept unsigned blobs")
    parser.add_argument("--max-depth", type=options.int_range(0, 255), default=LoaderLimits.max_depth, help="loader depth limit")
    parser.add_argument("--max-nodes", type=options.int_range(0, 2**32 - 1), default=LoaderLimits.max_nodes, help="node budget per segment")
    parser.add_argument("--max-trees", type=options.int_range(0, 2**32 - 1), default=LoaderLimits.max_total_trees, help="total tree budget")


def _signature(h: dict, checked: dict[str, str]) -> str:
    if h["sig_kind"] == SIG_ED25519:
        return f"Ed25519 (clinic), key id {h['key_id'].hex()} ({checked['signature']})"
    if h["sig_kind"] == SIG_LOCAL:
        origin = f"; carries a clinic segment signed by key {h['origin_key_id'].hex()}" if any(h["origin_key_id"]) else ""
        return f"DEVICE-SEALED: the board MAC of unit key id {h['key_id'].hex()} ({checked['mac']}){origin}"
    return "UNSIGNED: accepted only by firmware built with -DFG_ALLOW_UNSIGNED_DEV (development)"


def _describe(k: int, info: BlobInfo, checked: dict[str, str]) -> str:
    h = info.header
    cls = f", device class {h['device_class']}" if h["device_class"] else ", any device class"
    return "\n".join([
        f"blob {k}: seq {h['seq']} of {h['n_blobs']} (release chain {h['prev_sig'][:8].hex()}…), security counter "
        f"{h['security_counter']}, {h['total_len']} bytes "
        f"(payload {info.sizes['payload']}, self-tests {info.sizes['tests']}, overhead {info.overhead})",
        f"  format v{h['version']}, ABI {h['abi_id']:#010x}, {h['n_features']} features",
        f"  signature: {_signature(h, checked)}",
        f"  for unit {h['device_id'].hex()}{cls} ({checked['device']})",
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
    from ..codegen.export import export_trust, load_export
    from ..update.provision import load_record, parse_device_id
    from ..update.signing import load_public_key

    if args.device_id is not None and args.provision is not None:
        raise ModelFormatError("give the unit by --device-id or by --provision, not both")
    data = read_bounded(args.blob, MAX_IMAGE_BYTES, "update blob", ModelFormatError)
    if not data:
        raise ModelFormatError(f"{args.blob} is empty (0 bytes): not an update blob")
    limits = LoaderLimits(args.max_depth, args.max_nodes, args.max_trees)
    key = load_public_key(args.pubkey) if args.pubkey is not None else None
    unit = load_record(args.provision) if args.provision is not None else None
    device = unit.device_id if unit else (parse_device_id(args.device_id) if args.device_id is not None else None)
    device_class = unit.device_class if unit else args.device_class
    base = []
    if args.base is not None:
        fp = load_export(args.base, args.name)
        abi: BaseAbi | AbiRef = BaseAbi.from_forest(fp)
        base = list(fp.segments[:1])
        if key is None:
            key = export_trust(args.base, args.name)  # NAME.json's key, checked against NAME_trust.c
    checked = {"signature": "verified" if key is not None else "NOT CHECKED: pass --pubkey",
               "mac": "verified with the unit's board key" if unit else "NOT CHECKED: pass --provision",
               "device": "matches the unit" if device is not None else "NOT CHECKED: pass --device-id or --provision",
               "base": f"matches {args.base}" if base else "NOT CHECKED: pass --base"}
    blobs = split_image(data)
    for k, blob in enumerate(blobs):  # structure first, so a bad blob is still described
        declared = read_blob(blob).header
        if not base:
            abi = AbiRef(declared["abi_id"] if args.abi_id is None else args.abi_id, declared["n_features"])
        if base and key is None and declared["base_id"] != base_identity(base, abi):  # type: ignore[arg-type]
            raise BlobError(Status.BASE, f"blob {k} was made for another base model than {args.base}")

    def checkable(kind: int) -> bool:
        return unit is not None if kind == SIG_LOCAL else key is not None

    seals = all(checkable(read_blob(b).header["sig_kind"]) for b in blobs)

    def trust_of(blob: bytes) -> Trust:
        h = read_blob(blob).header
        seal = seals if base else checkable(h["sig_kind"])
        return Trust(key, base_identity(base, abi) if base else h["base_id"], args.min_counter,  # type: ignore[arg-type]
                     args.allow_unsigned, local_key=unit.board_key if unit else None,
                     device_id=device if device is not None else h["device_id"],
                     device_class=device_class if device is not None else h["device_class"], check_seal=seal)

    if base:
        infos = validate_image(data, abi, limits, base, trust_of(blobs[0]))
    else:
        infos, totals = [], Totals()
        for blob in blobs:
            infos.append(validate_blob(blob, abi, limits, totals, trust_of(blob)))
            totals = infos[-1].totals
        if infos[-1].n_blobs != len(infos) or [i.seq for i in infos] != list(range(1, len(infos) + 1)):
            raise BlobError(Status.RELEASE, f"{args.blob} holds blob(s) {[i.seq for i in infos]} of a release of "
                                            f"{infos[-1].n_blobs}: the device installs only the whole release, in order")
    for k, info in enumerate(infos):
        print(_describe(k, info, checked))
    kinds = {i.header["sig_kind"] for i in infos}
    missing = [n for n, v in checked.items() if "NOT CHECKED" in v
               and (n != "mac" or SIG_LOCAL in kinds) and (n != "signature" or SIG_ED25519 in kinds)]
    if args.abi_id is None and not base:
        missing.append("ABI")
    note = f" (not checked: {', '.join(missing)})" if missing else \
        " (signature, unit, base identity, totals, self-tests, whole release)"
    print(f"{args.blob}: {Status.OK.name}{note}")
    return 0
