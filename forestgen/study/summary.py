"""The headline results: a few rows, each with the command that reproduces it, drawn from the main job's outputs.

``forestgen run`` writes ``results/summary.json`` from ``results/protocol/protocol.json``,
``results/personalise/heldout.json`` and ``results/bench/bench.json``; the README's results table is
:func:`markdown_table` of the snapshot in ``docs/results/summary.json`` (``python -m forestgen.study.summary
--readme README.md`` rewrites it, ``tests/study/test_summary.py`` checks that the two agree).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from ..core.errors import DataError, ForestgenError
from ..core.outputs import write_atomic
from .judgesweep import ci_text, per_subject
from .report import fmt_ci, write_json

EVALUATE = "forestgen evaluate"
BENCH = "forestgen bench --subjects 2014001 --no-peers"
BEGIN, END = "<!-- results:begin (python -m forestgen.study.summary --readme README.md) -->", "<!-- results:end -->"


@dataclass(frozen=True)
class Row:
    """One headline number: what was measured, the result as text, what it was scored on, its command."""

    what: str
    result: str
    scored_on: str
    command: str


def _p(p: float | None) -> str:
    return "—" if p is None else f"{p:.2g}"


def protocol_rows(result: dict) -> list[Row]:
    """Accuracy of the base forest and the baselines, and every contrast of the pre-specified primary family."""
    side = result["summary"]["side_by_side"]
    models, n = side["models"], len(result["subjects"])
    base = side["protocol_base"]
    scored = f"{n} subjects held out in turn; median [95 % CI]"
    cmd = EVALUATE if result["config"].get("feature_set") == "thigh4" else (
        f"{EVALUATE} --feature-set {result['config']['feature_set']}" + ("" if result["config"].get("causal", True)
                                                                         else " --zero-phase"))
    rows = [Row(f"R² of the base forest ({base}, {result['config']['n_estimators']} trees, depth "
                f"{result['config']['max_depth']})", fmt_ci(models[base]["r2_subject"]), scored, cmd)]
    for name in ("causal template", "impedance law"):
        if name in models:
            rows.append(Row(f"R² of the {name} (a baseline the device can compute)", fmt_ci(models[name]["r2_subject"]),
                            scored, cmd))
    for t in side["primary"]:
        if "same_as" in t or t.get("median_diff") is None:  # tested once under its first id, or a model missing
            continue
        rows.append(Row(f"{t['id']}: {t['a']} − {t['b']} (ΔR²)",
                        f"{t['median_diff']:+.3f} [{t['ci'][0]:+.3f}, {t['ci'][1]:+.3f}], Holm p {_p(t.get('p_holm'))}",
                        f"paired, n {t['n']}; Holm over {side['n_primary_tests']}", cmd))
    return rows


def bench_rows(result: dict) -> list[Row]:
    """The base model's cost on the Cortex-M4, C == Python, and which update policies fit the budget."""
    rows_, fits, budget = result["rows"], result["fits"], result["config"]["budget"]
    base = next(r for r in rows_ if r["iteration"] == 0)
    subjects = sorted({r["subject"] for r in rows_})
    scored = f"held-out cycle of {', '.join(subjects)}; M4 image, 168 MHz"
    out = [
        Row(f"Base model on the Cortex-M4 ({base['n_trees']} trees, {base['n_nodes']} nodes)",
            f"{base['m4_us_typical']:.0f} µs zero-wait, {base['m4_us_flash']:.0f} µs with flash wait states; "
            f"{base['model_bytes'] / 1024:.1f} KiB of tables", scored, BENCH),
        Row("C vs the Python fixed-point reference", f"{sum(int(r['mismatches']) for r in rows_)} mismatching outputs "
            f"({len(rows_)} models)", scored, BENCH),
    ]
    key = "fits_auto" if any("fits_auto" in p for p in fits.values()) else "fits"
    yes = [name for name, p in fits.items() if p[key]]
    no = [name for name, p in fits.items() if not p[key]]
    out.append(Row(f"Update policies within {budget['latency_us']:.0f} µs a tick and "
                   f"{budget['flash_bytes'] / 1024:.0f} KiB after every update",
                   f"{len(yes)} of {len(fits)} fit: {'; '.join(yes) or 'none'}" + (f" — not: {'; '.join(no)}" if no else ""),
                   scored, BENCH))
    return out


