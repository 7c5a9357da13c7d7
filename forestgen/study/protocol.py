"""The study's evaluation protocol (Dey et al.), adapted honestly to the bundled data.

The bundled Schreiber & Moissenet subset has 4 cycles per subject (2 speeds × left/right), not
the study's 8, so the protocol is (see docs/protocol.md for the deviations):

* **Leave-one-subject-out base models**: one base forest per test subject, trained on the others.
* **Held-out adaptation** (primary): for each test subject, each of its cycles is held out in
  turn; the other three are the adaptation stream, presented in every rotation of their order
  (3 rotations). After each iteration k = 0 (base), 1, 2, 3 the model is scored on the held-out
  cycle, so every iteration is scored on the same data and iterations can be paired.
* **Cross-speed transfer**: adapt on the two cycles of one speed (both rotations), score on the two
  cycles of the other speed.
* **Amputee variant**: the stream's targets are the *normative* torque (median of the other
  subjects' cycles within ±0.1 m/s), the inputs the subject's own kinematics; scored against the
  subject's measured torque and against the normative target.
* **Comparators**: the base model, and a pure individual forest fit on the stream cycles only.
* **Side by side** (docs/protocol.md, "Primary analysis"): on every cycle of the test subject, the
  baselines of :mod:`forestgen.study.baselines` (fitted on the training subjects) and the base forests
  of ``compare_feature_sets``, beside the protocol's own base and hybrids; the pre-specified primary
  family of contrasts with subject-bootstrap CIs and Holm over that family only.

Each evaluation records R², RMSE, the peak plantar-flexion torque error and its timing, the positive
work error, the update decisions, trees, nodes, fit and predict times. Every other test of the
summary is exploratory: its CI beside the raw p, no correction, identical models tested once.
"""

from __future__ import annotations

import copy
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Mapping, Sequence

import numpy as np
from joblib import Parallel, delayed
from sklearn.ensemble import RandomForestRegressor
from sklearn.metrics import mean_squared_error

from ..core.errors import DataError
from ..core.metrics import r2_score
from ..core.parallel import in_one_worker, scheduler_context
from ..core.progress import Progress
from ..data.features import Dataset, build_dataset
from ..data.normative import normative_torque, speed_band, window_for
from ..forest.hybrid import HybridForestRegressor
from ..forest.policies import policy_from_spec
from .baselines import BASELINES, Stride, baseline_predictions, make_stride
from .evaluation import holm, paired_contrast, per_subject, stride_metrics, subject_bootstrap_ci

#: The policies the main job compares, by name -> policy spec (see forestgen.forest.policies).
DEFAULT_POLICIES: dict[str, str] = {
    "always (ζ=1.0)": "threshold:1.0",
    "ζ=0.99": "threshold:0.99",
    "ζ=0.95": "threshold:0.95",
    "weighted 20×5": "threshold:1.0,weighted:20x5",
    "drop-oldest K=1": "threshold:1.0,drop-oldest:1",
    "drop-redundant K=1": "threshold:1.0,drop-redundant:1",
    "node budget 40k": "threshold:1.0,node-budget:40000",
    "consolidate K=3 (≤ 256 rows)": "threshold:1.0,consolidate:3r256",
}

#: The designs, in report order (docs/protocol.md).
DESIGNS = ("held-out", "remaining", "same-speed", "cross-speed", "normative")

#: The study's headline figures (Dey et al.), for the side-by-side table.
STUDY_FIGURES = {
    "base_r2": 0.86,
    "after_updates_r2": 0.98,
    "zeta_0.95_r2_cost_pct": 0.7,
}


