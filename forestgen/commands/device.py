"""``forestgen device --flash FILE install BLOB | rotate RECORD | confirm | reboot | status | confirm-trial |
reset-latch``: a host device simulator on the real C loader (``firmware_sim/ab`` + ``fg_segment.h``, via cffi).

FILE keeps the simulated device between calls: its "ROM" (the model of an export folder it starts from,
its root Ed25519 key, dev or production loader, flash geometry), its provisioning area (the record of
``forestgen provision``, or none), its OTP floor area if it has one, its flash and its persistent safety
latch (``fg_latch.h``). RAM does not survive a process, so FILE also keeps the flash (OTP, latch) as they
were at the last boot plus the successful calls since, which every call replays on the real loader
before its own action (the loader is deterministic); ``reboot`` starts a new session from the current
flash. FILE is checked before anything runs (schema, types, sizes, geometry): a damaged or edited file
is one line and exit 2.

``confirm-trial --sign KEY.pem`` and ``reset-latch --sign KEY.pem`` are the clinic's signed commands
(``forestgen.update.clinic``): the clinic signs what the device shows (its unit, its base identity, the
trial image's counter and CRC, the latch record), the device verifies. ``forestgen personalise ...
--cycles ... --device FILE`` writes a device whose last walk left a trial.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import json
import zlib
from pathlib import Path
from typing import Any

from ..core import options
from ..core.errors import ForestgenError, ModelFormatError

HELP = ("simulated device on the real C update loader: install BLOB | rotate RECORD | confirm | reboot | status | "
        "confirm-trial | reset-latch, state kept in --flash FILE")
FORMAT = "forestgen-device-sim"
VERSION = 3  # 3: the ROM holds the exported model (a list of segments), the latch region, clinic commands
BLOB_LIMIT = 64 << 20  # an update image never exceeds a slot (at most 64 sectors of 256 KiB)
STATE_LIMIT = 256 << 20  # the flash (base64) plus the session's images
RECORD_SIZE = 32  # FG_AB_RECORD_SIZE: a sector holds whole commit records
MIN_SECTOR = 256  # a record sector holds a key-set record (5 slots), a commit record and one more
ACTIONS = ("install", "rotate", "confirm", "reboot", "status", "confirm-trial", "reset-latch")
MAX_ROM_SEGMENTS = 8  # FG_AB_MAX_SEGS: the exported model the device starts from


def _sector_size(text: str) -> int:
    value = options.int_range(MIN_SECTOR, 1 << 18)(text)
    if value % RECORD_SIZE:
        raise argparse.ArgumentTypeError(f"must be a multiple of {RECORD_SIZE} (whole commit records), got {value}")
    return value


def _otp_bytes(text: str) -> int:
    value = options.int_range(0, 4096)(text)
    if value % 8:
        raise argparse.ArgumentTypeError(f"must be a multiple of 8 (one OTP floor entry each), got {value}")
    return value


class DeviceRefused(ForestgenError):
    """The loader refused an operation; the message starts with its status name (``ERR_ROLLBACK``)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=ACTIONS)
    p.add_argument("blob", nargs="?", type=Path,
                   help="install: a blob (.fgsb) or an image of blobs back to back; rotate: a key-rotation record")
    p.add_argument("--flash", type=Path, required=True, metavar="FILE", help="the device's state file (created if missing)")
    p.add_argument("--base", type=Path, default=None, metavar="DIR",
                   help="export folder of the base model (forestgen export); needed to create FILE")
    p.add_argument("--name", default=None, help="model name in --base (default: the only one)")
    p.add_argument("--pubkey", type=Path, default=None, metavar="KEY.pub",
                   help="root Ed25519 key (default: the one of --base's NAME_trust.c, checked against its manifest)")
    p.add_argument("--provision", type=Path, default=None, metavar="UNIT.fgpr",
                   help="with --base: the unit's provisioning record (forestgen provision); without it the unit "
                        "refuses every update (ERR_DEVICE)")
    p.add_argument("--dev", action="store_true", help="with --base: a -DFG_ALLOW_UNSIGNED_DEV loader (accepts unsigned blobs)")
    p.add_argument("--sign", type=Path, default=None, metavar="KEY.pem",
                   help="confirm-trial, reset-latch: the clinic's signing key (forestgen keygen)")
    p.add_argument("--reviewed", type=Path, default=None, metavar="review.json",
                   help="confirm-trial: the review page's JSON of this very trial (forestgen review --device FILE)")
    p.add_argument("--sector-size", type=_sector_size, default=None,
                   help=f"with --base: flash erase sector bytes ({MIN_SECTOR} .. 256 KiB; default 16384)")
    p.add_argument("--slot-sectors", type=options.int_range(1, 64), default=None,
                   help="with --base: sectors per update slot (1 .. 64; default 8)")
    p.add_argument("--otp-bytes", type=_otp_bytes, default=None,
                   help="with --base: bytes of an OTP floor area (0 .. 4096, 8 per entry; default 0: none)")


