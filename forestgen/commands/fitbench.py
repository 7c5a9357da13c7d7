"""``forestgen fitbench``: what an on-device update costs (Cortex-M4, host) and what it is worth."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from ..core import options
from ..fixed.fit_q import THRESHOLD_RULES

HELP = "the integer update fitter: M4 cost of one update, host times beside scikit-learn, R² on the protocol"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..data.features import DEFAULT_FEATURE_SET

    p.add_argument("--out", type=Path, default=Path("results/fitbench"), help="output folder (default: results/fitbench)")
    p.add_argument("--feature-set", default=DEFAULT_FEATURE_SET, help=f"feature set (default: {DEFAULT_FEATURE_SET})")
    p.add_argument("--zero-phase", action="store_true",
                   help="the study's zero-phase features (the device computes causal ones; docs/fit-q.md's accuracy table)")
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
    p.add_argument("--cycles", choices=("first", "all"), default="first",
                   help="M4 cost on --subject's first cycle (default), or also on every cycle of --subjects: the "
                        "distribution and the worst cycle (~4 s per cycle and max_features value)")
    p.add_argument("--seeds", type=options.int_range(1, 64), default=1, metavar="N",
                   help="repeat the accuracy run with N fitting seeds of the update fitters (0..N-1 added to the "
                        "root seed of the float and the integer fitter; the base stays): the worst difference per "
                        "seed, its mean and range, and a pooled subject-bootstrap CI (default 1: the protocol's seed)")
    p.add_argument("--no-m4", action="store_true", help="skip the Cortex-M4 emulation")
    p.add_argument("--no-accuracy", action="store_true", help="skip the protocol accuracy run")
    p.add_argument("--quiet", action="store_true")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..core.errors import DataError
    from ..core.outputs import check_output_dir
    from ..data.features import FeatureConfig, build_dataset
    from ..data.gait import load_cycles
    from ..study.fitcost import (
        cycles_markdown,
        host_times,
        m4_over_cycles,
        markdown,
        measure_m4,
        protocol_accuracy,
        quantized_cycles,
    )
    from ..study.report import write_outputs

    check_output_dir(args.out)  # a bad --out fails before any work
    data = build_dataset(load_cycles(), FeatureConfig(feature_set=args.feature_set, causal=not args.zero_phase))
    known = set(np.unique(data.groups).tolist())
    unknown = sorted({args.subject, *(args.subjects or [])} - known)
    if unknown:
        raise DataError(f"unknown subject(s) {unknown}; known: {sorted(known)}")
    key, X, y, Xq, yq = quantized_cycles(data, args.subject)[0]
    result = {"subject": args.subject, "cycle": key, "feature_set": args.feature_set}
    if not args.no_m4:
        from ..target.toolchain import find_toolchain

        find_toolchain()  # fail fast with the install hint
        result["m4"] = [measure_m4(Xq, yq, args.trees, args.depth, threshold=args.threshold[0], max_features=mf,
                                   with_sram=True)
                        for mf in dict.fromkeys([0, *args.max_features])]
        if args.cycles == "all":
            result["m4_cycles"] = m4_over_cycles(data, args.subjects or sorted(known), args.trees, args.depth,
                                                 [0, *args.max_features], args.threshold[0], progress=not args.quiet)
    result["host"] = host_times(X, y, Xq, yq, args.trees, args.depth, max_features=args.max_features)
    if not args.no_accuracy:
        result["accuracy"] = protocol_accuracy(data, args.subjects, progress=not args.quiet,
                                               max_features=args.max_features, thresholds=args.threshold,
                                               seeds=range(args.seeds))
    given = sys.argv[sys.argv.index("fitbench") + 1:] if "fitbench" in sys.argv else []
    command = shlex.join(["forestgen", "fitbench", *given])
    md = markdown(result.get("m4"), result["host"], result.get("accuracy"), command)
    if "m4_cycles" in result:
        md += "\n" + "\n".join(cycles_markdown(result["m4_cycles"]))
    write_outputs(args.out, "fitbench", result, md, lambda r, d: [])
    return 0
