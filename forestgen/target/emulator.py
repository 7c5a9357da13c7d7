"""Call a function of a linked Cortex-M4 image in unicorn and count what it executes.

Counting uses ``UC_HOOK_BLOCK`` and decodes each executed block with capstone (cached per block):
a ``UC_HOOK_CODE`` counter skips condition-failed instructions inside IT blocks. For each call
the executed block sequence is kept as counts per block and per (block, next address) edge, which
is all the cycle model (:mod:`forestgen.target.cycles`) needs: a block ends in a taken branch
iff the next block does not start at its fall-through address.
"""

from __future__ import annotations

import struct
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..core.errors import ToolchainError
from .image import Image

SENTINEL = 0x30000000  # mapped page that the called function "returns" to (LR = SENTINEL | 1)
_PAGE = 0x1000
STACK_PAINT = 0xA5  # the byte :meth:`Emulator.paint_stack` fills the stack with


@dataclass(frozen=True)
class Insn:
    """One decoded Thumb instruction with its cycle-model class."""

    address: int
    size: int
    mnemonic: str
    op_str: str
    cls: str  # alu mul mla div load store ldm stm branch cbz it tbb fpu nop other
    nregs: int = 0  # registers moved by ldm/stm/push/pop
    writes_pc: bool = False
    conditional: bool = False  # inside an IT block (may be condition-failed)


@dataclass(frozen=True)
class Block:
    """A translation block: consecutive instructions ending at ``end`` (fall-through address)."""

    start: int
    end: int
    insns: tuple[Insn, ...]


@dataclass
class CallStats:
    """What one emulated call executed."""

    blocks: Counter = field(default_factory=Counter)  # (start, size) -> executions
    edges: Counter = field(default_factory=Counter)  # ((start, size), next start) -> count
    instructions: int = 0
    mix: Counter = field(default_factory=Counter)  # instruction class -> count
    taken_branches: int = 0
    flash_reads: list = field(default_factory=list)  # data read addresses in flash (if collected)
    sram_accesses: int = 0  # data loads and stores to SRAM (if collected: the S-bus contention of code in SRAM)
    trace: list = field(default_factory=list)  # executed blocks (start, size) in order


_LOAD = {"ldr", "ldrb", "ldrh", "ldrsb", "ldrsh", "ldrd", "ldrex", "ldrt", "ldrbt", "ldrht"}
_STORE = {"str", "strb", "strh", "strd", "strex", "strt"}
_LDM = {"ldm", "ldmia", "ldmdb", "ldmfd", "pop"}
_STM = {"stm", "stmia", "stmdb", "stmfd", "push"}
_BRANCH = {"b", "bl", "bx", "blx"}
_MUL = {"mul", "muls", "smull", "umull", "smlal", "umlal", "smulbb", "smulbt", "smultb", "smultt", "smlabb",
        "smlad", "smuad", "smmul", "smmla"}
_MLA = {"mla", "mls"}
_DIV = {"sdiv", "udiv"}
_CONDS = ("eq", "ne", "cs", "hs", "cc", "lo", "mi", "pl", "vs", "vc", "hi", "ls", "ge", "lt", "gt", "le", "al")


def _base(mnemonic: str, cc: int, arm_cc_al: int) -> str:
    """Mnemonic without width suffix (.w/.n) and without the condition of a conditional instruction."""
    m = mnemonic.split(".")[0]
    if cc not in (arm_cc_al, 0) and len(m) > 2 and m[-2:] in _CONDS:
        m = m[:-2]
    return m


class _Decoder:
    """Capstone Thumb/M-class decoder with instruction classes for the cycle model."""

    def __init__(self) -> None:
        import capstone
        from capstone import arm

        self._cs = capstone.Cs(capstone.CS_ARCH_ARM, capstone.CS_MODE_THUMB | capstone.CS_MODE_MCLASS)
        self._cs.detail = True
        self._arm = arm
        self._al = arm.ARM_CC_AL

    def decode(self, code: bytes, address: int) -> tuple[Insn, ...]:
        out, it_left = [], 0
        for ins in self._cs.disasm(code, address):
            m = _base(ins.mnemonic, ins.cc, self._al)
            conditional = it_left > 0
            it_left = max(it_left - 1, 0)
            cls, nregs, writes_pc = self._classify(m, ins)
            if cls == "it":
                it_left = len(m) - 1  # it, itt, ite, ittt...: one instruction per t/e letter
            out.append(Insn(ins.address, ins.size, ins.mnemonic, ins.op_str, cls, nregs, writes_pc, conditional))
        return tuple(out)

    def _classify(self, m: str, ins) -> tuple[str, int, bool]:
        regs = [op for op in ins.operands if op.type == self._arm.ARM_OP_REG]
        writes_pc = "pc" in ins.op_str.split(",")[0] and m not in _STORE and m not in _STM
        if m.startswith("it") and all(c in "te" for c in m[2:]):
            return "it", 0, False
        if m in _LDM:
            pc = "pc" in ins.op_str
            return "ldm", len(regs) - (0 if m == "pop" else 1), pc
        if m in _STM:
            return "stm", len(regs) - (0 if m == "push" else 1), False
        if m in _LOAD:
            return "load", 2 if m == "ldrd" else 1, writes_pc
        if m in _STORE:
            return "store", 2 if m == "strd" else 1, False
        if m in ("cbz", "cbnz"):
            return "cbz", 0, True
        if m in _BRANCH:
            return "branch", 0, True
        if m in ("tbb", "tbh"):
            return "tbb", 0, True
        if m in _DIV:
            return "div", 0, False
        if m in _MLA:
            return "mla", 0, False
        if m in _MUL:
            return "mul", 0, False
        if m.startswith("v"):
            return "fpu", 0, False
        if m in ("nop", "dsb", "isb", "dmb", "wfi", "wfe", "bkpt", "svc", "cpsid", "cpsie"):
            return "nop" if m == "nop" else "other", 0, False
        return "alu", 0, writes_pc


