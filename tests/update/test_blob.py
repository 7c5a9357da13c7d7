"""Update-segment blobs: format round trip, C == Python validation, every bit flip and every
truncation rejected, hostile blobs re-signed with the trusted key and re-checksummed rejected with
the right code (C and Python)."""

from __future__ import annotations

import struct
import sys
import zlib

import numpy as np
import pytest

from forestgen.cli import main
from forestgen.core.errors import ExportError, ForestgenError
from forestgen.core.paths import REPO_DIR
from forestgen.update import blob as fb
from forestgen.update.abslots import aligned_copy, c_crc32, c_validate, load_lib
from forestgen.update.blob import BaseAbi, LoaderLimits, Status, Totals, Trust, check_blob, reseal

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402

S = Status


KEY = seeds.test_key()
TRUST = seeds.small_trust()
DEV = seeds.small_trust(allow_unsigned=True)


def both(data: bytes, abi, limits=LoaderLimits(), totals=Totals(), trust=TRUST) -> tuple[Status, Status]:
    return check_blob(data, abi, limits, totals, trust), c_validate(data, abi, limits, totals, trust)[0]


@pytest.fixture(scope="module")
def small():
    return seeds.small_blob(0)


@pytest.fixture(scope="module")
def small_unsigned():
    return seeds.small_blob(1, signed=False)


# ------------------------------------------------------------------------------ primitives


def test_c_crc32_matches_zlib():
    rng = np.random.default_rng(1)
    for n in (0, 1, 3, 4, 63, 64, 1000):
        msg = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert c_crc32(msg) == zlib.crc32(msg)


def test_status_codes_equal_the_c_values_and_names():
    ffi, lib = load_lib()
    n = len(Status)
    assert [getattr(lib, "FG_OK")] + [getattr(lib, f"FG_ERR_{s.name}") for s in list(Status)[1:]] == list(range(n))
    assert lib.sizeof_fg_status() == 4  # int32_t, whatever the compiler does with enums
    names = [ffi.string(lib.fg_status_str(int(s))).decode() for s in Status]
    assert names == ["OK"] + [f"ERR_{s.name}" for s in list(Status)[1:]]
    assert ffi.string(lib.fg_status_str(n)) == ffi.string(lib.fg_status_str(-1)) == b"ERR_UNKNOWN"


# ------------------------------------------------------------------------------ round trip


def test_roundtrip_fields_arrays_and_totals():
    fp = seeds.random_forest(3, n_features=5, n_updates=1, weights=(3,))
    abi = BaseAbi.from_forest(fp)
    seg = fp.segments[1]
    x = np.arange(10, dtype=np.int16).reshape(2, 5)
    y = np.array([7, -9])
    trust = seeds.trust_for(fp.segments[:1], abi, allow_unsigned=True)
    for key in (None, KEY):
        data = fb.write_segment_blob(seg, abi, 42, security_counter=77, base_id=trust.base_id, key=key,
                                     tests_x=x, tests_y=y, device_id=seeds.TEST_DEVICE_ID, device_class=7, n_blobs=42,
                                     prev_sig=bytes(range(32)))
        base = Totals.of_segments(fp.segments[:1])
        with pytest.raises(fb.BlobError, match="DEVICE"):  # a class-7 blob on a unit of class 0
            fb.validate_blob(data, abi, totals=base, trust=trust)
        class7 = seeds.trust_for(fp.segments[:1], abi, allow_unsigned=True, device_class=7)
        info = fb.validate_blob(data, abi, totals=base, trust=class7)
        assert info.seq == 42 == info.n_blobs and info.weight == 3 and info.n_trees == seg.n_trees
        assert info.header["device_id"] == seeds.TEST_DEVICE_ID and info.header["device_class"] == 7
        assert info.header["prev_sig"] == bytes(range(32)) and fb.link(data) == (data[-68:-36] if key else
                                                                                   data[-4:] + bytes(28))
        assert info.security_counter == 77 and info.signed == (key is not None)
        assert info.header["base_id"] == trust.base_id and info.header["layout"] == 0
        assert np.array_equal(info.nodes, seg.nodes) and np.array_equal(info.roots, seg.roots)
        assert np.array_equal(info.tests_x, x) and np.array_equal(info.tests_y, y)
        assert info.header["max_depth"] == max(fb.tree_depths(seg.nodes, seg.roots))
        assert info.totals == Totals.of_segments(fp.segments)
        assert c_validate(data, abi, totals=base, trust=class7) == (S.OK, info.totals)
        assert c_validate(data, abi, totals=base, trust=trust)[0] == S.DEVICE
        assert len(data) % 4 == 0
        assert info.overhead == fb.HEADER_SIZE + info.sizes["tests"] + (68 if key else 4) == 160 + info.sizes["tests"] + \
            (68 if key else 4)