@dataclass(frozen=True)
class ProtocolConfig:
    """What to run: base hyper-parameters, update shape, policies, subjects."""

    n_estimators: int = 100
    max_depth: int = 6
    update_n_estimators: int = 100
    update_max_depth: int = 10
    policies: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_POLICIES))
    subjects: tuple[str, ...] | None = None  # test subjects (None: all)
    normative: bool = True  # also run the amputee (normative-target) variant
    cross_speed: bool = True
    remaining: bool = True  # the study's literal design (scores on a shrinking set of cycles)
    baselines: bool = True  # the side-by-side block: baselines and the compare_feature_sets' forests
    compare_feature_sets: tuple[str, ...] = ("thigh4_phase", "thigh4")  # base forests beside the protocol's own
    n_boot: int = 2000  # subject-bootstrap resamples of every CI
    n_jobs: int = 2
    random_state: int = 0


@dataclass
class Evaluation:
    """One score of one model state on one evaluation cycle."""

    subject: str
    design: str  # 'held-out' | 'cross-speed' | 'normative'
    policy: str
    sequence: int
    iteration: int  # 0 = base
    eval_cycle: str
    r2: float
    rmse: float
    updated: bool
    n_trees: int
    n_nodes: int
    fit_time_s: float
    predict_time_s: float
    r2_vs_normative: float | None = None
    direction: str | None = None  # cross-speed: 'C4→C5' (adapt on C4, score on C5)
    r2_speed_aware: float | None = None  # predict with the base + the segments of the cycle's speed band
    peak_error: float | None = None  # N·m/kg, predicted − measured peak plantar-flexion torque
    peak_timing_error_pct: float | None = None  # % of the stride, predicted − measured
    positive_work_error: float | None = None  # J/kg, predicted − measured positive ankle work


def make_base(config, X: np.ndarray, y: np.ndarray, policy: str | None = None, n_jobs: int = 1) -> HybridForestRegressor:
    """The base forest of a protocol/bench configuration (any object with the four shape fields)."""
    return HybridForestRegressor(
        n_estimators=config.n_estimators,
        max_depth=config.max_depth,
        update_n_estimators=config.update_n_estimators,
        update_max_depth=config.update_max_depth,
        policy=None if policy is None else policy_from_spec(policy),
        n_jobs=n_jobs,
        random_state=config.random_state,
    ).fit(X, y)


