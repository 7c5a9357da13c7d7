"""``forestgen bench``: what each update policy costs on the MCU, per update iteration.

For each policy and each update iteration k, on the real data (leave-one-subject-out base, the
subject's other cycles as the adaptation stream, one held-out cycle), it records accuracy (float
and fixed point), trees, nodes, and from the real Cortex-M4 image flash, RAM, instructions and
estimated µs per sample, plus host ns per sample of the same C. Identical models (iteration 0, or
a policy that did not update) are measured once (cached by model hash).
"""

from __future__ import annotations

import copy
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..codegen.export import DEFAULT_RAM_TABLE_KIB, export
from ..codegen.harness import build_harness
from ..core.errors import DataError
from ..core.metrics import r2_score
from ..core.progress import Progress
from ..data.features import Dataset
from ..fixed.fit_q import IntegerFitter
from ..fixed.fixedpoint import quantize
from ..forest.hybrid import HybridForestRegressor
from ..forest.policies import Consolidate, consolidation, policy_from_spec
from ..target.autowalk import WalkBudget, measure_candidates, pick
from ..target.image import MemoryConfig
from ..target.measure import measure
from .baselines import BASELINES, baseline_predictions, make_stride
from .peers import side_by_side
from .protocol import make_base
from .report import pyplot, save_figure

#: Policies of the bench (issue: ζ ∈ {1.0, 0.99, 0.95}, a flash budget, drop-oldest, weighted).
BENCH_POLICIES: dict[str, str] = {
    "always (ζ=1.0)": "threshold:1.0",
    "ζ=0.99": "threshold:0.99",
    "ζ=0.95": "threshold:0.95",
    "flash budget 160 KiB": "threshold:1.0,node-budget:40000",
    "drop-oldest K=1": "threshold:1.0,drop-oldest:1",
    "weighted 20×5": "threshold:1.0,weighted:20x5",
    "consolidate K=3 (≤ 256 rows)": "threshold:1.0,consolidate:3r256",
    "consolidate K=3, device fitter": "threshold:1.0,consolidate:3",
}

#: Policies whose updates the device's integer fitter makes (fg_fit.h, 256 rows a fit) with the on-device
#: setting: midpoint thresholds, 2 features per node (docs/fit-q.md, PersonaliseConfig's defaults).
DEVICE_FITTER_POLICIES = ("consolidate K=3, device fitter",)
DEVICE_FITTER, DEVICE_MAX_FEATURES = IntegerFitter("mid"), 2

#: Flash of each baseline's tables on the device (bytes; a template is 200 int16 samples, the band
#: template one per band as fg_normative.h stores it, the impedance law 3 boundaries and 4 × 3
#: coefficients as int32). Computed from the sizes, not measured.
BASELINE_BYTES = {"oracle template": 400, "causal template": 400, "band template": 800, "individual template": 400,
                  "individual oracle": 400, "impedance law": 60}


@dataclass(frozen=True)
class Budget:
    """What the prosthesis can afford: loop rate, share of a tick for the model, model flash."""

    loop_hz: float = 1000.0
    tick_share: float = 0.20
    flash_bytes: int = 256 * 1024
    ram_kib: int = DEFAULT_RAM_TABLE_KIB  # RAM for tables (the --place ram:KIB default)

    @property
    def latency_us(self) -> float:
        return 1e6 / self.loop_hz * self.tick_share


