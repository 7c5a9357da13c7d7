"""``forestgen ablation``: leave-one-subject-out random forest per feature set on the real data."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core import options
from ..core.errors import DataError

HELP = "leave-one-subject-out random forest per feature set on the bundled real data (Markdown table)"

QUICK_TREES = 20


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..data.features import FEATURE_SETS

    parser.add_argument("--feature-sets", default="study4,study9,thigh4,thigh9,thigh_knee_shank,shank2,thigh4_phase",
                        help=f"comma-separated, from: {', '.join(FEATURE_SETS)} (default: all of these)")
    parser.add_argument("--n-estimators", type=options.n_trees, default=100, help="trees per forest (default 100)")
    parser.add_argument("--max-depth", type=options.base_depth, default=6, help="tree depth (default 6)")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_TREES} trees instead of --n-estimators")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--causal", dest="causal", action="store_true", default=True,
                      help="causal filter + backward differences: the device's path (the default)")
    mode.add_argument("--zero-phase", dest="causal", action="store_false",
                      help="the study's zero-phase features (a replication; the device computes causal ones)")
    parser.add_argument("--nested-depths", type=options.base_depth, nargs="+", default=None, metavar="D",
                        help="choose each fold's depth among these by a subject-grouped 5-fold search on its "
                             "training subjects (nested; default: --max-depth in every fold)")
    parser.add_argument("--importance", choices=("impurity", "permutation"), default="impurity",
                        help="feature importance: impurity (training) or permutation (held-out subject)")
    parser.add_argument("--seed", type=options.seed, default=0, help="random_state of the forests")
    parser.add_argument("--subjects", default=None, help="comma-separated subject ids (default: all)")
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON (atomic)")
    parser.add_argument("--no-progress", action="store_true", help="no progress line on stderr")


def run(args: argparse.Namespace) -> int:
    from ..core.outputs import check_output
    from ..data.gait import load_cycles
    from ..study.ablation import markdown_table, run_ablation
    from ..study.report import write_json

    feature_sets = [s.strip() for s in args.feature_sets.split(",") if s.strip()]
    if not feature_sets:
        raise DataError("--feature-sets is empty; name at least one feature set")
    subjects = [s.strip() for s in args.subjects.split(",")] if args.subjects else None
    n_estimators = QUICK_TREES if args.quick else args.n_estimators
    if args.out is not None:
        check_output(args.out)
    results = run_ablation(load_cycles(subjects), feature_sets, n_estimators, args.max_depth, args.causal,
                           args.importance, args.seed, not args.no_progress, depth_grid=args.nested_depths)
    print(markdown_table(results))
    if args.out is not None:
        write_json(args.out, {"dataset": "schreiber2019", "results": [r.to_json() for r in results]})
    return 0
