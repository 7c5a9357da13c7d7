"""Thumb-2 of the table walks' inner loops: compile ``fg_pair_sum`` (or ``fg_heap_sum``) alone and
count each loop's instructions per tree step (the issue-12 budget: <= 7 per visited node at -Os and -O2).

:func:`pair_loops` (:func:`heap_loops`) cross-compiles a one-line wrapper of ``fg_pair_sum`` (``fg_runtime.h`` from
``templates/c``, or another copy), disassembles the object with capstone and returns every loop
(a backward conditional branch and the instructions it closes) with the number of node-word
steps it does (the loads through a feature index: one per step), so a regression that adds
instructions, a branch or a leaf test to the loop is visible as a number.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

from ..core import paths
from ..core.cbuild import CPU_FLAGS, WARNING_FLAGS
from .toolchain import find_toolchain

_WRAPPER = ('#include "fg_runtime.h"\n'
            "int32_t fg_walk_probe(const fg_segment_t *seg, const uint32_t *xb);\n"
            "int32_t fg_walk_probe(const fg_segment_t *seg, const uint32_t *xb) { return WALK(seg, xb); }\n")


@dataclass(frozen=True)
class Loop:
    """One loop of the compiled walk: its instructions, steps (tree levels) and branches inside."""

    start: int
    end: int
    mnemonics: tuple[str, ...]
    steps: int
    inner_branches: int

    @property
    def instructions(self) -> int:
        return len(self.mnemonics)

    @property
    def per_step(self) -> float:
        return self.instructions / self.steps if self.steps else float("inf")


def _sections(opt: str, runtime_dir: Path, walk: str = "fg_pair_sum") -> list[bytes]:
    """Code of every non-empty .text section of the probe object (a section each with -ffunction-sections)."""
    from elftools.elf.elffile import ELFFile

    tc = find_toolchain()
    with tempfile.TemporaryDirectory(prefix="fg_walkcode_") as tmp:
        src, obj = Path(tmp) / "probe.c", Path(tmp) / "probe.o"
        src.write_text(_WRAPPER.replace("WALK", walk))
        tc.run([tc.gcc, *CPU_FLAGS, opt, *WARNING_FLAGS, "-ffunction-sections", "-I", str(runtime_dir),
                "-c", str(src), "-o", str(obj)])
        with open(obj, "rb") as fh:
            return [sec.data() for sec in ELFFile(fh).iter_sections()
                    if sec.name.startswith(".text") and sec.data_size]


def _is_branch(mnemonic: str) -> bool:
    return mnemonic.startswith(("b", "cb", "it")) and mnemonic not in ("bic", "bics", "bfi", "bfc")


def pair_loops(opt: str = "-Os", runtime_dir: Path | None = None, walk: str = "fg_pair_sum") -> list[Loop]:
    """The loops of ``walk`` (``fg_pair_sum``) compiled with ``opt``; steps = feature extractions (``and #15``)."""
    import capstone

    md = capstone.Cs(capstone.CS_ARCH_ARM, capstone.CS_MODE_THUMB | capstone.CS_MODE_MCLASS)
    loops = []
    for code in _sections(opt, runtime_dir or paths.runtime_dir(), walk):
        insns = list(md.disasm(code, 0))
        for k, ins in enumerate(insns):
            if not (_is_branch(ins.mnemonic) and ins.mnemonic.startswith("b") and ins.op_str.startswith("#")):
                continue
            target = int(ins.op_str.lstrip("#"), 0)
            if target > ins.address or ins.mnemonic in ("b", "b.w", "b.n", "bl"):
                continue  # forward, or an unconditional back jump (a loop's closing branch is conditional here)
            body = [i for i in insns[: k + 1] if i.address >= target]
            steps = sum(1 for i in body if i.mnemonic.startswith("and") and i.op_str.endswith(("#15", "#0xf")))
            inner = sum(1 for i in body[:-1] if _is_branch(i.mnemonic))
            loops.append(Loop(target, ins.address, tuple(i.mnemonic for i in body), steps, inner))
    return loops


def heap_loops(opt: str = "-Os", runtime_dir: Path | None = None) -> list[Loop]:
    """The loops of ``fg_heap_sum`` (heap trees, then the pair trees' loops) compiled with ``opt``."""
    return pair_loops(opt, runtime_dir, "fg_heap_sum")
