"""Cortex-M4 cost of validating an update blob: emulated status == Python, corrupt blobs fail
early, cost grows with nodes and with the signature (small random segments, a few emulated calls)."""

from __future__ import annotations

import struct
import sys

import numpy as np
import pytest

from forestgen.core.errors import ExportError, VerificationError
from forestgen.core.paths import REPO_DIR
from forestgen.target import blobcost as bc
from forestgen.update.blob import (HEADER_SIZE, BaseAbi, LoaderLimits, Status, Totals, Trust, base_identity, check_blob,
                                   export_blobs)

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402


def _forest(update_trees: int, seed: int = 3):
    return seeds.random_forest(seed, n_updates=1, base_trees=4, base_depth=3, update_trees=update_trees,
                               update_depth=5)


KEY = seeds.test_key()


def _trust(fp, **kw) -> Trust:
    return Trust(KEY.public_key, base_identity(fp.segments[:1], BaseAbi.from_forest(fp)), device_id=seeds.TEST_DEVICE_ID,
                 **kw)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    fp = _forest(3)
    blob = export_blobs(fp, tmp_path_factory.mktemp("b"), n_selftest=4, key=KEY, security_counter=1, device_id=seeds.TEST_DEVICE_ID)[0].read_bytes()
    return fp, blob, BaseAbi.from_forest(fp), Totals.of_segments(fp.segments[:1])


@pytest.fixture(scope="module")
def valid(case):
    fp, blob, abi, totals = case
    return bc.measure_validation(blob, abi, totals, trust=_trust(fp), base_segments=fp.segments[:1])


# ------------------------------------------------------------------------------ no toolchain


def test_pack_input_layout(case):
    fp, blob, abi, totals = case
    base = fp.segments[0]
    trust = _trust(fp, min_counter=5)
    buf = bc.pack_input(blob, abi, totals, LoaderLimits(), fp.segments[:1], 16384, trust).tobytes()
    assert len(buf) == 16384
    words = struct.unpack_from("<14I", buf)
    assert words[12:14] == (5, 1) and buf[64:96] == KEY.public_key and buf[96:128] == trust.base_id
    assert words[0] == len(blob) and words[1] == abi.abi_id and words[2] == abi.n_features
    assert words[6:9] == (totals.n_trees, totals.total_weight, totals.leaf_mass)
    assert words[9:12] == (base.nodes.size, base.n_trees, base.weight)
    assert buf[bc.PARAM_BYTES : bc.PARAM_BYTES + len(blob)] == blob
    off = bc.PARAM_BYTES + len(blob)
    assert np.array_equal(np.frombuffer(buf, "<u4", base.nodes.size, off), base.nodes)


def test_bad_arguments_are_clear_errors(case):
    fp, blob, abi, totals = case
    with pytest.raises(ExportError, match=f"at least {HEADER_SIZE} bytes"):
        bc.measure_validation(blob[:10], abi, totals)
    with pytest.raises(ExportError, match="one base segment"):
        bc.measure_validation(blob, abi, totals, base_segments=fp.segments)
    with pytest.raises(ExportError, match="buffer holds 256 B"):
        bc.pack_input(blob, abi, totals, LoaderLimits(), (), 256)
    with pytest.raises(ExportError, match="multiple of 4"):
        bc.loader_bench(66)
    with pytest.raises(ExportError, match="no update segment"):
        bc.update_blobs(seeds.random_forest(1, n_updates=0), KEY)


# ------------------------------------------------------------------------------ emulated


@pytest.mark.target
def test_valid_blob_numbers_are_positive_and_match_python(case, valid):
    _, blob, _, _ = case
    assert valid["status"] == Status.OK and valid["blob_bytes"] == len(blob) and valid["signed"]
    for key in ("instructions", "cycles", "cycles_min", "cycles_5ws", "us", "instructions_per_node"):
        assert valid[key] > 0, key
    assert valid["cycles_min"] <= valid["cycles"] <= valid["cycles_max"] and valid["cycles"] <= valid["cycles_5ws"]
    assert abs(valid["us"] - valid["cycles"] / 168.0) < 1e-6
    lb = valid["loader_bytes"]
    assert lb["validate_code"] > 500 and lb["tables"] >= 64 + 640 and lb["selftest_code"] > 0
    assert lb["monocypher_code"] > 2000 and lb["monocypher_tables"] > 1000
    st = valid["selftest"]
    assert st["status"] == Status.OK and st["n_tests"] == 4 and st["instructions"] > 0
    once = valid["once"]  # the boot's check of an image validated once: everything but the Ed25519 arithmetic
    assert once["status"] == Status.OK and 0 < once["instructions"] < valid["instructions"] / 4


