"""emlearn as an in-repo peer: the same trees, the same int16 inputs, the same M4 image and host loop.

* :func:`emlearn_forest_from` turns OUR model (a ``HybridForestRegressor``, a scikit-learn forest or a
  list of them, or a ``ForestIR``) into a stand-in ``RandomForestRegressor`` that emlearn's converter
  accepts, with every threshold expressed in the quantized input domain of our ``FixedPointForest``
  (t·2^f per feature) and float leaves. emlearn computes a plain mean over trees, so a model whose
  segments have *different* weights is refused (replicating trees would inflate flash and emlearn's
  conversion time and so bias the comparison).
* :func:`measure_emlearn` converts in a subprocess with a timeout (emlearn's leaf de-duplication is
  quadratic: 100 trees ~70 s), builds emlearn's C into the M4 image with ``fg_bench_main.c``, emulates
  and counts, builds it on the host with cffi and the harness' batch loop, and times it.
* :func:`measure_ours` measures our export the same way; :func:`compare` gives peer/ours ratios.

See docs/peers.md for what is made equal and the measured numbers.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..codegen.export import export_dir_of, export_forest
from ..codegen.harness import Harness, build_harness, build_module
from ..core.errors import DataError, ExportError, ToolchainError
from ..core.paths import mains_dir
from ..fixed.fixedpoint import INT16_MAX, INT16_MIN, FixedPointForest
from ..fixed.ir import ForestIR, to_ir
from ..forest.modelio import load_model
from ..forest.trees import LEAF, TreeArrays, pack, predict_packed
from ..target import Emulator, build_image, estimate_cycles
from ..target.measure import measure, real_rows

EML_NAME = "emlm"  # emlearn's model name in the generated C
WRAP_NAME = "emlwrap"  # our one-function wrapper: int32_t emlwrap_predict(const int16_t *)
THRESHOLD_MODES = ("emlearn", "exact")
METHODS = ("loadable", "inline")

# emlearn's headers include libc headers; the bare-metal toolchain (no newlib) lacks them. With
# logging disabled (emlearn's default) these are all the names the tree code needs.
STUB_HEADERS = {
    "stdio.h": "/* forestgen stub: emlearn logging is disabled */\n#define printf(...) ((void)0)\n",
    "stdlib.h": "/* forestgen stub: nothing of stdlib is used by eml_trees.h */\n",
    "math.h": "/* forestgen stub: eml_trees_regress1 returns NAN on error */\n#define NAN __builtin_nanf(\"\")\n",
}
_WRAP_H = """#ifndef EMLWRAP_H
#define EMLWRAP_H
#include <stdint.h>
#define EMLWRAP_N_FEATURES {n}
#define emlwrap_N_FEATURES EMLWRAP_N_FEATURES /* the harness batch template spells NAME_N_FEATURES */
/* emlearn's float prediction, returned as its IEEE-754 bit pattern (one VMOV on the M4). */
int32_t emlwrap_predict(const int16_t *features);
#endif
"""
_WRAP_C = """#include "{eml}.h"
#include "emlwrap.h"

