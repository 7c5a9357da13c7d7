"""A/B activation over a simulated flash, with signed blobs: bit-exact after activation, rollback of
unconfirmed trials, the last good model on any failure, anti-rollback of the security counter across
reboots, and a power cut at every erase/program step (never leaving the counter ahead of the model)."""

from __future__ import annotations

import struct
import sys

import numpy as np
import pytest

from forestgen.core.errors import VerificationError
from forestgen.core.paths import REPO_DIR
from forestgen.update import blob as fb
from forestgen.update.abslots import AbDevice, BootKind, FlashGeometry, build_image
from forestgen.update.blob import BaseAbi, Status

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402

S = Status


KEY = seeds.test_key()


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """Base + 2 weighted updates; images 'u1' (update 1, counter 1) and 'u12' (updates 1 and 2,
    counter 2), signed with the test key; ``image(name, counter)`` makes them with any counter."""
    fp = seeds.random_forest(21, n_features=4, n_updates=2, base_trees=5, update_trees=3, weights=(2, 3))
    folder = tmp_path_factory.mktemp("blobs")
    cache: dict = {}

    def image(name: str, counter: int, key=KEY, device=seeds.TEST_DEVICE_ID) -> bytes:
        """'u1': update 1 alone (a release of one blob); 'u12': updates 1 and 2 (a release of two)."""
        if (name, counter, key, device) not in cache:
            forest = fp if name == "u12" else type(fp).from_words(fp.segments[:2], fp.input_frac_bits, fp.leaf_frac_bits)
            blobs = fb.blob_files(forest, n_selftest=6, key=key, security_counter=counter, device_id=device).values()
            cache[(name, counter, key, device)] = build_image(list(blobs))
        return cache[(name, counter, key, device)]

    rng = np.random.default_rng(0)
    X = np.vstack([fb.selftest_inputs(fp.segments, 4, 200, seed=1), rng.integers(-32768, 32768, (100, 4))])
    X = X.astype(np.int16)
    prefix = [type(fp).from_words(fp.segments[:k], fp.input_frac_bits, fp.leaf_frac_bits) for k in (1, 2, 3)]
    return {"fp": fp, "abi": BaseAbi.from_forest(fp), "u1": image("u1", 1), "u12": image("u12", 2), "image": image,
            "X": X, "y": {"base": prefix[0].predict_q(X), "u1": prefix[1].predict_q(X), "u12": prefix[2].predict_q(X)}}


def device(model, geometry=FlashGeometry(), **kw) -> AbDevice:
    kw.setdefault("provision", seeds.test_unit())
    return AbDevice(model["fp"].segments[:1], model["abi"], geometry=geometry, public_key=KEY.public_key, **kw)


def runs(dev: AbDevice, model, name: str, rows: int = 300) -> bool:
    return bool(np.array_equal(dev.predict(model["X"][:rows]), model["y"][name][:rows]))


def test_fresh_device_runs_the_base_model(model):
    dev = device(model)
    assert dev.state["boot"] == BootKind.BASE and dev.state["slot"] == -1 and runs(dev, model, "base")


def test_install_confirm_reboot_is_bit_exact_with_predict_q(model):
    dev = device(model)
    assert dev.install(model["u1"]) == S.OK and dev.state["trial"] == 1 and runs(dev, model, "u1")
    assert dev.confirm() == S.OK
    ops = dev.flash_ops
    assert dev.boot() == S.OK and dev.flash_ops == ops  # boot never writes flash
    assert dev.state["boot"] == BootKind.CONFIRMED and dev.state["slot"] == 0 and runs(dev, model, "u1")
    assert dev.install(model["u12"]) == S.OK and dev.confirm() == S.OK and dev.boot() == S.OK
    st = dev.state
    assert st["slot"] == 1 and st["n_segments"] == 3 and st["total_weight"] == model["fp"].total_weight
    assert runs(dev, model, "u12", rows=len(model["X"]))  # all 300 rows, bit for bit


def test_unconfirmed_trial_is_rolled_back_at_boot(model):
    dev = device(model)
    assert dev.install(model["u1"]) == S.OK and dev.confirm() == S.OK
    assert dev.install(model["u12"]) == S.OK and runs(dev, model, "u12")
    assert dev.install(model["u1"]) == S.STATE  # no second install over a running trial
    dev.boot()
    assert dev.state["boot"] == BootKind.ROLLBACK and dev.state["slot"] == 0 and runs(dev, model, "u1")
    assert dev.confirm() == S.STATE
    assert dev.install(model["u12"]) == S.OK and dev.confirm() == S.OK  # the rolled-back slot is reused
    dev.boot()
    assert dev.state["boot"] == BootKind.CONFIRMED and runs(dev, model, "u12")