@dataclass(frozen=True)
class BenchConfig:
    subjects: tuple[str, ...] = ("2014001",)
    policies: Mapping[str, str] = field(default_factory=lambda: dict(BENCH_POLICIES))
    n_estimators: int = 100
    max_depth: int = 6
    update_n_estimators: int = 100
    update_max_depth: int = 10
    rows_emulated: int = 24  # M4 calls per measurement (emulation is ~ms per call)
    unrolled: bool = True  # also measure the unrolled walk (faster, more flash)
    preorder: bool = True  # also measure the table walk over pre-order words (the walk before the pair layout)
    auto: bool = True  # also let `--walk auto` pick walk and table placement (RAM) per model within the budget
    heap: bool = True  # also measure the table walk with complete-enough trees in the heap layout (fewer bytes)
    peers: bool = True  # emlearn side by side on the first subject's base and final hybrid
    baselines: bool = True  # the baselines' R² on each subject's held-out cycle (no M4 cost: tables)
    device_fitter: tuple[str, ...] = DEVICE_FITTER_POLICIES  # policies updated by the device's integer fitter
    peer_timeout_s: float = 180.0
    budget: Budget = Budget()
    random_state: int = 0


def _host_ns_per_row(harness, Xq: np.ndarray, min_time: float = 0.05) -> float:
    """Median over 5 repeats of the C batch loop, each long enough to time reliably."""
    reps = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(reps):
            harness.predict_batch(Xq)
        if time.perf_counter() - t0 > min_time:
            break
        reps *= 4
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(reps):
            harness.predict_batch(Xq)
        times.append((time.perf_counter() - t0) / (reps * Xq.shape[0]))
    return float(np.median(times) * 1e9)


class _Measurer:
    """Export + host harness + M4 image of a model, cached by model hash."""

    def __init__(self, workdir: Path, config: BenchConfig) -> None:
        self.workdir = workdir
        self.config = config
        self.cache: dict[str, dict] = {}

    def __call__(self, model: HybridForestRegressor, X_eval: np.ndarray, y_eval: np.ndarray, X_range: np.ndarray) -> dict:
        fp = quantize(model, X_train=X_range)
        key = fp.model_hash
        if key not in self.cache:
            out = self.workdir / key[:16]
            export(model, out, name="model", X_train=X_range)
            harness = build_harness(out, "model")
            Xq = fp.quantize_inputs(X_eval)
            c_out = harness.predict_batch(Xq)
            mismatches = int(np.count_nonzero(c_out != fp.predict_q(Xq)))
            rows = Xq[np.linspace(0, Xq.shape[0] - 1, min(self.config.rows_emulated, Xq.shape[0])).astype(int)]
            m = measure(out, "model", fp, rows, build_dir=out / "m4")
            self.cache[key] = dict(
                model_hash=key,
                mismatches=mismatches,
                r2_fixed=float(r2_score(y_eval, fp.dequantize(c_out))),
                flash_bytes=m.flash_bytes,
                ram_bytes=m.ram_bytes,
                model_bytes=m.model_bytes,
                bytes_per_node=m.bytes_per_node,
                m4_instructions_mean=m.instructions_mean,
                m4_instructions_worst=m.instructions_worst,
                m4_us_typical=m.us(m.cycles_typical),
                m4_us_flash=m.us(m.cycles_flash_typical),
                m4_cycles_per_visited_node=m.cycles_per_visited_node,
                m4_instructions_per_cmp=m.instructions_per_comparison,
                m4_cycles_per_cmp=m.cycles_per_comparison,
                host_ns=_host_ns_per_row(harness, Xq),
            )
            if self.config.preorder:  # the previous default on the same rows, same run
                p = measure(out, "model", fp, rows, variant="preorder", build_dir=out / "m4p")
                self.cache[key].update(
                    preorder_instructions_mean=p.instructions_mean,
                    preorder_us_typical=p.us(p.cycles_typical),
                    preorder_us_flash=p.us(p.cycles_flash_typical),
                    preorder_cycles_per_cmp=p.cycles_per_comparison,
                )
            if self.config.heap:  # the heap layout beside the default, same rows, same run
                q = m if "heap" not in fp.with_layout("heap").layouts else measure(
                    out, "model", fp, rows, variant="heap", build_dir=out / "m4heap")
                self.cache[key].update(
                    heap_model_bytes=q.model_bytes, heap_bytes_per_node=q.bytes_per_node,
                    heap_instructions_mean=q.instructions_mean, heap_us_typical=q.us(q.cycles_typical),
                    heap_us_flash=q.us(q.cycles_flash_typical),
                )
            if self.config.unrolled:
                # the faster walk costs flash: measured on a 2 MiB part so that large models still link
                u = measure(out, "model", fp, rows, variant="unrolled", build_dir=out / "m4u",
                            memory=MemoryConfig(flash_size=2 * 1024 * 1024))
                self.cache[key].update(
                    unrolled_model_bytes=u.model_bytes,
                    unrolled_instructions_mean=u.instructions_mean,
                    unrolled_us_typical=u.us(u.cycles_typical),
                    unrolled_us_flash=u.us(u.cycles_flash_typical),
                    unrolled_cycles_per_visited_node=u.cycles_per_visited_node,
                )
            if self.config.auto:
                known = {"table": m, **({"unrolled": u} if self.config.unrolled else {})}
                self.cache[key].update(_auto_pick(fp, rows, self.config.budget, out / "auto", known))
        return self.cache[key]