def test_abi_binds_q_formats_and_features():
    a = BaseAbi(2, (8, 8), 10, ("knee", "ankle"))
    assert a.abi_id == BaseAbi(2, (8, 8), 10, ("knee", "ankle")).abi_id
    others = [BaseAbi(2, (8, 7), 10, ("knee", "ankle")), BaseAbi(2, (8, 8), 11, ("knee", "ankle")),
              BaseAbi(2, (8, 8), 10, ("knee", "hip"))]
    assert len({a.abi_id} | {o.abi_id for o in others}) == 4
    with pytest.raises(ExportError, match="n_features"):
        BaseAbi(17, (8,) * 17, 10)
    with pytest.raises(ExportError, match="input_frac_bits"):
        BaseAbi(2, (8,), 10)
    with pytest.raises(ExportError, match="feature_names"):
        BaseAbi(2, (8, 8), 10, ("a",))


def _write(seg, abi, **kw):
    return fb.write_segment_blob(seg, abi, 1, **{"security_counter": 1, "base_id": seeds.SMALL_BASE_ID,
                                                 "device_id": seeds.TEST_DEVICE_ID, **kw})


def test_writer_refuses_bad_segments_and_tests(small):
    _, abi = small
    seg = seeds.random_segment(np.random.default_rng(0), 2, 2, 3)
    with pytest.raises(ExportError, match="self-tests need"):
        _write(seg, abi, tests_x=np.zeros((2, 4)), tests_y=np.zeros(2))
    with pytest.raises(ExportError, match="int16"):
        _write(seg, abi, tests_x=np.full((1, 3), 40000), tests_y=np.zeros(1))
    with pytest.raises(ExportError, match="signed blob needs self-test"):
        _write(seg, abi, key=KEY)
    with pytest.raises(ExportError, match="security counter"):
        _write(seg, abi, security_counter=0)
    with pytest.raises(ExportError, match="base identity"):
        _write(seg, abi, base_id=b"short")
    with pytest.raises(ExportError, match="names its unit"):
        _write(seg, abi, device_id=bytes(16))
    with pytest.raises(ExportError, match="release of"):
        _write(seg, abi, n_blobs=2, prev_sig=bytes(range(32)))  # seq 1 names no predecessor
    broken = seeds.FixedSegment(seg.nodes, seg.roots[:1], 1, 1)  # one tree spanning two
    with pytest.raises(ExportError, match="pre-order"):
        _write(broken, abi)
    with pytest.raises(ExportError, match="weight"):
        _write(seeds.FixedSegment(seg.nodes, seg.roots, 2, 0), abi)
    wide = seeds.random_segment(np.random.default_rng(0), 2, 2, 16)
    with pytest.raises(fb.BlobError, match="FEATURE"):
        _write(wide, abi)