def _with_expected_y(image: bytes, delta: int) -> bytes:
    """Change the first self-test output of the last blob (and reseal it)."""
    blobs = fb.split_image(image)
    last = bytearray(blobs[-1])
    h = fb.read_header(bytes(last))
    off = fb.HEADER_SIZE + h["payload_len"] + ((2 * h["n_tests"] * h["n_features"] + 3) & ~3)
    struct.pack_into("<i", last, off, struct.unpack_from("<i", last, off)[0] + delta)
    return build_image(blobs[:-1] + [fb.reseal(bytes(last), KEY)])


def test_any_failed_install_keeps_the_last_good_model(model):
    dev = device(model)
    assert dev.install(model["u1"]) == S.OK and dev.confirm() == S.OK
    b1, b2 = fb.split_image(model["u12"])
    other_abi = seeds.random_forest(21, n_features=4, n_updates=2, base_trees=5, update_trees=3, weights=(2, 3))
    bad = {
        "self-test output off by one": (_with_expected_y(model["u12"], 1), S.SELFTEST),
        "corrupt byte": (model["u12"][:100] + bytes([model["u12"][100] ^ 4]) + model["u12"][101:], S.CRC),
        "truncated image": (model["u12"][:-8], S.LENGTH),
        "segments out of order": (build_image([b2, b1]), S.RELEASE),
        "same segment twice": (build_image([b1, b1]), S.RELEASE),
        "a prefix of the release": (build_image([b1]), S.RELEASE),
        "another unit's release": (model["image"]("u12", 3, device=seeds.OTHER_DEVICE_ID), S.DEVICE),
        "too large for a slot": (model["u12"] * 40, S.BUDGET),
        "empty": (b"", S.BUDGET),
        "other ABI": (fb.write_segment_blob(other_abi.segments[1], BaseAbi(4, (7,) * 4, 10), 1, security_counter=5,
                                            base_id=dev.base_id, key=KEY, tests_x=np.zeros((1, 4)), tests_y=[0],
                                            device_id=seeds.TEST_DEVICE_ID),
                      S.ABI),
        "older counter (replay of u1)": (model["u1"], S.ROLLBACK),
        "signed by another key": (model["image"]("u12", 3, seeds.other_key()), S.KEY),
        "unsigned": (build_image([fb.write_segment_blob(other_abi.segments[1], model["abi"], 1, security_counter=5,
                                                        base_id=dev.base_id, device_id=seeds.TEST_DEVICE_ID)]),
                     S.UNSIGNED),
    }
    for name, (image, want) in bad.items():
        assert dev.install(image) == want, name
        assert dev.state["last_error"] == want and dev.state["trial"] == 0 and runs(dev, model, "u1", 50), name
    dev.boot()
    assert dev.state["boot"] == BootKind.CONFIRMED and dev.state["slot"] == 0 and runs(dev, model, "u1")


def test_corrupted_active_slot_falls_back_to_an_older_good_image(model):
    dev = device(model)
    for image in ("u1", "u12"):
        assert dev.install(model[image]) == S.OK and dev.confirm() == S.OK
    flash = bytearray(dev.flash_image())
    slot1 = (2 + 8) * 1024
    flash[slot1 + 70] ^= 1  # bit rot in the active image (slot 1)
    dev.restore_flash(bytes(flash))
    dev.boot()  # slot 0 still holds u1 under an older CONFIRMED record
    assert dev.state["boot"] == BootKind.FALLBACK and dev.state["last_error"] == S.CRC
    assert dev.state["slot"] == 0 and runs(dev, model, "u1")
    assert dev.state["security_floor"] == 2 and dev.install(model["u12"]) == S.ROLLBACK  # u12 stays confirmed once


