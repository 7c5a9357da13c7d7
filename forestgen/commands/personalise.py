"""``forestgen personalise MODEL --subject S``: the device personalises itself, scored held out."""

from __future__ import annotations

import argparse
import re
import shlex
import sys
import tempfile
from pathlib import Path

from ..core import options

HELP = ("run the on-device personalisation task (C, checked against its Python specification) on a subject's "
        "recorded strides: fitted, judged and scored on disjoint strides (or one given walk), and print what it did")


def _cycle(text: str) -> tuple[str, str]:
    m = re.fullmatch(r"(C4|C5)/([rl])", text)
    if not m:
        raise argparse.ArgumentTypeError(f"a cycle is CONDITION/SIDE, e.g. C4/r or C5/l; got {text!r}")
    return m.group(1), m.group(2)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, help="model file (forestgen train/adapt) or an export folder: the exported "
                                            "model the device starts from (its first segment the base)")
    p.add_argument("--subject", required=True, help="whose recorded cycles the device walks (left out of the reference)")
    p.add_argument("--cycles", nargs="+", type=_cycle, default=None, metavar="COND/SIDE",
                   help="instead of the held-out folds: one walk of these recorded cycles back to back (events, "
                        "counters, C == Python; nothing scored: the walk replays the strides it fits and judges)")
    p.add_argument("--repeats", type=options.int_range(1, 50), default=3, help="with --cycles: times they are played (3)")
    p.add_argument("--trees", type=options.int_range(1, 128), default=10,
                   help="trees per fitted segment (default 10; the study's update: 100, --depth 10)")
    p.add_argument("--depth", type=options.int_range(1, 10), default=6, help="max depth (default 6)")
    p.add_argument("--confirm", type=options.int_range(1, 1000), default=3, help="good cycles to confirm (default 3)")
    p.add_argument("--worse-pct", type=options.int_range(0, 1000), default=0,
                   help="a trial cycle is good if its error is at most this %% above the base's (default 0: no worse)")
    p.add_argument("--delta", type=options.float_range(0.0, 10.0), default=None, metavar="NM_KG",
                   help="the do-no-harm bound, N·m/kg (default: forestgen.device.envelope.DEFAULT_DELTA)")
    p.add_argument("--bound-pct", type=options.int_range(0, 100), default=None,
                   help="the trial's bound held: at most this %% of a judged cycle's rows needed the clamp "
                        "(default: the configuration's, docs/personalise.md)")
    p.add_argument("--confirm-mode", choices=("device", "clinic"), default="device",
                   help="clinic: a judged trial waits for the clinic's signed confirmation (forestgen device "
                        "confirm-trial)")
    p.add_argument("--device", type=Path, default=None, metavar="FILE",
                   help="with --cycles: write the simulated device after the walk (forestgen device --flash FILE)")
    p.add_argument("--pubkey", type=Path, default=None, metavar="KEY.pub",
                   help="the clinic's key the device trusts (its signed commands: forestgen device confirm-trial)")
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


def _overrides(args: argparse.Namespace, leaf_frac_bits: int) -> dict:
    from ..device.envelope import delta_to_q

    kw = dict(n_trees=args.trees, max_depth=args.depth, confirm_cycles=args.confirm, worse_pct=args.worse_pct,
              r2_min_q15=int(round(args.r2_min * 32768)), speed_aware=0 if args.plain else 1, target=args.target,
              rig=args.rig_judge, confirm_mode=1 if args.confirm_mode == "clinic" else 0,
              r2_skip_q15=32769 if args.skip_above is None else int(round(args.skip_above * 32768)))
    if args.delta is not None:
        kw["delta"] = delta_to_q(args.delta, leaf_frac_bits)
    if args.bound_pct is not None:
        kw["bound_pct"] = args.bound_pct
    if args.normative_lag_ms is not None:
        kw["normative_lag_ms"] = args.normative_lag_ms
    return kw


def run(args: argparse.Namespace) -> int:
    from ..core.errors import ForestgenError
    from ..core.outputs import check_output, write_atomic
    from ..data.gait import check_subjects
    from ..firmware.replay import load_base

    if args.device is not None and args.cycles is None:
        raise ForestgenError("--device writes the device after one walk: give --cycles too")
    for path in (args.write_normative, args.device):
        if path is not None:
            check_output(path)  # a bad path fails before any work
    check_subjects(args.subject)
    from ..update.provision import Provision, load_record

    unit = load_record(args.provision) if args.provision is not None else Provision.new()
    fp = load_base(args.model)
    if args.m4_cost:
        from ..target.toolchain import find_toolchain

        find_toolchain()  # fail fast with the install hint
    kw = dict(_overrides(args, fp.leaf_frac_bits), unit=unit)
    if args.pubkey is not None:
        from ..update.signing import load_public_key

        kw["public_key"] = load_public_key(args.pubkey)
    res = _walk(fp, args, kw) if args.cycles is not None else _held_out(fp, args, kw)
    if args.write_normative is not None:
        print(f"wrote {write_atomic(args.write_normative, res['normative_header'])}")
    if res["m4"] is not None:
        from ..firmware.personalise_m4 import markdown

        given = sys.argv[sys.argv.index("personalise") + 1:] if "personalise" in sys.argv else []
        print()
        print(markdown(res["m4"], shlex.join(["forestgen", "personalise", *given])), end="")
    return 0 if res["c_equals_python"] else 1


