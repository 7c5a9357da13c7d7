"""The personalisation task in the control firmware (docs/personalise.md "In the control firmware"):
the example firmware (examples/m4_firmware, BOARD=mps2_an386, gcc -Os) built as today and with
PERSONALISE=1 (-DFG_FIRMWARE_PERSONALISE), run on qemu (-icount shift=0: 1 instruction = 1 ns; SysTick
counts the 25 MHz clock, 40 instructions per count, 25 000 counts per 1 ms tick) over subject 2014001's
real walking stream (5 780 ticks). Flash / RAM of both images (arm-none-eabi-size: flash = text + data,
RAM = data + bss, the 8 KiB stack included; both hold the replay harness' recording and trace) and what
a device adds; the tick's added cost = the sampler + output stage
(fg_firmware_pers_tick: fg_control_features, fg_pers_sample, fg_pers_output) timed with SysTick in the
ISR (PERS_PROFILE=1; mean and max over the ticks, 40-instruction resolution), and the whole tick's
longest run; late ticks; what the task did.

Base: RandomForestRegressor(10, max_depth=6) on causal thigh4 features of 17 subjects, the task's default
configuration (10 trees, depth 6 per update).

Run:  python benchmarks/bench_fwpers.py [--out results/fwpers.md]   (~30 s, two builds and qemu runs)
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

from bench_isrproof import write_table

from forestgen import personalise as P
from forestgen.codegen import export_forest
from forestgen.device_features import DeviceFeatureConfig
from forestgen.firmware_qemu import qemu_personalise, qemu_replay

SUBJECT = "2014001"
KEY = bytes(range(32))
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
        q = qemu_personalise(d / "exp", "pm", s.raw, mass, d / "pers", cfg, table, KEY, profile=True)
        f0, r0 = sizes(d / "plain" / "build" / "firmware.elf")
        f1, r1 = sizes(d / "pers" / "build" / "firmware.elf")
        report = symbol_bytes(d / "pers" / "build" / "firmware.elf", "fg_fwp_out")
        region = symbol_bytes(d / "pers" / "build" / "firmware.elf", "fg_fwp_flash_mem")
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
            "| tick (personalising image) | instructions |", "| --- | ---: |",
            f"| sampler + output stage, mean per tick | {mean:,.0f} |",
            f"| sampler + output stage, max | {q.stage_counts[1] * INSTR_PER_COUNT:,} |",
            f"| whole tick (ISR: sensors, control step, stage, motor, watchdog), max | "
            f"{q.tick_max_counts * INSTR_PER_COUNT:,} of {q.period_counts * INSTR_PER_COUNT:,} per period |", "",
            f"task: {q.counters['installed']} installed, {q.counters['confirmed']} confirmed, events (control step): {ev}"]
    write_table(rows, args.out)


if __name__ == "__main__":
    main()
