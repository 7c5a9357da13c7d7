"""The option bytes a production STM32F4 image sets (firmware_sim/fg_stm32f4_protect.c, docs/trust.md), run on
a register model on the host: read-out protection, write protection, hardware watchdog, brown-out level,
the OTP lock check, idempotence, the level-2 guard. Nothing here runs on a real part."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from forestgen.core.cbuild import WARNING_FLAGS
from forestgen.core.paths import firmware_dir, runtime_dir

RESET_OPTCR = 0x0FFFAAED  # RM0090: RDP 0xAA (level 0), nWRP all 1, nRST_STDBY/STOP 1, WDG_SW 1, BOR_LEV 11, OPTLOCK

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "fg_stm32f4_protect.h"
int main(int argc, char **argv) {
    fg_stm32f4_flash_t fl = {0u, 0u, 0u, 0u, 0u, 0u};
    uint8_t lock[16];
    unsigned i;
    fg_status_t st;
    fl.optcr = (uint32_t)strtoul(argv[1], NULL, 0);
    fl.sr = (uint32_t)strtoul(argv[2], NULL, 0);
    for (i = 0u; i < 16u; ++i) {
        lock[i] = (uint8_t)((strtoul(argv[3], NULL, 0) >> i) & 1u ? 0x00u : 0xFFu); /* bit i set: block i locked */
    }
    st = fg_stm32f4_protect(&fl, lock, (uint32_t)strtoul(argv[4], NULL, 0), (uint32_t)strtoul(argv[5], NULL, 0),
                            0x7u);
    printf("%d 0x%08x 0x%08x\n", (int)st, (unsigned)fl.optcr, (unsigned)fl.optkeyr);
    (void)argc;
    return 0;
}
"""


@pytest.fixture(scope="module")
def protect(tmp_path_factory):
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc not installed")
    d = tmp_path_factory.mktemp("protect")
    (d / "h.c").write_text(HARNESS)
    exe = d / "h"
    for defines in ([], ["-DFG_STM32F4_RDP_LEVEL=2u", "-DFG_STM32F4_ALLOW_RDP2"]):  # both production settings build
        subprocess.run([gcc, *WARNING_FLAGS, *defines, "-I", str(firmware_dir()), "-I", str(runtime_dir()),
                        str(d / "h.c"), str(firmware_dir() / "fg_stm32f4_protect.c"), "-o", str(exe)], check=True)

    def run(optcr: int, sr: int = 0, locked: int = 0x7, level: int = 1, wrp: int = 0x1F) -> tuple[int, int, int]:
        out = subprocess.run([str(exe), hex(optcr), hex(sr), hex(locked), str(level), hex(wrp)], capture_output=True,
                             text=True, check=True).stdout.split()
        return int(out[0]), int(out[1], 16), int(out[2], 16)
    return run, gcc


def test_a_fresh_part_gets_level_1_write_protection_hardware_watchdog_and_brown_out(protect):
    run, _ = protect
    st, optcr, key = run(RESET_OPTCR)
    assert st == 18  # FG_ERR_STATE: reprogrammed, the caller resets
    assert (optcr >> 8) & 0xFF == 0x55 and optcr & 0x3 == 0x3  # RDP level 1; OPTSTRT and OPTLOCK set
    assert (optcr >> 16) & 0x1F == 0 and (optcr >> 21) & 0x7F == 0x7F  # sectors 0-4 protected, 5-11 writable
    assert optcr & 0x20 == 0 and optcr & 0xC == 0 and optcr & 0xC0 == 0xC0  # WDG_SW 0, BOR level 3, nRST kept
    assert key == 0x4C5D6E7F  # the second unlock key went in last
    settled = optcr & ~0x3 | 0x1  # after the reset: OPTSTRT clear, OPTLOCK set
    assert run(settled) == (0, settled, 0)  # idempotent: nothing written the next boot


def test_level_2_only_when_asked_and_a_level_2_part_is_never_touched(protect):
    run, _ = protect
    st, optcr, _ = run(RESET_OPTCR, level=2)
    assert st == 18 and (optcr >> 8) & 0xFF == 0xCC
    frozen = (RESET_OPTCR & ~0xFF00 | 0xCC00) & ~(0x1F << 16) & ~0x2C
    assert run(frozen, level=1)[0] == 0  # level 2 is stronger than the level 1 asked for
    assert run(frozen | 0x20, level=1) == (17, frozen | 0x20, 0)  # level 2 froze a wrong value: FLASH, unchanged


def test_unlocked_otp_or_a_busy_flash_interface_is_refused_without_writing(protect):
    run, _ = protect
    assert run(RESET_OPTCR, locked=0x3) == (28, RESET_OPTCR, 0)  # FG_ERR_PROVISION: OTP block 2 not locked
    assert run(RESET_OPTCR, sr=0x10000) == (17, RESET_OPTCR, 0)  # FG_ERR_FLASH: BSY never clears


def test_level_2_does_not_build_without_its_second_flag(protect, tmp_path):
    _, gcc = protect
    proc = subprocess.run([gcc, *WARNING_FLAGS, "-DFG_STM32F4_RDP_LEVEL=2u", "-I", str(runtime_dir()), "-c",
                           str(firmware_dir() / "fg_stm32f4_protect.c"), "-o", str(tmp_path / "x.o")],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "irreversible" in proc.stderr


def test_the_stm32f4_board_builds_with_the_protection_flag(tmp_path):
    """The board bring-up of a production image (-DFG_STM32F4_PROTECT) cross-compiles warning-free."""
    from helpers import tool_or_skip

    arm = tool_or_skip("arm-none-eabi-gcc", "the production STM32F4 board build")
    for src in ("fg_board_stm32f4.c", "fg_stm32f4_protect.c"):
        subprocess.run([arm, "-mcpu=cortex-m4", "-mthumb", *WARNING_FLAGS, "-DFG_STM32F4_PROTECT", "-DFG_BOARD_STM32F407",
                        "-I", str(firmware_dir()), "-I", str(runtime_dir()), "-c", str(firmware_dir() / src),
                        "-o", str(tmp_path / "x.o")], check=True)