def _auto_pick(fp, rows: np.ndarray, budget: Budget, workdir: Path, known: dict) -> dict:
    """Every candidate of ``forestgen export --walk auto`` (walk × table placement, ``forestgen.target.autowalk``)
    built and emulated for this model (``known``: the walks with flash tables the bench measured
    already): its model flash and µs with and without flash wait states."""
    cands = measure_candidates(fp, "model", rows, ram_kib=budget.ram_kib, flash_budget=budget.flash_bytes,
                               workdir=workdir, measured=known)
    keep = ("walk", "place", "layout", "layouts", "model_bytes", "us_zero_wait", "us_flash", "ram_table_bytes", "skipped")
    return dict(auto_candidates=[{k: c[k] for k in keep if k in c} for c in cands])


def auto_choice(row: dict, budget: Budget):
    """What ``--walk auto`` picks for a measured bench row within ``budget`` (a ``WalkChoice``)."""
    return pick(row["auto_candidates"], WalkBudget(budget.flash_bytes, budget.latency_us, budget.ram_kib))


def run_bench(data: Dataset, config: BenchConfig = BenchConfig(), progress: bool = True, workdir: Path | None = None) -> dict:
    """Policies × update iterations × cost, for each configured test subject."""
    rows: list[dict] = []
    peers: list[dict] = []
    baselines: list[dict] = []
    tmp = tempfile.TemporaryDirectory(prefix="forestgen-bench-") if workdir is None else None
    measurer = _Measurer(Path(tmp.name if tmp else workdir), config)
    steps = len(config.subjects) * len(config.policies) * 4
    try:
        with Progress(steps, "bench", enabled=progress) as bar:
            for subject in config.subjects:
                train = data.groups != subject
                if not np.any(~train):
                    raise DataError(f"unknown subject {subject!r}")
                base = make_base(config, data.X[train], data.y[train], n_jobs=2)
                ids = sorted({int(c) for c, g in zip(data.cycle_id, data.groups) if g == subject})
                held, stream = ids[0], ids[1:]
                Xh, yh = data.cycle(held)
                X_range = np.vstack([data.X[train], data.X[~train]])  # the device's sensor range
                peer_models = {f"base ({base.n_trees_} trees)": base}
                for name, spec in config.policies.items():
                    model = copy.deepcopy(base)
                    model.policy = policy_from_spec(spec)
                    if name in config.device_fitter:
                        model.fitter, model.max_features = DEVICE_FITTER, DEVICE_MAX_FEATURES
                    for k in range(len(stream) + 1):
                        report = model.adapt(*data.cycle(stream[k - 1])) if k else None
                        cost = measurer(model, Xh, yh, X_range)
                        rows.append(dict(
                            subject=subject, policy=name, spec=spec, iteration=k,
                            updated=bool(report.updated) if report else False,
                            r2=float(r2_score(yh, model.predict(Xh))),
                            n_trees=int(model.n_trees_), n_nodes=int(model.n_nodes_), **cost,
                        ))
                        bar.step(note=f"{subject} {name} k={k}")
                    if len(peer_models) == 1 and all(seg.weight == 1 for seg in model.segments_) and model.n_trees_ > base.n_trees_:
                        peer_models[f"hybrid, {name}, k={len(stream)} ({model.n_trees_} trees)"] = model
                if config.peers and subject == config.subjects[0]:
                    peers = _peer_rows(peer_models, Xh, X_range, config, measurer.workdir / "peers", progress)
                if config.baselines:
                    baselines += _baseline_rows(data, subject, held)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return dict(config=_config_dict(config), rows=rows, fits=fits_budget(rows, config.budget, config), peers=peers,
                baselines=baselines)