def test_export_blobs_selftests_are_predict_q_of_each_prefix(tmp_path):
    fp = seeds.random_forest(5, n_updates=3, weights=(1, 2, 5))
    paths = fb.export_blobs(fp, tmp_path, n_selftest=6, key=KEY, security_counter=9, device_id=seeds.TEST_DEVICE_ID)
    assert [p.name for p in paths] == ["segment_0001.fgsb", "segment_0002.fgsb", "segment_0003.fgsb"]
    abi = BaseAbi.from_forest(fp)
    trust = seeds.trust_for(fp.segments[:1], abi)
    totals = Totals.of_segments(fp.segments[:1])
    for k, p in enumerate(paths, start=1):
        info = fb.validate_blob(p.read_bytes(), abi, totals=totals, trust=trust)
        prefix = type(fp).from_words(fp.segments[: k + 1], fp.input_frac_bits, fp.leaf_frac_bits)
        assert np.array_equal(info.tests_y, prefix.predict_q(info.tests_x)) and info.seq == k and info.n_blobs == 3
        assert info.security_counter == 9 and info.signed
        assert info.header["prev_sig"] == (fb.link(paths[k - 2].read_bytes()) if k > 1 else bytes(32))
        totals = info.totals
    assert not list(tmp_path.glob(".*tmp"))
    with pytest.raises(ExportError, match="no update segments"):
        fb.export_blobs(seeds.random_forest(5, n_updates=0), tmp_path, security_counter=1, device_id=seeds.TEST_DEVICE_ID)


def test_base_identity_binds_node_words_roots_weights_and_q_formats():
    fp = seeds.random_forest(5, n_updates=1)
    abi = BaseAbi.from_forest(fp)
    base = fp.segments[0]
    ident = fb.base_identity([base], abi)
    nodes = base.nodes.copy()
    nodes[-1] ^= 1
    others = [fb.base_identity([seeds.FixedSegment(nodes, base.roots, base.n_trees, base.weight)], abi),
              fb.base_identity([seeds.FixedSegment(base.nodes, base.roots, base.n_trees, 2)], abi),
              fb.base_identity([seeds.FixedSegment(base.nodes[:-1], base.roots, base.n_trees, base.weight)], abi),
              fb.base_identity([base], BaseAbi(abi.n_features, (7,) * abi.n_features, abi.leaf_frac_bits)),
              fb.base_identity([base], BaseAbi(abi.n_features, abi.input_frac_bits, abi.leaf_frac_bits + 1))]
    assert len(ident) == 32 and len({ident, *others}) == 6
    assert fb.base_identity([base], abi) == ident


# ------------------------------------------------------------------------------ corruption


@pytest.mark.parametrize("which", ["small", "small_unsigned"])
def test_every_single_bit_flip_is_rejected_identically(which, request):
    data, abi = request.getfixturevalue(which)
    trust = TRUST if which == "small" else DEV
    assert both(data, abi, trust=trust) == (S.OK, S.OK)
    codes = {}
    for bit in range(8 * len(data)):
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        py, c = both(bytes(bad), abi, trust=trust)
        assert py == c != S.OK, (bit, py, c)
        codes[py] = codes.get(py, 0) + 1
    assert sum(codes.values()) == 8 * len(data)
    assert set(codes) <= {S.CRC, S.MAGIC, S.VERSION, S.LENGTH}
    assert codes[S.CRC] > 0.8 * 8 * len(data)


@pytest.mark.parametrize("which", ["small", "small_unsigned"])
def test_every_truncation_and_extension_is_rejected(which, request):
    data, abi = request.getfixturevalue(which)
    trust = TRUST if which == "small" else DEV
    for n in range(len(data)):
        assert both(data[:n], abi, trust=trust) == (S.LENGTH, S.LENGTH), n
    for extra in (b"\0", b"\xff" * 4, data):
        assert both(data + extra, abi, trust=trust) == (S.LENGTH, S.LENGTH)


def test_unsigned_blobs_need_the_dev_build(small_unsigned):
    data, abi = small_unsigned
    assert both(data, abi) == (S.UNSIGNED, S.UNSIGNED)
    assert both(data, abi, trust=DEV) == (S.OK, S.OK)
    signed, _ = seeds.small_blob(1)
    assert both(signed, abi, trust=DEV) == (S.OK, S.OK)  # the dev build still verifies signed blobs
    assert both(reseal(signed[:-70] + bytes([signed[-70] ^ 1]) + signed[-69:]), abi, trust=DEV) == (S.SIGNATURE,) * 2


