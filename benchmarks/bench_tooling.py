"""Tooling benchmark: export / compile time, bytes per node and host prediction speed of the exported
C, against scikit-learn (single-row and batch predict) and emlearn (inline C export compiled the same
way, if its conversion finishes within a timeout).

Models, on the bundled real data (feature set study4, 200 samples per cycle):
  base       RandomForestRegressor(100, max_depth=6) on all rows
  hybrid800  base + 7 update segments of RandomForestRegressor(100, max_depth=10), each fit on one
             200-sample cycle (weights 1: the prediction is the mean over the 800 trees)

Run:  python benchmarks/bench_tooling.py [--emlearn-timeout 120] [--out results/bench_tooling.md]
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
from sklearn.ensemble import RandomForestRegressor

from forestgen.codegen.export import export
from forestgen.codegen.harness import build_harness
from forestgen.core.cbuild import WARNING_FLAGS
from forestgen.data.features import FeatureConfig, build_dataset
from forestgen.data.gait import load_cycles

N_SINGLE = 300


def build_models(seed: int = 0):
    """(X, y, {name: (sklearn-style forest for timing, list of segments for export)})."""
    data = build_dataset(load_cycles(), FeatureConfig())
    X, y = data.X, data.y
    base = RandomForestRegressor(100, max_depth=6, random_state=seed, n_jobs=2).fit(X, y)
    updates = []
    for k in range(7):
        rows = data.cycle_id == k
        updates.append(RandomForestRegressor(100, max_depth=10, random_state=seed + k + 1, n_jobs=2).fit(X[rows], y[rows]))
    combined = RandomForestRegressor(800, max_depth=10)
    combined.__dict__.update({kk: v for kk, v in base.__dict__.items() if kk.endswith("_") and kk != "estimators_"})
    combined.estimators_ = list(base.estimators_) + [e for u in updates for e in u.estimators_]
    combined.n_estimators = 800
    return X, y, {"base (100×d6)": (base, [base]), "hybrid800 (100×d6 + 7×100×d10)": (combined, [base, *updates])}


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def host_compile_seconds(export_dir: Path, name: str) -> float:
    t = time.perf_counter()
    subprocess.run(["gcc", *WARNING_FLAGS, "-O2", "-c", str(export_dir / f"{name}.c"), "-o",
                    str(export_dir / f"{name}.o")], check=True)
    return time.perf_counter() - t


_EMLEARN_JOB = textwrap.dedent(
    """
    import json, pickle, sys, time, tempfile, os
    import numpy as np, cffi, emlearn
    model, X = pickle.load(open(sys.argv[1], "rb"))
    t = time.perf_counter()
    cm = emlearn.convert(model, method="inline", return_type="regressor")
    convert_s = time.perf_counter() - t
    d = tempfile.mkdtemp()
    cm.save(name="em", file=os.path.join(d, "em_model.h"))
    ffi = cffi.FFI()
    ffi.cdef("void em_batch(const int16_t *X, uint32_t n, float *out);")
    ffi.set_source("_em_bench", '#include "em_model.h"\\n'
                   'void em_batch(const int16_t *X, uint32_t n, float *out) {'
                   ' for (uint32_t i = 0; i < n; ++i) out[i] = em_predict(&X[i * 4], 4); }',
                   include_dirs=[d, emlearn.includedir], extra_compile_args=["-O2"])
    t = time.perf_counter()
    so = ffi.compile(tmpdir=d)
    compile_s = time.perf_counter() - t
    import importlib.util
    spec = importlib.util.spec_from_file_location("_em_bench", so)
    mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)
    Xi = np.ascontiguousarray(np.clip(np.rint(X), -32768, 32767).astype(np.int16))
    out = np.empty(Xi.shape[0], dtype=np.float32)
    best = 1e9
    for _ in range(3):
        t = time.perf_counter()
        mod.lib.em_batch(ffi.from_buffer("int16_t[]", Xi), Xi.shape[0], ffi.from_buffer("float[]", out))
        best = min(best, time.perf_counter() - t)
    print(json.dumps({"convert_s": convert_s, "compile_s": compile_s, "ns_per_pred": 1e9 * best / Xi.shape[0],
                      "max_abs_diff_vs_sklearn": float(np.abs(out - model.predict(X)).max())}))
    """
)


def emlearn_run(model, X: np.ndarray, timeout: float) -> dict:
    """emlearn inline export + compile + batch timing in a subprocess (killed after ``timeout`` s)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "job.pkl"
        path.write_bytes(pickle.dumps((model, X)))
        try:
            proc = subprocess.run([sys.executable, "-c", _EMLEARN_JOB, str(path)], capture_output=True, text=True,
                                  timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"status": f"did not finish in {timeout:.0f} s"}
        if proc.returncode != 0:
            return {"status": "failed: " + proc.stderr.strip().splitlines()[-1][:120]}
        return dict(json.loads(proc.stdout.strip().splitlines()[-1]), status="ok")


