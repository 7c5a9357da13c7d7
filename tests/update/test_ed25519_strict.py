"""Strict Ed25519, the same verdict in C (fg_ed25519_verify: Monocypher + the canonical and small-order
checks) and Python (forestgen.update.signing.verify) on every edge case: the 8 small-order points in every
encoding as A and as R (with S = 0, the forgery a bare cofactored check accepts), non-canonical A, R and S,
the key holder's mixed-order signatures (where OpenSSL's cofactorless check disagrees with Monocypher's);
small-order keys refused at load (--pubkey, the trust header, a rotation's new key) and on a device."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from forestgen.core.errors import ExportError
from forestgen.core.paths import REPO_DIR
from forestgen.update import blob as fb
from forestgen.update import signing
from forestgen.update.abslots import AbDevice, c_ed25519_verify, c_keyset_apply, c_validate
from forestgen.update.blob import BaseAbi, Status, Trust
from forestgen.update.keyset import rotation_record
from forestgen.update.wireformat import ROTATION, ROTATION_SIGNED_BYTES

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402


def openssl(pub: bytes, sig: bytes, msg: bytes) -> bool:
    from cryptography.hazmat.primitives.asymmetric import ed25519

    try:
        ed25519.Ed25519PublicKey.from_public_bytes(pub).verify(sig, msg)
    except Exception:  # noqa: BLE001 - any refusal (InvalidSignature, ValueError)
        return False
    return True


def test_the_eight_small_order_points_in_every_encoding():
    encodings = seeds.small_order_encodings()
    assert len(encodings) == 14 and len({e for _, e in encodings}) == 14
    identity = (1).to_bytes(32, "little")
    points = set()
    for name, enc in encodings:
        assert not signing.key_ok(enc) and not c_keyset_ok(enc), name
        try:
            points.add(signing.point_mul(1, enc))  # the canonical encoding of the point
            assert signing.point_mul(8, enc) == identity, name  # [8]P = 0: of small order
        except ValueError:  # y >= p, or the sign bit on x = 0: not even canonically decodable
            assert not signing.canonical_point(enc), name
    assert len(points) == 8 and all(signing.small_order(p) for p in points)


def c_keyset_ok(enc: bytes) -> bool:
    from forestgen.update.abslots import load_lib

    _, lib = load_lib()
    return bool(lib.fg_ed25519_key_ok(enc))


def test_c_and_python_give_the_same_verdict_on_every_edge_case():
    verdicts = {}
    for case, pub, sig, msg in seeds.ed25519_edge_cases():
        c, py = c_ed25519_verify(pub, sig, msg), signing.verify(pub, sig, msg)
        assert c == py, case
        verdicts[case] = c
    accepted = {case for case, ok in verdicts.items() if ok}
    assert accepted == {"valid signature", "mixed-order R = [r]B + T8 (key holder)",
                        "mixed-order A = [a]B + T8 (key holder)"}
    # the mixed-order ones pass the cofactored equation (Monocypher's) and not OpenSSL's cofactorless one
    for case, pub, sig, msg in seeds.ed25519_edge_cases():
        if case.startswith("mixed-order"):
            assert signing.cofactored_equation(pub, sig, msg) and not openssl(pub, sig, msg), case
    # what a bare check accepts and the strict rules refuse: the identity key with R = identity and S = 0
    identity = (1).to_bytes(32, "little")
    assert openssl(identity, identity + bytes(32), b"anything") and signing.cofactored_equation(identity, identity +
                                                                                                bytes(32), b"anything")


def test_small_order_keys_are_refused_at_load(tmp_path):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    from forestgen.codegen.export import export_forest

    fp = seeds.random_forest(60, n_features=3, n_updates=1)
    for name, enc in seeds.small_order_encodings():
        with pytest.raises(ExportError, match="small order"):
            signing.check_public_key(enc, name)
        with pytest.raises(ExportError, match="small order"):
            export_forest(fp, tmp_path / "e", "m", public_key=enc)
    pem = ed25519.Ed25519PublicKey.from_public_bytes(bytes(32)).public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    (tmp_path / "zero.pub").write_bytes(pem)
    with pytest.raises(ExportError, match="small order"):
        signing.load_public_key(tmp_path / "zero.pub")
    # a rotation adding a small-order key: KEYSET in C and Python, for every encoding
    key, unit = seeds.test_key(), seeds.TEST_DEVICE_ID
    trust = Trust(key.public_key, bytes(32), device_id=unit)
    rec = bytearray(rotation_record(key, signing.SigningKey.generate(), unit, 1))
    for _, enc in seeds.small_order_encodings():
        rec[ROTATION.offset("new_key") : ROTATION.offset("new_key") + 32] = enc
        rec[ROTATION.offset("signer_sig") : ROTATION.offset("signer_sig") + 64] = key.sign(bytes(rec[:ROTATION_SIGNED_BYTES]))
        import zlib

        rec[-4:] = zlib.crc32(bytes(rec[:-4])).to_bytes(4, "little")
        assert c_keyset_apply(trust, bytes(rec))[0] == Status.KEYSET
        with pytest.raises(fb.BlobError, match="KEYSET"):
            trust.keys.apply(bytes(rec), unit)


def test_a_device_trusting_the_all_zero_key_installs_no_small_order_forgery():
    """The issue's forgery: with an all-zero (or any small-order) trusted key, a blob with a small-order R
    and S = 0 (and the all-zero key id, the id of an unsigned blob): refused by the C loader and by
    Python alike, KEY (the set holds no valid key), whichever small-order key the device was given."""
    fp = seeds.random_forest(61, n_features=3, n_updates=1)
    abi = BaseAbi.from_forest(fp)
    unsigned = fb.write_segment_blob(fp.segments[1], abi, 1, security_counter=5, device_id=seeds.TEST_DEVICE_ID,
                                     base_id=fb.base_identity(fp.segments[:1], abi), tests_x=np.zeros((1, 3), np.int16),
                                     tests_y=type(fp).from_words(fp.segments, fp.input_frac_bits,
                                                                 fp.leaf_frac_bits).predict_q(np.zeros((1, 3), np.int16)))
    for _, zero_key in seeds.small_order_encodings():
        forged = bytearray(unsigned[:-4] + bytes(64) + unsigned[-4:])
        forged[fb.HEADER_OFFSETS["sig_kind"]] = fb.SIG_ED25519
        forged[fb.HEADER_OFFSETS["key_id"] : fb.HEADER_OFFSETS["key_id"] + 8] = zero_key[:8]
        forged[8:12] = len(forged).to_bytes(4, "little")
        end = len(forged) - 68
        for r_enc in (zero_key, (1).to_bytes(32, "little")):
            forged[end : end + 64] = r_enc + bytes(32)
            data = fb.reseal(bytes(forged))
            trust = Trust(zero_key, fb.base_identity(fp.segments[:1], abi), device_id=seeds.TEST_DEVICE_ID)
            assert fb.check_blob(data, abi, trust=trust) == Status.KEY == c_validate(data, abi, trust=trust)[0]
            dev = AbDevice(fp.segments[:1], abi, public_key=zero_key, provision=seeds.test_unit())
            assert dev.install(data) == Status.KEY and dev.state["slot"] == -1
