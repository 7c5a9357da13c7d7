"""Host builds of the integer fitter ``templates/runtime/fg_fit.h``: a cffi module and an ASan/UBSan program.

:func:`build_fit_harness` compiles both (cached by the sources' hash, strict warnings as errors)
and returns a :class:`FitHarness` whose :meth:`~FitHarness.fit` / :meth:`~FitHarness.fit_sanitized`
run ``fg_fit_segment()`` on int16 arrays and return ``(status, nodes, roots)``. The tests compare
those words with :func:`forestgen.fixed.fit_q.fit_segment_q`.
"""

from __future__ import annotations

import struct
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.cbuild import cffi_module, sanitized_program
from ..core.errors import ToolchainError
from ..core.paths import mains_dir, runtime_dir
from ..fixed.fit_q import THRESHOLD_RULES

_CDEF = """
typedef struct { uint16_t n_trees, max_depth, n_features, min_samples_split, min_samples_leaf, threshold_rule, max_features, first_tree, keep_sort; } fg_fit_config_t;
typedef struct { uint32_t n_nodes, n_leaves; uint16_t depth; int16_t leaf_min, leaf_max; uint16_t reserved; } fg_fit_stats_t;
int fg_fit_segment_host(const int16_t *X, const int16_t *y, uint16_t n, const fg_fit_config_t *cfg, uint32_t seed,
                        uint32_t *nodes, uint32_t nodes_cap, uint32_t *roots, fg_fit_stats_t *out);
"""
_SOURCE = """#include "fg_fit.h"
int fg_fit_segment_host(const int16_t *X, const int16_t *y, uint16_t n, const fg_fit_config_t *cfg, uint32_t seed,
                        uint32_t *nodes, uint32_t nodes_cap, uint32_t *roots, fg_fit_stats_t *out)
{ return (int)fg_fit_segment(X, y, n, cfg, seed, nodes, nodes_cap, roots, out); }
"""


@dataclass
class FitHarness:
    """``fg_fit_segment`` compiled for the host (cffi) and as a sanitizer program."""

    lib: Any
    ffi: Any
    sanitizer_binary: Path

    def fit(self, Xq: Any, yq: Any, n_trees: int, max_depth: int, seed: int, *, min_samples_split: int = 2,
            min_samples_leaf: int = 1, threshold: str = "lower", max_features: int = 0,
            nodes_cap: int | None = None, first_tree: int = 0, keep_sort: int = 0) -> tuple[int, np.ndarray, np.ndarray]:
        """(status, node words, roots) of the cffi build (nodes/roots empty unless status 0)."""
        X, y = _arrays(Xq, yq)
        n, nf = X.shape
        cap = _cap(n_trees, n) if nodes_cap is None else int(nodes_cap)
        cfg = self.ffi.new("fg_fit_config_t *", {"n_trees": n_trees, "max_depth": max_depth, "n_features": nf,
                                                 "min_samples_split": min_samples_split,
                                                 "min_samples_leaf": min_samples_leaf,
                                                 "threshold_rule": THRESHOLD_RULES[threshold],
                                                 "max_features": max_features, "first_tree": first_tree,
                                                 "keep_sort": keep_sort})
        nodes, roots = np.zeros(max(cap, 1), np.uint32), np.zeros(n_trees, np.uint32)
        stats = self.ffi.new("fg_fit_stats_t *")
        ptr = self.ffi.from_buffer
        st = self.lib.fg_fit_segment_host(self.ffi.cast("const int16_t *", ptr(X)), self.ffi.cast("const int16_t *", ptr(y)),
                                          n, cfg, seed, self.ffi.cast("uint32_t *", ptr(nodes)), cap,
                                          self.ffi.cast("uint32_t *", ptr(roots)), stats)
        if st != 0:
            return int(st), np.zeros(0, np.uint32), np.zeros(0, np.uint32)
        return 0, nodes[: stats.n_nodes].copy(), roots

    def fit_sanitized(self, Xq: Any, yq: Any, n_trees: int, max_depth: int, seed: int, *, min_samples_split: int = 2,
                      min_samples_leaf: int = 1, threshold: str = "lower", max_features: int = 0,
            nodes_cap: int | None = None) -> tuple[int, np.ndarray, np.ndarray]:
        """The same through the ASan/UBSan program; ToolchainError on any sanitizer report."""
        X, y = _arrays(Xq, yq)
        n, nf = X.shape
        cap = _cap(n_trees, n) if nodes_cap is None else int(nodes_cap)
        job = struct.pack("<10I", n, nf, n_trees, max_depth, min_samples_split, min_samples_leaf, seed,
                          THRESHOLD_RULES[threshold], cap, max_features)  # fg_fit_job.h
        proc = subprocess.run([str(self.sanitizer_binary)], input=job + X.tobytes() + y.tobytes(),
                              capture_output=True, timeout=600)
        if proc.returncode != 0 or proc.stderr:
            raise ToolchainError(f"sanitizer run failed (exit {proc.returncode}): {proc.stderr.decode()[:2000]}")
        out = proc.stdout
        st, count = struct.unpack_from("<iI", out, 0)
        nodes = np.frombuffer(out, "<u4", count, 8).astype(np.uint32)
        roots = np.frombuffer(out, "<u4", n_trees if st == 0 else 0, 8 + 4 * count).astype(np.uint32)
        return st, nodes, roots


def _arrays(Xq: Any, yq: Any) -> tuple[np.ndarray, np.ndarray]:
    X = np.ascontiguousarray(Xq, dtype="<i2")
    y = np.ascontiguousarray(yq, dtype="<i2").reshape(-1)
    if X.ndim != 2:
        raise ToolchainError(f"X must be 2-D, got shape {X.shape}")
    return X, y


def _cap(n_trees: int, n: int) -> int:
    return n_trees * (2 * n - 1)  # FG_FIT_NODES_BOUND


def build_fit_harness() -> FitHarness:
    """Compile (once per source hash) and load the host builds of ``fg_fit.h``."""
    module = cffi_module("_fg_fit", _CDEF, _SOURCE, [], [runtime_dir()], kind="fit", what="host compile of fg_fit.h")
    binary = sanitized_program("fg_fit", [mains_dir() / "fg_fit_main.c"], [runtime_dir()], kind="fit", what="fg_fit.h")
    return FitHarness(module.lib, module.ffi, binary)
