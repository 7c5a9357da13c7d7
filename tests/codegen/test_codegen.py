"""C export: files, names, strict compiles (host + Cortex-M4), speed, refusals, atomicity."""

import json
import subprocess

import numpy as np
import pytest
from sklearn.ensemble import GradientBoostingRegressor, RandomForestRegressor

from forestgen import cli
from forestgen.codegen.export import export, load_export, validate_name
from forestgen.core.cbuild import WARNING_FLAGS
from forestgen.core.errors import ExportError, QuantizationError
from forestgen.core.paths import runtime_dir

from helpers import gait_like, hybrid, leaf_tree, sk_trees

ARM = ["arm-none-eabi-gcc", "-mthumb", "-mcpu=cortex-m4", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-Os", "-c"]


@pytest.fixture(scope="module")
def small():
    X, y = gait_like(300)
    _, trees = sk_trees(X, y, n=6, depth=5)
    _, upd = sk_trees(X[:100], y[:100], n=4, depth=7, seed=1)
    return hybrid([(trees, 1, "base"), (upd, 3, "update 1 */")], X), X


def _compile(cmd_prefix, out_dir, name, tmp_path):
    cmd = [*cmd_prefix, *WARNING_FLAGS, "-pedantic", "-I", str(out_dir), str(out_dir / f"{name}.c"),
           "-o", str(tmp_path / f"{name}.o")]
    if "-c" not in cmd:
        cmd.insert(1, "-c")
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_export_writes_header_source_runtime_and_manifest(small, tmp_path):
    model, X = small
    res = export(model, tmp_path / "out", name="ankle", feature_names=["hip_angle", "knee_velocity", "shank_velocity",
                                                                     "hip_velocity"])
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "ankle.c", "ankle.cmake", "ankle.h", "ankle.json", "ankle_trust.c", "ankle_trust.h", "fg_runtime.h", "fg_segment.h",
        "fg_sha512.h",
        "monocypher.c", "monocypher.h", "monocypher_LICENSE.txt"]
    assert sorted(p.name for p in res.files) == sorted(p.name for p in (tmp_path / "out").iterdir())
    h, c = res.header.read_text(), res.source.read_text()
    fp = res.forest
    for macro, value in [("N_FEATURES", "4u"), ("N_TREES", "10u"), ("N_NODES", f"{fp.n_nodes}u"),
                         ("TOTAL_WEIGHT", "18u"), ("OUTPUT_FRAC_BITS", str(fp.output_frac_bits)),
                         ("FEATURE_1_FRAC_BITS", str(fp.input_frac_bits[1]))]:
        assert f"#define ankle_{macro} {value}" in h and f"#define ANKLE_{macro} {value}" in h
    assert "#ifndef ANKLE_H" in h and "int32_t ankle_predict(const int16_t *features);" in h
    assert "knee_velocity [deg/s]" in h
    assert 'segment 1 "update 1 * /": 4 trees' in c and "weight 3" in c
    assert "static const uint32_t ankle_seg1_nodes[" in c
    m = json.loads(res.manifest.read_text())
    assert m["model_hash"] == fp.model_hash and m["bytes_per_node"] == 4 and m["n_trees"] == 10
    assert [s["n_trees"] for s in m["segments"]] == [6, 4] and m["rounding_rule"].startswith("y = floor(")
    assert m["features"][0]["name"] == "hip_angle" and m["forestgen_version"]
    assert res.runtime.read_text() == (runtime_dir() / "fg_runtime.h").read_text()
    from forestgen.update.blob import BaseAbi

    assert f"#define ankle_ABI_ID 0x{BaseAbi.from_forest(fp).abi_id:08X}u" in h
    again = load_export(tmp_path / "out")
    assert again.model_hash == fp.model_hash
    np.testing.assert_array_equal(again.predict_q(fp.quantize_inputs(X)), fp.predict_q(fp.quantize_inputs(X)))


@pytest.mark.target
def test_generated_c_compiles_strict_on_host_and_cortex_m4(small, tmp_path):
    model, _ = small
    export(model, tmp_path, name="m4model")
    _compile(["gcc"], tmp_path, "m4model", tmp_path)
    _compile(ARM, tmp_path, "m4model", tmp_path)


