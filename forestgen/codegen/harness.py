"""Bit-exact verification of the exported C (any walk: table, unrolled, hybrid) against the Python
fixed-point reference.

* :func:`build_harness` compiles an export folder on the host with cffi (plus a C batch loop),
  cached by the hash of the C sources; optionally also a standalone program built with
  ``-fsanitize=address,undefined`` that is run through subprocess on the same inputs.
* :func:`verify` runs real rows, adversarial rows (every stored threshold T at T-1, T, T+1 and
  all-min/all-max/all-zero rows) and random int16 rows through C and ``predict_q``; any mismatch is
  reported (and raised by :meth:`VerifyReport.raise_on_mismatch`), together with the error of the
  fixed-point model against the float model.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..core.cbuild import cffi_module, sanitized_program
from ..core.errors import ExportError, ToolchainError, VerificationError
from ..core.metrics import r2_score
from ..core.paths import templates_dir
from ..core.progress import Progress
from ..fixed.fixedpoint import INT16_MAX, INT16_MIN, FixedPointForest, quantize
from ..fixed.nodeword import decode_nodes
from .export import export_forest, load_export, model_pipeline, read_manifest, validate_walk


def _render(template: str, name: str, **ctx: Any) -> str:
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(templates_dir())), undefined=jinja2.StrictUndefined,
                             keep_trailing_newline=True)
    return env.get_template(template).render(name=name, **ctx)


@dataclass
class Harness:
    """A compiled export: ``predict_batch`` through cffi, ``predict_sanitized`` through an ASan/UBSan binary."""

    name: str
    n_features: int
    module_path: Path
    sanitizer_binary: Path | None = None
    _lib: Any = field(default=None, repr=False)
    _ffi: Any = field(default=None, repr=False)

    def _rows(self, Xq: Any) -> np.ndarray:
        Xq = np.asarray(Xq)
        if Xq.ndim != 2 or Xq.shape[1] != self.n_features:
            raise VerificationError(f"expected rows of {self.n_features} int16 features, got shape {Xq.shape}")
        if Xq.size and (Xq.min() < INT16_MIN or Xq.max() > INT16_MAX):
            raise VerificationError("harness inputs must be in the int16 range")
        return np.ascontiguousarray(Xq, dtype=np.int16)

    def predict_batch(self, Xq: Any) -> np.ndarray:
        """``NAME_predict`` of every row, via the C batch loop."""
        X = self._rows(Xq)
        out = np.empty(X.shape[0], dtype=np.int32)
        fn = getattr(self._lib, f"{self.name}_predict_batch")
        fn(self._ffi.from_buffer("int16_t[]", X), X.shape[0], self._ffi.from_buffer("int32_t[]", out))
        return out

    def predict_split_batch(self, Xq: Any) -> tuple[np.ndarray, np.ndarray]:
        """``NAME_predict_split`` of every row: (the whole model's output, the base segment's)."""
        X = self._rows(Xq)
        out, base = np.empty(X.shape[0], dtype=np.int32), np.empty(X.shape[0], dtype=np.int32)
        fn = getattr(self._lib, f"{self.name}_predict_split_batch")
        fn(self._ffi.from_buffer("int16_t[]", X), X.shape[0], self._ffi.from_buffer("int32_t[]", out),
           self._ffi.from_buffer("int32_t[]", base))
        return out, base

    def predict_one(self, x: Any) -> int:
        """``NAME_predict`` of one row (the single-call path)."""
        X = self._rows(np.asarray(x).reshape(1, -1))
        return int(getattr(self._lib, f"{self.name}_predict")(self._ffi.from_buffer("int16_t[]", X)))

    def predict_sanitized(self, Xq: Any, timeout: float = 600.0) -> np.ndarray:
        """Run the rows through the sanitizer-built program; ToolchainError on any sanitizer report."""
        if self.sanitizer_binary is None:
            raise ToolchainError("this harness was built without sanitize=True")
        X = self._rows(Xq)
        with tempfile.TemporaryDirectory(prefix="forestgen-asan-") as tmp:
            src, dst = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
            src.write_bytes(X.tobytes())
            env = dict(os.environ, ASAN_OPTIONS="detect_leaks=0:abort_on_error=0", UBSAN_OPTIONS="print_stacktrace=1")
            proc = subprocess.run([str(self.sanitizer_binary), str(src), str(dst)], capture_output=True, text=True,
                                  timeout=timeout, env=env)
            if proc.returncode != 0 or proc.stderr.strip():
                raise ToolchainError(f"sanitizer build failed on the inputs (exit {proc.returncode}): "
                                     f"{proc.stderr.strip()[:2000]}")
            out = np.frombuffer(dst.read_bytes(), dtype=np.int32)
        if out.shape[0] != X.shape[0]:
            raise ToolchainError(f"sanitizer program wrote {out.shape[0]} outputs for {X.shape[0]} rows")
        return out


def _export_sources(export_dir: Path, name: str, foreign: bool = False) -> Path:
    source = export_dir / f"{name}.c"
    for f in (f"{name}.h", f"{name}.c", *(() if foreign else ("fg_runtime.h",))):
        if not (export_dir / f).is_file():
            raise ToolchainError(f"{export_dir}: missing {f}; export the model first")
    return source


def build_module(export_dir: Path, name: str, foreign: bool = False) -> Any:
    """The cffi module of an export folder's ``NAME.c`` with the batch loop (cached; ``foreign``: a
    peer's C, compiled without warnings)."""
    decl = f"void {name}_predict_batch(const int16_t *X, uint32_t n_rows, int32_t *out);"
    if not foreign:  # forestgen's own export: also the split walk (the do-no-harm bound's reference)
        decl += f"\nvoid {name}_predict_split_batch(const int16_t *X, uint32_t n_rows, int32_t *out, int32_t *base);"
    cdef = f"int32_t {name}_predict(const int16_t *features);\n{decl}"
    wrapper = f'#include "{name}.h"\n{decl}\n'
    batch = _render("harness_batch.c.j2", name, split=not foreign)
    return cffi_module(f"_fgh_{name}", cdef, wrapper,
                       [_export_sources(export_dir, name, foreign), (f"{name}_batch.c", batch)],
                       [export_dir], kind="harness", what=f"host compile of {export_dir / (name + '.c')}",
                       foreign=foreign)


