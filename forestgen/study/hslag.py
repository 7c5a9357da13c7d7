"""How late the device's heel-strike detector fires on the bundled trials, and what shifting the
normative target by that lag does (docs/personalise.md, "Heel-strike lag").

* :func:`heel_strike_lags`: every annotated foot strike of every trial (both speeds, both sides)
  against the detector of the personalisation task (:class:`forestgen.device.personalise.Personaliser`'s
  tick side, fed the device features of the *whole* continuous trial at the loop rate).
* ``python -m forestgen.study.hslag``: the lag distribution over all 18 subjects, then the held-out folds
  of :data:`forestgen.firmware.replay.FOLDS` (fit, judge and score on disjoint strides) for each subject
  with a base trained on the other 17, once with the unshifted normative table and once shifted by
  ``--lag-ms``: R² vs the measured torque of the scored strides (neither fitted nor judged).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.metrics import r2_score
from ..core.progress import Progress
from ..data.features import FeatureConfig, build_dataset
from ..data.gait import load_cycles, load_trial_timeseries
from ..device.features import DeviceFeatureConfig, device_features, quantize_sensors
from ..device.personalise import NORMATIVE_LAG_MS, ROWS, Personaliser, default_config, normative_table
from ..firmware.replay import FOLDS, held_out, main_job_base
from ..update.blob import BaseAbi
from ..update.provision import Provision
from .evaluation import subject_bootstrap_ci
from .judgesweep import stride_scores

MATCH_WINDOW_MS = (-100.0, 200.0)  # a firing this close to an annotated strike is its detection


def detector_fires(fp: Any, cfg: Any, X: np.ndarray) -> np.ndarray:
    """Ticks at which the task's heel-strike detector fires over ``X`` (ticks × features, int16):
    :meth:`Personaliser.sample` (the specification of ``fg_pers_sample``), a firing = armed 1 → 0."""
    task = Personaliser(cfg, fp.segments[:1], BaseAbi.from_forest(fp), np.zeros((2, ROWS), np.int16), Provision.new())
    out = []
    for k, x in enumerate(np.asarray(X, np.int16)):
        was = task.armed
        task.sample(x)
        task.rows, task.ready = [], None  # only the detector matters here
        if was and not task.armed:
            out.append(k)
    return np.asarray(out, dtype=np.int64)


def trial_features(subject: str, condition: str, side: str, config: Any
                   ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Device features (int16, loop rate) of one side over the whole trial, the side's annotated foot
    strikes (trial ticks), its stride time (s) and its measured torque at the data's 100 Hz."""
    from scipy.interpolate import CubicSpline

    t = load_trial_timeseries(subject, condition)
    ang = np.column_stack([t.channels[side][ch] for ch in config.channels])
    t0 = t.time_s - t.time_s[0]
    grid = np.arange(0.0, t0[-1], 1.0 / config.fs_hz)
    X = device_features(config, quantize_sensors(np.column_stack([CubicSpline(t0, ang[:, j])(grid)
                                                                  for j in range(ang.shape[1])])))
    ev = t.events[side]
    strikes = np.rint((np.array([ev.foot_strike_s, ev.next_foot_strike_s]) - t.time_s[0]) * config.fs_hz)
    return X, strikes.astype(np.int64), float(ev.duration_s), np.asarray(t.channels[side]["ankle_torque"], float)


def heel_strike_lags(fp: Any, cfg: Any, subjects: Sequence[str], fs_hz: int = 1000,
                     tables: dict[float, np.ndarray] | None = None) -> list[dict[str, Any]]:
    """One row per annotated foot strike: subject, condition, side, which (0 first, 1 next), stride
    (s), lag (ms, detector firing − annotation; NaN when no firing is within MATCH_WINDOW_MS). With
    ``tables`` (lag ms -> normative table) the second strike's row also scores each table against the
    measured torque of the cycle *as the device cuts it* (firing to firing, resampled to 200 rows):
    ``r2`` per lag."""
    config = DeviceFeatureConfig.from_forest(fp, fs_hz)
    lo, hi = (w * fs_hz / 1000.0 for w in MATCH_WINDOW_MS)
    per_sample = fs_hz // 100  # ticks per 100 Hz data sample
    rows = []
    for subject in subjects:
        for condition in ("C4", "C5"):
            for side in ("r", "l"):
                X, strikes, stride, torque = trial_features(subject, condition, side, config)
                fires = detector_fires(fp, cfg, X)
                found = []
                for which, a in enumerate(strikes):
                    d = fires - a
                    near = d[(d >= lo) & (d <= hi)]
                    found.append(a + near[np.argmin(np.abs(near))] if near.size else None)
                    lag = float(found[-1] - a) * 1000.0 / fs_hz if near.size else float("nan")
                    rows.append(dict(subject=subject, condition=condition, side=side, which=which, stride_s=stride,
                                     lag_ms=lag))
                if tables and None not in found:
                    kept = np.arange(found[0], found[1] + 1, cfg.decimate)  # the samples the task keeps
                    y = np.interp(kept / per_sample, np.arange(torque.size), torque)
                    y = np.interp(np.linspace(0, 1, ROWS), np.linspace(0, 1, y.size), y)
                    band = 1 if kept.size - 1 < cfg.fast_below else 0
                    rows[-1]["r2"] = {lag: r2_score(y, t[band] * 2.0**-fp.leaf_frac_bits) for lag, t in tables.items()}
    return rows