def test_misaligned_and_null_inputs_are_refused_in_c(small):
    data, abi = small
    ffi, lib = load_lib()
    buf = aligned_copy(ffi, b"\0" + data)
    cabi = ffi.new("fg_abi_t *", [abi.abi_id, 3, 12, 1000, 1000, ffi.NULL, ffi.NULL, 0, ffi.NULL, ffi.NULL, ffi.NULL, 0])
    tot, seg = ffi.new("fg_totals_t *"), ffi.new("fg_segment_t *")
    p = ffi.cast("uint8_t *", buf)
    assert lib.fg_segment_validate(p + 1, len(data), cabi, tot, seg) == S.NULL
    assert lib.fg_segment_validate(ffi.NULL, len(data), cabi, tot, seg) == S.NULL
    assert lib.fg_segment_validate(p + 1, len(data), ffi.NULL, tot, seg) == S.NULL


# ------------------------------------------------------------------------------ hostile blobs


H = fb.HEADER_SIZE


def _field(data: bytes, name: str, value, fmt: str, extra: int = 0) -> bytes:
    b = bytearray(data)
    struct.pack_into("<" + fmt, b, fb.HEADER_OFFSETS[name] + extra, value)
    return bytes(b)


def _node(data: bytes, i: int, r: int | None = None, f: int | None = None, v: int | None = None) -> bytes:
    b = bytearray(data)
    w = struct.unpack_from("<I", b, H + 4 * i)[0]
    r0, f0, v0 = w >> 20, (w >> 16) & 15, w & 0xFFFF
    w = ((r0 if r is None else r) << 20) | ((f0 if f is None else f) << 16) | ((v0 if v is None else v) & 0xFFFF)
    struct.pack_into("<I", b, H + 4 * i, w)
    return bytes(b)


def _root(data: bytes, t: int, value: int) -> bytes:
    n_nodes = struct.unpack_from("<I", data, fb.HEADER_OFFSETS["n_nodes"])[0]
    b = bytearray(data)
    struct.pack_into("<I", b, H + 4 * (n_nodes + t), value)
    return bytes(b)


@pytest.fixture(scope="module")
def hostile_base():
    """A valid blob (3 trees, depth 3, 4 features) + ABI + facts about its first tree."""
    rng = np.random.default_rng(11)
    abi = BaseAbi(4, (8,) * 4, 10)
    while True:  # want a first tree whose root's left child is internal
        seg = seeds.random_segment(rng, 3, 3, 4, weight=2, leaf_abs=2000)
        if seg.nodes[1] >> 20:
            break
    data = fb.write_segment_blob(seg, abi, 1, security_counter=3, base_id=seeds.SMALL_BASE_ID, key=KEY,
                                 tests_x=np.zeros((1, 4)), tests_y=[0], max_depth=3, device_id=seeds.TEST_DEVICE_ID)
    leaves = [i for i, w in enumerate(seg.nodes.tolist()) if w >> 20 == 0]
    return data, abi, seg, leaves


