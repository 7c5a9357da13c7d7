"""``forestgen adapt``: show a model one subject's gait cycles, one by one, and save the result."""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
from typing import Any, Sequence

HELP = "adapt a model to one subject, cycle by cycle (own or normative torque), and save it"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, help="model file written by forestgen train/adapt")
    p.add_argument("--subject", required=True, help="subject id of the bundled data (e.g. 2014001)")
    p.add_argument("--cycles", default="all", metavar="SPEC",
                   help="'all' (default) or comma-separated CONDITION[/SIDE] or TRIAL/SIDE in order, e.g. C4/r,C4/l")
    p.add_argument("--policy", default=None, metavar="SPEC",
                   help="update policy to apply and store (default: the model's), e.g. threshold:0.95,drop-oldest:3")
    p.add_argument("--normative", action="store_true",
                   help="target = normative torque of the other subjects' cycles at the cycle's speed (amputee case)")
    p.add_argument("--out", type=Path, required=True, help="model file to write (.npz)")


def select_cycles(cycles: Sequence, spec: str) -> list:
    """Cycles matching ``spec`` ('all' or tokens C4, C4/r, C4_05/l), in token order, without repeats."""
    from ..core.errors import DataError

    if spec.strip() == "all":
        return list(cycles)
    chosen: list = []
    for token in (t.strip() for t in spec.split(",")):
        part, _, side = token.partition("/")
        hits = [c for c in cycles if part in (c.condition, c.trial) and side in ("", c.side)]
        if not token or side not in ("", "r", "l") or not hits:
            have = ", ".join(f"{c.condition}/{c.side} ({c.trial})" for c in cycles)
            raise DataError(f"--cycles token {token!r} matches no cycle of this subject; it has {have}")
        chosen.extend(c for c in hits if c not in chosen)
    return chosen


def feature_config(info: dict[str, Any], n_features: int):
    """The FeatureConfig the model was trained with (from its provenance)."""
    from ..core.errors import ModelFormatError
    from ..data.features import FEATURE_SETS, FeatureConfig

    stored = (info.get("provenance") or {}).get("feature_config")
    if not isinstance(stored, dict):
        raise ModelFormatError("the model file has no provenance.feature_config; train it with forestgen train")
    try:
        config = FeatureConfig(**stored)
    except TypeError as exc:
        raise ModelFormatError(f"the model's feature_config is not understood: {exc}") from None
    if len(FEATURE_SETS[config.feature_set]) != n_features:
        raise ModelFormatError(f"feature set {config.feature_set} has {len(FEATURE_SETS[config.feature_set])} "
                               f"features but the model has {n_features}")
    return config


def cycle_xy(cycle, config, normative_reference: Sequence | None):
    """(X, y) of one cycle; y is the normative torque of the reference cycles when given."""
    from ..data.features import build_dataset
    from ..data.normative import normative_torque

    data = build_dataset([cycle], config)
    if normative_reference is None:
        return data.X, data.y
    target = normative_torque(normative_reference, cycle.speed_m_s, n_samples=config.n_samples,
                              exclude_subjects=[cycle.subject])
    return data.X, target.torque


def report_line(key: str, rep) -> str:
    state = "updated" if rep.updated else "kept   "
    return (f"{key:18s} R² {rep.r2_before:7.3f}  {state}  trees {rep.n_trees:5d}  nodes {rep.n_nodes:7d}  "
            f"fit {1000 * rep.fit_time_s:6.1f} ms  {rep.reason}")


def run(args: argparse.Namespace) -> int:
    from ..data.gait import load_cycles
    from ..forest.modelio import load_model, save_model
    from ..forest.policies import as_policy, policy_from_spec
    from .train import check_out_path

    check_out_path(args.out)
    if args.out.exists() and args.model.exists() and os.path.samefile(args.out, args.model):
        from ..core.errors import OutputError

        raise OutputError(f"--out {args.out} is the input model: write the adapted model to another file")
    model = load_model(args.model)
    if args.policy:
        model.set_params(policy=policy_from_spec(args.policy))
    info = model.model_info_
    config = feature_config(info, model.n_features_in_)
    cycles = select_cycles(load_cycles([args.subject]), args.cycles)
    reference = [c for c in load_cycles() if c.subject != args.subject] if args.normative else None
    if args.subject in (info.get("provenance") or {}).get("subjects", []):
        print(f"note: subject {args.subject} is in the model's training set")
    log = []
    for cycle in cycles:
        rep = model.adapt(*cycle_xy(cycle, config, reference))
        print(report_line(cycle.key, rep))
        log.append({"cycle": cycle.key, **{k: v for k, v in dataclasses.asdict(rep).items() if k != "fit_time_s"}})
    provenance = dict(info.get("provenance") or {})
    provenance.setdefault("base_created", provenance.pop("created", None))
    provenance["adaptations"] = list(provenance.get("adaptations", [])) + [{
        "subject": args.subject, "normative": bool(args.normative), "policy": as_policy(model.policy).spec,
        "cycles": log}]
    save_model(model, args.out, {"feature_names": info["feature_names"], "feature_units": info["feature_units"],
                                 "feature_pipeline": info.get("feature_pipeline"), "provenance": provenance,
                                 **(info.get("metadata") or {})})
    n_up = sum(entry["updated"] for entry in log)
    print(f"{n_up} of {len(log)} cycles updated the model: {model.n_trees_} trees, {model.n_nodes_} nodes in "
          f"{len(model.segments_)} segments; wrote {args.out}")
    return 0