def _power_cut_sweep(dev: AbDevice, model, old: str, new: str, tear: int, counter: int | None = None,
                     staged: bool = False) -> dict[str, int]:
    """Cut power at every flash operation of install(new)+confirm (``staged``: streamed through
    fg_ab_stage_*); check every reboot: the old model runs and the confirmed security counter is still
    the old model's."""
    snapshot, start = dev.flash_image(), dev.flash_ops
    old_boot, old_counter = dev.state["boot"], dev.state["security_counter"]
    new_image = model[new] if counter is None else model["image"](new, counter)
    new_counter = fb.read_header(new_image)["security_counter"]
    assert new_counter > old_counter == dev.state["security_floor"]
    install = dev.stage if staged else dev.install
    assert install(new_image) == S.OK
    confirm_start = dev.flash_ops
    assert dev.confirm() == S.OK
    n_ops, n_install = dev.flash_ops - start, confirm_start - start
    outcomes = {"old": 0, "rollback": 0, "new": 0}
    for k in range(1, n_ops + 1):
        dev.restore_flash(snapshot)
        dev.boot()
        dev.power_cut_at(k, tear)
        st = (dev.stage if staged else dev.install)(new_image)
        if st == S.OK:
            st = dev.confirm()
        assert st == S.FLASH and not dev.powered, k
        assert dev.boot() == S.OK
        # the counter never runs ahead of the active model (an older update cannot be locked out early)
        assert dev.state["security_floor"] == dev.state["security_counter"] == old_counter, k
        if k <= n_install:  # cut before the TEST record was complete: the old image, as before
            assert dev.state["boot"] == old_boot and runs(dev, model, old, 40), k
            outcomes["old"] += 1
        else:  # TEST written, CONFIRMED torn or missing: rolled back to the old image
            assert dev.state["boot"] == BootKind.ROLLBACK and runs(dev, model, old, 40), k
            outcomes["rollback"] += 1
    dev.restore_flash(snapshot)
    dev.boot()
    assert install(new_image) == S.OK and dev.confirm() == S.OK and dev.boot() == S.OK  # power stays on
    assert runs(dev, model, new, 40) and dev.state["security_floor"] == dev.state["security_counter"] == new_counter
    outcomes["new"] += 1
    outcomes["ops"] = n_ops
    return outcomes


def test_no_erase_in_a_bank_the_tick_reads(model):
    """The board's bank descriptor (docs/personalise.md "Flash stalls"): an erase stalls every read of
    its bank, so the loader refuses (FG_ERR_BANK, nothing erased, the running model unchanged) to erase
    a sector of the active image's bank or of a bank the tick reads; slots in two banks alternate."""
    g = FlashGeometry()  # [record 0][record 1][slot 0][slot 1], 1 KiB sectors, 8 per slot
    two = device(model, FlashGeometry(bank_size=(2 + g.slot_sectors) * g.sector_size))  # bank 1 = slot 1
    for name in ("u1", "u12"):
        assert two.install(model[name]) == S.OK and two.confirm() == S.OK and runs(two, model, name, 50)
    assert two.state["slot"] == 1 and two.stage(model["image"]("u1", 3)) == S.OK  # slot 0, bank 0: allowed
    one = device(model, FlashGeometry(bank_size=g.size))  # one bank: the slots share it
    assert one.install(model["u1"]) == S.OK and one.confirm() == S.OK  # base only: nothing in flash is read
    ops, flash = one.flash_ops, one.flash_image()
    assert one.install(model["u12"]) == S.BANK and one.stage(model["u12"]) == S.BANK
    assert one.flash_ops == ops and one.flash_image() == flash and runs(one, model, "u1", 50)
    code = device(model, FlashGeometry(bank_size=g.size, tick_banks=1))  # the tick's code is in that bank
    assert code.install(model["u1"]) == S.BANK and code.stage(model["u1"]) == S.BANK and code.flash_ops == 0
    assert code.state["slot"] == -1 and runs(code, model, "base", 50)
    # the deferred install of a single-bank part: only the tick's acknowledgement that it holds the motor
    # command at zero (fg_flash_t.tick_hold, fg_pers_output) lets such an erase run
    hold = code.ffi.new("uint32_t *", 0)
    code._flash.tick_hold = hold  # noqa: SLF001 - the board descriptor
    assert code.install(model["u1"]) == S.BANK and code.flash_ops == 0  # held off: no
    hold[0] = 1
    assert code.install(model["u1"]) == S.OK and code.confirm() == S.OK and runs(code, model, "u1", 50)


@pytest.mark.parametrize("tear", [0, 4])
def test_power_cut_at_every_step_leaves_a_valid_model(model, tear):
    dev = device(model)
    assert dev.install(model["u1"]) == S.OK and dev.confirm() == S.OK and dev.boot() == S.OK
    out = _power_cut_sweep(dev, model, "u1", "u12", tear)
    assert out["ops"] > 60 and out["old"] > 0 and out["rollback"] >= 4  # the TEST record's own 4 units


