"""``forestgen evaluate``: the study's protocol on the bundled real data (JSON, Markdown, plots)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core import options

HELP = "run the study's evaluation protocol (leave-one-subject-out, updates per policy) on the bundled real data"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..data.features import DEFAULT_FEATURE_SET

    p.add_argument("--out", type=Path, default=Path("results/protocol"), help="output folder (default: results/protocol)")
    p.add_argument("--feature-set", default=DEFAULT_FEATURE_SET,
                   help=f"feature set (see forestgen ablation; default: {DEFAULT_FEATURE_SET}, the main job's)")
    p.add_argument("--zero-phase", action="store_true",
                   help="the study's zero-phase features (a labelled replication; the device computes causal ones)")
    p.add_argument("--data", type=Path, default=None, metavar="TABLE",
                   help="your own gait cycles: a long-format CSV table (docs/data-table.md; default: the bundled data)")
    p.add_argument("--subjects", nargs="*", default=None, help="test subjects (default: all)")
    p.add_argument("--policies", nargs="*", default=None, metavar="NAME=SPEC",
                   help="policies to compare as name=spec (default: the built-in set, see forestgen.study.protocol.DEFAULT_POLICIES)")
    p.add_argument("--n-estimators", type=options.n_trees, default=100)
    p.add_argument("--max-depth", type=options.base_depth, default=6)
    p.add_argument("--update-n-estimators", type=options.n_trees, default=100)
    p.add_argument("--update-max-depth", type=options.update_depth, default=10)
    p.add_argument("--no-normative", action="store_true", help="skip the amputee (normative target) variant")
    p.add_argument("--no-cross-speed", action="store_true", help="skip the cross-speed design")
    p.add_argument("--no-baselines", action="store_true",
                   help="skip the side-by-side block (baselines, the other feature sets' forests, the primary family)")
    p.add_argument("--compare-feature-sets", nargs="*", default=None, metavar="SET",
                   help="base forests beside the protocol's own in the side-by-side block (default: thigh4_phase thigh4)")
    p.add_argument("--jobs", type=options.n_jobs, default=2, help="parallel processes (default 2)")
    p.add_argument("--scheduler", type=options.scheduler, default=None, metavar="local:N|ADDRESS",
                   help='run the subjects on a dask.distributed cluster instead of --jobs local processes: local:N '
                        'starts N worker processes, or the address of a running scheduler (pip install "forestgen[dask]")')
    p.add_argument("--quiet", action="store_true")


def parse_policies(items: list[str] | None) -> dict[str, str] | None:
    """``["ζ=0.9=threshold:0.9", ...]`` style is ambiguous, so the name ends at the first '='."""
    from ..core.errors import ForestgenError
    from ..forest.policies import policy_from_spec

    if not items:
        return None
    out = {}
    for item in items:
        name, sep, spec = item.partition("=")
        if not sep or not name or not spec:
            raise ForestgenError(f"--policies takes NAME=SPEC items, got {item!r}")
        policy_from_spec(spec)  # validate now, before any work
        out[name] = spec
    return out


def run_protocol_job(args: argparse.Namespace) -> dict:
    """Load data, run the protocol and write protocol.json / protocol.md / plots into args.out."""
    from ..core.outputs import check_output_dir
    from ..data.features import FeatureConfig, build_dataset
    from ..data.table import load_gait, source_name
    from ..study.protocol import ProtocolConfig, example_curves, run_protocol
    from ..study.report import protocol_markdown, protocol_plots, write_outputs

    check_output_dir(args.out)
    policies = parse_policies(args.policies)
    fcfg = FeatureConfig(feature_set=args.feature_set, causal=not args.zero_phase)
    for fs in args.compare_feature_sets or ():
        FeatureConfig(feature_set=fs)  # an unknown set fails here, before any work
    data = build_dataset(load_gait(args.data), fcfg)
    kwargs = dict(
        n_estimators=args.n_estimators,
        max_depth=args.max_depth,
        update_n_estimators=args.update_n_estimators,
        update_max_depth=args.update_max_depth,
        subjects=tuple(args.subjects) if args.subjects else None,
        normative=not args.no_normative,
        cross_speed=not args.no_cross_speed,
        baselines=not args.no_baselines,
        n_jobs=args.jobs,
    )
    if args.compare_feature_sets is not None:
        kwargs["compare_feature_sets"] = tuple(args.compare_feature_sets)
    if policies:
        kwargs["policies"] = policies
    config = ProtocolConfig(**kwargs)
    result = run_protocol(data, config, progress=not args.quiet, scheduler=args.scheduler)
    result["data"] = source_name(args.data)
    result["curves"] = example_curves(data, result["subjects"][0], config)
    result["figures"] = write_outputs(args.out, "protocol", result, protocol_markdown(result), protocol_plots)
    return result


def run(args: argparse.Namespace) -> int:
    run_protocol_job(args)
    return 0
