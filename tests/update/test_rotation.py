"""Key rotation and revocation (docs/trust.md): rotation records checked in C and Python alike (every
refusal with its own code), a revoked key's releases and the clinic segments it signed refused, the key
set surviving a power cut at every write, and the OTP floor that erasing the record sectors cannot lower."""

from __future__ import annotations

import struct
import sys
import zlib

import numpy as np
import pytest

from forestgen.core.paths import REPO_DIR
from forestgen.update import blob as fb
from forestgen.update.abslots import AbDevice, BootKind, FlashGeometry, build_image, c_keyset_apply, otp_entries
from forestgen.update.blob import BaseAbi, Status, Trust
from forestgen.update.keyset import ACTIVE, REVOKED, KeySet, rotation_record
from forestgen.update.signing import SigningKey
from forestgen.update.wireformat import ROTATION, ROTATION_SIGNED_BYTES, BlobError

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402

S = Status
K1 = seeds.test_key()
DEVICE = seeds.TEST_DEVICE_ID


@pytest.fixture(scope="module")
def model():
    fp = seeds.random_forest(50, n_features=3, n_updates=1, base_trees=4, update_trees=3)
    return fp, BaseAbi.from_forest(fp)


def release(model, counter: int, key: SigningKey, device: bytes = DEVICE) -> bytes:
    fp, _ = model
    return build_image(list(fb.blob_files(fp, key=key, security_counter=counter << 16, device_id=device,
                                          n_selftest=3).values()))


def device(model, geometry=FlashGeometry(), **kw) -> AbDevice:
    fp, abi = model
    return AbDevice(fp.segments[:1], abi, geometry=geometry, public_key=K1.public_key, provision=seeds.test_unit(), **kw)


def both(trust: Trust, record: bytes) -> tuple[Status, Status]:
    try:
        trust.keys.apply(record, trust.device_id)
        py = S.OK
    except BlobError as exc:
        py = exc.status
    return py, c_keyset_apply(trust, record)[0]


def resign(rec: bytes, signer: SigningKey = K1, new: SigningKey | None = None) -> bytes:
    """The record with both signatures and the CRC made again (the new key's own signature by ``new``)."""
    b = bytearray(rec)
    body = bytes(b[:ROTATION_SIGNED_BYTES])
    b[ROTATION.offset("signer_sig") : ROTATION.offset("signer_sig") + 64] = signer.sign(body)
    if new is not None:
        b[ROTATION.offset("new_sig") : ROTATION.offset("new_sig") + 64] = new.sign(body)
    b[-4:] = zlib.crc32(bytes(b[:-4])).to_bytes(4, "little")
    return bytes(b)


def field(rec: bytes, name: str, value: bytes) -> bytes:
    b = bytearray(rec)
    b[ROTATION.offset(name) : ROTATION.offset(name) + len(value)] = value
    return bytes(b)