def _b64(data: bytes) -> str:
    return base64.b64encode(zlib.compress(data, 6)).decode("ascii")


def _unb64(text: Any, what: str, size: int | None = None, limit: int = STATE_LIMIT) -> bytes:
    """Decoded bytes of a state-file field (ModelFormatError if it is not base64 of zlib data of ``size``)."""
    if not isinstance(text, str):
        raise ModelFormatError(f"device file: {what} must be a base64 string")
    try:
        d = zlib.decompressobj()
        data = d.decompress(base64.b64decode(text.encode("ascii"), validate=True), limit + 1)
    except (binascii.Error, zlib.error, ValueError) as exc:
        raise ModelFormatError(f"device file: {what} is not base64 of zlib data ({exc})") from None
    if len(data) > limit or d.unconsumed_tail:
        raise ModelFormatError(f"device file: {what} is larger than {limit} bytes")
    if size is not None and len(data) != size:
        raise ModelFormatError(f"device file: {what} holds {len(data)} bytes, its geometry says {size}")
    return data


def _segments_state(segments: Any) -> list[dict[str, Any]]:
    import numpy as np

    return [{"nodes": _b64(np.asarray(s.nodes, "<u4").tobytes()), "roots": _b64(np.asarray(s.roots, "<u4").tobytes()),
             "n_trees": int(s.n_trees), "weight": int(s.weight)} for s in segments]


def _abi_state(fp: Any) -> dict[str, Any]:
    return {"n_features": fp.n_features, "input_frac_bits": [int(b) for b in fp.input_frac_bits],
            "leaf_frac_bits": int(fp.leaf_frac_bits), "feature_names": list(fp.feature_names)}


def _geometry_state(g: Any) -> dict[str, int]:
    return {"sector_size": g.sector_size, "prog_unit": g.prog_unit, "slot_sectors": g.slot_sectors, "otp_size": g.otp_size}


def _new_state(args: argparse.Namespace) -> dict[str, Any]:
    from ..codegen.export import export_trust, load_export
    from ..update.abslots import FlashGeometry
    from ..update.provision import load_record
    from ..update.signing import load_public_key

    if args.base is None:
        raise ForestgenError(f"{args.flash} does not exist yet: pass --base DIR (an export folder) to create the device")
    fp = load_export(args.base, args.name)
    key = load_public_key(args.pubkey) if args.pubkey is not None else export_trust(args.base, args.name)
    area = load_record(args.provision).record() if args.provision is not None else b""
    geometry = FlashGeometry(args.sector_size or 16384, 8, args.slot_sectors or 8, otp_size=args.otp_bytes or 0)
    return {
        "format": FORMAT, "version": VERSION, "export": str(args.base), "abi": _abi_state(fp),
        "base": _segments_state(fp.segments[:1]),  # the device's ROM: the export's base; updates arrive as blobs
        "public_key": None if key is None else key.hex(), "dev": bool(args.dev), "provision": _b64(area),
        "geometry": _geometry_state(geometry),
        "flash_at_boot": _b64(b"\xff" * geometry.size), "otp_at_boot": _b64(b"\xff" * geometry.otp_size),
        "latch": _b64(b"\xff" * geometry.latch_size), "session": [],
    }


