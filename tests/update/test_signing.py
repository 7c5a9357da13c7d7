"""Ed25519 of update blobs: fg_sha512.h == hashlib, the device's verification (fg_sha512 +
Monocypher) on RFC 8032 vectors and thousands of cryptography-made signatures (valid ones pass,
any single flipped bit fails, in C and in Python), canonical encodings, and forestgen keygen."""

from __future__ import annotations

import hashlib
import stat
import sys

import numpy as np
import pytest

from forestgen.cli import main
from forestgen.core.errors import ExportError
from forestgen.core.paths import REPO_DIR
from forestgen.update import signing
from forestgen.update.abslots import c_ed25519_verify, c_sha512

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402

# RFC 8032 section 7.1, TEST 1-3: (secret seed, public key, message, signature)
RFC8032 = [
    ("9d61b19deffd5a60ba844af492ec2cc44449c5697b326919703bac031cae7f60",
     "d75a980182b10ab7d54bfed3c964073a0ee172f3daa62325af021a68f707511a", "",
     "e5564300c360ac729086e2cc806e828a84877f1eb8e5d974d873e065224901555fb8821590a33bacc61e39701cf9b46bd25bf5f0595bbe24655141438e7a100b"),
    ("4ccd089b28ff96da9db6c346ec114e0f5b8a319f35aba624da8cf6ed4fb8a6fb",
     "3d4017c3e843895a92b70aa74d1b7ebc9c982ccf2ec4968cc0cd55f12af4660c", "72",
     "92a009a9f0d4cab8720e820b5f642540a2b27b5416503f8fb3762223ebdb69da085ac1e43e15996e458f3613d0f11d8c387b2eaeb4302aeeb00d291612bb0c00"),
    ("c5aa8df43f9f837bedb7442f31dcb7b166d38535076f094b85ce3a2e0b4458f7",
     "fc51cd8e6218a1a38da47ed00230f0580816ed13ba3303ac5deb911548908025", "af82",
     "6291d657deec24024827e69c3abe01a30ce548a284743a445e3680d7db5ac3ac18ff9b538d16f290ae67f760984dc6594a7c15e9716ed28dc027beceea1ec40a"),
]


def test_c_sha512_matches_hashlib_on_every_length_to_300_and_random_ones():
    rng = np.random.default_rng(0)
    lengths = list(range(301)) + [int(n) for n in rng.integers(301, 5000, 20)] + [65536 + 3]
    for n in lengths:
        msg = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert c_sha512(msg) == hashlib.sha512(msg).digest(), n


@pytest.mark.parametrize("secret, public, message, signature", RFC8032)
def test_rfc8032_vectors_verify_in_c_and_python(secret, public, message, signature):
    pk, msg, sig = bytes.fromhex(public), bytes.fromhex(message), bytes.fromhex(signature)
    assert signing.SigningKey.from_seed(bytes.fromhex(secret)).sign(msg) == sig
    assert c_ed25519_verify(pk, sig, msg) and signing.verify(pk, sig, msg)
    bad = bytes([sig[0] ^ 1]) + sig[1:]
    assert not c_ed25519_verify(pk, bad, msg) and not signing.verify(pk, bad, msg)


