"""Checked argparse types shared by the commands: a bad value fails while the command line is parsed,
before any work, as one line (``forestgen CMD: error: argument --x: ...``, exit 2)."""

from __future__ import annotations

import argparse
import math
from typing import Callable

from .errors import ForestgenError
from .parallel import check_scheduler

# Bounds that mirror what the exported model and the device loader accept (docs/fixed-point.md,
# docs/blob-format.md): every tree fits the 12-bit right-child offset up to depth 11 and the update
# loader's default depth limit is 12 (LoaderLimits.max_depth); it holds at most 4096 trees.
MAX_TREES = 4096
MAX_BASE_DEPTH = 16
MAX_UPDATE_DEPTH = 12
MAX_SEED = 2**32 - 1  # numpy/scikit-learn random_state range


def int_range(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An integer in ``lo..hi`` (``hi`` None: no upper bound)."""
    def parse(text: str) -> int:
        try:
            value = int(text, 0) if text.strip().lower().startswith("0x") else int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(
                f"must be {'>= ' + str(lo) if hi is None else f'{lo}..{hi}'}, got {value}")
        return value
    parse.__name__ = "integer"
    return parse


def float_range(lo: float, hi: float = math.inf, lo_open: bool = False) -> Callable[[str], float]:
    """A finite float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        low_ok = value > lo if lo_open else value >= lo
        if not math.isfinite(value) or not low_ok or value > hi:
            bound = f"{'>' if lo_open else '>='} {lo:g}" + ("" if math.isinf(hi) else f" and <= {hi:g}")
            raise argparse.ArgumentTypeError(f"must be a finite number {bound}, got {text}")
        return value
    parse.__name__ = "number"
    return parse


seed = int_range(0, MAX_SEED)
n_jobs = int_range(1, 64)
n_trees = int_range(1, MAX_TREES)
base_depth = int_range(1, MAX_BASE_DEPTH)
update_depth = int_range(1, MAX_UPDATE_DEPTH)
positive = int_range(1)
non_negative = int_range(0)


def scheduler(text: str) -> str:
    """``--scheduler``: ``local:N`` or a dask scheduler address (forestgen.core.parallel)."""
    try:
        return check_scheduler(text)
    except ForestgenError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--scheduler ")) from None
