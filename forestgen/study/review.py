"""The page a clinician signs off before a release is signed or a device-fitted trial is confirmed
(docs/personalise.md, "The review page").

:func:`review_data` collects, for one subject: per recorded stride (C4/r, C4/l, C5/r, C5/l) the torque over
the gait cycle of the base, of the update as the loop runs it (through the do-no-harm bound), the measured
torque and the normative target of the stride's speed band, and the ± δ band around the base; the
stride's metrics (:func:`forestgen.study.evaluation.stride_metrics`) for base and update, each stride
labelled held out or not (a stride the update was fitted on); the held-out evaluation across subjects
with its subject-bootstrap CIs when a report is given (:mod:`forestgen.study.judgesweep`); the torque
envelope and the sensor plausibility settings; and the identity of what is reviewed (device, security
counter, key id, base identity). :func:`write_review` writes it as ``review.json`` and the page
``review.html`` drawn from exactly that JSON: no script, no external resource (a Content-Security-Policy
of ``default-src 'none'``), every figure an inline SVG whose points are the JSON's values through the
transform :func:`svg_x` / :func:`svg_y` (``tests/study/test_review.py`` renders it in headless Chromium).
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..core.outputs import write_atomic
from ..data.features import resample_cycle
from ..data.gait import load_cycles
from ..data.normative import band_normative, speed_band
from ..device.envelope import TorqueEnvelope
from ..device.features import DeviceFeatureConfig
from ..device.plausibility import Plausibility
from ..firmware.replay import stride_outputs
from .evaluation import stride_metrics
from .judgesweep import summary

STRIDES = (("C4", "r"), ("C4", "l"), ("C5", "r"), ("C5", "l"))
POINTS = 101  # per stride, 0..100 % of the gait cycle
# the figure's frame (SVG user units): x = X0 + phase % * XS, y = Y0 + (top - torque) * H / (top - bottom)
X0, XS, Y0, H, WIDTH, HEIGHT = 48.0, 5.0, 12.0, 200.0, 560.0, 240.0
SERIES = {"base": "#555555", "update": "#c0392b", "measured": "#1f77b4", "normative": "#2ca02c"}


def svg_x(phase_pct: float) -> float:
    return X0 + float(phase_pct) * XS


def svg_y(torque: float, axis: Mapping[str, float]) -> float:
    return Y0 + (axis["top"] - float(torque)) * H / (axis["top"] - axis["bottom"])


def _curve(values: np.ndarray) -> list[float]:
    return [round(float(v), 4) for v in resample_cycle(np.asarray(values, float), POINTS)]


def review_data(base: Any, segments: Sequence[Any], subject: str, delta: int, envelope: TorqueEnvelope,
                plausibility: Plausibility, identity: Mapping[str, Any], fitted: Sequence[str] = (),
                held_out: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Everything the page shows (module doc). ``base``: the model the device starts from (a
    FixedPointForest, its first segment the base), ``segments``: the update's segments on top of it,
    ``delta``: the loop's bound (leaf Q), ``fitted``: keys of the strides the update was fitted on
    (``"C4/r"``), ``held_out``: the held-out report (``judgesweep`` JSON) or None."""
    scale = 2.0**-base.leaf_frac_bits
    cycles = load_cycles()
    strides = []
    for cond, side in STRIDES:
        out = stride_outputs(base, segments, subject, [(cond, side)], delta)
        sl = out.strides[0]
        mine = next(c for c in cycles if c.subject == subject and c.condition == cond and c.side == side)
        band = speed_band(mine.duration_s)
        normative = band_normative(cycles, band, POINTS, exclude_subjects=[subject]).torque
        key = f"{cond}/{side}"
        m = {who: stride_metrics(out.measured[sl], pred[sl], out.ankle_deg[sl], out.dt_s)
             for who, pred in (("base", out.base), ("update", out.device))}
        b = _curve(out.base[sl])
        strides.append({"stride": key, "band": band, "held_out": key not in set(fitted),
                        "series": {"base": b, "update": _curve(out.device[sl]), "measured": _curve(out.measured[sl]),
                                   "normative": [round(float(v), 4) for v in normative]},
                        "band_low": [round(v - delta * scale, 4) for v in b],
                        "band_high": [round(v + delta * scale, 4) for v in b],
                        "metrics": {who: {k: float(v) for k, v in mm.items()} for who, mm in m.items()}})
    values = [v for s in strides for k in ("band_low", "band_high") for v in s[k]] + \
        [v for s in strides for c in s["series"].values() for v in c]
    axis = {"bottom": float(np.floor(min(values) * 4) / 4), "top": float(np.ceil(max(values) * 4) / 4)}
    return {"subject": subject, "identity": dict(identity), "axis": axis, "phase_pct": list(range(POINTS)),
            "delta": delta * scale, "strides": strides,
            "envelope": {"torque_min": envelope.torque_min * scale, "torque_max": envelope.torque_max * scale,
                         "slew_per_step": envelope.slew_max * scale, "fault_window": envelope.fault_window,
                         "fault_limit": envelope.fault_limit, "delta": envelope.delta * scale, "unit": "N·m/kg"},
            "plausibility": plausibility.manifest(DeviceFeatureConfig.from_forest(base).channels, 1000),
            "held_out": held_out}


