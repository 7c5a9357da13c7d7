"""The deferred install of a single-bank STM32F405/407 (docs/personalise.md "Single-bank parts"): the
qemu proof image (forestgen.firmware.personalise_qemu) with the tick's code and both slots in one flash bank; the
user walks (the install is deferred: the bank rule refuses the erase), stands still (after 1 s the task
holds the motor output at zero, the tick acknowledges, the segment is fitted and installed while the
erase stalls the tick), walks on (the trial is judged and confirmed). The study's update (100 trees,
depth 10) at the datasheet's typical and maximum flash times, a tick every 100 000 instructions.

Base: RandomForestRegressor(10, max_depth=6) on causal thigh4 features of 17 subjects; stream: subject
2014001's C4 cycles, 900..2100, 5 s standing, 1930..5780 (10 050 ticks). The hold's length in ms:
ticks served in it + SysTick firings lost in its stalls (a period = 1 ms of the device; 100 000
instructions are fewer than a 168 MHz M4's 1 ms, so the fit spans more of them than on the device).

First, whether walking can open the window: the longest run of kept samples (100 Hz) whose shank velocity
stays within the window's ±20 deg/s, on the device features of 3 subjects' recorded cycles at both speeds.

Run:  python benchmarks/bench_singlebank.py [--out results/singlebank.md] [--no-qemu]   (~2 min, two qemu runs)
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
from bench_isrproof import status_note, write_table

from forestgen.device import personalise as P
from forestgen.device.features import DeviceFeatureConfig
from forestgen.firmware.personalise_qemu import STM32F405_SINGLE_BANK, run_on_qemu
from forestgen.update.blob import BaseAbi
from forestgen.update.provision import Provision

SUBJECT = "2014001"
UNIT = Provision.new()  # a unit of this run: its own device id and board key
STILL_SUBJECTS = ("2014001", "2014004", "2014007")
STAND_TICKS = 5000  # the user stands 5 s: the whole hold (up to ~4.5 s at the maximum times) falls in it


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="also write the table here")
    ap.add_argument("--no-qemu", action="store_true", help="only the walking-stillness table")
    args = ap.parse_args()
    fp, table, X_ref, _ = P.held_out_base(SUBJECT)
    cfg = P.single_bank_config(P.default_config(fp, X_ref, n_trees=100, max_depth=10), fp)
    still = still_runs(fp, cfg)
    if args.no_qemu:
        write_table(still, args.out)
        return
    X, n_walk = P.walk_stop_walk(P.walking_stream(SUBJECT, DeviceFeatureConfig.from_forest(fp)).X, fp.feature_names,
                                 stand_ticks=STAND_TICKS, resume=(1930, 5780))
    py = P.Personaliser(cfg, fp.segments[:1], BaseAbi.from_forest(fp), table, UNIT)
    P.run_stream(py, X[:n_walk])
    runs = {"typical (erase 1 s / 128 KB, 16 µs / word)": STM32F405_SINGLE_BANK,
            "maximum (erase 2 s / 128 KB, 100 µs / word)": dataclasses.replace(STM32F405_SINGLE_BANK,
                                                                              erase_us=2_000_000, word_us=100)}
    rows = ["| single-bank F405/407, flash | ticks | late outside the hold | deferred at tick | hold: ticks served "
            "+ lost = ms | late in the hold | longest tick stall, ms | nonzero motor commands in the hold "
            "(model asked) | erases without the hold | events | C == Python blob |", "| --- " * 11 + "|"]
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, flash) in enumerate(runs.items()):
            q = run_on_qemu(cfg, fp.segments[:1], BaseAbi.from_forest(fp), table, UNIT, X, Path(tmp) / str(i),
                            timeout_s=900.0, flash=flash, request_tick=n_walk)  # consent as the user stops
            ev = ", ".join(f"{k} {e}" for k, e in q.events)
            rows.append(f"| {name} | {q.ticks} | {q.late} | {q.events[0][0] if q.events else '-'} | "
                        f"{q.held} + {q.lost} = {q.held + q.lost} | {q.late_held} | "
                        f"{q.max_isr_stall_instr / q.period_instr:.0f} | {q.motor_held} ({q.model_held}) | "
                        f"{q.erases_unheld} | {ev} | {'yes' if q.blobs[:1] == py.blobs[:1] else 'no'} |")
            rows[-1] += status_note(q.status)
    write_table(still + [""] + rows, args.out)


def still_runs(fp: object, cfg: P.PersonaliseConfig) -> list[str]:
    """The longest run of kept samples within the window's stillness band while walking, per subject and speed."""
    rows = [f"| walking (device features, 2 cycles × 2) | kept samples | longest run with \\|shank velocity\\| "
            f"<= {P.STILL_DEG_S:g} deg/s | the window needs |", "| --- " * 4 + "|"]
    for subject in STILL_SUBJECTS:
        for cond in ("C4", "C5"):
            X = P.walking_stream(subject, DeviceFeatureConfig.from_forest(fp), cycles=((cond, "r"), (cond, "l")),
                                 repeats=2).X
            v = np.abs(X[:: cfg.decimate, cfg.hs_feature].astype(int)) <= cfg.still_vel
            edges = np.flatnonzero(np.diff(np.concatenate([[0], v.astype(int), [0]])))
            longest = int((edges[1::2] - edges[::2]).max()) if edges.size else 0
            rows.append(f"| {subject} {cond} | {v.size} | {longest} | {cfg.still_samples} |")
    return rows


if __name__ == "__main__":
    main()