def test_800_tree_export_compiles(tmp_path):
    """800 trees export and compile (their speed is measured in benchmarks/bench_tooling.py, not here)."""
    X, y = gait_like(400)
    _, base = sk_trees(X, y, n=100, depth=6)
    _, upd = sk_trees(X[:200], y[:200], n=100, depth=10, seed=1)
    model = hybrid([(base, 1, "base")] + [(upd, 1, f"u{k}") for k in range(7)], X)
    res = export(model, tmp_path, name="big")
    assert res.forest.n_trees == 800
    _compile(["gcc", "-O2"], tmp_path, "big", tmp_path)


@pytest.mark.parametrize("name", ["1abc", "int", "a-b", "fg_model", "", "_x", "x" * 41, "static"])
def test_bad_names_are_refused(name):
    with pytest.raises(ExportError):
        validate_name(name)


def test_out_that_is_a_file_is_refused(small, tmp_path):
    f = tmp_path / "file"
    f.write_text("keep")
    with pytest.raises(ExportError, match="not a directory"):
        export(small[0], f)
    assert f.read_text() == "keep"


def test_failed_exports_leave_no_partial_files(tmp_path):
    X = np.zeros((2, 1))
    target = tmp_path / "out"
    with pytest.raises(QuantizationError, match="accumulator"):
        export(hybrid([([leaf_tree(1.0)] * 200, 60000, "heavy")], X), target, leaf_frac_bits=14)
    assert not target.exists() or not any(target.iterdir())
    target.mkdir(exist_ok=True)
    (target / "model.c").write_text("old")
    with pytest.raises(QuantizationError):
        export(hybrid([([leaf_tree(np.nan)], 1, "nan")], X), target)
    assert [p.name for p in target.iterdir()] == ["model.c"] and (target / "model.c").read_text() == "old"


def test_export_refusals(tmp_path):
    X, y = gait_like(100)
    with pytest.raises(ExportError, match="unsupported estimator"):
        export(GradientBoostingRegressor(n_estimators=2).fit(X, y), tmp_path, input_frac_bits=[0] * 4)
    with pytest.raises(ExportError, match="empty model"):
        export([], tmp_path)
    with pytest.raises(QuantizationError, match="17 features"):
        Xw = np.random.default_rng(0).normal(size=(50, 17))
        export(RandomForestRegressor(2, max_depth=2).fit(Xw, Xw[:, 0]), tmp_path, X_train=Xw)
    rf = RandomForestRegressor(2, max_depth=2).fit(X, y)
    with pytest.raises(QuantizationError, match="X_train"):
        export(rf, tmp_path)
    assert export(rf, tmp_path, X_train=X).forest.n_trees == 2


def test_tampered_export_is_detected_on_load(small, tmp_path):
    res = export(small[0], tmp_path, name="t")
    text = res.source.read_text()
    first = text.index("0x", text.index("_nodes["))
    res.source.write_text(text[:first] + "0x0000FFFFu" + text[first + 11:])
    with pytest.raises(ExportError, match="do not match the manifest hash|does not decode in its manifest's layout"):
        load_export(tmp_path)


def test_cli_export(tmp_path, capsys):
    from forestgen.forest.hybrid import HybridForestRegressor
    from forestgen.forest.modelio import save_model

    X, y = gait_like(200)
    model = HybridForestRegressor(n_estimators=5, max_depth=4, random_state=0).fit(X, y)
    path = save_model(model, tmp_path / "m.fgm", metadata={"feature_names": ["a", "b", "c", "d"],
                                                        "feature_units": ["deg", "deg/s", "deg/s", "deg/s"]})
    assert cli.main(["export", str(path), "--allow-zero-phase", "--out", str(tmp_path / "e"), "--name", "ank"]) == 0
    assert "exported 5 trees" in capsys.readouterr().out
    assert json.loads((tmp_path / "e/ank.json").read_text())["features"][1]["unit"] == "deg/s"
    assert cli.main(["export", str(path), "--allow-zero-phase", "--out", str(tmp_path / "e"), "--name", "int"]) == 2
    assert "C keyword" in capsys.readouterr().err
    assert cli.main(["export", str(path), "--allow-zero-phase", "--out", str(tmp_path / "e2"), "--input-frac-bits", "1,x"]) == 2
    assert cli.main(["export", str(path), "--allow-zero-phase", "--out", str(tmp_path / "e3"), "--input-frac-bits", "8,5,5,6"]) == 0
    assert json.loads((tmp_path / "e3/model.json").read_text())["features"][0]["frac_bits"] == 8


