"""``forestgen run``: the main job on the bundled real data, end to end.

1. the study's protocol (``forestgen evaluate``) → results/protocol/
2. a personalised model for one subject: ``train`` on the other 17 subjects (causal features, as
   the device computes them), ``adapt`` on the subject's cycle of the replayed speed (per speed, as
   the protocol advises), ``export`` to C, ``verify``
   bit-exactness and the error vs the float model, and run it in ``firmware`` (1 kHz control loop
   over the subject's real recording, fixed-point features on the device); the device's own
   personalisation held out across subjects (``python -m forestgen.study.judgesweep``: fit, judge and
   score on disjoint strides, per-subject metrics with subject-bootstrap CIs) → results/personalise/;
   the clinic's release: its review page first (``forestgen review``), then signed, installed,
   confirmed; and the device personalising itself over a walk (``forestgen personalise --cycles``)
3. the policy table on the Cortex-M4 (``forestgen bench``, a short default run) → results/bench/

Each step is the same code as its own sub-command, called with the arguments printed here, so every
number can be reproduced step by step.
"""

from __future__ import annotations

import argparse
import shlex
import time
from pathlib import Path

HELP = "the main job: protocol, a personalised model exported to C and verified, and the M4 policy table"
QUICK_SUBJECTS = ("2014001", "2014019", "2014048", "2015026")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..data.features import DEFAULT_FEATURE_SET

    p.add_argument("--out", type=Path, default=Path("results"), help="output folder (default: results)")
    p.add_argument("--feature-set", default=DEFAULT_FEATURE_SET,
                   help=f"feature set (default {DEFAULT_FEATURE_SET}; docs/protocol.md, 'Primary analysis', says why)")
    p.add_argument("--subject", default="2014001", help="the subject to personalise for (default 2014001)")
    p.add_argument("--policy", default="threshold:0.95", help="update policy of the personalised model")
    p.add_argument("--quick", action="store_true", help="protocol on 4 subjects only (a smoke run, ~1 min)")
    p.add_argument("--skip-protocol", action="store_true")
    p.add_argument("--skip-bench", action="store_true")
    p.add_argument("--skip-held-out", action="store_true",
                   help="skip step 2f, the device's personalisation held out across subjects (~6 min on 2 cores)")


def _step(title: str, argv: list[str], expect: int = 0) -> None:
    """Run one forestgen command in-process; ``expect`` is its required exit code (2: a refusal)."""
    from ..cli import main
    from ..core.errors import ForestgenError

    print(f"\n=== {title}\n$ forestgen {shlex.join(argv)}", flush=True)
    t0 = time.perf_counter()
    code = main(argv)
    if code != expect:
        raise ForestgenError(f"step '{title}' exited {code}, expected {expect}")
    done = "refused, as it must be" if expect else f"{time.perf_counter() - t0:.1f} s"
    print(f"--- {title}: {done}", flush=True)


def _held_out(out: Path, quick: bool) -> Path:
    """Step 2f: the device's personalisation held out across subjects (forestgen.study.judgesweep)."""
    from ..study import judgesweep

    settings = ["normative, before (worse 20 %, no bound)", "normative (defaults)",
                "measured, before (worse 20 %, no bound)", "measured (defaults)"]
    argv = ["--settings", *settings, "--out", str(out / "personalise")]
    if quick:
        argv = ["--subjects", *QUICK_SUBJECTS, *argv]
    print(f"\n=== 2f. the device's personalisation held out: fit, judge and score on disjoint strides, base on the "
          f"other subjects\n$ python -m forestgen.study.judgesweep {shlex.join(argv)}", flush=True)
    t0 = time.perf_counter()
    if judgesweep.main(argv) != 0:
        from ..core.errors import ForestgenError

        raise ForestgenError("step '2f. held out' failed")
    print(f"--- 2f. held out: {time.perf_counter() - t0:.1f} s", flush=True)
    return out / "personalise" / "heldout.json"


