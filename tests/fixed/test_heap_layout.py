"""The heap layout (forestgen.fixed.heap, fg_heap_sum): the per-tree choice, exact inverse of the
pre-order words, same outputs on every input in Python, C (ASan/UBSan) and on the M4, strict validation
of hand-broken tables, tampering caught."""

import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor

from forestgen.codegen.export import c_words, export_forest, load_export
from forestgen.codegen.harness import build_harness, check_rows
from forestgen.core.errors import ExportError, ModelFormatError, QuantizationError, ToolchainError
from forestgen.fixed.fixedpoint import FixedPointForest, quantize
from forestgen.fixed.heap import HEAP_PAD_F, heap_check, heap_decode, heap_tree_bytes
from forestgen.fixed.nodeword import SegmentTables, encode_nodes
from forestgen.forest.trees import from_sklearn

from helpers import edge_rows, hybrid


@pytest.fixture(scope="module")
def forest():
    """Segment 0: 7 complete-enough depth-6 trees + sparse ones (heap + pair, odd count); segment 1:
    depth-5 trees (odd depth: the pre-root pad) with early leaves (pads)."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(3000, 5)) * [1, 50, 200, 5, 30]
    y = np.sin(X[:, 0]) + X[:, 1] / 50 + 0.1 * rng.normal(size=3000)
    a = RandomForestRegressor(7, max_depth=6, random_state=0).fit(X, y)
    b = RandomForestRegressor(2, max_depth=6, min_samples_leaf=200, random_state=2).fit(X, y)  # sparse: pair
    c = RandomForestRegressor(5, max_depth=5, min_samples_leaf=8, random_state=1).fit(X[:500], y[:500])
    seg0 = [from_sklearn(t) for t in a.estimators_ + b.estimators_]
    model = hybrid([(seg0, 1, "base"), ([from_sklearn(t) for t in c.estimators_], 2, "upd")], X)
    return quantize(model, X_train=X, layout="heap"), X


def test_heap_tables_round_trip_and_walk_like_preorder(forest):
    fp, _ = forest
    assert fp.layouts == ["heap", "heap"]
    t0, t1 = fp.tables
    assert t0.kinds == "h" * 7 + "pp" and t0.heap_depth == 6 and t0.roots.size == 2  # roots: the pair trees only
    d = t1.heap_depth  # odd: 2^d - 1 words + the pre-root pad per tree
    assert d % 2 == 1 and t1.n_heap >= 2 and "p" in t1.kinds and t1.nodes.size > t1.n_heap << d
    assert (t1.nodes[: t1.n_heap << d] & 0xF == HEAP_PAD_F).sum() > t1.n_heap  # early leaves became pads
    pre = fp.with_layout("preorder")
    assert pre.model_hash == fp.model_hash
    for seg, tab in zip(fp.segments, fp.tables):
        heap_check(tab, fp.n_features, "ok")
        nodes, roots = heap_decode(tab)
        np.testing.assert_array_equal(nodes, seg.nodes)
        np.testing.assert_array_equal(roots, seg.roots)
    Xq = edge_rows(fp, np.random.default_rng(1))
    np.testing.assert_array_equal(fp.segment_sums(Xq), pre.segment_sums(Xq))
    np.testing.assert_array_equal(fp.segment_sums(Xq), fp.with_layout("pair").segment_sums(Xq))


def test_heap_choice_is_the_byte_rule_per_tree():
    # a complete depth-2 tree (7 nodes: 4*3 + 2*4 = 20 B <= 28 B) and a depth-2 tree of 5 nodes (20 <= 20 B)
    # are heap trees; a depth-3 path of 7 nodes (4*8 + 2*8 = 48 B > 28 B) stays a pair tree
    full = encode_nodes([4, 2, 0, 0, 2, 0, 0], [0, 1, 0, 0, 2, 0, 0], [5, -3, 1, 2, 7, 3, 4])
    five = encode_nodes([2, 0, 2, 0, 0], [1, 0, 0, 0, 0], [0, 9, 4, 8, 7])
    path = encode_nodes([2, 0, 2, 0, 2, 0, 0], [0, 0, 1, 0, 2, 0, 0], [1, 1, 2, 2, 3, 3, 4])
    words = np.concatenate([full, path, five])
    fp = FixedPointForest.from_words([(words, [0, 7, 14], 1)], [0] * 3, 0, layout="heap")
    tab = fp.tables[0]
    assert FixedPointForest.from_words([(words, [0, 7, 14], 1)], [0] * 3, 0).layouts == ["pair"]  # auto: pair
    assert fp.layouts == ["heap"] and tab.kinds == "hph" and tab.heap_depth == 2
    assert heap_tree_bytes(np.array([2, 3])).tolist() == [20, 48]
    assert fp.table_bytes == 2 * 4 * 3 + 2 * 2 * 4 + 4 * 7 + 4 * 1 + 28  # heap words + leaves, pair words + root
    # no tree complete enough: the pair layout; 16 features: pre-order (slot 15 is the pads')
    assert FixedPointForest.from_words([(path, [0], 1)], [0] * 3, 0, layout="heap").layouts == ["pair"]
    assert FixedPointForest.from_words([(full, [0], 1)], [0] * 16, 0, layout="heap").layouts == ["preorder"]
    with pytest.raises(QuantizationError, match="unknown node layout"):
        FixedPointForest.from_words([(full, [0], 1)], [0] * 3, 0, layout="heaps")


def _broken(tab: SegmentTables, k: int | None = None, word: int | None = None, **changes) -> SegmentTables:
    nodes = tab.nodes.copy()
    if k is not None:
        nodes[k] = word
    fields = dict(layout=tab.layout, nodes=nodes, roots=tab.roots, leaves=tab.leaves, n_heap=tab.n_heap,
                  kinds=tab.kinds, heap_depth=tab.heap_depth)
    return SegmentTables(**{**fields, **changes})


def test_heap_check_refuses_every_broken_table(forest):
    fp, _ = forest
    tab, odd = fp.tables
    w = tab.nodes.astype(np.int64)
    S = 1 << odd.heap_depth  # words per odd-depth tree (with the pre-root)
    pads = np.nonzero((odd.nodes[: odd.n_heap * S] & 0xF) == HEAP_PAD_F)[0]
    pad = int(pads[pads % S != 0][0])  # a pad below an early leaf (not a pre-root)
    ispad = set(pads.tolist())
    under = [p for p in pads.tolist() if p % S > 1 and (p // S) * S + 1 + (p % S - 2) // 2 in ispad]
    assert under, "the fixture needs an early leaf two levels above the leaves"
    cases = {
        "children are not at": (tab, _broken(tab, 3, int(w[3]) + (2 << 20))),
        "feature index": (tab, _broken(tab, 0, (int(w[0]) & ~0xF) | 6)),
        "pad word is not exact": (odd, _broken(odd, pad, int(odd.nodes[pad]) | 0x10)),
        "real node below a pad": (odd, _broken(odd, under[0], (int(odd.nodes[under[0]]) & ~0xF) | 1)),
        "pre-root word": (odd, _broken(odd, 0, int(odd.nodes[0]) + (1 << 20))),
        "kinds": (tab, _broken(tab, kinds="p" + tab.kinds[1:])),
        "leaves": (tab, _broken(tab, leaves=tab.leaves[:-1])),
        "heap depth": (tab, _broken(tab, heap_depth=11)),
        "starts inside the heap words": (tab, _broken(tab, roots=tab.roots - (8 << 8))),
    }
    # a leaf slot below a pad that differs from the leaf it repeats (an unreachable slot)
    tree, q = divmod(pad, S)
    q -= 1  # heap index of the pad in its tree (after the pre-root)
    while q < S - 1:
        q = 2 * q + 2  # rightmost descent below the pad: a slot the walk never reads
    bad = odd.leaves.copy()
    bad[tree * S + q - (S - 1)] += 1
    cases["differs from the leaf it repeats"] = (odd, _broken(odd, leaves=bad))
    heap_check(tab, fp.n_features, "ok")
    heap_check(odd, fp.n_features, "ok")
    for why, (good, bad_tab) in cases.items():
        with pytest.raises(ModelFormatError, match=why):
            heap_check(bad_tab, fp.n_features, "t")
        assert good is not bad_tab


@pytest.mark.target
def test_heap_walk_in_c_is_bit_exact_under_sanitizers_and_tampering_is_caught(forest, tmp_path):
    fp, _ = forest
    res = export_forest(fp, tmp_path / "ok", "hp")
    back = load_export(tmp_path / "ok")
    assert back.layouts == ["heap", "heap"] and back.model_hash == fp.model_hash
    h = build_harness(tmp_path / "ok", "hp", sanitize=True)
    rows = edge_rows(fp, np.random.default_rng(2), n=500)
    result = check_rows("edge", rows, fp, h, sanitize=True)
    assert result.n_rows == rows.shape[0] and result.mismatches == 0 and result.sanitizer_mismatches == 0
    text = res.source.read_text()
    # a changed heap leaf in NAME.c: C != predict_q, and load_export refuses the tables
    leaves = fp.tables[0].leaves
    body = c_words(leaves, "{}", 16)
    assert body in text
    changed = text.replace(body, c_words(leaves[:8] ^ 1, "{}", 16) + ",\n    " + c_words(leaves[8:], "{}", 16), 1)
    (tmp_path / "leaf").mkdir()
    export_forest(fp, tmp_path / "leaf", "hp")
    (tmp_path / "leaf" / "hp.c").write_text(changed)
    bad = build_harness(tmp_path / "leaf", "hp")
    assert check_rows("random", np.random.default_rng(0).integers(-32768, 32768, (4000, 5)).astype(np.int16),
                      fp, bad).mismatches > 0
    with pytest.raises(ExportError):
        load_export(tmp_path / "leaf")
    # a heap word whose child index leaves the table: ASan reports the read
    w0 = int(fp.tables[1].nodes[-1]) if fp.tables[1].roots.size == 0 else int(fp.tables[1].nodes[0])
    good = f"0x{w0:08X}u"
    assert good in text
    oob = f"0x{(w0 & 0xFFFFF) | (0xFFF << 20):08X}u"
    (tmp_path / "oob").mkdir()
    export_forest(fp, tmp_path / "oob", "hp")
    seg1 = text.index("_seg1_nodes[")
    (tmp_path / "oob" / "hp.c").write_text(text[:seg1] + text[seg1:].replace(good, oob, 1))
    asan = build_harness(tmp_path / "oob", "hp", sanitize=True)
    with pytest.raises(ToolchainError, match="AddressSanitizer|runtime error"):
        asan.predict_sanitized(np.zeros((2, 5), np.int16))


@pytest.mark.target
def test_heap_walk_on_the_m4_equals_predict_q_and_its_loop_is_5_instructions_a_step(forest, tmp_path):
    from forestgen.core.paths import runtime_dir
    from forestgen.target import Emulator, build_model_image
    from forestgen.target.walkcode import heap_loops

    fp, _ = forest
    export_forest(fp, tmp_path / "e", "hp")
    image = build_model_image(tmp_path / "e", "hp", tmp_path / "b")
    assert image.bytes_of("hp")["rodata"] == fp.table_bytes  # words, roots, int16 leaves, 28-byte fg_segment_t
    em = Emulator(image, "hp_predict", collect_flash_reads=True)
    Xq = edge_rows(fp, np.random.default_rng(3), n=50)[::5]
    out, stats = em.run(Xq)
    np.testing.assert_array_equal(out, fp.predict_q(Xq))
    # the walk is input-independent: heap trees read d + (d & 1) words and one leaf each, no root word
    reads = np.array([len(s.flash_reads) for s in stats])
    assert reads.min() == reads.max()

    def flat(runtime_dir=None, opt="-Os"):
        return [lp for lp in heap_loops(opt, runtime_dir) if lp.inner_branches == 0 and lp.steps == 4]

    for opt in ("-Os", "-O2"):
        loops = flat(opt=opt)
        assert loops and all(lp.per_step <= 6 for lp in loops), [(lp.per_step, lp.mnemonics) for lp in loops]
    # the count sees a regression: a leaf test per level in the heap loop leaves one flat loop (the pair one)
    text = (runtime_dir() / "fg_runtime.h").read_text()
    step = "(i) = (wi_ + xi_) >> FG_PAIR_L_SHIFT;"
    assert text.count(step) == 1
    (tmp_path / "fg_runtime.h").write_text(text.replace(step, "(i) = ((wi_ & 15u) == 15u) ? (i) : ((wi_ + xi_) >> 20);"))
    assert len(flat(tmp_path)) < len(flat())


@pytest.fixture(scope="module")
def heap_quads(tmp_path_factory):
    """Heap segments whose heap trees cover every n_heap % 4 of the four-tree M4 walk, even and odd depths
    (pre-root pads, early leaves), depth 2 (the portable loop only) and pair trees beside them; plus a model
    of heap trees only (the heap-only walk). Rows: thresholds ±1, int16 extremes, random."""
    from forestgen.codegen.harness import adversarial_rows

    rng = np.random.default_rng(5)
    X = rng.normal(size=(2000, 5)) * [1, 50, 200, 5, 30]
    y = np.sin(X[:, 0]) + X[:, 1] / 50 + 0.1 * rng.normal(size=2000)

    def trees(n, depth, seed, **kw):
        return [from_sklearn(t) for t in
                RandomForestRegressor(n, max_depth=depth, random_state=seed, **kw).fit(X, y).estimators_]

    sparse = trees(2, 6, 9, min_samples_leaf=300)  # pair trees in a heap segment
    mixed = hybrid([(trees(9, 6, 0) + sparse, 1, "d6"), (trees(6, 5, 1, min_samples_leaf=20), 2, "d5"),
                    (trees(7, 3, 2), 1, "d3"), (trees(4, 2, 3), 3, "d2")], X)
    only = hybrid([(trees(8, 4, 4), 1, "d4"), (trees(5, 3, 5), 2, "d3")], X)
    out = {}
    for name, model in (("hq", mixed), ("ho", only)):
        fp = quantize(model, X_train=X, layout="heap")
        export = export_forest(fp, tmp_path_factory.mktemp(name), name).out_dir
        Xq = np.concatenate([adversarial_rows(fp, fp.quantize_inputs(X[:30])),
                             rng.integers(-32768, 32768, (60, 5))]).astype(np.int16)
        out[name] = (fp, Xq, export)
    return out


def _heap_reads(fp) -> int:
    """Flash reads of the heap trees per call: d + (d & 1) node words and one leaf each (both schedules)."""
    return sum(t.n_heap * (t.heap_depth + (t.heap_depth & 1) + 1) for t in fp.tables if t.layout == "heap")


@pytest.mark.target
@pytest.mark.parametrize("name", ["hq", "ho"])
def test_m4_four_tree_heap_walk_equals_predict_q_and_the_portable_walk(heap_quads, name, tmp_path):
    from forestgen.target import Emulator, build_model_image

    from helpers import table_reads

    fp, Xq, export = heap_quads[name]
    tabs = fp.tables
    assert fp.layouts == ["heap"] * len(tabs)
    if name == "hq":
        assert [t.n_heap % 4 for t in tabs] == [1, 2, 3, 0] and [t.heap_depth for t in tabs] == [6, 5, 3, 2]
        assert tabs[0].roots.size == 2 and any((t.nodes[: t.n_heap] & 0xF == HEAP_PAD_F).any() for t in tabs[1:])
    else:
        assert all(t.roots.size == 0 and t.n_heap == s.n_trees for s, t in zip(fp.segments, tabs))
        assert [t.heap_depth for t in tabs] == [4, 3]
    ref = fp.predict_q(Xq)
    extra = {}
    for walk, defines in (("m4", None), ("portable", {"FG_PORTABLE_WALK": ""})):
        img = build_model_image(export, name, tmp_path / walk, defines=defines)
        assert ("fg_heap_sum_m4" in img.symbols) == (walk == "m4")
        assert ("fg_pair_sum_m4" in img.symbols) == (walk == "m4" and name == "hq")  # heap-only: no pair walk
        outs, stats = Emulator(img, f"{name}_predict", collect_flash_reads=True).run(Xq)
        np.testing.assert_array_equal(outs, ref)
        assert np.array_equal(Emulator(img, f"{name}_predict").run(Xq)[0], ref)  # without the read hook too
        reads = np.array([len(s.flash_reads) for s in stats]) - _heap_reads(fp) - table_reads(fp, walk == "m4")
        assert reads.min() == reads.max(), walk  # input-independent
        extra[walk] = int(reads[0])
    assert max(extra.values()) <= 12 * len(tabs), extra  # segment descriptors (a mixed one copied), literals
    if name == "hq":  # the heap-only walk cannot be forced on a model with pair trees
        with pytest.raises(ToolchainError, match="FG_WALK_HEAP_ONLY"):
            build_model_image(export, name, tmp_path / "forced", defines={"FG_WALK_HEAP_ONLY": ""})


@pytest.mark.parametrize("name", ["hq", "ho"])
def test_heap_walks_on_the_host_are_bit_exact_under_sanitizers(heap_quads, name):
    fp, Xq, export = heap_quads[name]
    assert ("#define FG_WALK_HEAP_ONLY" in (export / f"{name}.c").read_text()) == (name == "ho")
    result = check_rows("edge", Xq, fp, build_harness(export, name, sanitize=True), sanitize=True)
    assert result.n_rows == Xq.shape[0] and result.mismatches == 0 and result.sanitizer_mismatches == 0