def _hostile_cases(data, abi, seg, leaves):
    n, end0 = len(data), int(seg.roots[1])
    r0 = int(seg.nodes[0]) >> 20
    lmin, lmax = struct.unpack_from("<hh", data, fb.HEADER_OFFSETS["leaf_min"])
    big = _write(seeds.FixedSegment(np.array([0x7FFF, 0x8001], np.uint32), np.array([0, 1], np.uint32), 2, 1), abi,
                 key=KEY, tests_x=np.zeros((1, 4)), tests_y=[0])
    untested = _write(seg, abi, max_depth=3)  # unsigned, no self-tests: made "signed" below
    untested = _field(untested, "sig_kind", 1, "B")[:-4] + bytes(68)
    untested = _field(_field(untested, "total_len", len(untested), "I"), "key_id", KEY.key_id, "8s")
    return {
        "child beyond its tree": (_node(data, 0, r=end0), S.CHILD),
        "child beyond segment": (_node(data, 0, r=4095), S.CHILD),
        "right child == left child (r=1)": (_node(data, 0, r=1), S.CHILD),
        "right child inside left subtree (backward)": (_node(data, 0, r=r0 - 1), S.CHILD),
        "leaf at root leaves nodes unreachable": (_node(data, 0, r=0, f=0, v=0), S.CHILD),
        "root out of range": (_root(data, 2, seg.n_nodes), S.ROOT),
        "roots not increasing (trees overlap)": (_root(data, 2, int(seg.roots[1])), S.ROOT),
        "first root not 0": (_root(data, 0, 1), S.ROOT),
        "feature index == n_features": (_node(data, 0, f=4), S.FEATURE),
        "leaf with a feature field": (_node(data, leaves[0], f=1), S.FEATURE),
        "tree deeper than declared": (_field(data, "max_depth", 2, "B"), S.DEPTH),
        "declared depth above the loader's": (_field(data, "max_depth", 13, "B"), S.DEPTH),
        "leaf above declared max": (_field(data, "leaf_max", lmax - 1, "h"), S.LEAF),
        "leaf below declared min": (_field(data, "leaf_min", lmin + 1, "h"), S.LEAF),
        "leaf_min > leaf_max": (_field(_field(data, "leaf_min", 5, "h"), "leaf_max", 4, "h"), S.LEAF),
        "overflowing weight x leaves": (_field(_field(_field(data, "weight", 0xFFFF, "H"), "leaf_min", -32768, "h"),
                                               "leaf_max", 32767, "h"), S.OVERFLOW),
        "overflowing leaves (65535 x 32767)": (_field(big, "weight", 0xFFFF, "H"), S.OVERFLOW),
        "weight 0": (_field(data, "weight", 0, "H"), S.WEIGHT),
        "n_trees 0": (_field(data, "n_trees", 0, "H"), S.WEIGHT),
        "wrong ABI id": (_field(data, "abi_id", abi.abi_id ^ 1, "I"), S.ABI),
        "wrong n_features": (_field(data, "n_features", 3, "B"), S.ABI),
        "version 1 blob": (_field(data, "version", 1, "H"), S.VERSION),
        "unknown flag": (_field(data, "flags", 3, "B"), S.VERSION),
        "unknown signature kind": (_field(data, "sig_kind", 3, "B"), S.VERSION),
        "local kind on a device without a local key": (_field(data, "sig_kind", 2, "B"), S.KEY),
        "unknown speed band": (_field(data, "band", 3, "B"), S.VERSION),
        "unknown layout (0..2 defined)": (_field(data, "layout", 3, "B"), S.VERSION),
        "non-zero reserved byte": (_field(data, "reserved", 1, "B", extra=1), S.VERSION),
        "origin key id on a clinic blob": (_field(data, "origin_key_id", 1, "B"), S.VERSION),
        "another unit's device id": (_field(data, "device_id", 1, "B", extra=15), S.DEVICE),
        "another device class": (_field(data, "device_class", 5, "I"), S.DEVICE),
        "seq beyond n_blobs": (_field(data, "seq", 2, "I"), S.RELEASE),
        "n_blobs 0": (_field(data, "n_blobs", 0, "H"), S.RELEASE),
        "seq 1 naming a predecessor": (_field(data, "prev_sig", 1, "B"), S.RELEASE),
        "seq 0": (_field(data, "seq", 0, "I"), S.RELEASE),
        "layout_info on a pre-order blob": (_field(data, "layout_info", 1, "I"), S.VERSION),
        "security counter 0": (_field(data, "security_counter", 0, "I"), S.ROLLBACK),
        "segment for another base (re-signed)": (_field(data, "base_id", 1, "B", extra=31), S.BASE),
        "key id of another key": (_field(data, "key_id", KEY.key_id[0] ^ 1, "B"), S.KEY),
        "signed without self-tests": (untested, S.SELFTEST),
        "wrong magic": (b"FGSX" + data[4:], S.MAGIC),
        "total_len != length": (_field(data, "total_len", n + 4, "I") + b"\0\0\0\0", S.LENGTH),
        "header_size wrong": (_field(data, "header_size", 60, "H"), S.LENGTH),
        "payload_len inconsistent": (_field(data, "payload_len", 4 * (seg.n_nodes + 3) - 4, "I"), S.LENGTH),
        "n_nodes inconsistent": (_field(data, "n_nodes", seg.n_nodes + 1, "I"), S.LENGTH),
        "n_tests inconsistent": (_field(data, "n_tests", 2, "H"), S.LENGTH),
        "self-test flag without tests": (_field(_field(data, "n_tests", 0, "H"), "tests_len", 0, "I"), S.LENGTH),
    }


