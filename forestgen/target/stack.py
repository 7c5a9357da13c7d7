"""Stack frames of a linked Cortex-M4 image, read from its code - the naked assembly functions included.

``-fstack-usage`` reports what the compiler allocated: 0 B for a naked function, whose frame its own
assembly pushes (``fg_pair_sum_m4`` and ``fg_heap_sum_m4`` of ``fg_runtime.h``, the Thumb-2 loops of
``fg_fit.h``). :func:`stack_frames` disassembles every function and follows the stack pointer: ``push``,
``stmdb sp!``, ``vpush`` and ``sub sp`` deepen it, ``pop``, ``ldmia sp!``, ``vpop`` and ``add sp`` release it; a
return (``pop {..., pc}``, ``bx lr``) ends a path, after which the code (an out-of-line block reached from
the body) continues at the depth the prologue set. The result is each function's deepest frame in bytes,
the figure a static stack analysis must use (``FG_*_STACK_BYTES`` of the headers; docs/target.md "Stack").
It assumes balanced paths (every push popped before a branch joins) - true of the compiler's code and of the
runtime's hand-written loops, which the tests compare with ``-fstack-usage`` and with the emulator.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Mapping

from ..core.errors import ToolchainError
from .image import Image

_REGS = re.compile(r"\{([^}]*)\}")
_IMM = re.compile(r"#(0x[0-9a-fA-F]+|\d+)")


def _count_regs(op_str: str) -> int:
    m = _REGS.search(op_str)
    if m is None:
        return 0
    n = 0
    for part in m[1].split(","):
        part = part.strip()
        if "-" in part:
            a, b = (int(re.sub(r"\D", "", x) or 0) for x in part.split("-"))
            n += b - a + 1
        elif part:
            n += 1
    return n


def _sp_delta(mnemonic: str, op_str: str) -> tuple[int, bool]:
    """(bytes the instruction moves the stack pointer down, whether it returns)."""
    m = mnemonic.split(".")[0]
    ops = op_str.replace(" ", "")
    if m == "push" or (m in ("stmdb", "stmfd") and ops.startswith("sp!")):
        return 4 * _count_regs(op_str), False
    if m == "vpush":
        return 8 * _count_regs(op_str) if "d" in op_str else 4 * _count_regs(op_str), False
    if m == "pop" or (m in ("ldm", "ldmia", "ldmfd") and ops.startswith("sp!")):
        return -4 * _count_regs(op_str), "pc" in op_str
    if m == "vpop":
        return (-8 if "d" in op_str else -4) * _count_regs(op_str), False
    if m in ("sub", "subw", "add", "addw") and (ops.startswith("sp,sp,#") or ops.startswith("sp,#")):
        imm = _IMM.search(op_str)
        value = int(imm[1], 0) if imm else 0
        return (value if m.startswith("sub") else -value), False
    if m == "bx" and ops == "lr":
        return 0, True
    if m == "ldr" and ops.startswith("pc,[sp]"):  # ldr pc, [sp], #4: a one-register pop of the return address
        imm = _IMM.search(op_str)
        return -(int(imm[1], 0) if imm else 4), True
    if m == "str" and ops.endswith("]!") and ",[sp,#-" in ops:  # str rX, [sp, #-4]!: a one-register push
        imm = re.search(r"#-(0x[0-9a-fA-F]+|\d+)", op_str)
        return (int(imm[1], 0) if imm else 4), False
    return 0, False


def function_frame(code: bytes, address: int) -> int:
    """Deepest stack frame (bytes) of one function's code (Thumb-2), see the module doc."""
    import capstone

    cs = capstone.Cs(capstone.CS_ARCH_ARM, capstone.CS_MODE_THUMB | capstone.CS_MODE_MCLASS)
    cs.skipdata = True  # literal pools inside the code: decode on past them
    depth = deepest = 0
    prologue: int | None = None
    for ins in cs.disasm(code, address):
        delta, returns = _sp_delta(ins.mnemonic, ins.op_str)
        if prologue is None and delta <= 0:
            prologue = depth  # the first instruction that does not grow the stack ends the prologue
        if returns:
            depth = prologue or 0
            continue
        depth = max(depth + delta, 0)
        deepest = max(deepest, depth)
    return deepest


def _calls(code: bytes, address: int) -> list[int]:
    """What one function's code may call: the targets of its ``bl``, and every Thumb address in its literal
    pool (a function loaded into a register for ``blx``: counted as a callee, a safe over-approximation)."""
    import capstone

    cs = capstone.Cs(capstone.CS_ARCH_ARM, capstone.CS_MODE_THUMB | capstone.CS_MODE_MCLASS)
    cs.skipdata = True  # literal pools inside the code: decode on past them
    direct = [int(ins.op_str.lstrip("#"), 0) for ins in cs.disasm(code, address)
              if ins.mnemonic.split(".")[0] == "bl" and ins.op_str.startswith("#")]
    pooled = [int.from_bytes(code[k : k + 4], "little") & ~1 for k in range((-address) % 4, len(code) - 3, 2)
              if int.from_bytes(code[k : k + 4], "little") & 1]
    return direct + pooled


def worst_stack(image: Image, function: str) -> int:
    """Worst-case stack of a call to ``function``: its frame plus the deepest chain of calls below it (``bl``
    targets and the functions whose address its code loads; recursion: ToolchainError)."""
    frames = stack_frames(image)
    by_addr = {s.address & ~1: n for n, s in image.symbols.items() if n in frames}
    code = _function_code(image)

    def depth(name: str, seen: tuple[str, ...]) -> int:
        if name in seen:
            raise ToolchainError(f"recursion through {name}: no bounded stack")
        start, data = code[name]
        callees = [by_addr[t] for t in _calls(data, start) if t in by_addr]
        return frames[name] + max((depth(c, (*seen, name)) for c in callees), default=0)

    return depth(function, ())


def _function_code(image: Image) -> dict[str, tuple[int, bytes]]:
    from elftools.elf.elffile import ELFFile

    with open(image.elf, "rb") as fh:
        elf = ELFFile(fh)
        segs = [(s["p_vaddr"], s.data()) for s in elf.iter_segments() if s["p_type"] == "PT_LOAD" and s["p_filesz"]]
    out = {}
    for name, sym in image.symbols.items():
        if sym.kind.lower() != "t" or sym.size == 0:
            continue
        start = sym.address & ~1
        for base, data in segs:
            if base <= start < base + len(data):
                out[name] = (start, bytes(data[start - base : start - base + sym.size]))
                break
    return out


def stack_frames(image: Image) -> dict[str, int]:
    """Function name -> its deepest frame in bytes, for every function of the linked image."""
    return {name: function_frame(data, start) for name, (start, data) in _function_code(image).items()}


def read_stack_usage(build_dir: Path | str) -> Mapping[str, tuple[int, str]]:
    """``-fstack-usage`` files of a build folder: function name -> (bytes, qualifier)."""
    out: dict[str, tuple[int, str]] = {}
    for su in Path(build_dir).glob("*.su"):
        for line in su.read_text().splitlines():
            parts = line.split("\t")
            if len(parts) == 3:
                out[parts[0].rsplit(":", 1)[-1]] = (int(parts[1]), parts[2])
    return out