def build_harness(export_dir: str | os.PathLike, name: str | None = None, sanitize: bool = False) -> Harness:
    """Compile an export folder for the host (cached by the sources' hash) and load it."""
    export_dir = Path(export_dir).resolve()
    manifest = read_manifest(export_dir, name)
    name, n_features = manifest["name"], int(manifest["n_features"])
    module = build_module(export_dir, name)
    sanitizer = None
    if sanitize:
        sanitizer = sanitized_program(f"{name}_harness", [_export_sources(export_dir, name),
                                                          (f"{name}_harness.c", _render("harness_main.c.j2", name))],
                                      [export_dir], kind="harness", what=f"{export_dir / (name + '.c')}")
    return Harness(name, n_features, Path(module.__file__), sanitizer, module.lib, module.ffi)


# ---------------------------------------------------------------------------- row sets


def adversarial_rows(fp: FixedPointForest, bases: np.ndarray) -> np.ndarray:
    """For every distinct stored (feature, threshold T): rows with that feature at T-1, T, T+1
    (other features from ``bases``, cycled), plus all-min, all-max and all-zero rows."""
    pairs = []
    for seg in fp.segments:
        r, f, v = decode_nodes(seg.nodes)
        pairs.append(np.c_[f[r != 0], v[r != 0]])
    ft = np.unique(np.concatenate(pairs), axis=0) if pairs else np.zeros((0, 2), np.int64)
    n = ft.shape[0]
    rows = bases[np.arange(3 * n) % bases.shape[0]].astype(np.int64)
    feat = np.repeat(ft[:, 0], 3)
    val = np.clip(np.repeat(ft[:, 1], 3) + np.tile([-1, 0, 1], n), INT16_MIN, INT16_MAX)
    rows[np.arange(3 * n), feat] = val
    edges = np.array([[INT16_MIN], [INT16_MAX], [0]]) * np.ones((1, fp.n_features), np.int64)
    return np.concatenate([rows, edges]).astype(np.int16)


@dataclass(frozen=True)
class SetResult:
    """Outcome on one set of rows."""

    name: str
    n_rows: int
    mismatches: int
    sanitizer_mismatches: int | None
    max_abs_err: float | None  # vs float model at the dequantized inputs
    mean_abs_err: float | None


