"""A corpus of forged updates, each refused with the right code in C and Python, and the
genuine signed update exported from a model file (counter from its history), installed and confirmed."""

from __future__ import annotations

import struct
import subprocess
import sys

import numpy as np
import pytest

from forestgen.cli import main
from forestgen.core.cbuild import WARNING_FLAGS
from forestgen.core.paths import REPO_DIR
from forestgen.update import blob as fb
from forestgen.update.abslots import AbDevice, build_image, c_validate
from forestgen.update.blob import BaseAbi, LoaderLimits, Status, Totals, Trust

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402

S = Status
KEY = seeds.test_key()
BIG = LoaderLimits(max_depth=16, max_nodes=1 << 20, max_total_trees=1 << 16)


def both(data, abi, totals=Totals(), trust=None, limits=LoaderLimits()):
    return fb.check_blob(data, abi, limits, totals, trust), c_validate(data, abi, limits, totals, trust)[0]


@pytest.fixture(scope="module")
def world():
    """Two bases with the same ABI (like train --seed 0 / --seed 1), one update for base A."""
    a = seeds.random_forest(30, n_features=4, n_updates=1, base_trees=5, update_trees=3)
    b = seeds.random_forest(31, n_features=4, n_updates=1, base_trees=5, update_trees=3)
    abi = BaseAbi.from_forest(a)
    assert BaseAbi.from_forest(b).abi_id == abi.abi_id  # the ABI id alone cannot tell them apart
    trust = seeds.trust_for(a.segments[:1], abi)
    return {"a": a, "b": b, "abi": abi, "trust": trust, "totals": Totals.of_segments(a.segments[:1])}


def _blob(fp, segment, base_segments, abi, counter=1, key=KEY, tests=True, seq=1):
    x = fb.selftest_inputs(fp.segments, abi.n_features, 4) if tests else None
    y = type(fp).from_words([*base_segments, segment], fp.input_frac_bits, fp.leaf_frac_bits).predict_q(x) \
        if tests else None
    return fb.write_segment_blob(segment, abi, seq, security_counter=counter,
                                 base_id=fb.base_identity(base_segments, abi), key=key, tests_x=x, tests_y=y,
                                 device_id=seeds.TEST_DEVICE_ID)


def test_issue_76_byte_forgery_is_refused(world):
    """One tree, one leaf = 32767, weight at the overflow limit, no self-tests."""
    abi, trust, totals = world["abi"], world["trust"], world["totals"]
    v1 = bytearray(76)  # the issue's format-1 bytes: header 64 + 1 node + 1 root + CRC
    struct.pack_into("<4sHHIIIIIHHhhBBBB", v1, 0, b"FGSB", 1, 64, 76, abi.abi_id, 1, 1, 8, 1, 32000, 32767, 32767,
                     0, 4, 1, 0)
    struct.pack_into("<II", v1, 64, 0x7FFF, 0)
    assert both(fb.reseal(bytes(v1)), abi, totals, trust) == (S.LENGTH, S.LENGTH)  # shorter than a v3 header
    assert both(fb.reseal(bytes(v1) + bytes(fb.HEADER_SIZE)), abi, totals, trust) == (S.VERSION, S.VERSION)
    lone = seeds.FixedSegment(np.array([0x7FFF], np.uint32), np.array([0], np.uint32), 1, 32000)
    forged = fb.write_segment_blob(lone, abi, 1, security_counter=99, base_id=trust.base_id,
                                   device_id=seeds.TEST_DEVICE_ID)  # the current format, unsigned
    assert both(forged, abi, totals, trust) == (S.UNSIGNED, S.UNSIGNED)
    attacker = seeds.other_key()
    signed = fb.write_segment_blob(lone, abi, 1, security_counter=99, base_id=trust.base_id, key=attacker,
                                   tests_x=np.zeros((1, 4)), tests_y=[32767], device_id=seeds.TEST_DEVICE_ID)
    assert both(signed, abi, totals, trust) == (S.KEY, S.KEY)
    claimed = fb.reseal(signed[:56] + KEY.key_id + signed[64:])  # our key id, the attacker's signature
    assert both(claimed, abi, totals, trust) == (S.SIGNATURE, S.SIGNATURE)


def test_genuine_blob_with_one_leaf_changed_and_rechecksummed_is_refused(world):
    a, abi, trust, totals = world["a"], world["abi"], world["trust"], world["totals"]
    good = _blob(a, a.segments[1], a.segments[:1], abi)
    assert both(good, abi, totals, trust) == (S.OK, S.OK)
    leaf = next(i for i, w in enumerate(a.segments[1].nodes.tolist()) if w >> 20 == 0)
    bad = bytearray(good)
    struct.pack_into("<I", bad, fb.HEADER_SIZE + 4 * leaf, 0x7FFF)
    assert both(fb.reseal(bytes(bad)), abi, totals, trust) == (S.SIGNATURE, S.SIGNATURE)