def _baseline_rows(data: Dataset, subject: str, held: int) -> list[dict]:
    """Each baseline's R² on the bench's held-out cycle (fitted on the other subjects) and its table bytes."""
    strides = [make_stride(c, data.config) for c in data.cycles]
    own = [s for s in strides if s.cycle.subject == subject]
    test = strides[held]
    preds = baseline_predictions([test, *[s for s in own if s is not test]], [s for s in strides if s.cycle.subject != subject])
    return [dict(subject=subject, baseline=name, r2=None if preds[name][0] is None else float(r2_score(test.torque, preds[name][0])),
                 table_bytes=BASELINE_BYTES[name]) for name in BASELINES]


def _peer_rows(models: dict, X_eval: np.ndarray, X_range: np.ndarray, config: BenchConfig, workdir: Path, progress: bool) -> list[dict]:
    """emlearn vs ours on the same models and rows (conversion in a subprocess with a timeout)."""
    out = []
    with Progress(len(models), "emlearn", enabled=progress) as bar:
        for label, model in models.items():
            fp = quantize(model, X_train=X_range)
            Xq = fp.quantize_inputs(X_eval)
            rows = Xq[np.linspace(0, Xq.shape[0] - 1, min(config.rows_emulated, Xq.shape[0])).astype(int)]
            res = side_by_side(model, fp, rows, timeout_s=config.peer_timeout_s, workdir=workdir / fp.model_hash[:12])
            out.append(dict(model=label, n_trees=fp.n_trees, n_nodes=fp.n_nodes, **res))
            bar.step(note=label)
    return out


def peers_markdown(peers: Sequence[dict]) -> list[str]:
    """One row per model: ours, emlearn, and emlearn/ours ratios (or 'did not finish')."""
    lines = [
        "| model | ours: model B / M4 instr / host ns | emlearn: model B / M4 instr / host ns | emlearn ÷ ours: flash, M4 instr, host ns | emlearn rows ≠ ours |",
        "|---|---|---|---|---|",
    ]
    for p in peers:
        o, e, r = p["ours"], p["peer"], p["ratios"]
        ours = f"{o['model_bytes']} / {o['instructions_mean']:.0f} / {o['host_ns_per_row']:.0f}"
        if r is None:
            lines.append(f"| {p['model']} | {ours} | conversion did not finish in {e['timeout_s']:.0f} s | — | — |")
            continue
        lines.append(
            f"| {p['model']} | {ours} | {e['model_bytes']} / {e['instructions_mean']:.0f} / {e['host_ns_per_row']:.0f} "
            f"(converted in {e['convert_seconds']:.0f} s) | {r['model_bytes_ratio']:.2f}×, {r['instructions_mean_ratio']:.2f}×, "
            f"{r['host_ns_per_row_ratio']:.2f}× | {e['n_differ']} of {e['rows']} |"
        )
    return lines


def _config_dict(config: BenchConfig) -> dict:
    d = asdict(config)
    d["policies"] = dict(config.policies)
    d["budget"]["latency_us"] = config.budget.latency_us
    return d


