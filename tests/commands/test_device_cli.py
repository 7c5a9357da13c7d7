"""forestgen device: the simulated device on the real C loader keeps its flash in FILE between
calls; install / confirm / reboot / status print the slot states; a refusal exits 2 with the
loader's status name."""

from __future__ import annotations

import json
import secrets
import sys

import pytest

from forestgen.cli import main
from forestgen.codegen.export import export_forest
from forestgen.core.paths import REPO_DIR
from forestgen.update import blob as fb
from forestgen.update.provision import Provision

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402

KEY = seeds.test_key()


@pytest.fixture(scope="module")
def clinic(tmp_path_factory):
    """An export folder trusting the test key, the test unit's provisioning record, and images (releases for
    the test unit) with security counters 1 and 2."""
    d = tmp_path_factory.mktemp("dev")
    fp = seeds.random_forest(40, n_features=3, n_updates=2, base_trees=4, update_trees=3)
    export_forest(fp, d / "e", "m", public_key=KEY.public_key)
    (d / "unit.fgpr").write_bytes(seeds.test_unit().record())
    images = {}
    for counter in (1, 2):
        paths = fb.export_blobs(fp, d / f"b{counter}", key=KEY, security_counter=counter, n_selftest=3,
                                device_id=seeds.TEST_DEVICE_ID)
        images[counter] = d / f"image{counter}.bin"
        images[counter].write_bytes(b"".join(p.read_bytes() for p in paths))
    return d, images, fp


def dev(flash, *args):
    return main(["device", "--flash", str(flash), *map(str, args)])


def new(d):
    """The options that create the test unit's device from the export."""
    return ["--base", d / "e", "--provision", d / "unit.fgpr"]


def test_install_confirm_reboot_status_across_calls(clinic, tmp_path, capsys):
    d, images, _ = clinic
    flash = tmp_path / "dev.json"
    assert dev(flash, "status") == 2 and "pass --base" in capsys.readouterr().err
    assert dev(flash, "status", *new(d)) == 0
    assert "running: base model only" in capsys.readouterr().out
    assert dev(flash, "install", images[1]) == 0
    out = capsys.readouterr().out
    assert "TRIAL" in out and "slot 0: TEST record 1, security counter 1, 2 blob(s)" in out
    assert dev(flash, "confirm") == 0  # a new process: the trial survived (session replayed)
    assert "slot 0: CONFIRMED record 2" in capsys.readouterr().out
    assert dev(flash, "reboot") == 0
    out = capsys.readouterr().out
    assert "boot: CONFIRMED; highest confirmed security counter 1" in out and "[running]" in out
    assert dev(flash, "install", images[2]) == 0 and dev(flash, "reboot") == 0  # unconfirmed: rolled back
    out = capsys.readouterr().out.split("reboot: OK")[0].splitlines()
    assert any("boot: ROLLBACK" in line for line in out)
    assert any("slot 1: TEST record 3, security counter 2" in line for line in out)
    assert json.loads(flash.read_text())["session"] == []


def test_refusals_exit_2_with_the_loader_status_name(clinic, tmp_path, capsys):
    d, images, _ = clinic
    flash = tmp_path / "dev.json"
    assert dev(flash, "install", images[2], *new(d)) == 0 and dev(flash, "confirm") == 0
    capsys.readouterr()
    assert dev(flash, "install", images[1]) == 2
    assert "ERR_ROLLBACK" in capsys.readouterr().err  # replay of an older update
    assert dev(flash, "reboot") == 0 and dev(flash, "install", images[2]) == 2
    assert "ERR_ROLLBACK" in capsys.readouterr().err  # the same update again, after a reboot
    tampered = tmp_path / "t.bin"
    *first, last = fb.split_image(images[2].read_bytes())
    last = bytearray(last)
    last[fb.HEADER_SIZE + 4] ^= 1  # a node word, CRC recomputed: only the signature can tell
    tampered.write_bytes(b"".join(first) + fb.reseal(bytes(last)))
    assert dev(flash, "install", tampered) == 2 and "ERR_ROLLBACK" in capsys.readouterr().err  # counter 2 first
    assert dev(tmp_path / "fresh.json", "install", tampered, *new(d)) == 2
    assert "ERR_SIGNATURE" in capsys.readouterr().err
    assert dev(flash, "confirm") == 2 and "ERR_STATE" in capsys.readouterr().err  # no trial to confirm
    assert dev(flash, "status") == 0 and "slot 0: CONFIRMED record 2, security counter 2" in capsys.readouterr().out
    unsigned_dev = tmp_path / "dev2.json"
    unsigned = tmp_path / "unsigned.bin"
    unsigned.write_bytes(b"".join(p.read_bytes() for p in fb.export_blobs(
        seeds.random_forest(40, n_features=3, n_updates=2, base_trees=4, update_trees=3), tmp_path / "u",
        security_counter=5, device_id=seeds.TEST_DEVICE_ID)))
    assert dev(unsigned_dev, "install", unsigned, *new(d)) == 2 and "ERR_UNSIGNED" in capsys.readouterr().err
    assert dev(tmp_path / "dev3.json", "install", unsigned, *new(d), "--dev") == 0


