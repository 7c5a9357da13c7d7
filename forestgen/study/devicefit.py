"""The device pipeline against a host fit (docs/personalise.md, "Device pipeline vs host fit").

``python -m forestgen.study.devicefit``: for each held-out subject, the main job's base on the other 17
(:func:`forestgen.firmware.replay.main_job_base`) and the subject's recorded walk (C4/r C4/l three times, then C5/r C5/l three times)
through the device task's Python specification (:class:`~forestgen.device.personalise.Personaliser`: its own
heel strikes at 100 Hz, resampling, normative target, gates, trial and confirm), three ways:

* **device** — the update fitted by the device's integer fitter (:func:`forestgen.fit_segment_q`, what
  the C task fits word for word), speed-aware (the loop runs base + the current band's segment);
* **host** — the same pipeline and the same cycles, the update fitted by the host's float fitter
  (:func:`forestgen.forest.fastfit.fit_forest`, scikit-learn's CART on the same integer X and target, all
  features per node), its leaves rounded into the leaf Q format;
* **device, plain** — the device fit with ``speed_aware = 0`` (every segment runs at both speeds).

R² vs the measured torque of what the loop ran, on the same ticks for the three runs (after the
latest of their first confirms).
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
from ..data.gait import load_cycles
from ..device.features import DeviceFeatureConfig
from ..device.personalise import Personaliser, default_config, normative_table, walking_stream
from ..firmware.replay import main_job_base
from ..fixed.fixedpoint import layout_tree, pack_segment
from ..forest.fastfit import fit_forest
from ..update.blob import BaseAbi
from ..update.provision import Provision

RUNS = ("device", "host", "device, plain")


class HostFitPersonaliser(Personaliser):
    """The device pipeline with the update fitted on the host: float CART (fastfit) on the same cycle."""

    def fit(self, X: np.ndarray, target: np.ndarray, seed: int) -> Any:
        c = self.cfg
        trees = fit_forest(np.asarray(X, float), np.asarray(target, float), c.n_trees, c.max_depth, seed)
        zero = np.zeros(c.n_features, dtype=np.int64)  # X and the target are already integers: x <= floor(t)
        return pack_segment([layout_tree(t, zero, f"host tree {i}") for i, t in enumerate(trees)], c.weight,
                             "host fit", 0)


def run_outputs(task: Personaliser, X: np.ndarray) -> tuple[list[tuple[int, str]], np.ndarray]:
    """``run_stream`` plus the output of the model the loop ran at every tick (leaf Q), as the C
    harness records it: tick k runs the model in place before its sample and step."""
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


WALK = (("C4", "r"), ("C4", "l")) * 3 + (("C5", "r"), ("C5", "l")) * 3  # comfortable, then fast


def compare(subject: str, work: Path, walk: Sequence[tuple[str, str]] = WALK, repeats: int = 1) -> dict[str, Any]:
    """Counters of each run, and R² vs the measured torque of the base and of each run on the same
    ticks: those after the latest of the runs' first confirms (none when a run confirmed nothing)."""
    fp = main_job_base(subject, work)
    ref = load_cycles()
    ds = build_dataset(ref, FeatureConfig("thigh4", causal=True))
    table, _ = normative_table(ref, fp.leaf_frac_bits, exclude_subjects=[subject])
    stream = walking_stream(subject, DeviceFeatureConfig.from_forest(fp), walk, repeats)
    abi, base = BaseAbi.from_forest(fp), list(fp.segments[:1])
    row: dict[str, Any] = {"subject": subject, "runs": {}}
    unit = Provision.new()  # a unit of this run (its board key never fixed)
    outs, firsts = {"base": fp.predict_q(stream.X)}, []
    for name in RUNS:
        cfg = default_config(fp, ds.X[ds.groups != subject], speed_aware=0 if name.endswith("plain") else 1)
        task = (HostFitPersonaliser if name == "host" else Personaliser)(cfg, base, abi, table, unit)
        events, outs[name] = run_outputs(task, stream.X)
        firsts.append(next((k for k, e in events if e == "confirmed"), None))
        row["runs"][name] = dict(confirmed=task.confirmed, rolled_back=task.rolled_back)
    if None not in firsts:
        after = slice(max(firsts) + 1, None)
        row["ticks"] = int(stream.X.shape[0] - max(firsts) - 1)
        row["r2"] = {n: r2_score(stream.torque[after], o[after] * 2.0**-fp.leaf_frac_bits) for n, o in outs.items()}
    return row


def table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: per subject confirms / rollbacks per run and R² on the common ticks; paired medians."""
    lines = ["| subject | " + " | ".join(f"{n}: confirmed / rolled back" for n in RUNS) + " | ticks scored | R² base | "
             + " | ".join(f"R² {n}" for n in RUNS) + " |", "|" + " --- |" * (2 * len(RUNS) + 3)]
    for r in rows:
        cells = [f"{v['confirmed']} / {v['rolled_back']}" for v in r["runs"].values()]
        cells += [str(r["ticks"]), *(f"{r['r2'][n]:.3f}" for n in ("base", *RUNS))] if "r2" in r else [""] * (len(RUNS) + 2)
        lines.append(f"| {r['subject']} | " + " | ".join(cells) + " |")
    scored = [r for r in rows if "r2" in r]
    lines.append("")
    for a, b in (("device", "host"), ("device", "device, plain"), ("device", "base"), ("host", "base")):
        if scored:
            d = np.array([r["r2"][a] - r["r2"][b] for r in scored])
            lines.append(f"- {a} − {b}, paired over the {d.size} subjects where every run confirmed (of {len(rows)}): "
                         f"median {np.median(d):+.4f}, mean {d.mean():+.4f}, higher in {int((d > 0).sum())}, "
                         f"lower in {int((d < 0).sum())}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m forestgen.study.devicefit", description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", nargs="+", default=None, help="held-out subjects (default: all 18, ~3 min)")
    args = ap.parse_args(argv)
    if not args.subjects:
        from ..data.gait import load_cycles

        args.subjects = sorted({c.subject for c in load_cycles()})
    rows = []
    with tempfile.TemporaryDirectory(prefix="fg_devfit_") as work, Progress(len(args.subjects), "device vs host") as bar:
        for s in args.subjects:
            rows.append(compare(s, Path(work)))
            bar.step(note=s)
    print("walk: C4/r C4/l three times, then C5/r C5/l three times; base on the other 17 (thigh4, causal); 10-tree "
          "depth-6 updates, normative target, the task's defaults; R² vs the measured torque of what the loop ran, "
          "on the ticks after the latest of the three runs' first confirms\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
