"""The device pipeline against a host fit (docs/personalise.md, "Device pipeline vs host fit").

``python -m forestgen.study.devicefit``: for each subject, the main job's base on the other 17
(:func:`forestgen.firmware.replay.main_job_base`) and the four held-out folds of
:data:`forestgen.firmware.replay.FOLDS` (fit one stride, judge the other leg's at that speed, score the
other speed's two strides) through the device task's Python specification
(:class:`~forestgen.device.personalise.Personaliser`: its own heel strikes at 100 Hz, resampling,
normative target, gates, trial and confirm, the do-no-harm bound), two ways:

* **device** — the update fitted by the device's integer fitter (:func:`forestgen.fit_segment_q`, what
  the C task fits word for word);
* **host** — the same pipeline and the same cycles, the update fitted by the host's float fitter
  (:func:`forestgen.forest.fastfit.fit_forest`, scikit-learn's CART on the same integer X and target, all
  features per node), its leaves rounded into the leaf Q format.

Scored with :mod:`forestgen.study.judgesweep`'s :func:`stride_scores` on the scored strides (what the
confirmed segment does on strides neither fitted nor judged; a fold that confirmed nothing scores the
base); per subject the mean over its folds, across subjects the median of the paired differences with
a subject-bootstrap 95 % CI. (Speed-aware against plain averaging is not compared: on the held-out
strides of the other speed both run base + the one confirmed segment.)
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.progress import Progress
from ..data.gait import list_subjects
from ..device.personalise import Personaliser, run_stream
from ..firmware.replay import FOLDS, device_world, fold_outcome, main_job_base
from ..fixed.fixedpoint import layout_tree, pack_segment
from ..forest.fastfit import fit_forest
from ..update.blob import BaseAbi
from ..update.provision import Provision
from .evaluation import subject_bootstrap_ci
from .judgesweep import stride_scores

RUNS = ("device", "host")


class HostFitPersonaliser(Personaliser):
    """The device pipeline with the update fitted on the host: float CART (fastfit) on the same cycle."""

    def fit(self, X: np.ndarray, target: np.ndarray, seed: int) -> Any:
        c = self.cfg
        trees = fit_forest(np.asarray(X, float), np.asarray(target, float), c.n_trees, c.max_depth, seed)
        zero = np.zeros(c.n_features, dtype=np.int64)  # X and the target are already integers: x <= floor(t)
        return pack_segment([layout_tree(t, zero, f"host tree {i}") for i, t in enumerate(trees)], c.weight,
                             "host fit", 0)


def run_outputs(task: Personaliser, X: np.ndarray) -> tuple[list[tuple[int, str]], np.ndarray]:
    """``run_stream`` plus the output of the model the loop ran at every tick (leaf Q, before the
    do-no-harm bound), as the C harness records it: tick k runs the model in place before its sample
    and step."""
    X = np.asarray(X, dtype=np.int16)
    out = np.zeros(X.shape[0], dtype=np.int64)
    events, start, model = [], 0, task.model()
    for k, x in enumerate(X):
        task.sample(x)
        ev = task.step()
        if ev != "none":
            out[start : k + 1] = model.predict_q(X[start : k + 1])
            events.append((k, ev))
            start, model = k + 1, task.model()
    out[start:] = model.predict_q(X[start:])
    return events, out


def compare(subject: str, work: Path) -> list[dict[str, Any]]:
    """Per fold and run: confirmed or not, and the scored strides' R² of base and device."""
    fp = main_job_base(subject, work)
    abi = BaseAbi.from_forest(fp)
    rows = []
    unit = Provision.new()  # a unit of this run (its board key never fixed)
    for fold in FOLDS:
        w = device_world(fp, subject, fold.walk)
        for name in RUNS:
            task = (HostFitPersonaliser if name == "host" else Personaliser)(w["config"], list(fp.segments), abi,
                                                                            w["table"], unit)
            events = run_stream(task, w["stream"].X)
            out = fold_outcome(fp, subject, fold, w["stream"], events, [a[0] for a in task.ab.confirmed],
                               w["config"].delta)
            sc = stride_scores(out["scored"])
            rows.append({"subject": subject, "fold": fold.name, "run": name, "confirmed": out["confirmed"],
                         "base_r2": float(np.mean([x["base_r2"] for x in sc])),
                         "r2": float(np.mean([x["device_r2"] for x in sc]))})
    return rows


def table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: per subject the confirmed folds and the mean scored R² per run; paired differences."""
    subjects = list(dict.fromkeys(r["subject"] for r in rows))

    def mean(s: str, run: str, key: str) -> float:
        return float(np.mean([r[key] for r in rows if r["subject"] == s and r["run"] == run]))

    lines = ["| subject | " + " | ".join(f"{n}: confirmed folds" for n in RUNS) + " | R² base | "
             + " | ".join(f"R² {n}" for n in RUNS) + " |", "|" + " --- |" * (2 * len(RUNS) + 2)]
    for s in subjects:
        conf = [sum(r["confirmed"] for r in rows if r["subject"] == s and r["run"] == n) for n in RUNS]
        lines.append(f"| {s} | " + " | ".join(f"{c} of {len(FOLDS)}" for c in conf) + f" | {mean(s, 'device', 'base_r2'):.3f} | "
                     + " | ".join(f"{mean(s, n, 'r2'):.3f}" for n in RUNS) + " |")
    lines.append("")
    for a, b in (("device", "host"), ("device", "base"), ("host", "base")):
        d = [mean(s, a, "r2") - (mean(s, "device", "base_r2") if b == "base" else mean(s, b, "r2")) for s in subjects]
        est, lo, hi = subject_bootstrap_ci(d)
        lines.append(f"- {a} − {b} (scored strides, per subject the mean over its folds, {len(d)} subjects): median "
                     f"{est:+.4f} [{lo:+.4f}, {hi:+.4f}], higher in {sum(x > 0 for x in d)}, lower in {sum(x < 0 for x in d)}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m forestgen.study.devicefit", description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", nargs="+", default=None, help="held-out subjects (default: all 18)")
    args = ap.parse_args(argv)
    if not args.subjects:
        args.subjects = list_subjects()
    rows = []
    with tempfile.TemporaryDirectory(prefix="fg_devfit_") as work, Progress(len(args.subjects), "device vs host") as bar:
        for s in args.subjects:
            rows += compare(s, Path(work))
            bar.step(note=s)
    print("held-out folds (fit one stride, judge the other leg's at that speed, score the other speed's two); base "
          "on the other 17 (thigh4, causal); 10-tree depth-6 updates, normative target, the task's defaults\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