@dataclass
class VerifyReport:
    """Counts, mismatches and errors of one verification (see :func:`verify`)."""

    model_hash: str
    export_dir: str
    sets: list[SetResult]
    error_bound: float
    within_bound: bool | None
    raw_max_abs_err: float | None = None  # real rows: fixed point vs float model at the raw float inputs
    raw_mean_abs_err: float | None = None
    r2_float: float | None = None
    r2_fixed: float | None = None
    sanitized: bool = False
    seconds: float = 0.0
    target_unit: str = "N·m/kg"
    notes: list[str] = field(default_factory=list)
    walk: str = "table"

    @property
    def mismatches(self) -> int:
        return sum(s.mismatches + (s.sanitizer_mismatches or 0) for s in self.sets)

    @property
    def n_rows(self) -> int:
        return sum(s.n_rows for s in self.sets)

    @property
    def ok(self) -> bool:
        return self.mismatches == 0 and self.within_bound is not False

    def raise_on_mismatch(self) -> None:
        """VerificationError unless C == predict_q on every row and the error bound holds."""
        if self.mismatches:
            raise VerificationError(f"{self.mismatches} mismatches between C and predict_q over {self.n_rows} rows")
        if self.within_bound is False:
            raise VerificationError(f"fixed-point error exceeds its bound {self.error_bound:.3g}")

    def format(self) -> str:
        """Readable multi-line summary."""
        u = self.target_unit
        lines = [f"model {self.model_hash[:16]}  export {self.export_dir}  walk {self.walk}",
                 f"{'set':<12}{'rows':>9}{'mismatch':>10}{'asan/ubsan':>12}{'max|Δ| ' + u:>20}{'mean|Δ|':>11}"]
        for s in self.sets:
            san = "-" if s.sanitizer_mismatches is None else str(s.sanitizer_mismatches)
            mx = "-" if s.max_abs_err is None else f"{s.max_abs_err:.3g}"
            mn = "-" if s.mean_abs_err is None else f"{s.mean_abs_err:.3g}"
            lines.append(f"{s.name:<12}{s.n_rows:>9}{s.mismatches:>10}{san:>12}{mx:>20}{mn:>11}")
        bound = {None: "not checked (no float model)", True: "holds", False: "VIOLATED"}[self.within_bound]
        lines.append(f"error bound 2^-leaf_frac_bits = {self.error_bound:.3g} {u}: {bound}")
        if self.raw_max_abs_err is not None:
            lines.append(f"real rows vs float model at raw inputs: max|Δ| {self.raw_max_abs_err:.3g}, "
                         f"mean|Δ| {self.raw_mean_abs_err:.3g} {u}")
        if self.r2_float is not None:
            lines.append(f"R² float {self.r2_float:.5f} -> fixed {self.r2_fixed:.5f} "
                         f"(change {self.r2_fixed - self.r2_float:+.2e})")
        lines += [f"note: {n}" for n in self.notes]
        lines.append(f"{'OK' if self.ok else 'FAILED'}: {self.mismatches} mismatches over {self.n_rows} rows "
                     f"in {self.seconds:.1f} s")
        return "\n".join(lines)


def _float_model(model: Any, fp: FixedPointForest) -> Any:
    if hasattr(model, "predict") and not isinstance(model, (FixedPointForest, str, os.PathLike)):
        return model
    return fp.ir  # a list of estimators: the IR's float prediction (None for from_words models)


def check_rows(name: str, Xq: np.ndarray, fp: FixedPointForest, harness: Harness, float_model: Any = None,
               sanitize: bool = False) -> SetResult:
    """Run one set of int16 rows through C (and the sanitizer build) and ``predict_q``; count mismatches."""
    ref = fp.predict_q(Xq)
    c = harness.predict_batch(Xq)
    split, base = harness.predict_split_batch(Xq)  # the do-no-harm bound's reference: the base segment alone
    wrong = int(np.count_nonzero((c != ref) | (split != ref) | (base != fp.predict_q_base(Xq))))
    san = int(np.count_nonzero(harness.predict_sanitized(Xq) != ref)) if sanitize else None
    mx = mn = None
    if float_model is not None and Xq.shape[0]:
        err = np.abs(fp.dequantize(ref) - float_model.predict(fp.dequantize_inputs(Xq)))
        mx, mn = float(err.max()), float(err.mean())
    return SetResult(name, int(Xq.shape[0]), wrong, san, mx, mn)


