"""C == predict_q, bit for bit: cffi harness, sanitizer build, verify(), forestgen verify."""

from fractions import Fraction

import numpy as np
import pytest

from forestgen import cli
from forestgen.codegen.export import export, export_forest
from forestgen.codegen.harness import adversarial_rows, build_harness, check_rows, verify
from forestgen.core.errors import ToolchainError, VerificationError
from forestgen.fixed.fixedpoint import FixedPointForest, quantize
from forestgen.fixed.nodeword import decode_nodes, encode_nodes

from helpers import gait_like, hybrid, sk_trees


@pytest.fixture(autouse=True, scope="module")
def _cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("FORESTGEN_CACHE", str(tmp_path_factory.mktemp("cache")))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def model():
    X, y = gait_like(400)
    _, base = sk_trees(X, y, n=8, depth=6)
    _, upd = sk_trees(X[:150], y[:150] - 0.3, n=5, depth=9, seed=2)
    return hybrid([(base, 1, "base"), (upd, 2, "update1")], X), X, y


def test_verify_zero_mismatches_and_error_within_bound(model):
    m, X, y = model
    rep = verify(m, X_real=X, y_real=y, n_random=3000)
    counts = {s.name: s.n_rows for s in rep.sets}
    assert counts["real"] == 400 and counts["random"] == 3000 and counts["adversarial"] > 300
    assert rep.mismatches == 0 and rep.within_bound and rep.ok
    assert max(s.max_abs_err for s in rep.sets) <= rep.error_bound
    # the raw-input error recomputed independently: scikit-learn's forests (weights 1 and 2) vs predict_q
    rf_base, _ = sk_trees(X, y, n=8, depth=6)
    rf_upd, _ = sk_trees(X[:150], y[:150] - 0.3, n=5, depth=9, seed=2)
    flt = (8 * rf_base.predict(X) + 2 * 5 * rf_upd.predict(X)) / 18
    fp = quantize(m)
    fixed = fp.dequantize(fp.predict_q(fp.quantize_inputs(X)))
    assert rep.raw_max_abs_err == pytest.approx(np.abs(fixed - flt).max(), rel=1e-9)
    assert rep.raw_mean_abs_err == pytest.approx(np.abs(fixed - flt).mean(), rel=1e-9)
    assert rep.raw_max_abs_err > 0  # raw inputs are rounded to int16 first: some rows change leaf
    ss = np.sum((y - y.mean()) ** 2)
    assert rep.r2_float == pytest.approx(1 - np.sum((y - flt) ** 2) / ss, rel=1e-9)
    assert rep.r2_fixed == pytest.approx(1 - np.sum((y - fixed) ** 2) / ss, rel=1e-9)
    assert "OK: 0 mismatches" in rep.format()
    rep.raise_on_mismatch()


def test_adversarial_rows_cover_every_threshold_at_t_minus_1_t_t_plus_1(model):
    m, X, _ = model
    from forestgen.fixed.fixedpoint import quantize

    fp = quantize(m)
    bases = fp.quantize_inputs(X[:5])
    rows = adversarial_rows(fp, bases).astype(np.int64)
    for seg in fp.segments:
        r, f, v = decode_nodes(seg.nodes)
        for fi, vi in zip(f[r != 0][:50], v[r != 0][:50]):
            for d in (-1, 0, 1):
                assert np.any(rows[:, fi] == vi + d)
    assert rows[-3:].tolist() == [[-32768] * 4, [32767] * 4, [0] * 4]


def test_c_rounding_matches_floor_half_up_for_negative_values_and_ties(tmp_path):
    rng = np.random.default_rng(3)
    segs, acc_w = [], []
    for k in range(3):
        leaves = rng.integers(-50, 50, size=k + 2)
        leaves[0] = -7 if k == 0 else leaves[0]
        # one stump per tree so the leaf depends on x[0] sign: two outputs per model
        nodes = np.concatenate([encode_nodes([2, 0, 0], [0, 0, 0], [0, lv, -lv - 1]) for lv in leaves])
        segs.append((nodes, np.arange(leaves.size) * 3, k + 1))
        acc_w.append((k + 1, leaves))
    fp = FixedPointForest.from_words(segs, [0], 0)
    export_forest(fp, tmp_path, "rnd")
    h = build_harness(tmp_path, "rnd")
    Xq = np.array([[-5], [0], [1], [32767]])
    W = sum(w * lv.size for w, lv in acc_w)
    left = sum(w * int(lv.sum()) for w, lv in acc_w)
    right = sum(w * int((-lv - 1).sum()) for w, lv in acc_w)
    expect = [int(np.floor(Fraction(a, W) + Fraction(1, 2))) for a in (left, left, right, right)]
    assert h.predict_batch(Xq).tolist() == fp.predict_q(Xq).tolist() == expect
    assert h.predict_one([1]) == expect[2]
    # exact ties, negative and positive: two trees, leaves (-3, 0) -> -1.5 -> -1 ; (3, 0) -> 1.5 -> 2
    for leaves, want in [((-3, 0), -1), ((3, 0), 2), ((-5, 0), -2), ((-1, 0), 0), ((-4, -1), -2)]:
        tie = FixedPointForest.from_words([(encode_nodes([0, 0], [0, 0], leaves), [0, 1], 1)], [0], 0)
        name = f"tie{abs(leaves[0])}{abs(leaves[1])}{'n' if leaves[0] < 0 else 'p'}"
        export_forest(tie, tmp_path / name, name)
        assert build_harness(tmp_path / name).predict_batch([[0]]).tolist() == tie.predict_q([[0]]).tolist() == [want]


