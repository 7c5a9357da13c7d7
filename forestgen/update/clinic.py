"""The clinic's signed commands to a device (``firmware_sim/ab/fg_latch.h``): the reset of the persistent
safety latch and the confirmation of a device-fitted trial that waits for it.

A command is the message :data:`forestgen.update.wireformat.CLINIC_COMMAND` (56 bytes: ``"FGCK" | kind |
base identity (32) | the board's key id (8) | a | b``, little-endian words) signed with the clinic's Ed25519 key; the device checks it with the key it trusts
for blobs. ``a, b`` name what the command acts on: for a reset the latch record's seq and cause, for a
confirmation the trial image's security counter and CRC-32, so a command is refused on another device,
another base, a later latch or another image.
"""

from __future__ import annotations

from ..core.errors import DataError
from .signing import SigningKey, verify
from .wireformat import CLINIC_COMMAND

MAGIC = 0x4B434746  # "FGCK"
RESET_LATCH, CONFIRM_TRIAL = 1, 2  # FG_CLINIC_RESET_LATCH, FG_CLINIC_CONFIRM_TRIAL
KINDS = {"reset-latch": RESET_LATCH, "confirm-trial": CONFIRM_TRIAL}
MESSAGE_SIZE = CLINIC_COMMAND.size


def clinic_message(base_id: bytes, device_key_id: bytes, kind: int, a: int, b: int) -> bytes:
    """``fg_clinic_message``: the bytes the clinic signs."""
    if (len(base_id) != CLINIC_COMMAND.field("base_id").size or len(device_key_id) != CLINIC_COMMAND.field("key_id").size
            or kind not in KINDS.values()):
        raise DataError("a clinic command needs a 32-byte base identity, an 8-byte device key id and a known kind")
    return CLINIC_COMMAND.pack(magic=MAGIC, kind=kind, base_id=bytes(base_id), key_id=bytes(device_key_id),
                               a=int(a) & 0xFFFFFFFF, b=int(b) & 0xFFFFFFFF)


def sign_command(key: SigningKey, base_id: bytes, device_key_id: bytes, kind: int, a: int, b: int) -> bytes:
    """The clinic's 64-byte Ed25519 signature of a command."""
    return key.sign(clinic_message(base_id, device_key_id, kind, a, b))


def verify_command(public_key: bytes, signature: bytes, base_id: bytes, device_key_id: bytes, kind: int, a: int,
                   b: int) -> bool:
    """The host mirror of ``fg_clinic_verify``."""
    return verify(public_key, signature, clinic_message(base_id, device_key_id, kind, a, b))


__all__ = ["clinic_message", "sign_command", "verify_command", "RESET_LATCH", "CONFIRM_TRIAL", "KINDS", "MESSAGE_SIZE"]