def test_power_cuts_across_record_sector_compaction(model):
    geo = FlashGeometry(sector_size=256, prog_unit=8, slot_sectors=8)  # 8 record slots per sector
    dev = device(model, geo)
    total_ops, names = 0, ["u1", "u12"]
    for cycle in range(10):  # 20 records: two compactions, each swept at every operation, counter 1..10
        old = names[cycle % 2] if cycle else "base"
        out = _power_cut_sweep(dev, model, old, names[(cycle + 1) % 2], tear=4 if cycle % 2 else 0, counter=cycle + 1)
        total_ops += out["ops"]
    assert total_ops > 600
    dev.boot()
    assert dev.state["boot"] == BootKind.CONFIRMED and runs(dev, model, "u1") and dev.state["security_floor"] == 10
    assert dev.install(model["image"]("u12", 9)) == S.ROLLBACK  # the floor survived both compactions


# An STM32F4 bank's shape scaled down 8x (4 x 2 KB, 8 KB, 3 x 16 KB for 4 x 16 KB, 64 KB, 7 x 128 KB): records
# in the two first small sectors, slots in the large ones, sectors 2-4 unused (the A/B layer never erases them).
F4_SHAPE = FlashGeometry(sectors=(2048,) * 4 + (8192,) + (16384,) * 3,
                         ab_map=(0, 2048, 8192 + 8192, 8192 + 8192 + 16384, 16384))


# Slots of mixed sectors (a 256 B then a 1 KB sector each: the ~1 KB images span both) and 256 B record
# sectors (8 records: the sweeps compact them), sector 6 unused.
MIXED = FlashGeometry(sectors=(256, 256, 256, 1024, 256, 1024, 512), ab_map=(0, 256, 512, 1792, 1280))


@pytest.mark.parametrize("geometry", [F4_SHAPE, MIXED], ids=["f4-shape", "mixed"])
@pytest.mark.parametrize("tear", [0, 4])
def test_power_cut_at_every_step_on_non_uniform_sectors(model, geometry, tear):
    """The A/B layer over a sector table (fg_flash_t.sectors) and a map (fg_ab_boot_map): install,
    confirm and a power cut at every operation, plain and staged; unused sectors are never touched."""
    dev = device(model, geometry)
    assert dev.install(model["u1"]) == S.OK and dev.confirm() == S.OK and dev.boot() == S.OK
    out = _power_cut_sweep(dev, model, "u1", "u12", tear)
    assert out["ops"] > 60 and out["old"] > 0 and out["rollback"] >= 4
    out = _power_cut_sweep(dev, model, "u12", "u1", tear, counter=3, staged=True)
    assert out["old"] > 0
    unused = (4096, 16384) if geometry is F4_SHAPE else (3072, 3584)
    assert dev.flash_image()[unused[0] : unused[1]] == b"\xff" * (unused[1] - unused[0])


@pytest.mark.parametrize("bad", [(0, 2048, 16384, 16384, 16384),  # slots overlap
                                 (0, 2048, 16384, 24576, 16384),  # slot 1 not on a sector start
                                 (0, 2048, 16384, 32768, 12288),  # a slot not made of whole sectors
                                 (0, 0, 16384, 32768, 16384),  # both records in one sector
                                 (2048, 8192, 16384, 32768, 16384)])  # record sectors of different sizes
def test_a_map_that_does_not_fit_the_sectors_is_refused(model, bad):
    from dataclasses import replace

    dev = device(model, F4_SHAPE)
    assert dev.boot() == S.OK
    dev.geometry = replace(F4_SHAPE, ab_map=bad)
    assert dev.boot() == S.BUDGET


def test_build_image_refuses_partial_blobs(model):
    with pytest.raises(VerificationError, match="whole blob"):
        build_image([model["u1"][:-2]])


def test_real_hybrid_model_exported_as_blobs_runs_bit_exact(tmp_path):
    """HybridForestRegressor -> quantize -> export_blobs -> install/confirm/boot == predict_q."""
    from forestgen.fixed.fixedpoint import quantize
    from forestgen.forest.hybrid import HybridForestRegressor

    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 4))
    m = HybridForestRegressor(n_estimators=6, max_depth=4, update_n_estimators=5, update_max_depth=6,
                              random_state=0).fit(X, np.sin(X[:, 0]) + X[:, 1])
    X2 = rng.normal(size=(200, 4))
    assert m.adapt(X2, np.cos(2 * X2[:, 0]) - X2[:, 2]).updated
    fp = quantize(m, X)
    paths = fb.export_blobs(fp, tmp_path, key=KEY, security_counter=1, device_id=seeds.TEST_DEVICE_ID)
    dev = AbDevice(fp.segments[:1], BaseAbi.from_forest(fp), public_key=KEY.public_key, provision=seeds.test_unit())
    assert dev.install(build_image([p.read_bytes() for p in paths])) == S.OK
    assert dev.confirm() == S.OK and dev.boot() == S.OK and dev.state["n_segments"] == 2
    Xq = fp.quantize_inputs(rng.normal(size=(400, 4)) * 2)
    assert np.array_equal(dev.predict(Xq), fp.predict_q(Xq))