int32_t emlwrap_predict(const int16_t *features)
{{
    union {{ float f; int32_t i; }} u;
    u.f = {eml}_predict(features, EMLWRAP_N_FEATURES);
    return u.i;
}}
"""


# ---------------------------------------------------------------------------- the stand-in


class _Tree:
    """scikit-learn ``Tree``-like arrays (what emlearn's ``flatten_tree`` reads)."""

    def __init__(self, t: TreeArrays, emlearn_threshold: np.ndarray) -> None:
        self.node_count = t.node_count
        self.children_left = t.left.astype(np.int64)
        self.children_right = t.right.astype(np.int64)
        self.feature = t.feature.astype(np.int64)
        self.threshold = emlearn_threshold
        self.value = t.value.reshape(-1, 1, 1)
        self.n_outputs = 1


class _Estimator:
    """A fitted ``DecisionTreeRegressor``-like holder of one ``tree_``."""

    def __init__(self, tree: _Tree, n_features: int) -> None:
        self.tree_ = tree
        self.n_features_in_ = n_features
        self.n_outputs_ = 1


class RandomForestRegressor:
    """Stand-in for scikit-learn's ``RandomForestRegressor`` (emlearn dispatches on the class name).

    ``trees_q`` are the trees in the quantized input domain (threshold t·2^f, scikit-learn routing
    ``x <= t``); ``estimators_[i].tree_.threshold`` holds what emlearn is given (see ``threshold_mode``
    of :func:`emlearn_forest_from`). :meth:`predict` is the float model on int16 rows.
    """

    def __init__(self, trees_q: Sequence[TreeArrays], emlearn_thresholds: Sequence[np.ndarray],
                 n_features: int) -> None:
        self.trees_q = list(trees_q)
        self.estimators_ = [_Estimator(_Tree(t, thr), n_features) for t, thr in zip(self.trees_q, emlearn_thresholds)]
        self.n_estimators = len(self.estimators_)
        self.n_features_in_ = n_features
        self.n_outputs_ = 1

    def predict(self, Xq: Any) -> np.ndarray:
        """Mean over trees, scikit-learn routing, on rows in the quantized domain."""
        return predict_packed(pack(self.trees_q), np.asarray(Xq, dtype=np.float64)).mean(axis=1)

    def thresholds_at(self) -> list[np.ndarray]:
        """Per feature, the distinct int16 thresholds emlearn's C will compare against."""
        feats = [np.zeros(0, np.int64)] * self.n_features_in_
        for e in self.estimators_:
            t = e.tree_
            inner = t.children_left != LEAF
            for j in range(self.n_features_in_):
                sel = inner & (t.feature == j)
                feats[j] = np.union1d(feats[j], np.trunc(t.threshold[sel]).astype(np.int64))
        return feats


def _ir_of(model: Any, fp: FixedPointForest) -> Any:
    if model is None:
        if fp.ir is None:
            raise ExportError("this FixedPointForest carries no float trees (from_words/load_export); pass the model")
        return fp.ir
    return model if isinstance(model, ForestIR) else to_ir(model)


def _check_plain_mean(ir: Any) -> None:
    weights = sorted({seg.weight for seg in ir.segments})
    if len(weights) > 1:
        raise ExportError(
            f"segments have different weights {weights}: emlearn predicts the plain mean over trees and cannot "
            "express weighted segments (forestgen refuses rather than replicate trees); use a model without the "
            "weighted policy for the emlearn comparison"
        )


def _scaled(t: TreeArrays, frac_bits: np.ndarray, mode: str) -> tuple[TreeArrays, np.ndarray]:
    """(tree with thresholds t·2^f, thresholds for emlearn) for one tree."""
    inner = ~t.is_leaf
    feat = np.where(inner, t.feature, 0)
    thr_q = np.where(inner, t.threshold * np.ldexp(1.0, frac_bits[feat]), t.threshold)
    if mode == "exact":  # emlearn: x < int(thr); x <= floor(T)  <=>  x < floor(T) + 1
        eml = np.floor(thr_q) + 1.0
    else:  # what emlearn is naturally given: the threshold itself (its converter truncates to int)
        eml = thr_q.copy()
    eml = np.where(inner, np.clip(eml, INT16_MIN, INT16_MAX), -2.0)
    return TreeArrays(t.feature, thr_q, t.left, t.right, t.value), eml


def emlearn_forest_from(model: Any, fp: FixedPointForest, threshold_mode: str = "emlearn") -> RandomForestRegressor:
    """emlearn-convertible stand-in of ``model`` in the int16 input domain of ``fp``.

    ``model``: our ``HybridForestRegressor``, a fitted scikit-learn forest/tree or a list of them, a
    ``ForestIR``, or None (``fp.ir``). ``threshold_mode``: ``"emlearn"`` hands emlearn t·2^f (its
    converter truncates it to int and its C compares ``x < thr``: rows with x == trunc(t·2^f) route
    differently from ``x <= t``); ``"exact"`` hands it floor(t·2^f)+1 (clipped to int16), which makes
    its routing equal to ours. Raises ExportError for weighted segments or a model that is not ``fp``'s.
    """
    if threshold_mode not in THRESHOLD_MODES:
        raise ExportError(f"threshold_mode must be one of {THRESHOLD_MODES}, got {threshold_mode!r}")
    ir = _ir_of(model, fp)
    _check_plain_mean(ir)
    if ir.n_features != fp.n_features or ir.n_trees != fp.n_trees:
        raise ExportError(f"the model ({ir.n_trees} trees, {ir.n_features} features) is not the one fp was quantized "
                          f"from ({fp.n_trees} trees, {fp.n_features} features)")
    pairs = [_scaled(t, fp.input_frac_bits, threshold_mode) for seg in ir.segments for t in seg.trees]
    return RandomForestRegressor([p[0] for p in pairs], [p[1] for p in pairs], fp.n_features)


# ---------------------------------------------------------------------------- conversion (subprocess)


def _save_standin(rf: RandomForestRegressor, path: Path) -> None:
    trees = [e.tree_ for e in rf.estimators_]
    np.savez(path, sizes=np.array([t.node_count for t in trees]), n_features=rf.n_features_in_,
             **{k: np.concatenate([getattr(t, k).reshape(-1) for t in trees])
                for k in ("children_left", "children_right", "feature", "threshold", "value")})


def _load_standin(path: Path) -> RandomForestRegressor:
    z = np.load(path)
    cuts = np.cumsum(z["sizes"])[:-1]
    parts = {k: np.split(z[k], cuts) for k in ("children_left", "children_right", "feature", "threshold", "value")}
    trees = [TreeArrays(f.astype(np.int32), t, lft.astype(np.int32), r.astype(np.int32), v)
             for lft, r, f, t, v in zip(parts["children_left"], parts["children_right"], parts["feature"],
                                        parts["threshold"], parts["value"])]
    return RandomForestRegressor(trees, [t.threshold for t in trees], int(z["n_features"]))


def _convert_main(standin: str, out_h: str, method: str) -> None:
    """Child process: emlearn.convert + save; prints one JSON line (seconds, node and leaf counts)."""
    import emlearn

    rf = _load_standin(Path(standin))
    start = time.perf_counter()
    conv = emlearn.convert(rf, method=method, return_type="regressor")
    conv.save(name=EML_NAME, file=out_h)
    nodes, roots, leaves = conv.forest_
    print(json.dumps({"seconds": time.perf_counter() - start, "decision_nodes": len(nodes), "leaves": len(leaves),
                      "version": emlearn.__version__ if hasattr(emlearn, "__version__") else _emlearn_version()}))


def _emlearn_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("emlearn")
    except PackageNotFoundError:
        raise ToolchainError("emlearn is not installed: pip install emlearn") from None


def _convert(rf: RandomForestRegressor, work: Path, method: str, timeout_s: float) -> dict | None:
    """Run the conversion child; its JSON report, or None on timeout."""
    _save_standin(rf, work / "standin.npz")
    code = "import sys; from forestgen.study.peers import _convert_main; _convert_main(*sys.argv[1:])"
    cmd = [sys.executable, "-c", code, str(work / "standin.npz"), str(work / f"{EML_NAME}.h"), method]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return None
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-6:]
        raise ToolchainError("emlearn could not convert the forest (its node format has int16 child offsets and "
                             "at most 32768 distinct leaves): " + " | ".join(tail))
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------- builds and timing