def fits_budget(rows: Sequence[dict], budget: Budget, config: BenchConfig | None = None) -> dict[str, dict]:
    """Per policy: worst flash and M4 µs (with flash wait states) over iterations per walk, final
    R², whether it fits the budget with the table walk (pair layout, the default), the pre-order
    table walk (before) and the unrolled walk, and why not (``why``: the first iteration over budget);
    for a consolidating policy also ``bound_bytes``, the most its model can take at any iteration (the
    base's bytes + the largest possible consolidated segment at 4 B/node, :meth:`Consolidate.max_nodes`)."""
    out: dict[str, dict] = {}
    for r in rows:
        bound = _consolidation_bound(r, config) if r["iteration"] == 0 and config is not None else None
        if bound is not None:
            out.setdefault(r["policy"], dict(max_model_bytes=0, max_us_flash=0.0, _final=[]))
            out[r["policy"]]["bound_bytes"] = max(out[r["policy"]].get("bound_bytes", 0), bound)
    last_k = max((r["iteration"] for r in rows), default=0)
    for r in rows:
        p = out.setdefault(r["policy"], dict(max_model_bytes=0, max_us_flash=0.0, _final=[]))
        p["max_model_bytes"] = max(p["max_model_bytes"], r["model_bytes"])
        p["max_us_flash"] = max(p["max_us_flash"], r["m4_us_flash"])
        p["max_us_zero_wait"] = max(p.get("max_us_zero_wait", 0.0), r["m4_us_typical"])
        if "preorder_us_flash" in r:
            p["max_preorder_us_flash"] = max(p.get("max_preorder_us_flash", 0.0), r["preorder_us_flash"])
        over = [w for w, bad in ((f"flash {r['model_bytes'] / 1024:.0f} KiB > {budget.flash_bytes / 1024:.0f} KiB",
                                  r["model_bytes"] > budget.flash_bytes),
                                 (f"{r['m4_us_flash']:.0f} µs with flash wait states > {budget.latency_us:.0f} µs "
                                  f"({r['m4_us_typical']:.0f} µs zero-wait)", r["m4_us_flash"] > budget.latency_us)) if bad]
        if over and "why" not in p:
            p["why"] = f"k={r['iteration']}: " + "; ".join(over)
        if "unrolled_model_bytes" in r:
            p["max_unrolled_bytes"] = max(p.get("max_unrolled_bytes", 0), r["unrolled_model_bytes"])
            p["max_unrolled_us_flash"] = max(p.get("max_unrolled_us_flash", 0.0), r["unrolled_us_flash"])
        if "auto_candidates" in r:
            choice = auto_choice(r, budget)
            p["max_auto_us_flash"] = max(p.get("max_auto_us_flash", 0.0), _auto_us(choice))
            p.setdefault("auto_picks", []).append(_auto_label(choice) if choice.walk else "none")
            if not choice.walk and "why_auto" not in p:
                p["why_auto"] = f"k={r['iteration']}: " + _auto_why(choice.candidates, budget)
        if r["iteration"] == last_k:
            p["_final"].append(r["r2"])
    for p in out.values():
        p["final_r2"] = float(np.mean(p.pop("_final") or [np.nan]))
        p["fits"] = p["max_model_bytes"] <= budget.flash_bytes and p["max_us_flash"] <= budget.latency_us
        p.setdefault("why", "")
        if "max_preorder_us_flash" in p:
            p["fits_preorder"] = p["max_model_bytes"] <= budget.flash_bytes and p["max_preorder_us_flash"] <= budget.latency_us
        if "max_unrolled_bytes" in p:
            p["fits_unrolled"] = p["max_unrolled_bytes"] <= budget.flash_bytes and p["max_unrolled_us_flash"] <= budget.latency_us
        if "auto_picks" in p:
            p["fits_auto"] = "none" not in p["auto_picks"]
            p.setdefault("why_auto", "")
    return out


