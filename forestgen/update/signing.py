"""Ed25519 keys and signatures of update blobs (RFC 8032, SHA-512).

Keys and signing use ``cryptography``. :func:`generate_keypair` writes ``KEY.pem`` (PKCS#8 private
key, mode 0600) and ``KEY.pub`` (SubjectPublicKeyInfo PEM). :func:`verify` is the host mirror of the
device check (``fg_ed25519_verify`` in ``templates/runtime/fg_segment.h``), rule for rule: canonical
A, R and S, neither A nor R of small order, and the cofactored equation ``[8][S]B = [8]R + [8][h]A``
that Monocypher checks (OpenSSL checks the cofactorless one; the two differ only on signatures with a
small-order component, which only a key holder can make, so :func:`verify` decides those with the
curve arithmetic below, in pure Python). The device's key id of a public key is its first 8 bytes.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from ..core.errors import ExportError
from ..core.outputs import check_output, check_stem, read_bounded, write_atomic

PUBLIC_KEY_SIZE = 32
SIGNATURE_SIZE = 64
KEY_ID_SIZE = 8
_P = 2**255 - 19
_L = GROUP_ORDER = 2**252 + 27742317777372353535851937790883648493  # L, the order of the base point
_D = -121665 * pow(121666, _P - 2, _P) % _P
_SQRT_M1 = pow(2, (_P - 1) // 4, _P)
_B = (15112221349535400772501151409588531511454012693041857206046113283949847762202,
      46316835694926478169428394003475163141307993866256225615783033603165251855960)
# The 8 points of small order (the torsion subgroup), as the y coordinates of their canonical
# encodings without the sign bit: the identity, the point of order 2, y = 0 (order 4, two signs) and
# the four of order 8. fg__ed25519_small_order has the same table.
SMALL_ORDER_Y = (0, 1, _P - 1,
                 0x05FC536D880238B13933C6D305ACDFD5F098EFF289F4C345B027B2C28F95E826,
                 0x7A03AC9277FDC74EC6CC392CFA53202A0F67100D760B3CBA4FD84D3D706A17C7)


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
    base = check_stem(out)
    pem, pub = base.with_name(base.name + ".pem"), base.with_name(base.name + ".pub")
    check_output(pem)
    check_output(pub)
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
    return check_public_key(key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw), str(path))


def canonical_point(encoding: bytes) -> bool:
    """Mirror of ``fg__ed25519_canonical``: y < p, and no sign bit on the points with x = 0."""
    v = int.from_bytes(encoding[:32], "little")
    y, sign = v & ((1 << 255) - 1), v >> 255
    return y < _P and not (sign and y in (1, _P - 1))


def small_order(encoding: bytes) -> bool:
    """Mirror of ``fg__ed25519_small_order`` (on a canonical encoding): one of the 8 torsion points."""
    return int.from_bytes(encoding[:32], "little") & ((1 << 255) - 1) in SMALL_ORDER_Y


def key_ok(public_key: bytes) -> bool:
    """Mirror of ``fg_ed25519_key_ok``: 32 bytes, canonical, not of small order (the identity included)."""
    return len(public_key) == PUBLIC_KEY_SIZE and canonical_point(public_key) and not small_order(public_key)


def check_public_key(public_key: bytes, what: str) -> bytes:
    """``public_key`` if the device would trust it (:func:`key_ok`), else ExportError naming ``what``."""
    if not key_ok(bytes(public_key)):
        raise ExportError(f"{what}: not a usable Ed25519 key (non-canonical, or of small order such as the "
                          "identity: the device refuses it)")
    return bytes(public_key)


# Twisted Edwards arithmetic in extended coordinates (X, Y, Z, T), x = X/Z, y = Y/Z, x y = T/Z.
def _add(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    x1, y1, z1, t1 = a
    x2, y2, z2, t2 = b
    aa, bb = (y1 - x1) * (y2 - x2) % _P, (y1 + x1) * (y2 + x2) % _P
    cc, dd = 2 * t1 * t2 * _D % _P, 2 * z1 * z2 % _P
    e, f, g, h = bb - aa, dd - cc, dd + cc, bb + aa
    return e * f % _P, g * h % _P, f * g % _P, e * h % _P


def _mul(k: int, p: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
    q = (0, 1, 1, 0)
    while k:
        if k & 1:
            q = _add(q, p)
        p, k = _add(p, p), k >> 1
    return q


def _decode(encoding: bytes) -> tuple[int, int, int, int] | None:
    """The point of a 32-byte encoding (RFC 8032 5.1.3; any y < p), or None off the curve."""
    v = int.from_bytes(encoding, "little")
    y, sign = v & ((1 << 255) - 1), v >> 255
    if y >= _P:
        return None
    x2 = (y * y - 1) * pow(_D * y * y + 1, _P - 2, _P) % _P
    x = pow(x2, (_P + 3) // 8, _P)
    if (x * x - x2) % _P:
        x = x * _SQRT_M1 % _P
    if (x * x - x2) % _P or (x == 0 and sign):
        return None
    if x & 1 != sign:
        x = _P - x
    return x, y, 1, x * y % _P


def _is_identity(p: tuple[int, int, int, int]) -> bool:
    x, y, z, _ = p
    return x % _P == 0 and (y - z) % _P == 0


def point_mul(k: int, encoding: bytes) -> bytes:
    """Encoding of [k]P for the point P encoded by ``encoding`` (tests: building edge cases)."""
    p = _decode(bytes(encoding))
    if p is None:
        raise ValueError("not a curve point")
    x, y, z, _ = _mul(k, p)
    zi = pow(z, _P - 2, _P)
    x, y = x * zi % _P, y * zi % _P
    return (y | ((x & 1) << 255)).to_bytes(32, "little")


def point_add(a: bytes, b: bytes) -> bytes:
    """Encoding of P + Q for the points encoded by ``a`` and ``b`` (tests: building edge cases)."""
    p, q = _decode(bytes(a)), _decode(bytes(b))
    if p is None or q is None:
        raise ValueError("not a curve point")
    x, y, z, _ = _add(p, q)
    zi = pow(z, _P - 2, _P)
    x, y = x * zi % _P, y * zi % _P
    return (y | ((x & 1) << 255)).to_bytes(32, "little")


def base_point_mul(k: int) -> bytes:
    """Encoding of [k]B (B the Ed25519 base point)."""
    return point_mul(k, (_B[1] | ((_B[0] & 1) << 255)).to_bytes(32, "little"))


def cofactored_equation(public_key: bytes, signature: bytes, message: bytes) -> bool:
    """``[8]([S]B - [h]A - R) == 0`` with h = SHA-512(R || A || M) mod L: Monocypher's
    ``crypto_eddsa_check_equation`` (S < L and both points on the curve, else False)."""
    s = int.from_bytes(signature[32:], "little")
    a, r = _decode(bytes(public_key)), _decode(bytes(signature[:32]))
    if s >= _L or a is None or r is None:
        return False
    h = int.from_bytes(hashlib.sha512(bytes(signature[:32]) + bytes(public_key) + bytes(message)).digest(), "little") % _L
    neg = lambda p: ((-p[0]) % _P, p[1], p[2], (-p[3]) % _P)  # noqa: E731
    d = _add(_add(_mul(s, (_B[0], _B[1], 1, _B[0] * _B[1] % _P)), neg(_mul(h, a))), neg(r))
    return _is_identity(_mul(8, d))


def verify(public_key: bytes, signature: bytes, message: bytes) -> bool:
    """Strict Ed25519 verification, the device's rule (``fg_ed25519_verify``): A and R canonical and not
    of small order, S < L, the cofactored equation. OpenSSL's (cofactorless) acceptance implies it and
    is the fast path; a signature OpenSSL refuses is decided by :func:`cofactored_equation`."""
    ed25519, _, invalid = _crypto()
    if len(public_key) != PUBLIC_KEY_SIZE or len(signature) != SIGNATURE_SIZE:
        return False
    if not key_ok(signature[:32]) or not key_ok(public_key):
        return False
    if int.from_bytes(signature[32:], "little") >= _L:
        return False
    try:
        ed25519.Ed25519PublicKey.from_public_bytes(bytes(public_key)).verify(bytes(signature), bytes(message))
    except (invalid, ValueError):
        return cofactored_equation(public_key, signature, message)
    return True