# ------------------------------------------------------------------------------ the attacks of docs/trust.md


def _image(tmp, fp, name, **kw):
    paths = fb.export_blobs(fp, tmp / name, key=kw.pop("key", KEY), n_selftest=3, **kw)
    (tmp / f"{name}.bin").write_bytes(b"".join(p.read_bytes() for p in paths))
    return tmp / f"{name}.bin", paths


def test_another_patients_release_is_refused_with_device(clinic, tmp_path, capsys):
    """Two patients adapted from one base get the same release number; the release signed for the other
    unit is refused (ERR_DEVICE) on this one by the device and by inspect, its own release installs."""
    d, _, fp = clinic
    theirs, _ = _image(tmp_path, fp, "theirs", security_counter=1 << 16, device_id=seeds.OTHER_DEVICE_ID)
    mine, _ = _image(tmp_path, fp, "mine", security_counter=1 << 16, device_id=seeds.TEST_DEVICE_ID)
    flash = tmp_path / "dev.json"
    assert dev(flash, "install", theirs, *new(d)) == 2 and "ERR_DEVICE" in capsys.readouterr().err
    assert main(["inspect", str(theirs), "--base", str(d / "e"), "--provision", str(d / "unit.fgpr")]) == 2
    assert "DEVICE: made for unit 0102030405060708090a0b0c0d0e0f10" in capsys.readouterr().err
    assert dev(flash, "install", mine) == 0 and dev(flash, "confirm") == 0  # the release counter was not used up
    unprovisioned = tmp_path / "bare.json"
    assert dev(unprovisioned, "install", mine, "--base", d / "e") == 2
    assert "ERR_DEVICE" in capsys.readouterr().err


def test_a_partial_release_is_refused_and_does_not_use_up_the_counter(clinic, tmp_path, capsys):
    d, images, _ = clinic
    first = tmp_path / "first.fgsb"
    first.write_bytes(fb.split_image(images[2].read_bytes())[0])
    second = tmp_path / "second.fgsb"
    second.write_bytes(fb.split_image(images[2].read_bytes())[1])
    mixed = tmp_path / "mixed.bin"
    mixed.write_bytes(fb.split_image(images[1].read_bytes())[0] + fb.split_image(images[2].read_bytes())[1])
    swapped = tmp_path / "swapped.bin"
    swapped.write_bytes(second.read_bytes() + first.read_bytes())
    flash = tmp_path / "dev.json"
    for bad in (first, second, mixed, swapped):
        assert dev(flash, "install", bad, *(new(d) if not flash.exists() else [])) == 2, bad
        assert "ERR_RELEASE" in capsys.readouterr().err, bad
        assert main(["inspect", str(bad), "--base", str(d / "e"), "--provision", str(d / "unit.fgpr")]) == 2, bad
        assert "RELEASE" in capsys.readouterr().err, bad
    assert dev(flash, "install", images[2]) == 0 and dev(flash, "confirm") == 0  # the whole release installs


