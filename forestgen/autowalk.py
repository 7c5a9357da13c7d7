"""``forestgen export --walk auto``: the fastest walk / table placement that fits a flash and a latency budget.

Every candidate (table or hybrid walk with the tables in flash or, as far as they fit, in RAM;
the unrolled walk) is exported next to the output, built for the Cortex-M4 and emulated on the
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

from .errors import BudgetError

#: (walk, place) candidates in the order they are tried.
CANDIDATES = (("table", "flash"), ("table", "ram"), ("hybrid", "flash"), ("hybrid", "ram"), ("unrolled", "flash"))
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
    why: str = ""

    def to_manifest(self) -> dict[str, Any]:
        return {"budget": asdict(self.budget), "candidates": self.candidates, "walk": self.walk, "place": self.place,
                "why": self.why}

    def lines(self) -> list[str]:
        out = [f"walk auto: budget {self.budget.flash_bytes / 1024:.0f} KiB model flash, {self.budget.latency_us:.0f} µs "
               f"per call with flash wait states, {self.budget.ram_kib} KiB RAM for tables"]
        for c in self.candidates:
            cost = ("skipped" if c.get("us_flash") is None else
                    f"{c['model_bytes'] / 1024:.1f} KiB, {c['us_zero_wait']:.0f} µs zero-wait / {c['us_flash']:.0f} µs "
                    f"with wait states, RAM tables {c['ram_table_bytes'] / 1024:.1f} KiB")
            out.append(f"  {c['walk']:8s} {c['place']:12s} {cost}: {c['verdict']}")
        out.append(f"picked: {self.walk} walk, tables in {self.place} — {self.why}" if self.walk else
                   f"nothing fits — {self.why}")
        return out


def choose_walk(fp: Any, name: str, budget: WalkBudget, Xq: np.ndarray, memory: Any = None,
                cycle_model: Any = None, workdir: Path | None = None) -> WalkChoice:
    """Measure the candidates on rows ``Xq`` and pick the fastest that fits ``budget`` (see the module doc)."""
    from .codegen import export_forest
    from .target.cycles import CycleModel
    from .target.image import MemoryConfig
    from .target.measure import measure

    memory = memory or MemoryConfig(flash_size=max(2 * 1024 * 1024, MemoryConfig().flash_size))
    cycle_model = cycle_model or CycleModel()
    work = Path(workdir or tempfile.mkdtemp(prefix="fg_walk_auto_"))
    choice = WalkChoice(budget)
    for walk, place in CANDIDATES:
        spec = place if place == "flash" else f"ram:{budget.ram_kib}"
        row: dict[str, Any] = {"walk": walk, "place": spec}
        if walk == "unrolled" and UNROLLED_MIN_BYTES_PER_NODE * fp.n_nodes > budget.flash_bytes:
            row.update(us_flash=None, verdict=f"skipped: ≥ {UNROLLED_MIN_BYTES_PER_NODE:.0f} B/node × {fp.n_nodes} "
                                              f"nodes > {budget.flash_bytes / 1024:.0f} KiB")
            choice.candidates.append(row)
            continue
        out = export_forest(fp, work / f"{walk}_{place}", name, walk, place=spec).out_dir
        m = measure(out, name, fp, Xq, memory=memory, cycle_model=cycle_model, build_dir=work / f"m_{walk}_{place}")
        import json

        ram = json.loads((out / f"{name}.json").read_text(encoding="utf-8"))
        if place == "ram" and not ram["ram_segments"]:
            row.update(us_flash=None, verdict=f"skipped: no segment's tables fit {budget.ram_kib} KiB of RAM")
            choice.candidates.append(row)
            continue
        over = [why for why, bad in ((f"flash {m.model_bytes / 1024:.1f} KiB > {budget.flash_bytes / 1024:.0f} KiB",
                                      m.model_bytes > budget.flash_bytes),
                                     (f"{m.us(m.cycles_flash_typical):.0f} µs > {budget.latency_us:.0f} µs",
                                      m.us(m.cycles_flash_typical) > budget.latency_us)) if bad]
        row.update(model_bytes=m.model_bytes, us_zero_wait=m.us(m.cycles_typical), us_flash=m.us(m.cycles_flash_typical),
                   ram_table_bytes=ram["ram_table_bytes"], ram_segments=ram["ram_segments"], fits=not over,
                   verdict="fits" if not over else "does not fit: " + "; ".join(over))
        choice.candidates.append(row)
    fitting = [c for c in choice.candidates if c.get("fits")]
    if fitting:
        best = min(fitting, key=lambda c: c["us_flash"])
        choice.walk, choice.place = best["walk"], best["place"]
        others = [c for c in fitting if c is not best]
        choice.why = (f"the fastest that fits: {best['us_flash']:.0f} µs with wait states, "
                      f"{best['model_bytes'] / 1024:.1f} KiB" + (f" (next: {min(others, key=lambda c: c['us_flash'])['walk']} "
                                                                 f"{min(c['us_flash'] for c in others):.0f} µs)" if others else ""))
        for c in choice.candidates:
            if c is best:
                c["verdict"] = "picked: " + c["verdict"]
    else:
        measured = [c for c in choice.candidates if c.get("us_flash") is not None]
        fastest = min(measured, key=lambda c: c["us_flash"]) if measured else None
        choice.why = ("no walk/placement meets both budgets" +
                      (f"; the fastest, {fastest['walk']} with tables in {fastest['place']}, needs "
                       f"{fastest['us_flash']:.0f} µs and {fastest['model_bytes'] / 1024:.1f} KiB" if fastest else ""))
    return choice
