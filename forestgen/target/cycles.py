"""A per-instruction Cortex-M4 cycle model applied to emulated calls (see docs/target.md).

Zero-wait-state cycles per instruction, after the Cortex-M4 TRM (r0p1, table 3-1), as
(min, typical, max):

* data processing, MOV, shifts, extends, bit-field, CMP/TST, MUL: 1; MLA/MLS: 2;
  SDIV/UDIV: 2..12 (typical 7);
* LDR/STR (single): 2; 1 when it directly follows another single load/store in the same block
  (address/data phase pipelining; max assumes no pipelining); LDRD/STRD: 3;
  a condition-failed load/store inside an IT block: 1 (min only);
* LDM/STM/PUSH/POP of N registers: 1+N; POP/LDM including PC: 1+N+P;
* B/BL/BX/BLX, and any instruction writing PC: 1+P when taken; conditional B not taken: 1;
  CBZ/CBNZ: 1 not taken, 1+P taken; TBB/TBH: 2+P;
* IT: 0 when folded behind a 16-bit instruction (min and typical), 1 otherwise (max: 1);
* FPU: 1 (VLDR/VSTR as loads/stores, VDIV/VSQRT 14).

P, the pipeline refill, is 1..3: min 1; typical 1, plus 1 when the target is a 32-bit
instruction on a half-word (not word) address (two fetches); max 3.

Code in SRAM (a ``.ramfunc`` section) waits for no flash; its fetches share the S-bus with the call's data
accesses to SRAM, counted as one cycle each (``Emulator(collect_sram_accesses=True)``: an upper bound; data
in the CCM, the D-bus, does not contend).

Flash wait states (STM32F4 at 168 MHz: 5 WS, ART accelerator): every instruction fetch of a
16-byte line that misses the ART instruction cache (64 lines × 16 B, LRU, simulated over the
executed blocks of the call, cold at the call's start; the sequential prefetch is ignored, which
over-counts straight-line code) and every *load from flash* that misses the ART data cache
(8 lines × 16 B, LRU) costs WS extra cycles. The table walk's kernel fits the I-cache (a few
misses per call); unrolled trees miss about once per visited node. With the flash load addresses
of a call (``Emulator(collect_flash_reads=True)``) the data cache is simulated exactly; without
them the bound is "every load misses" (max).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .emulator import Block, CallStats, Emulator, Insn

_FIXED = {"alu": 1, "mul": 1, "mla": 2, "nop": 1, "other": 1, "fpu": 1}


@dataclass(frozen=True)
class CycleModel:
    """Parameters of the cycle model (defaults: STM32F4 at 168 MHz, 5 flash wait states)."""

    clock_hz: float = 168e6
    flash_wait_states: int = 5
    dcache_lines: int = 8
    icache_lines: int = 64
    line_bytes: int = 16
    refill_min: int = 1
    refill_max: int = 3
    div_cycles: tuple[int, int, int] = (2, 7, 12)


@dataclass(frozen=True)
class CycleEstimate:
    """Cycle estimate of one call: zero-wait (min/typical/max) and flash wait-state cycles."""

    min: float
    typical: float
    max: float
    flash_wait_typical: float  # added by flash wait states (data-cache simulation or bound)
    flash_wait_max: float
    clock_hz: float

    @property
    def typical_flash(self) -> float:
        """Typical cycles when the tables are read from flash with wait states."""
        return self.typical + self.flash_wait_typical

    def us(self, cycles: float) -> float:
        return cycles / self.clock_hz * 1e6


def _refill(model: CycleModel, target: Block | None) -> tuple[int, int, int]:
    typ = model.refill_min
    if target is not None and target.insns and target.start % 4 == 2 and target.insns[0].size == 4:
        typ += 1
    return model.refill_min, typ, model.refill_max


def _insn_cycles(ins: Insn, prev: Insn | None, model: CycleModel) -> tuple[int, int, int]:
    """Cycles of a non-terminal (or not-taken terminal) instruction."""
    if ins.cls in _FIXED:
        c = 14 if ins.mnemonic.startswith(("vdiv", "vsqrt")) else _FIXED[ins.cls]
        return c, c, c
    if ins.cls == "div":
        return model.div_cycles
    if ins.cls in ("load", "store"):
        if ins.nregs == 2:
            return (1 if ins.conditional else 3), 3, 3
        piped = prev is not None and prev.cls in ("load", "store") and prev.nregs == 1
        first = 1 if piped else 2
        return (1 if ins.conditional else first), first, 2
    if ins.cls in ("ldm", "stm"):
        return 1 + ins.nregs, 1 + ins.nregs, 1 + ins.nregs
    if ins.cls == "it":
        folded = prev is not None and prev.size == 2
        return 0, (0 if folded else 1), 1
    if ins.cls in ("branch", "cbz"):
        return 1, 1, 1  # not taken
    if ins.cls == "tbb":
        return 2, 2, 2
    return 1, 1, 1


def block_cycles(block: Block, model: CycleModel) -> np.ndarray:
    """(min, typ, max) cycles of the block when its last instruction does not change flow."""
    total = np.zeros(3)
    prev = None
    for ins in block.insns:
        total += _insn_cycles(ins, prev, model)
        prev = ins
    return total


def _taken_extra(last: Insn, refill: tuple[int, int, int]) -> np.ndarray:
    """Extra cycles of the block's last instruction when it changes flow (over the not-taken cost)."""
    p = np.array(refill, dtype=float)
    if last.cls == "ldm":
        return p
    if last.cls == "load":  # ldr pc
        return p
    return p  # b/bl/bx/cbz/tbb/alu writing pc: 1+P (or 2+P for tbb) vs 1 (2) not taken


