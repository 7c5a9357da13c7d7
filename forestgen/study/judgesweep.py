"""The device's personalisation held out: fit, judge and score on disjoint strides, across subjects and
judge / do-no-harm settings (docs/personalise.md, "Held-out evaluation").

``python -m forestgen.study.judgesweep``: for each subject, the main job's base on the other 17
(:func:`forestgen.firmware.replay.main_job_base`), the four folds of
:data:`forestgen.firmware.replay.FOLDS` (fit one stride, judge the other leg's at the same speed, score
the other speed's two strides; C checked against Python on every walk) once per setting. Every stride is
scored with :func:`forestgen.study.evaluation.stride_metrics` (R², RMSE, peak plantar-flexion torque error
and its timing, positive ankle work error) for the base and for the model the device confirmed (a fold
that confirmed nothing scores the base: the device kept it); per subject the mean over its folds' scored
strides; across subjects the median with a subject-bootstrap 95 % CI (:func:`subject_bootstrap_ci`).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..core.outputs import check_output_dir, write_atomic
from ..core.progress import Progress
from ..data.gait import list_subjects
from ..device.envelope import DEFAULT_DELTA, LIMIT_MAX, delta_to_q
from ..firmware.replay import FOLDS, StrideOutputs, held_out, main_job_base
from .evaluation import stride_metrics, subject_bootstrap_ci, wilcoxon_paired

# name -> replay keywords; "delta" in N·m/kg (None: no bound)
BEFORE = dict(worse_pct=20, delta=None, bound_pct=100)  # the judge and envelope before the do-no-harm bound
SETTINGS: dict[str, dict[str, Any]] = {
    "normative, before (worse 20 %, no bound)": BEFORE,
    "normative (defaults)": {},
    "normative, clamp only (bound not checked)": dict(bound_pct=100),
    "normative, bound 0 % (the clamp never needed)": dict(bound_pct=0),
    "measured, before (worse 20 %, no bound)": dict(BEFORE, target="measured"),
    "measured (defaults)": dict(target="measured"),
    "measured, clamp only (bound not checked)": dict(target="measured", bound_pct=100),
    "measured, bound 0 % (the clamp never needed)": dict(target="measured", bound_pct=0),
}
DELTA_SWEEP = (None, 0.30, 0.20, 0.15, DEFAULT_DELTA, 0.10, 0.05, 0.025, 0.0)  # N·m/kg
DEFAULT_SETTINGS = ("normative, before (worse 20 %, no bound)", "normative (defaults)",
                    "measured, before (worse 20 %, no bound)", "measured (defaults)")
# (key of stride_metrics, label, unit, lower is better)
METRICS = (("r2", "R²", "", False), ("rmse", "RMSE", "N·m/kg", True),
           ("peak_abs_error", "peak PF torque error (abs.)", "N·m/kg", True),
           ("peak_timing_abs_pct", "peak timing error (abs.)", "% stride", True),
           ("work_abs_error", "positive work error (abs.)", "J/kg", True))


def delta_setting(delta: float | None, **kw: Any) -> dict[str, Any]:
    """A sweep setting: the defaults with the do-no-harm bound ``delta`` (N·m/kg; None: none)."""
    return dict(kw, delta=delta)


def _replay_kw(setting: Mapping[str, Any], leaf_frac_bits: int) -> dict[str, Any]:
    kw = dict(setting)
    if "delta" in kw:
        kw["delta"] = LIMIT_MAX if kw["delta"] is None else delta_to_q(kw["delta"], leaf_frac_bits)
    return kw


def stride_scores(out: StrideOutputs) -> list[dict[str, float]]:
    """Per stride of ``out``: ``base_<metric>``, ``device_<metric>`` (:data:`METRICS`) and the largest
    |device − base| (N·m/kg), scored with :func:`stride_metrics`."""
    rows = []
    for sl in out.strides:
        row: dict[str, float] = {"deviation": float(np.max(np.abs(out.device[sl] - out.base[sl])))}
        for who, pred in (("base", out.base), ("device", out.device)):
            m = stride_metrics(out.measured[sl], pred[sl], out.ankle_deg[sl], out.dt_s)
            m.update(peak_timing_abs_pct=abs(m["peak_timing_error_pct"]), work_abs_error=abs(m["positive_work_error"]))
            row.update({f"{who}_{k}": m[k] for k, *_ in METRICS})
        rows.append(row)
    return rows


def fold_row(subject: str, setting: str, res: Mapping[str, Any]) -> dict[str, Any]:
    """What one fold did and how it scored on the judged and the scored strides."""
    c = res["counters"]
    return {"subject": subject, "setting": setting, "fold": res["fold"].name, "same": res["c_equals_python"],
            "fitted_on_fit": res["fitted_on_fit"], "confirmed": res["confirmed"], "rolled_back": c["rolled_back"],
            "judged": stride_scores(res["judged"]), "scored": stride_scores(res["scored"])}


def sweep(subjects: Sequence[str], settings: Mapping[str, Mapping[str, Any]], work: Path) -> list[dict[str, Any]]:
    """One row per (subject, setting, fold)."""
    rows = []
    with Progress(len(subjects) * len(settings) * len(FOLDS), "held-out device evaluation") as bar:
        for s in subjects:
            fp = main_job_base(s, work)
            for name, setting in settings.items():
                for fold in FOLDS:
                    res = held_out(fp, s, fold, **_replay_kw(setting, fp.leaf_frac_bits))
                    rows.append(fold_row(s, name, res))
                    bar.step(note=f"{s} {name} {fold.name}")
    return rows


def per_subject(rows: Sequence[Mapping[str, Any]], setting: str, strides: str = "scored") -> dict[str, dict[str, float]]:
    """Subject -> the mean over its folds' ``strides`` ("scored" or "judged") of every base/device metric
    and of their difference (``delta_<metric>`` = device − base), the worst deviation from the base, and
    its counts of confirmed folds and of folds whose fit stride was rejected."""
    out: dict[str, dict[str, float]] = {}
    for s in dict.fromkeys(r["subject"] for r in rows if r["setting"] == setting):
        mine = [r for r in rows if r["setting"] == setting and r["subject"] == s]
        scores = [x for r in mine for x in r[strides]]
        v = {k: float(np.mean([x[k] for x in scores])) for k in scores[0] if k != "deviation"}
        v.update({f"delta_{k}": v[f"device_{k}"] - v[f"base_{k}"] for k, *_ in METRICS})
        v.update(deviation=max(x["deviation"] for x in scores), confirmed=sum(r["confirmed"] for r in mine),
                 no_update=sum(not r["fitted_on_fit"] for r in mine), folds=len(mine))
        out[s] = v
    return out


def _rule(head: str) -> str:
    return "|" + " --- |" * (head.count("|") - 1)


def ci_text(values: Sequence[float], digits: int = 3) -> str:
    """``+est [+lo, +hi]``: the median of per-subject ``values`` with its subject-bootstrap 95 % CI."""
    est, lo, hi = subject_bootstrap_ci(list(values))
    return f"{est:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]"


def summary(rows: Sequence[Mapping[str, Any]], settings: Sequence[str], strides: str = "scored") -> str:
    """Markdown, one row per setting: folds confirmed, subjects and confirmed folds worse than the base, the
    worst peak-error increase and deviation from the base, and per metric the median over subjects of
    device − base with its subject-bootstrap 95 % CI."""
    head = ("| setting | folds confirmed | fit stride rejected | confirmed folds worse (R²) | subjects worse (R²) | "
            "worst Δ peak error (abs.), N·m/kg | worst abs(device − base), N·m/kg | R² base → device (median) | "
            + " | ".join(f"Δ{label}{f', {unit}' if unit else ''} [95 % CI]" for _, label, unit, _ in METRICS)
            + " | Wilcoxon R² (n) | C == Python |")
    lines = [head, _rule(head)]
    for name in settings:
        rs = [r for r in rows if r["setting"] == name]
        if not rs:
            continue
        subj = per_subject(rows, name, strides)
        conf = [r for r in rs if r["confirmed"]]
        worse = sum(np.mean([x["device_r2"] - x["base_r2"] for x in r[strides]]) < 0 for r in conf)
        peak = max((x["device_peak_abs_error"] - x["base_peak_abs_error"] for r in conf for x in r[strides]),
                   default=0.0)
        dev = max((x["deviation"] for r in conf for x in r[strides]), default=0.0)
        w = wilcoxon_paired({s: v["device_r2"] for s, v in subj.items()}, {s: v["base_r2"] for s, v in subj.items()})
        b = np.median([v["base_r2"] for v in subj.values()])
        d = np.median([v["device_r2"] for v in subj.values()])
        cells = [ci_text([v[f"delta_{k}"] for v in subj.values()], 4 if k == "r2" else 3) for k, *_ in METRICS]
        lines.append(f"| {name} | {len(conf)} of {len(rs)} | {sum(not r['fitted_on_fit'] for r in rs)} | "
                     f"{worse} of {len(conf)} | {sum(v['delta_r2'] < 0 for v in subj.values())} of {len(subj)} | "
                     f"{peak:+.3f} | {dev:.3f} | {b:.3f} → {d:.3f} | " + " | ".join(cells) + " | "
                     + ("–" if w is None else f"{w['p']:.3g} ({w['n']})") + " | "
                     + ("yes" if all(r["same"] for r in rs) else "NO") + " |")
    return "\n".join(lines)


def subject_table(rows: Sequence[Mapping[str, Any]], setting: str, strides: str = "scored") -> str:
    """Markdown, one row per subject: base and device per metric (means over its folds' strides)."""
    subj = per_subject(rows, setting, strides)
    head = ("| subject | confirmed folds | " + " | ".join(f"{label} base → device" for _, label, _, _ in METRICS)
            + " | max abs(device − base) |")
    lines = [head, _rule(head)]
    for s, v in subj.items():
        lines.append(f"| {s} | {v['confirmed']} of {v['folds']} | "
                     + " | ".join(f"{v[f'base_{k}']:.3f} → {v[f'device_{k}']:.3f}" for k, *_ in METRICS)
                     + f" | {v['deviation']:.3f} |")
    return "\n".join(lines)


def report(rows: Sequence[Mapping[str, Any]], settings: Sequence[str]) -> str:
    """The held-out tables: scored strides (held out from fit and judge), then the judged strides."""
    n = len({r["subject"] for r in rows})
    return "\n".join([
        f"Held out: {n} subjects × {len(FOLDS)} folds; base on the other 17 subjects; scored strides = the other "
        "speed's two strides (neither fitted nor judged), the confirmed segment(s) run as the loop runs them "
        "(base + segments, do-no-harm bound); per subject the mean over its folds' strides; Δ = device − base, "
        "median over subjects [subject-bootstrap 95 % CI]", "", summary(rows, settings), "",
        "Judged strides (the other leg at the fit's speed; the judge selected the update on them: not held out "
        "from the selection)", "", summary(rows, settings, "judged")])


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m forestgen.study.judgesweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", nargs="*", default=None, help="default: all 18")
    ap.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS), metavar="NAME")
    ap.add_argument("--delta-sweep", action="store_true",
                    help="instead: the do-no-harm bound δ swept over " + ", ".join(
                        "none" if d is None else f"{d:g}" for d in DELTA_SWEEP) + " N·m/kg (normative and measured targets)")
    ap.add_argument("--per-subject", metavar="NAME", default=None, help="also the per-subject table of one setting")
    ap.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="also write heldout.md and heldout.json (the rows, for forestgen review --held-out)")
    args = ap.parse_args(argv)
    if args.out is not None:
        check_output_dir(args.out)
    if args.subjects:
        subjects = list(args.subjects)
    else:
        subjects = list_subjects()
    if args.delta_sweep:
        settings = {f"{t}, δ = {'none' if d is None else f'{d:g}'}": delta_setting(d, **({} if t == "normative" else
                                                                                     {"target": t}))
                    for t in ("normative", "measured") for d in DELTA_SWEEP}
    else:
        settings = {k: SETTINGS[k] for k in args.settings}
    with tempfile.TemporaryDirectory(prefix="fg_judge_") as work:
        rows = sweep(subjects, settings, Path(work))
    text = report(rows, list(settings))
    if args.per_subject:
        text += f"\n\nper subject, {args.per_subject} (scored strides)\n\n" + subject_table(rows, args.per_subject)
    print(text)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for path in (write_atomic(args.out / "heldout.md", text + "\n"),
                     write_atomic(args.out / "heldout.json", json.dumps({"settings": list(settings), "rows": rows}) + "\n")):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