def test_tampered_c_tables_are_mismatches(model, tmp_path):
    m, X, _ = model
    res = export(m, tmp_path, name="tamp", layout="pair")  # heap tables: tests/fixed/test_heap_layout.py
    fp = res.forest
    text = res.source.read_text()
    words = fp.tables[0].nodes  # the words the C walks (pair layout: a leaf has feature slot 15)
    assert fp.tables[0].layout == "pair"
    leaf = int(np.nonzero((words & 0xF) == 15)[0][0])
    old = f"0x{int(words[leaf]):08X}u"
    new = f"0x{(int(words[leaf]) ^ 0x0100):08X}u"
    res.source.write_text(text.replace(old, new, 1))
    h = build_harness(tmp_path, "tamp")
    result = check_rows("random", np.random.default_rng(0).integers(-32768, 32768, (4000, 4)).astype(np.int16), fp, h)
    assert result.mismatches > 0


def test_sanitizer_build_agrees_and_catches_out_of_bounds_reads(model, tmp_path):
    m, X, _ = model
    rep = verify(m, X_real=X[:50], n_random=500, sanitize=True)
    assert rep.sanitized and all(s.sanitizer_mismatches == 0 for s in rep.sets) and rep.ok
    # pre-order: a word with feature index 15 (> n_features) in a 4-feature model: ASan flags the read of x[15]
    words = encode_nodes([2, 0, 0], [3, 0, 0], [0, 1, 2])
    fp = FixedPointForest.from_words([(words, [0], 1)], [0] * 4, 0, layout="preorder")
    # pair: a root whose child pair (bits 31..20: L = 3) lies just past the 3-node table
    fq = FixedPointForest.from_words([(words, [0], 1)], [0] * 4, 0, layout="pair")
    for k, (f, bad) in enumerate([(fp, int(words[0]) | 0xF0000), (fq, (int(fq.tables[0].nodes[0]) & 0xFFFFF) | (3 << 20))]):
        res = export_forest(f, tmp_path / str(k), "oob")
        good = f"0x{int(f.tables[0].nodes[0]):08X}u"
        res.source.write_text(res.source.read_text().replace(good, f"0x{bad:08X}u"))
        h = build_harness(tmp_path / str(k), "oob", sanitize=True)
        with pytest.raises(ToolchainError, match="AddressSanitizer|runtime error"):
            h.predict_sanitized(np.zeros((2, 4), np.int16))


def test_report_with_mismatches_raises(model):
    m, X, _ = model
    rep = verify(m, n_random=10)
    assert rep.ok and [s.name for s in rep.sets] == ["adversarial", "random"]
    rep.sets[0] = type(rep.sets[0])(**{**rep.sets[0].__dict__, "mismatches": 2})
    with pytest.raises(VerificationError, match="2 mismatches"):
        rep.raise_on_mismatch()


def test_harness_input_errors(model, tmp_path):
    m, _, _ = model
    export(m, tmp_path, name="inp")
    h = build_harness(tmp_path, "inp")
    with pytest.raises(VerificationError, match="4 int16"):
        h.predict_batch(np.zeros((2, 3), np.int16))
    with pytest.raises(VerificationError, match="int16 range"):
        h.predict_batch(np.full((1, 4), 40000))
    with pytest.raises(ToolchainError, match="without sanitize"):
        h.predict_sanitized(np.zeros((1, 4), np.int16))
    with pytest.raises(ToolchainError, match="missing"):
        (tmp_path / "inp.c").unlink()
        build_harness(tmp_path, "inp")


