"""The fault-injection table (docs/target.md "The fault path"): each fault of fg_board_replay.c injected at
control step 100 of the example firmware (examples/m4_firmware, BOARD=mps2_an386, gcc -Os) replaying subject
2014001's C4 trial on qemu -M mps2-an386 -icount shift=0 (one instruction = 1 ns of qemu time; SysTick counts
the 25 MHz clock, 40 ns a count): which exception caught it, what the motor did, within how many µs of qemu
time, and what the next boot did (300 steps without a resume request, then one run with a request).

Base: RandomForestRegressor(8, max_depth=6) on study4 features of 17 subjects (tests/helpers.base_and_bad_update);
the RAM-table faults on the same model exported with --place ram; the installed image's bit flip on the clinic
build (CLINIC=1) that installed tests/helpers.clinic_release's signed 8-tree update from a stream starting at
step 200 (committed near step 550), the flip at step 800.

Run:  python benchmarks/bench_faults.py [--out results/faults.md]   (~40 s, one qemu run per fault and one with a resume request)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from bench_isrproof import write_table

from forestgen.codegen.export import export_forest, read_manifest
from forestgen.device.features import DeviceFeatureConfig, quantize_sensors
from forestgen.firmware.host import trial_signals
from forestgen.firmware.qemu import CLINIC_FAULTS, FAULTS, RAM_TABLE_FAULTS, qemu_fault
from forestgen.update import transport

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from helpers import base_and_bad_update, clinic_release  # noqa: E402

EXCEPTIONS = {2: "NMI", 3: "HardFault", 4: "MemManage", 5: "BusFault", 6: "UsageFault", 16: "IRQ 0 (unused)",
              0x100: "the tables' CRC (background check)", 0x103: "the installed image's CRC (background check)"}
CAUSES = {0: "power-on", 1: "pin", 2: "watchdog", 3: "fault", 4: "software", 5: "brown-out", 6: "low power"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="fg_faults_"))
    base_dir, fp, _, _ = base_and_bad_update(work / "base", work / "upd", "qm", "qupd", n_trees=8)
    ram_dir = work / "ram"
    export_forest(fp, ram_dir, "qm", place="ram")
    cfg = DeviceFeatureConfig.from_manifest(read_manifest(base_dir, "qm"), 1000, 6.0)
    sig = trial_signals("2014001", "C4", cfg.channels, 1000)
    raw, mass_g = quantize_sensors(sig.angles_deg), int(round(sig.mass_kg * 1000))
    rows = ["| fault injected (step 100) | caught by | CFSR | motor | to the safe state: SysTick counts (µs, qemu) | next boot | "
            "300 steps after: motor enables / nonzero torques |",
            "| --- | --- | --- | --- | --- | --- | --- |"]
    clinic = clinic_release(work / "clinic", work / "release")
    for kind, what in FAULTS.items():
        if kind in CLINIC_FAULTS:
            r = qemu_fault(clinic["dir"], "qm", clinic["raw"], clinic["mass_g"], work / f"f{kind}", kind, step=800,
                           clinic=(transport.stream(clinic["image"]), 200, clinic["unit"]))
            what += f" (step 800, a {len(clinic['image'])} B image)"
        else:
            r = qemu_fault(ram_dir if kind in RAM_TABLE_FAULTS else base_dir, "qm", raw, mass_g, work / f"f{kind}", kind)
        caught = EXCEPTIONS.get(r.record["kind"], str(r.record["kind"]))
        if r.record["kind"] == 2:
            caught += " (watchdog)" if r.record["nmi"] == 2 else ""
        rows.append(f"| {what} | {caught} | {r.record['cfsr']:#x} | disabled (fg_board_motor_disable) | "
                    f"{round(r.to_safe_us * 25)} ({r.to_safe_us:.2f}) | {CAUSES.get(r.reset_cause, r.reset_cause)}: attended restart | "
                    f"{r.motor_enables} / {r.nonzero_torques} |")
    r = qemu_fault(base_dir, "qm", raw, mass_g, work / "resume", 4, resume=150)
    rows += ["", f"With a resume request from step 150 of the second boot (UsageFault): the motor enabled "
             f"{r.motor_enables}×, the first nonzero torque at step {r.first_torque[0]} ({r.first_torque[1]} "
             f"in the N·m Q format: one slew step from zero), {r.nonzero_torques} nonzero torques in 300 steps."]
    write_table(rows, args.out)


if __name__ == "__main__":
    main()
