"""Update blobs in the pair and heap layouts (docs/blob-format.md, "Layouts"): the C loader and its
Python mirror accept the exporter's blobs, decode them to the canonical words, run their self-tests in
C, and refuse every hostile table with the same first status (each mutation re-signed)."""

from __future__ import annotations

import struct
import sys

import numpy as np
import pytest

from forestgen.core.paths import REPO_DIR
from forestgen.update import blob as fb
from forestgen.update.abslots import aligned_copy, c_validate, load_lib
from forestgen.update.blob import BaseAbi, LoaderLimits, Status, Totals, check_blob, reseal, validate_blob

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402

S = Status
KEY = seeds.test_key()
TRUST = seeds.small_trust()


@pytest.fixture(scope="module")
def layouts():
    fp = seeds.layout_forest()
    return fp, BaseAbi.from_forest(fp), seeds.layout_blobs()


def both(data: bytes, abi, limits=LoaderLimits()) -> tuple[Status, Status]:
    return check_blob(data, abi, limits, Totals(), TRUST), c_validate(data, abi, limits, Totals(), TRUST)[0]


def test_layout_blobs_are_accepted_decoded_and_self_tested_in_c(layouts):
    fp, abi, blobs = layouts
    ffi, lib = load_lib()
    base = fp.segments[0]
    nodes = ffi.new("uint32_t[]", [int(w) for w in base.nodes])
    roots = ffi.new("uint32_t[]", [int(r) for r in base.roots])
    for name, data in blobs.items():
        k = int(name[-1])
        layout = fp.with_layout("pair" if name.startswith("pair") else "heap").tables[k]
        assert data[fb.HEADER_OFFSETS["layout"]] == {"pair": 1, "heap": 2}[layout.layout]
        assert both(data, abi) == (S.OK, S.OK), name
        info = validate_blob(data, abi, trust=TRUST)
        np.testing.assert_array_equal(info.nodes, fp.segments[k].nodes)  # the canonical words, exactly
        np.testing.assert_array_equal(info.roots, fp.segments[k].roots)
        np.testing.assert_array_equal(info.tables.nodes, layout.nodes)
        # C: the validated segment walked in its layout reproduces the blob's self-tests (base + 1..k needs
        # the updates before k; k = 1 here suffices for both layouts, k = 2 checks the header only)
        if k == 1:
            buf = aligned_copy(ffi, data)
            segs = ffi.new("fg_segment_t[2]")
            segs[0].nodes, segs[0].roots, segs[0].n_nodes = nodes, roots, base.n_nodes
            segs[0].n_trees, segs[0].weight = base.n_trees, base.weight
            tot = ffi.new("fg_totals_t *")
            cabi = fb_cabi(ffi, abi)
            blob = ffi.cast("uint8_t *", buf)
            assert lib.fg_segment_validate(blob, len(data), cabi.c, tot, ffi.addressof(segs[1])) == S.OK
            assert segs[1].layout == {"pair": 1, "heap": 2}[layout.layout] and segs[1].n_heap == layout.n_heap
            w = base.weight * base.n_trees + fp.segments[1].weight * fp.segments[1].n_trees
            assert lib.fg_segment_selftest(blob, segs, 2, w) == S.OK
    # pre-order blobs keep working: the same segment without tables
    x = np.zeros((1, 3), np.int16)
    y = type(fp).from_words(fp.segments[:2], fp.input_frac_bits, fp.leaf_frac_bits).predict_q(x)
    pre = fb.write_segment_blob(fp.segments[1], abi, 1, security_counter=9, base_id=seeds.SMALL_BASE_ID, key=KEY,
                                tests_x=x, tests_y=y, device_id=seeds.TEST_DEVICE_ID)
    assert pre[fb.HEADER_OFFSETS["layout"]] == 0 and both(pre, abi) == (S.OK, S.OK)


def fb_cabi(ffi, abi):
    from forestgen.update.abslots import _CAbi

    return _CAbi(ffi, abi, LoaderLimits(), TRUST)