def _model_file(tmp_path):
    from forestgen.data.features import FeatureConfig
    from forestgen.forest.hybrid import HybridForestRegressor
    from forestgen.forest.modelio import save_model

    X, y = gait_like(200)
    model = HybridForestRegressor(n_estimators=6, max_depth=5, random_state=0).fit(X, y)
    cfg = FeatureConfig()
    return save_model(model, tmp_path / "m.fgm", metadata={"feature_names": list(cfg.names),
                                                          "feature_units": list(cfg.units)})


def test_cli_verify_model_file_and_export_dir(tmp_path, capsys):
    path = _model_file(tmp_path)
    assert cli.main(["verify", str(path), "--subject", "2014001", "--random", "500", "--quiet",
                     "--export-dir", str(tmp_path / "e")]) == 0
    out = capsys.readouterr().out
    assert "OK: 0 mismatches" in out and "real rows:" in out and "study4" in out
    assert cli.main(["verify", str(tmp_path / "e"), "--random", "500", "--quiet", "--subject", "2014001"]) == 0
    assert "no float model" in capsys.readouterr().out


def test_cli_verify_exit_1_when_the_runtime_rounds_wrong(tmp_path, capsys):
    path = _model_file(tmp_path)
    assert cli.main(["export", str(path), "--allow-zero-phase", "--out", str(tmp_path / "e"), "--name", "bug"]) == 0
    rt = tmp_path / "e" / "fg_runtime.h"
    rt.write_text(rt.read_text().replace("q -= 1;", "q -= 0;"))  # truncating division: wrong for negatives
    code = cli.main(["verify", str(tmp_path / "e"), "--random", "3000", "--quiet", "--subject", "2014001"])
    captured = capsys.readouterr()
    assert code == 1 and "FAILED" in captured.out and "mismatches between C and predict_q" in captured.err


# ---------------------------------------------------------------- every walk


@pytest.mark.parametrize("walk", ["table", "unrolled", "hybrid"])
def test_every_walk_is_bit_exact_on_real_adversarial_random_rows_and_under_sanitizers(walk, model, tmp_path):
    m, X, y = model
    rep = verify(m, X_real=X, y_real=y, n_random=2000, sanitize=True, walk=walk, export_dir=tmp_path, name="w")
    assert rep.walk == walk and f"walk {walk}" in rep.format()
    assert [s.name for s in rep.sets] == ["real", "adversarial", "random"] and rep.sets[1].n_rows > 300
    assert rep.mismatches == 0 and all(s.sanitizer_mismatches == 0 for s in rep.sets) and rep.ok
    assert f'#define w_WALK "{walk}"' in (tmp_path / "w.h").read_text()


@pytest.mark.parametrize("walk", ["unrolled", "hybrid"])
def test_tampered_unrolled_code_is_a_mismatch(walk, model, tmp_path):
    """The harness runs the if/else code, not the (unused) tables: one changed leaf is caught."""
    m, _, _ = model
    res = export(m, tmp_path, name="tc", walk=walk)
    text = res.source.read_text()
    start = text.index("    s += ", text.index("static int32_t tc_trees0"))
    end = text.index(";", start)
    res.source.write_text(text[:start] + f"    s += {int(text[start + 9:end]) + 1000}" + text[end:])
    h = build_harness(tmp_path, "tc")
    rows = np.random.default_rng(1).integers(-32768, 32768, (4000, 4)).astype(np.int16)
    assert check_rows("random", rows, res.forest, h).mismatches > 0


def test_verify_export_dir_of_another_walk_is_refused(model, tmp_path):
    from forestgen.core.errors import ExportError

    export(model[0], tmp_path, name="model", walk="hybrid")
    assert verify(tmp_path, n_random=100).walk == "hybrid"
    with pytest.raises(ExportError, match="holds a hybrid export, not table; re-export with --walk table"):
        verify(tmp_path, n_random=100, walk="table")
    with pytest.raises(ExportError, match="unknown walk"):
        verify(model[0], n_random=100, walk="fast")


def test_cli_verify_walks(tmp_path, capsys):
    path = _model_file(tmp_path)
    assert cli.main(["verify", str(path), "--walk", "unrolled", "--random", "300", "--quiet", "--subject", "2014001",
                     "--export-dir", str(tmp_path / "e")]) == 0
    out = capsys.readouterr().out
    assert "walk unrolled" in out and "OK: 0 mismatches" in out
    assert cli.main(["verify", str(tmp_path / "e"), "--random", "300", "--quiet", "--subject", "2014001"]) == 0
    assert "walk unrolled" in capsys.readouterr().out