def _score(y: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    return float(r2_score(y, p)), float(np.sqrt(mean_squared_error(y, p)))


#: The per-stride scores of the summaries: name -> how a stride's value enters (absolute errors).
STRIDE_SCORES = {"r2": None, "rmse": None, "peak_error": abs, "peak_timing_error_pct": abs, "positive_work_error": abs}


def stride_scores(stride: Stride | None, y: np.ndarray, p: np.ndarray) -> dict[str, float]:
    """R², RMSE and (with the cycle's ``stride``) the peak, timing and positive-work errors of ``p``."""
    if stride is None:
        r2, rmse = _score(y, p)
        return {"r2": r2, "rmse": rmse}
    m = stride_metrics(y, p, stride.ankle, stride.dt_s)
    return {k: m[k] for k in STRIDE_SCORES}


def _timed_predict(model, X: np.ndarray) -> tuple[np.ndarray, float]:
    t0 = time.perf_counter()
    p = model.predict(X)
    return p, time.perf_counter() - t0


def rotations(items: Sequence[int]) -> list[list[int]]:
    """Every rotation of a sequence, as the study presents a subject's cycles."""
    items = list(items)
    return [items[i:] + items[:i] for i in range(len(items))]


def _subject_cycle_ids(data: Dataset, subject: str) -> list[int]:
    ids = sorted({int(c) for c, g in zip(data.cycle_id, data.groups) if g == subject})
    if not ids:
        raise DataError(f"subject {subject!r} has no cycles in the data set")
    return ids


def _cycle_label(data: Dataset, cid: int) -> str:
    c = data.cycles[cid]
    return f"{c.condition}/{c.side}"


def _normative_target(data: Dataset, cid: int, train_subjects: set[str]) -> tuple[np.ndarray, np.ndarray]:
    cyc = data.cycles[cid]
    ref = [c for c in data.cycles if c.subject in train_subjects]
    with warnings.catch_warnings():
        # fast walkers (> 2 m/s) have no able-bodied neighbour within ±0.1 m/s; the widened
        # window is part of the method (docs/protocol.md), so it is not repeated per call here
        warnings.simplefilter("ignore", UserWarning)
        target = normative_torque(ref, cyc.speed_m_s, n_samples=data.config.n_samples)
    X, _ = data.cycle(cid)
    return X, np.asarray(target.torque, dtype=np.float64)


def _run_stream(
    base: HybridForestRegressor,
    policy_spec: str,
    stream: Sequence[tuple[np.ndarray, np.ndarray]],
    evals: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]],
    meta: dict,
    remaining: bool = False,
) -> list[Evaluation]:
    """Adapt a copy of ``base`` cycle by cycle, scoring every state on every evaluation cycle
    (``remaining``: ``evals`` follow the presentation order and state k is scored on ``evals[k:]``,
    the cycles not yet shown, as the study does)."""
    model = copy.deepcopy(base)
    model.policy = policy_from_spec(policy_spec)
    out: list[Evaluation] = []
    report = None
    for k in range(len(stream) + 1):
        if k > 0:
            report = model.adapt(*stream[k - 1])
        for item in evals[k:] if remaining else evals:
            label, X, y, y_norm, band, stride = (*item, None, None)[:6]
            p, dt = _timed_predict(model, X)
            scores = stride_scores(stride, y, p)
            r2_band = _score(y, model.predict(X, band=band))[0] if band is not None else None
            out.append(
                Evaluation(
                    **meta,
                    iteration=k,
                    eval_cycle=label,
                    **scores,
                    updated=bool(report.updated) if report is not None else False,
                    n_trees=int(model.n_trees_),
                    n_nodes=int(model.n_nodes_),
                    fit_time_s=float(report.fit_time_s) if report is not None and report.updated else 0.0,
                    predict_time_s=dt,
                    r2_vs_normative=None if y_norm is None else _score(y_norm, p)[0],
                    r2_speed_aware=r2_band,
                )
            )
    return out