def _word(data: bytes, off: int, fn) -> bytes:
    b = bytearray(data)
    struct.pack_into("<I", b, off, fn(struct.unpack_from("<I", b, off)[0]) & 0xFFFFFFFF)
    return reseal(bytes(b), KEY)


def _half(data: bytes, off: int) -> bytes:
    """The int16 at off plus one (re-signed)."""
    b = bytearray(data)
    struct.pack_into("<h", b, off, struct.unpack_from("<h", b, off)[0] + 1)
    return reseal(bytes(b), KEY)


def _byte(data: bytes, off: int, value: int) -> bytes:
    b = bytearray(data)
    b[off] = value
    return reseal(bytes(b), KEY)


def test_hostile_layout_tables_are_refused_with_the_same_code_in_c_and_python(layouts):
    fp, abi, blobs = layouts
    heap, pair = blobs["heap2"], blobs["pair1"]
    h = fb.read_header(heap)
    H, n_nodes, n_heap = fb.HEADER_SIZE, h["n_nodes"], h["layout_info"] & 0xFFFF
    tab = fp.tables[2]
    stride = 8  # depth 3: 7 words + the pre-root pad
    n_roots = h["n_trees"] - n_heap
    kinds = H + 4 * (n_nodes + n_roots)
    leaves = kinds + ((h["n_trees"] + 3) & ~3)
    HEADER = fb.HEADER_OFFSETS
    pad_q = next(q for q in range(n_heap * stride) if (tab.nodes[q] & 0xF) == 15 and q % stride)  # not a pre-root
    cases = {
        "layout 3": (_byte(heap, HEADER["layout"], 3), S.VERSION),
        "layout_info on a pair blob": (_word(pair, HEADER["layout_info"], lambda w: 1), S.VERSION),
        "layout_info top byte": (_word(heap, HEADER["layout_info"], lambda w: w | 1 << 24), S.VERSION),
        "no heap tree": (_word(heap, HEADER["layout_info"], lambda w: w & ~0xFFFF), S.LENGTH),
        "heap depth 11": (_word(heap, HEADER["layout_info"], lambda w: (w & 0xFFFF) | 11 << 16), S.LENGTH),
        "more heap trees than trees": (_word(heap, HEADER["layout_info"], lambda w: (w & ~0xFFFF) | 200), S.LENGTH),
        "kinds byte 3": (_byte(heap, kinds, 3), S.ROOT),
        "kinds count": (_byte(heap, kinds, 2 if heap[kinds] == 1 else 1), S.ROOT),
        "pre-root": (_word(heap, H, lambda w: w + (1 << 20)), S.CHILD),
        "heap child index": (_word(heap, H + 4 * 2, lambda w: w + (2 << 20)), S.CHILD),
        "heap feature": (_word(heap, H + 4 * 1, lambda w: (w & ~0xF) | 3), S.FEATURE),
        "pad with c": (_word(heap, H + 4 * pad_q, lambda w: w | 0x10), S.FEATURE),
        "real node below a pad": (_word(heap, H + 4 * 2, lambda w: (w & 0xFFF00000) | 15), S.CHILD),  # node 1 a pad
        # the right leaf slot below the pad (never read by the walk) must still repeat the left one
        "repeated leaf differs": (_half(heap, leaves + 2 * (8 * (pad_q // stride) + 2 * (pad_q % stride - 1) + 2 - 7)),
                                  S.LEAF),
        "heap leaf out of range": (_word(heap, leaves, lambda w: (w & 0xFFFF0000) | ((h["leaf_max"] + 1) & 0xFFFF)),
                                   S.LEAF),
        "pair child index": (_word(pair, H, lambda w: w + (2 << 20)), S.CHILD),
        "pair leaf moves": (_word(pair, H + 4 * 1, lambda w: w ^ (1 << 20)) if (pair[H + 4] & 0xF) == 15 else
                            _word(pair, H + 4 * 2, lambda w: w ^ (1 << 20)), S.CHILD),
        "pair feature": (_word(pair, H, lambda w: (w & ~0xF) | 3), S.FEATURE),
        "pair root levels": (_word(pair, H + 4 * fb.read_header(pair)["n_nodes"], lambda w: w + 2), S.ROOT),
        "pair root start": (_word(pair, H + 4 * fb.read_header(pair)["n_nodes"], lambda w: w + (1 << 8)), S.ROOT),
    }
    assert (tab.nodes[pad_q] & 0xF) == 15
    for why, (data, want) in cases.items():
        assert both(data, abi) == (want, want), why
    # the depth limit applies to heap and pair trees: the device's (header check) and the declared one
    assert both(heap, abi, LoaderLimits(max_depth=4)) == (S.OK, S.OK)
    assert both(heap, abi, LoaderLimits(max_depth=3)) == (S.DEPTH, S.DEPTH)
    assert both(_byte(heap, HEADER["max_depth"], 2), abi) == (S.DEPTH, S.DEPTH)  # heap depth 3 > declared 2
    assert both(_byte(pair, HEADER["max_depth"], 3), abi) == (S.DEPTH, S.DEPTH)  # a depth-4 pair tree


def test_random_mutations_of_layout_blobs_agree_in_c_and_python(layouts):
    fp, abi, blobs = layouts
    rng = np.random.default_rng(0)
    seen = set()
    for it in range(600):
        data = bytearray(blobs[list(blobs)[it % 4]])
        n = len(data) - 68
        for _ in range(int(rng.integers(1, 4))):
            off = int(rng.integers(fb.HEADER_SIZE if it % 8 else 40, n))
            data[off] ^= 1 << int(rng.integers(8))
        data = reseal(bytes(data), KEY)
        py, c = both(data, abi)
        assert py == c, (it, py, c)
        seen.add(py)
    assert {S.CHILD, S.FEATURE, S.ROOT} <= seen, seen  # the mutations reach the layout checks


def test_the_heap_only_loader_refuses_every_blob_the_heap_only_walk_cannot_walk(layouts):
    # -DFG_WALK_HEAP_ONLY links no pair or pre-order walk (fg_runtime.h): the loader built with it accepts
    # only blobs of heap trees alone and refuses pair, mixed heap/pair and pre-order blobs (VERSION)
    fp, abi, blobs = layouts
    for name, data in blobs.items():  # the mixed heap blobs and the pair blobs
        assert c_validate(data, abi, trust=TRUST)[0] == S.OK, name
        assert c_validate(data, abi, trust=TRUST, heap_only=True)[0] == S.VERSION, name
    full = seeds.random_segment(np.random.default_rng(4), 3, 3, 3, 1, p_split=1.0, label="full")
    pure = type(fp).from_words([fp.segments[0], full], fp.input_frac_bits, fp.leaf_frac_bits, layout="heap")
    assert pure.tables[1].n_heap == full.n_trees and pure.tables[1].roots.size == 0
    x = np.random.default_rng(1).integers(-2000, 2001, size=(3, 3))
    made = {lay: fb.write_segment_blob(full, abi, 1, security_counter=9, base_id=seeds.SMALL_BASE_ID, key=KEY,
                                       tests_x=x, tests_y=pure.predict_q(x), tables=tabs, device_id=seeds.TEST_DEVICE_ID)
            for lay, tabs in (("heap", pure.tables[1]), ("preorder", None))}
    assert made["heap"][fb.HEADER_OFFSETS["layout"]] == 2 and made["preorder"][fb.HEADER_OFFSETS["layout"]] == 0
    assert c_validate(made["heap"], abi, trust=TRUST, heap_only=True)[0] == S.OK
    assert c_validate(made["preorder"], abi, trust=TRUST)[0] == S.OK
    assert c_validate(made["preorder"], abi, trust=TRUST, heap_only=True)[0] == S.VERSION
