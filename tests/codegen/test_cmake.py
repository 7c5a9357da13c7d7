"""NAME.cmake: an out-of-tree CMake project includes the export, links NAME::loader (the model, fg_runtime.h, the
update loader, Monocypher, NAME_trust.c) and is cross-built with arm-none-eabi-gcc for the Cortex-M4; the
loader switches (FG_LOADER_DEVICE_MAC=OFF, FG_CRYPTO_NO_UNROLLING=ON) reach the compile and shrink the image."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from forestgen.codegen.export import export
from forestgen.forest.hybrid import HybridForestRegressor

from helpers import tool_or_skip

pytestmark = pytest.mark.target

TOOLCHAIN = """set(CMAKE_SYSTEM_NAME Generic)
set(CMAKE_SYSTEM_PROCESSOR arm)
set(CMAKE_C_COMPILER arm-none-eabi-gcc)
set(CMAKE_TRY_COMPILE_TARGET_TYPE STATIC_LIBRARY)
set(CMAKE_C_FLAGS_INIT "-mthumb -mcpu=cortex-m4 -mfloat-abi=hard -mfpu=fpv4-sp-d16 -Os -ffunction-sections -fdata-sections")
set(CMAKE_EXE_LINKER_FLAGS_INIT "-nostdlib -Wl,--gc-sections")
"""

PROJECT = """cmake_minimum_required(VERSION 3.13)
project(ankle_app C)
include(${FG_EXPORT}/ank.cmake)
add_executable(app main.c)
target_compile_options(app PRIVATE -Wall -Wextra -Werror)
target_link_libraries(app PRIVATE ank::loader gcc)
target_link_options(app PRIVATE -T ${CMAKE_CURRENT_SOURCE_DIR}/app.ld)
"""

MAIN = r"""#include <stddef.h>
#include "ank.h"
#include "ank_trust.h"
#include "fg_segment.h"

void *memset(void *d, int c, size_t n);
void *memcpy(void *d, const void *s, size_t n);
void *memset(void *d, int c, size_t n) { unsigned char *p = d; while (n--) { *p++ = (unsigned char)c; } return d; }
void *memcpy(void *d, const void *s, size_t n)
{ unsigned char *p = d; const unsigned char *q = s; while (n--) { *p++ = *q++; } return d; }

volatile int32_t out;
uint32_t blob[64];      /* written by a transport: its content is unknown here */
uint8_t provision[FG_PROV_SIZE]; /* the unit's provisioning record (device id, board key) */
void reset(void);
void reset(void)
{
    int16_t x[ANK_N_FEATURES] = {0};
    fg_abi_t abi = {ank_ABI_ID, ank_N_FEATURES, 12u, 4096u, 512u, ank_TRUSTED_KEY, ank_BASE_ID, 0u, NULL, NULL, NULL, 0u};
    fg_totals_t t = {0u, 0u, 0u};
    fg_segment_t seg;
    (void)fg_provision_read(provision, FG_PROV_SIZE, &abi);
    out = ank_predict(x) + (int32_t)fg_segment_validate((const uint8_t *)blob, sizeof blob, &abi, &t, &seg);
    for (;;) {
    }
}
extern uint32_t stack_top[];
__attribute__((section(".vectors"), used)) const void *const vectors[2] = {stack_top, (const void *)reset};
"""

LINKER = """MEMORY { FLASH (rx) : ORIGIN = 0x08000000, LENGTH = 1024K  RAM (rwx) : ORIGIN = 0x20000000, LENGTH = 128K }
SECTIONS { .text : { KEEP(*(.vectors)) *(.text*) *(.rodata*) } > FLASH
           .bss (NOLOAD) : { *(.bss*) *(COMMON) } > RAM
           stack_top = ORIGIN(RAM) + LENGTH(RAM); }
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    rng = np.random.default_rng(0)
    X = rng.uniform(-50, 50, (300, 3))
    model = HybridForestRegressor(n_estimators=4, max_depth=4, random_state=0).fit(X, X[:, 0] * 0.02)
    import sys

    from forestgen.core.paths import REPO_DIR

    sys.path.insert(0, str(REPO_DIR))
    from fuzz import seeds

    d = tmp_path_factory.mktemp("cmake_export")
    export(model, d, "ank", key=seeds.test_key())  # a trusted key: the Ed25519 path is reachable
    return d


def _build(exported, tmp_path, *options: str) -> int:
    cmake = tool_or_skip("cmake", "the CMake targets are not built")
    tool_or_skip("arm-none-eabi-gcc", "the CMake targets are not cross-built")
    src, build = tmp_path / "src", tmp_path / "build"
    src.mkdir(parents=True)
    for name, text in (("CMakeLists.txt", PROJECT), ("main.c", MAIN), ("app.ld", LINKER), ("arm.cmake", TOOLCHAIN)):
        (src / name).write_text(text)
    cfg = subprocess.run([cmake, "-S", str(src), "-B", str(build), f"-DCMAKE_TOOLCHAIN_FILE={src / 'arm.cmake'}",
                          f"-DFG_EXPORT={exported}", *options], capture_output=True, text=True)
    assert cfg.returncode == 0, cfg.stdout + cfg.stderr
    made = subprocess.run([cmake, "--build", str(build)], capture_output=True, text=True)
    assert made.returncode == 0, made.stdout + made.stderr
    elf = build / "app"
    head = subprocess.run(["arm-none-eabi-readelf", "-h", str(elf)], capture_output=True, text=True, check=True).stdout
    assert "ARM" in head
    size = subprocess.run(["arm-none-eabi-size", str(elf)], capture_output=True, text=True, check=True).stdout
    return int(size.split("\n")[1].split()[0])


def test_out_of_tree_cmake_project_links_model_and_loader_for_the_m4(exported, tmp_path):
    text = _build(exported, tmp_path / "default")
    no_mac = _build(exported, tmp_path / "nomac", "-DFG_LOADER_DEVICE_MAC=OFF")
    small = _build(exported, tmp_path / "small", "-DFG_CRYPTO_NO_UNROLLING=ON")
    assert text - no_mac > 10_000 and text - small > 10_000  # the switches reach the loader's compile
    syms = subprocess.run(["arm-none-eabi-nm", str(tmp_path / "default" / "build" / "app")], capture_output=True,
                          text=True, check=True).stdout
    assert " ank_predict" in syms and "ank_seg0_nodes" in syms and " crypto_eddsa_check_equation" in syms