def test_hostile_blobs_resigned_and_rechecksummed_get_the_right_code_in_c_and_python(hostile_base):
    data, abi, seg, leaves = hostile_base
    assert both(data, abi) == (S.OK, S.OK)
    cases = _hostile_cases(data, abi, seg, leaves)
    for name, (bad, want) in cases.items():
        assert both(reseal(bad, KEY), abi) == (want, want), name
        if want not in (S.LENGTH, S.MAGIC, S.VERSION):  # behind the signature: only the key holder gets there
            assert both(reseal(bad), abi)[0] in (S.SIGNATURE, S.KEY), name
    assert len(cases) >= 46


def test_hostile_budgets_and_accumulated_overflow(hostile_base):
    data, abi, seg, _ = hostile_base
    assert both(data, abi, LoaderLimits(max_nodes=seg.n_nodes - 1)) == (S.BUDGET, S.BUDGET)
    assert both(data, abi, LoaderLimits(max_total_trees=10), Totals(n_trees=8)) == (S.BUDGET, S.BUDGET)
    assert both(data, abi, LoaderLimits(max_depth=2)) == (S.DEPTH, S.DEPTH)
    lmax = max(abs(v) for v in struct.unpack_from("<hh", data, fb.HEADER_OFFSETS["leaf_min"]))
    room = (fb.INT32_MAX - 6) // 2 - 6 * lmax  # exactly what still fits with W_before = 0
    assert both(data, abi, totals=Totals(0, 0, room)) == (S.OK, S.OK)
    assert both(data, abi, totals=Totals(0, 0, room + 1)) == (S.OVERFLOW, S.OVERFLOW)


def test_altered_byte_behind_a_valid_crc_is_a_signature_error(small):
    data, abi = small
    for off in (fb.HEADER_OFFSETS["weight"], H + 4, len(data) - 80, len(data) - 40):  # header, node, tests, sig
        bad = bytearray(data)
        bad[off] ^= 0x10
        bad[-4:] = struct.pack("<I", zlib.crc32(bytes(bad[:-4])))
        assert both(bytes(bad), abi) == (S.SIGNATURE, S.SIGNATURE), off


def test_blob_signed_by_another_key_is_refused(small):
    data, abi = small
    other = seeds.other_key()
    assert both(reseal(data, other), abi) == (S.SIGNATURE, S.SIGNATURE)  # claims our key id, other signature
    renamed = reseal(_field(data, "key_id", other.key_id, "8s"), other)
    assert both(renamed, abi) == (S.KEY, S.KEY)
    assert both(renamed, abi, trust=Trust(other.public_key, seeds.SMALL_BASE_ID, device_id=seeds.TEST_DEVICE_ID)) == \
        (S.OK, S.OK)
    assert both(data, abi, trust=Trust(None, seeds.SMALL_BASE_ID, device_id=seeds.TEST_DEVICE_ID)) == (S.KEY, S.KEY)


# ------------------------------------------------------------------------------ CLI


def test_inspect_prints_and_validates(tmp_path, capsys, small):
    data, abi = small
    path = tmp_path / "s.fgsb"
    path.write_bytes(data)
    assert main(["inspect", str(path), "--abi-id", hex(abi.abi_id)]) == 0
    out = capsys.readouterr().out
    seg = seeds.random_segment(np.random.default_rng(0), 2, 2, 3, weight=2, leaf_abs=500)  # what small_blob(0) wrote
    assert f"{seg.n_trees} trees, {seg.n_nodes} nodes" in out and f"weight {seg.weight}" in out
    assert f"ABI {abi.abi_id:#010x}, 3 features" in out and f"{len(data)} bytes" in out
    assert "NOT CHECKED: pass --pubkey" in out and out.strip().endswith("OK (not checked: signature, device, base)")
    assert "seq 1 of 1" in out and f"for unit {seeds.TEST_DEVICE_ID.hex()}, any device class" in out
    path.write_bytes(data[:-1] + bytes([data[-1] ^ 1]))
    assert main(["inspect", str(path)]) == 2
    assert "CRC-32 mismatch" in capsys.readouterr().err
    assert main(["inspect", str(tmp_path / "missing.fgsb")]) == 2
    assert "cannot read" in capsys.readouterr().err
    path.write_bytes(b"")
    assert main(["inspect", str(path)]) == 2
    assert "empty" in capsys.readouterr().err