def _deliver_signed_update(model: Path, out: Path, subject: str, held_out: Path | None) -> None:
    """Step 2g: the unit is provisioned (its id and board key, for its own provisioning area), the clinic
    reviews the update segment and signs it as a release for that unit, and a (simulated) device running
    the real C loader installs it, confirms it, reboots, and refuses the same release again (anti-rollback)."""
    from ..study.report import make_dir
    from ..update.provision import load_record

    key, release, unit = out / "keys" / "clinic", out / "release", out / "device" / "unit"
    flash, blob = out / "device" / "flash.json", release / "ankle_blobs" / "segment_0001.fgsb"
    make_dir(key.parent)
    make_dir(flash.parent)
    for stale in (flash, unit.with_name("unit.fgpr"), key.with_name("clinic.pem"), key.with_name("clinic.pub")):
        stale.unlink(missing_ok=True)  # a new unit and a new demo key each run
    _step("2g. provision the unit: its device id and secret board key (a demo: a factory writes them into OTP)",
          ["provision", "--out", str(unit)])
    device_id = load_record(unit.with_name("unit.fgpr")).device_id.hex()
    _step("2g. the clinic's Ed25519 signing key (a demo key of this run: a clinic keeps its own off the device)",
          ["keygen", "--out", str(key)])
    _step("2g. the review page the clinician signs off, before the release is signed",
          ["review", str(model), "--subject", subject, "--out", str(out / "review"), "--pubkey", f"{key}.pub",
           *(["--held-out", str(held_out)] if held_out else [])])
    _step("2g. the release for this unit: the export with its update segment as a signed blob (the device trusts this key)",
          ["export", str(model), "--out", str(release), "--name", "ankle", "--blob", "--sign", f"{key}.pem",
           "--device-id", device_id])
    dev = ["device", "--flash", str(flash)]
    _step("2g. install the signed update on the device (A/B slot, trial)",
          [*dev, "--base", str(release), "--provision", str(unit.with_name("unit.fgpr")), "install", str(blob)])
    _step("2g. confirm the trial", [*dev, "confirm"])
    _step("2g. reboot", [*dev, "reboot"])
    _step("2g. replay the same blob after the reboot (anti-rollback)", [*dev, "install", str(blob)], expect=2)


def run(args: argparse.Namespace) -> int:
    from ..core.outputs import check_output_dir
    from ..forest.modelio import load_model
    from ..forest.policies import policy_from_spec
    from ..study.report import make_dir

    out = check_output_dir(Path(args.out))
    policy_from_spec(args.policy)  # before the first step
    fs = ["--feature-set", args.feature_set]
    if not args.skip_protocol:
        subjects = ["--subjects", *QUICK_SUBJECTS] if args.quick else []
        _step("1. the study's protocol on the real data", ["evaluate", "--out", str(out / "protocol"), *fs, *subjects])
    base, mine = out / "model" / "base.npz", out / "model" / "personalised.npz"
    make_dir(base.parent)
    # the deployable model uses the device's causal feature pipeline (docs/features.md, docs/target.md)
    _step("2a. base model on the other subjects (causal features, as the device computes them)",
          ["train", "--exclude-subjects", args.subject, *fs, "--causal", "--out", str(base)])
    # personalised per speed (updates from the other speed lower R², docs/protocol.md): the firmware
    # step replays the comfortable-speed trial C4 right, so the model adapts on C4 left only
    _step("2b. personalise at the replayed speed (C4 left; C4 right held out for the replay)",
          ["adapt", str(base), "--subject", args.subject, "--cycles", "C4/l", "--policy", args.policy, "--out", str(mine)])
    _step("2c. export to fixed-point C", ["export", str(mine), "--out", str(out / "export"), "--name", "ankle"])
    _step("2d. verify C == Python fixed point, and the error vs the float model",
          ["verify", str(mine), "--export-dir", str(out / "export"), "--name", "ankle", "--subject", args.subject])
    _step("2e. firmware control loop at 1 kHz over the subject's real recording",
          ["firmware", str(out / "export"), "--subject", args.subject, "--condition", "C4", "--side", "r"])
    held_out = None if args.skip_held_out else _held_out(out, args.quick)
    if len(load_model(mine).segments_) > 1:  # the policy may have kept the base model alone
        _deliver_signed_update(mine, out, args.subject, held_out)
    else:
        print("\n(no update segment: the policy kept the base model, nothing to deliver to the device)")
    # the device closes the loop itself: heel strikes, gates, integer fit, device-sealed blob, trial, confirm
    _step("2h. the device personalises itself while the subject walks both speeds (the C task, checked against "
          "Python; the walk replays its strides: scored held out in 2f)",
          ["personalise", str(base), "--subject", args.subject, "--cycles", "C4/r", "C4/l", "C5/r", "C5/l"])
    if not args.skip_bench:
        _step("3. update policies on the Cortex-M4", ["bench", "--out", str(out / "bench"), *fs, "--subjects", args.subject, "--no-peers"])
    from ..study.summary import load_rows, markdown_table, write_summary

    summary = write_summary(out)
    if summary is not None:
        print(f"\n=== the headline results ({summary}; the README's table is docs/results/summary.json's)\n"
              + markdown_table(load_rows(summary)))
    print(f"\nall outputs under {out}/")
    return 0
