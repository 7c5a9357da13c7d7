"""``forestgen fitbench``: what an on-device update costs (Cortex-M4, host) and what it is worth."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from .. import options
from ..fit_q import THRESHOLD_RULES

HELP = "the integer update fitter: M4 cost of one update, host times beside scikit-learn, R² on the protocol"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("results/fitbench"), help="output folder (default: results/fitbench)")
    p.add_argument("--feature-set", default="thigh4", help="feature set (default: thigh4)")
    p.add_argument("--subject", default="2014001", help="whose first cycle is fitted for the cost (default 2014001)")
    p.add_argument("--subjects", nargs="*", default=None, help="test subjects of the accuracy run (default: all 18)")
    p.add_argument("--trees", type=options.int_range(1, 256), default=100, help="trees per update (default 100)")
    p.add_argument("--depth", type=options.int_range(1, 16), default=10, help="max depth (default 10)")
    p.add_argument("--max-features", type=options.int_range(0, 16), nargs="+", default=[0], metavar="N",
                   help="per-node feature subsets of the fitters, 0 = all features (default 0): the M4 and host C "
                        "beside all features, and the accuracy of the float fitter and the integer fitter at each")
    p.add_argument("--threshold", nargs="+", choices=sorted(THRESHOLD_RULES), default=["lower", "mid"], metavar="RULE",
                   help="threshold rules of the integer fitter in the accuracy run (lower, mid; default both); "
                        "the M4 cost uses the first")
    p.add_argument("--no-m4", action="store_true", help="skip the Cortex-M4 emulation")
    p.add_argument("--no-accuracy", action="store_true", help="skip the protocol accuracy run")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..data import load_cycles
    from ..errors import DataError
    from ..features import FeatureConfig, build_dataset
    from ..fit_q import base_fixed_point
    from ..fitcost import host_times, markdown, measure_m4, protocol_accuracy
    from ..protocol import ProtocolConfig, make_base
    from ..outputs import check_output_dir
    from ..report import write_outputs

    check_output_dir(args.out)  # a bad --out fails before any work
    data = build_dataset(load_cycles(), FeatureConfig(feature_set=args.feature_set))
    known = set(np.unique(data.groups).tolist())
    unknown = sorted({args.subject, *(args.subjects or [])} - known)
    if unknown:
        raise DataError(f"unknown subject(s) {unknown}; known: {sorted(known)}")
    mine = np.flatnonzero(data.groups == args.subject)
    train = data.groups != args.subject
    base = make_base(ProtocolConfig(), data.X[train], data.y[train])
    fp = base_fixed_point(base)
    X, y = data.cycle(int(data.cycle_id[mine[0]]))
    Xq = fp.quantize_inputs(X)
    yq = np.clip(np.rint(y * 2.0**fp.leaf_frac_bits), -32768, 32767).astype(np.int16)
    result = {"subject": args.subject, "feature_set": args.feature_set, "input_frac_bits": fp.input_frac_bits.tolist(),
              "leaf_frac_bits": fp.leaf_frac_bits}
    if not args.no_m4:
        from ..target.toolchain import find_toolchain

        find_toolchain()  # fail fast with the install hint
        result["m4"] = [measure_m4(Xq, yq, args.trees, args.depth, threshold=args.threshold[0], max_features=mf)
                        for mf in dict.fromkeys([0, *args.max_features])]
    result["host"] = host_times(X, y, Xq, yq, args.trees, args.depth, max_features=args.max_features)
    if not args.no_accuracy:
        result["accuracy"] = protocol_accuracy(data, args.subjects, progress=not args.quiet,
                                               max_features=args.max_features, thresholds=args.threshold)
    given = sys.argv[sys.argv.index("fitbench") + 1:] if "fitbench" in sys.argv else []
    command = shlex.join(["forestgen", "fitbench", *given])
    write_outputs(args.out, "fitbench", result, markdown(result.get("m4"), result["host"], result.get("accuracy"), command),
                  lambda r, d: [])
    return 0
