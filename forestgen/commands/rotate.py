"""``forestgen rotate --sign CURRENT.pem --new NEW.pem --device-id HEX --epoch N [--revoke KEYID ...] --out REC``:
a signed key-rotation record for one unit."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core import options

HELP = ("write a key-rotation record (signed by an active key of the unit and by the new key): the unit then "
        "trusts NEW and no longer trusts the revoked keys (forestgen device ... rotate REC)")


def _key_id(text: str) -> bytes:
    try:
        value = bytes.fromhex(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a key id is 16 hex digits, got {text!r}") from None
    if len(value) != 8:
        raise argparse.ArgumentTypeError(f"a key id is 16 hex digits, got {text!r}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sign", type=Path, required=True, metavar="CURRENT.pem", help="an active key of the unit")
    p.add_argument("--new", type=Path, required=True, metavar="NEW.pem",
                   help="the key to add (its private key: it signs the record too)")
    p.add_argument("--device-id", required=True, metavar="HEX", help="the unit (32 hex digits)")
    p.add_argument("--epoch", type=options.int_range(1, 2**32 - 1), required=True, metavar="N",
                   help="the unit's key-set epoch after the rotation (above its current one)")
    p.add_argument("--revoke", type=_key_id, nargs="*", default=[], metavar="KEYID",
                   help="ids of keys to revoke (up to 3; forestgen keygen prints a key's id)")
    p.add_argument("--out", type=Path, required=True, metavar="REC", help="the record file to write")


def run(args: argparse.Namespace) -> int:
    from ..core.errors import ExportError
    from ..core.outputs import check_output, write_atomic
    from ..update.keyset import rotation_record
    from ..update.provision import parse_device_id
    from ..update.signing import load_signing_key

    device_id = parse_device_id(args.device_id)
    if len(args.revoke) > 3:
        raise ExportError(f"a rotation revokes up to 3 keys, got {len(args.revoke)}")
    check_output(args.out)
    signer, new = load_signing_key(args.sign), load_signing_key(args.new)
    if signer.key_id == new.key_id:
        raise ExportError("--new is the signing key itself: a rotation adds another key")
    write_atomic(args.out, rotation_record(signer, new, device_id, args.epoch, tuple(args.revoke)))
    revoked = ", ".join(k.hex() for k in args.revoke) or "none"
    print(f"rotation record {args.out}: unit {device_id.hex()}, epoch {args.epoch}, adds key {new.key_id.hex()}, "
          f"revokes {revoked}; signed by {signer.key_id.hex()} and {new.key_id.hex()}")
    return 0