def _import_emlearn():
    """``import emlearn`` without its side effect: emlearn.bayes calls ``numpy.seterr(all='raise')``
    at import, which would turn harmless underflows elsewhere in this process into exceptions."""
    saved = np.geterr()
    try:
        import emlearn
    finally:
        np.seterr(**saved)
    return emlearn


def _write_sources(work: Path, n_features: int) -> Path:
    """emlwrap.{h,c}, a copy of emlearn's headers (host build) and the stub libc folder (M4 build)."""
    emlearn = _import_emlearn()

    (work / f"{WRAP_NAME}.h").write_text(_WRAP_H.format(n=n_features))
    (work / f"{WRAP_NAME}.c").write_text(_WRAP_C.format(eml=EML_NAME))
    for h in Path(emlearn.includedir).glob("eml_*.h"):
        shutil.copyfile(h, work / h.name)
    stubs = work / "stubinc"
    stubs.mkdir(exist_ok=True)
    for name, text in STUB_HEADERS.items():
        (stubs / name).write_text(text)
    return stubs


def _build_m4(work: Path, stubs: Path) -> Any:
    return build_image(
        [work / f"{WRAP_NAME}.c", mains_dir() / "fg_bench_main.c"], work / "m4",
        include_dirs=[work, stubs],
        defines={"FG_MODEL_HEADER": f'"{WRAP_NAME}.h"', "FG_MODEL_PREDICT": f"{WRAP_NAME}_predict",
                 "FG_MODEL_N_FEATURES": "EMLWRAP_N_FEATURES"},
        extra_cflags=["-Wno-error", "-w"],  # emlearn's C is not -Wconversion clean: its own code, its own warnings
        name="emlearn",
    )