def lag_summary(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown: the lag distribution per condition and overall (detected strikes only)."""
    lines = ["| strikes | detected | lag median, ms | IQR, ms | min … max, ms | median lag / stride |",
             "| --- | --- | --- | --- | --- | --- |"]
    groups = [(f"{c} ({'comfortable' if c == 'C4' else 'fast'})", [r for r in rows if r["condition"] == c])
              for c in ("C4", "C5")] + [("all", list(rows))]
    for name, rs in groups:
        lag = np.array([r["lag_ms"] for r in rs])
        ok = np.isfinite(lag)
        frac = np.array([r["lag_ms"] / (1000.0 * r["stride_s"]) for r in rs])[ok]
        q1, med, q3 = np.percentile(lag[ok], [25, 50, 75])
        lines.append(f"| {name} | {int(ok.sum())} of {lag.size} | {med:.0f} | {q1:.0f} … {q3:.0f} | "
                     f"{lag[ok].min():.0f} … {lag[ok].max():.0f} | {100 * np.median(frac):.2f} % |")
    return lines


def alignment_summary(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown: per normative shift, R² of the table against the measured torque of the cycles as
    the device cuts them (median, mean, and the median of the paired differences to no shift)."""
    scored = [r["r2"] for r in rows if "r2" in r]
    if not scored:
        return []
    lags = list(scored[0])
    a = np.array([[r[lag] for lag in lags] for r in scored])
    lines = [f"| normative read late by, ms | median R² ({a.shape[0]} cycles) | mean R² | paired median difference to 0 ms |",
             "| --- | --- | --- | --- |"]
    ref = a[:, lags.index(0.0)] if 0.0 in lags else a[:, 0]
    for j, lag in enumerate(lags):
        lines.append(f"| {lag:g} | {np.median(a[:, j]):.4f} | {a[:, j].mean():.4f} | {np.median(a[:, j] - ref):+.4f} |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m forestgen.study.hslag", description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", nargs="*", default=None, help="default: all 18")
    ap.add_argument("--lag-ms", type=float, default=NORMATIVE_LAG_MS,
                    help=f"normative shift compared with 0 (default {NORMATIVE_LAG_MS:g}, the package default)")
    ap.add_argument("--scan-ms", type=float, nargs="+", default=[0.0, 5.0, 10.0, 15.0, 20.0, 30.0],
                    help="normative shifts scored against the measured torque of the device-cut cycles")
    ap.add_argument("--no-effect", action="store_true", help="no device walks (lag and alignment only)")
    args = ap.parse_args(argv)
    ref = load_cycles()
    ds = build_dataset(ref, FeatureConfig("thigh4", causal=True))
    subjects = args.subjects or sorted(np.unique(ds.groups).tolist())
    rows, effect = [], []
    with tempfile.TemporaryDirectory(prefix="fg_hslag_") as work, Progress(len(subjects), "heel-strike lag") as bar:
        for s in subjects:
            fp = main_job_base(s, Path(work))
            tables = {lag: normative_table(ref, fp.leaf_frac_bits, [s], lag_ms=lag)[0]
                      for lag in dict.fromkeys([0.0, *args.scan_ms])}
            rows += heel_strike_lags(fp, default_config(fp, ds.X[ds.groups != s]), [s], tables=tables)
            for fold in [] if args.no_effect else FOLDS:
                effect.append((s, [held_out(fp, s, fold, normative_lag_ms=lag) for lag in (0.0, args.lag_ms)]))
            bar.step(note=s)
    print("\n".join(lag_summary(rows)))
    print("\nthe normative table against the measured torque of each cycle as the device cuts it (firing to firing)\n")
    print("\n".join(alignment_summary(rows)))
    if effect:
        print(f"\nheld-out folds, base on the other 17, normative read 0 vs {args.lag_ms:g} ms late: R² vs the measured "
              "torque of the scored strides (neither fitted nor judged)\n")
        print(effect_table(effect))
    return 0


def effect_table(effect: Sequence[tuple[str, Sequence[dict[str, Any]]]]) -> str:
    """Markdown: per subject (the mean over its folds' scored strides) the base and the device's R² with the
    unshifted and the shifted table; then the median of the paired differences with its subject-bootstrap CI."""
    def r2(res: dict[str, Any], who: str) -> float:
        return float(np.mean([x[f"{who}_r2"] for x in stride_scores(res["scored"])]))

    lines = ["| subject | folds confirmed (0 / shifted) | base | device, 0 ms | device, shifted | C == Python |",
             "| --- | --- | --- | --- | --- | --- |"]
    diffs = []
    for s in dict.fromkeys(s for s, _ in effect):
        mine = [pair for t, pair in effect if t == s]
        r0, r1 = (float(np.mean([r2(p[i], "device") for p in mine])) for i in (0, 1))
        same = "yes" if all(p[i]["c_equals_python"] for p in mine for i in (0, 1)) else "NO"
        lines.append(f"| {s} | {sum(p[0]['confirmed'] for p in mine)} / {sum(p[1]['confirmed'] for p in mine)} | "
                     f"{float(np.mean([r2(p[0], 'base') for p in mine])):.3f} | {r0:.3f} | {r1:.3f} | {same} |")
        diffs.append(r1 - r0)
    est, lo, hi = subject_bootstrap_ci(diffs)
    lines += ["", f"shifted − unshifted R² over {len(diffs)} subjects: median {est:+.4f} [{lo:+.4f}, {hi:+.4f}], higher in "
                  f"{sum(d > 0 for d in diffs)}, lower in {sum(d < 0 for d in diffs)}"]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
