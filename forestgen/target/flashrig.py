"""The flash rig: the device's STM32F4 flash driver and A/B layer, built for a board, run in unicorn
against the register-level model of the flash controller (:mod:`forestgen.target.flashctl`).

``firmware_sim/mains/fg_flash_rig_main.c`` is linked with ``fg_flash_stm32f4.c``, ``ab/fg_ab.c``, the
update loader and the board's ``fg_board_part.c``; its code runs from the rig's own memory, the flash
array under test is the model's at 0x08000000. :class:`FlashRig` calls its commands (region, erase,
program, A/B boot / install / confirm / predict) and keeps the model, so a test can inject faults, cut
the power and :meth:`FlashRig.reboot` on what the array holds.
"""

from __future__ import annotations

import struct
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Sequence

import numpy as np

from ..core.errors import ToolchainError
from ..core.paths import firmware_dir, mains_dir, monocypher_dir, runtime_dir
from .boards import board, build_board_image
from .emulator import Emulator
from .flashctl import PARTS, Part, Stm32f4Flash
from .image import Image, MemoryConfig

RIG_SOURCE = "fg_flash_rig_main.c"
IN_WORDS = 16384
# the rig's code and RAM (not the part's: the array under test is the model's at 0x08000000)
RIG_MEMORY = MemoryConfig(flash_origin=0x00200000, flash_size=1 << 20, ram_origin=0x20000000, ram_size=512 << 10,
                          stack_size=16384)
CMD = {"region": 0, "erase": 1, "program": 2, "boot": 3, "install": 4, "confirm": 5, "predict": 6, "state": 7,
       "hold": 8, "standstill": 9, "request": 10, "tick": 11, "watchdog": 12}


@lru_cache(maxsize=4)
def rig_image(board_name: str) -> Image:
    """The rig built (once per board) for ``board_name``'s part."""
    fw, mono = firmware_dir(), monocypher_dir()
    return build_board_image(board_name, [mains_dir() / RIG_SOURCE, fw / "fg_flash_stm32f4.c", fw / "ab" / "fg_ab.c",
                                          fw / "fg_hold.c", fw / "fg_mem.c", mono / "monocypher.c"],
                             tempfile.mkdtemp(prefix="fg_flashrig_"), memory=RIG_MEMORY,
                             include_dirs=[fw / "ab", runtime_dir(), mono], defines={"FG_FR_IN_WORDS": f"{IN_WORDS}u"},
                             name=f"fg_flashrig_{board_name}")


def board_part(image: Image) -> Part:
    """The RM0090 organisation (:data:`forestgen.target.flashctl.PARTS`) that the image's ``fg_stm32f4_part``
    describes, read from the linked constant (ToolchainError if it matches none: a wrong sector table)."""
    sym = image.symbol("fg_stm32f4_part")
    from elftools.elf.elffile import ELFFile

    with open(image.elf, "rb") as fh:
        elf = ELFFile(fh)
        raw = b""
        for seg in elf.iter_segments():
            if seg["p_type"] == "PT_LOAD" and seg["p_vaddr"] <= sym.address < seg["p_vaddr"] + seg["p_filesz"]:
                off = sym.address - seg["p_vaddr"]
                raw = seg.data()[off : off + sym.size]
    w = struct.unpack(f"<{len(raw) // 4}I", raw)
    dev_id, _vos, _rdy, flash_bytes, bank_bytes, rderr, n_runs = w[:7]
    sectors = []
    for r in range(n_runs):
        count, nbytes, snb = w[7 + 3 * r : 10 + 3 * r]
        sectors += [(nbytes, snb + k) for k in range(count)]
    for part in PARTS.values():
        if part.dev_id == dev_id and [(b, s) for b, s, _ in part.sectors] == sectors and bool(rderr) == part.rderr \
                and part.size == flash_bytes and bank_bytes == max(
                    sum(b for b, _, k in part.sectors if k == bank) for bank in (0, 1)):
            return part
    raise ToolchainError(f"fg_stm32f4_part of {image.elf.name} (DEV_ID {dev_id:#x}, {len(sectors)} sectors, "
                         f"{flash_bytes} B) matches no RM0090 organisation of forestgen.target.flashctl.PARTS")


@dataclass(frozen=True)
class RigState:
    """fg_fr_out: the A/B layer's state after a command and the driver's hw_status."""

    boot: int
    active_slot: int
    seq: int
    trial: int
    security_floor: int
    n_segs: int
    last_error: int
    hw_status: int