def test_rotation_records_get_the_same_code_in_c_and_python():
    k2, k3 = SigningKey.generate(), SigningKey.generate()
    trust = Trust(K1.public_key, bytes(32), device_id=DEVICE)
    good = rotation_record(K1, k2, DEVICE, 1)
    assert both(trust, good) == (S.OK, S.OK)
    py = trust.keys.apply(good, DEVICE)
    st, c = c_keyset_apply(trust, good)
    assert c == py and py.epoch == 1 and py.active == [K1.public_key, k2.public_key]
    revoking = rotation_record(K1, k2, DEVICE, 1, (K1.key_id,))
    after = trust.keys.apply(revoking, DEVICE)
    assert after.states[:2] == (REVOKED, ACTIVE) and c_keyset_apply(trust, revoking)[1] == after
    revoked = Trust(None, bytes(32), device_id=DEVICE, keyset=after)
    full = KeySet(3, (ACTIVE,) * 4, tuple(SigningKey.generate().public_key for _ in range(3)) + (K1.public_key,))
    small_order = (1).to_bytes(32, "little")  # the identity point as the new key
    cases = {
        "truncated": (good[:-1], trust, S.LENGTH),
        "magic": (b"FGRX" + good[4:], trust, S.MAGIC),
        "version": (resign(field(good, "version", (2).to_bytes(2, "little")), new=k2), trust, S.VERSION),
        "size field": (resign(field(good, "size", (200).to_bytes(2, "little")), new=k2), trust, S.LENGTH),
        "CRC": (good[:-1] + bytes([good[-1] ^ 1]), trust, S.CRC),
        "reserved byte": (resign(field(good, "reserved", b"\x01"), new=k2), trust, S.VERSION),
        "four revocations": (resign(field(good, "n_revoke", b"\x04"), new=k2), trust, S.VERSION),
        "a revoke entry past n_revoke": (resign(field(good, "revoke", b"\x01"), new=k2), trust, S.VERSION),
        "signer not in the set": (rotation_record(k3, k2, DEVICE, 1), trust, S.KEY),
        "signer revoked": (rotation_record(K1, k3, DEVICE, 2), revoked, S.REVOKED),
        "signer's signature altered": (field(good, "signer_sig", bytes(8)), trust, S.CRC),
        "signer's signature altered, CRC made again": (resign(field(good, "epoch", (2).to_bytes(4, "little")), k3, k2),
                                                      trust, S.SIGNATURE),
        "a small-order new key": (resign(field(good, "new_key", small_order)), trust, S.KEYSET),
        "the new key did not sign": (resign(good, new=k3), trust, S.SIGNATURE),
        "another unit": (rotation_record(K1, k2, seeds.OTHER_DEVICE_ID, 1), trust, S.DEVICE),
        "an unprovisioned unit": (good, Trust(K1.public_key, bytes(32)), S.DEVICE),
        "epoch not above the set's": (rotation_record(k2, k3, DEVICE, 1), Trust(None, bytes(32), device_id=DEVICE,
                                                                                 keyset=py), S.ROLLBACK),
        "the new key already in the set": (rotation_record(K1, k2, DEVICE, 2), Trust(None, bytes(32), device_id=DEVICE,
                                                                                     keyset=py), S.KEYSET),
        "revoking an unknown key": (rotation_record(K1, k2, DEVICE, 1, (k3.key_id,)), trust, S.KEYSET),
        "revoking a key twice": (rotation_record(K1, k2, DEVICE, 1, (K1.key_id, K1.key_id)), trust, S.KEYSET),
        "no free slot": (rotation_record(K1, k2, DEVICE, 4), Trust(None, bytes(32), device_id=DEVICE, keyset=full),
                         S.KEYSET),
    }
    for name, (rec, t, want) in cases.items():
        assert both(t, rec) == (want, want), name
    # a full set makes room by revoking in the same rotation; the revoked slot is the one taken
    freed = full.apply(rotation_record(K1, k2, DEVICE, 4, (full.keys[0][:8],)), DEVICE)
    assert freed.keys[0] == k2.public_key and freed.states == (ACTIVE,) * 4


def test_a_revoked_key_is_refused_and_its_running_image_falls_back_at_the_next_boot(model):
    k2 = SigningKey.generate()
    dev = device(model)
    assert dev.install(release(model, 1, K1)) == S.OK and dev.confirm() == S.OK
    assert dev.rotate(rotation_record(K1, k2, DEVICE, 1, (K1.key_id,))) == S.OK
    assert dev.keyset.active == [k2.public_key] and dev.state["key_epoch"] == 1
    assert dev.install(release(model, 2, K1)) == S.REVOKED  # the revoked key's next release
    assert dev.state["slot"] == 0  # the running image stays until the next boot ...
    assert dev.boot() == S.OK and dev.state["boot"] == BootKind.FALLBACK and dev.state["last_error"] == S.REVOKED
    assert dev.state["slot"] == -1 and dev.keyset.active == [k2.public_key]  # ... then base, the set kept
    assert dev.install(release(model, 2, k2)) == S.OK and dev.confirm() == S.OK  # re-released under the new key
    assert dev.boot() == S.OK and dev.state["boot"] == BootKind.CONFIRMED
    assert dev.rotate(rotation_record(K1, k2, DEVICE, 2)) == S.REVOKED  # the old key cannot rotate back
    assert dev.rotate(rotation_record(K1, k2, DEVICE, 1, (K1.key_id,))) == S.REVOKED  # nor replay its rotation
    k3 = SigningKey.generate()
    assert dev.rotate(rotation_record(k2, k3, DEVICE, 1)) == S.ROLLBACK  # the epoch only rises
    assert dev.install(release(model, 3, k2)) == S.OK and dev.rotate(rotation_record(k2, k3, DEVICE, 2)) == S.STATE
    keys = [r for r in dev.records() if r["kind"] == "keyset"]
    assert keys[-1]["keyset"] == dev.keyset  # the C encoder and the Python decoder agree