@pytest.mark.target
def test_corrupt_blobs_fail_early_with_the_python_status(case, valid):
    fp, blob, abi, totals = case
    bench = bc.loader_bench(4096)
    trust = _trust(fp)
    node_flip = bc.flip_bit(blob, HEADER_SIZE + 4 * 1, 3)  # a node word: CRC mismatch
    m = bc.measure_validation(node_flip, abi, totals, trust=trust, bench=bench)
    assert m["status"] == Status.CRC and 0 < m["instructions"] < valid["instructions"]
    assert "selftest" not in m
    feature = bc.recrc(bc.flip_bit(blob, HEADER_SIZE + 2, 3))  # root's feature field behind a valid CRC: the signature
    expected = check_blob(feature, abi, totals=totals, trust=trust)
    assert expected == Status.SIGNATURE
    m2 = bc.measure_validation(feature, abi, totals, trust=trust, bench=bench)
    # a bad signature costs one whole verification (its instruction count varies by a few % with the digest,
    # and the keys are drawn per run), then stops: no self-test
    assert m2["status"] == expected and m["instructions"] < m2["instructions"] < 1.1 * valid["instructions"]
    assert "selftest" not in m2
    magic = bc.measure_validation(bc.flip_bit(blob, 0), abi, totals, trust=trust, bench=bench)
    assert magic["status"] == Status.MAGIC and magic["instructions"] < 100


@pytest.mark.target
def test_instructions_grow_with_nodes_and_with_the_signature(tmp_path, valid, case):
    _, _, abi, totals = case
    big = _forest(12)
    unsigned = export_blobs(big, tmp_path, n_selftest=1, security_counter=1, device_id=seeds.TEST_DEVICE_ID)[0].read_bytes()
    m = bc.measure_validation(unsigned, abi, totals, trust=_trust(big, allow_unsigned=True))
    small = bc.measure_validation(export_blobs(_forest(3), tmp_path, n_selftest=1, security_counter=1, prefix="s", device_id=seeds.TEST_DEVICE_ID)[0]
                                  .read_bytes(), abi, totals, trust=_trust(_forest(3), allow_unsigned=True))
    assert m["n_nodes"] > 2 * small["n_nodes"] and m["instructions"] > 2 * small["instructions"]
    signed = export_blobs(big, tmp_path, n_selftest=1, key=KEY, security_counter=1, prefix="k", device_id=seeds.TEST_DEVICE_ID)[0].read_bytes()
    assert bc.measure_validation(signed, abi, totals, trust=_trust(big))["instructions"] > 10 * m["instructions"]


@pytest.mark.target
def test_status_mismatch_is_a_verification_error(case, monkeypatch):
    _, blob, abi, totals = case
    monkeypatch.setattr(bc, "check_blob", lambda *a, **k: Status.CRC)
    with pytest.raises(VerificationError, match="returned OK, Python validate_blob says CRC"):
        bc.measure_validation(blob, abi, totals, trust=_trust(_forest(3)))


@pytest.mark.target
def test_cost_rows_cover_signed_unsigned_and_the_early_stages():
    rows, lb = bc.cost_rows(_forest(3), small_trees=2)
    assert len(rows) == 8 and lb["total"] > 0
    statuses = [r.split(" | ")[4] for r in rows]
    assert statuses == ["OK", "OK", "OK", "CRC", "SIGNATURE", "OK", "OK", "OK"]
    assert "validated once" in rows[2] and "validated once" in rows[7]


def test_loader_footprint_switches():
    """-DFG_NO_DEVICE_MAC leaves BLAKE2b out of the loader (only Ed25519 blobs), -DBLAKE2_NO_UNROLLING keeps it
    smaller: the bench image's flash drops by more than 10 KB either way (docs/blob-format.md "Footprint")."""
    from forestgen.target.blobcost import loader_footprint

    f = loader_footprint()
    shipped, no_mac, small = f.values()
    assert shipped["blake2b"] and not no_mac["blake2b"] and small["blake2b"]
    assert shipped["image_flash"] - no_mac["image_flash"] > 10_000
    assert shipped["image_flash"] - small["image_flash"] > 10_000 and small["image_flash"] > no_mac["image_flash"]
