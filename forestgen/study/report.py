"""Readable outputs of the protocol: a Markdown report beside the study's figures, JSON, plots."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import OutputError
from ..core.outputs import write_atomic
from .protocol import STUDY_FIGURES


def write_json(path: Path, obj: Any) -> Path:
    """``obj`` as indented UTF-8 JSON (numpy values as Python numbers), written atomically."""
    return write_atomic(path, json.dumps(obj, indent=1, default=_json_default, ensure_ascii=False) + "\n")


def make_dir(folder: Path) -> Path:
    """Create an output folder (and its parents); OutputError when that is impossible."""
    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create output folder {folder}: {exc.strerror}") from exc
    if not Path(folder).is_dir():
        raise OutputError(f"{folder} is not a folder")
    return Path(folder)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def fmt_ci(v: list | None, digits: int = 3) -> str:
    """``est [lo, hi]`` of a ``[est, lo, hi]`` triple, or empty."""
    return "" if not v else f"{v[0]:.{digits}f} [{v[1]:.{digits}f}, {v[2]:.{digits}f}]"


def _fmt_test(t: dict | None, holm_key: str | None = None) -> str:
    """A paired contrast: ``Δ [CI] p (n)`` (+ Holm p), a reference to the identical test, or empty."""
    if not t:
        return ""
    if "same_as" in t:
        return f"= {t['same_as']}"
    ci = f"{t['median_diff']:+.3f} [{t['ci'][0]:+.3f}, {t['ci'][1]:+.3f}]"
    p = "p —" if t.get("p") is None else f"p {t['p']:.3g}"
    holm = f", Holm {t[holm_key]:.3g}" if holm_key and t.get(holm_key) is not None else ""
    return f"{ci} {p}{holm} (n {t['n']})"


def _design_title(design: str, titles: dict) -> str:
    if design.startswith("cross-speed "):
        direction = design.split(" ", 1)[1]
        which = "comfortable → fast, the study's direction" if direction == "C4→C5" else (
            "fast → comfortable" if direction == "C5→C4" else direction)
        return f"Cross-speed {direction} ({which}): adapt on one speed's 2 cycles, score on the other speed's"
    return titles.get(design, design)


def _widened_line(w: dict) -> str:
    """How many normative windows had to be widened (docs/protocol.md), and which."""
    cycles = "; ".join(f"{c['cycle']} {c['speed_m_s']:.2f} m/s → ±{c['window_m_s']:g} m/s ({c['n_reference']} cycles)"
                       for c in w["widened"])
    return (f"Normative window ±{w['window_m_s']:g} m/s widened (doubled until a reference cycle is in it) for "
            f"{len(w['widened'])} of {w['n_cycles']} cycles" + (f": {cycles}." if cycles else "."))


def protocol_markdown(result: dict) -> str:
    """The protocol's Markdown report: per design and policy, one row per iteration."""
    s = result["summary"]
    cfg = result["config"]
    lines = [
        "# Protocol results (" + ("real data: Schreiber & Moissenet 2019 subset" if result.get("data", "schreiber2019")
                                 == "schreiber2019" else f"data: {result['data']}") + ")",
        "",
        f"Feature set `{cfg['feature_set']}`; base {cfg['n_estimators']} trees depth {cfg['max_depth']}; "
        f"updates {cfg['update_n_estimators']} trees depth {cfg['update_max_depth']}; "
        f"{len(result['subjects'])} test subjects (leave-one-subject-out); {result['elapsed_s']:.0f} s.",
        "",
    ]
    mode = "causal (the device's)" if cfg.get("causal", True) else "zero-phase (the study's offline features: a replication)"
    lines += [f"Features: {mode}.", ""]
    mc = s.get("multiple_comparisons")
    if mc:
        lines += [
            "Statistics: every score is first reduced to one value per subject (the median over its held-out strides "
            "and orders); contrasts are paired by subject: median difference of per-subject median R² with its "
            "subject-bootstrap 95 % CI, two-sided Wilcoxon p, n = subjects whose difference is not zero. "
            f"{mc['method']}: {mc['n_primary']} tests; the other {mc['n_exploratory']} tests are exploratory "
            f"({mc['exploratory']}); `= …` marks a test of models identical to an earlier one (not tested again). "
            "The remaining design's scored cycles change with k: it is described, not tested.",
            "",
            "Speed-aware: the same models predicting with the base plus only the segments fitted in the scored "
            "cycle's speed band (stride time < 1.0 s = fast), beside plain averaging over all segments.",
            "",
            "Policies: ζ = 0.95 is forestgen's default update threshold (`HybridForestRegressor(policy=None)`), "
            "not the study's: the study used ζ = 0.99 (row `ζ=0.99`).",
            "",
        ]
    if s.get("side_by_side"):
        lines += side_by_side_markdown(s["side_by_side"])
    if s["designs"].get("held-out"):
        lines += _study_side_by_side(s["designs"])
    titles = {
        "held-out": "Held-out cycle, adaptation stream = the subject's 3 other cycles in every rotation",
        "remaining": "The study's design: every rotation of the 4 cycles, state k scored on the 4 − k cycles not yet shown (the scored set shrinks)",
        "same-speed": "Same speed: adapt on one cycle, score on the other cycle of the same speed (closest to the study)",
        "cross-speed": "Cross-speed: adapt on one speed's 2 cycles, score on the other speed's",
        "normative": "Amputee variant: stream targets = normative torque; R² vs the subject's own torque (and vs the normative target)",
    }
    for design, per_policy in s["designs"].items():
        lines += [f"## {_design_title(design, titles)}", ""]
        has_norm = any("r2_vs_normative_mean" in e for rows in per_policy.values() for e in rows)
        has_band = any("r2_speed_aware_mean" in e for rows in per_policy.values() for e in rows)
        head = ("| policy | k | R² mean | R² median | subject R² [CI] | RMSE N·m/kg | abs. peak err N·m/kg | abs. peak timing err % "
                "| abs. work err J/kg | update rate | trees | nodes | fit ms | predict ms/cycle | ΔR² k vs k−1 [CI] p | ΔR² k vs 0 [CI] p |")
        if has_norm:
            head += " R² vs normative |"
        if has_band:
            head += " R² speed-aware mean / median, Δ vs plain [CI] p |"
        lines += [head, "|" + "---|" * (head.count("|") - 1)]
        for policy, rows in per_policy.items():
            for e in rows:
                row = (
                    f"| {policy} | {e['iteration']} | {e['r2_mean']:.3f} | {e['r2_median']:.3f} | {fmt_ci(e.get('r2_subject'))} | "
                    f"{_sub(e, 'rmse')} | {_sub(e, 'peak_error')} | {_sub(e, 'peak_timing_error_pct', 1)} | "
                    f"{_sub(e, 'positive_work_error')} | {e['update_rate']:.2f} | {e['trees_mean']:.0f} | {e['nodes_mean']:.0f} | "
                    f"{e['fit_ms_mean']:.1f} | {e['predict_ms_mean']:.2f} | {_fmt_test(e.get('test_vs_prev'))} | "
                    f"{_fmt_test(e.get('test_vs_base'))} |"
                )
                if has_norm:
                    row += f" {e.get('r2_vs_normative_mean', float('nan')):.3f} |"
                if has_band:
                    row += (f" {e.get('r2_speed_aware_mean', float('nan')):.3f} / {e.get('r2_speed_aware_median', float('nan')):.3f}"
                            f" {_fmt_test(e.get('test_speed_aware'))} |")
                lines.append(row)
        lines.append("")
        if design == "normative" and result.get("normative_windows"):
            lines += [_widened_line(result["normative_windows"]), ""]
    if "individual" in s:
        i = s["individual"]
        lines += [
            "## Pure individual model (100 trees depth 10 on the 3 stream cycles, scored on the held-out cycle)",
            "",
            f"R² mean {i['r2_mean']:.3f}, median {i['r2_median']:.3f}; subject R² {fmt_ci(i.get('r2_subject'))}; "
            f"RMSE {fmt_ci(i.get('rmse_subject'))} N·m/kg.",
            "",
        ]
        if i.get("tests_vs_hybrid"):
            lines += ["| hybrid policy (final k, held-out) vs individual | ΔR² hybrid − individual [CI] p (exploratory) |",
                      "|---|---|"]
            for policy, t in i["tests_vs_hybrid"].items():
                lines.append(f"| {policy} | {_fmt_test(t)} |")
            lines.append("")
    return "\n".join(lines) + "\n"