def _consolidation_bound(base_row: dict, config: BenchConfig) -> int | None:
    """The worst-case model bytes of a consolidating policy (None for the others), from its base row."""
    cons = consolidation(policy_from_spec(base_row["spec"]))
    if cons is None:
        return None
    shape = policy_from_spec(base_row["spec"]).segment_shape(config.update_n_estimators, config.update_max_depth)
    rows = cons.row_cap(DEVICE_FITTER.max_rows if base_row["policy"] in config.device_fitter else None)
    if rows is None:
        return None  # the float fitter without a row cap: no bound below the pooled strides' rows
    return int(base_row["model_bytes"] + 4 * (Consolidate.max_nodes(shape.n_trees, shape.max_depth, rows) + shape.n_trees))


def _picked(choice) -> list[dict]:
    """The measured candidate ``choice`` picked (empty when nothing fits)."""
    return [c for c in choice.candidates if c.get("us_flash") is not None and
            (c["walk"], c["place"], c.get("layout", "auto")) == (choice.walk, choice.place, choice.layout)]


def _auto_label(choice) -> str:
    """walk/place of a pick, with its node layouts when the pick is not the model's own layout."""
    got = _picked(choice)
    extra = f" ({got[0]['layouts']})" if got and got[0].get("layout", "auto") != "auto" else ""
    return f"{choice.walk}/{choice.place}{extra}"


def _auto_us(choice) -> float:
    """µs with flash wait states of the pick, or of the fastest measured candidate when nothing fits."""
    measured = [c for c in choice.candidates if c.get("us_flash") is not None]
    return float((_picked(choice) or sorted(measured, key=lambda c: c["us_flash"]))[0]["us_flash"])


def _auto_why(candidates: Sequence[dict], budget: Budget) -> str:
    """Why no walk/layout/placement fits one model: each measured candidate's flash and µs against the budget."""
    parts = []
    for c in candidates:
        if c["us_flash"] is None:
            continue
        kib, us = c["model_bytes"] / 1024, c["us_flash"]
        flags = [f"{kib:.0f} KiB > {budget.flash_bytes / 1024:.0f}" if c["model_bytes"] > budget.flash_bytes else f"{kib:.0f} KiB ok",
                 f"{us:.0f} µs > {budget.latency_us:.0f}" if us > budget.latency_us else f"{us:.0f} µs ok"]
        lay = f" ({c['layouts']})" if c["walk"] == "table" and c.get("layouts") else ""
        parts.append(f"{c['walk']}/{c['place']}{lay} " + ", ".join(flags))
    skipped = [f"{c['walk']}/{c['place']} skipped ({c['verdict'].removeprefix('skipped: ')})"
               for c in candidates if c["us_flash"] is None]
    return "nothing fits (µs with flash wait states; RAM tables keep their flash copy): " + "; ".join(parts + skipped)


