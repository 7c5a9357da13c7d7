"""Stack figures that hold for the naked assembly: forestgen.target.stack reads every function's frame from the
linked code; it equals -fstack-usage for compiled functions, gives the naked walks' and fitter loops' own
pushes (the FG_*_STACK_BYTES macros, where -fstack-usage says 0), and the frames of a call chain add up to
the stack the emulator measures. The product firmware's deepest frame is below the MPU's 1 KB stack guard."""

from __future__ import annotations

import re
import subprocess

import numpy as np
import pytest

from forestgen.core.paths import mains_dir, runtime_dir
from forestgen.target.stack import read_stack_usage, stack_frames, worst_stack

from helpers import tool_or_skip

pytestmark = pytest.mark.target


def _macros(header: str) -> dict[str, int]:
    text = (runtime_dir() / header).read_text()
    return {m[1]: int(m[2]) for m in re.finditer(r"#define (FG_\w+)_STACK_BYTES (\d+)u", text)}


def _base(name: str) -> str:
    return re.sub(r"\.\d+$", "", name)


def _check_against_su(frames, su, naked):
    for name, frame in frames.items():
        if name in naked:
            assert su.get(_base(name), (0, ""))[0] == 0, name  # what -fstack-usage says of a naked function
        elif _base(name) in su and su[_base(name)][1] == "static":
            assert frame == su[_base(name)][0], name


@pytest.fixture(scope="module")
def tools():
    tool_or_skip("arm-none-eabi-gcc", "the images are built for the Cortex-M4")
    pytest.importorskip("unicorn")


@pytest.mark.parametrize("layout", ["pair", "heap"])
def test_walk_frames_and_the_measured_stack_of_predict(tools, tmp_path, layout):
    from forestgen.codegen.export import export
    from forestgen.forest.hybrid import HybridForestRegressor
    from forestgen.target.emulator import Emulator
    from forestgen.target.image import build_image

    rng = np.random.default_rng(5)
    X = rng.uniform(-50, 50, (400, 3))
    model = HybridForestRegressor(n_estimators=8, max_depth=5, random_state=0).fit(X, X[:, 0] * 0.02)
    export(model, tmp_path / "e", "ank", layout=layout)
    img = build_image([tmp_path / "e" / "ank.c", mains_dir() / "fg_bench_main.c"], tmp_path / "b",
                      include_dirs=[tmp_path / "e"], extra_cflags=["-fstack-usage"], name="ank",
                      defines={"FG_MODEL_HEADER": '"ank.h"', "FG_MODEL_PREDICT": "ank_predict",
                               "FG_MODEL_N_FEATURES": "ANK_N_FEATURES"})
    frames, su = stack_frames(img), read_stack_usage(tmp_path / "b")
    walk = {"pair": "fg_pair_sum_m4", "heap": "fg_heap_sum_m4"}[layout]
    assert frames[walk] == _macros("fg_runtime.h")[walk.upper()] == 56
    _check_against_su(frames, su, {walk})
    emu = Emulator(img, "ank_predict")
    emu.paint_stack()
    emu.call(np.zeros(emu._input.size // 2, np.int16))  # noqa: SLF001
    chain = worst_stack(img, "ank_predict")  # predict, the C walk of its segments, the naked M4 walk
    assert chain >= frames["ank_predict"] + frames[walk] and emu.stack_used() == chain


def test_fitter_loop_frames_and_the_measured_stack_of_a_fit(tools):
    from forestgen.study.fitcost import fit_bench, measure_m4

    rng = np.random.default_rng(6)
    X = rng.integers(-3000, 3000, (120, 4)).astype(np.int16)
    m = measure_m4(X, rng.integers(-3000, 3000, 120).astype(np.int16), n_trees=4, max_depth=10, max_features=2)
    image, _ = fit_bench()
    frames = stack_frames(image)
    macros = _macros("fg_fit.h")
    for fn in ("fg__fit_gather_t2", "fg__fit_scan_t2", "fg__fit_terms_t2", "fg__fit_split_t2"):
        assert frames[fn] == macros[fn.replace("fg__", "FG_").upper()], fn
    seg = next(v for k, v in frames.items() if k.startswith("fg_fit_segment"))
    deepest_loop = max(frames[f] for f in ("fg__fit_gather_t2", "fg__fit_scan_t2", "fg__fit_terms_t2",
                                           "fg__fit_split_t2"))
    boot = next(v for k, v in frames.items() if k.startswith("fg__fit_bootstrap"))
    chain = worst_stack(image, "fg_fit_bench_run")
    assert chain == frames["fg_fit_bench_run"] + seg + max(deepest_loop, boot)
    # the painted stack reaches it but for the scan's rare 16-byte block (push {r0-r3}, a 96-bit compare)
    assert chain - 16 <= m["stack_bytes"] <= chain


def test_the_product_firmware_frames_fit_in_the_stack_guard(tools, tmp_path):
    """fg_fault.c's 1 KB MPU guard must be larger than any frame, or an overflow could step over it."""
    from forestgen.firmware.qemu import build_example, stage_model
    from forestgen.target.image import Image, _parse_nm, _parse_size_a  # noqa: PLC2701 - the test reads an ELF

    from helpers import base_and_bad_update

    d = base_and_bad_update(tmp_path / "b", tmp_path / "u", "qm", "qupd", n_trees=8)[0]
    model = stage_model(d, "qm", tmp_path / "model")
    elf = build_example(model, "qm", tmp_path / "fw", "stm32f407")
    nm = subprocess.run(["arm-none-eabi-nm", "-S", str(elf)], capture_output=True, text=True, check=True).stdout
    size = subprocess.run(["arm-none-eabi-size", "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    img = Image(elf, _parse_size_a(size), _parse_nm(nm), None)  # type: ignore[arg-type]
    frames = stack_frames(img)
    guard = int(re.search(r"FG_STACK_GUARD_BYTES (\d+)u", (mains_dir().parent / "fg_fault.c").read_text())[1])
    assert guard == 1024 and 0 < max(frames.values()) < guard
    assert 56 in {frames.get("fg_pair_sum_m4"), frames.get("fg_heap_sum_m4")}
