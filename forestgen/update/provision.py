"""Provisioning records (docs/trust.md): the unit's identity and secret, written once into a dedicated
flash / OTP area at manufacturing and read there by the loader (``fg_provision_read`` in
``templates/runtime/fg_segment.h``; this module is its Python mirror and the record's writer).

A record holds the unit's 16-byte device id (every update names it), its device class, and its
32-byte board MAC key (the device-local blobs it seals). The key never enters a firmware image; a unit
without a valid record refuses every update (``DEVICE``) and cannot fit or seal (``PROVISION``).
"""

from __future__ import annotations

import os
import secrets
import zlib
from dataclasses import dataclass
from pathlib import Path

from ..core.errors import ExportError
from ..core.outputs import read_bounded, write_atomic
from .wireformat import PROVISION, BlobError, Status, fail

MAGIC = b"FGPR"
VERSION = 1
DEVICE_ID_SIZE = 16
BOARD_KEY_SIZE = 32
SUFFIX = ".fgpr"


@dataclass(frozen=True)
class Provision:
    """What a provisioning record holds."""

    device_id: bytes
    board_key: bytes
    device_class: int = 0

    def __post_init__(self) -> None:
        if len(self.device_id) != DEVICE_ID_SIZE or not any(self.device_id):
            raise ExportError(f"a device id is {DEVICE_ID_SIZE} bytes, not all zero")
        if len(self.board_key) != BOARD_KEY_SIZE:
            raise ExportError(f"a board key is {BOARD_KEY_SIZE} bytes")
        if not 0 <= int(self.device_class) <= 0xFFFFFFFF:
            raise ExportError(f"a device class is a uint32, got {self.device_class}")

    @classmethod
    def new(cls, device_class: int = 0, device_id: bytes | None = None) -> "Provision":
        """A new unit: a random device id (unless given) and a random board key (``secrets``)."""
        return cls(secrets.token_bytes(DEVICE_ID_SIZE) if device_id is None else bytes(device_id),
                   secrets.token_bytes(BOARD_KEY_SIZE), int(device_class))

    def record(self) -> bytes:
        """The 96-byte record (CRC-32 over its first 92 bytes)."""
        body = PROVISION.pack(magic=MAGIC, version=VERSION, size=PROVISION.size, device_class=int(self.device_class),
                              device_id=self.device_id, board_key=self.board_key)
        return body[:-4] + zlib.crc32(body[:-4]).to_bytes(4, "little")


def read_record(data: bytes) -> Provision:
    """``fg_provision_read``: the record at the start of ``data``; BlobError PROVISION if it is not valid."""
    data = bytes(data)
    if len(data) < PROVISION.size:
        fail(Status.PROVISION, f"a provisioning record is {PROVISION.size} bytes, got {len(data)}")
    r = PROVISION.unpack(data)
    if (r["magic"] != MAGIC or r["version"] != VERSION or r["size"] != PROVISION.size
            or zlib.crc32(data[: PROVISION.offset("crc")]) != r["crc"] or r["flags"] or any(r["reserved"])
            or not any(r["device_id"])):
        fail(Status.PROVISION, "not a valid provisioning record (magic, version, size, CRC, reserved bytes, device id)")
    return Provision(r["device_id"], r["board_key"], r["device_class"])


def load_record(path: str | os.PathLike) -> Provision:
    """The provisioning record in a ``.fgpr`` file (forestgen provision); ExportError if it is not one."""
    data = read_bounded(Path(path), 1 << 12, "provisioning record", ExportError)
    try:
        return read_record(data)
    except BlobError as exc:
        raise ExportError(f"{path}: {exc}") from None


def write_record(out: str | os.PathLike, unit: Provision) -> Path:
    """Write ``OUT.fgpr`` (mode 0600: it holds the board key); refuses to overwrite."""
    base = Path(out)
    path = base.with_name(base.name + SUFFIX)
    if os.path.lexists(path):
        raise ExportError(f"{path} already exists: refusing to overwrite a unit's record (choose another --out)")
    return write_atomic(path, unit.record(), mode=0o600)


def parse_device_id(text: str) -> bytes:
    """A device id from its 32 hex digits (ExportError otherwise)."""
    try:
        value = bytes.fromhex(text)
    except ValueError:
        raise ExportError(f"a device id is 32 hex digits, got {text!r}") from None
    if len(value) != DEVICE_ID_SIZE or not any(value):
        raise ExportError(f"a device id is {DEVICE_ID_SIZE} bytes (32 hex digits), not all zero; got {text!r}")
    return value