def save_trial(path: Path, res: dict[str, Any]) -> Path:
    """The device file of a personalisation walk (:func:`forestgen.firmware.replay.replay`'s result): the
    device's ROM (the exported model it started from) and provisioning record, its flash before the walk's
    last install and that install as the session, so the next ``forestgen device`` call sees the trial the
    walk left (or the walk's end state)."""
    from ..core.outputs import write_atomic

    dev = res["c_device"]
    before = res["flash_before_install"]
    session = [{"op": "install", "data": _b64(res["images"][-1])}] if before is not None and res["device"]["trial"] \
        else []
    state = {"format": FORMAT, "version": VERSION, "export": "forestgen personalise", "abi": _abi_state(res["forest"]),
             "base": _segments_state(res["forest"].segments), "public_key": res["public_key"], "dev": False,
             "provision": _b64(res["unit"].record()), "geometry": _geometry_state(dev.geometry),
             "flash_at_boot": _b64(before if session else dev.flash_image()), "otp_at_boot": _b64(dev.otp_image()),
             "latch": _b64(dev.latch_image()), "session": session, "subject": res["subject"],
             "walk": sorted({"/".join((k.split("/")[1][:2], k.split("/")[2])) for k in res["cycles"]})}
    return write_atomic(path, (json.dumps(state) + "\n").encode())


