"""How a torque prediction is scored, and the statistics every report uses.

Per stride (:func:`stride_metrics`): R², RMSE, the error of the peak plantar-flexion torque and of its
timing, and the error of the positive ankle work. Across subjects: a percentile CI that resamples
subjects (:func:`subject_bootstrap_ci`, :func:`paired_subject_bootstrap`), the Wilcoxon signed-rank test
of paired per-subject values that counts only the subjects that contributed a difference
(:func:`wilcoxon_paired`), both side by side for a paired contrast (:func:`paired_contrast`), and Holm's
step-down adjustment (:func:`holm`). :func:`per_subject` reduces per-stride rows to one value per subject.

Signs: torque in N·m/kg, plantar flexion positive; the ankle angle in degrees, dorsiflexion positive
(the bundled data's convention), so the plantar-flexion velocity is ``-d(ankle)/dt``.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy.stats import wilcoxon

from ..core.metrics import r2_score


def stride_metrics(measured: Any, predicted: Any, ankle_deg: Any = None, dt_s: float | None = None) -> dict[str, float]:
    """Scores of one stride (samples from heel strike to the next). ``measured`` and ``predicted``:
    torque in N·m/kg; with ``ankle_deg`` (the ankle angle, dorsiflexion positive) and ``dt_s`` (the
    sample period) also the positive ankle work, J/kg = ∫ max(τ·ω_pf, 0) dt, of both and their
    difference. Peak timing in percent of the stride."""
    y = np.asarray(measured, dtype=np.float64).reshape(-1)
    p = np.asarray(predicted, dtype=np.float64).reshape(-1)
    if y.shape != p.shape or y.size < 2:
        raise ValueError(f"stride_metrics: {y.size} measured and {p.size} predicted samples (need >= 2, equal)")
    n = y.size
    out = {"r2": r2_score(y, p), "rmse": float(np.sqrt(np.mean((p - y) ** 2))),
           "peak_measured": float(y.max()), "peak_error": float(p.max() - y.max()),
           "peak_abs_error": float(abs(p.max() - y.max())),
           "peak_timing_error_pct": float(100.0 * (int(np.argmax(p)) - int(np.argmax(y))) / n),
           "max_abs_error": float(np.max(np.abs(p - y)))}
    if ankle_deg is not None:
        if dt_s is None or not dt_s > 0:
            raise ValueError("stride_metrics: the positive work needs the sample period dt_s > 0")
        a = np.deg2rad(np.asarray(ankle_deg, dtype=np.float64).reshape(-1))
        if a.shape != y.shape:
            raise ValueError(f"stride_metrics: {a.size} ankle samples for {n} torque samples")
        omega_pf = -np.gradient(a, dt_s)
        work = {k: float(np.sum(np.maximum(t * omega_pf, 0.0)) * dt_s) for k, t in (("measured", y), ("predicted", p))}
        out.update(positive_work_measured=work["measured"], positive_work_error=work["predicted"] - work["measured"])
    return out


def subject_bootstrap_ci(values: Mapping[Any, Sequence[float]] | Sequence[float], statistic: Callable = np.median,
                         n_boot: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """``(estimate, low, high)``: ``statistic`` of the per-subject values and its percentile CI,
    resampling subjects with replacement. ``values``: one number per subject, or per subject a list
    of numbers (a subject is drawn with all of them: the strides of one person are not independent)."""
    groups = list(values.values()) if isinstance(values, Mapping) else [[v] for v in values]
    groups = [np.asarray(g, dtype=np.float64).reshape(-1) for g in groups]
    groups = [g[np.isfinite(g)] for g in groups]
    groups = [g for g in groups if g.size]
    if not groups:
        return float("nan"), float("nan"), float("nan")
    if n_boot < 1 or not 0.0 < level < 1.0:
        raise ValueError(f"need n_boot >= 1 and 0 < level < 1, got {n_boot}, {level}")
    est = float(statistic(np.concatenate(groups)))
    rng = np.random.default_rng(seed)
    boots = np.array([statistic(np.concatenate([groups[i] for i in rng.integers(len(groups), size=len(groups))]))
                      for _ in range(n_boot)], dtype=np.float64)
    lo, hi = np.percentile(boots, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return est, float(lo), float(hi)


def paired_subject_bootstrap(a: np.ndarray, ref: np.ndarray, groups: Sequence[Any], n_boot: int = 2000,
                             seed: int = 0, level: float = 0.95) -> dict[str, list]:
    """Percentile CI of the difference of medians ``median(a) - median(ref)`` per column (k), resampling
    the *groups* (subjects) with replacement, each with all its rows (streams) in both arrays (paired);
    ``worst``: the same for the lowest difference over columns 1.. (k ≥ 1). Seeded: the same ``groups``
    and ``seed`` give the same resamples, so fitters compared on one reference share them."""
    a, ref = np.asarray(a, float), np.asarray(ref, float)
    if a.shape != ref.shape or a.ndim != 2 or len(groups) != a.shape[0]:
        raise ValueError(f"a {a.shape}, ref {ref.shape} and {len(groups)} groups do not pair up")
    if n_boot < 1 or not 0.0 < level < 1.0:
        raise ValueError(f"need n_boot >= 1 and 0 < level < 1, got {n_boot}, {level}")
    _, g = np.unique(np.asarray(groups), return_inverse=True)
    rows = [np.flatnonzero(g == i) for i in range(g.max() + 1)]
    rng = np.random.default_rng(seed)
    diffs = np.empty((n_boot, a.shape[1]))
    for b in range(n_boot):
        idx = np.concatenate([rows[i] for i in rng.integers(len(rows), size=len(rows))])
        diffs[b] = np.median(a[idx], axis=0) - np.median(ref[idx], axis=0)
    q = [100 * (1 - level) / 2, 100 * (1 + level) / 2]
    worst = diffs[:, 1:].min(axis=1) if a.shape[1] > 1 else diffs[:, 0]
    return {"ci": np.percentile(diffs, q, axis=0).T.tolist(), "worst_ci": np.percentile(worst, q).tolist()}


def wilcoxon_paired(after: Mapping[Any, float], before: Mapping[Any, float]) -> dict[str, Any] | None:
    """Wilcoxon signed-rank test of paired per-subject values (the subjects both have). ``n`` counts the
    subjects that contributed a non-zero difference (zero differences are dropped, Wilcoxon's rule);
    ``n_paired`` all pairs; ``median_diff`` over the pairs. None with fewer than 2 contributing subjects."""
    common = sorted(set(after) & set(before))
    d = np.array([after[s] - before[s] for s in common], dtype=np.float64)
    d = d[np.isfinite(d)]
    nonzero = int(np.count_nonzero(d))
    if nonzero < 2:
        return None
    res = wilcoxon(d[d != 0])
    return {"n": nonzero, "n_paired": int(d.size), "statistic": float(res.statistic), "p": float(res.pvalue),
            "median_diff": float(np.median(d))}


def per_subject(rows: Sequence[Mapping[str, Any]], key: str, statistic: Callable = np.median,
                transform: Callable = lambda v: v) -> dict[Any, float]:
    """One value per subject: ``statistic`` of ``transform(row[key])`` over the subject's rows (its
    strides), rows whose value is None or not finite left out; subjects sorted."""
    acc: dict[Any, list[float]] = {}
    for r in rows:
        v = r.get(key)
        if v is not None and np.isfinite(v):
            acc.setdefault(r["subject"], []).append(float(transform(v)))
    return {s: float(statistic(v)) for s, v in sorted(acc.items())}


def paired_contrast(a: Mapping[Any, float], b: Mapping[Any, float], n_boot: int = 2000, seed: int = 0) -> dict[str, Any]:
    """``a − b`` paired by subject: the median of the per-subject differences with its subject-bootstrap
    CI (``ci``), and the Wilcoxon test of :func:`wilcoxon_paired` (``p`` None when fewer than 2
    subjects differ); ``n`` counts the subjects that contributed a difference, ``n_paired`` all pairs."""
    common = sorted(set(a) & set(b))
    d = {s: a[s] - b[s] for s in common}
    est, lo, hi = subject_bootstrap_ci(list(d.values()), n_boot=n_boot, seed=seed)
    w = wilcoxon_paired({s: a[s] for s in common}, {s: b[s] for s in common})
    nonzero = int(sum(1 for v in d.values() if np.isfinite(v) and v != 0))
    return {"median_diff": est, "ci": [lo, hi], "p": None if w is None else w["p"], "n": nonzero,
            "n_paired": len(common), "statistic": None if w is None else w["statistic"]}


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm–Bonferroni adjusted p-values (step-down, monotone, capped at 1), in input order."""
    m = len(pvalues)
    order = sorted(range(m), key=lambda i: pvalues[i])
    out, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[i]))
        out[i] = running
    return out


__all__ = ["stride_metrics", "subject_bootstrap_ci", "paired_subject_bootstrap", "wilcoxon_paired", "per_subject",
           "paired_contrast", "holm"]