def test_staged_install_validates_in_flash_like_install(model):
    """An image streamed into the inactive slot (header reserved and programmed last, odd-sized pieces)
    runs exactly like an installed one, and every bad image is refused after staging with install's
    code, the running model unchanged; the price (docs/blob-format.md): the inactive slot was erased."""
    dev = device(model)
    assert dev.stage(model["u1"], chunk=37) == S.OK and dev.state["trial"] == 1 and runs(dev, model, "u1")
    assert dev.confirm() == S.OK and dev.boot() == S.OK and dev.state["boot"] == BootKind.CONFIRMED
    ref = device(model)
    assert ref.install(model["u1"]) == S.OK and ref.confirm() == S.OK
    assert dev.flash_image() == ref.flash_image()  # the same bytes, records included
    b1, b2 = fb.split_image(model["u12"])
    flipped = bytearray(b1)
    flipped[fb.HEADER_SIZE + 9] ^= 1  # a node word, CRC recomputed: only the signature catches it
    bad = {"self-test output off by one": (_with_expected_y(model["u12"], 1), S.SELFTEST),
           "corrupt byte": (model["u12"][:100] + bytes([model["u12"][100] ^ 4]) + model["u12"][101:], S.CRC),
           "node word changed behind a valid CRC": (build_image([fb.reseal(bytes(flipped)), b2]), S.SIGNATURE),
           "segments out of order": (build_image([b2, b1]), S.RELEASE),
           "a prefix of the release": (build_image([b1]), S.RELEASE),
           "older counter (replay of u1)": (model["u1"], S.ROLLBACK),
           "signed by another key": (model["image"]("u12", 3, seeds.other_key()), S.KEY),
           "too large for a slot": (model["u12"] * 40, S.BUDGET)}
    for name, (image, want) in bad.items():
        assert dev.install(image) == want, name
        assert dev.stage(image) == want, name
        assert dev.state["last_error"] == want and dev.state["trial"] == 0 and runs(dev, model, "u1", 50), name
    dev.boot()
    assert dev.state["boot"] == BootKind.CONFIRMED and runs(dev, model, "u1")
    # misuse of the API: a trial running, the reserved header never programmed, a fill outside it
    lib, ffi = dev.lib, dev.ffi
    s = ffi.new("fg_ab_stage_t *")
    assert lib.fg_ab_stage_begin(dev._ab, s) == S.OK and lib.fg_ab_stage_reserve(dev._ab, s, 128) == S.OK
    assert lib.fg_ab_stage_write(dev._ab, s, model["u12"][128:], len(model["u12"]) - 128) == S.OK
    assert lib.fg_ab_stage_fill(dev._ab, s, 8, model["u12"][:128], 128) == S.STATE
    assert lib.fg_ab_stage_commit(dev._ab, s) == S.STATE  # sticky: the stage failed
    assert lib.fg_ab_stage_begin(dev._ab, s) == S.OK and lib.fg_ab_stage_reserve(dev._ab, s, 128) == S.OK
    assert lib.fg_ab_stage_write(dev._ab, s, model["u12"][128:], len(model["u12"]) - 128) == S.OK
    assert lib.fg_ab_stage_commit(dev._ab, s) == S.STATE and runs(dev, model, "u1", 50)  # header never programmed
    assert dev.stage(model["u12"]) == S.OK and dev.stage(model["u12"]) == S.STATE  # a trial runs


@pytest.mark.parametrize("tear", [0, 4])
def test_power_cut_at_every_step_of_a_staged_install(model, tear):
    dev = device(model)
    assert dev.install(model["u1"]) == S.OK and dev.confirm() == S.OK and dev.boot() == S.OK
    out = _power_cut_sweep(dev, model, "u1", "u12", tear, staged=True)
    assert out["ops"] > 60 and out["old"] > 0 and out["rollback"] >= 4


