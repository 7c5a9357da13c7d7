"""The personalisation task in the control firmware (docs/personalise.md "In the control firmware"):
the example firmware (examples/m4_firmware, BOARD=mps2_an386, gcc -Os) built as today and with
PERSONALISE=1 (-DFG_FIRMWARE_PERSONALISE), run on qemu (-icount shift=0: 1 instruction = 1 ns; SysTick
counts the 25 MHz clock, 40 instructions per count, 25 000 counts per 1 ms tick) over subject 2014001's
real walking stream (5 780 ticks). Flash / RAM of both images (arm-none-eabi-size: flash = text + data,
RAM = data + bss, the 8 KiB stack included; both hold the replay harness' recording and trace) and what
a device adds; the tick's added cost = the sampler + output stage
(fg_firmware_pers_tick: fg_control_features, fg_pers_sample, fg_pers_output) timed with SysTick in the
ISR (PERS_PROFILE=1; mean and max over the ticks, 40-instruction resolution) and on the Cortex-M4
emulator with the cycle model (firmware_sim/mains/fg_fwp_bench.c: every tick's stage, the envelope's real
commands), and the whole tick's longest run; late ticks; what the task did.

Base: RandomForestRegressor(10, max_depth=6) on causal thigh4 features of 17 subjects, the task's default
configuration (10 trees, depth 6 per update).

Run:  python benchmarks/bench_fwpers.py [--out results/fwpers.md]   (~1 min: two firmware builds on qemu, the stage on the M4 emulator)
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

import numpy as np
from bench_isrproof import write_table

from forestgen.codegen.export import export_forest
from forestgen.device import personalise as P
from forestgen.device.features import DeviceFeatureConfig
from forestgen.firmware.personalise_qemu import qemu_personalise
from forestgen.firmware.qemu import qemu_replay
from forestgen.update.blob import BaseAbi
from forestgen.update.provision import Provision

SUBJECT = "2014001"
UNIT = Provision.new()  # a unit of this run: its own device id and board key
INSTR_PER_COUNT = 40


def sizes(elf: Path) -> tuple[int, int]:
    """(flash, RAM) bytes of an ELF: text + data, data + bss."""
    out = subprocess.run(["arm-none-eabi-size", "-B", str(elf)], capture_output=True, text=True, check=True).stdout
    text, data, bss = (int(v) for v in out.splitlines()[1].split()[:3])
    return text + data, data + bss


def symbol_bytes(elf: Path, *names: str) -> int:
    """Total size of the named symbols of an ELF (arm-none-eabi-nm -S)."""
    out = subprocess.run(["arm-none-eabi-nm", "-S", str(elf)], capture_output=True, text=True, check=True).stdout
    return sum(int(f[1], 16) for f in (ln.split() for ln in out.splitlines()) if len(f) == 4 and f[3] in names)


def stage_m4(cfg, fp, table, X: np.ndarray, cmd: np.ndarray, work: Path) -> dict[str, float]:
    """The stage on the Cortex-M4 emulator (firmware_sim/mains/fg_fwp_bench.c, gcc -Os as the firmware): every
    tick's fg_pers_sample + fg_pers_output measured (instructions, cycle model typical, zero wait
    states), fg_pers_step between the ticks (not measured)."""
    from forestgen.core.paths import firmware_dir, monocypher_dir, runtime_dir
    from forestgen.firmware.personalise_qemu import write_data
    from forestgen.target import Emulator, MemoryConfig, build_image, estimate_cycles

    work.mkdir(parents=True, exist_ok=True)
    data = write_data(work / "fg_pq_data.c", cfg, fp.segments[0], BaseAbi.from_forest(fp), UNIT, table, X[:1], 2)
    fw, mono = firmware_dir(), monocypher_dir()
    memory = MemoryConfig(flash_origin=0x0, flash_size=4 << 20, ram_origin=0x20000000, ram_size=4 << 20,
                          stack_size=16384)
    image = build_image([fw / "mains" / "fg_fwp_bench.c", fw / "fg_personalise.c", fw / "ab" / "fg_ab.c",
                         fw / "ab" / "fg_flash_sim.c", fw / "fg_mem.c", mono / "monocypher.c", data], work / "build",
                        memory=memory, include_dirs=[work, fw / "ab", runtime_dir(), mono], name="fg_fwp_bench")
    emu = Emulator(image, "fg_fwp_bench_run", timeout_s=600.0)
    if emu.call([0] * 7)[0] != 0:
        raise SystemExit("the stage bench's boot failed")
    ins, cyc, events = [], [], 0
    for x, c in zip(X, cmd):
        u = int(c) & 0xFFFFFFFF
        half = [int(np.int16(np.uint16(u & 0xFFFF))), int(np.int16(np.uint16(u >> 16)))]
        out, st = emu.call([1, *(int(v) for v in x), *half])
        if out != int(c):
            raise SystemExit(f"fg_pers_output changed the command ({out} != {int(c)}) without a hold")
        ins.append(st.instructions)
        cyc.append(estimate_cycles(emu, st, flash_reads=[]).typical)
        events += int(emu.call([2] + [0] * 6)[0] != 0)
    return {"ins_mean": float(np.mean(ins)), "ins_max": int(np.max(ins)), "cyc_mean": float(np.mean(cyc)),
            "cyc_max": float(np.max(cyc)), "events": events}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    fp, table, X_ref, _ = P.held_out_base(SUBJECT)
    cfg = P.default_config(fp, X_ref)
    s = P.walking_stream(SUBJECT, DeviceFeatureConfig.from_forest(fp))
    mass = int(round(s.mass_kg * 1000))
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        export_forest(fp, d / "exp", "pm")
        plain = qemu_replay(d / "exp", "pm", s.raw, mass, d / "plain")
        q = qemu_personalise(d / "exp", "pm", s.raw, mass, d / "pers", cfg, table, UNIT, profile=True)
        f0, r0 = sizes(d / "plain" / "build" / "firmware.elf")
        f1, r1 = sizes(d / "pers" / "build" / "firmware.elf")
        report = symbol_bytes(d / "pers" / "build" / "firmware.elf", "fg_fwp_out")
        region = symbol_bytes(d / "pers" / "build" / "firmware.elf", "fg_fwp_flash_mem")
        m4 = stage_m4(cfg, fp, table, s.X, plain.torque, d / "m4")
    n = q.trace.stats["steps"]
    mean = q.stage_counts[0] * INSTR_PER_COUNT / max(n, 1)
    ev = ", ".join(f"{e} ({k})" for k, e in q.events)
    rows = ["| image | flash (B) | RAM (B) | ticks / late | overruns |", "| --- | ---: | ---: | ---: | ---: |",
            f"| firmware (as today) | {f0:,} | {r0:,} | {plain.stats['steps']:,} / - | {plain.stats['overruns']} |",
            f"| firmware + FG_FIRMWARE_PERSONALISE | {f1:,} | {r1:,} | {n:,} / {q.late} | {q.trace.stats['overruns']} |",
            f"| added | {f1 - f0:+,} | {r1 - r0:+,} | | |",
            f"| added on a device (RAM without the replay's report buffer {report:,} B and the RAM standing in for "
            f"the update flash region {region:,} B, which a device has in flash) | {f1 - f0:+,} + {region:,} region "
            f"| {r1 - r0 - report - region:+,} | | |", "",
            "| added to the tick: sampler + output stage | mean per tick | max |", "| --- | ---: | ---: |",
            f"| Cortex-M4 emulator (fg_fwp_bench.c), instructions | {m4['ins_mean']:,.1f} | {m4['ins_max']:,} |",
            f"| Cortex-M4 emulator, cycles (model, typical, zero wait) | {m4['cyc_mean']:,.1f} | {m4['cyc_max']:,.0f} |",
            f"| qemu, in the firmware's ISR (SysTick, 40-instruction resolution), instructions | {mean:,.0f} | "
            f"{q.stage_counts[1] * INSTR_PER_COUNT:,} |", "",
            f"whole tick in the personalising firmware (ISR: sensors, control step, stage, motor, watchdog), max: "
            f"{q.tick_max_counts * INSTR_PER_COUNT:,} instructions of {q.period_counts * INSTR_PER_COUNT:,} per period "
            f"(qemu); the emulated stage's task saw {m4['events']} events", "",
            f"task: {q.counters['installed']} installed, {q.counters['confirmed']} confirmed, events (control step): {ev}"]
    write_table(rows, args.out)


if __name__ == "__main__":
    main()