def require_emulator() -> None:
    """ToolchainError (one line, with the install hint) unless unicorn, capstone and pyelftools import."""
    try:
        import capstone  # noqa: F401
        import elftools  # noqa: F401
        import unicorn  # noqa: F401
    except ImportError as exc:
        raise ToolchainError(f"the emulator needs unicorn, capstone and pyelftools ({exc}): "
                             "pip install 'forestgen[target]'") from exc


class Emulator:
    """An image loaded in unicorn (Cortex-M4, THUMB|MCLASS), ready to call ``function(int16 *in)``."""

    def __init__(self, image: Image, function: str, input_symbol: str = "fg_bench_input",
                 timeout_s: float = 20.0, collect_flash_reads: bool = False, count: bool = True,
                 devices: Sequence[Any] = (), collect_sram_accesses: bool = False) -> None:
        """``count=False`` runs without the per-block hook (no statistics: far faster); ``devices`` are
        memory-mapped peripherals (an ``attach(uc)`` method; after a run ``check()`` raises why they
        stopped it, e.g. a power cut); ``collect_sram_accesses`` counts the data accesses to the SRAM
        region (not the CCM), for the cycle model of code run from SRAM."""
        require_emulator()
        import unicorn
        from unicorn import arm_const

        self.image = image
        self._func = image.symbol(function)
        self._input = image.symbol(input_symbol)
        self._stack_top = image.symbol("_estack").address
        self._timeout_us = int(timeout_s * 1e6)
        self._arm = arm_const
        self._decoder = _Decoder()
        self._blocks: dict[tuple[int, int], Block] = {}
        self._trace: list[tuple[int, int]] = []
        uc = unicorn.Uc(unicorn.UC_ARCH_ARM, unicorn.UC_MODE_THUMB | unicorn.UC_MODE_MCLASS)
        uc.ctl_set_cpu_model(arm_const.UC_CPU_ARM_CORTEX_M4)
        mem = image.memory
        for origin, size in (*mem.regions(), (SENTINEL, _PAGE)):
            uc.mem_map(origin, _round_up(size))
        self._load_segments(uc)
        self._lo, self._hi = mem.flash_origin, mem.flash_origin + mem.flash_size
        if count:
            uc.hook_add(unicorn.UC_HOOK_BLOCK, self._on_block)
        self.devices = tuple(devices)
        for dev in self.devices:
            dev.attach(uc)
        self._reads: list[int] = []
        if collect_flash_reads:  # restricted to flash: checked against the load count in _stats
            uc.hook_add(unicorn.UC_HOOK_MEM_READ, self._on_read, begin=self._lo, end=self._hi - 1)
        self._sram = 0
        if collect_sram_accesses:  # checked against the load/store count in _stats
            uc.hook_add(unicorn.UC_HOOK_MEM_READ | unicorn.UC_HOOK_MEM_WRITE, self._on_sram, begin=mem.ram_origin,
                        end=mem.ram_origin + mem.ram_size - 1)
        self._uc = uc

    def _load_segments(self, uc) -> None:
        from elftools.elf.elffile import ELFFile

        with open(self.image.elf, "rb") as fh:
            elf = ELFFile(fh)
            for seg in elf.iter_segments():
                if seg["p_type"] != "PT_LOAD" or seg["p_filesz"] == 0:
                    continue
                data = seg.data()
                for addr in {seg["p_vaddr"], seg["p_paddr"]}:
                    uc.mem_write(addr, data)

    def _on_block(self, uc, address: int, size: int, _user) -> None:
        self._trace.append((address, size))

    def _on_read(self, uc, _access, address: int, _size: int, _value: int, _user) -> None:
        self._reads.append(address)

    def _on_sram(self, uc, _access, _address: int, _size: int, _value: int, _user) -> None:
        self._sram += 1

    def block(self, key: tuple[int, int]) -> Block:
        """Decoded block ``(start, size)`` (cached)."""
        blk = self._blocks.get(key)
        if blk is None:
            start, size = key
            code = bytes(self._uc.mem_read(start, size))
            blk = Block(start, start + size, self._decoder.decode(code, start))
            self._blocks[key] = blk
        return blk

    def call(self, x: Iterable[int]) -> tuple[int, CallStats]:
        """Run ``function(input)`` once; return (r0 as int32, what was executed)."""
        arr = np.asarray(list(x) if not isinstance(x, np.ndarray) else x)
        n_in = self._input.size // 2
        if arr.shape != (n_in,):
            raise ToolchainError(f"input has shape {arr.shape}, the image's input buffer holds {n_in} int16")
        if np.any(arr < -32768) or np.any(arr > 32767):
            raise ToolchainError("inputs must be int16 values")
        uc, a = self._uc, self._arm
        uc.mem_write(self._input.address, arr.astype("<i2").tobytes())
        uc.reg_write(a.UC_ARM_REG_SP, self._stack_top)
        uc.reg_write(a.UC_ARM_REG_LR, SENTINEL | 1)
        uc.reg_write(a.UC_ARM_REG_R0, self._input.address)
        self._trace, self._reads, self._sram = [], [], 0
        uc.emu_start(self._func.address | 1, SENTINEL, timeout=self._timeout_us)
        for dev in self.devices:
            dev.check()
        pc = uc.reg_read(a.UC_ARM_REG_PC)
        if pc & ~1 != SENTINEL:
            raise ToolchainError(f"{self._func.name} did not return (stopped at {pc:#010x})")
        r0 = uc.reg_read(a.UC_ARM_REG_R0)
        return int(np.int64(r0).astype(np.uint32).astype(np.int32)), self._stats(self._trace)

    def _stats(self, trace: list[tuple[int, int]]) -> CallStats:
        stats = CallStats()
        trace = [t for t in trace if not SENTINEL <= t[0] < SENTINEL + _PAGE]  # code in flash or in RAM
        stats.blocks.update(trace)
        stats.trace = trace
        stats.edges.update(zip(trace, [t[0] for t in trace[1:]] + [SENTINEL]))
        for key, n in stats.blocks.items():
            blk = self.block(key)
            stats.instructions += n * len(blk.insns)
            for ins in blk.insns:
                stats.mix[ins.cls] += n
        for (key, nxt), n in stats.edges.items():
            if nxt != self.block(key).end:
                stats.taken_branches += n
        stats.flash_reads = self._reads
        loads = stats.mix["load"] + sum(n * sum(i.nregs for i in self.block(k).insns if i.cls == "ldm")
                                        for k, n in stats.blocks.items())
        if len(self._reads) > loads:
            raise ToolchainError(f"emulator reported {len(self._reads)} flash reads for {loads} loads")
        stores = stats.mix["store"] + sum(n * sum(i.nregs for i in self.block(k).insns if i.cls == "stm")
                                          for k, n in stats.blocks.items())
        if self._sram > loads + stores + sum(n * sum(i.nregs for i in self.block(k).insns if i.nregs == 2)
                                             for k, n in stats.blocks.items()):
            raise ToolchainError(f"emulator reported {self._sram} SRAM accesses for {loads + stores} loads and stores")
        stats.sram_accesses = self._sram
        return stats

    def call_words(self, words: Sequence[int], data: bytes = b"") -> tuple[int, CallStats]:
        """:meth:`call` with the input buffer holding uint32 ``words`` then ``data`` (zero-padded)."""
        raw = struct.pack(f"<{len(words)}I", *(int(w) & 0xFFFFFFFF for w in words)) + bytes(data)
        if len(raw) > self._input.size:
            raise ToolchainError(f"{len(raw)} B of input for a {self._input.size} B buffer")
        raw = raw.ljust(self._input.size // 2 * 2, b"\0")
        return self.call(np.frombuffer(raw, dtype="<i2"))

    def run(self, X: np.ndarray) -> tuple[np.ndarray, list[CallStats]]:
        """Call once per row of X (int16); return outputs (int32) and per-call stats."""
        X = np.asarray(X)
        outs, stats = np.empty(X.shape[0], dtype=np.int32), []
        for i, row in enumerate(X):
            outs[i], st = self.call(row)
            stats.append(st)
        return outs, stats

    @property
    def blocks(self) -> Mapping[tuple[int, int], Block]:
        return self._blocks

    def read(self, address: int, size: int) -> bytes:
        """``size`` bytes of the emulated memory at ``address`` (results the image left there)."""
        return bytes(self._uc.mem_read(address, size))

    def write(self, address: int, data: bytes) -> None:
        """Write ``data`` into the emulated memory at ``address``."""
        self._uc.mem_write(address, bytes(data))

    def paint_stack(self) -> None:
        """Fill the image's stack with a pattern before a call; :meth:`stack_used` reads the high-water mark."""
        size = self.image.memory.stack_size
        self.write(self._stack_top - size, bytes([STACK_PAINT]) * size)

    def stack_used(self) -> int:
        """Bytes of stack touched since :meth:`paint_stack` (the deepest word that lost the pattern)."""
        size = self.image.memory.stack_size
        raw = self.read(self._stack_top - size, size)
        return size - next((i for i, b in enumerate(raw) if b != STACK_PAINT), size)


def _round_up(n: int) -> int:
    return (n + _PAGE - 1) // _PAGE * _PAGE