def test_small_order_keys_are_refused_by_device_and_inspect(clinic, tmp_path, capsys):
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    d, images, _ = clinic
    zero = tmp_path / "zero.pub"
    zero.write_bytes(ed25519.Ed25519PublicKey.from_public_bytes(bytes(32)).public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    assert dev(tmp_path / "z.json", "status", *new(d), "--pubkey", zero) == 2
    assert "small order" in capsys.readouterr().err and not (tmp_path / "z.json").exists()
    assert main(["inspect", str(images[1]), "--pubkey", str(zero)]) == 2 and "small order" in capsys.readouterr().err


def test_the_manifest_key_must_be_the_trust_headers(clinic, tmp_path, capsys):
    """The host tools trust the key the firmware compiles (NAME_trust.c), and refuse an export whose
    manifest names another one."""
    import shutil

    d, images, _ = clinic
    e = tmp_path / "e"
    shutil.copytree(d / "e", e)
    trust_c = e / "m_trust.c"
    text = trust_c.read_text()
    first = text.index("0x", text.index("m_trusted_key[32]"))
    trust_c.write_text(text[:first] + "0x00u" + text[first + 5:])
    for argv in (["device", "--flash", str(tmp_path / "x.json"), "--base", str(e), "status"],
                 ["inspect", str(images[1]), "--base", str(e)]):
        assert main(argv) == 2, argv
        assert "m_trust.c, which the firmware compiles, trusts" in capsys.readouterr().err


def test_inspect_names_device_sealed_blobs_and_checks_their_mac(clinic, tmp_path, capsys):
    import numpy as np

    d, _, fp = clinic
    unit = seeds.test_unit()
    abi = fb.BaseAbi.from_forest(fp)
    x = np.zeros((1, 3), np.int16)
    y = type(fp).from_words(fp.segments[:2], fp.input_frac_bits, fp.leaf_frac_bits).predict_q(x)
    local = tmp_path / "local.fgsb"
    local.write_bytes(fb.write_segment_blob(fp.segments[1], abi, 1, security_counter=3, local_key=unit.board_key,
                                            base_id=fb.base_identity(fp.segments[:1], abi), tests_x=x, tests_y=y,
                                            device_id=unit.device_id, band=1))
    assert main(["inspect", str(local), "--base", str(d / "e")]) == 0
    out = capsys.readouterr().out
    assert "DEVICE-SEALED: the board MAC" in out and "UNSIGNED" not in out and "NOT CHECKED: pass --provision" in out
    assert main(["inspect", str(local), "--base", str(d / "e"), "--provision", str(d / "unit.fgpr")]) == 0
    assert "verified with the unit's board key" in capsys.readouterr().out
    other = tmp_path / "other.fgpr"
    other.write_bytes(Provision(unit.device_id, secrets.token_bytes(32)).record())  # this unit, another board key
    assert main(["inspect", str(local), "--base", str(d / "e"), "--provision", str(other)]) == 2
    assert "KEY" in capsys.readouterr().err  # another board key: not this unit's seal


def test_rotation_through_the_cli_revokes_the_old_key(clinic, tmp_path, capsys):
    from forestgen.update.signing import load_signing_key

    d, images, fp = clinic
    (tmp_path / "k1.pem").write_bytes(KEY.private_pem())
    assert main(["keygen", "--out", str(tmp_path / "k2")]) == 0
    k2 = load_signing_key(tmp_path / "k2.pem")
    capsys.readouterr()
    rec = tmp_path / "r.fgrr"
    assert main(["rotate", "--sign", str(tmp_path / "k1.pem"), "--new", str(tmp_path / "k2.pem"), "--device-id",
                 seeds.TEST_DEVICE_ID.hex(), "--epoch", "1", "--revoke", KEY.key_id.hex(), "--out", str(rec)]) == 0
    flash = tmp_path / "dev.json"
    assert dev(flash, "rotate", rec, *new(d)) == 0
    assert f"epoch 1: {KEY.key_id.hex()} revoked, {k2.key_id.hex()} active" in capsys.readouterr().out
    assert dev(flash, "install", images[1]) == 2 and "ERR_REVOKED" in capsys.readouterr().err
    assert dev(flash, "rotate", rec) == 2 and "ERR_REVOKED" in capsys.readouterr().err  # replayed: its signer is gone
    assert dev(flash, "reboot") == 0 and "epoch 1" in capsys.readouterr().out  # the set is in flash
    mine, _ = _image(tmp_path, fp, "k2rel", security_counter=2, device_id=seeds.TEST_DEVICE_ID, key=k2)
    assert dev(flash, "install", mine) == 0


def test_a_boot_refusing_the_files_rom_is_reported(clinic, tmp_path):
    """fg_ab_boot's own refusal (ERR_BUDGET: a geometry the A/B layer cannot hold) is an error, not ignored."""
    from forestgen.commands.device import DeviceRefused, _b64, _device

    d, _, _ = clinic
    flash = tmp_path / "dev.json"
    assert dev(flash, "status", *new(d)) == 0
    state = json.loads(flash.read_text())
    state["geometry"]["sector_size"] = 96  # below what the file's checks allow: only fg_ab_boot sees it here
    state["flash_at_boot"] = _b64(b"\xff" * (2 + 2 * state["geometry"]["slot_sectors"]) * 96)
    state["latch"] = _b64(b"\xff" * 2 * 96)  # the latch's region: two sectors
    with pytest.raises(DeviceRefused, match="ERR_BUDGET: the device does not boot"):
        _device(state)


def test_a_device_fitted_trial_waits_for_the_clinics_signed_confirmation(tmp_path, capsys):
    """forestgen personalise --confirm-mode clinic --device FILE leaves the judged trial awaiting the clinic;
    forestgen device confirm-trial --sign confirms it only with the key the device trusts (the same
    command signed by another key is refused with ERR_SIGNATURE), and it survives a reboot."""
    from forestgen.data.features import FEATURE_UNITS, FeatureConfig, build_dataset
    from forestgen.data.gait import load_cycles
    from forestgen.forest.hybrid import HybridForestRegressor
    from forestgen.forest.modelio import feature_pipeline, save_model
    from forestgen.update.signing import generate_keypair

    config = FeatureConfig("thigh4", causal=True)
    ds = build_dataset(load_cycles(), config)
    model = HybridForestRegressor(n_estimators=10, max_depth=6, random_state=0).fit(ds.X[ds.groups != "2014001"],
                                                                                 ds.y[ds.groups != "2014001"])
    save_model(model, tmp_path / "m.npz", {"feature_names": list(config.names), "feature_pipeline": feature_pipeline(config),
                                           "feature_units": [FEATURE_UNITS[n] for n in config.names]})
    clinic, other = generate_keypair(tmp_path / "clinic"), generate_keypair(tmp_path / "other")
    flash = tmp_path / "dev.json"
    assert main(["personalise", str(tmp_path / "m.npz"), "--subject", "2014001", "--cycles", "C4/r", "C4/l",
                 "--confirm-mode", "clinic", "--device", str(flash), "--pubkey", str(clinic[1])]) == 0
    assert "awaiting" in capsys.readouterr().out
    assert dev(flash, "status") == 0
    out = capsys.readouterr().out
    assert "TRIAL" in out and "trial image: security counter 1" in out and "safety latch: clear" in out
    assert dev(flash, "confirm-trial", "--sign", clinic[0]) == 2  # not before the review page
    assert "write the review page of this trial first" in capsys.readouterr().err
    stale = tmp_path / "stale.json"
    stale.write_text(json.dumps({"identity": {"trial security counter": 7}}))
    assert dev(flash, "confirm-trial", "--sign", clinic[0], "--reviewed", stale) == 2
    assert "reviews another trial" in capsys.readouterr().err
    assert main(["review", "--device", str(flash), "--subject", "2014001", "--out", str(tmp_path / "review")]) == 0
    reviewed = tmp_path / "review" / "review.json"
    capsys.readouterr()
    assert dev(flash, "confirm-trial", "--sign", other[0], "--reviewed", reviewed) == 2
    assert "ERR_SIGNATURE" in capsys.readouterr().err
    assert dev(flash, "confirm-trial", "--sign", clinic[0], "--reviewed", reviewed) == 0
    assert "confirm-trial: OK" in capsys.readouterr().out
    assert dev(flash, "reboot") == 0
    assert "boot: CONFIRMED; highest confirmed security counter 1" in capsys.readouterr().out
    assert dev(flash, "reset-latch", "--sign", clinic[0]) == 2  # nothing latched
    assert "ERR_STATE" in capsys.readouterr().err
