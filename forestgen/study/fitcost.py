"""What one on-device update costs, and what it is worth (docs/fit-q.md, "Measured").

* :func:`measure_m4`: ``fg_fit_segment()`` in the Cortex-M4 emulator (``firmware_sim/mains/fg_fit_bench.c``):
  instructions, cycles, ms at 168 MHz, static work RAM, stack (``-fstack-usage``), code bytes; the
  node words it writes must equal :func:`forestgen.fixed.fit_q.fit_segment_q` (else VerificationError).
* :func:`host_times`: the same update on the host: the C (cffi, -O2), the Python reference,
  forestgen's float fitter and ``RandomForestRegressor.fit``.
* :func:`protocol_accuracy`: the held-out design of the protocol (leave one subject out, always
  update) with the float fitter at all features (the reference) and, per ``max_features`` value, the
  float fitter at that per-node subset and the integer fitter with each threshold rule: R² per iteration.

``forestgen fitbench`` runs all three and writes the table.
"""

from __future__ import annotations

import bisect
import copy
import re
import struct
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from ..codegen.fit_harness import build_fit_harness
from ..core.errors import VerificationError
from ..core.paths import mains_dir, runtime_dir
from ..core.progress import Progress
from ..core.timing import median_ms
from ..fixed.fit_q import THRESHOLD_RULES, IntegerFitter, base_fixed_point, fit_segment_q
from ..forest.fastfit import fit_forest
from ..target import Emulator, MemoryConfig, build_image, estimate_cycles
from ..target.cycles import cycles_per_block
from .evaluation import paired_subject_bootstrap
from .protocol import ProtocolConfig, _run_stream, _subject_cycle_ids, make_base, rotations

BENCH_SOURCE = "fg_fit_bench.c"
PARAMS = 10  # FG_FIT_JOB_WORDS of templates/runtime/fg_fit_job.h (uint32 words before X)
SCAN_NAMES = {"thumb2": "Thumb-2 (fg__fit_scan_t2, fg__fit_split_t2, fg__fit_terms_t2, fg__fit_gather_t2)", "c": "portable C (-DFG_FIT_PORTABLE)"}
REFERENCE = "float (fastfit)"


def accuracy_fitters(max_features: Sequence[int] = (0,), thresholds: Sequence[str] = ("lower", "mid")
                     ) -> dict[str, tuple[Any, int | None]]:
    """Name -> (HybridForestRegressor fitter, max_features of the updates; None = all features): the
    float reference at all features (once), then per ``max_features`` value (0 = all) the float fitter
    at that subset (not again at 0) and the integer fitter with each threshold rule."""
    for rule in thresholds:
        if rule not in THRESHOLD_RULES:
            raise ValueError(f"threshold must be one of {sorted(THRESHOLD_RULES)}, got {rule!r}")
    out: dict[str, tuple[Any, int | None]] = {REFERENCE: ("fast", None)}
    for mf in dict.fromkeys(max_features):
        tag = f", max_features={mf}" if mf else ""
        if mf:
            out[f"float (fastfit){tag}"] = ("fast", mf)
        for rule in dict.fromkeys(thresholds):
            out[f"integer, {rule} threshold{tag}"] = (IntegerFitter(rule), mf or None)
    return out


