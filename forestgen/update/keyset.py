"""The keys a device trusts and their rotation (docs/trust.md): the Python mirror of
``fg_keyset_t`` / ``fg_keyset_apply`` (``templates/runtime/fg_segment.h``) and the rotation records
the clinic signs.

A device starts from its root key (the trust header's). A rotation record, signed by an active key
of the set *and* by the key it adds (so the new key's holder took part, as TUF's root rotation asks
of old and new keys), names the unit, raises the key-set epoch, adds one key and revokes up to three
others. Blobs signed by a revoked key are refused with ``REVOKED``.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

from ..core.errors import ExportError
from .signing import SigningKey, key_ok, verify
from .wireformat import KEYSET_MAX, ROTATION, ROTATION_MAX_REVOKE, ROTATION_SIGNED_BYTES, Status, fail

ROTATION_MAGIC = b"FGRR"
ROTATION_VERSION = 1
EMPTY, ACTIVE, REVOKED = 0, 1, 2
DEVICE_ID_SIZE = 16


@dataclass(frozen=True)
class KeySet:
    """``fg_keyset_t``: per slot a state (0 empty, 1 active, 2 revoked) and a key; the epoch."""

    epoch: int = 0
    states: tuple[int, ...] = (EMPTY,) * KEYSET_MAX
    keys: tuple[bytes, ...] = (bytes(32),) * KEYSET_MAX

    @classmethod
    def root(cls, public_key: bytes | None) -> "KeySet":
        """``fg_keyset_root``: the root key in slot 0 when it is a valid key, epoch 0."""
        if public_key is None or not key_ok(bytes(public_key)):
            return cls()
        return cls(0, (ACTIVE,) + (EMPTY,) * (KEYSET_MAX - 1), (bytes(public_key),) + (bytes(32),) * (KEYSET_MAX - 1))

    def slot(self, key_id: bytes) -> int | None:
        return next((k for k in range(KEYSET_MAX) if self.states[k] != EMPTY and self.keys[k][:8] == bytes(key_id)), None)

    def find(self, key_id: bytes) -> bytes:
        """``fg_keyset_find``: the active key named ``key_id``; BlobError REVOKED / KEY otherwise."""
        k = self.slot(key_id)
        if k is None:
            fail(Status.KEY, f"key {bytes(key_id).hex()} is not one the device trusts ({self.describe()})")
        if self.states[k] != ACTIVE:
            fail(Status.REVOKED, f"key {bytes(key_id).hex()} was revoked (key-set epoch {self.epoch})")
        return self.keys[k]

    @property
    def active(self) -> list[bytes]:
        return [k for k, st in zip(self.keys, self.states) if st == ACTIVE]

    def describe(self) -> str:
        parts = [f"{k[:8].hex()} {('active', 'revoked')[st - 1]}" for k, st in zip(self.keys, self.states) if st]
        return f"epoch {self.epoch}: " + (", ".join(parts) or "no key")

    def apply(self, record: bytes, device_id: bytes | None) -> "KeySet":
        """``fg_keyset_apply``: the key set after the rotation record (same checks, same order, same codes)."""
        rec = bytes(record)
        if len(rec) != ROTATION.size:
            fail(Status.LENGTH, f"a rotation record is {ROTATION.size} bytes, got {len(rec)}")
        r = ROTATION.unpack(rec)
        if r["magic"] != ROTATION_MAGIC:
            fail(Status.MAGIC, f"magic is {r['magic']!r}, not {ROTATION_MAGIC!r}: not a key-rotation record")
        if r["version"] != ROTATION_VERSION:
            fail(Status.VERSION, f"rotation record version {r['version']} (this loader reads {ROTATION_VERSION})")
        if r["size"] != ROTATION.size:
            fail(Status.LENGTH, f"rotation record declares {r['size']} bytes")
        if zlib.crc32(rec[: ROTATION.offset("crc")]) != r["crc"]:
            fail(Status.CRC, "CRC-32 mismatch: the rotation record is corrupt")
        n = r["n_revoke"]
        if any(r["reserved"]) or n > ROTATION_MAX_REVOKE or any(r["revoke"][8 * n:]):
            fail(Status.VERSION, "non-zero reserved bytes or revoke entries, or more than "
                                 f"{ROTATION_MAX_REVOKE} keys revoked")
        signer = self.find(r["signer_key_id"])
        signed = rec[:ROTATION_SIGNED_BYTES]
        if not verify(signer, r["signer_sig"], signed):
            fail(Status.SIGNATURE, f"the rotation is not signed by key {r['signer_key_id'].hex()}")
        if not key_ok(r["new_key"]):
            fail(Status.KEYSET, "the new key is not a usable Ed25519 key (non-canonical or of small order)")
        if not verify(r["new_key"], r["new_sig"], signed):
            fail(Status.SIGNATURE, "the rotation is not signed by the key it adds")
        if device_id is None or not any(device_id) or r["device_id"] != bytes(device_id):
            fail(Status.DEVICE, f"the rotation is for unit {r['device_id'].hex()}, this one is "
                                f"{'not provisioned' if not device_id else bytes(device_id).hex()}")
        if r["epoch"] <= self.epoch:
            fail(Status.ROLLBACK, f"key-set epoch {r['epoch']} is not above the device's {self.epoch}")
        if self.slot(r["new_key"][:8]) is not None:
            fail(Status.KEYSET, f"key {r['new_key'][:8].hex()} is already in the set")
        states, keys = list(self.states), list(self.keys)
        for j in range(n):
            kid = r["revoke"][8 * j : 8 * j + 8]
            k = KeySet(self.epoch, tuple(states), tuple(keys)).slot(kid)
            if k is None or states[k] != ACTIVE:
                fail(Status.KEYSET, f"cannot revoke {kid.hex()}: not an active key of the set (or named twice)")
            states[k] = REVOKED
        slot = next((k for k in range(KEYSET_MAX) if states[k] == EMPTY),
                    next((k for k in range(KEYSET_MAX) if states[k] == REVOKED), None))
        if slot is None:
            fail(Status.KEYSET, f"all {KEYSET_MAX} key slots hold active keys: revoke one in the same rotation")
        states[slot], keys[slot] = ACTIVE, r["new_key"]
        return KeySet(r["epoch"], tuple(states), tuple(keys))


def rotation_record(signer: SigningKey, new: SigningKey, device_id: bytes, epoch: int,
                    revoke: tuple[bytes, ...] = ()) -> bytes:
    """A rotation record for unit ``device_id``: key-set epoch ``epoch``, adds ``new``'s public key,
    revokes the keys whose ids are in ``revoke``; signed by ``signer`` (an active key) and by ``new``."""
    if len(bytes(device_id)) != DEVICE_ID_SIZE or not any(device_id):
        raise ExportError(f"a device id is {DEVICE_ID_SIZE} bytes, not all zero (forestgen provision prints it)")
    if not 1 <= int(epoch) <= 0xFFFFFFFF:
        raise ExportError(f"the key-set epoch must be in 1..2^32-1, got {epoch}")
    if len(revoke) > ROTATION_MAX_REVOKE or any(len(bytes(k)) != 8 for k in revoke):
        raise ExportError(f"revoke up to {ROTATION_MAX_REVOKE} keys by their 8-byte ids")
    body = ROTATION.pack(magic=ROTATION_MAGIC, version=ROTATION_VERSION, size=ROTATION.size, epoch=int(epoch),
                         n_revoke=len(revoke), device_id=bytes(device_id), new_key=new.public_key,
                         signer_key_id=signer.key_id, revoke=b"".join(bytes(k) for k in revoke).ljust(24, b"\0"))
    signed = body[:ROTATION_SIGNED_BYTES]
    rec = bytearray(body)
    rec[ROTATION.offset("signer_sig") : ROTATION.offset("signer_sig") + 64] = signer.sign(signed)
    rec[ROTATION.offset("new_sig") : ROTATION.offset("new_sig") + 64] = new.sign(signed)
    rec[-4:] = zlib.crc32(bytes(rec[:-4])).to_bytes(4, "little")
    return bytes(rec)

