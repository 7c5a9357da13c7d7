"""forestgen device: the simulated device on the real C loader keeps its flash in FILE between
calls; install / confirm / reboot / status print the slot states; a refusal exits 2 with the
loader's status name."""

from __future__ import annotations

import json
import sys

import pytest

from forestgen.cli import main
from forestgen.codegen.export import export_forest
from forestgen.core.paths import REPO_DIR
from forestgen.update import blob as fb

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