def heldout_rows(result: dict) -> list[Row]:
    """The device's own personalisation, held out (fit, judge and score on disjoint strides): per setting with
    the device's defaults, the median over subjects of device − base R² and peak plantar-flexion torque error
    with their CIs, the folds confirmed and the worst deviation from the base."""
    out = []
    for setting in result["settings"]:
        if "defaults" not in setting:
            continue
        subj = per_subject(result["rows"], setting)
        r2 = ci_text([v["delta_r2"] for v in subj.values()], 4)
        peak = ci_text([v["delta_peak_abs_error"] for v in subj.values()])
        mine = [r for r in result["rows"] if r["setting"] == setting]
        target = {"normative": "the normative torque", "measured": "a rig's measured torque"}.get(
            setting.split(" ")[0], setting)
        out.append(Row(f"The device personalising itself towards {target}: device − base",
                       f"ΔR² {r2}, Δ peak PF error {peak} N·m/kg; {sum(r['confirmed'] for r in mine)} of {len(mine)} "
                       f"folds confirmed; ≤ {max(v['deviation'] for v in subj.values()):.2f} N·m/kg from the base",
                       f"{len(subj)} subjects × {len(mine) // max(len(subj), 1)} folds; scored strides neither fitted "
                       "nor judged", "python -m forestgen.study.judgesweep"))
    return out


def summarize(results_dir: Path) -> list[Row]:
    """Rows of every main-job output present under ``results_dir`` (protocol/, personalise/, bench/)."""
    rows: list[Row] = []
    for rel, make in (("protocol/protocol.json", protocol_rows), ("personalise/heldout.json", heldout_rows),
                      ("bench/bench.json", bench_rows)):
        path = Path(results_dir) / rel
        if path.is_file():
            rows += make(json.loads(path.read_text(encoding="utf-8")))
    return rows


def write_summary(results_dir: Path) -> Path | None:
    """``results_dir/summary.json`` of :func:`summarize` (None when there is nothing to summarise)."""
    rows = summarize(results_dir)
    return write_json(Path(results_dir) / "summary.json", [asdict(r) for r in rows]) if rows else None


def load_rows(path: Path) -> list[Row]:
    """The rows of a ``summary.json``."""
    try:
        return [Row(**r) for r in json.loads(Path(path).read_text(encoding="utf-8"))]
    except (OSError, ValueError, TypeError) as exc:
        raise DataError(f"{path}: not a results summary ({exc})") from exc


def markdown_table(rows: list[Row]) -> str:
    """The README's results table."""
    lines = ["| result | measured | on | command |", "| --- | --- | --- | --- |"]
    lines += [f"| {r.what} | {r.result} | {r.scored_on} | `{r.command}` |" for r in rows]
    return "\n".join(lines)


def readme_with_table(readme: str, rows: list[Row]) -> str:
    """``readme`` with the text between the results markers replaced by :func:`markdown_table`."""
    pattern = re.compile(re.escape(BEGIN) + r"\n(?:.*?\n)?" + re.escape(END), re.DOTALL)
    if not pattern.search(readme):
        raise DataError("the README has no results markers")
    return pattern.sub(lambda _: f"{BEGIN}\n{markdown_table(rows)}\n{END}", readme)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m forestgen.study.summary", description=__doc__.splitlines()[0])
    ap.add_argument("summary", nargs="?", type=Path, default=Path("docs/results/summary.json"),
                    help="a summary.json (default: the snapshot docs/results/summary.json)")
    ap.add_argument("--readme", type=Path, help="rewrite this README's results table from the summary")
    args = ap.parse_args(argv)
    try:
        rows = load_rows(args.summary)
        if args.readme:
            write_atomic(args.readme, readme_with_table(args.readme.read_text(encoding="utf-8"), rows))
        else:
            print(markdown_table(rows))
    except (ForestgenError, OSError) as exc:
        print(f"{ap.prog}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
