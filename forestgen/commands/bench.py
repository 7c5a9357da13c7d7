"""``forestgen bench``: policies × update iterations × cost on the Cortex-M4 (real data)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..core import options

HELP = "per update policy and iteration: R², trees, nodes, flash/RAM, M4 instructions and µs, host ns (real data)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..data.features import DEFAULT_FEATURE_SET

    p.add_argument("--out", type=Path, default=Path("results/bench"), help="output folder (default: results/bench)")
    p.add_argument("--feature-set", default=DEFAULT_FEATURE_SET, help=f"feature set (default: {DEFAULT_FEATURE_SET})")
    p.add_argument("--zero-phase", action="store_true", help="the study's zero-phase features (the device computes causal ones)")
    p.add_argument("--subjects", nargs="+", default=["2014001", "2014019", "2015026"], help="test subjects")
    p.add_argument("--rows", type=options.int_range(1, 5000), default=24, help="M4 calls emulated per measurement (default 24)")
    p.add_argument("--loop-hz", type=options.float_range(0.0, 1e6, lo_open=True), default=1000.0, help="control loop rate (default 1000)")
    p.add_argument("--tick-share", type=options.float_range(0.0, 1.0, lo_open=True), default=0.20, help="share of a tick the model may use (default 0.20)")
    p.add_argument("--flash-kib", type=options.float_range(0.0, 1 << 16, lo_open=True), default=256.0, help="model flash budget in KiB (default 256)")
    p.add_argument("--ram-kib", type=options.int_range(0, 1 << 16), default=112,
                   help="RAM for tables that --walk auto may use per model (default 112: 128 KiB SRAM less the application)")
    p.add_argument("--no-unrolled", action="store_true", help="skip the unrolled-walk measurement")
    p.add_argument("--no-auto", action="store_true", help="skip the --walk auto pick (walk and RAM placement) per model")
    p.add_argument("--no-peers", action="store_true", help="skip the emlearn side-by-side")
    p.add_argument("--peer-timeout", type=options.float_range(0.0, 86400.0, lo_open=True), default=180.0, help="seconds emlearn may take to convert one model (default 180)")
    p.add_argument("--quiet", action="store_true")


def run_bench_job(args: argparse.Namespace) -> dict:
    from ..core.outputs import check_output_dir
    from ..data.features import FeatureConfig, build_dataset
    from ..data.gait import load_cycles
    from ..study.bench import BenchConfig, Budget, bench_markdown, bench_plots, run_bench
    from ..study.report import write_outputs
    from ..target.toolchain import find_toolchain

    check_output_dir(args.out)  # fail fast: a bad --out, or a missing toolchain with the install hint
    find_toolchain()
    data = build_dataset(load_cycles(), FeatureConfig(feature_set=args.feature_set, causal=not args.zero_phase))
    config = BenchConfig(
        subjects=tuple(args.subjects), rows_emulated=args.rows, unrolled=not args.no_unrolled,
        peers=not args.no_peers, peer_timeout_s=args.peer_timeout, auto=not args.no_auto,
        budget=Budget(loop_hz=args.loop_hz, tick_share=args.tick_share, flash_bytes=int(args.flash_kib * 1024),
                      ram_kib=args.ram_kib),
    )
    result = run_bench(data, config, progress=not args.quiet)
    result["figures"] = write_outputs(args.out, "bench", result, bench_markdown(result), bench_plots)
    return result


def run(args: argparse.Namespace) -> int:
    run_bench_job(args)
    return 0
