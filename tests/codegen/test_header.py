"""The self-describing NAME.h: compiles as C99/C11/C++11/C++17 (gcc, g++) and for the Cortex-M4 with
clang; its macros, read back by a program compiled as C and as C++, equal the manifest; the
integer input conversion equals the exact rounding rule; predict_checked checks lengths."""

import json
import subprocess
from fractions import Fraction

import numpy as np
import pytest

from forestgen.codegen.export import export
from forestgen.core.cbuild import WARNING_FLAGS
from forestgen.forest.hybrid import HybridForestRegressor

from helpers import tool_or_skip

WARN = [f for f in WARNING_FLAGS if not f.startswith("-std=")] + ["-Wpedantic"]  # the project flags, any -std
C_STDS = ["c99", "c11"]
CXX_STDS = ["c++11", "c++17"]
NAME = "ank"
# (v, den) pairs for FROM_SCALED: ties, int32 extremes, the overflow guard, invalid dens
SCALED = [(0, 1000), (1, 1000), (-1, 1000), (1953, 1000), (-1953, 1000), (12345, 1000), (-12345, 1000),
          (5, 2), (-5, 2), (7, 2), (1, 65535), (2**31 - 1, 1), (-(2**31), 1), (2**31 - 1, 65535),
          (-(2**31), 65535), (65535, 1), (-65536, 1), (3, 0), (3, 65536)]
DOUBLES = [0.0, 0.5, -0.5, 1.25, -1.25, 12.3456, -99.99, 1e9, -1e9]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-20, 40, 400), rng.uniform(-400, 400, 400), rng.uniform(-300, 300, 400)]
    y = 0.01 * X[:, 0] + 0.001 * X[:, 1] + 0.05 * rng.normal(size=400)
    model = HybridForestRegressor(n_estimators=4, max_depth=4, random_state=0).fit(X, y)
    out = {}
    for walk in ("table", "unrolled"):
        d = tmp_path_factory.mktemp(walk)
        res = export(model, d, NAME, walk=walk, feature_names=["thigh_angle", "knee velocity", "2nd"],
                     feature_units=["deg", "deg/s", "N·m"])
        out[walk] = (d, json.loads((d / f"{NAME}.json").read_text()), res.forest)
    return out


def _run(cmd, cwd=None):
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    assert proc.returncode == 0, f"{' '.join(map(str, cmd))}\n{proc.stderr}"
    return proc.stdout