def test_segment_for_another_base_is_refused_with_and_without_self_tests(world):
    a, b, abi, trust, totals = world["a"], world["b"], world["abi"], world["trust"], world["totals"]
    for_b = _blob(b, b.segments[1], b.segments[:1], abi)  # genuine, signed by the clinic, for base B
    assert both(for_b, abi, totals, trust) == (S.BASE, S.BASE)
    untested = _blob(b, b.segments[1], b.segments[:1], abi, key=None, tests=False)
    dev = Trust(trust.public_key, trust.base_id, allow_unsigned=True, device_id=seeds.TEST_DEVICE_ID)
    assert both(untested, abi, totals, dev) == (S.BASE, S.BASE)
    assert both(_blob(a, a.segments[1], a.segments[:1], abi, key=None, tests=False), abi, totals, dev) == (S.OK, S.OK)


def test_overflow_blob_of_16400_zero_leaf_trees_at_weight_65535_is_refused(world):
    abi, trust, totals = world["abi"], world["trust"], world["totals"]
    n = 16400
    zeros = seeds.FixedSegment(np.zeros(n, np.uint32), np.arange(n, dtype=np.uint32), n, 1)
    blob = fb.write_segment_blob(zeros, abi, 1, security_counter=5, base_id=trust.base_id, key=KEY,
                                 tests_x=np.zeros((1, 4)), tests_y=[0], device_id=seeds.TEST_DEVICE_ID)  # the writer refuses weight 65535 itself
    blob = fb.reseal(blob[:34] + struct.pack("<H", 65535) + blob[36:], KEY)  # so the key holder patches it in
    assert 2 * (totals.total_weight + 65535 * n) > fb.INT32_MAX  # 2·W overflows, the leaf mass does not
    assert both(blob, abi, totals, trust, BIG) == (S.OVERFLOW, S.OVERFLOW)


