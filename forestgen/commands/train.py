"""``forestgen train``: fit the base forest on the bundled real data and write a model file."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..core import options

HELP = "train the base forest on the bundled real gait data (optionally grid-searched) and save a model file"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, default=None, metavar="TABLE",
                   help="your own gait cycles: a long-format CSV table (docs/data-table.md; default: the bundled data)")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--subjects", nargs="+", metavar="ID", help="train on these subjects only (default: all)")
    who.add_argument("--exclude-subjects", nargs="+", metavar="ID", help="train on all subjects but these")
    p.add_argument("--feature-set", default="study4", help="feature set (forestgen.data.features.FEATURE_SETS; default study4)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--causal", dest="causal", action="store_true", default=True,
                      help="causal low-pass and backward-difference velocities: the device's pipeline (the default)")
    mode.add_argument("--zero-phase", dest="causal", action="store_false",
                      help="zero-phase features as in the study (offline evaluation only: export and "
                           "firmware --write-features refuse such a model unless --allow-zero-phase)")
    p.add_argument("--grid", choices=("none", "quick", "study"), default="none",
                   help="grid-search the base forest by subject-grouped 5-fold CV (default: none = the study's "
                        "fixed 100 trees, depth 6; 'study' is the full 6x6 grid and takes tens of minutes)")
    p.add_argument("--n-estimators", type=options.n_trees, default=100, help="base trees when --grid none (default 100)")
    p.add_argument("--max-depth", type=options.base_depth, default=6, help="base depth when --grid none (default 6)")
    p.add_argument("--update-n-estimators", type=options.n_trees, default=100, help="trees per update segment (default 100)")
    p.add_argument("--update-max-depth", type=options.update_depth, default=10, help="depth of update trees (default 10)")
    p.add_argument("--policy", default=None, metavar="SPEC", help="update policy stored with the model "
                   "(e.g. threshold:0.95,weighted:20x5,tree-budget:600,drop-oldest:3; default: threshold:0.95)")
    p.add_argument("--n-jobs", type=options.n_jobs, default=2, help="parallel workers (default 2)")
    p.add_argument("--scheduler", type=options.scheduler, default=None, metavar="local:N|ADDRESS",
                   help='run the --grid search on a dask.distributed cluster (local:N worker processes, or a '
                        'scheduler address; pip install "forestgen[dask]")')
    p.add_argument("--seed", type=options.seed, default=0, help="random seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.add_argument("--out", type=Path, required=True, help="model file to write (.npz)")


def check_out_path(path: Path) -> None:
    """Fail before any work if ``--out`` cannot be written (missing, read-only or full folder; a
    device, symlink or folder at the path); the file itself is written atomically at the end."""
    from ..core.errors import OutputError
    from ..core.outputs import check_output

    if path.is_dir() and not path.is_symlink():
        raise OutputError(f"--out {path} is a folder; give a file name such as {path / 'model.npz'}")
    check_output(path)


def select_cycles(subjects: list[str] | None, exclude: list[str] | None, data: Path | None = None) -> list:
    """Cycles of the chosen subjects (of the bundled data, or of the table ``data``); refuses fewer than 2 subjects."""
    from ..core.errors import DataError
    from ..data.table import load_gait

    if exclude:
        known = sorted({c.subject for c in load_gait(data)})
        unknown = [s for s in exclude if s not in known]
        if unknown:
            raise DataError(f"unknown subject(s) {', '.join(unknown)} in --exclude-subjects; known: {', '.join(known)}")
        subjects = [s for s in known if s not in set(exclude)]
    cycles = load_gait(data, subjects) if subjects is None or subjects else []
    n_subjects = len({c.subject for c in cycles})
    if n_subjects < 2:
        raise DataError(f"training needs cycles of at least 2 subjects, got {n_subjects}; choose more --subjects")
    return cycles


def choose_params(args: argparse.Namespace, data) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """Base hyper-parameters: fixed from the options, or the grid-search winner."""
    if args.grid == "none":
        return {"n_estimators": args.n_estimators, "max_depth": args.max_depth}, None
    from ..forest.gridsearch import GRIDS, format_table, grid_search_base

    result = grid_search_base(data.X, data.y, data.groups, GRIDS[args.grid], n_jobs=args.n_jobs,
                              progress=not args.quiet, random_state=args.seed, scheduler=args.scheduler)
    print(format_table(result))
    print(f"grid search ({args.grid}, {result.n_splits} subject-grouped folds): best {result.best_params}, "
          f"held-out R² {result.best_score:.3f}, {result.elapsed_s:.1f} s")
    summary = {"grid": args.grid, "n_splits": result.n_splits, "best_params": result.best_params,
               "best_r2": result.best_score, "table": result.table}
    return dict(result.best_params), summary


def run(args: argparse.Namespace) -> int:
    from ..data.features import FEATURE_SETS, FeatureConfig, build_dataset
    from ..data.table import source_name
    from ..forest.modelio import save_model
    from ..forest.policies import policy_from_spec
    from ..forest.training import base_metadata, train_base

    check_out_path(args.out)
    policy = policy_from_spec(args.policy) if args.policy else None
    config = FeatureConfig(feature_set=args.feature_set, causal=args.causal)
    cycles = select_cycles(args.subjects, args.exclude_subjects, args.data)
    data = build_dataset(cycles, config)
    params, grid = choose_params(args, data)
    model = train_base(data, **params, update_n_estimators=args.update_n_estimators,
                       update_max_depth=args.update_max_depth, policy=policy, n_jobs=args.n_jobs,
                       random_state=args.seed)
    names = list(FEATURE_SETS[config.feature_set])
    save_model(model, args.out, base_metadata(data, "train", grid, source_name(args.data)))
    print(f"trained base forest: n_estimators={model.n_estimators}, max_depth={model.max_depth} on "
          f"{len(data.subjects)} subjects, {data.n_cycles} cycles, {data.y.shape[0]} rows "
          f"({config.feature_set}: {', '.join(names)}; {'causal' if config.causal else 'zero-phase'} features)")
    print(f"training R² {model.score(data.X, data.y):.3f}; {model.n_trees_} trees, {model.n_nodes_} nodes; wrote {args.out}")
    return 0