def _build_host(work: Path, n_features: int) -> Any:
    """cffi build of emlwrap.c + the harness batch loop (the same template as our harness; emlearn's C
    compiled without warnings: its code, its warnings)."""
    module = build_module(work, WRAP_NAME, foreign=True)
    return Harness(WRAP_NAME, n_features, Path(module.__file__), None, module.lib, module.ffi)


def host_ns_per_row(predict_batch: Callable[[np.ndarray], Any], Xq: np.ndarray, min_rows: int = 20000,
                    repeats: int = 5) -> float:
    """Best-of-``repeats`` wall time per row of one batch call over ``Xq`` tiled to >= ``min_rows`` rows."""
    X = np.ascontiguousarray(np.tile(Xq, (max(1, -(-min_rows // Xq.shape[0])), 1)), dtype=np.int16)
    predict_batch(X)  # warm caches
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        predict_batch(X)
        best = min(best, time.perf_counter_ns() - t0)
    return best / X.shape[0]


def _enable_fpu(em: Any) -> None:
    """Enable the FPU as fg_startup.c's reset handler does (the emulator calls the function directly,
    skipping it): unicorn's M-profile core gates VFP on FPEXC.EN, as CPACR is not mapped there."""
    from unicorn import arm_const

    em._uc.reg_write(arm_const.UC_ARM_REG_FPEXC, 1 << 30)  # noqa: SLF001 - see docs/peers.md (report)


def _emulate(image: Any, function: str, Xq: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
    """Outputs (int32) and mean instruction / zero-wait cycle numbers of ``function`` over the rows.

    No flash-read hook: with a memory hook installed, unicorn 2.1.4 raises "invalid instruction" in
    VFP code even with FPEXC.EN set, so emlearn's flash wait-state cycles are not simulated.
    """
    em = Emulator(image, function)
    _enable_fpu(em)
    out, stats = em.run(Xq)
    ins = np.array([s.instructions for s in stats], dtype=np.float64)
    return out, {"instructions_mean": float(ins.mean()), "instructions_worst": int(ins.max()),
                 "cycles_typical": float(np.mean([estimate_cycles(em, s).typical for s in stats]))}


# ---------------------------------------------------------------------------- measurements


@dataclass(frozen=True)
class PeerMeasurement:
    """emlearn on the same trees, inputs, M4 image and host loop as ours."""

    peer: str
    method: str
    threshold_mode: str
    n_trees: int
    decision_nodes: int
    leaves: int  # after emlearn's de-duplication
    convert_seconds: float
    flash_bytes: int
    ram_bytes: int
    model_bytes: int  # code + tables of emlwrap.o (emlearn's walk and model)
    instructions_mean: float
    instructions_worst: int
    cycles_typical: float  # zero wait states (flash wait states: see _emulate)
    host_ns_per_row: float
    rows: int
    n_differ: int  # rows where |emlearn - dequantize(predict_q)| > tolerance
    n_differ_float: int  # rows where emlearn differs from the float model at the same int16 inputs
    max_abs_diff: float
    tolerance: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class PeerTimeout:
    """emlearn's conversion did not finish within ``timeout_s`` (nothing was built)."""

    peer: str
    n_trees: int
    n_nodes: int
    timeout_s: float
    seconds: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _tolerance(fp: FixedPointForest, rf: RandomForestRegressor) -> tuple[float, float]:
    """(vs our fixed point, vs the float model): fixed-point bound + float32 summation slack."""
    leaf = max(float(np.abs(t.value[t.is_leaf]).max()) for t in rf.trees_q)
    slack = 2.0 * rf.n_estimators * leaf * 2.0**-23
    return fp.error_bound() + slack, slack


def measure_emlearn(model: Any, fp: FixedPointForest, Xq: Any, timeout_s: float = 120, workdir: Any = None,
                    threshold_mode: str = "emlearn", method: str = "loadable") -> PeerMeasurement | PeerTimeout:
    """Convert ``model`` with emlearn (subprocess, ``timeout_s``), build, emulate and time it on ``Xq``."""
    if method not in METHODS:
        raise ExportError(f"method must be one of {METHODS}, got {method!r}")
    if not timeout_s > 0:
        raise DataError(f"timeout_s must be > 0, got {timeout_s}")
    Xq = np.asarray(Xq)
    ours_q = fp.predict_q(Xq)  # validates the rows (DataError)
    if Xq.shape[0] == 0:
        raise DataError("Xq has no rows")
    rf = emlearn_forest_from(model, fp, threshold_mode)
    work = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="fg_emlearn_"))
    work.mkdir(parents=True, exist_ok=True)
    peer = f"emlearn {_emlearn_version()}"
    start = time.perf_counter()
    conv = _convert(rf, work, method, timeout_s)
    if conv is None:
        return PeerTimeout(peer, fp.n_trees, fp.n_nodes, float(timeout_s), time.perf_counter() - start)
    stubs = _write_sources(work, fp.n_features)
    image = _build_m4(work, stubs)
    out, m4 = _emulate(image, f"{WRAP_NAME}_predict", Xq)
    peer_y = out.view(np.float32).astype(np.float64)
    host = _build_host(work, fp.n_features)
    if not np.array_equal(host.predict_batch(Xq), out):
        raise ToolchainError("emlearn's host build and its M4 image disagree on the same rows")
    tol, tol_float = _tolerance(fp, rf)
    diff = np.abs(peer_y - fp.dequantize(ours_q))
    sizes = image.bytes_of(WRAP_NAME)
    return PeerMeasurement(
        peer=peer, method=method, threshold_mode=threshold_mode, n_trees=rf.n_estimators,
        decision_nodes=int(conv["decision_nodes"]), leaves=int(conv["leaves"]), convert_seconds=float(conv["seconds"]),
        flash_bytes=image.flash_bytes, ram_bytes=image.ram_bytes,
        model_bytes=sizes["code"] + sizes["rodata"] + sizes["data"], **m4,
        host_ns_per_row=host_ns_per_row(host.predict_batch, Xq), rows=int(Xq.shape[0]),
        n_differ=int(np.count_nonzero(diff > tol)),
        n_differ_float=int(np.count_nonzero(np.abs(peer_y - rf.predict(Xq)) > tol_float)),
        max_abs_diff=float(diff.max()), tolerance=tol,
    )


def measure_ours(fp: FixedPointForest, Xq: Any, workdir: Any = None, name: str = "fgpeer") -> dict[str, Any]:
    """Our table walk on the same M4 image shape and host loop: the dict :func:`compare` takes."""
    work = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="fg_ours_"))
    export_forest(fp, work / "export", name)
    Xq = np.asarray(Xq)
    m = measure(work / "export", name, fp, Xq, build_dir=work / "m4")  # raises unless M4 == predict_q
    harness = build_harness(work / "export", name)
    return {"flash_bytes": m.flash_bytes, "ram_bytes": m.ram_bytes, "model_bytes": m.model_bytes,
            "instructions_mean": m.instructions_mean, "instructions_worst": m.instructions_worst,
            "cycles_typical": m.cycles_typical, "cycles_flash_typical": m.cycles_flash_typical,
            "host_ns_per_row": host_ns_per_row(harness.predict_batch, Xq), "n_trees": fp.n_trees,
            "n_nodes": fp.n_nodes, "rows": int(Xq.shape[0])}


RATIO_KEYS = ("flash_bytes", "model_bytes", "instructions_mean", "cycles_typical", "host_ns_per_row")
REQUIRED_KEYS = ("flash_bytes", "instructions_mean", "host_ns_per_row")


def compare(ours: dict, peer: PeerMeasurement) -> dict[str, float]:
    """Ratios peer/ours (``<key>_ratio``) for flash, model bytes, M4 instructions, cycles and host ns."""
    if not isinstance(peer, PeerMeasurement):
        raise DataError(f"compare needs a PeerMeasurement, got {type(peer).__name__} (a timed-out conversion has "
                        "nothing to compare)")
    missing = [k for k in REQUIRED_KEYS if k not in ours]
    if missing:
        raise DataError(f"our measurement lacks {missing}; build it with forestgen.study.peers.measure_ours")
    out = {}
    for key in RATIO_KEYS:
        if key in ours:
            if not float(ours[key]) > 0:
                raise DataError(f"our {key} is {ours[key]}: a ratio needs a positive value")
            out[f"{key}_ratio"] = float(getattr(peer, key)) / float(ours[key])
    return out


def side_by_side(model: Any, fp: FixedPointForest, Xq: Any, timeout_s: float = 120, workdir: Any = None,
                 threshold_mode: str = "emlearn") -> dict[str, Any]:
    """Ours and emlearn in one run: ``{"ours": dict, "peer": dict, "ratios": dict | None}``."""
    work = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="fg_peers_"))
    ours = measure_ours(fp, Xq, work / "ours")
    peer = measure_emlearn(model, fp, Xq, timeout_s, work / "emlearn", threshold_mode)
    ratios = compare(ours, peer) if isinstance(peer, PeerMeasurement) else None
    return {"ours": ours, "peer": peer.as_dict(), "ratios": ratios}


def _main(argv: Sequence[str]) -> int:
    """``python -m forestgen.study.peers MODEL [--rows N] [--timeout S] [--exact]``: side by side as JSON."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m forestgen.study.peers", description=_main.__doc__)
    p.add_argument("model", type=Path)
    p.add_argument("--rows", type=int, default=100)
    p.add_argument("--timeout", type=float, default=120.0)
    p.add_argument("--exact", action="store_true", help="thresholds floor(t·2^f)+1 (routing equal to ours)")
    args = p.parse_args(argv)
    _, _, fp = export_dir_of(args.model, None)
    result = side_by_side(load_model(args.model), fp, real_rows(fp, args.rows), args.timeout,
                          threshold_mode="exact" if args.exact else "emlearn")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover - manual benchmark entry point
    sys.exit(_main(sys.argv[1:]))