def bench_model(name: str, forest, segments, X: np.ndarray, emlearn_timeout: float, workdir: Path) -> dict:
    out = workdir / name.split()[0]
    t = time.perf_counter()
    res = export(segments, out, name="bench", X_train=X)
    export_s = time.perf_counter() - t
    fp = res.forest
    compile_s = host_compile_seconds(out, "bench")
    t = time.perf_counter()
    harness = build_harness(out, "bench")
    harness_s = time.perf_counter() - t
    Xq = fp.quantize_inputs(X)
    assert np.array_equal(harness.predict_batch(Xq), fp.predict_q(Xq)), "C != predict_q"
    ours = best_of(lambda: harness.predict_batch(Xq)) / Xq.shape[0]
    forest.set_params(n_jobs=1)  # single-thread like our C (joblib dispatch would dominate single-row calls)
    rows = X[:N_SINGLE]
    single = best_of(lambda: [forest.predict(rows[i : i + 1]) for i in range(N_SINGLE)], 1) / N_SINGLE
    batch = best_of(lambda: forest.predict(X)) / X.shape[0]
    em = emlearn_run(forest, X, emlearn_timeout)
    return {
        "model": name, "n_trees": fp.n_trees, "n_nodes": fp.n_nodes, "bytes_per_node": fp.bytes_per_node,
        "table_bytes": fp.table_bytes, "export_s": export_s, "compile_s": compile_s, "cffi_build_s": harness_s,
        "ours_ns": 1e9 * ours, "sk_single_ns": 1e9 * single, "sk_batch_ns": 1e9 * batch, "emlearn": em,
        "max_path_nodes": fp.max_path_nodes(),
    }


def _fmt_ns(ns: float) -> str:
    return f"{ns / 1e3:.1f} µs" if ns >= 1e4 else f"{ns:.0f} ns"


def to_markdown(results: list[dict]) -> str:
    hdr = [r["model"] for r in results]
    rows = [
        ("trees / nodes", [f"{r['n_trees']} / {r['n_nodes']}" for r in results]),
        ("bytes per node / table bytes", [f"{r['bytes_per_node']} / {r['table_bytes']}" for r in results]),
        ("worst-case nodes per prediction", [str(r["max_path_nodes"]) for r in results]),
        ("export (quantize + render + write)", [f"{r['export_s']:.2f} s" for r in results]),
        ("host compile gcc -O2 (strict flags)", [f"{r['compile_s']:.2f} s" for r in results]),
        ("cffi harness build", [f"{r['cffi_build_s']:.2f} s" for r in results]),
        ("our C, host, per prediction (batch loop)", [_fmt_ns(r["ours_ns"]) for r in results]),
        ("scikit-learn single-row predict (n_jobs=1)", [_fmt_ns(r["sk_single_ns"]) for r in results]),
        ("scikit-learn batch predict (n_jobs=1), per row", [_fmt_ns(r["sk_batch_ns"]) for r in results]),
        ("speed-up vs sklearn single-row", [f"{r['sk_single_ns'] / r['ours_ns']:.0f}×" for r in results]),
        ("speed-up vs sklearn batch", [f"{r['sk_batch_ns'] / r['ours_ns']:.1f}×" for r in results]),
    ]
    em = []
    for r in results:
        e = r["emlearn"]
        em.append(f"{_fmt_ns(e['ns_per_pred'])} (convert {e['convert_s']:.0f} s, compile {e['compile_s']:.1f} s; "
                  f"emlearn/ours time {e['ns_per_pred'] / r['ours_ns']:.2f})" if e["status"] == "ok" else e["status"])
    rows.append(("emlearn 0.23 inline C, per prediction", em))
    lines = ["| | " + " | ".join(hdr) + " |", "|---|" + "---|" * len(hdr)]
    lines += [f"| {k} | " + " | ".join(v) + " |" for k, v in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--emlearn-timeout", type=float, default=120.0)
    p.add_argument("--out", type=Path, default=Path("results/bench_tooling.md"))
    args = p.parse_args(argv)
    X, _, models = build_models()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["FORESTGEN_CACHE"] = str(Path(tmp) / "cache")  # measure a fresh cffi build
        results = [bench_model(n, f, s, X, args.emlearn_timeout, Path(tmp)) for n, (f, s) in models.items()]
    md = "# Tooling benchmark (host, `python benchmarks/bench_tooling.py`)\n\n" + to_markdown(results)
    md += f"\n{X.shape[0]} real rows (study4), 2-core machine; times are best of 3 except single-row (1 pass of {N_SINGLE}).\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
