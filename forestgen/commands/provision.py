"""``forestgen provision --out UNIT [--device-class N] [--device-id HEX]``: a new unit's provisioning record."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core import options

HELP = ("write a new unit's provisioning record UNIT.fgpr (mode 0600: its device id, device class and secret "
        "board MAC key) for the unit's dedicated flash / OTP area; prints the device id updates must name")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="UNIT", help="writes UNIT.fgpr (never overwrites)")
    p.add_argument("--device-class", type=options.int_range(0, 2**32 - 1), default=0, metavar="N",
                   help="the unit's device class (hardware revision; default 0)")
    p.add_argument("--device-id", default=None, metavar="HEX",
                   help="the unit's 16-byte id as 32 hex digits (default: random)")


def run(args: argparse.Namespace) -> int:
    from ..core.outputs import check_output, check_stem
    from ..update.provision import SUFFIX, Provision, parse_device_id, write_record

    check_stem(args.out)
    device_id = parse_device_id(args.device_id) if args.device_id is not None else None
    check_output(args.out.with_name(args.out.name + SUFFIX))
    unit = Provision.new(args.device_class, device_id)
    path = write_record(args.out, unit)
    print(f"provisioning record {path} (mode 0600: it holds the unit's board key; program it into the unit's "
          "provisioning area, then delete it)")
    print(f"device id {unit.device_id.hex()}, device class {unit.device_class}: forestgen export --blob "
          f"--device-id {unit.device_id.hex()} makes releases for this unit only")
    return 0