def test_a_carried_clinic_segment_of_a_revoked_key_is_refused(model):
    """A device-sealed blob that carries a clinic segment names its signer (origin_key_id); revoking that
    key refuses it, C and Python."""
    fp, abi = model
    unit = seeds.test_unit()
    x = np.zeros((2, 3), np.int16)
    y = type(fp).from_words(fp.segments[:2], fp.input_frac_bits, fp.leaf_frac_bits).predict_q(x)
    carried = fb.write_segment_blob(fp.segments[1], abi, 1, security_counter=5, base_id=fb.base_identity(fp.segments[:1],
                                    abi), local_key=unit.board_key, tests_x=x, tests_y=y, device_id=DEVICE,
                                    origin_key_id=K1.key_id)
    base_id = fb.base_identity(fp.segments[:1], abi)
    for keys, want in ((KeySet.root(K1.public_key), S.OK),
                       (KeySet(1, (REVOKED, ACTIVE, 0, 0), (K1.public_key, SigningKey.generate().public_key,
                                                            bytes(32), bytes(32))), S.REVOKED),
                       (KeySet.root(seeds.other_key().public_key), S.KEY)):
        trust = Trust(None, base_id, local_key=unit.board_key, device_id=DEVICE, keyset=keys)
        from forestgen.update.abslots import c_validate

        assert fb.check_blob(carried, abi, trust=trust) == want == c_validate(carried, abi, trust=trust)[0]


def _sweep(dev: AbDevice, action, tear: int) -> tuple[int, dict[str, int]]:
    """Cut power at every flash operation of ``action(dev)``; after each reboot the key set is the old or
    the new one (never a mix), the running model and floor unchanged."""
    snapshot, start, old = dev.flash_image(), dev.flash_ops, dev.keyset
    old_state = {k: dev.state[k] for k in ("slot", "security_floor", "security_counter")}
    assert action(dev) == S.OK
    n_ops, new = dev.flash_ops - start, dev.keyset
    seen = {"old": 0, "new": 0}
    for k in range(1, n_ops + 1):
        dev.restore_flash(snapshot)
        dev.boot()
        dev.power_cut_at(k, tear)
        assert action(dev) == S.FLASH and not dev.powered, k
        assert dev.boot() == S.OK
        assert dev.keyset in (old, new), k
        seen["old" if dev.keyset == old else "new"] += 1
        assert {key: dev.state[key] for key in old_state} == old_state, k
    dev.restore_flash(snapshot)
    dev.boot()
    return n_ops, seen


@pytest.mark.parametrize("tear", [0, 4])
def test_the_key_set_survives_a_power_cut_at_every_write(model, tear):
    """Rotations swept at every erase/program operation, across record-sector compactions (256-byte
    sectors: 8 record slots, a key-set record takes 5)."""
    dev = device(model, FlashGeometry(sector_size=256, prog_unit=8, slot_sectors=8))
    assert dev.install(release(model, 1, K1)) == S.OK and dev.confirm() == S.OK
    keys = [K1] + [SigningKey.generate() for _ in range(4)]
    total = 0
    for epoch in range(1, 5):  # each rotation adds the next key and revokes the one before the running one's
        revoke = (keys[epoch - 2].key_id,) if epoch >= 2 else ()
        rec = rotation_record(keys[epoch - 1], keys[epoch], DEVICE, epoch, revoke)
        n_ops, seen = _sweep(dev, lambda d, r=rec: d.rotate(r), tear)
        total += n_ops
        assert seen["old"] > 0 and dev.rotate(rec) == S.OK and dev.boot() == S.OK and dev.state["key_epoch"] == epoch
        assert dev.state["slot"] >= 0 and sorted(dev.keyset.active) == sorted([keys[epoch - 1].public_key,
                                                                                 keys[epoch].public_key])
        # a commit after the rotation (compaction must carry the key set along)
        n_ops, _ = _sweep(dev, lambda d: d.install(release(model, epoch + 1, keys[epoch])), tear)
        assert dev.install(release(model, epoch + 1, keys[epoch])) == S.OK and dev.confirm() == S.OK
        assert dev.boot() == S.OK and dev.state["key_epoch"] == epoch and dev.state["security_counter"] == (epoch + 1) << 16
        total += n_ops
    assert total > 100


