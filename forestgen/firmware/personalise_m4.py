"""Cortex-M4 cost of one background step of the personalisation task (docs/personalise.md, "Cost of a
step on the M4"): ``firmware_sim/mains/fg_pers_bench.c`` + the task, the A/B loader, the flash model and
Monocypher, built like ``forestgen fitbench``'s image, run in the emulator (unicorn, the cycle model
of docs/target.md) on a recorded walk. The measured call is the ``fg_pers_step`` that installs: gates,
resampling, base fit, the fit in chunks streamed to the slot, self-tests, MAC and CRC, validation
from flash, commit. The image it leaves in the slot must equal the Python specification's bytes.
"""

from __future__ import annotations

import bisect
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.errors import DataError, VerificationError
from ..core.paths import firmware_dir, monocypher_dir, runtime_dir
from ..device.personalise import EVENTS, PersonaliseConfig, Personaliser, run_stream
from ..target import Emulator, MemoryConfig, build_image, estimate_cycles
from ..update.blob import BaseAbi
from ..update.provision import Provision
from .personalise_c import load_lib
from .personalise_qemu import write_data

SECTOR, SLOT_SECTORS = 16384, 8  # the bench's flash: 16 KiB sectors, 128 KiB slots (FG_PB_*)
CFLAGS = ["-O2", "-mgeneral-regs-only", "-fno-tree-loop-distribute-patterns"]  # forestgen fitbench's
SOURCES = ("mains/fg_pers_bench.c", "fg_personalise.c", "ab/fg_ab.c", "ab/fg_flash_sim.c", "fg_mem.c")
# STM32F405/407 typical flash times at x32 parallelism (DS8626 Rev 12, Table 40: t_prog, t_ERASE16KB): not
# emulated, listed beside the CPU cost
T_PROGRAM_WORD_US, T_ERASE_16K_MS = 16.0, 250.0


def _groups(name: str) -> str:
    """Which part of the step a function belongs to (for the breakdown)."""
    if name.startswith(("fg__fit", "fg_fit", "fg__pers_fit")):
        return "fit (fg_fit_segment in chunks)"
    if name.startswith(("crypto_", "blake2b")):
        return "MAC (BLAKE2b, Monocypher)"
    if name.startswith(("fg_forest_predict", "fg_forest_acc", "fg_preorder", "fg_pair", "fg_heap", "fg_ab_view_predict",
                        "fg__pers_predict", "fg__pers_tests_y", "fg_segment_selftest")):
        return "model walks (gates, self-tests)"
    if name.startswith(("fg_segment_validate", "fg__segment_validate", "fg__blob", "fg__ab_check", "fg__ab_verify",
                        "fg_ab_verify", "fg_ed25519")):
        return "validation from flash"
    if name.startswith(("fg_flash_", "fg__flash")):
        return "flash driver (simulated)"
    return "rest (task, staging, CRC, copies)"


def _by_function(emu: Any, image: Any, stats: Any) -> dict[str, int]:
    """Instructions executed per function symbol (blocks attributed to the code symbol holding them)."""
    code = sorted((s.address & ~1, s.address + s.size, s.name) for s in image.symbols.values()
                  if s.kind.lower() == "t" and s.size > 0)
    starts = [c[0] for c in code]
    out: dict[str, int] = {}
    for key, n in stats.blocks.items():
        i = bisect.bisect_right(starts, key[0]) - 1
        name = code[i][2] if i >= 0 and key[0] < code[i][1] else "?"
        out[name] = out.get(name, 0) + n * len(emu.block(key).insns)
    return out