def _sub(e: dict, key: str, digits: int = 3) -> str:
    """The per-subject median of a score (without its CI: the side-by-side table carries those)."""
    v = e.get(f"{key}_subject")
    return "" if not v else f"{v[0]:.{digits}f}"


def side_by_side_markdown(side: dict) -> list[str]:
    """The side-by-side table, the primary family and the decision rule's outcome."""
    base = side["protocol_base"]
    lines = [
        "## Side by side on the same held-out strides (baselines, forests, hybrids)",
        "",
        "Every model scored on each test subject's 4 cycles (docs/protocol.md, \"Primary analysis\"): per-cycle median R², "
        "then per subject the median over its strides and across subjects the median with its subject-bootstrap 95 % CI. "
        f"`{base}` is the protocol's base; the hybrids use the policy `{side['primary_policy']}`.",
        "",
        "| model | strides (subjects) | R² per-cycle median | R² [CI] | RMSE N·m/kg [CI] | abs. peak PF torque err N·m/kg [CI] "
        "| abs. peak timing err % [CI] | abs. positive work err J/kg [CI] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, m in side["models"].items():
        label = f"{name} (protocol base)" if m.get("protocol_base") else name
        lines.append(f"| {label} | {m['n']} ({m['n_subjects']}) | {m['r2_median']:.3f} | {fmt_ci(m.get('r2_subject'))} | "
                     f"{fmt_ci(m.get('rmse_subject'))} | {fmt_ci(m.get('peak_error_subject'))} | "
                     f"{fmt_ci(m.get('peak_timing_error_pct_subject'), 1)} | {fmt_ci(m.get('positive_work_error_subject'))} |")
    lines += ["", "### Primary family (pre-specified, Holm over these tests only)", "",
              "| # | contrast (per-subject median R², A − B) | median Δ [95 % CI] | n (paired) | Wilcoxon p | Holm p |",
              "|---|---|---|---|---|---|"]
    for f in side["primary"]:
        if "missing" in f:
            lines.append(f"| {f['id']} | {f['a']} − {f['b']} | not run ({', '.join(f['missing'])} missing) | | | |")
            continue
        p = "—" if f.get("p") is None else f"{f['p']:.3g}"
        holm = "—" if f.get("p_holm") is None else f"{f['p_holm']:.3g}"
        lines.append(f"| {f['id']} | {f['a']} − {f['b']} | {f['median_diff']:+.4f} [{f['ci'][0]:+.4f}, {f['ci'][1]:+.4f}] | "
                     f"{f['n']} ({f['n_paired']}) | {p} | {holm} |")
    d = side["decision"]
    lines += ["", ("**Decision rule met**: the phase forest beats every causal baseline (CI above 0, Holm p < 0.05) and the "
                   f"oracle template by {d['oracle_margin']:+.4f} per-cycle median R²." if d["phase_forest_wins"] else
                   "**Decision rule not met** (the phase forest does not become the default): " + "; ".join(d["failed"]) + "."),
              ""]
    return lines


def _study_side_by_side(designs: dict) -> list[str]:
    held = designs["held-out"]
    always = held.get("always (ζ=1.0)") or next(iter(held.values()))
    base = always[0]["r2_mean"]
    final = always[-1]["r2_mean"]
    lines = [
        "## Side by side with the study (Dey et al.)",
        "",
        "| figure | study | here |",
        "|---|---|---|",
        f"| base model R² (inter-individual) | {STUDY_FIGURES['base_r2']:.2f} | {base:.3f} |",
        f"| R² after updates (held-out design, k = {always[-1]['iteration']}) | {STUDY_FIGURES['after_updates_r2']:.2f} | {final:.3f} |",
    ]
    same = designs.get("same-speed", {}).get("always (ζ=1.0)")
    if same:
        lines.append(f"| R² after 1 update at the same speed (same-speed design) | — | {same[0]['r2_mean']:.3f} → {same[-1]['r2_mean']:.3f} |")
    z = held.get("ζ=0.95")
    if z:
        cost = 100.0 * (final - z[-1]["r2_mean"]) / max(abs(final), 1e-12)
        trees = f"{z[-1]['trees_mean']:.0f} vs {always[-1]['trees_mean']:.0f} trees"
        lines.append(f"| R² cost of ζ = 0.95 vs always updating | {STUDY_FIGURES['zeta_0.95_r2_cost_pct']:.1f} % | {cost:.1f} % ({trees}) |")
    lines.append("")
    return lines


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> Path:
    """Lay out, save (110 dpi PNG, atomically) and close a figure."""
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png")
    pyplot().close(fig)
    return write_atomic(path, buf.getvalue())


def write_outputs(out_dir: Path, stem: str, result: dict, markdown: str, plots, echo: bool = True) -> list[str]:
    """``stem.json`` + ``stem.md`` (atomic) and the figures of ``plots(result, out_dir)``; with
    ``echo`` the Markdown and the written paths are printed too."""
    out_dir = make_dir(Path(out_dir))
    write_json(out_dir / f"{stem}.json", result)
    write_atomic(out_dir / f"{stem}.md", markdown)
    figures = [str(p) for p in plots(result, out_dir)]
    if echo:
        print(markdown)
        print(f"wrote {out_dir / stem}.json, {stem}.md and figures: {', '.join(figures)}")
    return figures


def protocol_plots(result: dict, out_dir: Path) -> list[Path]:
    """R²/RMSE vs iteration per policy, time vs iteration, predicted-vs-target curves (if present)."""
    plt = pyplot()

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    designs = result["summary"]["designs"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    held = designs.get("held-out", {})
    for policy, rows in held.items():
        k = [e["iteration"] for e in rows]
        axes[0].plot(k, [e["r2_mean"] for e in rows], marker="o", label=policy)
        axes[1].plot(k, [e["rmse_mean"] for e in rows], marker="o", label=policy)
        axes[2].plot(k, [e["trees_mean"] for e in rows], marker="o", label=policy)
    axes[0].axhline(0.98, color="grey", ls=":", lw=1, label="study after updates (0.98)")
    axes[0].axhline(0.86, color="grey", ls="--", lw=1, label="study base (0.86)")
    for ax, t in zip(axes, ("R² on held-out cycle", "RMSE (N·m/kg)", "trees in model")):
        ax.set_xlabel("update iteration k")
        ax.set_title(t)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    paths.append(save_figure(fig, out_dir / "accuracy_per_update.png"))

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for policy, rows in held.items():
        k = [e["iteration"] for e in rows]
        axes[0].plot(k[1:], [e["fit_ms_mean"] for e in rows[1:]], marker="o", label=policy)
        axes[1].plot(k, [e["predict_ms_mean"] for e in rows], marker="o", label=policy)
    axes[0].set_title("update fit time (ms, when updated)")
    axes[1].set_title("prediction time per 200-sample cycle (ms, Python)")
    for ax in axes:
        ax.set_xlabel("update iteration k")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    paths.append(save_figure(fig, out_dir / "time_per_update.png"))

    curves = result.get("curves")
    if curves:
        fig, ax = plt.subplots(figsize=(7, 4))
        pct = np.linspace(0, 100, len(curves["target"]))
        ax.plot(pct, curves["target"], color="k", lw=2, label="measured torque")
        for label, y in curves["predictions"].items():
            ax.plot(pct, y, label=label)
        ax.set_xlabel("gait cycle (%)")
        ax.set_ylabel("ankle torque (N·m/kg, plantar-flexion +)")
        ax.set_title(curves["title"])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        paths.append(save_figure(fig, out_dir / "torque_curves.png"))
    return paths