def evaluate_subject(data: Dataset, subject: str, config: ProtocolConfig) -> dict:
    """Run every design and policy for one test subject; returns evaluations and comparators."""
    train_mask = data.groups != subject
    train_subjects = set(np.unique(data.groups[train_mask]))
    if len(train_subjects) < 2:
        raise DataError("the protocol needs at least 2 training subjects besides the test subject")
    t0 = time.perf_counter()
    base = make_base(config, data.X[train_mask], data.y[train_mask])
    base_fit_s = time.perf_counter() - t0
    ids = _subject_cycle_ids(data, subject)
    cyc = {cid: data.cycle(cid) for cid in ids}
    band = {cid: speed_band(data.cycles[cid].duration_s) for cid in ids}  # from the stride time
    strides = {cid: make_stride(data.cycles[cid], data.config) for cid in ids}
    primary = primary_policy(config.policies)
    evals: list[Evaluation] = []
    individual: list[dict] = []
    seq = 0
    for held in ids:
        stream_ids = [c for c in ids if c != held]
        Xh, yh = cyc[held]
        for order in rotations(stream_ids):
            stream = [(*cyc[c], band[c]) for c in order]
            ev = [(_cycle_label(data, held), Xh, yh, None, band[held], strides[held])]
            for name, spec in config.policies.items():
                evals += _run_stream(base, spec, stream, ev, dict(subject=subject, design="held-out", policy=name, sequence=seq))
            seq += 1
        # pure individual model on the three stream cycles (order does not matter)
        ind = RandomForestRegressor(
            n_estimators=config.update_n_estimators, max_depth=config.update_max_depth, random_state=config.random_state, n_jobs=1
        ).fit(np.vstack([cyc[c][0] for c in stream_ids]), np.concatenate([cyc[c][1] for c in stream_ids]))
        individual.append(dict(subject=subject, eval_cycle=_cycle_label(data, held),
                               **stride_scores(strides[held], yh, ind.predict(Xh))))
        if config.normative:
            norm_stream = [_normative_target(data, c, train_subjects) for c in stream_ids]
            y_norm_h = _normative_target(data, held, train_subjects)[1]
            ev = [(_cycle_label(data, held), Xh, yh, y_norm_h, None, strides[held])]
            evals += _run_stream(base, config.policies[primary], norm_stream, ev, dict(subject=subject, design="normative", policy="normative targets", sequence=seq))
            seq += 1
    by_speed: dict[str, list[int]] = {}
    for cid in ids:
        by_speed.setdefault(data.cycles[cid].condition, []).append(cid)
    # the study's own design: every rotation of all cycles, state k scored on the cycles not yet shown
    if config.remaining:
        for order in rotations(ids):
            ev = [(_cycle_label(data, c), *cyc[c], None, None, strides[c]) for c in order]
            stream = [cyc[c] for c in order[:-1]]
            for name, spec in config.policies.items():
                evals += _run_stream(base, spec, stream, ev, dict(subject=subject, design="remaining", policy=name, sequence=seq),
                                     remaining=True)
            seq += 1
    # same speed (closest to the study: adapt on one stride, score on another at the same speed)
    for cond, same in sorted(by_speed.items()):
        for cid in same:
            others = [c for c in same if c != cid]
            if not others:
                continue
            ev = [(_cycle_label(data, c), *cyc[c], None, None, strides[c]) for c in others]
            for name, spec in config.policies.items():
                evals += _run_stream(base, spec, [cyc[cid]], ev, dict(subject=subject, design="same-speed", policy=name, sequence=seq))
            seq += 1
    if config.cross_speed:
        for cond, adapt_ids in sorted(by_speed.items()):
            others = [c for c in ids if data.cycles[c].condition != cond]
            if not others:
                continue
            ev = [(_cycle_label(data, c), *cyc[c], None, band[c], strides[c]) for c in others]
            direction = f"{cond}→{'+'.join(sorted({data.cycles[c].condition for c in others}))}"
            for order in rotations(adapt_ids):
                stream = [(*cyc[c], band[c]) for c in order]
                for name, spec in config.policies.items():
                    evals += _run_stream(base, spec, stream, ev, dict(subject=subject, design="cross-speed", policy=name,
                                                                      sequence=seq, direction=direction))
                seq += 1
    side = _side_by_side(data, subject, ids, base, config) if config.baselines else []
    return dict(subject=subject, base_fit_s=base_fit_s, evaluations=[asdict(e) for e in evals], individual=individual,
                side_by_side=side)


def primary_policy(policies: Mapping[str, str]) -> str:
    """The policy of the primary analysis: the one that always updates (spec ``threshold:1.0``), else the first."""
    return next((name for name, spec in policies.items() if spec.replace(" ", "") == "threshold:1.0"), next(iter(policies)))


def _side_by_side(data: Dataset, subject: str, ids: Sequence[int], base: HybridForestRegressor,
                  config: ProtocolConfig) -> list[dict]:
    """Per cycle of ``subject``: the scores of every baseline (fitted on the other subjects), of the
    protocol's base and of a base forest per ``config.compare_feature_sets`` (the same shape and seed)."""
    train = data.groups != subject
    all_strides = [make_stride(c, data.config) for c in data.cycles]
    test = [all_strides[cid] for cid in ids]
    rows: list[dict] = []

    def add(model: str, preds: Sequence[np.ndarray | None]) -> None:
        for cid, st, p in zip(ids, test, preds):
            if p is not None:
                rows.append(dict(subject=subject, eval_cycle=_cycle_label(data, cid), model=model,
                                 **stride_scores(st, st.torque, p)))

    for name, preds in baseline_predictions(test, [s for s in all_strides if s.cycle.subject != subject]).items():
        add(name, preds)
    add(forest_name(data.config.feature_set), [base.predict(data.cycle(cid)[0]) for cid in ids])
    for fs in config.compare_feature_sets:
        if fs == data.config.feature_set:
            continue
        other = build_dataset(data.cycles, replace(data.config, feature_set=fs))
        model = make_base(config, other.X[train], other.y[train])
        add(forest_name(fs), [model.predict(other.cycle(cid)[0]) for cid in ids])
    return rows


