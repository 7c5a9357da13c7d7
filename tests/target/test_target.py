"""Cortex-M4 target measurement: image build and sizes, emulation == predict_q, counting, cycles, budget."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor

import forestgen
from forestgen.codegen.unrolled import write_unrolled
from forestgen.core.errors import BudgetError, ToolchainError, VerificationError
from forestgen.fixed.nodeword import decode_nodes
from forestgen.target import Emulator, MemoryConfig, build_image, build_model_image, estimate_cycles, find_toolchain
from forestgen.target.cycles import CycleModel, block_cycles, dcache_misses
from forestgen.target.emulator import Block, Insn
from forestgen.target.image import check_tables_in_flash
from forestgen.target.measure import measure, visited_nodes

# Tests that build or emulate an image are marked ``target`` (conftest: skipped without the cross
# toolchain or unicorn, a failure under CI=true); the cycle/cache models and the refusals are pure Python.
from helpers import table_reads


@pytest.fixture(scope="module")
def real_data():
    from forestgen.data.features import FeatureConfig, build_dataset
    from forestgen.data.gait import load_cycles

    ds = build_dataset(load_cycles(), FeatureConfig("study4"))
    test_subject = np.unique(ds.groups)[0]
    return ds, ds.groups != test_subject


@pytest.fixture(scope="module")
def exported(real_data, tmp_path_factory):
    ds, train = real_data
    rf = RandomForestRegressor(n_estimators=12, max_depth=6, random_state=0, n_jobs=1).fit(ds.X[train], ds.y[train])
    out = tmp_path_factory.mktemp("export")
    res = forestgen.export(rf, out, "m4t", X_train=ds.X[train], feature_names=ds.config.names,
                           layout="pair")  # the heap layout on the M4: tests/fixed/test_heap_layout.py
    Xq = res.forest.quantize_inputs(ds.X[~train][::7][:80])
    return out, res.forest, Xq


@pytest.fixture(scope="module")
def image(exported, tmp_path_factory):
    out, _, _ = exported
    return build_model_image(out, "m4t", tmp_path_factory.mktemp("build"))


def visited_nodes_slow(fp, Xq: np.ndarray) -> np.ndarray:
    """Nodes (leaf included) visited per row by the table walk, from the node words."""
    counts = np.zeros(Xq.shape[0], dtype=np.int64)
    for seg in fp.segments:
        r, f, v = decode_nodes(seg.nodes)
        for k, x in enumerate(Xq):
            for root in seg.roots:
                i = int(root)
                counts[k] += 1
                while r[i] != 0:
                    i += 1 if x[f[i]] <= v[i] else int(r[i])
                    counts[k] += 1
    return counts


def test_visited_nodes_is_the_table_walk(exported):
    _, fp, Xq = exported
    np.testing.assert_array_equal(visited_nodes(fp, Xq), visited_nodes_slow(fp, Xq))
    assert visited_nodes(fp, Xq).min() >= fp.n_trees + 1  # a root and at least one more node in some tree


def test_missing_toolchain_names_the_install_command():
    with pytest.raises(ToolchainError, match="apt-get install --no-install-recommends gcc-arm-none-eabi"):
        find_toolchain("no-such-prefix-")


@pytest.mark.target
def test_image_sizes_and_tables_in_flash(image, exported):
    _, fp, _ = exported
    s = image.sections
    assert image.flash_bytes == s[".isr_vector"] + s[".text"] + s[".rodata"] + s.get(".ARM.exidx", 0) + s.get(".data", 0)
    assert image.ram_bytes == s.get(".data", 0) + s.get(".bss", 0) + s[".stack"]
    model = image.bytes_of("m4t")
    assert model["data"] == 0 and model["bss"] == 0
    assert 4 * fp.n_nodes + 4 * fp.n_trees <= model["rodata"] <= fp.table_bytes + 64
    tables = check_tables_in_flash(image, "m4t")
    assert tables and all(0x08000000 <= t.address < 0x08100000 for t in tables)
    assert image.flash_bytes < 4 * fp.n_nodes + 2048  # vectors + startup + walk are small
    assert image.symbol("m4t_predict").address >> 20 == 0x080


@pytest.mark.target
def test_emulated_predict_equals_python_reference(image, exported):
    _, fp, Xq = exported
    em = Emulator(image, "m4t_predict", collect_flash_reads=True)
    out, stats = em.run(Xq)
    np.testing.assert_array_equal(out, fp.predict_q(Xq))
    ins = np.array([s.instructions for s in stats])
    visited = visited_nodes_slow(fp, Xq)
    assert fp.layouts == ["pair"]
    # the pair walk does a fixed number of steps per tree: the same instructions for every input (only the
    # output rounding of a negative sum adds a few), 5.5 per loop step (tests below) plus per-tree work
    assert 0 <= ins.max() - ins.min() <= 4, (ins.min(), ins.max())
    assert np.all(5 * visited <= ins) and np.all(ins <= 14 * visited + 64), (ins.min(), ins.max(), visited.min())
    # the flash data reads are, per tree, its root word, one node word per step and the leaf word, plus a few
    # constant reads (the segment descriptor, literals): recomputed from the roots' level counts
    reads = np.array([len(s.flash_reads) for s in stats])
    extra = reads - table_reads(fp, m4=True)
    assert extra.min() == extra.max() and 0 <= extra[0] <= 8, (reads.min(), extra, fp.n_trees)
    per_node = ins / visited_nodes(fp, Xq)
    assert 5 < per_node.min() <= per_node.max() < 30


@pytest.mark.target
def test_cycle_estimates_are_ordered(image, exported):
    _, _, Xq = exported
    em = Emulator(image, "m4t_predict", collect_flash_reads=True)
    _, st = em.call(Xq[0])
    est = estimate_cycles(em, st, flash_reads=st.flash_reads)
    assert st.instructions <= est.min <= est.typical <= est.max
    code_lines = {line for start, size in st.trace for line in range(start // 16, (start + size - 1) // 16 + 1)}
    assert 0 < est.flash_wait_typical <= 5 * (len(st.flash_reads) + len(code_lines))  # cold caches: each line once
    assert est.us(est.typical) == pytest.approx(est.typical / 168.0)
    bound = estimate_cycles(em, st)
    assert bound.flash_wait_typical == bound.flash_wait_max >= est.flash_wait_typical  # no addresses: all loads miss


@pytest.mark.target
def test_budget_error_names_the_sizes(exported, tmp_path):
    out, fp, _ = exported
    with pytest.raises(BudgetError, match=r"flash needs \d+ B > 2048 B"):
        build_model_image(out, "m4t", tmp_path, memory=MemoryConfig(flash_size=2048))
    with pytest.raises(BudgetError, match="stack_size"):
        MemoryConfig(ram_size=4096, stack_size=4096)


@pytest.mark.target
def test_table_in_ram_is_refused(tmp_path):
    src = tmp_path / "badtab.c"
    src.write_text("#include <stdint.h>\nuint32_t badtab_nodes[4] = {1u, 2u, 3u, 4u};\nint main(void);\n"
                   "int main(void)\n{\n    return (int)badtab_nodes[1];\n}\n")
    img = build_image([src], tmp_path / "b")
    with pytest.raises(BudgetError, match="badtab_nodes .* static const"):
        check_tables_in_flash(img, "badtab")


@pytest.mark.target
def test_compiler_errors_are_reported(tmp_path):
    src = tmp_path / "warn.c"
    src.write_text("int main(void);\nint main(void)\n{\n    unsigned u = 1u;\n    int i = u;\n    return i;\n}\n")
    with pytest.raises(ToolchainError, match="sign-conversion"):
        build_image([src], tmp_path / "b")


@pytest.mark.target
def test_bad_emulator_input(image):
    em = Emulator(image, "m4t_predict")
    with pytest.raises(ToolchainError, match="input buffer holds 4"):
        em.call(np.zeros(3, dtype=np.int16))
    with pytest.raises(ToolchainError, match="not found"):
        Emulator(image, "no_such_function")


@pytest.mark.target
def test_unrolled_variant_is_bit_exact_and_faster(image, exported, tmp_path):
    out, fp, Xq = exported
    src = write_unrolled(fp, tmp_path, "m4t", trees_per_function=5)
    fast = build_model_image(out, "m4t", tmp_path / "b", source=src)
    em_fast, em_table = Emulator(fast, "m4t_predict"), Emulator(image, "m4t_predict")
    y_fast, st_fast = em_fast.run(Xq[:30])
    _, st_table = em_table.run(Xq[:30])
    np.testing.assert_array_equal(y_fast, fp.predict_q(Xq[:30]))
    ratio = np.mean([s.instructions for s in st_table]) / np.mean([s.instructions for s in st_fast])
    assert ratio > 2  # vs the pair-layout table walk (it was > 3 vs the pre-order walk)


def _insn(cls: str, size: int = 2, **kw) -> Insn:
    return Insn(0, size, cls, "", cls, **kw)


def test_cycle_model_rules():
    m = CycleModel()
    # two back-to-back loads pipeline (2 + 1), an ALU op is 1
    assert list(block_cycles(Block(0, 6, (_insn("load", nregs=1), _insn("load", nregs=1), _insn("alu"))), m)) == [4, 4, 5]
    # IT folds behind a 16-bit instruction (0) but costs 1 behind a 32-bit one in the typical case
    assert block_cycles(Block(0, 4, (_insn("alu"), _insn("it"))), m)[1] == 1
    assert block_cycles(Block(0, 6, (_insn("alu", size=4), _insn("it"))), m)[1] == 2
    assert list(block_cycles(Block(0, 2, (_insn("div"),)), m)) == [2, 7, 12]
    assert list(block_cycles(Block(0, 2, (_insn("ldm", nregs=4),)), m)) == [5, 5, 5]


def test_dcache_model_is_lru_of_16_byte_lines():
    base = 0x08000000
    assert dcache_misses([base, base + 4, base + 12, base + 16]) == 2
    lines = [base + 16 * k for k in range(8)]
    assert dcache_misses(lines + lines) == 8  # 8 lines fit
    assert dcache_misses(lines + [base + 16 * 8] + lines) == 8 + 1 + 8  # a 9th line evicts in LRU order


@pytest.mark.target
def test_cli_target_on_export_dir(exported, capsys):
    from forestgen.cli import main

    out, fp, _ = exported
    assert main(["target", str(out), "--rows", "20", "--variant", "all"]) == 0
    text = capsys.readouterr().out
    assert f"{fp.n_nodes} nodes" in text and "[table] flash" in text and "[unrolled] flash" in text
    assert "emulated outputs == predict_q on all 20 rows" in text


def test_cli_target_bad_path(tmp_path, capsys):
    from forestgen.cli import main

    assert main(["target", str(tmp_path / "missing")]) == 2
    assert "neither an export folder nor a model file" in capsys.readouterr().err


# ---------------------------------------------------------------- measure() on every walk


@pytest.fixture(scope="module")
def two_segments(real_data, tmp_path_factory):
    """A base (8 × d6) + one update segment (5 × d8, weight 2) forest on real study4 rows, table export."""
    from forestgen.forest.trees import from_sklearn

    from helpers import hybrid

    ds, train = real_data
    base = RandomForestRegressor(n_estimators=8, max_depth=6, random_state=0, n_jobs=1).fit(ds.X[train], ds.y[train])
    held = np.nonzero(~train)[0][:400]
    upd = RandomForestRegressor(n_estimators=5, max_depth=8, random_state=1, n_jobs=1).fit(ds.X[held], ds.y[held])
    model = hybrid([([from_sklearn(t) for t in base.estimators_], 1, "base"),
                    ([from_sklearn(t) for t in upd.estimators_], 2, "update")], ds.X[train])
    out = tmp_path_factory.mktemp("two")
    res = forestgen.export(model, out, "two")
    return out, res.forest, res.forest.quantize_inputs(ds.X[~train][::11][:20])


@pytest.mark.target
def test_measure_reads_the_walk_from_the_manifest_and_builds_any_other(two_segments, tmp_path):
    from forestgen.codegen.export import export_forest
    from forestgen.target.measure import measure

    out, fp, Xq = two_segments
    table = measure(out, "two", fp, Xq, build_dir=tmp_path / "t")
    upd = fp.segments[1]
    assert table.variant == "table" and table.model_table_bytes >= sum(t.table_bytes for t in fp.tables)
    ms = {"table": table}
    for walk in ("unrolled", "hybrid"):
        export_forest(fp, tmp_path / walk, "two", walk)
        ms[walk] = measure(tmp_path / walk, "two", fp, Xq, build_dir=tmp_path / f"b{walk}")  # == predict_q inside
        assert ms[walk].variant == walk and ms[walk].visited_mean == table.visited_mean
    assert ms["unrolled"].model_table_bytes == 0 and ms["unrolled"].model_code_bytes > 4 * fp.n_nodes
    upd_bytes = fp.tables[1].table_bytes  # its layout's words, roots (and heap leaves)
    assert upd_bytes >= (4 * upd.n_nodes + 4 * upd.n_trees if fp.layouts[1] == "pair" else 0)
    assert upd_bytes <= ms["hybrid"].model_table_bytes <= upd_bytes + 64
    assert ms["unrolled"].instructions_mean < ms["hybrid"].instructions_mean < table.instructions_mean
    again = measure(out, "two", fp, Xq, variant="hybrid", build_dir=tmp_path / "v")  # variant= re-exports
    assert again.instructions_mean == ms["hybrid"].instructions_mean and again.flash_bytes == ms["hybrid"].flash_bytes
    assert (out / "two.json").read_text().count('"walk": "table"') == 1  # the export was not touched


def test_measure_refuses_a_forest_that_is_not_the_exports(two_segments, exported, tmp_path):
    from forestgen.core.errors import ExportError
    from forestgen.target.measure import measure

    out, _, Xq = two_segments
    with pytest.raises(VerificationError, match="the export holds model"):
        measure(out, "two", exported[1], Xq, build_dir=tmp_path)
    with pytest.raises(ExportError, match="unknown walk"):
        measure(out, "two", two_segments[1], Xq, variant="fast", build_dir=tmp_path)


@pytest.mark.target
def test_failing_memory_read_hook_falls_back_only_where_it_is_safe(exported, tmp_path, monkeypatch):
    """unicorn's read hook can fail on unrolled code: unrolled falls back (no data-side flash
    reads), the table walk refuses rather than report cycles without its table reads."""
    from unicorn import UcError

    import forestgen.target.measure as measure_mod

    out, fp, Xq = exported
    real = measure_mod.Emulator

    class HookFails(real):
        def run(self, X):
            if self._collect_reads:
                raise UcError(10)  # UC_ERR_INSN_INVALID, as seen on unrolled images
            return super().run(X)

        def __init__(self, *a, collect_flash_reads=False, **k):
            super().__init__(*a, collect_flash_reads=collect_flash_reads, **k)
            self._collect_reads = collect_flash_reads

    monkeypatch.setattr(measure_mod, "Emulator", HookFails)
    with pytest.warns(UserWarning, match="data-side flash reads assumed none"):
        m = measure(out, "m4t", fp, Xq[:3], variant="unrolled", build_dir=tmp_path / "u")
    assert m.cycles_flash_typical >= m.cycles_typical > 0
    with pytest.raises(VerificationError, match="flash-read hook"):
        measure(out, "m4t", fp, Xq[:3], build_dir=tmp_path / "t")


@pytest.mark.parametrize("opt", ["-Os", "-O2"])
def test_pair_walk_inner_loop_is_at_most_7_instructions_per_tree_step(opt, tmp_path):
    from forestgen.core.paths import runtime_dir
    from forestgen.target.walkcode import pair_loops

    def two_tree_loops(runtime_dir=None):
        return [lp for lp in pair_loops(opt, runtime_dir) if lp.inner_branches == 0 and lp.steps == 4]

    loops = two_tree_loops()
    assert loops and all(lp.per_step <= 7 for lp in loops), [(lp.per_step, lp.mnemonics) for lp in loops]
    # the M4 walk (fg_pair_sum_m4, any -O): four trees x two levels, 5 instructions per step + the counter
    quad = [lp for lp in pair_loops(opt) if lp.steps == 8 and lp.inner_branches == 0]
    assert [lp.instructions for lp in quad] == [42], [lp.mnemonics for lp in quad]
    # the count sees a regression: a step with a leaf test (a branch per level) is no longer a flat 4-step loop
    text = (runtime_dir() / "fg_runtime.h").read_text()
    step = "a = (wa + xa) >> FG_PAIR_L_SHIFT;"
    assert text.count(step) == 2
    (tmp_path / "fg_runtime.h").write_text(text.replace(step, "a = ((wa & 15u) == 15u) ? a : ((wa + xa) >> 20);"))
    assert not [lp for lp in two_tree_loops(tmp_path) if lp.per_step <= 7]


def test_place_ram_copies_tables_at_boot_and_saves_the_flash_wait_states(exported, tmp_path):
    from forestgen.codegen.export import export_forest, ram_segments
    from forestgen.core.errors import ExportError

    _, fp, Xq = exported
    assert ram_segments(fp, "table", "ram:0") == [] and ram_segments(fp, "table", "ram") == [0]
    with pytest.raises(ExportError, match="unknown placement"):
        ram_segments(fp, "table", "ccm")
    res = {p: export_forest(fp, tmp_path / p.replace(":", ""), "m4t", place=p) for p in ("flash", "ram")}
    assert "static FG_MODEL_RAM uint32_t m4t_seg0_nodes" in res["ram"].source.read_text()
    ms = {p: measure(r.out_dir, "m4t", fp, Xq[:20], build_dir=tmp_path / f"b{p}") for p, r in res.items()}
    img = build_model_image(res["ram"].out_dir, "m4t", tmp_path / "img")
    assert not img.memory.in_flash(img.symbols["m4t_seg0_nodes"].address)  # in RAM, and accepted as such
    assert ms["ram"].ram_bytes >= ms["flash"].ram_bytes + 4 * fp.n_nodes
    assert ms["ram"].instructions_mean == ms["flash"].instructions_mean  # same walk, outputs checked by measure
    assert ms["ram"].cycles_flash_typical < ms["flash"].cycles_flash_typical - fp.n_trees  # node reads: no WS


def test_walk_auto_picks_the_fastest_walk_that_fits_and_says_why(exported, tmp_path):
    from forestgen.target.autowalk import WalkBudget, measure_candidates, pick

    _, fp, Xq = exported
    cands = measure_candidates(fp, "m4t", Xq[:6], workdir=tmp_path, layout="pair")
    measured = [c for c in cands if c["us_flash"] is not None]
    assert {(c["walk"], c["place"].split(":")[0]) for c in measured} >= {("table", "flash"), ("table", "ram"),
                                                                         ("unrolled", "flash")}
    # the table walk is measured in the model's layout and in the heap layout too (outputs checked == predict_q)
    assert {(c["place"].split(":")[0], c["layout"]) for c in measured if c["walk"] == "table"} == \
        {("flash", "pair"), ("ram", "pair"), ("flash", "heap"), ("ram", "heap")}
    heap = next(c for c in measured if (c["walk"], c["place"], c["layout"]) == ("table", "flash", "heap"))
    pair = next(c for c in measured if (c["walk"], c["place"], c["layout"]) == ("table", "flash", "pair"))
    assert "heap" in heap["layouts"] and heap["model_bytes"] != pair["model_bytes"]
    roomy = pick(cands, WalkBudget(flash_bytes=1 << 20, latency_us=1e4))
    best = min(measured, key=lambda c: c["us_flash"])
    assert (roomy.walk, roomy.place, roomy.layout) == (best["walk"], best["place"], best["layout"])
    assert "fastest that fits" in roomy.why and roomy.to_manifest()["layout"] == best["layout"]
    table = next(c for c in measured if (c["walk"], c["place"]) == ("table", "flash"))
    # a flash budget that only the tables meet: the table walk, and every other candidate says "flash"
    tight = pick(cands, WalkBudget(flash_bytes=table["model_bytes"], latency_us=1e4))
    assert tight.walk == "table" and tight.layout in ("pair", "heap")
    assert all("flash" in c["verdict"] for c in tight.candidates if c["us_flash"] is not None and not c["fits"])
    none = pick(cands, WalkBudget(flash_bytes=1 << 20, latency_us=0.01))
    assert none.walk is None and "no walk/layout/placement meets both budgets" in none.why
    assert any(line.startswith("picked:") for line in roomy.lines()) and none.lines()[-1].startswith("nothing fits")


@pytest.fixture(scope="module")
def quads(tmp_path_factory):
    """Pair-layout segments of 7, 6, 5 and 4 trees (every n % 4 of the four-tree M4 walk), mixed depths (groups
    whose two pairs walk different level counts) and single-leaf trees, with edge rows (thresholds ±1, extremes)."""
    from forestgen.codegen.export import export_forest
    from forestgen.codegen.harness import adversarial_rows
    from forestgen.fixed.fixedpoint import quantize

    rng = np.random.default_rng(3)
    X = rng.normal(size=(400, 5)) * [1, 50, 200, 5, 30]
    y = np.sin(X[:, 0]) + X[:, 1] / 50 + 0.1 * rng.normal(size=400)
    rfs = [RandomForestRegressor(7, max_depth=9, min_samples_leaf=12, random_state=0).fit(X, y),
           RandomForestRegressor(6, max_depth=3, min_samples_leaf=40, random_state=1).fit(X, y),
           RandomForestRegressor(5, max_depth=5, random_state=2).fit(X, y),
           RandomForestRegressor(4, max_depth=4, random_state=3).fit(X, np.full(400, 0.5))]  # one leaf each
    fp = quantize(rfs, X_train=X, layout="pair")  # the pair walk (auto would take the complete segment as heap)
    out = tmp_path_factory.mktemp("quads")
    export_forest(fp, out, "quad")
    base = fp.quantize_inputs(X[:40])
    Xq = np.concatenate([adversarial_rows(fp, base), rng.integers(-32768, 32768, (60, 5))]).astype(np.int16)
    return out, fp, Xq



@pytest.mark.target
def test_m4_four_tree_walk_equals_predict_q_and_the_portable_walk(quads, tmp_path):
    out, fp, Xq = quads
    levels = [(t.roots & 0xFF).astype(np.int64) for t in fp.tables]
    assert fp.layouts == ["pair"] * 4 and [lv.size % 4 for lv in levels] == [3, 2, 1, 0]
    assert any(lv[g] != lv[g + 2] for lv in levels for g in range(0, lv.size - 3, 4))  # pairs of unequal depth
    ref = fp.predict_q(Xq)
    extra = {}
    for walk, defines in (("m4", None), ("portable", {"FG_PORTABLE_WALK": ""})):
        img = build_model_image(out, "quad", tmp_path / walk, defines=defines)
        assert ("fg_pair_sum_m4" in img.symbols) == (walk == "m4")
        outs, stats = Emulator(img, "quad_predict", collect_flash_reads=True).run(Xq)
        np.testing.assert_array_equal(outs, ref)
        assert np.array_equal(Emulator(img, "quad_predict").run(Xq)[0], ref)  # without the read hook too
        reads = np.array([len(s.flash_reads) for s in stats]) - table_reads(fp, walk == "m4")
        assert reads.min() == reads.max(), walk  # input-independent: fixed level counts
        extra[walk] = int(reads[0])
    assert extra["m4"] == extra["portable"] <= 8 * len(fp.segments), extra  # segment descriptors, literals
