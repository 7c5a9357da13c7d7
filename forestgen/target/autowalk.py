"""``forestgen export --walk auto``: the fastest walk / node layout / table placement that fits a flash
and a latency budget.

Every candidate (table or hybrid walk with the tables in flash or, as far as they fit, in RAM;
the table walk also in each node layout of :data:`LAYOUTS` that changes the tables; the unrolled
walk) is exported next to the output, built for the Cortex-M4 and emulated on the
given rows (``forestgen.target.measure``: outputs checked == predict_q). Its cost is the model's
flash (code + tables) and the µs per call **with flash wait states** (the conservative number).
The pick is the fastest candidate within both budgets; the report lists every candidate and why
it was or was not picked. Candidates whose size is certain to exceed the flash budget before
compiling (the unrolled code is > 7 B/node) are skipped with that reason.
"""

from __future__ import annotations

import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..codegen.export import export_forest
from ..core.errors import BudgetError
from .cycles import CycleModel
from .image import MemoryConfig
from .measure import measure

#: (walk, place) candidates in the order they are tried.
CANDIDATES = (("table", "flash"), ("table", "ram"), ("hybrid", "flash"), ("hybrid", "ram"), ("unrolled", "flash"))
#: node layouts the table walk is also measured in, besides the model's own (those giving the same tables dropped).
LAYOUTS = ("pair", "heap")
UNROLLED_MIN_BYTES_PER_NODE = 7.0  # measured 7.6-7.7 (docs/target.md): below this the unrolled code never fits


@dataclass(frozen=True)
class WalkBudget:
    """Model flash (bytes), latency per call (µs, with flash wait states) and RAM for tables (KiB)."""

    flash_bytes: int
    latency_us: float
    ram_kib: int = 112

    def __post_init__(self) -> None:
        if self.flash_bytes <= 0 or not self.latency_us > 0 or self.ram_kib < 0:
            raise BudgetError(f"walk budget must be positive: flash {self.flash_bytes} B, latency {self.latency_us} µs, "
                              f"RAM {self.ram_kib} KiB")


@dataclass
class WalkChoice:
    """The candidates measured, the pick (or None) and the reason, as written into the manifest."""

    budget: WalkBudget
    candidates: list[dict[str, Any]] = field(default_factory=list)
    walk: str | None = None
    place: str | None = None
    layout: str | None = None
    why: str = ""

    def to_manifest(self) -> dict[str, Any]:
        return {"budget": asdict(self.budget), "candidates": self.candidates, "walk": self.walk, "place": self.place,
                "layout": self.layout, "why": self.why}

    def lines(self) -> list[str]:
        out = [f"walk auto: budget {self.budget.flash_bytes / 1024:.0f} KiB model flash, {self.budget.latency_us:.0f} µs "
               f"per call with flash wait states, {self.budget.ram_kib} KiB RAM for tables"]
        for c in self.candidates:
            cost = ("" if c.get("us_flash") is None else
                    f"{c['model_bytes'] / 1024:.1f} KiB, {c['us_zero_wait']:.0f} µs zero-wait / {c['us_flash']:.0f} µs "
                    f"with wait states, RAM tables {c['ram_table_bytes'] / 1024:.1f} KiB: ")
            out.append(f"  {c['walk']:8s} {c['place']:12s} {c.get('layouts', ''):10s} {cost}{c['verdict']}")
        out.append(f"picked: {self.walk} walk, {self.layout} layout, tables in {self.place} — {self.why}" if self.walk else
                   f"nothing fits — {self.why}")
        return out


def _layout_variants(fp: Any, layout: str) -> list[tuple[str, Any]]:
    """``(layout spec, forest)``: ``fp`` itself (quantized with ``layout``), then each of :data:`LAYOUTS`
    whose tables differ from every earlier one (per segment: layout and heap trees)."""
    def key(f: Any) -> tuple:
        return tuple((t.layout, getattr(t, "n_heap", 0)) for t in f.tables)

    out, seen = [(layout, fp)], {key(fp)}
    for spec in LAYOUTS:
        other = fp.with_layout(spec)
        if key(other) not in seen:
            seen.add(key(other))
            out.append((spec, other))
    return out


