"""``forestgen keygen --out KEY``: a new Ed25519 key pair for signing update blobs."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "write a new Ed25519 key pair KEY.pem (private, mode 0600) and KEY.pub for signing update blobs"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="KEY", help="writes KEY.pem and KEY.pub")
    p.add_argument("--force", action="store_true", help="overwrite an existing key pair")


def run(args: argparse.Namespace) -> int:
    from ..update.signing import generate_keypair, key_id, load_public_key

    pem, pub = generate_keypair(args.out, force=args.force)
    print(f"private key {pem} (mode 0600: keep it off the device and out of version control)")
    print(f"public key  {pub} (key id {key_id(load_public_key(pub)).hex()}): forestgen export --sign {pem} "
          "puts it in NAME_trust.c")
    return 0