def _readback_source(manifest) -> str:
    """A C/C++ program printing every self-describing macro as one JSON object."""
    p, lines = NAME, []
    for f in manifest["features"]:
        i = f["index"]
        lines.append(f'  printf("{{\\"index\\": %u, \\"name\\": \\"%s\\", \\"unit\\": \\"%s\\", \\"q\\": \\"%s\\", '
                     f'\\"frac\\": %d, \\"min_q\\": %d, \\"max_q\\": %d, \\"min\\": %.17g, \\"max\\": %.17g, ", '
                     f'(unsigned){p}_FEATURE_{f["ident"]}, {p}_FEATURE_{i}_NAME, {p}_FEATURE_{i}_UNIT, '
                     f'{p}_FEATURE_{i}_Q, {p}_FEATURE_{i}_FRAC_BITS, {p}_FEATURE_{i}_TRAIN_MIN_Q, '
                     f'{p}_FEATURE_{i}_TRAIN_MAX_Q, {p}_FEATURE_{i}_TRAIN_MIN, {p}_FEATURE_{i}_TRAIN_MAX);')
        scaled = ", ".join(f"(int){p}_FEATURE_{i}_FROM_SCALED({v if v != -(2**31) else '(-2147483647 - 1)'}, {d}u)"
                           for v, d in SCALED)
        lines.append(f'  printf("\\"scaled\\": [{", ".join(["%d"] * len(SCALED))}], ", {scaled});')
        dbl = ", ".join(f"(int){p}_FEATURE_{i}_FROM_DOUBLE({v!r})" for v in DOUBLES)
        lines.append(f'  printf("\\"double\\": [{", ".join(["%d"] * len(DOUBLES))}]}}%s", {dbl}, '
                     f'{i} + 1 < (int){p}_N_FEATURES ? ", " : "");')
    rows = "\n".join(lines)
    return f"""#include <stdio.h>
#include "{NAME}.h"
int main(void)
{{
  int16_t x[{p}_N_FEATURES] = {{0}};
  int32_t y = 7, y_ref = {p}_predict(x);
  const int s_null = (int){p}_predict_checked(NULL, {p}_N_FEATURES, &y);
  const int s_ynull = (int){p}_predict_checked(x, {p}_N_FEATURES, NULL);
  const int s_short = (int){p}_predict_checked(x, {p}_N_FEATURES - 1u, &y);
  const int y_untouched = (y == 7);
  const int s_ok = (int){p}_predict_checked(x, {p}_N_FEATURES, &y);
  printf("{{\\"status\\": [%d, %d, %d, %d], \\"y_untouched\\": %d, \\"y_ok\\": %d, ",
         s_null, s_ynull, s_short, s_ok, y_untouched, (int)(y == y_ref));
  printf("\\"output_q\\": \\"%s\\", \\"output_unit\\": \\"%s\\", \\"output_one\\": %ld, \\"nm\\": %.17g, ",
         {p}_OUTPUT_Q, {p}_OUTPUT_UNIT, (long){p}_OUTPUT_ONE, {p}_OUTPUT_TO_NM_DOUBLE({p}_OUTPUT_ONE, 70.5));
  printf("\\"features\\": [");
{rows}
  printf("]}}\\n");
  return 0;
}}
"""


def _round_half_even_sat(num: Fraction) -> int:
    return int(min(32767, max(-32768, round(num))))  # round() of a Fraction: ties to even


def _expected(manifest, fp):
    feats = []
    for f in manifest["features"]:
        fb = f["frac_bits"]
        scaled = [0 if not 1 <= d <= 65535 else _round_half_even_sat(Fraction(v * 2**fb, d)) for v, d in SCALED]
        double = []
        for v in DOUBLES:
            t = v * 2.0**fb
            double.append(32767 if t >= 32767 else -32768 if t <= -32768 else int(t + 0.5 if t >= 0 else t - 0.5))
        feats.append({"index": f["index"], "name": f["name"].replace("·", "."), "unit": f["unit"].replace("·", "."),
                      "q": f["q_format"], "frac": fb, "min_q": f["train_min_q"], "max_q": f["train_max_q"],
                      "min": f["train_min"], "max": f["train_max"], "scaled": scaled, "double": double})
    of = manifest["output_frac_bits"]
    return {"status": [1, 1, 2, 0], "y_untouched": 1, "y_ok": 1, "output_q": f"Q{31 - of}.{of}",
            "output_unit": manifest["target"]["unit"].replace("·", "."), "output_one": 2**of, "nm": 70.5,
            "features": feats}


def test_manifest_carries_the_training_range_in_both_forms(exported):
    _, manifest, fp = exported["table"]
    feats = manifest["features"]
    assert [f["ident"] for f in feats] == ["THIGH_ANGLE", "KNEE_VELOCITY", "2ND_2"]
    lo = np.array([f["train_min"] for f in feats])
    assert np.array_equal(lo, fp.ir.feature_min)
    assert [f["train_min_q"] for f in feats] == fp.quantize_inputs(lo)[0].tolist()


@pytest.mark.parametrize("walk", ["table", "unrolled"])
def test_macros_read_back_equal_the_manifest_in_c_and_cxx(exported, walk, tmp_path):
    d, manifest, fp = exported[walk]
    src = tmp_path / "readback.c"
    src.write_text(_readback_source(manifest))
    obj = tmp_path / f"{NAME}.o"
    _run(["gcc", "-std=c99", *WARN, "-I", str(d), "-c", str(d / f"{NAME}.c"), "-o", str(obj)])
    expected = _expected(manifest, fp)
    builds = [["gcc", f"-std={s}", "-x", "c"] for s in C_STDS] + [["g++", f"-std={s}", "-x", "c++"] for s in CXX_STDS]
    for k, build in enumerate(builds):
        exe = tmp_path / f"readback{k}"
        _run([*build, *WARN, "-I", str(d), str(src), "-x", "none", str(obj), "-o", str(exe)])
        got = json.loads(_run([str(exe)]))
        assert got == expected, build


