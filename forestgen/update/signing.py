"""Ed25519 keys and signatures of update blobs (RFC 8032, SHA-512), with ``cryptography``.

:func:`generate_keypair` writes ``KEY.pem`` (PKCS#8 private key, mode 0600) and ``KEY.pub``
(SubjectPublicKeyInfo PEM). :func:`verify` is the host mirror of the device check
(``fg_ed25519_verify`` in ``templates/runtime/fg_segment.h``): the same canonical-encoding checks on R
and A, then the RFC 8032 equation. The device's key id of a public key is its first 8 bytes.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..core.errors import ExportError
from ..core.outputs import read_bounded, write_atomic

PUBLIC_KEY_SIZE = 32
SIGNATURE_SIZE = 64
KEY_ID_SIZE = 8
_P = 2**255 - 19
_L = 2**252 + 27742317777372353535851937790883648493


def _crypto():
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise ExportError("signing update blobs needs the 'cryptography' package (pip install cryptography)") from exc
    return ed25519, serialization, InvalidSignature


class SigningKey:
    """An Ed25519 private key (wraps ``cryptography``'s) with its raw 32-byte public key."""

    def __init__(self, private) -> None:  # noqa: ANN001 - a cryptography Ed25519PrivateKey
        _, serialization, _ = _crypto()
        self._private = private
        self.public_key = private.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)

    @classmethod
    def generate(cls) -> "SigningKey":
        ed25519, _, _ = _crypto()
        return cls(ed25519.Ed25519PrivateKey.generate())

    @classmethod
    def from_seed(cls, seed: bytes) -> "SigningKey":
        """Deterministic key from a 32-byte seed (tests, fuzzing: never for a clinic key)."""
        ed25519, _, _ = _crypto()
        return cls(ed25519.Ed25519PrivateKey.from_private_bytes(bytes(seed)))

    @property
    def key_id(self) -> bytes:
        return key_id(self.public_key)

    def sign(self, message: bytes) -> bytes:
        return self._private.sign(bytes(message))

    def private_pem(self) -> bytes:
        _, serialization, _ = _crypto()
        return self._private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption())

    def public_pem(self) -> bytes:
        _, serialization, _ = _crypto()
        return self._private.public_key().public_bytes(serialization.Encoding.PEM,
                                                       serialization.PublicFormat.SubjectPublicKeyInfo)


def key_id(public_key: bytes) -> bytes:
    """The 8 bytes a blob names its key by (the public key's first 8 bytes)."""
    return bytes(public_key[:KEY_ID_SIZE])


def generate_keypair(out: str | os.PathLike, force: bool = False) -> tuple[Path, Path]:
    """Write a new key pair ``OUT.pem`` (private, 0600) and ``OUT.pub``; refuses to overwrite."""
    base = Path(out)
    pem, pub = base.with_name(base.name + ".pem"), base.with_name(base.name + ".pub")
    if not base.parent.is_dir():
        raise ExportError(f"cannot write {pem}: folder {base.parent} does not exist")
    if not force and (pem.exists() or pub.exists()):
        raise ExportError(f"{pem} or {pub} already exists: refusing to overwrite a key (choose another --out)")
    key = SigningKey.generate()
    write_atomic(pem, key.private_pem(), mode=0o600)  # created 0600: never readable by others
    write_atomic(pub, key.public_pem(), mode=0o644)
    return pem, pub


def _read_key_file(path: str | os.PathLike, what: str) -> bytes:
    return read_bounded(path, 1 << 16, what, ExportError)


def load_signing_key(path: str | os.PathLike) -> SigningKey:
    """The Ed25519 private key in a PEM file written by :func:`generate_keypair`."""
    ed25519, serialization, _ = _crypto()
    data = _read_key_file(path, "signing key")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise ExportError(f"{path} is not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise ExportError(f"{path} is not an Ed25519 key (forestgen keygen writes one)")
    return SigningKey(key)


def load_public_key(path: str | os.PathLike) -> bytes:
    """The raw 32-byte Ed25519 public key in a ``.pub`` PEM file (or a ``.pem`` private key)."""
    ed25519, serialization, _ = _crypto()
    data = _read_key_file(path, "public key")
    if b"PRIVATE KEY" in data:
        return load_signing_key(path).public_key
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as exc:
        raise ExportError(f"{path} is not a PEM public key ({exc})") from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise ExportError(f"{path} is not an Ed25519 public key (forestgen keygen writes one)")
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def canonical_point(encoding: bytes) -> bool:
    """Mirror of ``fg__ed25519_canonical``: y < p, and no sign bit on the points with x = 0."""
    v = int.from_bytes(encoding[:32], "little")
    y, sign = v & ((1 << 255) - 1), v >> 255
    return y < _P and not (sign and y in (1, _P - 1))


def verify(public_key: bytes, signature: bytes, message: bytes) -> bool:
    """RFC 8032 Ed25519 verification, with the device's canonical-encoding checks first."""
    ed25519, _, invalid = _crypto()
    if len(public_key) != PUBLIC_KEY_SIZE or len(signature) != SIGNATURE_SIZE:
        return False
    if not canonical_point(signature[:32]) or not canonical_point(public_key):
        return False
    if int.from_bytes(signature[32:], "little") >= _L:
        return False
    try:
        ed25519.Ed25519PublicKey.from_public_bytes(bytes(public_key)).verify(bytes(signature), bytes(message))
    except (invalid, ValueError):
        return False
    return True
