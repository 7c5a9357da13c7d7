"""``forestgen device --flash FILE install BLOB | confirm | reboot | status``: a host device
simulator on the real C loader (``firmware_sim/ab`` + ``fg_segment.h``, via cffi).

FILE keeps the simulated device between calls: its "ROM" (the base model of an export folder,
its trusted Ed25519 key, dev or production loader, flash geometry) and its flash. RAM does not
survive a process, so FILE also keeps the flash as it was at the last boot plus the successful
install/confirm calls since, which every call replays on the real loader before its own action
(the loader is deterministic); ``reboot`` starts a new session from the current flash.
"""

from __future__ import annotations

import argparse
import base64
import json
import zlib
from pathlib import Path
from typing import Any

from ..core import options
from ..core.errors import ForestgenError, ModelFormatError

HELP = ("simulated device on the real C update loader: install BLOB | confirm | reboot | status, "
        "state kept in --flash FILE")
FORMAT = "forestgen-device-sim"
VERSION = 1
BLOB_LIMIT = 64 << 20  # an update image never exceeds a slot (at most 64 sectors of 256 KiB)
STATE_LIMIT = 256 << 20  # the flash (base64) plus the session's images
RECORD_SIZE = 32  # FG_AB_RECORD_SIZE: a sector holds whole commit records


def _sector_size(text: str) -> int:
    value = options.int_range(64, 1 << 18)(text)
    if value % RECORD_SIZE:
        raise argparse.ArgumentTypeError(f"must be a multiple of {RECORD_SIZE} (whole commit records), got {value}")
    return value


