"""Code and RAM of the product image (examples/m4_firmware, BOARD=stm32f407 and stm32f429, arm-none-eabi-gcc -Os):
the control firmware alone, and with the clinic's update path (CLINIC=1: the A/B layer, the flash driver, the
Ed25519 loader with Monocypher, the byte-stream receiver; FG_NO_DEVICE_MAC), for the main job's base model
(RandomForestRegressor-equivalent 100 trees, depth 6, causal thigh4, 2014001 held out).

Run:  python benchmarks/bench_product.py [--out results/product.md]   (~1 min)
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from bench_isrproof import write_table

import forestgen
from forestgen.data.features import FeatureConfig, build_dataset
from forestgen.data.gait import load_cycles
from forestgen.firmware.qemu import build_example, stage_model
from forestgen.forest.hybrid import HybridForestRegressor

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from fuzz import seeds  # noqa: E402


def sections(elf: Path) -> dict[str, int]:
    out = subprocess.run(["arm-none-eabi-size", "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    return {p[0]: int(p[1]) for p in (ln.split() for ln in out.splitlines()) if len(p) == 3 and p[0].startswith(".")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="fg_product_"))
    ds = build_dataset(load_cycles(), FeatureConfig("thigh4", causal=True))
    m = HybridForestRegressor(n_estimators=100, max_depth=6, random_state=0).fit(ds.X[ds.groups != "2014001"],
                                                                               ds.y[ds.groups != "2014001"])
    forestgen.export(m, work / "e", "base", key=seeds.test_key(), feature_names=list(ds.config.names))
    model = stage_model(work / "e", "base", work / "model")
    rows = ["| board | build | flash (text + rodata + data) | RAM (data + bss + ccmbss, without the stack) | stack (CCM) |",
            "| --- | --- | --- | --- | --- |"]
    for board in ("stm32f407", "stm32f429"):
        for label, extra in (("control loop", {}), ("+ clinic update path (CLINIC=1)", {"CLINIC": 1})):
            elf = build_example(model, "base", work / f"{board}_{len(extra)}", board, "gcc", **extra)
            s = sections(elf)
            flash = sum(s.get(k, 0) for k in (".isr_vector", ".text", ".rodata", ".ARM.exidx", ".data"))
            ram = sum(s.get(k, 0) for k in (".data", ".bss", ".noinit", ".ccmbss"))
            rows.append(f"| {board} | {label} | {flash:,} B | {ram:,} B | {s.get('.stack', 0):,} B |")
    write_table(rows, args.out)


if __name__ == "__main__":
    main()
