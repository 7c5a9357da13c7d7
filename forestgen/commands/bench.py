"""``forestgen bench``: policies × update iterations × cost on the Cortex-M4 (real data)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "per update policy and iteration: R², trees, nodes, flash/RAM, M4 instructions and µs, host ns (real data)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("results/bench"), help="output folder (default: results/bench)")
    p.add_argument("--feature-set", default="thigh4", help="feature set (default: thigh4)")
    p.add_argument("--subjects", nargs="+", default=["2014001", "2014019", "2015026"], help="test subjects")
    p.add_argument("--rows", type=int, default=24, help="M4 calls emulated per measurement (default 24)")
    p.add_argument("--loop-hz", type=float, default=1000.0, help="control loop rate (default 1000)")
    p.add_argument("--tick-share", type=float, default=0.20, help="share of a tick the model may use (default 0.20)")
    p.add_argument("--flash-kib", type=float, default=256.0, help="model flash budget in KiB (default 256)")
    p.add_argument("--no-unrolled", action="store_true", help="skip the unrolled-walk measurement")
    p.add_argument("--no-peers", action="store_true", help="skip the emlearn side-by-side")
    p.add_argument("--peer-timeout", type=float, default=180.0, help="seconds emlearn may take to convert one model (default 180)")
    p.add_argument("--quiet", action="store_true")


def run_bench_job(args: argparse.Namespace) -> dict:
    from ..bench import BenchConfig, Budget, bench_markdown, bench_plots, run_bench
    from ..data import load_cycles
    from ..features import FeatureConfig, build_dataset
    from ..report import write_outputs
    from ..target.toolchain import find_toolchain

    find_toolchain()  # fail fast with the install hint
    data = build_dataset(load_cycles(), FeatureConfig(feature_set=args.feature_set))
    config = BenchConfig(
        subjects=tuple(args.subjects), rows_emulated=args.rows, unrolled=not args.no_unrolled,
        peers=not args.no_peers, peer_timeout_s=args.peer_timeout,
        budget=Budget(loop_hz=args.loop_hz, tick_share=args.tick_share, flash_bytes=int(args.flash_kib * 1024)),
    )
    result = run_bench(data, config, progress=not args.quiet)
    result["figures"] = write_outputs(args.out, "bench", result, bench_markdown(result), bench_plots)
    return result


def run(args: argparse.Namespace) -> int:
    run_bench_job(args)
    return 0