def forest_name(feature_set: str) -> str:
    """The side-by-side name of the base forest on ``feature_set``."""
    return f"forest {feature_set}"


def widened_windows(data: Dataset, subjects: Sequence[str], window_m_s: float = 0.1) -> dict:
    """The normative windows of the test subjects' cycles, with the protocol's references (the other
    subjects): how many cycles there are and which of them needed a window wider than ±window_m_s."""
    known = set(np.unique(data.groups).tolist())
    widened, n = [], 0
    for subject in subjects:
        ref = [c for c in data.cycles if c.subject in known - {subject}]
        for c in (c for c in data.cycles if c.subject == subject):
            n += 1
            window, n_ref = window_for(ref, c.speed_m_s, window_m_s)
            if window != window_m_s:
                widened.append(dict(cycle=c.key, speed_m_s=float(c.speed_m_s), window_m_s=window, n_reference=n_ref))
    return dict(window_m_s=window_m_s, n_cycles=n, widened=widened)


def run_protocol(data: Dataset, config: ProtocolConfig = ProtocolConfig(), progress: bool = True,
                 scheduler: Any = None) -> dict:
    """Run the protocol for every test subject, one joblib job each: on ``config.n_jobs`` local processes,
    or on a dask.distributed ``scheduler`` (:func:`forestgen.core.parallel.scheduler_context`: ``local:N``,
    an address or a Client; the same results, every subject is seeded on its own)."""
    subjects = list(config.subjects) if config.subjects else sorted(np.unique(data.groups).tolist())
    known = set(np.unique(data.groups).tolist())
    unknown = [s for s in subjects if s not in known]
    if unknown:
        raise DataError(f"unknown subject(s) {unknown}; known: {sorted(known)}")
    if len(known) < 3:
        raise DataError("the protocol needs at least 3 subjects (1 test + 2 training)")
    t0 = time.perf_counter()
    results = []
    with scheduler_context(scheduler) as cluster_jobs, Progress(len(subjects), "protocol", enabled=progress) as bar:
        n_jobs = cluster_jobs or config.n_jobs
        if n_jobs != 1 and len(subjects) > 1:
            gen = Parallel(n_jobs=n_jobs, return_as="generator_unordered")(
                delayed(in_one_worker(evaluate_subject))(data, s, config) for s in subjects
            )
            for res in gen:
                results.append(res)
                bar.step(note=res["subject"])
        else:
            for s in subjects:
                results.append(evaluate_subject(data, s, config))
                bar.step(note=s)
    results.sort(key=lambda r: r["subject"])
    evaluations = [e for r in results for e in r["evaluations"]]
    individual = [i for r in results for i in r["individual"]]
    side = [row for r in results for row in r["side_by_side"]]
    return dict(
        config=dict(asdict(config), policies=dict(config.policies), feature_set=data.config.feature_set,
                    causal=bool(data.config.causal)),
        subjects=subjects,
        elapsed_s=time.perf_counter() - t0,
        executor="local" if scheduler is None else "dask" if not isinstance(scheduler, str) else f"dask {scheduler}",
        base_fit_s=[r["base_fit_s"] for r in results],
        evaluations=evaluations,
        individual=individual,
        side_by_side=side,
        summary=summarize(evaluations, individual, side, primary_policy(config.policies), data.config.feature_set,
                          config.n_boot),
        normative_windows=widened_windows(data, subjects) if config.normative else None,
    )


def design_key(e: dict) -> str:
    """The summary's design name: cross-speed evaluations are split by direction."""
    return e["design"] if not e.get("direction") else f"{e['design']} {e['direction']}"