@pytest.mark.parametrize("std", C_STDS)
def test_generated_source_compiles_strictly_as_c(exported, std, tmp_path):
    for d, _, _ in exported.values():
        _run(["gcc", f"-std={std}", *WARN, "-I", str(d), "-c", str(d / f"{NAME}.c"), "-o", str(tmp_path / "m.o")])


def test_fg_q16_from_scaled_is_exact_for_every_frac_bits(tmp_path, exported):
    d = exported["table"][0]
    vals = [0, 1, -1, 3, -3, 5, -5, 999, -1000, 1500, -2500, 32767, -32768, 65535, 2**20 + 7, -(2**24) - 1,
            2**31 - 1, -(2**31)]
    dens = [1, 2, 3, 10, 1000, 4096, 65535]
    cases = [(v, den, f) for v in vals for den in dens for f in range(16)]
    body = "\n".join(f"  printf(\"%d\\n\", (int)fg_q16_from_scaled({v if v != -(2**31) else '(-2147483647 - 1)'}, "
                     f"{den}u, {f}u));" for v, den, f in cases)
    src = tmp_path / "q16.c"
    src.write_text(f'#include <stdio.h>\n#include "fg_runtime.h"\nint main(void)\n{{\n{body}\n  return 0;\n}}\n')
    exe = tmp_path / "q16"
    _run(["gcc", "-std=c99", *WARN, "-O1", "-fsanitize=undefined", "-fno-sanitize-recover=all", "-I", str(d),
          str(src), "-o", str(exe)])
    got = [int(v) for v in _run([str(exe)]).split()]
    want = [_round_half_even_sat(Fraction(v * 2**f, den)) for v, den, f in cases]
    assert got == want


def _clang_or_skip() -> str:
    return tool_or_skip("clang", "the thumbv7em compile is not checked")


@pytest.mark.parametrize("std", C_STDS)
def test_header_and_source_compile_for_cortex_m4_with_clang(exported, std, tmp_path):
    clang = _clang_or_skip()
    device = tmp_path / "device.c"
    device.write_text(f"""#include "{NAME}.h"
int32_t fg_device_step(const int16_t *raw_mdeg, int32_t *y);
int32_t fg_device_step(const int16_t *raw_mdeg, int32_t *y)
{{
    int16_t x[{NAME}_N_FEATURES];
    uint32_t i;
    for (i = 0u; i < {NAME}_N_FEATURES; ++i) {{
        x[i] = {NAME}_FEATURE_0_FROM_SCALED((int32_t)raw_mdeg[i], 1000u);
    }}
    return (int32_t){NAME}_predict_checked(x, {NAME}_N_FEATURES, y);
}}
""")
    target = ["--target=thumbv7em-none-eabihf", "-mcpu=cortex-m4", "-ffreestanding", "-Os", f"-std={std}"]
    for d, _, _ in exported.values():
        for src in (d / f"{NAME}.c", device):
            _run([clang, *target, *WARN, "-I", str(d), "-c", str(src), "-o", str(tmp_path / "x.o")])