def cycles_per_block(emulator: Emulator, stats: CallStats, model: CycleModel = CycleModel()) -> dict:
    """Zero-wait (min, typical, max) cycles each executed block of the call spent, its taken branches
    included: block (start, size) -> array of 3 (their sum is :func:`estimate_cycles` without waits)."""
    out = {key: n * block_cycles(emulator.block(key), model) for key, n in stats.blocks.items()}
    starts = {k[0]: emulator.block(k) for k in stats.blocks}
    for (key, nxt), n in stats.edges.items():
        blk = emulator.block(key)
        if nxt != blk.end and blk.insns:
            out[key] = out[key] + n * _taken_extra(blk.insns[-1], _refill(model, starts.get(nxt)))
    return out


def estimate_cycles(emulator: Emulator, stats: CallStats, model: CycleModel = CycleModel(),
                    flash_reads: Sequence[int] | None = None) -> CycleEstimate:
    """Apply the cycle model to one emulated call (see the module doc)."""
    total = np.zeros(3)
    for cycles in cycles_per_block(emulator, stats, model).values():
        total += cycles
    loads = sum(n * sum(1 for i in emulator.block(k).insns if i.cls in ("load", "ldm"))
                for k, n in stats.blocks.items())
    ws = model.flash_wait_states
    lb = model.line_bytes
    in_flash = emulator.image.memory.in_flash
    lines = (line * lb for key in stats.trace if in_flash(key[0])
             for line in range(key[0] // lb, (key[0] + key[1] - 1) // lb + 1))
    i_wait = ws * dcache_misses(lines, model, model.icache_lines)
    # code in SRAM: no wait state, but its fetches share the S-bus with every data access to SRAM (1 cycle
    # each, an upper bound: all SRAM accesses of the call counted, the stack and CCM data not)
    if any(not in_flash(key[0]) for key in stats.blocks):
        i_wait += stats.sram_accesses
    if flash_reads is not None:
        wait_typ = i_wait + ws * dcache_misses(flash_reads, model)
        wait_max = wait_typ
    else:
        wait_typ = wait_max = float(i_wait + ws * loads)  # no addresses: every load misses (bound)
    return CycleEstimate(float(total[0]), float(total[1]), float(total[2]), float(wait_typ), float(wait_max),
                         model.clock_hz)


def dcache_misses(addresses: Iterable[int], model: CycleModel = CycleModel(), lines: int | None = None) -> int:
    """Misses of an LRU cache of ``lines`` (default ``dcache_lines``) lines of ``line_bytes`` on an address stream."""
    n_lines = model.dcache_lines if lines is None else lines
    cache: OrderedDict[int, None] = OrderedDict()
    misses = 0
    for addr in addresses:
        line = addr // model.line_bytes
        if line in cache:
            cache.move_to_end(line)
            continue
        misses += 1
        cache[line] = None
        if len(cache) > n_lines:
            cache.popitem(last=False)
    return misses