#: Designs whose scored cycles change with k: described, never tested across iterations.
UNPAIRED_DESIGNS = ("remaining",)


def _subject_values(rows: Sequence[dict], key: str = "r2") -> dict[str, float]:
    """Per subject, the median over its rows (strides, orders) of a score (absolute for errors)."""
    return per_subject(rows, key, transform=STRIDE_SCORES.get(key) or (lambda v: v))


class _Tests:
    """The exploratory tests of a summary: a paired contrast with its CI, made once per pair of models
    (a pair whose per-subject values are identical to one already tested refers to it)."""

    def __init__(self, n_boot: int) -> None:
        self.n_boot = n_boot
        self.seen: dict[tuple, str] = {}

    def __call__(self, after: dict[str, float], before: dict[str, float], label: str) -> dict | None:
        common = sorted(set(after) & set(before))
        if len(common) < 2:
            return None
        key = tuple((s, round(after[s], 12), round(before[s], 12)) for s in common)
        if key in self.seen:
            return {"same_as": self.seen[key]}
        self.seen[key] = label
        return dict(paired_contrast(after, before, self.n_boot), label=label, family="exploratory")


def _stride_summary(rows: Sequence[dict], n_boot: int) -> dict:
    """Per-stride scores of a set of rows: per-cycle mean/median R², and for every score the median
    over subjects of the per-subject medians with its subject-bootstrap CI."""
    out: dict = dict(n=len(rows), n_subjects=len({r["subject"] for r in rows}),
                     r2_mean=float(np.mean([r["r2"] for r in rows])), r2_median=float(np.median([r["r2"] for r in rows])),
                     rmse_mean=float(np.mean([r["rmse"] for r in rows])))
    for key in STRIDE_SCORES:
        vals = _subject_values(rows, key)
        if vals:
            est, lo, hi = subject_bootstrap_ci(list(vals.values()), n_boot=n_boot)
            out[f"{key}_subject"] = [est, lo, hi]
    return out


def _mean_per_cycle(rows: Sequence[dict]) -> list[dict]:
    """One row per (subject, cycle): the mean over its rows (orders) of every score."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["subject"], r["eval_cycle"]), []).append(r)
    out = []
    for (subject, cycle), rs in sorted(groups.items()):
        row = dict(subject=subject, eval_cycle=cycle)
        for key, tf in STRIDE_SCORES.items():
            vals = [(tf or (lambda v: v))(r[key]) for r in rs if r.get(key) is not None]
            if vals:
                row[key] = float(np.mean(vals))
        out.append(row)
    return out


#: The pre-specified primary family (docs/protocol.md, "Primary analysis"): (id, A, B), A − B.
PHASE_FOREST, PLAIN_FOREST = forest_name("thigh4_phase"), forest_name("thigh4")
PRIMARY_FAMILY = (
    ("P1", PHASE_FOREST, "oracle template"),
    ("P2", PHASE_FOREST, "causal template"),
    ("P3", PHASE_FOREST, "individual template"),
    ("P4", PHASE_FOREST, "impedance law"),
    ("P5", PHASE_FOREST, PLAIN_FOREST),
    ("P6", "same-speed hybrid", "base"),
    ("P7", "held-out hybrid", "base"),
    ("P8", "amputee hybrid", "base"),
)
CAUSAL_BASELINE_CONTRASTS = ("P2", "P3", "P4")
ORACLE_MARGIN = 0.01  # the phase forest's per-cycle median R² over the oracle template's (decision rule)


def side_by_side(side: Sequence[dict], evaluations: Sequence[dict], primary: str, feature_set: str,
                 n_boot: int = 2000) -> dict:
    """The side-by-side table (every baseline, forest and hybrid on the same held-out strides), the
    primary family with Holm over it, and the decision rule's outcome."""
    models: dict[str, list[dict]] = {}
    for r in side:
        models.setdefault(r["model"], []).append(r)
    last = {d: max((e["iteration"] for e in evaluations if e["design"] == d), default=0) for d in ("held-out", "normative")}
    hybrids = {
        "same-speed hybrid": [e for e in evaluations if e["design"] == "same-speed" and e["policy"] == primary
                              and e["iteration"] == 1],
        "held-out hybrid": [e for e in evaluations if e["design"] == "held-out" and e["policy"] == primary
                            and e["iteration"] == last["held-out"]],
        "amputee hybrid": [e for e in evaluations if e["design"] == "normative" and e["iteration"] == last["normative"]],
    }
    for name, rows in hybrids.items():
        if rows:
            models[name] = _mean_per_cycle(rows)
    base = forest_name(feature_set)
    order = [*BASELINES, *sorted(m for m in models if m.startswith("forest ")), *hybrids]
    table = {m: _stride_summary(models[m], n_boot) for m in order if m in models}
    if base in table:
        table[base]["protocol_base"] = True
    family = []
    for cid, a, b in PRIMARY_FAMILY:
        b = base if b == "base" else b
        if a in models and b in models:
            c = paired_contrast(_subject_values(models[a]), _subject_values(models[b]), n_boot)
            family.append(dict(c, id=cid, a=a, b=b))
        else:
            family.append(dict(id=cid, a=a, b=b, missing=[m for m in (a, b) if m not in models]))
    tested = [f for f in family if f.get("p") is not None]
    for f, adj in zip(tested, holm([f["p"] for f in tested])):
        f["p_holm"] = adj
    return dict(models=table, primary=family, n_primary_tests=len(tested), decision=decision_rule(table, family),
                primary_policy=primary, protocol_base=base)