def bench_markdown(result: dict) -> str:
    b = result["config"]["budget"]
    unrolled = any("unrolled_model_bytes" in r for r in result["rows"])
    preorder = any("preorder_us_flash" in r for r in result["rows"])
    auto = any("auto_candidates" in r for r in result["rows"])
    budget = Budget(**{k: v for k, v in b.items() if k != "latency_us"})
    head = ("| subject | policy | k | upd | R² float | R² fixed | trees | nodes | model KiB | B/node | flash KiB | RAM B "
            "| M4 instr mean/worst | instr / cycles per cmp | µs 0-wait | µs flash | host ns | mism. |")
    heap = any("heap_us_flash" in r for r in result["rows"])
    if heap:
        head += " heap layout: B/node, instr, µs 0-wait / flash |"
    if preorder:
        head += " pre-order walk (before): instr, µs 0-wait / flash |"
    if unrolled:
        head += " unrolled KiB | unrolled µs 0-wait / flash |"
    if auto:
        head += " walk auto: pick, µs flash |"
    lines = [
        "# Update policies on the Cortex-M4 (real data)",
        "",
        f"Budget: {b['loop_hz']:.0f} Hz loop, ≤ {100 * b['tick_share']:.0f} % of a tick for the model "
        f"({b['latency_us']:.0f} µs), ≤ {b['flash_bytes'] / 1024:.0f} KiB of model flash. "
        "µs at 168 MHz from emulated instruction counts and the cycle model of docs/target.md "
        "(zero-wait / with 5 flash wait states behind the ART cache). Table walk (fg_runtime.h, the default): "
        "pair layout (4 B/node, docs/architecture.md); 'cmp' = an internal node visited; heap layout: the table "
        "walk with complete-enough trees in the heap layout (≈ 3 B/node, `forestgen export --layout heap`); "
        "pre-order walk: the table walk before the pair layout, same model and rows; unrolled: if/else code (`forestgen export --walk "
        "unrolled`). 'mism.' = C vs Python fixed-point mismatches.",
        "",
        head,
        "|" + "---|" * (head.count("|") - 1),
    ]
    for r in result["rows"]:
        line = (
            f"| {r['subject']} | {r['policy']} | {r['iteration']} | {'y' if r['updated'] else '-'} | {r['r2']:.3f} | {r['r2_fixed']:.3f} | "
            f"{r['n_trees']} | {r['n_nodes']} | {r['model_bytes'] / 1024:.1f} | {r['bytes_per_node']:.2f} | {r['flash_bytes'] / 1024:.1f} | "
            f"{r['ram_bytes']} | {r['m4_instructions_mean']:.0f}/{r['m4_instructions_worst']} | "
            f"{r.get('m4_instructions_per_cmp', float('nan')):.2f} / {r.get('m4_cycles_per_cmp', float('nan')):.2f} | "
            f"{r['m4_us_typical']:.0f} | {r['m4_us_flash']:.0f} | {r['host_ns']:.0f} | {r['mismatches']} |"
        )
        if heap:
            line += (f" {r['heap_bytes_per_node']:.2f}, {r['heap_instructions_mean']:.0f}, {r['heap_us_typical']:.0f} / "
                     f"{r['heap_us_flash']:.0f} |")
        if preorder:
            line += f" {r['preorder_instructions_mean']:.0f}, {r['preorder_us_typical']:.0f} / {r['preorder_us_flash']:.0f} |"
        if unrolled:
            line += f" {r['unrolled_model_bytes'] / 1024:.1f} | {r['unrolled_us_typical']:.0f} / {r['unrolled_us_flash']:.0f} |"
        if auto:
            choice = auto_choice(r, budget)
            line += (f" {_auto_label(choice)}, {_auto_us(choice):.0f} |" if choice.walk else
                     f" nothing fits (fastest {_auto_us(choice):.0f}) |")
        lines.append(line)
    head = "| policy | final R² | max model KiB | worst-case KiB (bound) | max µs (flash) | fits (table walk) | why not |"
    if preorder:
        head += " max µs pre-order (before) | fits (before) |"
    if unrolled:
        head += " max unrolled KiB | max unrolled µs | fits (unrolled) |"
    if auto:
        head += " fits (walk auto, placement per iteration) | auto picks k=0.. | max µs (auto) | why not (auto) |"
    lines += ["", "## Which policies fit the budget", "", head, "|" + "---|" * (head.count("|") - 1)]
    for name, p in result["fits"].items():
        bound = f"{p['bound_bytes'] / 1024:.1f}" if "bound_bytes" in p else "—"
        line = (f"| {name} | {p['final_r2']:.3f} | {p['max_model_bytes'] / 1024:.1f} | {bound} | {p['max_us_flash']:.0f} | "
                f"{'yes' if p['fits'] else 'no'} | {p.get('why') or '—'} |")
        if preorder:
            line += f" {p['max_preorder_us_flash']:.0f} | {'yes' if p['fits_preorder'] else 'no'} |"
        if unrolled:
            line += f" {p['max_unrolled_bytes'] / 1024:.1f} | {p['max_unrolled_us_flash']:.0f} | {'yes' if p['fits_unrolled'] else 'no'} |"
        if auto:
            line += (f" {'yes' if p['fits_auto'] else 'no'} | {', '.join(p['auto_picks'])} | {p['max_auto_us_flash']:.0f} | "
                     f"{p['why_auto'] or '—'} |")
        lines.append(line)
    lines += ["", "Consolidating policies refit one segment on the last K updates' strides (`consolidate:K`, "
              "docs/protocol.md): the bound is the base's bytes plus the largest segment the shape and the rows "
              "allow (per tree min(2^(depth+1) − 1, 2·rows − 1) nodes, 4 B each, and a root word); "
              "'device fitter' = the integer fitter of fg_fit.h (256 rows a fit, midpoint thresholds, 2 features per node)."]
    if result.get("baselines"):
        lines += ["", "## Baselines on the same held-out cycles (fitted on the other subjects; docs/protocol.md)", "",
                  "| subject | baseline | R² | tables on the device, B (computed) |", "|---|---|---|---|"]
        for b in result["baselines"]:
            r2 = "—" if b["r2"] is None else f"{b['r2']:.3f}"
            lines.append(f"| {b['subject']} | {b['baseline']} | {r2} | {b['table_bytes']} |")
        lines += ["", "A template is read at the phase (a table lookup and one interpolation), the impedance law is two "
                  "multiply-adds per tick: their M4 time is not emulated here; the oracle rows need the true heel "
                  "strike and speed, which no device has."]
    peers = result.get("peers")
    if peers:
        lines += ["", "## Side by side with emlearn (same trees, same int16 inputs, same M4 image)", ""]
        lines += peers_markdown(peers)
    return "\n".join(lines) + "\n"