def test_what_is_written_is_what_was_verified(model):
    """A buffer that changes after the RAM check (a transport still filling it, DMA): the loader programs
    the changed bytes, compares the read-back with them, and then decides on the flash: the change - a node
    word altered, the CRC made again, no signature - is refused (SIGNATURE), the running model stays, and
    no record names the slot (a reboot runs the old model)."""
    dev = device(model)
    assert dev.install(model["u1"]) == S.OK and dev.confirm() == S.OK
    good = model["image"]("u12", 5)
    tampered = bytearray(good)
    leaf = fb.HEADER_SIZE + 4 * 3
    tampered[leaf] ^= 0x10
    tampered = fb.reseal(bytes(tampered[: len(fb.split_image(good)[0])])) + bytes(tampered[len(fb.split_image(good)[0]):])
    assert dev.install_racing(good, tampered) == S.SIGNATURE
    assert dev.state["trial"] == 0 and dev.state["last_error"] == S.SIGNATURE and runs(dev, model, "u1", 50)
    assert max(r["seq"] for r in dev.records()) == 2  # no TEST record for the slot
    assert dev.boot() == S.OK and dev.state["boot"] == BootKind.CONFIRMED and runs(dev, model, "u1", 50)
    assert dev.install_racing(good, good) == S.OK and runs(dev, model, "u12", 50)  # an unchanged buffer installs


# ------------------------------------------------ the persistent safety latch and the clinic's commands


def _reset(dev: AbDevice, key=KEY, seq=None, cause=None) -> bytes:
    from forestgen.update.clinic import RESET_LATCH, sign_command

    st = dev.latch_state
    return sign_command(key, dev.base_id, dev.clinic_key_id, RESET_LATCH,
                        st["seq"] if seq is None else seq, st["cause"] if cause is None else cause)


def test_latch_survives_reboots_and_refuses_installs_until_the_clinics_signed_reset(model):
    """fg_latch: a latched device (the loop's fallback persisted) stays latched across reboots and refuses
    installs (STATE) until the clinic's reset, signed with its key over this device's base, key id and
    the latch record (seq, cause): another key, another record or a replayed reset are refused."""
    from forestgen.device.plausibility import CAUSE_RANGE, CAUSE_STUCK
    from forestgen.update.blob import local_key_id
    from forestgen.update.clinic import RESET_LATCH, clinic_message

    board = seeds.test_unit().board_key
    dev = device(model)
    assert dev.latch_state == {"latched": 0, "cause": 0, "seq": 0}
    assert dev.clinic_message(RESET_LATCH, 7, 9) == clinic_message(dev.base_id, local_key_id(board), RESET_LATCH, 7, 9)
    assert dev.latch(CAUSE_STUCK) == S.OK and dev.latch(CAUSE_STUCK) == S.OK  # the second writes nothing
    assert dev.latch_state == {"latched": 1, "cause": CAUSE_STUCK, "seq": 1}
    assert dev.latch(CAUSE_RANGE) == S.OK and dev.latch_state["cause"] == CAUSE_STUCK | CAUSE_RANGE
    ops = dev.flash_ops
    assert dev.boot() == S.OK and dev.latch_state["latched"] == 1 and dev.flash_ops == ops  # boot never writes
    assert dev.install(model["u1"]) == S.STATE and dev.state["slot"] == -1  # a latched device installs nothing
    from forestgen.update.signing import SigningKey

    other = SigningKey.from_seed(bytes(range(7, 39)))
    old = _reset(dev, seq=1, cause=CAUSE_STUCK)  # names the earlier record
    assert dev.clear_latch(_reset(dev, key=other)) == S.SIGNATURE and dev.clear_latch(old) == S.SIGNATURE
    good = _reset(dev)
    assert dev.clear_latch(good) == S.OK and dev.latch_state["latched"] == 0
    assert dev.clear_latch(good) == S.STATE  # nothing latched any more
    assert dev.boot() == S.OK and dev.latch_state["latched"] == 0 and dev.install(model["u1"]) == S.OK
    assert dev.latch(CAUSE_RANGE) == S.OK and dev.clear_latch(good) == S.SIGNATURE  # a replayed reset: a new record
    other_dev = device(model, provision=seeds.other_unit())
    assert other_dev.latch(CAUSE_RANGE) == S.OK and other_dev.clear_latch(_reset(dev)) == S.SIGNATURE
    without_key = AbDevice(model["fp"].segments[:1], model["abi"], provision=seeds.test_unit())
    assert without_key.latch(CAUSE_RANGE) == S.OK and without_key.clear_latch(_reset(without_key)) == S.KEY