def decision_rule(table: dict, family: Sequence[dict]) -> dict:
    """Docs/protocol.md's decision rule: does the phase forest become the main job's default?"""
    by_id = {f["id"]: f for f in family}
    failed = []
    for cid in CAUSAL_BASELINE_CONTRASTS:
        f = by_id[cid]
        if f.get("p_holm") is None:
            failed.append(f"{cid} not computed")
        elif not (f["ci"][0] > 0 and f["p_holm"] < 0.05):
            failed.append(f"{cid} ({f['a']} − {f['b']}): CI [{f['ci'][0]:+.4f}, {f['ci'][1]:+.4f}], Holm p {f['p_holm']:.3g}")
    phase, oracle = table.get(PHASE_FOREST), table.get("oracle template")
    margin = None if phase is None or oracle is None else phase["r2_median"] - oracle["r2_median"]
    if margin is None:
        failed.append("per-cycle median R² margin not computed")
    elif margin < ORACLE_MARGIN:
        failed.append(f"per-cycle median R² {phase['r2_median']:.4f} is {margin:+.4f} over the oracle template's "
                      f"{oracle['r2_median']:.4f} (needs {ORACLE_MARGIN:+.2f})")
    return dict(phase_forest_wins=not failed, failed=failed, oracle_margin=margin)


