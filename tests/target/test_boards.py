"""One list of boards: firmware_sim/boards/boards.mk, its folders, the example's Makefile and the Python
builders (forestgen.target.boards) agree; each folder is complete and its memory map parses."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from forestgen.core.errors import ToolchainError
from forestgen.core.paths import REPO_DIR, firmware_dir
from forestgen.target.boards import board, board_names, boards_dir

FOLDER_FILES = ("board.mk", "fg_m4_memory.ld", "fg_board_irqs.h")


def test_the_list_is_the_folders():
    folders = sorted(p.name for p in boards_dir().iterdir() if p.is_dir())
    assert sorted(board_names()) == folders
    for name in board_names():
        for f in FOLDER_FILES:
            assert (boards_dir() / name / f).is_file(), (name, f)


def test_makefile_reads_the_same_list():
    if shutil.which("make") is None:
        pytest.skip("make not found; install.sh installs it")
    out = subprocess.run(["make", "-s", "-C", str(REPO_DIR / "examples" / "m4_firmware"), "boards"],
                         capture_output=True, text=True, check=True).stdout.split()
    assert tuple(out) == board_names()


def test_no_board_name_outside_the_board_folders():
    """Board knowledge lives in firmware_sim/boards/: the Makefile names no board but its default, the Python
    builders only the qemu board (forestgen/firmware/qemu.py) and the unicorn image's part (firmware/host.py)."""
    names = re.compile("|".join(board_names()))
    make = (REPO_DIR / "examples" / "m4_firmware" / "Makefile").read_text().split("\nMODEL_DIR")[1]
    assert [ln for ln in make.splitlines() if names.search(ln)] == ["BOARD     ?= stm32f407"]
    for path in (REPO_DIR / "forestgen").rglob("*.py"):
        hits = names.findall(path.read_text())
        allowed = {"qemu.py": 2, "host.py": 1}.get(path.name, 0)
        assert len(hits) <= allowed, (path, hits)
    startup = (firmware_dir() / "fg_startup.c").read_text()
    assert "FG_BOARD_STM32" not in startup and "FG_BOARD_MPS2" not in startup


@pytest.mark.parametrize("name", ["stm32f405", "stm32f407", "stm32f429", "mps2_an386"])
def test_board_description(name):
    b = board(name)
    assert b.sources and all(p.is_file() for p in b.sources)
    irqs = {"stm32f405": 82, "stm32f407": 82, "stm32f429": 91, "mps2_an386": 32}[name]
    assert b.device_irqs == irqs
    mem = b.memory
    if name.startswith("stm32"):
        assert (mem.flash_origin, mem.ram_origin, mem.ccm_origin, mem.ccm_size) == (0x08000000, 0x20000000,
                                                                                   0x10000000, 64 << 10)
        assert mem.stack_in_ccm and mem.flash_size == (2048 if name == "stm32f429" else 1024) << 10
        assert b.qemu_machine is None
    else:
        assert b.qemu_machine == "mps2-an386" and not mem.stack_in_ccm and b.update_flash


def test_unknown_board_is_one_clear_error():
    with pytest.raises(ToolchainError, match="unknown board 'stm32f999'; the boards are stm32f405"):
        board("stm32f999")
