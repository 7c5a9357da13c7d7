"""``forestgen personalise MODEL --subject S``: the device personalises itself over a recorded walk."""

from __future__ import annotations

import argparse
import re
import shlex
import sys
import tempfile
from pathlib import Path

from ..core import options

HELP = ("run the on-device personalisation task (C, checked against its Python specification) over a "
        "subject's recorded gait cycles and print what it did")


def _cycle(text: str) -> tuple[str, str]:
    m = re.fullmatch(r"(C4|C5)/([rl])", text)
    if not m:
        raise argparse.ArgumentTypeError(f"a cycle is CONDITION/SIDE, e.g. C4/r or C5/l; got {text!r}")
    return m.group(1), m.group(2)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, help="model file (forestgen train/adapt; its base segment) or an export folder")
    p.add_argument("--subject", required=True, help="whose recorded cycles the device walks (left out of the reference)")
    p.add_argument("--cycles", nargs="+", type=_cycle, default=[("C4", "r"), ("C4", "l")], metavar="COND/SIDE",
                   help="recorded cycles played back to back (default: C4/r C4/l)")
    p.add_argument("--repeats", type=options.int_range(1, 50), default=3, help="times the cycles are played (default 3)")
    p.add_argument("--trees", type=options.int_range(1, 128), default=10,
                   help="trees per fitted segment (default 10; the study's update: 100, --depth 10)")
    p.add_argument("--depth", type=options.int_range(1, 10), default=6, help="max depth (default 6)")
    p.add_argument("--confirm", type=options.int_range(1, 1000), default=3, help="good cycles to confirm (default 3)")
    p.add_argument("--worse-pct", type=options.int_range(0, 1000), default=20,
                   help="a trial cycle is good if its error is at most this %% above the base's (default 20: "
                        "docs/personalise.md, 'The trial judge')")
    p.add_argument("--r2-min", type=options.float_range(-1.0, 1.0), default=0.0,
                   help="base-fit gate: reject cycles whose base-model R² on the target is below (default 0)")
    p.add_argument("--skip-above", type=options.float_range(-1.0, 1.0), default=None, metavar="R2",
                   help="no update while the running model's R² on the target is at least this (default: always update)")
    p.add_argument("--write-normative", type=Path, default=None, metavar="FILE",
                   help="also write the flash table of the target (fg_normative.h, the subject left out) to FILE")
    p.add_argument("--normative-lag-ms", type=options.float_range(-500.0, 500.0), default=None, metavar="MS",
                   help="read the normative target this much later, circularly (the heel-strike detector's lag; "
                        "default: forestgen.device.personalise.NORMATIVE_LAG_MS, docs/personalise.md)")
    p.add_argument("--plain", action="store_true", help="run all segments (plain averaging), not the current band's")
    p.add_argument("--m4-cost", action="store_true",
                   help="also measure the Cortex-M4 cost of the background step that installs first (emulated: "
                        "instructions, cycles, ms at 168 MHz, RAM, stack, code; with the rig's torque also the "
                        "normative target beside it; docs/personalise.md)")
    p.add_argument("--target", choices=("normative", "measured"), default="normative",
                   help="fit target: the normative torque of the band (flash table, default) or the rig's measured "
                        "torque (the recorded ankle moment as the rig's torque channel; it also judges the trial)")
    p.add_argument("--rig-judge", action="store_true",
                   help="with --target normative: the rig's measured torque judges the trial (held-out cycles)")
    p.add_argument("--provision", type=Path, default=None, metavar="UNIT.fgpr",
                   help="the unit's provisioning record (forestgen provision: its device id and board key); "
                        "default: a new unit drawn for this run")


def run(args: argparse.Namespace) -> int:
    from ..core.outputs import check_output, write_atomic
    from ..device.personalise import NORMATIVE_LAG_MS, REASONS
    from ..firmware.replay import replay

    if args.write_normative is not None:
        check_output(args.write_normative)  # a bad path fails before any work
    from ..data.gait import check_subjects
    from ..firmware.replay import load_base

    check_subjects(args.subject)
    from ..update.provision import Provision, load_record

    unit = load_record(args.provision) if args.provision is not None else Provision.new()
    fp = load_base(args.model)
    if args.m4_cost:
        from ..target.toolchain import find_toolchain

        find_toolchain()  # fail fast with the install hint
    work = Path(tempfile.mkdtemp(prefix="fg_pers_m4_")) if args.m4_cost else None
    res = replay(fp, args.subject, args.cycles, args.repeats, unit=unit, m4_work=work, n_trees=args.trees,
                 max_depth=args.depth,
                 confirm_cycles=args.confirm, worse_pct=args.worse_pct, r2_min_q15=int(round(args.r2_min * 32768)),
                 speed_aware=0 if args.plain else 1, target=args.target, rig=args.rig_judge,
                 normative_lag_ms=NORMATIVE_LAG_MS if args.normative_lag_ms is None else args.normative_lag_ms,
                 r2_skip_q15=32769 if args.skip_above is None else int(round(args.skip_above * 32768)))
    c = res["counters"]
    judge = "measured torque" if res["config"].rig_torque else "normative target"
    print(f"# on-device personalisation: subject {res['subject']}, {len(res['cycles'])} recorded cycles "
          f"({', '.join(dict.fromkeys(res['cycles']))}), {res['ticks']} ticks at 1 kHz; target {args.target}, "
          f"trial judged on the {judge}")
    print()
    print("| cycles seen | " + " | ".join(f"rejected {r}" for r in REASONS) +
          " | skipped | fitted | installed | confirmed | rolled back | failed |")
    print("|" + " --- |" * (len(REASONS) + 7))
    print(f"| {c['cycles']} | " + " | ".join(str(c["rejected"][r]) for r in REASONS) +
          f" | {c['skipped']} | {c['fitted']} | {c['installed']} | {c['confirmed']} | {c['rolled_back']} | {c['failed']} |")
    print()
    print("events (tick: event): " + ", ".join(f"{k}: {e}" for k, e in res["events"]))
    r2 = res["r2"]
    if r2:
        print(f"R² vs the measured torque on the {r2['ticks_after']} ticks after the confirm: base "
              f"{r2['base_measured']:.3f}, personalised (what the device ran) {r2['device_measured']:.3f}")
    else:
        print("R² after the confirm: no confirmed update in this walk")
    same = "yes" if res["c_equals_python"] else "NO"
    print(f"C task == Python specification (events, counters, blob words): {same}, "
          f"{res['mismatched_words']} mismatching words in {len(res['blobs'])} blob(s) of {res['blobs']} bytes")
    if args.write_normative is not None:
        print(f"wrote {write_atomic(args.write_normative, res['normative_header'])}")
    d = res["device"]
    print(f"device: unit {unit.device_id.hex()}, slot {d['slot']}, trial {d['trial']}, "
          f"security floor {d['security_floor']}")
    if res["m4"] is not None:
        from ..firmware.personalise_m4 import markdown

        given = sys.argv[sys.argv.index("personalise") + 1:] if "personalise" in sys.argv else []
        print()
        print(markdown(res["m4"], shlex.join(["forestgen", "personalise", *given])), end="")
    return 0 if res["c_equals_python"] else 1