def summarize(evaluations: list[dict], individual: list[dict], side: Sequence[dict] = (), primary: str | None = None,
              feature_set: str = "", n_boot: int = 2000) -> dict:
    """Per design, policy and iteration: per-stride scores (per-cycle mean/median R², per-subject medians
    with subject-bootstrap CIs), sizes, times; exploratory paired contrasts of per-subject median R²
    (k vs k−1, k vs the base k = 0, speed-aware vs plain prediction, the pure individual model vs each
    policy's final hybrid on the held-out design), each with its CI, identical models tested once, the
    designs of ``UNPAIRED_DESIGNS`` not tested; with ``side``, the side-by-side block and the primary family."""
    out: dict = {"designs": {}}
    groups: dict[tuple[str, str], list[dict]] = {}
    for e in evaluations:
        groups.setdefault((design_key(e), e["policy"]), []).append(e)
    order = {d: i for i, d in enumerate(DESIGNS)}
    test = _Tests(n_boot)
    for (design, policy), rows in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0].split()[0], 99), kv[0])):
        paired = design.split()[0] not in UNPAIRED_DESIGNS
        its = sorted({r["iteration"] for r in rows})
        per_it = []
        prev = base_vals = None
        for k in its:
            rk = [r for r in rows if r["iteration"] == k]
            subj = _subject_values(rk)
            entry = dict(
                iteration=k,
                **_stride_summary(rk, n_boot),
                update_rate=float(np.mean([r["updated"] for r in rk])) if k > 0 else 0.0,
                trees_mean=float(np.mean([r["n_trees"] for r in rk])),
                nodes_mean=float(np.mean([r["n_nodes"] for r in rk])),
                fit_ms_mean=float(np.mean([r["fit_time_s"] for r in rk if r["updated"]] or [0.0]) * 1e3),
                predict_ms_mean=float(np.mean([r["predict_time_s"] for r in rk]) * 1e3),
            )
            if rk[0].get("r2_vs_normative") is not None:
                entry["r2_vs_normative_mean"] = float(np.mean([r["r2_vs_normative"] for r in rk]))
            if rk[0].get("r2_speed_aware") is not None:
                entry["r2_speed_aware_mean"] = float(np.mean([r["r2_speed_aware"] for r in rk]))
                entry["r2_speed_aware_median"] = float(np.median([r["r2_speed_aware"] for r in rk]))
                if k > 0:  # speed-aware minus plain averaging, same models
                    entry["test_speed_aware"] = test(_subject_values(rk, "r2_speed_aware"), subj,
                                                     f"{design} {policy} k={k} speed-aware vs plain")
            if paired:
                for key, ref in (("test_vs_prev", prev), ("test_vs_base", base_vals if k > 1 else None)):
                    if ref is not None:
                        entry[key] = test(subj, ref, f"{design} {policy} k={k} vs k={k - 1 if key == 'test_vs_prev' else 0}")
            prev = subj
            base_vals = subj if base_vals is None else base_vals
            per_it.append(entry)
        out["designs"].setdefault(design, {})[policy] = per_it
    if individual:
        ind_subj = _subject_values(individual)
        out["individual"] = dict(_stride_summary(individual, n_boot), tests_vs_hybrid={})
        for policy, rows in out["designs"].get("held-out", {}).items():
            final = [e for e in groups[("held-out", policy)] if e["iteration"] == rows[-1]["iteration"]]
            t = test(_subject_values(final), ind_subj, f"held-out {policy} final hybrid vs individual")
            if t is not None:  # hybrid minus individual
                out["individual"]["tests_vs_hybrid"][policy] = t
    if side:
        out["side_by_side"] = side_by_side(side, evaluations, primary or "", feature_set, n_boot)
    out["multiple_comparisons"] = dict(
        method="Holm–Bonferroni over the primary family only (docs/protocol.md)",
        n_primary=out.get("side_by_side", {}).get("n_primary_tests", 0),
        n_exploratory=len(test.seen), exploratory="raw p beside its subject-bootstrap CI, no correction")
    return out


def example_curves(data: Dataset, subject: str, config: ProtocolConfig = ProtocolConfig()) -> dict:
    """Predicted vs measured torque on one held-out cycle: base and after each update (always-update)."""
    ids = _subject_cycle_ids(data, subject)
    train_mask = data.groups != subject
    base = make_base(config, data.X[train_mask], data.y[train_mask], policy="threshold:1.0")
    held, stream = ids[0], ids[1:]
    Xh, yh = data.cycle(held)
    preds = {"base": base.predict(Xh).tolist()}
    for k, cid in enumerate(stream, start=1):
        base.adapt(*data.cycle(cid))
        preds[f"after {k} update{'s' if k > 1 else ''}"] = base.predict(Xh).tolist()
    return dict(
        title=f"subject {subject}, held-out cycle {_cycle_label(data, held)}",
        target=yh.tolist(),
        predictions=preds,
    )