def test_runtime_node_helpers_match_the_architecture_formula_and_python(tmp_path):
    from forestgen.fixed.nodeword import encode_nodes

    src = tmp_path / "nodes.c"
    src.write_text(
        '#include <stdio.h>\n#include "fg_runtime.h"\n'
        "int main(void) {\n"
        "    uint32_t v, bad = 0u;\n"
        "    for (v = 0u; v < 65536u; ++v) {\n"
        "        uint32_t w = FG_NODE_WORD(4095u, 15u, v);\n"
        "        int32_t ref = (int32_t)(w & 0xFFFFu) - (int32_t)((w & 0x8000u) << 1);\n"
        "        if (fg_node_value(w) != ref || fg_node_offset(w) != 4095u || fg_node_feature(w) != 15u) bad++;\n"
        "    }\n"
        "    printf(\"%u %08X\\n\", (unsigned)bad, (unsigned)FG_NODE_WORD(17, 3, -5));\n"
        "    return bad != 0u;\n}\n"
    )
    exe = tmp_path / "nodes"
    subprocess.run(["gcc", *WARNING_FLAGS, "-I", str(runtime_dir()), str(src), "-o", str(exe)], check=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == "0" and int(out[1], 16) == int(encode_nodes([17], [3], [-5])[0])


def test_cli_export_blob_writes_one_blob_per_update_segment(tmp_path, capsys):
    from forestgen.forest.hybrid import HybridForestRegressor
    from forestgen.forest.modelio import save_model
    from forestgen.forest.policies import policy_from_spec
    from forestgen.update.blob import BaseAbi, Status, check_blob, read_blob

    X, y = gait_like(400)
    model = HybridForestRegressor(n_estimators=4, max_depth=4, update_n_estimators=3, update_max_depth=5,
                                  policy=policy_from_spec("always"), random_state=0).fit(X, y)
    model.adapt(X[:200], y[:200] + 0.2)
    path = save_model(model, tmp_path / "m.fgm")
    unit = bytes.fromhex("f0e1d2c3b4a5968778695a4b3c2d1e0f")
    assert cli.main(["export", str(path), "--allow-zero-phase", "--out", str(tmp_path / "e"), "--name", "ab", "--blob",
                     "--device-id", unit.hex()]) == 0
    assert "UNSIGNED" in capsys.readouterr().out
    blobs = sorted((tmp_path / "e" / "ab_blobs").iterdir())
    assert [b.name for b in blobs] == ["segment_0001.fgsb"]
    fp = load_export(tmp_path / "e")
    from forestgen.update.blob import Trust, base_identity

    dev = Trust(None, base_identity(fp.segments[:1], BaseAbi.from_forest(fp)), allow_unsigned=True, device_id=unit)
    data = blobs[0].read_bytes()
    assert check_blob(data, BaseAbi.from_forest(fp), trust=dev) == Status.OK
    assert check_blob(data, BaseAbi.from_forest(fp)) == Status.UNSIGNED
    h = read_blob(data).header
    assert (h["seq"], h["n_trees"], h["n_nodes"], h["weight"]) == (1, 3, fp.segments[1].n_nodes, 1)
    assert check_blob(data[:-1] + bytes([data[-1] ^ 1]), BaseAbi.from_forest(fp), trust=dev) != Status.OK


@pytest.mark.target
def test_firmware_including_model_and_update_loader_compiles_strict(small, tmp_path):
    """A firmware TU that includes NAME.h, NAME_trust.h and the shipped loader (fg_segment.h,
    fg_sha512.h, Monocypher) builds warning-free; so does the shipped monocypher.c, same flags."""
    model, _ = small
    export(model, tmp_path, name="fw")
    (tmp_path / "use.c").write_text(
        '#include "fw.h"\n#include "fw_trust.h"\n#include "fg_segment.h"\n'
        "fg_status_t use_loader(const uint8_t *blob, uint32_t len, fg_totals_t *t, fg_segment_t *seg);\n"
        "fg_status_t use_loader(const uint8_t *blob, uint32_t len, fg_totals_t *t, fg_segment_t *seg) {\n"
        "    static const uint8_t unit[16] = {1u};\n"
        "    const fg_abi_t abi = {fw_ABI_ID, fw_N_FEATURES, 12u, 4096u, 512u, fw_TRUSTED_KEY, fw_BASE_ID, 0u, 0,\n"
        "                          0, unit, 0u};\n"
        "    return fg_segment_validate(blob, len, &abi, t, seg);\n}\n"
    )
    for cc in (["gcc"], ARM):
        for src in ("use.c", "fw_trust.c", "monocypher.c"):
            cmd = [*cc, *WARNING_FLAGS, "-pedantic", "-c", str(tmp_path / src), "-o", str(tmp_path / "x.o")]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            assert proc.returncode == 0, proc.stderr


# ---------------------------------------------------------------- walks: table, unrolled, hybrid

WALKS = ("table", "unrolled", "hybrid")


@pytest.fixture(scope="module")
def walk_exports(small, tmp_path_factory):
    """The small two-segment model exported with each walk (name 'ankle')."""
    model, _ = small
    return {w: export(model, tmp_path_factory.mktemp(w), name="ankle", walk=w) for w in WALKS}


def test_every_walk_has_the_same_header_api_and_records_its_walk(walk_exports, small):
    _, X = small
    table = walk_exports["table"]
    api = lambda h: [ln for ln in h.splitlines() if ln.startswith("#define ANKLE_") and "EXPORT_ID" not in ln]
    macros = api(table.header.read_text())
    fp = table.forest
    upd = fp.segments[1]
    resident = {"table": fp.table_bytes, "unrolled": 0, "hybrid": fp.tables[1].table_bytes + 28}
    assert fp.tables[1].table_bytes == (4 * upd.n_nodes + 4 * upd.n_trees if fp.layouts[1] == "pair" else
                                        4 * fp.tables[1].nodes.size + 4 * upd.n_trees + 2 * fp.tables[1].leaves.size)
    for walk, res in walk_exports.items():
        h, c = res.header.read_text(), res.source.read_text()
        assert res.walk == walk and f'#define ankle_WALK "{walk}"' in h
        assert "int32_t ankle_predict(const int16_t *features);" in h
        assert api(h) == macros  # the export id differs per walk: NAME.c of one walk refuses NAME.h of another
        m = json.loads(res.manifest.read_text())
        assert m["walk"] == walk and m["code_bytes"] is None and "after compiling" in m["sizes_note"]
        assert m["resident_table_bytes"] == resident[walk] and m["model_hash"] == fp.model_hash
        assert load_export(res.out_dir).model_hash == fp.model_hash  # tables always rebuildable
        assert c.count("static int32_t ankle_trees") == {"table": 0, "unrolled": 2, "hybrid": 1}[walk]  # if/else
        assert ("fg_forest_predict(" in c) == (walk == "table") and ("fg_segment_sum(" in c) == (walk == "hybrid")


@pytest.mark.parametrize("walk", WALKS)
def test_every_walk_compiles_strict_pedantic_with_and_without_tables_and_gnu_extensions(walk, walk_exports, tmp_path):
    out = walk_exports[walk].out_dir
    for extra in ([], ["-DANKLE_WITH_SEGMENTS"]):
        _compile(["gcc", *extra], out, "ankle", tmp_path)
    # a non-GNU compiler sees neither the asm barrier nor the GCC pragmas (-U__GNUC__ emulates one)
    _compile(["gcc", "-U__GNUC__"], out, "ankle", tmp_path)
    pre = subprocess.run(["gcc", "-E", "-P", "-U__GNUC__", "-I", str(out), str(out / "ankle.c")],
                         capture_output=True, text=True, check=True).stdout
    assert "__asm__" not in pre and "pragma GCC" not in pre
    gnu = subprocess.run(["gcc", "-E", "-P", "-I", str(out), str(out / "ankle.c")],
                         capture_output=True, text=True, check=True).stdout
    assert ("__asm__" in gnu) == ("ankle_segments" not in gnu) == (walk != "table")  # tables only on request


@pytest.mark.target  # the cross toolchain: skipped with the install hint, a failure under CI=true (conftest)
@pytest.mark.parametrize("walk", WALKS)
def test_every_walk_compiles_strict_pedantic_for_the_cortex_m4(walk, walk_exports, tmp_path):
    for extra in ([], ["-DANKLE_WITH_SEGMENTS"]):
        _compile([*ARM, *extra], walk_exports[walk].out_dir, "ankle", tmp_path)


@pytest.mark.parametrize("walk", ["unrolled", "hybrid"])
def test_with_segments_defines_tables_equal_to_the_code(walk, walk_exports, tmp_path):
    """-DANKLE_WITH_SEGMENTS: ankle_segments walked by fg_forest_predict == ankle_predict on random rows."""
    out = walk_exports[walk].out_dir
    src = tmp_path / "both.c"
    src.write_text(
        '#include <stdio.h>\n#include "ankle.h"\n'
        "int main(void) {\n"
        "    uint32_t k, s = 12345u, bad = 0u;\n"
        "    int16_t x[ankle_N_FEATURES];\n"
        "    for (k = 0u; k < 20000u; ++k) {\n"
        "        uint32_t j;\n"
        "        for (j = 0u; j < ankle_N_FEATURES; ++j) {\n"
        "            s = s * 1103515245u + 12345u;\n"
        "            x[j] = (int16_t)((int32_t)((s >> 8) & 0xFFFFu) - 32768);\n"
        "        }\n"
        "        if (fg_forest_predict(ankle_segments, ankle_N_SEGMENTS, ankle_TOTAL_WEIGHT, x) != ankle_predict(x)) {\n"
        "            bad++;\n"
        "        }\n"
        "    }\n"
        '    printf("%u\\n", (unsigned)bad);\n'
        "    return bad != 0u;\n}\n")
    exe = tmp_path / "both"
    subprocess.run(["gcc", *WARNING_FLAGS, "-O1", "-DANKLE_WITH_SEGMENTS", "-I", str(out), str(out / "ankle.c"),
                    str(src), "-o", str(exe)], check=True)
    assert subprocess.run([str(exe)], capture_output=True, text=True).stdout.strip() == "0"
    # without the macro the tables are not part of the program: using them is a compile error
    proc = subprocess.run(["gcc", *WARNING_FLAGS, "-c", "-I", str(out), str(src), "-o", str(tmp_path / "n.o")],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "ankle_segments" in proc.stderr


def test_bad_walk_and_trees_per_function_are_refused(small, tmp_path):
    from forestgen.codegen.export import export_forest

    with pytest.raises(ExportError, match="unknown walk 'fast'; choose one of table, unrolled, hybrid"):
        export(small[0], tmp_path / "w", walk="fast")
    assert not (tmp_path / "w").exists()
    fp = export(small[0], tmp_path / "ok").forest
    with pytest.raises(ExportError, match="trees_per_function must be an integer >= 1"):
        export_forest(fp, tmp_path / "t", "m", walk="unrolled", trees_per_function=0)


def test_cli_export_walks(tmp_path, capsys):
    from forestgen.forest.hybrid import HybridForestRegressor
    from forestgen.forest.modelio import save_model

    X, y = gait_like(200)
    path = save_model(HybridForestRegressor(n_estimators=5, max_depth=4, random_state=0).fit(X, y), tmp_path / "m.fgm")
    for walk in WALKS:
        assert cli.main(["export", str(path), "--allow-zero-phase", "--out", str(tmp_path / walk), "--walk", walk]) == 0
        out = capsys.readouterr().out
        assert f"{walk} walk" in out and json.loads((tmp_path / walk / "model.json").read_text())["walk"] == walk
        assert ("MODEL_WITH_SEGMENTS" in out) == (walk != "table")
    with pytest.raises(SystemExit):
        cli.main(["export", str(path), "--allow-zero-phase", "--out", str(tmp_path / "x"), "--walk", "fast"])
    assert "invalid choice: 'fast'" in capsys.readouterr().err
