"""The boards of the firmware, read from ``firmware_sim/boards/`` (the one list the example's Makefile reads too).

``boards.mk`` lists the boards (``FG_BOARDS``); each folder ``firmware_sim/boards/<board>/`` holds its
make fragment ``board.mk`` (``BOARD_DEFS``, ``BOARD_SRCS``, ``BOARD_FAMILY``, ``BOARD_QEMU``,
``BOARD_UPDATE_FLASH``), its memory map ``fg_m4_memory.ld``, its device interrupts ``fg_board_irqs.h`` and
its board C. Adding a board is adding a folder and a word to ``FG_BOARDS``; nothing else knows board names.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Mapping, Sequence

from ..core.errors import ToolchainError
from ..core.paths import firmware_dir
from .image import Image, MemoryConfig, build_image

BOARD_VARS = ("BOARD_DEFS", "BOARD_SRCS", "BOARD_FAMILY", "BOARD_QEMU", "BOARD_UPDATE_FLASH")
_ASSIGN = re.compile(r"^([A-Z_]+)\s*:=\s*(.*)$")
_REGION = re.compile(r"^\s*(\w+)\s*\((\w+)\)\s*:\s*ORIGIN\s*=\s*(0x[0-9a-fA-F]+)\s*,\s*LENGTH\s*=\s*(\d+)([KM]?)\s*$")
_ALIAS = re.compile(r'REGION_ALIAS\("STACK_RAM",\s*(\w+)\)')
_STACK = re.compile(r"__fg_stack_size\s*=\s*(\d+)\s*;")


def boards_dir() -> Path:
    """``firmware_sim/boards``."""
    return firmware_dir() / "boards"


def _make_vars(path: Path) -> dict[str, str]:
    """The ``NAME := value`` lines of a make fragment (comments and backslash continuations handled)."""
    out: dict[str, str] = {}
    text = re.sub(r"\\\n", " ", path.read_text(encoding="utf-8"))
    for line in text.splitlines():
        m = _ASSIGN.match(line.split("#", 1)[0].strip())
        if m:
            out[m[1]] = " ".join(m[2].split())
    return out


def board_names() -> tuple[str, ...]:
    """The boards of ``boards.mk`` (``FG_BOARDS``), in its order."""
    names = _make_vars(boards_dir() / "boards.mk").get("FG_BOARDS", "").split()
    if not names:
        raise ToolchainError(f"no FG_BOARDS in {boards_dir() / 'boards.mk'}")
    return tuple(names)


def parse_memory(path: Path) -> MemoryConfig:
    """The :class:`MemoryConfig` of a board's ``fg_m4_memory.ld`` (FLASH, RAM, optional CCM, STACK_RAM, stack)."""
    text = path.read_text(encoding="utf-8")
    regions: dict[str, tuple[int, int]] = {}
    for line in text.splitlines():
        m = _REGION.match(line)
        if m:
            scale = {"": 1, "K": 1024, "M": 1 << 20}[m[5]]
            regions[m[1]] = (int(m[3], 16), int(m[4]) * scale)
    alias, stack = _ALIAS.search(text), _STACK.search(text)
    if "FLASH" not in regions or "RAM" not in regions or alias is None or stack is None:
        raise ToolchainError(f"{path} must define the FLASH and RAM regions, STACK_RAM and __fg_stack_size")
    ccm = regions.get("CCM", (0, 0))
    return MemoryConfig(flash_origin=regions["FLASH"][0], flash_size=regions["FLASH"][1],
                        ram_origin=regions["RAM"][0], ram_size=regions["RAM"][1], stack_size=int(stack[1]),
                        ccm_origin=ccm[0], ccm_size=ccm[1], stack_in_ccm=alias[1] == "CCM")


@dataclass(frozen=True)
class Board:
    """One board folder: what a build of the firmware for it needs."""

    name: str
    folder: Path
    defines: Mapping[str, str]  # preprocessor macros (BOARD_DEFS): name -> value ("" for a bare -D)
    sources: tuple[Path, ...]  # board C and the family's bring-up (BOARD_SRCS)
    family: str
    qemu_machine: str | None  # the qemu -M machine emulating it, None for a real part only
    update_flash: tuple[Path, ...]  # the update flash driver (fg_flash.h operations), () if it has none
    memory: MemoryConfig

    @property
    def device_irqs(self) -> int:
        """Device interrupts in its vector table (``FG_BOARD_DEVICE_IRQS``)."""
        return int(self.defines["FG_BOARD_DEVICE_IRQS"])


@lru_cache(maxsize=None)
def board(name: str) -> Board:
    """The board ``name`` of ``boards.mk`` (ToolchainError for another name or an incomplete folder)."""
    names = board_names()
    if name not in names:
        raise ToolchainError(f"unknown board {name!r}; the boards are {', '.join(names)} (firmware_sim/boards/boards.mk)")
    folder = boards_dir() / name
    v = _make_vars(folder / "board.mk")
    missing = [k for k in BOARD_VARS if k not in v]
    if missing:
        raise ToolchainError(f"{folder / 'board.mk'} lacks {', '.join(missing)}")

    def paths(text: str) -> tuple[Path, ...]:
        out = tuple(Path(w.replace("$(FG_DIR)", str(firmware_dir())).replace("$(BOARD_DIR)", str(folder)))
                    for w in text.split())
        absent = [str(p) for p in out if not p.is_file()]
        if absent:
            raise ToolchainError(f"{folder / 'board.mk'} names missing files: {', '.join(absent)}")
        return out

    defines = dict((d.split("=", 1) + [""])[:2] for d in v["BOARD_DEFS"].split())  # type: ignore[misc]
    if "FG_BOARD_DEVICE_IRQS" not in defines:
        raise ToolchainError(f"{folder / 'board.mk'}: BOARD_DEFS must set FG_BOARD_DEVICE_IRQS")
    return Board(name, folder, defines, paths(v["BOARD_SRCS"]), v["BOARD_FAMILY"], v["BOARD_QEMU"] or None,
                 paths(v["BOARD_UPDATE_FLASH"]), parse_memory(folder / "fg_m4_memory.ld"))


def build_board_image(board_name: str, sources: Sequence[Path | str], out_dir: Path | str | None = None, *,
                      board_sources: bool = True, memory: MemoryConfig | None = None, stack_size: int | None = None,
                      include_dirs: Sequence[Path | str] = (), defines: Mapping[str, str] | None = None,
                      **kwargs) -> Image:
    """:func:`forestgen.target.image.build_image` for a board: its defines, folder on the include path
    (``fg_board_irqs.h``), memory map (``memory`` replaces it, ``stack_size`` changes its stack) and,
    with ``board_sources``, its board C."""
    b = board(board_name)
    mem = memory or b.memory
    if stack_size is not None:
        mem = replace(mem, stack_size=int(stack_size))
    srcs = [*sources, *(b.sources if board_sources else ())]
    return build_image(srcs, out_dir, include_dirs=[b.folder, *include_dirs], defines={**b.defines, **(defines or {})},
                       memory=mem, **kwargs)