def measure_step_m4(cfg: PersonaliseConfig, base_segments: Sequence[Any], abi: BaseAbi, table: np.ndarray,
                    unit: Provision, X: np.ndarray, work: Path | str, chunk_words: int | None = None,
                    tau: np.ndarray | None = None) -> dict[str, Any]:
    """Emulate the task over ``X`` (ticks × features) up to its first install and measure that step;
    ``chunk_words`` builds the task with that ``FG_PERS_CHUNK_WORDS`` (default: fg_personalise.h's);
    ``tau``: the rig's torque per tick (``fg_pers_sample_rig``; ``cfg.rig_torque``)."""
    X = np.ascontiguousarray(X, dtype=np.int16)
    py = Personaliser(cfg, base_segments, abi, table, unit)
    events = run_stream(py, X, tau=tau)
    k = next((t for t, e in events if e == "installed"), None)
    if k is None:
        raise DataError(f"the task installed nothing over these {X.shape[0]} ticks ({events}): no step to measure")
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    data = write_data(work / "fg_pq_data.c", cfg, base_segments[0], abi, unit, table, X[: k + 1], 2,
                      None if tau is None else np.asarray(tau)[: k + 1])
    defines = {"FG_PB_SECTOR": f"{SECTOR}u", "FG_PB_SLOT_SECTORS": f"{SLOT_SECTORS}u"}
    if chunk_words is not None:
        defines["FG_PERS_CHUNK_WORDS"] = f"{int(chunk_words)}u"
    fw, mono = firmware_dir(), monocypher_dir()
    memory = MemoryConfig(flash_origin=0x0, flash_size=4 << 20, ram_origin=0x20000000, ram_size=4 << 20,
                          stack_size=16384)
    image = build_image([*(fw / s for s in SOURCES), mono / "monocypher.c", data], work / "build", memory=memory,
                        include_dirs=[work, fw / "ab", runtime_dir(), mono], extra_cflags=CFLAGS, defines=defines,
                        name="fg_pers_bench")
    emu = Emulator(image, "fg_pers_bench_run", timeout_s=1800.0)
    arg = [int(np.int16(np.uint16(k & 0xFFFF))), int(np.int16(np.uint16(k >> 16))), 0]
    st, _ = emu.call([0, *arg])
    if st != 0:
        raise VerificationError(f"the bench's set-up failed with status {st}")
    emu.paint_stack()
    ev, stats = emu.call([1, *arg])
    stack = emu.stack_used()
    want = py.blobs[0]
    slot0 = image.symbol("fg_pb_flash_mem").address + 2 * SECTOR
    got = emu.read(slot0, len(want))  # read back the staged image
    if EVENTS[ev] != "installed" or got != want:
        raise VerificationError(f"the emulated step returned {EVENTS[ev] if 0 <= ev < len(EVENTS) else ev} and "
                                f"{'the same' if got == want else 'other'} image bytes than the Python specification")
    if stats.mix.get("fpu"):
        raise VerificationError(f"the step executed {stats.mix['fpu']} FPU instructions (integer only)")
    est = estimate_cycles(emu, stats, flash_reads=[])
    flash = image.symbol("fg_pb_flash").address
    ops = int.from_bytes(emu.read(flash + 16, 4), "little")  # fg_flash_t.ops
    syms = image.symbols
    per_fn = _by_function(emu, image, stats)
    groups: dict[str, int] = {}
    for name, n in per_fn.items():
        groups[_groups(name)] = groups.get(_groups(name), 0) + n
    ram = {"task (fg_pers_t)": syms["fg_pb_pers"].size, "A/B state (fg_ab_t)": syms["fg_pb_ab"].size,
           "fitter work buffers (static)": sum(s.size for n, s in syms.items() if n.startswith("wk.")),
           "flash driver state (fg_flash_t)": syms["fg_pb_flash"].size}
    code = {stem: sum(syms[s].size for s in image.object_symbols.get(stem, ())
                      if s in syms and syms[s].kind.lower() == "t")
            for stem in ("fg_personalise", "fg_ab", "monocypher", "fg_flash_sim")}
    if chunk_words is None:
        chunk_words = int(load_lib()[1].FG_PERS_CHUNK_WORDS)  # fg_personalise.h's default
    per_tree = min(2 * 200 - 1, (2 << cfg.max_depth) - 1)  # fg_pers_init's chunk_trees rule
    n_units = (len(want) + 7) // 8
    sectors = -(-len(want) // SECTOR)
    return {"n_trees": cfg.n_trees, "max_depth": cfg.max_depth, "n_nodes": int(next(e for e in py.log if e["event"] == "installed")["segment"].n_nodes),
            "image_bytes": len(want), "tick": int(k), "instructions": stats.instructions, "cycles": est.typical,
            "cycles_5ws": est.typical_flash, "ms": est.us(est.typical) / 1e3, "ms_5ws": est.us(est.typical_flash) / 1e3,
            "groups": groups, "stack_bytes": stack, "ram": ram, "code": code, "flash_ops": ops,
            "flash_hw_ms": sectors * T_ERASE_16K_MS + n_units * 2 * T_PROGRAM_WORD_US / 1e3, "sectors": sectors,
            "chunk_words": int(chunk_words), "chunk_trees": min(cfg.n_trees, int(chunk_words) // per_tree),
            "target": "measured" if cfg.target_measured else "normative, rig judges" if cfg.rig_torque else "normative"}


def _n(x: float) -> str:
    return f"{x:,.0f}".replace(",", " ")


def markdown(runs: dict[str, Any] | Sequence[dict[str, Any]], command: str) -> str:
    """The table of docs/personalise.md ("Cost of a step on the M4"): one measurement, or several side by
    side (e.g. the default chunk buffer and one chunk for the whole segment)."""
    runs = [runs] if isinstance(runs, dict) else list(runs)

    def row(label: str, cell: Any) -> str:
        return f"| {label} | " + " | ".join(cell(m) for m in runs) + " |"

    head = " | ".join(f"{m['target']} target, FG_PERS_CHUNK_WORDS = {_n(m['chunk_words'])} ({m['chunk_trees']} trees a "
                      "chunk)" for m in runs)
    names = sorted(runs[0]["groups"], key=lambda g: -runs[0]["groups"][g])
    lines = [f"Reproduce: `{command}`", "", f"| Cortex-M4 (emulated), the background step that installs | {head} |",
             "| --- |" + " --- |" * len(runs),
             row("segment", lambda m: f"{m['n_trees']} trees, depth ≤ {m['max_depth']}, {_n(m['n_nodes'])} node words"),
             row("the installing step (at tick)", lambda m: _n(m["tick"])),
             row("image staged", lambda m: f"{_n(m['image_bytes'])} B into a {SLOT_SECTORS} × {SECTOR // 1024} KiB slot"),
             row("instructions", lambda m: _n(m["instructions"])),
             row("cycles, zero wait states (typical)", lambda m: f"{_n(m['cycles'])} = **{m['ms']:.1f} ms** at 168 MHz"),
             row("cycles, 5 flash wait states on code fetch", lambda m: f"{_n(m['cycles_5ws'])} = {m['ms_5ws']:.1f} ms")]
    lines += [row(f"— {g}", lambda m, g=g: f"{_n(m['groups'].get(g, 0))} ({100 * m['groups'].get(g, 0) / m['instructions']:.1f} %)")
              for g in names]
    lines += [row("flash operations (erase, 8-byte program units)", lambda m: f"{_n(m['flash_ops'])} ({m['sectors']} erases)"),
              row("flash busy time, STM32F405/407 typical, DS8626 Table 40 (not emulated)", lambda m: f"≈ {_n(m['flash_hw_ms'])} ms"),
              *(row(f"static RAM: {k}", lambda m, k=k: f"{_n(m['ram'][k])} B") for k in runs[0]["ram"]),
              row("stack (high-water mark of the step)", lambda m: f"{_n(m['stack_bytes'])} B"),
              row("peak RAM (static + stack)", lambda m: f"**{_n(sum(m['ram'].values()) + m['stack_bytes'])} B**"),
              *(row(f"code, {k}.c (-O2, linked)", lambda m, k=k: f"{_n(m['code'][k])} B") for k in runs[0]["code"]),
              row("image in the slot == forestgen.device.personalise's bytes", lambda m: "yes")]
    return "\n".join(lines) + "\n"


__all__ = ["measure_step_m4", "markdown"]