def test_thousands_of_signatures_valid_pass_and_any_flipped_bit_fails():
    rng = np.random.default_rng(1)
    keys = [signing.SigningKey.from_seed(rng.integers(0, 256, 32, dtype=np.uint8).tobytes()) for _ in range(8)]
    for i in range(1200):
        key = keys[i % len(keys)]
        msg = rng.integers(0, 256, int(rng.integers(0, 400)), dtype=np.uint8).tobytes()
        sig = key.sign(msg)
        assert c_ed25519_verify(key.public_key, sig, msg), i
        where = int(rng.integers(3 if msg else 2))  # flip one bit of the signature, key or message
        parts = [bytearray(sig), bytearray(key.public_key), bytearray(msg)]
        bit = int(rng.integers(8 * len(parts[where])))
        parts[where][bit // 8] ^= 1 << (bit % 8)
        s, p, m = (bytes(x) for x in parts)
        assert not c_ed25519_verify(p, s, m), (i, where, bit)
        if i % 10 == 0:
            assert signing.verify(key.public_key, sig, msg) and not signing.verify(p, s, m)


def test_every_bit_of_one_signature_and_key_matters():
    key = seeds.test_key()
    msg = b"forestgen update blob"
    sig = key.sign(msg)
    for bit in range(512):
        bad = bytearray(sig)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not c_ed25519_verify(key.public_key, bytes(bad), msg), bit
    for bit in range(256):
        bad = bytearray(key.public_key)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not c_ed25519_verify(bytes(bad), sig, msg), bit


def test_s_at_or_above_l_and_non_canonical_points_are_refused():
    key = seeds.test_key()
    msg = b"m"
    sig = key.sign(msg)
    s = int.from_bytes(sig[32:], "little")
    malleable = sig[:32] + (s + signing._L).to_bytes(32, "little")  # same point equation, S >= L
    assert not c_ed25519_verify(key.public_key, malleable, msg) and not signing.verify(key.public_key, malleable, msg)
    p = 2**255 - 19
    for y, sign_bit in ((p, 0), (p + 1, 0), (2**255 - 1, 0), (1, 1), (p - 1, 1)):
        enc = (y | (sign_bit << 255)).to_bytes(32, "little")
        assert not signing.canonical_point(enc)
        assert not c_ed25519_verify(key.public_key, enc + sig[32:], msg)
        assert not c_ed25519_verify(enc, sig, msg)
    assert signing.canonical_point((1).to_bytes(32, "little")) and signing.canonical_point(key.public_key)


def test_non_canonical_encodings_that_monocypher_would_accept_are_refused():
    """With A = the identity point, (R, S) = (B, 1) and (identity, 0) satisfy the equation for any
    message; Monocypher alone accepts them, also with y = p + 1 (the same point). The strict rules
    refuse them all: the identity is of small order, y = p + 1 is not canonical."""
    p = 2**255 - 19
    identity, identity_nc = (1).to_bytes(32, "little"), (p + 1).to_bytes(32, "little")
    base_point = bytes.fromhex("5866666666666666666666666666666666666666666666666666666666666666")
    one, zero = (1).to_bytes(32, "little"), bytes(32)
    for msg in (b"", b"any message"):
        assert signing.cofactored_equation(identity, base_point + one, msg)  # the bare equation holds
        for pub, sig in ((identity, base_point + one), (identity, identity + zero), (identity_nc, base_point + one),
                         (identity, identity_nc + zero)):
            assert not c_ed25519_verify(pub, sig, msg) and not signing.verify(pub, sig, msg)


def test_keygen_writes_a_0600_private_key_and_a_public_key(tmp_path, capsys):
    assert main(["keygen", "--out", str(tmp_path / "clinic")]) == 0
    pem, pub = tmp_path / "clinic.pem", tmp_path / "clinic.pub"
    assert stat.S_IMODE(pem.stat().st_mode) == 0o600 and b"PRIVATE KEY" in pem.read_bytes()
    key = signing.load_signing_key(pem)
    assert signing.load_public_key(pub) == key.public_key == signing.load_public_key(pem)
    assert key.key_id.hex() in capsys.readouterr().out
    before = pem.read_bytes()
    assert main(["keygen", "--out", str(tmp_path / "clinic")]) == 2  # never overwrites a key
    assert "refusing to overwrite" in capsys.readouterr().err and pem.read_bytes() == before
    (tmp_path / "junk.pem").write_text("not a key")
    with pytest.raises(ExportError, match="not an unencrypted PEM"):
        signing.load_signing_key(tmp_path / "junk.pem")
    with pytest.raises(ExportError, match="cannot read"):
        signing.load_public_key(tmp_path / "missing.pub")