def _field(d: Any, key: str, kind: type | tuple, what: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise ModelFormatError(f"device file: {what} is missing {key!r}")
    v = d[key]
    if not isinstance(v, kind) or (kind is int and isinstance(v, bool)):
        raise ModelFormatError(f"device file: {what}.{key} has the wrong type ({type(v).__name__})")
    return v


def _int(d: Any, key: str, lo: int, hi: int, what: str) -> int:
    v = _field(d, key, int, what)
    if isinstance(v, bool) or not lo <= v <= hi:
        raise ModelFormatError(f"device file: {what}.{key} = {v} is outside {lo}..{hi}")
    return v


def _load_state(path: Path) -> dict[str, Any]:
    """The device file, checked field by field (schema, types, sizes, geometry)."""
    from ..core.outputs import read_bounded
    from ..update.abslots import FlashGeometry

    raw = read_bounded(path, STATE_LIMIT, "device file", ModelFormatError)
    try:
        state = json.loads(raw.decode("utf-8"))
    except ValueError as exc:
        raise ModelFormatError(f"cannot read device file {path}: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("version") != VERSION:
        raise ModelFormatError(f"{path} is not a forestgen device file (format {FORMAT} v{VERSION})")
    g = _field(state, "geometry", dict, "the file")
    geometry = FlashGeometry(sector_size=_int(g, "sector_size", MIN_SECTOR, 1 << 18, "geometry"),
                             prog_unit=_int(g, "prog_unit", 8, 8, "geometry"),
                             slot_sectors=_int(g, "slot_sectors", 1, 64, "geometry"),
                             otp_size=_int(g, "otp_size", 0, 4096, "geometry"))
    if geometry.sector_size % RECORD_SIZE or geometry.otp_size % 8:
        raise ModelFormatError("device file: geometry.sector_size must hold whole records, otp_size whole entries")
    a = _field(state, "abi", dict, "the file")
    n = _int(a, "n_features", 1, 16, "abi")
    bits = _field(a, "input_frac_bits", list, "abi")
    names = _field(a, "feature_names", list, "abi")
    if len(bits) != n or not all(isinstance(b, int) and 0 <= b <= 15 for b in bits) \
            or not all(isinstance(x, str) for x in names) or len(names) not in (0, n):
        raise ModelFormatError("device file: abi.input_frac_bits / feature_names do not fit n_features")
    _int(a, "leaf_frac_bits", 0, 15, "abi")
    rom = _field(state, "base", list, "the file")
    if not 1 <= len(rom) <= MAX_ROM_SEGMENTS:
        raise ModelFormatError(f"device file: base holds {len(rom)} segments, not 1..{MAX_ROM_SEGMENTS}")
    for b in rom:
        n_trees = _int(b, "n_trees", 1, 0xFFFF, "base")
        _int(b, "weight", 1, 0xFFFF, "base")
        nodes, roots = _unb64(b.get("nodes"), "base.nodes"), _unb64(b.get("roots"), "base.roots")
        if not nodes or len(nodes) % 4 or len(roots) != 4 * n_trees:
            raise ModelFormatError("device file: base.nodes / base.roots are not the node words and roots of n_trees trees")
    key = state.get("public_key")
    if key is not None and not (isinstance(key, str) and len(key) == 64 and all(c in "0123456789abcdef" for c in key)):
        raise ModelFormatError("device file: public_key must be 64 hex digits or null")
    _field(state, "dev", bool, "the file")
    _unb64(state.get("provision"), "provision", limit=4096)
    _unb64(state.get("flash_at_boot"), "flash_at_boot", geometry.size)
    _unb64(state.get("otp_at_boot"), "otp_at_boot", geometry.otp_size)
    _unb64(state.get("latch"), "latch", geometry.latch_size)
    session = _field(state, "session", list, "the file")
    for op in session:
        kind = _field(op, "op", str, "a session entry")
        if kind not in ("install", "rotate", "confirm", "confirm-trial", "reset-latch"):
            raise ModelFormatError(f"device file: unknown session operation {kind!r}")
        if kind in ("install", "rotate"):
            _unb64(op.get("data"), f"session {kind}", limit=BLOB_LIMIT)
        elif kind != "confirm":
            sig = _field(op, "signature", str, f"session {kind}")
            if len(sig) != 128 or any(c not in "0123456789abcdef" for c in sig):
                raise ModelFormatError(f"device file: session {kind}.signature must be 128 hex digits")
    return state


def _check_same_rom(args: argparse.Namespace, state: dict[str, Any]) -> None:
    """Options that describe the device's ROM only create it: on an existing FILE they must not differ."""
    g = state["geometry"]
    for opt, value, have in (("--sector-size", args.sector_size, g["sector_size"]),
                             ("--slot-sectors", args.slot_sectors, g["slot_sectors"]),
                             ("--otp-bytes", args.otp_bytes, g["otp_size"])):
        if value is not None and value != have:
            raise ModelFormatError(f"{args.flash} is a device with {opt} {have}: its geometry cannot change "
                                   f"(a new FILE for another device)")
    if args.provision is not None or args.dev or args.pubkey is not None:
        raise ModelFormatError(f"{args.flash} exists: --provision, --pubkey and --dev only create a device")


def _device(state: dict[str, Any]):
    import numpy as np

    from ..fixed.fixedpoint import FixedSegment
    from ..update.abslots import AbDevice, FlashGeometry
    from ..update.blob import BaseAbi, Status

    a = state["abi"]
    abi = BaseAbi(a["n_features"], tuple(a["input_frac_bits"]), a["leaf_frac_bits"], tuple(a["feature_names"]))
    base = [FixedSegment(np.frombuffer(_unb64(b["nodes"], "base.nodes"), "<u4").copy(),
                         np.frombuffer(_unb64(b["roots"], "base.roots"), "<u4").copy(), b["n_trees"], b["weight"], "base")
            for b in state["base"]]
    key = bytes.fromhex(state["public_key"]) if state["public_key"] else None
    geometry = FlashGeometry(**state["geometry"])
    try:
        dev = AbDevice(base, abi, geometry=geometry, public_key=key, dev=state["dev"],
                       provision=_unb64(state["provision"], "provision", limit=4096) or None)
    except (ValueError, OverflowError) as exc:  # a base table the loader structures cannot hold
        raise ModelFormatError(f"device file: the base model does not load ({exc})") from None
    dev.restore_flash(_unb64(state["flash_at_boot"], "flash_at_boot", geometry.size))
    dev.restore_otp(_unb64(state["otp_at_boot"], "otp_at_boot", geometry.otp_size))
    dev.restore_latch(_unb64(state["latch"], "latch", geometry.latch_size))
    st = dev.boot()
    if st != Status.OK:
        raise DeviceRefused(f"{_status_name(dev, st)}: the device does not boot with this file's ROM and geometry")
    for op in state["session"]:  # replay this power-on session (only calls that succeeded are kept)
        if op["op"] == "confirm":
            st = dev.confirm()
        elif op["op"] == "confirm-trial":
            st = dev.clinic_confirm(bytes.fromhex(op["signature"]))
        elif op["op"] == "reset-latch":
            st = dev.clear_latch(bytes.fromhex(op["signature"]))
        else:
            st = (dev.install if op["op"] == "install" else dev.rotate)(_unb64(op["data"], "session", limit=BLOB_LIMIT))
        if st != 0:
            raise ModelFormatError(f"replaying the device session failed ({st.name}): the device file is inconsistent")
    return dev


def _status_name(dev: Any, status: int) -> str:
    return dev.ffi.string(dev.lib.fg_status_str(int(status))).decode()


def describe(dev: Any) -> list[str]:
    """Slot states, the running model, the unit and its keys, the safety latch and a trial's identity, as
    printed by the command."""
    from ..device.plausibility import cause_names
    from ..update.abslots import STATE_NAMES

    st = dev.state
    active = "base model only" if st["slot"] < 0 else (
        f"slot {st['slot']} (record {st['record_seq']}, security counter {st['security_counter']}, "
        f"{'TRIAL: confirm or reboot' if st['trial'] else 'confirmed'})")
    trust = dev.trust
    unit = (f"unit {trust.device_id.hex()}, device class {trust.device_class}" if trust.device_id else
            f"NOT PROVISIONED ({_status_name(dev, dev.provision_status)}): every update is refused")
    lines = [f"running: {active}; {st['n_segments']} segment(s), W = {st['total_weight']}",
             f"boot: {st['boot'].name}; highest confirmed security counter {st['security_floor']}"
             + (f" (OTP floor {st['otp_floor']})" if dev.geometry.otp_size else "")
             + f"; last refused: {_status_name(dev, st['last_error'])}",
             f"{unit}; trusted keys {dev.keyset.describe()}"]
    latch = dev.latch_state
    lines.append("safety latch: " + (
        f"LATCHED ({', '.join(cause_names(latch['cause'])) or 'no cause'}; record {latch['seq']}): the safe model "
        "runs, nothing is fitted or installed until the clinic's reset-latch" if latch["latched"]
        else f"clear (record {latch['seq']})"))
    if st["trial"]:
        counter, crc = dev.trial_image
        lines.append(f"trial image: security counter {counter}, CRC 0x{crc:08x}; device key id "
                     f"{dev.clinic_key_id.hex()}, base {dev.base_id.hex()[:16]}…")
    records = [r for r in dev.records() if r["kind"] == "commit"]
    for slot in (0, 1):
        mine = [r for r in records if r["slot"] == slot]
        if not mine:
            lines.append(f"slot {slot}: empty")
            continue
        r = mine[-1]
        tag = " [running]" if slot == st["slot"] else ""
        if STATE_NAMES[r["state"]] == "ERASED":
            lines.append(f"slot {slot}: erased (record {r['seq']}): no image{tag}")
            continue
        lines.append(f"slot {slot}: {STATE_NAMES[r['state']]} record {r['seq']}, security counter "
                     f"{r['security_counter']}, {r['n_blobs']} blob(s), {r['image_len']} bytes{tag}")
    return lines


def _clinic_command(dev: Any, action: str, key_path: Path | None) -> bytes:
    """The clinic's signature of the command for what the device shows (``forestgen.update.clinic``)."""
    from ..update.clinic import CONFIRM_TRIAL, KINDS, sign_command
    from ..update.signing import load_signing_key

    if key_path is None:
        raise ForestgenError(f"{action} is the clinic's signed command: pass --sign KEY.pem")
    key = load_signing_key(key_path)
    kind = KINDS[action]
    a, b = dev.trial_image if kind == CONFIRM_TRIAL else (dev.latch_state["seq"], dev.latch_state["cause"])
    return sign_command(key, dev.base_id, dev.clinic_key_id, kind, a, b)


def _check_review(dev: Any, path: Path | None) -> None:
    """A device-fitted trial is confirmed only after its review page: the JSON must name this trial."""
    from ..core.outputs import read_bounded

    if path is None:
        raise ForestgenError("confirm-trial needs --reviewed review.json: write the review page of this trial first "
                             "(forestgen review --device FILE --subject S --out DIR)")
    try:
        ident = json.loads(read_bounded(path, 64 << 20, "review", ModelFormatError))["identity"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ModelFormatError(f"{path} is not a review page's JSON (forestgen review): {exc}") from exc
    counter, crc = dev.trial_image
    want = {"device key id": dev.clinic_key_id.hex(), "trial security counter": counter,
            "trial image CRC": f"0x{crc:08x}", "base identity": dev.base_id.hex()}
    wrong = [k for k, v in want.items() if ident.get(k) != v]
    if wrong:
        raise DeviceRefused(f"ERR_STATE: {path} reviews another trial ({', '.join(wrong)} differ): review this one")


def run(args: argparse.Namespace) -> int:
    from ..core.outputs import check_output, read_bounded, write_atomic

    if (args.action in ("install", "rotate")) != (args.blob is not None):
        raise ForestgenError("install and rotate take one file; confirm, reboot, status, confirm-trial and reset-latch "
                             "take none")
    if (args.action in ("confirm-trial", "reset-latch")) != (args.sign is not None):
        raise ForestgenError("--sign KEY.pem goes with confirm-trial and reset-latch (the clinic's signed commands)")
    if args.flash.exists():
        state = _load_state(args.flash)
        _check_same_rom(args, state)
    else:
        state = _new_state(args)
    check_output(args.flash)
    data = read_bounded(args.blob, BLOB_LIMIT, "blob" if args.action == "install" else "key-rotation record",
                        ModelFormatError) if args.blob is not None else b""
    dev = _device(state)
    status = 0
    if args.action in ("install", "rotate"):
        status = dev.install(data) if args.action == "install" else dev.rotate(data)
        if status == 0:
            state["session"].append({"op": args.action, "data": _b64(data)})
    elif args.action == "confirm":
        status = dev.confirm()
        if status == 0:
            state["session"].append({"op": "confirm"})
    elif args.action in ("confirm-trial", "reset-latch"):
        if args.action == "confirm-trial" and dev.state["trial"]:
            _check_review(dev, args.reviewed)
        sig = _clinic_command(dev, args.action, args.sign)
        status = dev.clinic_confirm(sig) if args.action == "confirm-trial" else dev.clear_latch(sig)
        if status == 0:
            state["session"].append({"op": args.action, "signature": sig.hex()})
    elif args.action == "reboot":
        state["flash_at_boot"], state["otp_at_boot"], state["latch"], state["session"] = \
            _b64(dev.flash_image()), _b64(dev.otp_image()), _b64(dev.latch_image()), []
        status = dev.boot()
    if args.action != "reboot" or status == 0:
        write_atomic(args.flash, (json.dumps(state) + "\n").encode())
    for line in describe(dev):
        print(line)
    if status != 0:
        raise DeviceRefused(f"{_status_name(dev, status)}: the loader refused {args.action}"
                            + (f" {args.blob}" if args.blob else "") + "; the running model is unchanged")
    print(f"{args.action}: {_status_name(dev, status)}")
    return 0