def test_the_otp_floor_survives_erased_record_sectors(model):
    geo = FlashGeometry(otp_size=64)  # 8 entries
    dev = device(model, geo)
    for r in (1, 2):
        assert dev.install(release(model, r, K1)) == S.OK and dev.confirm() == S.OK
    assert otp_entries(dev.otp_image()) == [1 << 16, 2 << 16] and dev.state["otp_floor"] == 2 << 16
    old_flash = dev.flash_image()
    erased = bytearray(old_flash)
    erased[: 2 * geo.sector_size] = b"\xff" * (2 * geo.sector_size)  # an attacker erases the record sectors
    dev.restore_flash(bytes(erased))
    assert dev.boot() == S.OK and dev.state["slot"] == -1 and dev.state["security_floor"] == 2 << 16
    assert dev.install(release(model, 1, K1)) == S.ROLLBACK and dev.install(release(model, 2, K1)) == S.ROLLBACK
    # the records of release 1 alone (an old flash image written back): its image runs no more
    only1 = device(model, geo)
    assert only1.install(release(model, 1, K1)) == S.OK and only1.confirm() == S.OK
    dev.restore_flash(only1.flash_image())
    assert dev.boot() == S.OK and dev.state["slot"] == -1 and dev.state["last_error"] == S.ROLLBACK
    assert dev.install(release(model, 3, K1)) == S.OK and dev.confirm() == S.OK
    assert otp_entries(dev.otp_image()) == [1 << 16, 2 << 16, 3 << 16]


def test_local_fits_burn_no_otp_and_a_cut_otp_write_is_caught_up(model):
    fp, abi = model
    dev = device(model, FlashGeometry(otp_size=64))
    assert dev.install(release(model, 1, K1)) == S.OK and dev.confirm() == S.OK
    unit = seeds.test_unit()
    x = np.zeros((1, 3), np.int16)
    y = type(fp).from_words(fp.segments[:2], fp.input_frac_bits, fp.leaf_frac_bits).predict_q(x)
    local = fb.write_segment_blob(fp.segments[1], abi, 1, security_counter=(1 << 16) + 1, device_id=DEVICE,
                                  base_id=fb.base_identity(fp.segments[:1], abi), local_key=unit.board_key, tests_x=x,
                                  tests_y=y)
    assert dev.install(local) == S.OK and dev.confirm() == S.OK
    assert otp_entries(dev.otp_image()) == [1 << 16]  # the unit's own fit: no entry
    # power cut exactly at the OTP entry of release 2's confirm: confirmed in flash, OTP behind
    assert dev.install(release(model, 2, K1)) == S.OK
    ops = dev.flash_ops
    dev.power_cut_at(4 + 1)  # the CONFIRMED record (4 program units of 8 bytes), then the OTP entry
    assert dev.confirm() == S.OK and not dev.powered and dev.flash_ops == ops + 5
    assert dev.boot() == S.OK and dev.state["security_floor"] == 2 << 16 and otp_entries(dev.otp_image()) == [1 << 16]
    assert dev.install(release(model, 3, K1)) == S.OK and dev.confirm() == S.OK
    assert otp_entries(dev.otp_image()) == [1 << 16, 3 << 16]  # the next confirm writes the floor it has now


def test_otp_sweep_every_cut_leaves_the_otp_floor_at_or_below_the_flash_floor(model, tear=0):
    dev = device(model, FlashGeometry(otp_size=64))
    assert dev.install(release(model, 1, K1)) == S.OK and dev.confirm() == S.OK
    snap_flash, snap_otp, start = dev.flash_image(), dev.otp_image(), dev.flash_ops
    image = release(model, 2, K1)
    assert dev.install(image) == S.OK and dev.confirm() == S.OK
    n_ops = dev.flash_ops - start
    outcomes = set()
    for k in range(1, n_ops + 1):
        dev.restore_flash(snap_flash)
        dev.restore_otp(snap_otp)
        dev.boot()
        dev.power_cut_at(k, tear)
        if dev.install(image) == S.OK:
            dev.confirm()
        assert not dev.powered and dev.boot() == S.OK, k
        st = dev.state
        assert st["otp_floor"] <= st["security_floor"] == st["security_counter"] in (1 << 16, 2 << 16), k
        outcomes.add(st["security_counter"] >> 16)
    assert outcomes == {1, 2}  # the last cut (the OTP entry) leaves release 2 confirmed, its entry missing


def test_rotation_and_otp_geometry_limits(model):
    fp, abi = model
    tiny = AbDevice(fp.segments[:1], abi, geometry=FlashGeometry(sector_size=192, slot_sectors=8),
                    public_key=K1.public_key, provision=seeds.test_unit())
    assert tiny.boot() == S.BUDGET  # a record sector must hold a key-set record and two commit records
    assert struct.calcsize(ROTATION.format) == 228