def _counters(res: dict) -> None:
    from ..device.personalise import REASONS

    c = res["counters"]
    print("| cycles seen | " + " | ".join(f"rejected {r}" for r in REASONS) +
          " | skipped | fitted | installed | confirmed | rolled back | failed |")
    print("|" + " --- |" * (len(REASONS) + 7))
    print(f"| {c['cycles']} | " + " | ".join(str(c["rejected"][r]) for r in REASONS) +
          f" | {c['skipped']} | {c['fitted']} | {c['installed']} | {c['confirmed']} | {c['rolled_back']} | {c['failed']} |")


def _walk(fp, args: argparse.Namespace, kw: dict) -> dict:
    """One given walk: what the task did, C against Python; nothing scored."""
    from ..firmware.replay import replay

    work = Path(tempfile.mkdtemp(prefix="fg_pers_m4_")) if args.m4_cost else None
    res = replay(fp, args.subject, args.cycles, args.repeats, m4_work=work, **kw)
    judge = "measured torque" if res["config"].rig_torque else "normative target"
    print(f"# on-device personalisation: subject {res['subject']}, {len(res['cycles'])} recorded cycles "
          f"({', '.join(dict.fromkeys(res['cycles']))}), {res['ticks']} ticks at 1 kHz; target {args.target}, "
          f"trial judged on the {judge}, confirm {args.confirm_mode}")
    print()
    _counters(res)
    print()
    print("events (tick: event): " + ", ".join(f"{k}: {e}" for k, e in res["events"]))
    print("not scored: this walk replays the strides the task fitted and judged (run without --cycles for the "
          "held-out folds)")
    same = "yes" if res["c_equals_python"] else "NO"
    print(f"C task == Python specification (events, counters, blob words): {same}, "
          f"{res['mismatched_words']} mismatching words in {len(res['blobs'])} blob(s) of {res['blobs']} bytes")
    d = res["device"]
    print(f"device: unit {kw['unit'].device_id.hex()}, slot {d['slot']}, trial {d['trial']}, "
          f"security floor {d['security_floor']}")
    if args.device is not None:
        from .device import save_trial

        print(f"wrote {save_trial(args.device, res)}")
    return res


def _held_out(fp, args: argparse.Namespace, kw: dict) -> dict:
    """The held-out folds of the subject: fit, judge and score on disjoint strides."""
    from ..firmware.replay import FOLDS, held_out
    from ..study.judgesweep import METRICS, stride_scores

    print(f"# on-device personalisation held out: subject {args.subject}, target {args.target}, confirm "
          f"{args.confirm_mode}; per fold fit one stride, judge the other leg's at that speed (× 3), score the other "
          "speed's two strides (neither fitted nor judged); base → device on each")
    print()
    head = ("| fold | events | confirmed | C == Python | "
            + " | ".join(f"scored: {label}{f', {unit}' if unit else ''}" for _, label, unit, _ in METRICS)
            + " | judged: R² | max abs(device − base), N·m/kg |")
    print(head)
    print("|" + " --- |" * (head.count("|") - 1))
    first, same = None, True
    for i, fold in enumerate(FOLDS):
        work = Path(tempfile.mkdtemp(prefix="fg_pers_m4_")) if (args.m4_cost and i == 0) else None
        res = held_out(fp, args.subject, fold, m4_work=work, **kw)
        first = first or res
        same = same and res["c_equals_python"]
        scored, judged = stride_scores(res["scored"]), stride_scores(res["judged"])

        def mean(rows: list, key: str) -> float:
            return sum(r[key] for r in rows) / len(rows)

        cells = [f"{mean(scored, f'base_{k}'):.3f} → {mean(scored, f'device_{k}'):.3f}" for k, *_ in METRICS]
        print(f"| {fold.name} | {', '.join(e for _, e in res['events'])} | {'yes' if res['confirmed'] else 'no'} | "
              f"{'yes' if res['c_equals_python'] else 'NO'} | " + " | ".join(cells)
              + f" | {mean(judged, 'base_r2'):.3f} → {mean(judged, 'device_r2'):.3f} | "
              + f"{max(r['deviation'] for r in scored):.3f} |")
    print()
    print("scored: the confirmed segment run as the loop runs it (through the do-no-harm bound) on the other speed's "
          "strides; a fold that confirmed nothing scores the base (the device kept it). judged: the stride the "
          "judge selected the update on (not held out from the selection).")
    return dict(first, c_equals_python=same)
