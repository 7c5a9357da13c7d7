"""``forestgen review (MODEL | --device FILE) --subject S --out DIR``: the page a clinician signs off."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

HELP = ("write the self-contained review page (review.html + review.json) of a release or of a device-fitted "
        "trial: the subject's torque over the gait cycle, the ± delta band, metrics, held-out results, the "
        "device's limits and the identity of what is signed")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, nargs="?", default=None,
                   help="a release's model file or export folder (its first segment the base, the rest the update)")
    p.add_argument("--device", type=Path, default=None, metavar="FILE",
                   help="instead: the simulated device holding a device-fitted trial (forestgen personalise --device)")
    p.add_argument("--subject", required=True, help="whose strides the page shows")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder for review.html and review.json")
    p.add_argument("--pubkey", type=Path, default=None, metavar="KEY.pub", help="the key the release is signed with")
    p.add_argument("--held-out", type=Path, default=None, metavar="JSON",
                   help="the held-out evaluation (python -m forestgen.study.judgesweep --out DIR: heldout.json)")


def _release(args: argparse.Namespace) -> tuple[Any, list, dict, list[str]]:
    from ..codegen.export import security_counter_of, trust_manifest
    from ..firmware.replay import load_base
    from ..fixed.fixedpoint import FixedPointForest
    from ..forest.modelio import load_model
    from ..update.signing import key_id, load_public_key

    fp = load_base(args.model)
    pub = load_public_key(args.pubkey) if args.pubkey is not None else None
    fitted: list[str] = []
    counter = "the export's (forestgen export --blob)"
    if args.model.is_file():
        model = load_model(args.model)
        counter = security_counter_of(model)
        for a in (model.model_info_.get("provenance") or {}).get("adaptations", []):
            if a.get("subject") == args.subject:
                fitted += ["/".join((c["cycle"].split("/")[1][:2], c["cycle"].split("/")[2])) for c in a["cycles"]
                           if c.get("updated")]
    base = FixedPointForest.from_words(fp.segments[:1], fp.input_frac_bits, fp.leaf_frac_bits,
                                       feature_names=fp.feature_names)
    identity = {"reviewed": "a release: the clinic's signed update of the base", "model hash": fp.model_hash,
                "base identity": trust_manifest(fp, None)["base_id"], "security counter": counter,
                "signing key id": key_id(pub).hex() if pub else "not given (--pubkey)",
                "device": "any device running this base", "update segments": len(fp.segments) - 1}
    return base, list(fp.segments[1:]), identity, fitted


def _trial(args: argparse.Namespace) -> tuple[Any, list, dict, list[str]]:
    from ..core.errors import ForestgenError
    from ..fixed.fixedpoint import FixedPointForest, FixedSegment
    from ..update.blob import read_blob, split_image
    from .device import _device, _load_state

    state = _load_state(args.device)
    dev = _device(state)
    if not dev.state["trial"]:
        raise ForestgenError(f"{args.device} holds no trial to review (forestgen device status)")
    a = state["abi"]
    base_segs = [FixedSegment(s.nodes, s.roots, s.n_trees, s.weight) for s in dev.base_segments]
    base = FixedPointForest.from_words(base_segs, a["input_frac_bits"], a["leaf_frac_bits"],
                                       feature_names=a["feature_names"])
    infos = [read_blob(b) for b in split_image(dev.active_image())]
    counter, crc = dev.trial_image
    identity = {"reviewed": "a device-fitted trial awaiting the clinic's confirmation",
                "device key id": dev.clinic_key_id.hex(), "trial security counter": counter,
                "trial image CRC": f"0x{crc:08x}", "base identity": dev.base_id.hex(), "trial segments": len(infos)}
    return base, [FixedSegment(i.nodes, i.roots, i.n_trees, i.weight) for i in infos], identity, state.get("walk", [])


def run(args: argparse.Namespace) -> int:
    from ..core.errors import ForestgenError, ModelFormatError
    from ..core.outputs import check_output_dir, read_bounded
    from ..data.gait import check_subjects
    from ..device.envelope import TorqueEnvelope, envelope_manifest
    from ..device.features import DeviceFeatureConfig
    from ..device.plausibility import default_plausibility
    from ..study.review import held_out_table, review_data, write_review

    if (args.model is None) == (args.device is None):
        raise ForestgenError("review takes one MODEL (a release) or --device FILE (a device-fitted trial)")
    check_subjects(args.subject)
    check_output_dir(args.out)
    held = None
    if args.held_out is not None:
        try:
            report = json.loads(read_bounded(args.held_out, 64 << 20, "held-out report", ModelFormatError))
            held = held_out_table(report["rows"], report["settings"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ModelFormatError(f"{args.held_out} is not a held-out report of forestgen.study.judgesweep: {exc}")
    base, segments, identity, fitted = _release(args) if args.device is None else _trial(args)
    env = TorqueEnvelope.from_manifest({"torque_envelope": envelope_manifest(base),
                                        "output_frac_bits": base.output_frac_bits}, 1000)
    plaus = default_plausibility(DeviceFeatureConfig.from_forest(base).channels)
    data = review_data(base, segments, args.subject, env.delta, env, plaus, identity, fitted, held)
    for path in write_review(data, args.out):
        print(f"wrote {path}")
    return 0