def measure_candidates(fp: Any, name: str, Xq: np.ndarray, ram_kib: int = 112, flash_budget: int | None = None,
                       memory: Any = None, cycle_model: Any = None, workdir: Path | None = None,
                       measured: dict[str, Any] | None = None, layout: str = "auto") -> list[dict[str, Any]]:
    """Build and emulate every candidate of :data:`CANDIDATES` on rows ``Xq`` (outputs checked ==
    predict_q), the table walk in every layout of :func:`_layout_variants` (``fp`` is quantized with
    ``layout``); the unrolled walk is skipped when it cannot fit ``flash_budget``. ``measured`` maps a
    walk with its tables in flash to a ``Measurement`` already made on the same rows for ``fp`` (not rebuilt)."""
    import json

    memory = memory or MemoryConfig(flash_size=2 * 1024 * 1024)
    cycle_model = cycle_model or CycleModel()
    work = Path(workdir or tempfile.mkdtemp(prefix="fg_walk_auto_"))
    rows = []
    variants = _layout_variants(fp, layout)
    for walk, place, (lay, fpv) in ((w, p, v) for w, p in CANDIDATES for v in (variants if w == "table" else variants[:1])):
        spec = place if place == "flash" else f"ram:{ram_kib}"
        row: dict[str, Any] = {"walk": walk, "place": spec, "layout": lay, "layouts": "+".join(sorted(set(fpv.layouts))),
                               "us_flash": None}
        tag = f"{walk}_{place}_{lay}"
        if walk == "unrolled" and flash_budget is not None and UNROLLED_MIN_BYTES_PER_NODE * fp.n_nodes > flash_budget:
            row["skipped"] = f"≥ {UNROLLED_MIN_BYTES_PER_NODE:.0f} B/node × {fp.n_nodes} nodes > {flash_budget / 1024:.0f} KiB"
            rows.append(row)
            continue
        if place == "flash" and lay == layout and walk in (measured or {}):
            m = measured[walk]  # type: ignore[index]
            row.update(model_bytes=m.model_bytes, us_zero_wait=m.us(m.cycles_typical),
                       us_flash=m.us(m.cycles_flash_typical), ram_table_bytes=0, ram_segments=[])
            rows.append(row)
            continue
        out = export_forest(fpv, work / tag, name, walk, place=spec).out_dir
        manifest = json.loads((out / f"{name}.json").read_text(encoding="utf-8"))
        if place == "ram" and not manifest["ram_segments"]:
            row["skipped"] = f"no segment's tables fit {ram_kib} KiB of RAM"
            rows.append(row)
            continue
        m = measure(out, name, fpv, Xq, memory=memory, cycle_model=cycle_model, build_dir=work / f"m_{tag}")
        row.update(model_bytes=m.model_bytes, us_zero_wait=m.us(m.cycles_typical), us_flash=m.us(m.cycles_flash_typical),
                   ram_table_bytes=manifest["ram_table_bytes"], ram_segments=manifest["ram_segments"])
        rows.append(row)
    return rows


def pick(candidates: list[dict[str, Any]], budget: WalkBudget) -> WalkChoice:
    """The fastest measured candidate within both budgets, every candidate's verdict and the reason."""
    choice = WalkChoice(budget, [dict(c) for c in candidates])
    for c in choice.candidates:
        if c.get("us_flash") is None:
            c["fits"], c["verdict"] = False, "skipped: " + c.get("skipped", "not measured")
            continue
        over = [why for why, bad in ((f"flash {c['model_bytes'] / 1024:.1f} KiB > {budget.flash_bytes / 1024:.0f} KiB",
                                      c["model_bytes"] > budget.flash_bytes),
                                     (f"{c['us_flash']:.0f} µs > {budget.latency_us:.0f} µs",
                                      c["us_flash"] > budget.latency_us)) if bad]
        c["fits"], c["verdict"] = not over, "fits" if not over else "does not fit: " + "; ".join(over)
    fitting = sorted((c for c in choice.candidates if c["fits"]), key=lambda c: c["us_flash"])
    if fitting:
        best = fitting[0]
        choice.walk, choice.place, choice.layout = best["walk"], best["place"], best.get("layout", "auto")
        choice.why = (f"the fastest that fits: {best['us_flash']:.0f} µs with wait states, {best['model_bytes'] / 1024:.1f} KiB"
                      + (f" (next: {fitting[1]['walk']} / {fitting[1].get('layouts', '')} / {fitting[1]['place']}, "
                         f"{fitting[1]['us_flash']:.0f} µs)"
                         if len(fitting) > 1 else ""))
        best["verdict"] = "picked: " + best["verdict"]
        return choice
    measured = sorted((c for c in choice.candidates if c.get("us_flash") is not None), key=lambda c: c["us_flash"])
    choice.why = "no walk/layout/placement meets both budgets" + (
        f"; the fastest, {measured[0]['walk']} with tables in {measured[0]['place']}, needs {measured[0]['us_flash']:.0f} µs "
        f"and {measured[0]['model_bytes'] / 1024:.1f} KiB" if measured else "")
    return choice


def choose_walk(fp: Any, name: str, budget: WalkBudget, Xq: np.ndarray, memory: Any = None,
                cycle_model: Any = None, workdir: Path | None = None, layout: str = "auto") -> WalkChoice:
    """Measure the candidates on rows ``Xq`` and pick the fastest that fits ``budget`` (see the module doc);
    ``fp`` was quantized with ``layout``."""
    return pick(measure_candidates(fp, name, Xq, budget.ram_kib, budget.flash_bytes, memory, cycle_model, workdir,
                                   layout=layout), budget)