def test_fg_q16_from_scaled_status_reports_saturation_and_range(tmp_path, exported):
    """The conversion with a status: FG_OK in range, FG_ERR_OVERFLOW (13) with the saturated value when
    v / den rounds outside int16 (the tie at +32767.5 rounds to even 32768: saturated; -32768.5 to -32768:
    not), FG_ERR_RANGE (29) with 0 for a den outside 1..65535 or frac_bits > 15."""
    d = exported["table"][0]
    cases = [(1953, 1000, 8), (32767, 1, 0), (32768, 1, 0), (-32768, 1, 0), (-32769, 1, 0), (65535, 2, 0),
             (-65537, 2, 0), (-65539, 2, 0), (2**31 - 1, 1, 15), (5, 0, 4), (5, 65536, 4), (5, 1, 16)]
    body = "\n".join(f"  s = fg_q16_from_scaled_status({v if v != -(2**31) else '(-2147483647 - 1)'}, {den}u, {f}u, &q);"
                     f' printf("%d %d\\n", (int)s, (int)q);' for v, den, f in cases)
    (tmp_path / "st.c").write_text(f'#include <stdio.h>\n#include "fg_runtime.h"\nint main(void)\n{{\n  int16_t q = 7;\n'
                                   f'  fg_status_t s;\n{body}\n  printf("%d\\n", (int)fg_q16_from_scaled_status(1, 1u, 0u, NULL));\n'
                                   f'  return 0;\n}}\n')
    exe = tmp_path / "st"
    _run(["gcc", "-std=c99", *WARN, "-O1", "-fsanitize=undefined", "-fno-sanitize-recover=all", "-I", str(d),
          str(tmp_path / "st.c"), "-o", str(exe)])
    out = _run([str(exe)]).split("\n")
    got = [tuple(int(x) for x in line.split()) for line in out[: len(cases)]]
    assert got == [(0, 500), (0, 32767), (13, 32767), (0, -32768), (13, -32768), (13, 32767), (0, -32768),
                   (13, -32768), (13, 32767), (29, 0), (29, 0), (29, 0)]
    assert int(out[len(cases)]) == 1  # FG_ERR_NULL


def test_header_states_conventions_pipeline_and_contexts(exported):
    d, manifest, _ = exported["table"]
    h = (d / f"{NAME}.h").read_text()
    assert "sign: net ankle moment, + plantar flexion" in h
    assert "thigh_angle [deg] Q" in h and "0 = vertical" in h
    assert "Feature pipeline" in h and "reentrant, safe from an ISR" in h
    assert f"{NAME}_FEATURE_0_FROM_SCALED_STATUS" in h


def test_runtime_version_is_checked_at_compile_time(exported, tmp_path):
    d = exported["table"][0]
    old = tmp_path / "old"
    old.mkdir()
    (old / "fg_runtime.h").write_text((d / "fg_runtime.h").read_text().replace("#define FG_RUNTIME_VERSION 3u",
                                                                               "#define FG_RUNTIME_VERSION 2u"))
    for f in (f"{NAME}.h", f"{NAME}.c"):
        (old / f).write_text((d / f).read_text())
    proc = subprocess.run(["gcc", "-std=c99", "-I", str(old), "-c", str(old / f"{NAME}.c"), "-o", str(tmp_path / "m.o")],
                          capture_output=True, text=True, cwd=old)
    assert proc.returncode != 0 and "needs fg_runtime.h version 3" in proc.stderr


def test_trust_header_declares_and_one_source_defines(exported, tmp_path):
    """NAME_trust.h holds no data (two translation units include it and link: one definition, in NAME_trust.c)."""
    d = exported["table"][0]
    import re

    assert not re.search(r"\] = \{", (d / f"{NAME}_trust.h").read_text())
    for k in (1, 2):
        (tmp_path / f"u{k}.c").write_text(f'#include "{NAME}_trust.h"\nconst uint8_t *u{k}(void);\n'
                                          f'const uint8_t *u{k}(void) {{ return {NAME}_BASE_ID; }}\n')
    (tmp_path / "m.c").write_text("#include <stdint.h>\nconst uint8_t *u1(void);\nconst uint8_t *u2(void);\n"
                                  "int main(void) { return u1() == u2() ? 0 : 1; }\n")
    exe = tmp_path / "t"
    _run(["gcc", "-std=c99", *WARN, "-I", str(d), str(tmp_path / "u1.c"), str(tmp_path / "u2.c"), str(tmp_path / "m.c"),
          str(d / f"{NAME}_trust.c"), "-o", str(exe)])
    assert subprocess.run([str(exe)]).returncode == 0
