"""The study's update in the background of the 1 kHz tick, with flash stalls (docs/personalise.md,
"Never delaying a tick" and "Flash stalls"): the qemu proof image (forestgen.firmware.personalise_qemu) fits
and streams a 100-tree depth-10 segment in thread mode while the SysTick ISR runs the model and the
sampler, the simulated flash stalling its bank as an STM32F4's datasheet says (typical and maximum),
and once with the tick's code declared in the erased bank but the board descriptor saying otherwise;
last, a rig's run: the ISR feeds the recorded ankle moment to fg_pers_sample_rig and the task fits the
measured torque (``forestgen personalise --target measured``'s configuration) at the maximum times.

Base: RandomForestRegressor(10, max_depth=6) on causal thigh4 features of 17 subjects; stream: subject
2014001's C4 right and left cycles, 6 times back to back (11 580 ticks at 1 kHz).

Run:  python benchmarks/bench_isrproof.py [--out results/isrproof.md]   (~2-3 min, four qemu runs)
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

from forestgen.device import personalise as P
from forestgen.device.features import DeviceFeatureConfig
from forestgen.firmware.personalise_qemu import STM32F4_TYPICAL, STM32F4_WORST, run_on_qemu
from forestgen.update.blob import BaseAbi, Status
from forestgen.update.provision import Provision

SUBJECT = "2014001"
UNIT = Provision.new()  # a unit of this run: its own device id and board key


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="also write the table here")
    args = ap.parse_args()
    fp, table, X_ref, y_ref = P.held_out_base(SUBJECT)
    cfg = dataclasses.replace(P.default_config(fp, X_ref), n_trees=100, max_depth=10)
    rig = P.default_config(fp, X_ref, y_reference=y_ref, rig_torque=1, target_measured=1, n_trees=100, max_depth=10)
    stream = P.walking_stream(SUBJECT, DeviceFeatureConfig.from_forest(fp), repeats=6)
    X, tau = stream.X, P.rig_torque_q(stream.torque, fp.leaf_frac_bits)
    runs = {"STM32F4 typical (erase 1 s / 128 KB, 16 µs / word), tick out of the bank": (STM32F4_TYPICAL, cfg, None),
            "STM32F4 maximum (erase 2 s / 128 KB, 100 µs / word), tick out of the bank": (STM32F4_WORST, cfg, None),
            "maximum, tick in the erased bank, descriptor says it is not": (dataclasses.replace(
                STM32F4_WORST, bank_size=512 << 10, tick_in_banks=1), cfg, None),
            "STM32F4 maximum, tick out of the bank; a rig's measured torque (fg_pers_sample_rig), fitted to it":
                (STM32F4_WORST, rig, tau)}
    rows = ["| flash model | ticks | late | worst ISR, instr (% of period) | ticks the ISR waited for flash | "
            "heel strike → installed, ticks | first erase → installed | erases / program units | flash busy, ticks "
            "| events | C == Python blob |", "| --- " * 10 + "|"]
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, (flash, c, t)) in enumerate(runs.items()):
            py = P.Personaliser(c, fp.segments[:1], BaseAbi.from_forest(fp), table, UNIT)
            strike = P.run_stream(py, X, tau=t)[0][0]  # the heel strike that handed over the first cycle
            q = run_on_qemu(c, fp.segments[:1], BaseAbi.from_forest(fp), table, UNIT, X, Path(tmp) / str(i),
                            timeout_s=900.0, flash=flash, tau=t)
            inst = next((k for k, e in q.events if e == "installed"), None)
            ev = ", ".join(f"{k} {e}" for k, e in q.events)
            rows.append(f"| {name} | {q.ticks} | {q.late} | {q.max_isr_instr} "
                        f"({100 * q.max_isr_instr / q.period_instr:.1f} %) | {q.isr_stalled} | "
                        f"{'-' if inst is None else inst - strike} | {'-' if inst is None else inst - q.first_erase_tick} | "
                        f"{q.erases} / {q.programs} | {q.stall_instr / q.period_instr:.0f} | {ev} | "
                        f"{'yes' if q.blobs[:1] == py.blobs[:1] else 'no'} |")
            rows[-1] += status_note(q.status)
    write_table(rows, args.out)


def status_note(status: int) -> str:
    """What a row says after its cells when the image did not finish cleanly."""
    return "" if status == Status.OK else f" status {Status(status).name}"


def write_table(rows: list[str], out: Path | None) -> None:
    """Print the table and, with ``--out``, write it there too."""
    text = "\n".join(rows) + "\n"
    print(text)
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)


if __name__ == "__main__":
    main()
