"""What the trial judge does across subjects (docs/personalise.md, "The trial judge").

``python -m forestgen.study.judgesweep``: for each held-out subject, the main job's base on the other 17
(:func:`forestgen.firmware.replay.main_job_base`), the device task over the subject's recorded walk (``forestgen
personalise``'s :func:`~forestgen.firmware.replay.replay`, C checked against Python) once per judge
setting: the normative target with ``worse_pct`` 50 (the old default) and stricter values, the
normative target judged on the rig's measured torque, and the measured target. Per setting: walks
with a confirm, rollbacks, and R² vs the measured torque of the base and of what the device ran on
the ticks after the first confirm (each run scored on its own ticks after its confirm).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.progress import Progress
from ..firmware.replay import main_job_base, replay
from .hslag import WALKS

# name -> replay keywords
SETTINGS: dict[str, dict[str, Any]] = {
    "normative, worse 50 %": dict(worse_pct=50),
    "normative, worse 20 %": dict(worse_pct=20),
    "normative, worse 10 %": dict(worse_pct=10),
    "normative, worse 0 %": dict(worse_pct=0),
    "normative, rig judges (50 %)": dict(worse_pct=50, rig=True),
    "normative, rig judges (20 %)": dict(worse_pct=20, rig=True),
    "measured, rig judges (50 %)": dict(worse_pct=50, target="measured"),
    "measured, rig judges (20 %)": dict(worse_pct=20, target="measured"),
    "measured, rig judges (0 %)": dict(worse_pct=0, target="measured"),
}


def sweep(subjects: Sequence[str], walk: Sequence[tuple[str, str]], settings: Sequence[str], work: Path,
          repeats: int = 3) -> list[dict[str, Any]]:
    """One row per (subject, setting): counters, whether C == Python, and the R² after the first confirm."""
    rows = []
    with Progress(len(subjects) * len(settings), "trial judge") as bar:
        for s in subjects:
            fp = main_job_base(s, work)
            for name in settings:
                res = replay(fp, s, walk, repeats, **SETTINGS[name])
                rows.append(dict(subject=s, setting=name, confirmed=res["counters"]["confirmed"],
                                 rolled_back=res["counters"]["rolled_back"], same=res["c_equals_python"],
                                 **res["r2"]))
                bar.step(note=f"{s} {name}")
    return rows


def summary(rows: Sequence[dict[str, Any]], settings: Sequence[str]) -> str:
    """Markdown: per setting, walks with a confirm, rollbacks, and the R² after the confirm."""
    n = len({r["subject"] for r in rows})
    lines = [f"| judge ({n} subjects) | walks with a confirm | rollbacks | R² after the confirm: base → device, median "
             "| device − base: median | lower than base | C == Python |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name in settings:
        rs = [r for r in rows if r["setting"] == name]
        done = [r for r in rs if "device_measured" in r]
        cell, diff, lower = "", "", ""
        if done:
            b = np.array([r["base_measured"] for r in done])
            d = np.array([r["device_measured"] for r in done])
            cell, diff = f"{np.median(b):.3f} → {np.median(d):.3f}", f"{np.median(d - b):+.4f}"
            lower = f"{int((d < b).sum())} of {len(done)}"
        same = "yes" if all(r["same"] for r in rs) else "NO"
        lines.append(f"| {name} | {sum(r['confirmed'] > 0 for r in rs)} of {len(rs)} | "
                     f"{sum(r['rolled_back'] for r in rs)} | {cell} | {diff} | {lower} | {same} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m forestgen.study.judgesweep", description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", nargs="*", default=None, help="default: all 18")
    ap.add_argument("--walk", choices=sorted(WALKS), default="C4", help="replayed walk (× 3; default C4)")
    ap.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS), metavar="NAME")
    args = ap.parse_args(argv)
    if args.subjects:
        subjects = list(args.subjects)
    else:
        from ..data.gait import load_cycles

        subjects = sorted({c.subject for c in load_cycles()})
    with tempfile.TemporaryDirectory(prefix="fg_judge_") as work:
        rows = sweep(subjects, WALKS[args.walk], args.settings, Path(work))
    print(f"walk {args.walk} × 3, base on the other 17, R² vs the measured torque on each run's ticks after its "
          "first confirm\n")
    print(summary(rows, args.settings))
    print("\nper subject (device R² after the confirm; blank: nothing confirmed)\n")
    print("| subject | " + " | ".join(args.settings) + " |")
    print("|" + " --- |" * (len(args.settings) + 1))
    for s in subjects:
        cells = []
        for name in args.settings:
            r = next(r for r in rows if r["subject"] == s and r["setting"] == name)
            cells.append(f"{r['base_measured']:.3f} → {r['device_measured']:.3f}" if "device_measured" in r else
                         f"(rb {r['rolled_back']})")
        print(f"| {s} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