def test_read_blob_errors_are_forestgen_errors(small):
    data, _ = small
    with pytest.raises(ForestgenError, match="LENGTH"):
        fb.read_blob(data[:10])
    with pytest.raises(fb.BlobError) as exc:
        fb.split_image(data + data[:30])
    assert exc.value.status == S.LENGTH


def test_a_loader_without_the_device_mac_refuses_sealed_blobs_and_keeps_ed25519(tmp_path):
    """-DFG_NO_DEVICE_MAC: a device-sealed blob (sig_kind 2) is FG_ERR_KEY even with a local key configured,
    the clinic's Ed25519 blob still validates; without the switch the sealed blob validates."""
    import subprocess

    from forestgen.core.paths import monocypher_dir, runtime_dir

    signed, abi = seeds.small_blob(4)
    rng = np.random.default_rng(4)
    seg = seeds.random_segment(rng, 2, 2, 3, weight=2, leaf_abs=500)
    key = bytes(range(32))
    sealed = fb.write_segment_blob(seg, abi, 1, security_counter=1, base_id=seeds.SMALL_BASE_ID, local_key=key,
                                   tests_x=rng.integers(-1000, 1001, (2, 3)), tests_y=rng.integers(-500, 501, 2),
                                   device_id=seeds.TEST_DEVICE_ID)
    (tmp_path / "s.bin").write_bytes(sealed)
    (tmp_path / "e.bin").write_bytes(signed)
    pub = ", ".join(str(b) for b in seeds.test_key().public_key)
    bid = ", ".join(str(b) for b in seeds.SMALL_BASE_ID)
    lkey = ", ".join(str(b) for b in key)
    did = ", ".join(str(b) for b in seeds.TEST_DEVICE_ID)
    (tmp_path / "v.c").write_text(f"""#include <stdio.h>
#include "fg_segment.h"
static const uint8_t pub[32] = {{{pub}}}, bid[32] = {{{bid}}}, lkey[32] = {{{lkey}}}, did[16] = {{{did}}};
int main(int argc, char **argv) {{
    static uint32_t buf[4096];
    int k;
    for (k = 1; k < argc; ++k) {{
        FILE *f = fopen(argv[k], "rb");
        size_t n = fread(buf, 1, sizeof buf, f);
        const fg_abi_t a = {{{abi.abi_id}u, 3u, 12u, 4096u, 512u, pub, bid, 0u, lkey, NULL, did, 0u}};
        fg_totals_t t = {{0u, 0u, 0u}};
        fg_segment_t seg;
        fclose(f);
        printf("%s\\n", fg_status_str(fg_segment_validate((const uint8_t *)buf, (uint32_t)n, &a, &t, &seg)));
    }}
    return 0;
}}
""")
    out = {}
    for flag in ([], ["-DFG_NO_DEVICE_MAC"]):
        exe = tmp_path / f"v{len(flag)}"
        subprocess.run(["gcc", "-O1", *flag, "-I", str(runtime_dir()), "-I", str(monocypher_dir()), str(tmp_path / "v.c"),
                        str(monocypher_dir() / "monocypher.c"), "-o", str(exe)], check=True)
        out[bool(flag)] = subprocess.run([str(exe), str(tmp_path / "s.bin"), str(tmp_path / "e.bin")],
                                         capture_output=True, text=True, check=True).stdout.split()
    assert out[False] == ["OK", "OK"] and out[True] == ["ERR_KEY", "OK"]
