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

Each evaluation records R², RMSE, the update decisions, trees, nodes, fit and predict times.
"""

from __future__ import annotations

import copy
import time
import warnings
from dataclasses import asdict, dataclass, field
from typing import Mapping, Sequence

import numpy as np
from scipy.stats import wilcoxon
from sklearn.ensemble import RandomForestRegressor
from sklearn.metrics import mean_squared_error

from ..core.errors import DataError
from ..core.metrics import r2_score
from ..core.progress import Progress
from ..data.features import Dataset
from ..data.normative import normative_torque, speed_band, window_for
from ..forest.hybrid import HybridForestRegressor
from ..forest.policies import policy_from_spec
from .evaluation import holm

#: The policies the main job compares, by name -> policy spec (see forestgen.forest.policies).
DEFAULT_POLICIES: dict[str, str] = {
    "always (ζ=1.0)": "threshold:1.0",
    "ζ=0.99": "threshold:0.99",
    "ζ=0.95": "threshold:0.95",
    "weighted 20×5": "threshold:1.0,weighted:20x5",
    "drop-oldest K=1": "threshold:1.0,drop-oldest:1",
    "drop-redundant K=1": "threshold:1.0,drop-redundant:1",
    "node budget 40k": "threshold:1.0,node-budget:40000",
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
        for label, X, y, y_norm, *band in evals[k:] if remaining else evals:
            p, dt = _timed_predict(model, X)
            r2, rmse = _score(y, p)
            r2_band = _score(y, model.predict(X, band=band[0]))[0] if band else None
            out.append(
                Evaluation(
                    **meta,
                    iteration=k,
                    eval_cycle=label,
                    r2=r2,
                    rmse=rmse,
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
    evals: list[Evaluation] = []
    individual: list[dict] = []
    seq = 0
    for held in ids:
        stream_ids = [c for c in ids if c != held]
        Xh, yh = cyc[held]
        for order in rotations(stream_ids):
            stream = [(*cyc[c], band[c]) for c in order]
            ev = [(_cycle_label(data, held), Xh, yh, None, band[held])]
            for name, spec in config.policies.items():
                evals += _run_stream(base, spec, stream, ev, dict(subject=subject, design="held-out", policy=name, sequence=seq))
            seq += 1
        # pure individual model on the three stream cycles (order does not matter)
        ind = RandomForestRegressor(
            n_estimators=config.update_n_estimators, max_depth=config.update_max_depth, random_state=config.random_state, n_jobs=1
        ).fit(np.vstack([cyc[c][0] for c in stream_ids]), np.concatenate([cyc[c][1] for c in stream_ids]))
        r2, rmse = _score(yh, ind.predict(Xh))
        individual.append(dict(subject=subject, eval_cycle=_cycle_label(data, held), r2=r2, rmse=rmse))
        if config.normative:
            norm_stream = [_normative_target(data, c, train_subjects) for c in stream_ids]
            y_norm_h = _normative_target(data, held, train_subjects)[1]
            ev = [(_cycle_label(data, held), Xh, yh, y_norm_h)]
            spec = config.policies.get("always (ζ=1.0)", next(iter(config.policies.values())))
            evals += _run_stream(base, spec, norm_stream, ev, dict(subject=subject, design="normative", policy="normative targets", sequence=seq))
            seq += 1
    by_speed: dict[str, list[int]] = {}
    for cid in ids:
        by_speed.setdefault(data.cycles[cid].condition, []).append(cid)
    # the study's own design: every rotation of all cycles, state k scored on the cycles not yet shown
    if config.remaining:
        for order in rotations(ids):
            ev = [(_cycle_label(data, c), *cyc[c], None) for c in order]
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
            ev = [(_cycle_label(data, c), *cyc[c], None) for c in others]
            for name, spec in config.policies.items():
                evals += _run_stream(base, spec, [cyc[cid]], ev, dict(subject=subject, design="same-speed", policy=name, sequence=seq))
            seq += 1
    if config.cross_speed:
        for cond, adapt_ids in sorted(by_speed.items()):
            others = [c for c in ids if data.cycles[c].condition != cond]
            if not others:
                continue
            ev = [(_cycle_label(data, c), *cyc[c], None, band[c]) for c in others]
            direction = f"{cond}→{'+'.join(sorted({data.cycles[c].condition for c in others}))}"
            for order in rotations(adapt_ids):
                stream = [(*cyc[c], band[c]) for c in order]
                for name, spec in config.policies.items():
                    evals += _run_stream(base, spec, stream, ev, dict(subject=subject, design="cross-speed", policy=name,
                                                                      sequence=seq, direction=direction))
                seq += 1
    return dict(subject=subject, base_fit_s=base_fit_s, evaluations=[asdict(e) for e in evals], individual=individual)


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


def run_protocol(data: Dataset, config: ProtocolConfig = ProtocolConfig(), progress: bool = True) -> dict:
    """Run the protocol for every test subject (in parallel over ``config.n_jobs`` processes)."""
    subjects = list(config.subjects) if config.subjects else sorted(np.unique(data.groups).tolist())
    known = set(np.unique(data.groups).tolist())
    unknown = [s for s in subjects if s not in known]
    if unknown:
        raise DataError(f"unknown subject(s) {unknown}; known: {sorted(known)}")
    if len(known) < 3:
        raise DataError("the protocol needs at least 3 subjects (1 test + 2 training)")
    t0 = time.perf_counter()
    results = []
    with Progress(len(subjects), "protocol", enabled=progress) as bar:
        if config.n_jobs > 1 and len(subjects) > 1:
            from joblib import Parallel, delayed

            gen = Parallel(n_jobs=config.n_jobs, return_as="generator_unordered")(
                delayed(evaluate_subject)(data, s, config) for s in subjects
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
    return dict(
        config=dict(asdict(config), policies=dict(config.policies), feature_set=data.config.feature_set),
        subjects=subjects,
        elapsed_s=time.perf_counter() - t0,
        base_fit_s=[r["base_fit_s"] for r in results],
        evaluations=evaluations,
        individual=individual,
        summary=summarize(evaluations, individual),
        normative_windows=widened_windows(data, subjects) if config.normative else None,
    )


def _per_subject_mean(rows: list[dict], key: str = "r2") -> dict[str, float]:
    acc: dict[str, list[float]] = {}
    for r in rows:
        acc.setdefault(r["subject"], []).append(r[key])
    return {s: float(np.mean(v)) for s, v in sorted(acc.items())}


def _paired(after: dict[str, float], before: dict[str, float]) -> dict | None:
    """Wilcoxon signed-rank of per-subject means (None with < 2 subjects or no difference)."""
    common = sorted(set(after) & set(before))
    a = np.array([before[s] for s in common])
    b = np.array([after[s] for s in common])
    if len(common) < 2 or not np.any(a != b):
        return None
    stat = wilcoxon(b, a)
    return dict(statistic=float(stat.statistic), p=float(stat.pvalue), n_subjects=len(common),
                median_diff=float(np.median(b - a)))


def design_key(e: dict) -> str:
    """The summary's design name: cross-speed evaluations are split by direction."""
    return e["design"] if not e.get("direction") else f"{e['design']} {e['direction']}"