def _polyline(name: str, values: Sequence[float], axis: Mapping[str, float]) -> str:
    pts = " ".join(f"{svg_x(p):.2f},{svg_y(v, axis):.2f}" for p, v in enumerate(values))
    return f'<polyline data-series="{name}" fill="none" stroke="{SERIES[name]}" stroke-width="1.5" points="{pts}"/>'


def _figure(s: Mapping[str, Any], axis: Mapping[str, float]) -> str:
    band = " ".join(f"{svg_x(p):.2f},{svg_y(v, axis):.2f}" for p, v in enumerate(s["band_high"]))
    band += " " + " ".join(f"{svg_x(p):.2f},{svg_y(v, axis):.2f}" for p, v in reversed(list(enumerate(s["band_low"]))))
    zero = svg_y(0.0, axis) if axis["bottom"] <= 0.0 <= axis["top"] else None
    ticks = "".join(f'<text x="{X0 - 6}" y="{svg_y(v, axis) + 4:.2f}" text-anchor="end" font-size="10">{v:g}</text>'
                    for v in (axis["bottom"], axis["top"]))
    return (f'<figure data-stride="{s["stride"]}"><svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH:g}" '
            f'height="{HEIGHT:g}" viewBox="0 0 {WIDTH:g} {HEIGHT:g}" role="img">'
            f'<rect x="{X0}" y="{Y0}" width="{100 * XS:g}" height="{H:g}" fill="none" stroke="#bbb"/>'
            + (f'<line x1="{X0}" x2="{X0 + 100 * XS:g}" y1="{zero:.2f}" y2="{zero:.2f}" stroke="#ddd"/>'
               if zero is not None else "")
            + f'<polygon data-series="band" fill="#c0392b" fill-opacity="0.12" stroke="none" points="{band}"/>'
            + "".join(_polyline(n, s["series"][n], axis) for n in SERIES) + ticks
            + f'<text x="{X0 + 50 * XS:g}" y="{HEIGHT - 4:g}" text-anchor="middle" font-size="10">% of the gait '
              f'cycle</text></svg><figcaption>{html.escape(s["stride"])} ({s["band"]}; '
              f'{"held out" if s["held_out"] else "the update was fitted on it"})</figcaption></figure>')


def _table(head: Sequence[str], rows: Sequence[Sequence[Any]], cls: str) -> str:
    th = "".join(f"<th>{html.escape(str(h))}</th>" for h in head)
    tr = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{th}</tr></thead><tbody>{tr}</tbody></table>'


METRIC_ROWS = (("r2", "R²", "{:.3f}"), ("rmse", "RMSE, N·m/kg", "{:.3f}"),
               ("peak_abs_error", "peak PF torque error (abs.), N·m/kg", "{:.3f}"),
               ("peak_timing_error_pct", "peak timing error, % stride", "{:+.1f}"),
               ("positive_work_error", "positive work error, J/kg", "{:+.3f}"))