class DeviceRefused(ForestgenError):
    """The loader refused an operation; the message starts with its status name (``ERR_ROLLBACK``)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("install", "confirm", "reboot", "status"))
    p.add_argument("blob", nargs="?", type=Path, help="install: a blob (.fgsb) or an image of blobs back to back")
    p.add_argument("--flash", type=Path, required=True, metavar="FILE", help="the device's state file (created if missing)")
    p.add_argument("--base", type=Path, default=None, metavar="DIR",
                   help="export folder of the base model (forestgen export); needed to create FILE")
    p.add_argument("--name", default=None, help="model name in --base (default: the only one)")
    p.add_argument("--pubkey", type=Path, default=None, metavar="KEY.pub",
                   help="trusted Ed25519 key (default: the one in --base's NAME_trust.h / manifest)")
    p.add_argument("--dev", action="store_true", help="with --base: a -DFG_ALLOW_UNSIGNED_DEV loader (accepts unsigned blobs)")
    p.add_argument("--sector-size", type=_sector_size, default=16384,
                   help="with --base: flash erase sector bytes (64 .. 256 KiB)")
    p.add_argument("--slot-sectors", type=options.int_range(1, 64), default=8,
                   help="with --base: sectors per update slot (1 .. 64)")


def _b64(data: bytes) -> str:
    return base64.b64encode(zlib.compress(data, 6)).decode("ascii")


def _unb64(text: str) -> bytes:
    return zlib.decompress(base64.b64decode(text))


def _new_state(args: argparse.Namespace) -> dict[str, Any]:
    import numpy as np

    from ..codegen.export import load_export, read_manifest
    from ..update.abslots import FlashGeometry
    from ..update.signing import load_public_key

    if args.base is None:
        raise ForestgenError(f"{args.flash} does not exist yet: pass --base DIR (an export folder) to create the device")
    fp = load_export(args.base, args.name)
    key = load_public_key(args.pubkey) if args.pubkey is not None else None
    manifest_key = (read_manifest(args.base, args.name).get("trust") or {}).get("public_key")
    if key is None and manifest_key:
        key = bytes.fromhex(manifest_key)
    geometry = FlashGeometry(args.sector_size, 8, args.slot_sectors)
    base = fp.segments[0]
    return {
        "format": FORMAT, "version": VERSION, "export": str(args.base),
        "abi": {"n_features": fp.n_features, "input_frac_bits": [int(b) for b in fp.input_frac_bits],
                "leaf_frac_bits": int(fp.leaf_frac_bits), "feature_names": list(fp.feature_names)},
        "base": {"nodes": _b64(np.asarray(base.nodes, "<u4").tobytes()), "roots": _b64(np.asarray(base.roots, "<u4").tobytes()),
                 "n_trees": int(base.n_trees), "weight": int(base.weight)},
        "public_key": None if key is None else key.hex(), "dev": bool(args.dev),
        "geometry": {"sector_size": geometry.sector_size, "prog_unit": geometry.prog_unit,
                     "slot_sectors": geometry.slot_sectors},
        "flash_at_boot": _b64(b"\xff" * geometry.size), "session": [],
    }


def _load_state(path: Path) -> dict[str, Any]:
    from ..core.outputs import read_bounded

    raw = read_bounded(path, STATE_LIMIT, "device file", ModelFormatError)
    try:
        state = json.loads(raw.decode("utf-8"))
    except ValueError as exc:
        raise ModelFormatError(f"cannot read device file {path}: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("version") != VERSION:
        raise ModelFormatError(f"{path} is not a forestgen device file (format {FORMAT} v{VERSION})")
    return state


def _device(state: dict[str, Any]):
    import numpy as np

    from ..fixed.fixedpoint import FixedSegment
    from ..update.abslots import AbDevice, FlashGeometry
    from ..update.blob import BaseAbi

    a, b = state["abi"], state["base"]
    abi = BaseAbi(a["n_features"], tuple(a["input_frac_bits"]), a["leaf_frac_bits"], tuple(a["feature_names"]))
    base = FixedSegment(np.frombuffer(_unb64(b["nodes"]), "<u4").copy(), np.frombuffer(_unb64(b["roots"]), "<u4").copy(),
                        b["n_trees"], b["weight"], "base")
    key = bytes.fromhex(state["public_key"]) if state["public_key"] else None
    dev = AbDevice([base], abi, geometry=FlashGeometry(**state["geometry"]), public_key=key, dev=state["dev"])
    dev.restore_flash(_unb64(state["flash_at_boot"]))
    dev.boot()
    for op in state["session"]:  # replay this power-on session (only calls that succeeded are kept)
        st = dev.install(_unb64(op["image"])) if op["op"] == "install" else dev.confirm()
        if st != 0:
            raise ModelFormatError(f"replaying the device session failed ({st.name}): the device file is inconsistent")
    return dev


def _status_name(dev: Any, status: int) -> str:
    return dev.ffi.string(dev.lib.fg_status_str(int(status))).decode()


def describe(dev: Any) -> list[str]:
    """Slot states and the running model, as printed by the command."""
    from ..update.abslots import STATE_NAMES

    st = dev.state
    active = "base model only" if st["slot"] < 0 else (
        f"slot {st['slot']} (record {st['record_seq']}, security counter {st['security_counter']}, "
        f"{'TRIAL: confirm or reboot' if st['trial'] else 'confirmed'})")
    lines = [f"running: {active}; {st['n_segments']} segment(s), W = {st['total_weight']}",
             f"boot: {st['boot'].name}; highest confirmed security counter {st['security_floor']}; "
             f"last refused: {_status_name(dev, st['last_error'])}"]
    records = dev.records()
    for slot in (0, 1):
        mine = [r for r in records if r["slot"] == slot]
        if not mine:
            lines.append(f"slot {slot}: empty")
            continue
        r = mine[-1]
        tag = " [running]" if slot == st["slot"] else ""
        lines.append(f"slot {slot}: {STATE_NAMES[r['state']]} record {r['seq']}, security counter "
                     f"{r['security_counter']}, {r['n_blobs']} blob(s), {r['image_len']} bytes{tag}")
    return lines


def run(args: argparse.Namespace) -> int:
    from ..core.outputs import write_atomic

    if (args.action == "install") != (args.blob is not None):
        raise ForestgenError("install takes one BLOB; confirm, reboot and status take none")
    state = _load_state(args.flash) if args.flash.exists() else _new_state(args)
    dev = _device(state)
    status = 0
    if args.action == "install":
        from ..core.outputs import read_bounded

        image = read_bounded(args.blob, BLOB_LIMIT, "blob", ModelFormatError)
        status = dev.install(image)
        if status == 0:
            state["session"].append({"op": "install", "image": _b64(image)})
    elif args.action == "confirm":
        status = dev.confirm()
        if status == 0:
            state["session"].append({"op": "confirm"})
    elif args.action == "reboot":
        state["flash_at_boot"], state["session"] = _b64(dev.flash_image()), []
        dev.boot()
    write_atomic(args.flash, (json.dumps(state) + "\n").encode())
    for line in describe(dev):
        print(line)
    if status != 0:
        raise DeviceRefused(f"{_status_name(dev, status)}: the loader refused {args.action}"
                            + (f" {args.blob}" if args.blob else "") + "; the running model is unchanged")
    print(f"{args.action}: {_status_name(dev, status)}")
    return 0