def summarize(evaluations: list[dict], individual: list[dict]) -> dict:
    """Per design, policy and iteration: mean/median R² and RMSE, sizes, times, and Wilcoxon
    signed-rank tests on per-subject mean R² (k vs k−1, k vs the base k = 0, speed-aware vs plain
    prediction, and the pure individual model vs each policy's final hybrid on the held-out design), all Holm-corrected
    together (``p_holm``; ``tests`` counts them)."""
    out: dict = {"designs": {}}
    groups: dict[tuple[str, str], list[dict]] = {}
    for e in evaluations:
        groups.setdefault((design_key(e), e["policy"]), []).append(e)
    order = {d: i for i, d in enumerate(DESIGNS)}
    tests: list[dict] = []
    for (design, policy), rows in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0].split()[0], 99), kv[0])):
        its = sorted({r["iteration"] for r in rows})
        per_it = []
        prev_subject_means = base_subject_means = None
        for k in its:
            rk = [r for r in rows if r["iteration"] == k]
            subj = _per_subject_mean(rk)
            entry = dict(
                iteration=k,
                n=len(rk),
                r2_mean=float(np.mean([r["r2"] for r in rk])),
                r2_median=float(np.median([r["r2"] for r in rk])),
                r2_subject_median=float(np.median(list(subj.values()))),
                rmse_mean=float(np.mean([r["rmse"] for r in rk])),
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
                test = _paired(_per_subject_mean(rk, "r2_speed_aware"), subj) if k > 0 else None
                if test is not None:  # speed-aware minus plain averaging, same models
                    entry["wilcoxon_speed_aware"] = test
                    tests.append(test)
            for key, ref in (("wilcoxon_vs_prev", prev_subject_means), ("wilcoxon_vs_base", base_subject_means)):
                test = _paired(subj, ref) if ref is not None and not (key == "wilcoxon_vs_base" and k == 1) else None
                if test is not None:
                    entry[key] = test
                    tests.append(test)
            prev_subject_means = subj
            base_subject_means = subj if base_subject_means is None else base_subject_means
            per_it.append(entry)
        out["designs"].setdefault(design, {})[policy] = per_it
    if individual:
        ind_subj = _per_subject_mean(individual)
        out["individual"] = dict(
            r2_mean=float(np.mean([i["r2"] for i in individual])),
            r2_median=float(np.median([i["r2"] for i in individual])),
            rmse_mean=float(np.mean([i["rmse"] for i in individual])),
            wilcoxon_vs_hybrid={},
        )
        for policy, rows in out["designs"].get("held-out", {}).items():
            final = [e for e in groups[("held-out", policy)] if e["iteration"] == rows[-1]["iteration"]]
            test = _paired(_per_subject_mean(final), ind_subj)  # hybrid minus individual
            if test is not None:
                out["individual"]["wilcoxon_vs_hybrid"][policy] = test
                tests.append(test)
    for test, adj in zip(tests, holm([t["p"] for t in tests])):
        test["p_holm"] = adj
        test["n_tests"] = len(tests)
    out["multiple_comparisons"] = dict(method="Holm–Bonferroni", n_tests=len(tests),
                                       family="every Wilcoxon test of this summary")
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
