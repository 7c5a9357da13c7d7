"""The tick cost of the loop's risk controls on the Cortex-M4 (docs/personalise.md, "Cost of the checks"):
fg_control_step - features, sensor plausibility, the model and the base segment from one walk
(NAME_predict_split), the do-no-harm bound, range, watchdog, slew - against the same step of
firmware_sim/fg_control.c at ``--before`` (the loop without the plausibility checks and the bound), both
linked into the firmware image (fg_firmware_main.c, the STM32F4 bring-up, gcc -O2 as forestgen.target
builds it) and called on the emulator (unicorn, the cycle model of forestgen.target: typical cycles,
zero wait states) once per tick over subject 2014001's real walk (5 780 ticks, the device's raw
sensor samples), for an export of the main job's base alone and of the base with a clinic segment.
Then the plausibility counters of the loop (the host build, C, checked against the Python reference at
every step) on the same walk with sensor faults: every channel at the int16 rail, one channel frozen
at a plausible value, a one-tick spike, glitches on 1 % of the ticks, and the clean walk.

Run:  python benchmarks/bench_checks.py [--before 9b69138] [--out results/checks.md]   (~2-3 min)
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from pathlib import Path

import numpy as np
from bench_isrproof import write_table

from forestgen.codegen.export import export_forest, read_manifest
from forestgen.core.paths import REPO_DIR, firmware_dir
from forestgen.data.gait import load_cycles
from forestgen.device import personalise as P
from forestgen.device.envelope import TorqueEnvelope
from forestgen.device.features import DeviceFeatureConfig
from forestgen.device.plausibility import cause_names
from forestgen.firmware.host import EMULATED_PART, HostFirmware, loop_reference, render_features
from forestgen.firmware.replay import main_job_base
from forestgen.fixed.fixedpoint import FixedPointForest
from forestgen.target.boards import build_board_image
from forestgen.target.cycles import estimate_cycles
from forestgen.target.emulator import Emulator
from forestgen.target.image import MemoryConfig
from forestgen.update.blob import BaseAbi
from forestgen.update.provision import Provision

SUBJECT = "2014001"
BEFORE = "9b69138"  # the loop before the sensor plausibility and the do-no-harm bound


def image(export_dir: Path, control_c: Path, work: Path):
    """The firmware image of the export with ``control_c`` as the loop (forestgen.firmware.host.build_firmware_image's
    sources, one file swapped; the old loop has no fg_control_zero_command, the attended restart's, which the
    emulated ticks never call: a stub)."""
    manifest = read_manifest(export_dir, "ank")
    feat_c = render_features(DeviceFeatureConfig.from_manifest(manifest), "ank", work,
                             TorqueEnvelope.from_manifest(manifest, 1000), int(manifest["output_frac_bits"]),
                             walk=manifest.get("walk", "table"))[1]
    fw = firmware_dir()
    extra = []
    if control_c.parent != fw:
        extra = [work / "fg_zero_stub.c"]
        extra[0].write_text("void fg_control_zero_command(void);\nvoid fg_control_zero_command(void) {}\n")
    return build_board_image(EMULATED_PART, [feat_c, control_c, fw / "fg_firmware_main.c", fw / "fg_fault.c",
                                             fw / "fg_integrity.c", fw / "fg_board_emu.c", export_dir / "ank.c", *extra],
                             work, include_dirs=[work, export_dir], name="ank_firmware", fault_path=True,
                             memory=MemoryConfig())


def per_tick(img, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    em = Emulator(img, "fg_control_step", input_symbol="fg_firmware_raw")
    ins, cyc = [], []
    for row in raw:
        _, st = em.call(row)
        ins.append(st.instructions)
        cyc.append(estimate_cycles(em, st).typical)
    return np.array(ins), np.array(cyc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", default=BEFORE, help=f"the revision of fg_control.c compared with (default {BEFORE})")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="fg_checks_"))
    before = work / "before"
    before.mkdir()
    for f in ("fg_control.c", "fg_control.h"):  # the old loop with its own header (found first: its folder)
        (before / f).write_text(subprocess.run(["git", "-C", str(REPO_DIR), "show", f"{args.before}:firmware_sim/{f}"],
                                               check=True, capture_output=True, text=True).stdout)
    old = before / "fg_control.c"
    fp = main_job_base(SUBJECT, work)
    raw = P.walking_stream(SUBJECT, DeviceFeatureConfig.from_forest(fp)).raw
    # a clinic's update: the task's default fit of another subject's cycle towards the normative table
    other = P.walking_stream("2014004", DeviceFeatureConfig.from_forest(fp), repeats=1)
    rows = P.resample_q(other.X[other.heel_strikes[0] : other.heel_strikes[1] : 10])
    table = P.normative_table(load_cycles(), fp.leaf_frac_bits, [SUBJECT])[0]
    cfg = P.default_config(fp, other.X / 2.0 ** np.asarray(fp.input_frac_bits))
    seg = P.Personaliser(cfg, fp.segments[:1], BaseAbi.from_forest(fp), table, Provision.new()).fit(rows, table[0], 7)
    models = {"base alone (100 trees, depth 6)": fp,
              "base + a clinic segment (10 trees, depth 6)": FixedPointForest.from_words(
                  [fp.segments[0], seg], fp.input_frac_bits, fp.leaf_frac_bits, feature_names=fp.feature_names)}
    out = [f"fg_control_step per tick on the Cortex-M4 emulator (gcc -O2, typical cycles, zero wait states), "
           f"{raw.shape[0]} ticks of {SUBJECT}'s walk; before = firmware_sim/fg_control.c at {args.before}", "",
           "| exported model | loop | instructions: mean | max | cycles: mean | max | µs at 168 MHz: mean | max |",
           "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, model in models.items():
        d = work / name.split()[0] / ("clinic" if "clinic" in name else "base")
        export_forest(model, d, "ank")
        res = {}
        for loop, src in (("before", old), ("with the checks", firmware_dir() / "fg_control.c")):
            res[loop] = per_tick(image(d, src, d / loop.split()[0]), raw)
            ins, cyc = res[loop]
            out.append(f"| {name} | {loop} | {ins.mean():.1f} | {ins.max()} | {cyc.mean():.1f} | {cyc.max():.0f} | "
                       f"{cyc.mean() / 168:.2f} | {cyc.max() / 168:.2f} |")
        (i0, c0), (i1, c1) = res["before"], res["with the checks"]
        out.append(f"| {name} | added | {i1.mean() - i0.mean():+.1f} | {(i1 - i0).max():+d} | {c1.mean() - c0.mean():+.1f} "
                   f"| {(c1 - c0).max():+.0f} | {(c1.mean() - c0.mean()) / 168:+.2f} | {(c1 - c0).max() / 168:+.2f} |")
    out += ["", *fault_table(work, fp, raw)]
    write_table(out, args.out)


def faults(raw: np.ndarray) -> dict[str, np.ndarray]:
    """The walk with one sensor fault each (ticks from 1000; channel 1 = the knee unless said)."""
    rng = np.random.default_rng(0)
    rail = raw.copy()
    rail[1000:] = -32768  # every sensor stuck at INT16_MIN
    frozen = raw.copy()
    frozen[1000:2000, 1] = frozen[1000, 1]  # one channel frozen at a plausible value for 1 s
    spike = raw.copy()
    spike[1000, 1] += 20 * 64  # +20 deg for one tick
    glitch = raw.copy()
    hit = rng.random(raw.shape[0]) < 0.01
    glitch[hit, 1] += rng.choice([-5 * 64, 5 * 64], size=int(hit.sum())).astype(np.int16)  # ±5 deg, 1 % of the ticks
    return {"clean walk": raw, "every sensor at INT16_MIN (from tick 1000)": rail,
            "knee frozen 1 s at a plausible value": frozen, "knee +20 deg for one tick": spike,
            "knee ±5 deg glitches on 1 % of the ticks": glitch}


def fault_table(work: Path, fp, raw: np.ndarray) -> list[str]:
    d = work / "faults"
    export_forest(fp, d, "ank")
    fw = HostFirmware(d, "ank", build_dir=d / "host")
    mass = P.walking_stream(SUBJECT, DeviceFeatureConfig.from_forest(fp), repeats=1).mass_kg
    rows = ["the loop's sensor plausibility on the host build (C == the Python reference at every step), "
            f"{raw.shape[0]} ticks of {SUBJECT}'s walk (channels {', '.join(fw.config.channels)})", "",
            "| input | range faults | rate faults | stuck faults | channels | latched (cause, at tick) | "
            "ticks commanding 0 | last command, N·m/kg | C == Python |", "| --- | ---: | ---: | ---: | --- | --- | ---: | ---: | --- |"]
    for name, r in faults(raw).items():
        tr = fw.trace(r, mass)
        ref, _, _, pl = loop_reference(fw.config, fw.envelope, r, mass, fp, None, fw.plausibility)
        st = tr.stats
        same = np.array_equal(tr.torque, ref.command) and (st["range_faults"], st["rate_faults"], st["stuck_faults"]) \
            == (pl.range_faults, pl.rate_faults, pl.stuck_faults)
        chans = [c for i, c in enumerate(fw.config.channels) if st["fault_channels"] >> i & 1]
        latched = (f"{'+'.join(cause_names(st['fallback_cause']))}, {st['fallback_step'] - 1}" if st["fallback"] else "no")
        rows.append(f"| {name} | {st['range_faults']} | {st['rate_faults']} | {st['stuck_faults']} | "
                    f"{', '.join(chans) or '–'} | {latched} | {int(np.count_nonzero(tr.torque == 0))} | "
                    f"{tr.torque[-1] * 2.0 ** -fw.output_frac_bits:.3f} | {'yes' if same else 'NO'} |")
    return rows


if __name__ == "__main__":
    main()