def bench_plots(result: dict, out_dir: Path) -> list[Path]:
    """R², µs and flash vs k per policy, and the R²-vs-flash Pareto front."""
    plt = pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    by_policy: dict[str, list[dict]] = {}
    for r in result["rows"]:
        by_policy.setdefault(r["policy"], []).append(r)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for name, rs in by_policy.items():
        ks = sorted({r["iteration"] for r in rs})
        mean = lambda key: [np.mean([r[key] for r in rs if r["iteration"] == k]) for k in ks]  # noqa: E731
        axes[0].plot(ks, mean("r2"), marker="o", label=name)
        axes[1].plot(ks, mean("m4_us_flash"), marker="o", label=name)
        axes[2].plot(ks, [v / 1024 for v in mean("model_bytes")], marker="o", label=name)
    b = result["config"]["budget"]
    axes[1].axhline(b["latency_us"], color="r", ls="--", lw=1, label="latency budget")
    axes[2].axhline(b["flash_bytes"] / 1024, color="r", ls="--", lw=1, label="flash budget")
    for ax, t in zip(axes, ("R² on held-out cycle", "M4 µs per sample @168 MHz (flash WS)", "model flash (KiB)")):
        ax.set_title(t)
        ax.set_xlabel("update iteration k")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    p1 = save_figure(fig, out_dir / "policies_per_update.png")

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    pts = np.array([(r["model_bytes"] / 1024, r["r2"]) for r in result["rows"]])
    for name, rs in by_policy.items():
        ax.scatter([r["model_bytes"] / 1024 for r in rs], [r["r2"] for r in rs], label=name, s=25)
    order = np.argsort(pts[:, 0])
    front, best = [], -np.inf
    for i in order:
        if pts[i, 1] > best:
            best = pts[i, 1]
            front.append(pts[i])
    front = np.array(front)
    ax.step(front[:, 0], front[:, 1], where="post", color="k", lw=1, label="Pareto front")
    ax.set_xlabel("model flash (KiB)")
    ax.set_ylabel("R² on held-out cycle")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    p2 = save_figure(fig, out_dir / "pareto_r2_flash.png")
    return [p1, p2]