class FlashRig:
    """One device: the rig image for ``board_name`` in unicorn over a flash model (a fresh array, or
    ``flash``). ``count``: collect instruction statistics per command (slower)."""

    def __init__(self, board_name: str, timing: str = "typ", protected: Sequence[int] = (),
                 flash: Stm32f4Flash | None = None, count: bool = False) -> None:
        if board(board_name).family != "stm32f4":
            raise ToolchainError(f"the flash rig models the STM32F4 controller; {board_name} is a "
                                 f"{board(board_name).family} board")
        self.board_name, self.count = board_name, count
        self.image = rig_image(board_name)
        self.part = board_part(self.image)
        self.flash = flash if flash is not None else Stm32f4Flash(self.part, timing, protected=frozenset(protected))
        self.emu = Emulator(self.image, "fg_fr_run", input_symbol="fg_fr_in", timeout_s=600.0, count=count,
                            devices=[self.flash])
        self._out = self.image.symbol("fg_fr_out").address
        self._ticks = self.image.symbol("fg_fr_ticks").address
        hold_word = self.image.symbol("fg_fr_hold_word").address
        self.flash.erase_probe = lambda: self._word_at(self._word_at(hold_word))
        self.last_stats: Any = None

    def _run(self, cmd: str, args: Sequence[int] = (), data: bytes = b"") -> int:
        words = [CMD[cmd], *args, *([0] * (7 - len(args)))]
        r, self.last_stats = self.emu.call_words(words, data)
        return r

    def state(self) -> RigState:
        return RigState(*struct.unpack("<8I", self.emu.read(self._out, 32)))

    # -- the driver
    def region(self, first: int, n: int, core_hz: int = 168_000_000) -> int:
        """``fg_flash_stm32f4_region`` over the chip sectors [first, first + n)."""
        return self._run("region", [first, n, core_hz])

    def erase(self, addr: int) -> int:
        return self._run("erase", [addr])

    def program(self, addr: int, data: bytes) -> int:
        return self._run("program", [addr, len(data)], data)

    # -- the A/B layer
    def boot(self, ab_map: Sequence[int], base: Any, abi: Any, public_key: bytes, base_id: bytes, device_id: bytes,
             max_depth: int = 16, max_nodes: int = 1 << 20, max_total_trees: int = 4096) -> int:
        """``fg_ab_boot_map`` with ``ab_map`` = (record0, record1, slot0, slot1, slot_bytes) and the base segment, for
        the unit ``device_id`` (16 bytes: the images must name it)."""
        nodes = np.asarray(base.nodes, "<u4")
        roots = np.asarray(base.roots, "<u4")
        head = struct.pack("<6I", abi.abi_id, abi.n_features, max_depth, max_nodes, max_total_trees, int(base.weight))
        data = head + bytes(public_key) + bytes(base_id) + bytes(device_id) + nodes.tobytes() + roots.tobytes()
        return self._run("boot", [*ab_map, nodes.size, roots.size], data)

    def hold(self, on: bool, tick_banks: int = 0) -> int:
        """The board descriptor: the tick reads ``tick_banks`` and holds the motor at zero (``on``)."""
        return self._run("hold", [int(bool(on)), tick_banks])

    def standstill(self, still_ticks: int, still_q6: int, step: int, tick_banks: int = 0) -> int:
        """The clinic's standstill hold (``fg_hold_init``) as the flash descriptor's ``tick_hold``."""
        return self._run("standstill", [still_ticks, still_q6, step, tick_banks])

    def request(self, on: bool) -> int:
        """``fg_hold_request``: the background asks for the hold (``on``) or releases it."""
        return self._run("request", [int(bool(on))])

    def tick(self, raw: np.ndarray, cmd: Sequence[int]) -> list[int]:
        """``fg_hold_output`` on each step's raw sample (rows of ``raw``) and command: the outputs."""
        raw = np.asarray(raw, "<i2").reshape(len(cmd), -1)
        flat = raw.tobytes() + b"\0" * (raw.size % 2 * 2)
        self._run("tick", [len(cmd), raw.shape[1]], flat + np.asarray(cmd, "<i4").tobytes())
        return list(struct.unpack(f"<{len(cmd)}i", self.emu.read(self._ticks, 4 * len(cmd))))

    def watchdog(self) -> int:
        """``fg_board_watchdog_start``: the IWDG runs (the flash model's, at the LSI's fastest)."""
        return self._run("watchdog")

    def _word_at(self, address: int) -> int:
        return struct.unpack("<I", self.emu.read(address, 4))[0] if address else 0

    def install(self, image: bytes) -> int:
        return self._run("install", [len(image)], image)

    def confirm(self) -> int:
        return self._run("confirm")

    def predict(self, x: Sequence[int]) -> int:
        return self._run("predict", [], np.asarray(x, "<i2").tobytes())

    def reboot(self) -> "FlashRig":
        """A reset: the same array, fresh RAM and controller registers (the rig's RAM is re-loaded)."""
        return FlashRig(self.board_name, flash=self.flash.reboot(), count=self.count)