def test_replay_after_a_newer_confirmed_update_is_refused_across_reboots(world, tmp_path):
    a, abi, trust = world["a"], world["abi"], world["trust"]
    dev = AbDevice(a.segments[:1], abi, public_key=KEY.public_key, provision=seeds.test_unit())
    seq1 = build_image([_blob(a, a.segments[1], a.segments[:1], abi, counter=1)])
    seq7 = build_image([_blob(a, a.segments[1], a.segments[:1], abi, counter=7)])
    assert dev.install(seq1) == S.OK and dev.confirm() == S.OK
    assert dev.install(seq7) == S.OK and dev.confirm() == S.OK and dev.boot() == S.OK
    assert dev.state["security_floor"] == 7
    for _ in range(2):
        assert dev.install(seq1) == S.ROLLBACK and dev.install(seq7) == S.ROLLBACK  # older, and the same again
        assert dev.boot() == S.OK and dev.state["security_counter"] == 7
    floor = Trust(trust.public_key, trust.base_id, min_counter=dev.state["security_floor"] + 1,
                  device_id=seeds.TEST_DEVICE_ID)
    assert fb.check_blob(fb.split_image(seq1)[0], abi, trust=floor, totals=world["totals"]) == S.ROLLBACK
    with pytest.raises(fb.BlobError, match="ROLLBACK"):
        fb.validate_image(seq7, abi, LoaderLimits(), a.segments[:1], floor)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A model file with 3 updates in its history, exported with --blob --sign."""
    from forestgen.forest.hybrid import HybridForestRegressor
    from forestgen.forest.modelio import save_model
    from forestgen.forest.policies import policy_from_spec

    d = tmp_path_factory.mktemp("exp")
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 4))
    m = HybridForestRegressor(n_estimators=4, max_depth=4, update_n_estimators=3, update_max_depth=4,
                              policy=policy_from_spec("always"), random_state=0).fit(X, np.sin(X[:, 0]))
    for k in range(3):
        m.adapt(X[:100], np.sin(X[:100, 0]) + 0.3 * (k + 1))
    path = save_model(m, d / "m.npz")
    assert main(["keygen", "--out", str(d / "clinic")]) == 0
    assert main(["export", str(path), "--allow-zero-phase", "--out", str(d / "e"), "--name", "ank", "--blob", "--sign",
                 str(d / "clinic.pem"), "--device-id", seeds.TEST_DEVICE_ID.hex()]) == 0
    return d, m


def test_export_signs_with_the_counter_from_the_history_and_the_device_installs_it(exported, capsys):
    from forestgen.codegen.export import load_export, read_manifest
    from forestgen.update.signing import load_public_key

    d, model = exported
    blobs = sorted((d / "e" / "ank_blobs").iterdir())
    assert len(blobs) == 3 and model.last_seq_ == 3
    infos = [fb.read_blob(p.read_bytes()) for p in blobs]
    assert [i.security_counter for i in infos] == [3 << 16] * 3 and all(i.signed for i in infos)  # release 3
    fp = load_export(d / "e")
    key = load_public_key(d / "clinic.pub")
    assert read_manifest(d / "e")["trust"]["public_key"] == key.hex()
    dev = AbDevice(fp.segments[:1], BaseAbi.from_forest(fp), public_key=key, provision=seeds.test_unit())
    assert dev.install(build_image([p.read_bytes() for p in blobs])) == S.OK and dev.confirm() == S.OK
    assert dev.boot() == S.OK and dev.state["security_counter"] == 3 << 16 and dev.state["n_segments"] == 4
    Xq = fp.quantize_inputs(np.random.default_rng(1).normal(size=(200, 4)))
    assert np.array_equal(dev.predict(Xq), fp.predict_q(Xq))
    assert main(["export", str(d / "m.npz"), "--allow-zero-phase", "--out", str(d / "e2"), "--name", "ank", "--blob", "--sign",
                 str(d / "clinic.pem"), "--security-counter", "40", "--device-id", seeds.TEST_DEVICE_ID.hex()]) == 0
    assert "security counter 2621440 = release 40 << 16 (from --security-counter)" in capsys.readouterr().out
    assert fb.read_blob((d / "e2" / "ank_blobs" / "segment_0001.fgsb").read_bytes()).security_counter == 40 << 16


def test_exported_trust_header_drives_the_c_loader(exported, tmp_path):
    """A C program built from the export folder only (NAME_trust.h, fg_segment.h, Monocypher)
    accepts the genuine blob and refuses the altered one."""
    d, _ = exported
    e = d / "e"
    (tmp_path / "check.c").write_text(r'''
#include <stdio.h>
#include <stdlib.h>
#include "ank.h"
#include "ank_trust.h"
#include "fg_segment.h"
extern const fg_segment_t ank_segments[];
int main(int argc, char **argv) {
    static uint32_t buf[1 << 16];
    FILE *f = fopen(argv[1], "rb");
    size_t n = fread(buf, 1, sizeof buf, f);
    static const uint8_t unit[16] = {DEVICE_ID};
    const fg_abi_t abi = {ank_ABI_ID, ank_N_FEATURES, 12u, 1u << 16, 4096u, ank_TRUSTED_KEY, ank_BASE_ID, 0u, 0, 0,
                          unit, 0u};
    fg_totals_t t = {0u, 0u, 0u};
    fg_segment_t seg;
    (void)argc;
    fclose(f);
    fg_totals_add_segment(&t, &ank_segments[0]);
    printf("%s\n", fg_status_str(fg_segment_validate((const uint8_t *)buf, (uint32_t)n, &abi, &t, &seg)));
    return 0;
}
''')
    exe = tmp_path / "check"
    device = ",".join(f"0x{b:02x}" for b in seeds.TEST_DEVICE_ID)
    subprocess.run(["gcc", *[f for f in WARNING_FLAGS if f != "-Wconversion"], f"-DDEVICE_ID={device}", "-I", str(e),
                    str(tmp_path / "check.c"),
                    str(e / "ank.c"), str(e / "ank_trust.c"), str(e / "monocypher.c"), "-o", str(exe)], check=True)
    good = e / "ank_blobs" / "segment_0001.fgsb"
    bad = tmp_path / "bad.fgsb"
    data = bytearray(good.read_bytes())
    data[fb.HEADER_SIZE] ^= 1
    bad.write_bytes(fb.reseal(bytes(data)))
    out = [subprocess.run([str(exe), str(p)], capture_output=True, text=True, check=True).stdout.strip()
           for p in (good, bad)]
    assert out == ["OK", "ERR_SIGNATURE"]


def test_inspect_checks_signature_base_and_totals_against_an_export(exported, tmp_path, capsys):
    d, _ = exported
    blob = d / "e" / "ank_blobs" / "segment_0001.fgsb"
    image = tmp_path / "image.bin"
    image.write_bytes(b"".join(p.read_bytes() for p in sorted((d / "e" / "ank_blobs").iterdir())))
    unit = ["--device-id", seeds.TEST_DEVICE_ID.hex()]
    assert main(["inspect", str(image), "--pubkey", str(d / "clinic.pub"), "--base", str(d / "e"), *unit]) == 0
    out = capsys.readouterr().out
    assert "verified" in out and "matches" in out and \
        out.strip().endswith("(signature, unit, base identity, totals, self-tests, whole release)")
    assert main(["inspect", str(image), "--base", str(d / "e"), *unit]) == 0  # key from the export's trust header
    capsys.readouterr()
    assert main(["inspect", str(blob), "--base", str(d / "e"), *unit]) == 2  # blob 1 of 3: not the whole release
    assert "RELEASE" in capsys.readouterr().err
    assert main(["inspect", str(image), "--base", str(d / "e"), "--device-id", seeds.OTHER_DEVICE_ID.hex()]) == 2
    assert "DEVICE" in capsys.readouterr().err
    other = tmp_path / "other"
    assert main(["keygen", "--out", str(other)]) == 0
    assert main(["inspect", str(image), "--pubkey", str(tmp_path / "other.pub"), "--base", str(d / "e"), *unit]) == 2
    assert "KEY" in capsys.readouterr().err
    assert main(["inspect", str(image), "--base", str(d / "e"), "--min-counter", str((3 << 16) + 1), *unit]) == 2
    assert "ROLLBACK" in capsys.readouterr().err