def test_latch_records_compact_and_a_torn_record_keeps_the_previous_state(model):
    """Many latch / reset cycles fill a sector (32 records of 32 bytes in 1 KiB): the log moves to the other
    sector and the state after every reboot is the newest record's; a power cut during the append leaves
    the previous state."""
    from forestgen.device.plausibility import CAUSE_RATE

    dev = device(model)
    for k in range(45):
        assert dev.latch(CAUSE_RATE) == S.OK and dev.clear_latch(_reset(dev)) == S.OK, k
        assert dev.boot() == S.OK and dev.latch_state["latched"] == 0 and dev.latch_state["seq"] == 2 * k + 2
    for tear in (0, 16, 31):
        dev.power_cut_at(1, tear, latch=True)
        st = dev.latch(CAUSE_RATE)
        assert st == S.FLASH and dev.boot() == S.OK and dev.latch_state["latched"] == 0, tear
    assert dev.latch(CAUSE_RATE) == S.OK and dev.boot() == S.OK and dev.latch_state["latched"] == 1


def test_the_latch_region_may_be_two_unequal_sectors_of_a_sector_table(model):
    """fg_latch on a sector table (fg_flash.h: e.g. two sectors of an STM32F4 bank, 1 KiB then 2 KiB here):
    32 then 64 records per sector, the log compacts across both and every reboot reads the newest record;
    a region that is not exactly two sectors of whole records is refused at boot (ERR_BUDGET)."""
    from forestgen.device.plausibility import CAUSE_STUCK

    dev = device(model, FlashGeometry(latch_sectors=(1024, 2048)))
    for k in range(70):  # 140 records: sector 0 fills (32), then sector 1 (64), then sector 0 again
        assert dev.latch(CAUSE_STUCK) == S.OK and dev.clear_latch(_reset(dev)) == S.OK, k
        assert dev.boot() == S.OK and dev.latch_state == {"latched": 0, "cause": 0, "seq": 2 * k + 2}, k
    assert dev.latch(CAUSE_STUCK) == S.OK and dev.boot() == S.OK and dev.latch_state["latched"] == 1
    with pytest.raises(VerificationError, match="ERR_BUDGET|BUDGET"):
        device(model, FlashGeometry(latch_sectors=(1024, 1000)))


# ------------------------------------------------ validated once, verification in slices