def render_html(data: Mapping[str, Any]) -> str:
    """The self-contained page of :func:`review_data`'s ``data``."""
    axis = data["axis"]
    ident = _table(("field", "value"), [(k, v) for k, v in data["identity"].items()], "identity")
    legend = " ".join(f'<span style="color:{c}">&#9632; {n}</span>' for n, c in SERIES.items()) + \
        f' <span style="color:#c0392b;opacity:.4">&#9632; base ± δ ({data["delta"]:.3f} N·m/kg)</span>'
    figs = "".join(_figure(s, axis) for s in data["strides"])
    metrics = _table(["stride", "held out", *[f"{label} base → update" for _, label, _ in METRIC_ROWS]],
                     [[s["stride"], "yes" if s["held_out"] else "no"]
                      + [f"{fmt.format(s['metrics']['base'][k])} → {fmt.format(s['metrics']['update'][k])}"
                         for k, _, fmt in METRIC_ROWS] for s in data["strides"]], "strides")
    env = _table(("setting", "value"), [(k, v) for k, v in data["envelope"].items()], "envelope")
    pl = data["plausibility"]
    plaus = _table(["channel", "range, deg", "rate, deg/s", "stuck after, ms"],
                   [[c, f"{lo:.1f} … {hi:.1f}", f"{r:.0f}", f"{pl['stuck_ms']:.0f}"]
                    for c, lo, hi, r in zip(pl["channels"], pl["raw_min_deg"], pl["raw_max_deg"], pl["rate_max_deg_s"])],
                   "plausibility")
    held = data["held_out"]
    held_html = ("<p>No held-out report was given (python -m forestgen.study.judgesweep writes one).</p>"
                 if not held else f"<p>{html.escape(held['note'])}</p>"
                 + _table(held["head"], held["rows"], "held-out"))
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; style-src 'unsafe-inline'">
<title>forestgen review: subject {html.escape(data["subject"])}</title>
<style>body{{font-family:sans-serif;margin:1.5em;max-width:1200px}}table{{border-collapse:collapse;margin:.5em 0 1.5em}}
td,th{{border:1px solid #ccc;padding:2px 6px;font-size:13px}}figure{{display:inline-block;margin:4px}}
figcaption{{font-size:12px;text-align:center}}</style></head>
<body>
<h1>Review: subject {html.escape(data["subject"])}</h1>
<h2>What is reviewed</h2>{ident}
<h2>Torque over the gait cycle</h2><p>{legend}</p>{figs}
<h2>This subject's strides</h2>{metrics}
<h2>Held out across subjects</h2>{held_html}
<h2>Torque envelope on the device</h2>{env}
<h2>Sensor plausibility on the device</h2>{plaus}
</body></html>
"""


def write_review(data: Mapping[str, Any], out_dir: Path) -> tuple[Path, Path]:
    """``review.json`` and ``review.html`` (drawn from it) in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    j = write_atomic(out_dir / "review.json", json.dumps(data, indent=1, ensure_ascii=False) + "\n")
    return j, write_atomic(out_dir / "review.html", render_html(data))


def held_out_table(rows: Sequence[Mapping[str, Any]], settings: Sequence[str]) -> dict[str, Any]:
    """The held-out summary of :mod:`forestgen.study.judgesweep` rows as the page's table (head, rows)."""
    lines = [line for line in summary(rows, settings).splitlines() if line.startswith("|")]
    cells = [[c.strip() for c in line.strip().strip("|").split("|")] for line in lines]
    n = len({r["subject"] for r in rows})
    return {"note": f"{n} subjects held out (base on the others), scored on strides neither fitted nor judged; "
                    "Δ = device − base, median over subjects [subject-bootstrap 95 % CI]",
            "head": cells[0], "rows": cells[2:]}


__all__ = ["review_data", "render_html", "write_review", "held_out_table", "svg_x", "svg_y", "STRIDES", "SERIES"]