@lru_cache(maxsize=4)
def fit_bench(n_rows: int = 256, n_features: int = 4, n_trees: int = 100, nodes: int = 40000,
              portable: bool = False, in_ram: bool = False) -> Any:
    """Build (once per size) the M4 fitter image; returns (image, emulator). ``portable`` builds the
    C scan and partition (-DFG_FIT_PORTABLE) instead of fg_fit.h's Thumb-2 ones; ``in_ram`` the STM32F4
    placement of the firmware (-DFG_FIT_IN_RAM: the fitter's code in SRAM, its work buffers, the input
    and the stack in a 64 KB CCM; the segment in SRAM)."""
    build = Path(tempfile.mkdtemp(prefix="fg_fitcost_"))
    input_bytes = 4 * PARAMS + 2 * n_rows * (n_features + 1)
    input_bytes = -(-input_bytes // 4) * 4
    defines = {"FG_FIT_BENCH_INPUT_BYTES": str(input_bytes), "FG_FIT_BENCH_NODES": str(nodes),
               "FG_FIT_BENCH_TREES": str(n_trees), "FG_FIT_MAX_ROWS": f"{n_rows}u", "FG_FIT_MAX_FEATURES": f"{n_features}u"}
    if portable:
        defines["FG_FIT_PORTABLE"] = ""
    memory = MemoryConfig(ram_size=-(-(4 * nodes + 65536) // 4096) * 4096)
    if in_ram:
        defines["FG_FIT_IN_RAM"] = ""
        memory = MemoryConfig(ram_size=memory.ram_size, ccm_origin=0x10000000, ccm_size=64 << 10, stack_in_ccm=True)
    image = build_image([mains_dir() / BENCH_SOURCE], build, include_dirs=[runtime_dir()], defines=defines,
                        memory=memory, name="fg_fit_bench" + ("_ram" if in_ram else ""),
                        extra_cflags=["-O2", "-mgeneral-regs-only", "-fno-tree-loop-distribute-patterns"])
    return image, Emulator(image, "fg_fit_bench_run", timeout_s=600.0, collect_sram_accesses=in_ram)




def measure_m4(Xq: np.ndarray, yq: np.ndarray, n_trees: int = 100, max_depth: int = 10, seed: int = 1,
               threshold: str = "lower", min_samples_split: int = 2, min_samples_leaf: int = 1,
               portable: bool = False, max_features: int = 0, build_features: int | None = None,
               in_ram: bool = False, with_sram: bool = False) -> dict[str, Any]:
    """Emulated cost of one ``fg_fit_segment()`` call on the Cortex-M4 (checked against Python);
    ``portable``: the build with fg_fit.h's C loops instead of its Thumb-2 ones; ``build_features``: the
    image's FG_FIT_MAX_FEATURES (default: the cycle's feature count; larger: a build fitting fewer);
    ``in_ram``: the fitter in SRAM and its data in the CCM (:func:`fit_bench`); ``with_sram``: also that
    build's 5-wait-state figure (``cycles_5ws_sram``, ``ms_5ws_sram``: the firmware's placement on STM32F4)."""
    X, y = np.asarray(Xq, np.int16), np.asarray(yq, np.int16)
    n, nf = X.shape
    if build_features is not None and not nf <= build_features <= 16:
        raise ValueError(f"build_features must be in {nf}..16 for {nf} features, got {build_features}")
    image, emu = fit_bench(n_features=build_features or nf, n_trees=max(n_trees, 100), portable=portable,
                           in_ram=in_ram)
    params = struct.pack("<10I", n, nf, n_trees, max_depth, min_samples_split, min_samples_leaf, seed,
                         THRESHOLD_RULES[threshold], 0, max_features)
    data = params + X.astype("<i2").tobytes() + y.astype("<i2").tobytes()
    n_in = emu._input.size // 2  # noqa: SLF001 - the image's input buffer size
    emu.paint_stack()
    status, stats = emu.call(np.frombuffer(data.ljust(2 * n_in, b"\0"), dtype="<i2"))
    stack = emu.stack_used()
    want = fit_segment_q(X, y, n_trees, max_depth, seed, threshold=threshold, min_samples_split=min_samples_split,
                         min_samples_leaf=min_samples_leaf, max_features=max_features)
    got = _read_words(emu, image, "fg_fit_bench_nodes", want.n_nodes)
    roots = _read_words(emu, image, "fg_fit_bench_roots", n_trees)
    if status != 0 or not (np.array_equal(got, want.nodes) and np.array_equal(roots, want.roots)):
        raise VerificationError(f"emulated fg_fit_segment (status {status}) differs from fit_segment_q")
    if stats.mix.get("fpu"):
        raise VerificationError(f"fg_fit_segment executed {stats.mix['fpu']} FPU instructions (integer only)")
    soft = soft_float_symbols(image.symbols)
    if soft:
        raise VerificationError(f"the fitter image links soft-float helpers {', '.join(soft)} (integer only)")
    est = estimate_cycles(emu, stats, flash_reads=[])  # work buffers and segment in RAM
    syms = image.symbols
    profile = function_cycles(image, cycles_per_block(emu, stats))
    work = sum(s.size for name, s in syms.items() if name.startswith("wk."))
    code = sum(syms[s].size for s in image.object_symbols.get(Path(BENCH_SOURCE).stem, ())
               if s in syms and syms[s].kind.lower() == "t")
    out = {"n_rows": n, "n_features": nf, "n_trees": n_trees, "max_depth": max_depth, "max_features": max_features,
            "threshold": threshold, "n_nodes": want.n_nodes,
            "instructions": stats.instructions, "cycles": est.typical, "cycles_5ws": est.typical_flash,
            "ms": est.us(est.typical) / 1e3, "ms_5ws": est.us(est.typical_flash) / 1e3,
            "work_bytes": work, "stack_bytes": stack, "code_bytes": code,
            "scan": "c" if portable or "fg__fit_scan_t2" not in syms else "thumb2",
            "segment_bytes": 4 * (want.n_nodes + n_trees), "mix": dict(stats.mix), "profile": profile}
    if with_sram and not in_ram:
        sram = measure_m4(X, y, n_trees, max_depth, seed, threshold, min_samples_split, min_samples_leaf, portable,
                          max_features, build_features, in_ram=True)
        out.update(cycles_5ws_sram=sram["cycles_5ws"], ms_5ws_sram=sram["ms_5ws"])
    return out


def function_cycles(image: Any, per_block: dict) -> dict[str, float]:
    """Typical zero-wait cycles per function of the image (from :func:`cycles_per_block`), most first;
    the inlined helpers count in the function they were inlined into."""
    funcs = sorted((s.address & ~1, s.size, name) for name, s in image.symbols.items()
                   if s.kind.lower() == "t" and s.size > 0)
    starts = [f[0] for f in funcs]
    out: dict[str, float] = {}
    for (start, _size), cycles in per_block.items():
        i = bisect.bisect_right(starts, start) - 1
        name = funcs[i][2] if i >= 0 and start < funcs[i][0] + funcs[i][1] else "?"
        out[name] = out.get(name, 0.0) + float(cycles[1])
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


_SOFT_FLOAT = re.compile(r"^__aeabi_(?:[fd]\w+|u?[il]2[fd])$|^__(?:add|sub|mul|div)[sd]f3$|^__(?:neg|abs)[sd]f2$"
                         r"|^__(?:eq|ne|lt|le|gt|ge|unord|cmp)[sd]f2$|^__float(?:un)?[sdt]i[sd]f$|^__fix(?:uns)?[sd]f[sdt]i$"
                         r"|^__extendsfdf2$|^__truncdfsf2$")


def soft_float_symbols(names: Iterable[str]) -> list[str]:
    """The names among ``names`` that are compiler soft-float helpers (AEABI ``__aeabi_f*``/``d*`` and
    libgcc's ``__addsf3``, ``__floatsidf``, ``__fixdfsi``, ...): an image calling them does float
    arithmetic without an FPU instruction."""
    return sorted(n for n in names if _SOFT_FLOAT.match(n))


def _read_words(emu: Any, image: Any, symbol: str, count: int) -> np.ndarray:
    raw = emu.read(image.symbol(symbol).address, 4 * count)  # the output
    return np.frombuffer(bytes(raw), dtype="<u4").astype(np.uint32)


def host_times(X: np.ndarray, y: np.ndarray, Xq: np.ndarray, yq: np.ndarray, n_trees: int = 100,
               max_depth: int = 10, repeats: int = 5, max_features: Sequence[int] = ()) -> dict[str, float]:
    """Median host ms of one update: C fitter (cffi), Python reference, float fitter, scikit-learn
    (and the C fitter at each non-zero ``max_features``)."""
    from sklearn.ensemble import RandomForestRegressor

    c = build_fit_harness()
    sub = {f"fg_fit_segment (C, host -O2), max_features={mf}":
           median_ms(lambda mf=mf: c.fit(Xq, yq, n_trees, max_depth, 1, max_features=mf), repeats)
           for mf in dict.fromkeys(max_features) if mf}
    return {
        "fg_fit_segment (C, host -O2)": median_ms(lambda: c.fit(Xq, yq, n_trees, max_depth, 1), repeats), **sub,
        "fit_segment_q (Python reference)": median_ms(lambda: fit_segment_q(Xq, yq, n_trees, max_depth, 1), repeats),
        "fastfit.fit_forest (float)": median_ms(lambda: fit_forest(X, y, n_trees, max_depth, 1), repeats),
        "RandomForestRegressor.fit": median_ms(
            lambda: RandomForestRegressor(n_trees, max_depth=max_depth, n_jobs=1, random_state=0).fit(X, y), repeats),
    }


def protocol_accuracy(data: Any, subjects: Sequence[str] | None = None, config: Any = None,
                      progress: bool = True, max_features: Sequence[int] = (0,),
                      thresholds: Sequence[str] = ("lower", "mid"), seeds: Sequence[int] = (0,),
                      n_boot: int = 2000) -> dict[str, Any]:
    """Held-out design (every held-out cycle × every rotation of the other cycles, always update):
    R² after each update with each fitter of :func:`accuracy_fitters` (each fitted once per stream and
    fitting seed); per fitter and iteration the median/mean over streams, the difference of medians
    and the paired median difference to the float fitter at all features (and to the float fitter at
    the same ``max_features``), with a paired subject bootstrap CI (:func:`forestgen.study.evaluation.paired_subject_bootstrap`).

    ``seeds``: fitting seeds of the updates (the root seed of both the float and the integer fitter,
    ``HybridForestRegressor.seed_``, offset by each; the base is the same): seed 0 is the protocol's own.
    ``fitters`` pools every seed's streams; ``per_seed`` has each seed's differences and worst, and
    ``across_seeds`` the mean and range of the worst."""
    config = config or ProtocolConfig()
    subjects = list(subjects) if subjects else sorted(np.unique(data.groups).tolist())
    seeds = list(dict.fromkeys(int(s) for s in seeds))
    if not seeds:
        raise ValueError("seeds: need at least one fitting seed")
    fitters = accuracy_fitters(max_features, thresholds)
    scores: dict[str, list[list[float]]] = {name: [] for name in fitters}
    tags: list[tuple[str, int]] = []  # (subject, seed) of each row
    streams = {s: [(held, order) for ids in [_subject_cycle_ids(data, s)] for held in ids
                   for order in rotations([c for c in ids if c != held])] for s in subjects}
    total = sum(map(len, streams.values())) * len(seeds)
    with Progress(total, f"fitter accuracy, {len(fitters)} fitters × {len(seeds)} seeds", enabled=progress) as bar:
        for subject in subjects:
            train = data.groups != subject
            base = make_base(config, data.X[train], data.y[train])
            for held, order in streams[subject]:
                Xh, yh = data.cycle(held)
                stream = [data.cycle(c) for c in order]
                for seed in seeds:
                    for name, (fitter, mf) in fitters.items():
                        model = copy.deepcopy(base)
                        model.fitter = fitter
                        model.seed_ = base.seed_ + seed  # the update streams: default_rng([seed_, seq])
                        if mf is not None:
                            model.max_features = mf
                        ev = _run_stream(model, "threshold:1.0", stream, [("held", Xh, yh, None)],
                                         dict(subject=subject, design="held-out", policy=name, sequence=0))
                        scores[name].append([e.r2 for e in ev])
                    tags.append((subject, seed))
                    bar.step(note=f"{subject} seed {seed}")
    arrays = {name: np.array(rows) for name, rows in scores.items()}
    groups = np.array([t[0] for t in tags])
    seed_of = np.array([t[1] for t in tags])
    same = {mf: name for name, (fitter, mf) in fitters.items() if fitter == "fast"}

    def versus(a: np.ndarray, ref: np.ndarray) -> dict[str, list[float]]:
        return {"median_minus": (np.median(a, axis=0) - np.median(ref, axis=0)).tolist(),
                "paired_median_diff": np.median(a - ref, axis=0).tolist()}

    def worst(diff: Sequence[float]) -> float:
        return float(min(diff[1:], default=0.0))

    out: dict[str, Any] = {"subjects": subjects, "n_streams": int(np.count_nonzero(seed_of == seeds[0])),
                           "reference": REFERENCE, "seeds": seeds, "n_boot": n_boot, "fitters": {},
                           "per_seed": {}, "across_seeds": {}}
    for name, a in arrays.items():
        fitter, mf = fitters[name]
        ref = versus(a, arrays[REFERENCE])
        boot = paired_subject_bootstrap(a, arrays[REFERENCE], groups, n_boot)
        row = {"fitter": str(fitter), "max_features": mf or 0, "r2_median": np.median(a, axis=0).tolist(),
               "r2_mean": a.mean(axis=0).tolist(), "median_minus_float": ref["median_minus"],
               "paired_median_diff": ref["paired_median_diff"], "ci_median_minus_float": boot["ci"],
               "worst": worst(ref["median_minus"]), "worst_ci": boot["worst_ci"]}
        if mf and fitter != "fast":
            row["vs_float_same_max_features"] = versus(a, arrays[same[mf]])
        out["fitters"][name] = row
        per = {}
        for seed in seeds:
            m = seed_of == seed
            d = versus(a[m], arrays[REFERENCE][m])["median_minus"]
            per[str(seed)] = {"r2_median": np.median(a[m], axis=0).tolist(), "median_minus_float": d, "worst": worst(d)}
        out["per_seed"][name] = per
        ws = [p["worst"] for p in per.values()]
        out["across_seeds"][name] = {"worst_mean": float(np.mean(ws)), "worst_min": min(ws), "worst_max": max(ws)}
    return out


def quantized_cycles(data: Any, subject: str) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """The subject's cycles in the Q formats of the protocol's base trained on the other subjects
    (what the device of that subject fits): (cycle key, X, y, Xq, yq) each."""
    train = data.groups != subject
    fp = base_fixed_point(make_base(ProtocolConfig(), data.X[train], data.y[train]))
    out = []
    for cid in np.unique(data.cycle_id[data.groups == subject]):
        X, y = data.cycle(int(cid))
        yq = np.clip(np.rint(y * 2.0**fp.leaf_frac_bits), -32768, 32767).astype(np.int16)
        out.append((data.cycles[int(cid)].key, X, y, fp.quantize_inputs(X), yq))
    return out


def m4_over_cycles(data: Any, subjects: Sequence[str], n_trees: int = 100, max_depth: int = 10,
                   max_features: Sequence[int] = (0,), threshold: str = "lower", progress: bool = True) -> dict[str, Any]:
    """The M4 cost of one update on every cycle of ``subjects`` (each checked word for word against
    fit_segment_q), per max_features: the distribution and the worst cycle."""
    mfs = list(dict.fromkeys(max_features))
    rows: list[dict[str, Any]] = []
    with Progress(len(subjects), "M4 fit per cycle", enabled=progress) as bar:
        for subject in subjects:
            for key, _, _, Xq, yq in quantized_cycles(data, subject):
                for mf in mfs:
                    m = measure_m4(Xq, yq, n_trees, max_depth, threshold=threshold, max_features=mf)
                    rows.append({"cycle": key, "max_features": mf, "n_nodes": m["n_nodes"], "ms": m["ms"],
                                 "ms_5ws": m["ms_5ws"], "instructions": m["instructions"]})
            bar.step(note=subject)
    summary = {}
    for mf in mfs:
        mine = [r for r in rows if r["max_features"] == mf]
        ms = np.array([r["ms"] for r in mine])
        worst = mine[int(np.argmax(ms))]
        summary[str(mf)] = {"n_cycles": len(mine), "ms_min": float(ms.min()), "ms_median": float(np.median(ms)),
                            "ms_max": float(ms.max()), "ms_5ws_max": float(max(r["ms_5ws"] for r in mine)),
                            "over_100ms": int(np.count_nonzero(ms > 100.0)), "worst_cycle": worst["cycle"],
                            "worst_nodes": worst["n_nodes"]}
    return {"n_trees": n_trees, "max_depth": max_depth, "threshold": threshold, "rows": rows, "summary": summary}


def cycles_markdown(over: dict[str, Any]) -> list[str]:
    """The per-cycle distribution table of m4_over_cycles."""
    lines = [f"Cortex-M4 (emulated), one update of {over['n_trees']} trees, depth ≤ {over['max_depth']}, "
             f"{over['threshold']} threshold, on every cycle (each checked word for word against fit_segment_q):", "",
             "| max_features | cycles | ms at 168 MHz, 0 WS: min / median / max | > 100 ms | max at 5 WS | worst cycle (node words) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for mf, s in over["summary"].items():
        lines.append(f"| {'all' if mf == '0' else mf} | {s['n_cycles']} | {s['ms_min']:.1f} / {s['ms_median']:.1f} / "
                     f"**{s['ms_max']:.1f}** | {s['over_100ms']} | {s['ms_5ws_max']:.1f} | {s['worst_cycle']} ({s['worst_nodes']}) |")
    return lines + [""]


def markdown(m4: dict | list[dict] | None, host: dict | None, acc: dict | None, command: str) -> str:
    """The tables of docs/fit-q.md (``m4``: one measurement, or several side by side, e.g. max_features all and 2)."""
    lines = [f"Reproduce: `{command}`", ""]
    runs = [m4] if isinstance(m4, dict) else list(m4 or [])
    if runs:
        def row(label: str, cell) -> str:
            return f"| {label} | " + " | ".join(cell(m) for m in runs) + " |"

        m = runs[0]
        head = " | ".join(f"max_features = {r['max_features'] or 'all'}" for r in runs) if len(runs) > 1 else "value"
        lines += [f"| Cortex-M4 (emulated), one update | {head} |", "| --- |" + " --- |" * len(runs),
                  row("shape", lambda r: f"{r['n_trees']} trees, depth ≤ {r['max_depth']}, {r['n_rows']} rows × {r['n_features']} features"
                                         + (f", {r['threshold']} threshold" if 'threshold' in r else "")),
                  row("node words written", lambda r: f"{r['n_nodes']} ({r['segment_bytes']} B segment with roots)"),
                  row("instructions", lambda r: f"{r['instructions']:,}"),
                  row("cycles (0 wait states)", lambda r: f"{r['cycles']:,.0f} → **{r['ms']:.1f} ms** at 168 MHz"),
                  row("cycles (5 flash WS, ART cache model)", lambda r: f"{r['cycles_5ws']:,.0f} → {r['ms_5ws']:.1f} ms"),
                  *([row("cycles (5 flash WS, the fitter in SRAM, its buffers in CCM: -DFG_FIT_IN_RAM)",
                         lambda r: f"{r['cycles_5ws_sram']:,.0f} → **{r['ms_5ws_sram']:.1f} ms**")]
                    if all("ms_5ws_sram" in r for r in runs) else []),
                  row(f"work buffers (static, FG_FIT_MAX_ROWS=256, FG_FIT_MAX_FEATURES={m['n_features']})", lambda r: f"{r['work_bytes']} B"),
                  row("stack high-water mark of the call (painted stack)", lambda r: f"{r['stack_bytes']} B"),
                  row("code (arm-none-eabi-gcc -O2 -mgeneral-regs-only)", lambda r: f"{r['code_bytes']} B"),
                  row("split scan and partition", lambda r: SCAN_NAMES[r.get('scan', 'thumb2')]), ""]
        names = list(m.get("profile", {}))[:8]  # where the cycles go (fg_fit_segment: the C node loop)
        if names:
            lines += [f"| cycles per function (0 wait states, millions) | {head} |", "| --- |" + " --- |" * len(runs)]
            lines += [row(f"`{name}`", lambda r, n=name: f"{r['profile'].get(n, 0.0) / 1e6:.2f}") for name in names] + [""]
    if host:
        lines += ["| host, one update (median) | ms |", "| --- | --- |"]
        lines += [f"| {k} | {v:.1f} |" for k, v in host.items()] + [""]
    if acc:
        lines += accuracy_markdown(acc)
    return "\n".join(lines)


BAR = 0.005  # the integer fitter must stay within 0.005 median R² of the float fitter


def bar_verdict(lo: float, hi: float) -> str:
    """Where a CI of a difference of medians lies against the bar −BAR."""
    return "above the bar" if lo >= -BAR else ("below the bar" if hi < -BAR else "contains the bar")


def accuracy_markdown(acc: dict) -> list[str]:
    """The accuracy tables: every fitter against the float fitter at all features (k = 0 is the base,
    the same for all) with the subject-bootstrap CI, the worst difference of medians over k ≥ 1 against
    the bar, per fitting seed when there are several, and each integer fitter with a feature subset
    against the float fitter at the same subset."""
    fitters = acc["fitters"]
    k = len(next(iter(fitters.values()))["r2_median"])
    head = " | ".join(f"k={i}" for i in range(k))
    seeds = acc.get("seeds", [0])
    pooled = f", {len(seeds)} fitting seeds pooled ({len(seeds) * acc['n_streams']} stream fits per fitter)" if len(seeds) > 1 else ""
    lines = [f"Held-out design, {len(acc['subjects'])} subjects, {acc['n_streams']} streams{pooled}, always update: "
             "median R² after k updates (difference of medians to the float fitter at all features, median of "
             f"paired differences; 95 % CI of the difference of medians, paired bootstrap over subjects, "
             f"{acc.get('n_boot', 0)} resamples); last column: the lowest difference of medians over k ≥ 1 "
             f"(bar: ≥ −{BAR}) and its CI", "",
             f"| fitter | {head} | worst |", "| --- |" + " --- |" * (k + 1)]
    for name, f in fitters.items():
        cis = f.get("ci_median_minus_float", [None] * k)
        cells = " | ".join(f"{m:.4f} ({dm:+.4f}, {d:+.4f}" + (f"; {ci[0]:+.4f} … {ci[1]:+.4f})" if ci and i else ")")
                           for i, (m, dm, d, ci) in enumerate(zip(f["r2_median"], f["median_minus_float"],
                                                                  f["paired_median_diff"], cis)))
        worst = min(f["median_minus_float"][1:], default=0.0)
        ref = name == acc.get("reference", REFERENCE)
        mark = "" if ref else (" ok" if worst >= -BAR else " **below**")
        wci = "" if ref or "worst_ci" not in f else f" [{f['worst_ci'][0]:+.4f} … {f['worst_ci'][1]:+.4f}]"
        lines.append(f"| {name} | {cells} | {worst:+.4f}{wci}{mark} |")
    if len(seeds) > 1:
        lines += ["", f"Per fitting seed (the update fitters' root seed + s; the same base): the worst difference of "
                  f"medians over k ≥ 1; across seeds the mean and range; pooled: all seeds' streams, CI by the "
                  f"subject bootstrap (where it lies against −{BAR}):", "",
                  f"| fitter | {' | '.join(f'seed {s}' for s in seeds)} | mean | range | pooled [95 % CI] |",
                  "| --- |" + " --- |" * (len(seeds) + 3)]
        for name, f in fitters.items():
            if name == acc.get("reference", REFERENCE):
                continue
            per, over = acc["per_seed"][name], acc["across_seeds"][name]
            lo, hi = f["worst_ci"]
            lines.append(f"| {name} | " + " | ".join(f"{per[str(s)]['worst']:+.4f}" for s in seeds)
                         + f" | {over['worst_mean']:+.4f} | {over['worst_min']:+.4f} … {over['worst_max']:+.4f} | "
                         f"{f['worst']:+.4f} [{lo:+.4f} … {hi:+.4f}] {bar_verdict(lo, hi)} |")
    same = [(name, f["vs_float_same_max_features"]) for name, f in fitters.items() if "vs_float_same_max_features" in f]
    if same:
        lines += ["", "The integer fitters against the float fitter at the same max_features "
                  "(difference of medians, median of paired differences):", "",
                  f"| fitter | {' | '.join(f'k={i}' for i in range(1, k))} |", "| --- |" + " --- |" * (k - 1)]
        for name, v in same:
            cells = " | ".join(f"{dm:+.4f}, {d:+.4f}" for dm, d in zip(v["median_minus"][1:], v["paired_median_diff"][1:]))
            lines.append(f"| {name} | {cells} |")
    return lines + [""]