def _resolve(model: Any, export_dir: Any, name: str, walk: str | None,
             quantize_kwargs: dict) -> tuple[FixedPointForest, Path, str, Any, str]:
    """(forest, export folder, name, float model, walk) for a model, a FixedPointForest or an export folder."""
    if isinstance(model, (str, os.PathLike)) and Path(model).is_dir():
        manifest = read_manifest(model, None if name == "model" and not (Path(model) / "model.json").exists() else name)
        if walk is not None and validate_walk(walk) != manifest["walk"]:
            raise ExportError(f"{model} holds a {manifest['walk']} export, not {walk}; re-export with --walk {walk}")
        return load_export(model, manifest["name"]), Path(model), manifest["name"], None, manifest["walk"]
    walk = validate_walk(walk or "table")
    fp = model if isinstance(model, FixedPointForest) else quantize(model, **quantize_kwargs)
    out = Path(export_dir)
    export_forest(fp, out, name, walk, pipeline=model_pipeline(model))
    return fp, out, name, _float_model(model, fp), walk


def verify(
    model: Any,
    X_real: Any = None,
    y_real: Any = None,
    n_random: int = 20000,
    seed: int = 0,
    sanitize: bool = False,
    export_dir: str | os.PathLike | None = None,
    name: str = "model",
    progress: bool = False,
    walk: str | None = None,
    **quantize_kwargs: Any,
) -> VerifyReport:
    """Export (or load an export folder), compile, and compare C with ``predict_q`` bit for bit.

    ``walk`` ("table", "unrolled", "hybrid") is the export's walk (default table); for an export
    folder it is read from the manifest (a different ``walk`` is an ExportError)."""
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="forestgen-verify-") as tmp:
        fp, out, name, float_model, walk = _resolve(model, export_dir if export_dir is not None else tmp, name,
                                                    walk, quantize_kwargs)
        harness = build_harness(out, name, sanitize=sanitize)  # compiled into the cache, outlives tmp
    if export_dir is None and not (isinstance(model, (str, os.PathLike)) and Path(model).is_dir()):
        out = Path("(temporary export, removed)")
    rng = np.random.default_rng(seed)
    sets: list[tuple[str, np.ndarray]] = []
    X_real = None if X_real is None else np.asarray(X_real, dtype=np.float64)
    if X_real is not None and X_real.shape[0]:
        sets.append(("real", fp.quantize_inputs(X_real)))
    bases = sets[0][1] if sets else rng.integers(INT16_MIN, INT16_MAX + 1, size=(64, fp.n_features))
    sets.append(("adversarial", adversarial_rows(fp, np.asarray(bases))))
    sets.append(("random", rng.integers(INT16_MIN, INT16_MAX + 1, size=(int(n_random), fp.n_features)).astype(np.int16)))
    results = []
    with Progress(len(sets), "verify", enabled=progress) as bar:
        for set_name, Xq in sets:
            results.append(check_rows(set_name, Xq, fp, harness, float_model, sanitize))
            bar.step(note=set_name)
    report = VerifyReport(fp.model_hash, str(out), results, fp.error_bound(), None, sanitized=sanitize,
                          target_unit=fp.target_unit, walk=walk)
    if float_model is None:
        report.notes.append("no float model (export folder or raw tables): only C vs predict_q was checked")
    else:
        worst = max(s.max_abs_err for s in results if s.max_abs_err is not None)
        report.within_bound = bool(worst <= fp.error_bound() * (1 + 1e-9))
    if X_real is not None and X_real.shape[0] and float_model is not None:
        fixed = fp.dequantize(fp.predict_q(sets[0][1]))
        flt = float_model.predict(X_real)
        report.raw_max_abs_err = float(np.abs(fixed - flt).max())
        report.raw_mean_abs_err = float(np.abs(fixed - flt).mean())
        if y_real is not None:
            y = np.asarray(y_real, dtype=np.float64)
            report.r2_float, report.r2_fixed = r2_score(y, flt), r2_score(y, fixed)
    report.seconds = time.perf_counter() - start
    return report