def _crc_kept(data: bytes, flip: int, fix: int) -> bytes:
    """``data`` with a bit flipped at byte ``flip`` and the 4 bytes at ``fix`` chosen so that its CRC-32 is
    unchanged: what a sender choosing the bytes of a staged image can do to any CRC (it is linear over
    GF(2)): solve the 32 x 32 system of the effect of each bit of ``fix``."""
    import zlib

    n = len(data)
    zero = zlib.crc32(bytes(n))

    def effect(pos: int, bit: int) -> int:
        d = bytearray(n)
        d[pos] = 1 << bit
        return zlib.crc32(bytes(d)) ^ zero

    target = effect(flip, 0)
    rows = [(effect(fix + k // 8, k % 8), 1 << k) for k in range(32)]  # (effect, which fix bits)
    solution, pivots = 0, []
    for bit in range(32):  # Gaussian elimination on the effects
        i = next(i for i, (e, _) in enumerate(rows) if i >= len(pivots) and e >> bit & 1)
        rows[len(pivots)], rows[i] = rows[i], rows[len(pivots)]
        p = rows[len(pivots)]
        rows = [(e ^ p[0], m ^ p[1]) if j != len(pivots) and e >> bit & 1 else (e, m) for j, (e, m) in enumerate(rows)]
        pivots.append(bit)
    for e, m in rows:
        if target & e & -e:  # e has a single bit left after full elimination
            solution ^= m
    out = bytearray(data)
    out[flip] ^= 1
    for k in range(32):
        if solution >> k & 1:
            out[fix + k // 8] ^= 1 << (k % 8)
    assert zlib.crc32(bytes(out)) == zlib.crc32(data) and out != bytearray(data)
    return bytes(out)


def _broken_signature(image: bytes) -> bytes:
    """A one-blob image with its Ed25519 S altered and both CRCs (the blob's trailer, the image's) kept."""
    end = len(image) - 4
    sig = end - fb.SIG_SIZE
    return _crc_kept(image[:end], sig + 40, sig + 48) + image[end:]


def test_a_committed_image_is_validated_once_and_never_inherits_a_verdict_once_its_slot_is_erased(model):
    """Boot skips the Ed25519 arithmetic of an image whose record no ERASED record voids (its bytes passed every
    check when the record was written; the CRCs say they are the same bytes), and only that: a key revoked since,
    a CRC, a table are checked as always. A slot erased for staging gets an ERASED record first, so bytes streamed
    into it - even bytes crafted to keep the old record's CRC - are verified again at boot and refused. The build
    that verifies at every boot (-DFG_AB_VALIDATE_EVERY_BOOT) refuses them in any case."""
    from forestgen.update.abslots import load_lib

    dev = device(model)
    assert dev.install(model["u1"]) == S.OK and dev.confirm() == S.OK and dev.boot() == S.OK
    assert dev.state["presigned"] == 1 and dev.state["boot"] == BootKind.CONFIRMED and runs(dev, model, "u1")
    slot0 = 2 * 1024
    forged = bytearray(dev.flash_image())
    forged[slot0 : slot0 + len(model["u1"])] = _broken_signature(model["u1"])
    assert dev.restore_flash(bytes(forged)) is None and dev.boot() == S.OK
    assert dev.state["presigned"] == 1 and dev.state["slot"] == 0  # behind the firmware's back: not caught (docs)
    every = device(model, libs=load_lib(every_boot=True))
    every.restore_flash(bytes(forged))
    assert every.boot() == S.OK and every.state["presigned"] == 0 and every.state["slot"] == -1
    assert every.state["last_error"] == S.SIGNATURE
    # the update path: slot 0 erased for a staging (slot 1 runs), then bytes that keep u1's CRC streamed into it
    dev = device(model)
    assert dev.install(model["u1"]) == S.OK and dev.confirm() == S.OK
    assert dev.install(model["u12"]) == S.OK and dev.confirm() == S.OK
    s = dev.ffi.new("fg_ab_stage_t *")
    assert dev.lib.fg_ab_stage_begin(dev._ab, s) == S.OK and s.slot == 0
    assert [r["state"] for r in dev.records() if r["kind"] == "commit"][-1] == 3  # ERASED, slot 0
    flash = bytearray(dev.flash_image())
    flash[slot0 : slot0 + len(model["u1"])] = _broken_signature(model["u1"])
    slot1 = (2 + 8) * 1024
    flash[slot1 + 70] ^= 1  # and the running u12 rots: boot falls back to u1's record
    dev.restore_flash(bytes(flash))
    assert dev.boot() == S.OK and dev.state["boot"] == BootKind.FALLBACK and dev.state["slot"] == -1
    assert dev.state["last_error"] == S.SIGNATURE and dev.state["presigned"] == 0 and runs(dev, model, "base")
    erased = next(r for r in dev.records() if r["kind"] == "commit" and r["state"] == 3)
    flash[erased["offset"] : erased["offset"] + 32] = b"\xff" * 32  # without it the forged bytes would run
    dev.restore_flash(bytes(flash))
    assert dev.boot() == S.OK and dev.state["slot"] == 0 and dev.state["presigned"] == 1


def test_verification_runs_in_bounded_slices_and_a_write_between_them_voids_it(model):
    """The staged image is verified in slices (fg_ab_verify_step): per blob its framing, its SHA-512 in
    FG_ED25519_SLICE_BYTES pieces, its curve check, its structural checks, its self-tests; the verdict and the
    model are those of the one-call install. A write to the A/B region between two slices (another staging
    erasing the slot) voids the verdict: FG_ERR_STATE, the running model stays."""
    dev = device(model)
    assert dev.install(model["u1"]) == S.OK and dev.confirm() == S.OK
    assert dev.stage(model["u12"]) == S.OK and runs(dev, model, "u12")
    msgs = [len(b) - 4 - fb.SIG_SIZE for b in fb.split_image(model["u12"])]
    assert dev.verify_steps == sum(4 + -(-m // 4096) for m in msgs) + 1
    dev.boot()
    assert runs(dev, model, "u1")  # the trial was not confirmed
    other = dev.ffi.new("fg_ab_stage_t *")

    def interloper(k: int) -> None:
        if k == 3:
            assert dev.lib.fg_ab_stage_begin(dev._ab, other) == S.OK  # erases the slot being verified

    assert dev.stage(model["u12"], between=interloper) == S.STATE
    assert dev.state["trial"] == 0 and runs(dev, model, "u1") and dev.boot() == S.OK and runs(dev, model, "u1")
