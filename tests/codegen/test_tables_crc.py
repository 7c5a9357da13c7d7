"""NAME_TABLES_CRC32 (forestgen.codegen.export.tables_crc32) is what the device computes over NAME_segments
with fg_tables_crc_step (fg_runtime.h), in any slice size, for the pair, heap and pre-order layouts and a
forest of several segments; a changed word changes it."""

from __future__ import annotations

import json
import re
import subprocess

import numpy as np
import pytest

from forestgen.codegen.export import export
from forestgen.core.cbuild import WARNING_FLAGS
from forestgen.forest.hybrid import HybridForestRegressor

from helpers import tool_or_skip

MAIN = r"""
#include <stdio.h>
#include "ank.h"
int main(void)
{
    const unsigned budgets[5] = {1u, 7u, 256u, 4099u, 0xFFFFFFFFu};
    unsigned b;
    for (b = 0u; b < 5u; ++b) {
        fg_tables_crc_t s = {0u, 0u, 0u, 0u, 0u};
        unsigned calls = 0u, passes = 0u;
        while (passes < 2u) { /* two passes: the second starts where the first ended */
            passes += fg_tables_crc_step(&s, ank_segments, ANK_N_SEGMENTS, budgets[b]);
            calls += 1u;
        }
        printf("%u %u %u\n", budgets[b], (unsigned)s.last, calls);
    }
    printf("%u\n", (unsigned)ANK_TABLES_CRC32);
    return 0;
}
"""


@pytest.mark.parametrize("layout", ["auto", "heap", "pair"])
def test_device_crc_of_the_tables_is_the_exports(tmp_path, layout):
    cc = tool_or_skip("gcc", "the host C compiler")
    rng = np.random.default_rng(3)
    X = rng.uniform(-50, 50, (300, 3))
    y = X[:, 0] * 0.02 + rng.normal(0, 0.1, 300)
    m = HybridForestRegressor(n_estimators=6, max_depth=5, random_state=0, policy="always").fit(X, y)
    m.adapt(X[:60], y[:60])  # a second segment
    res = export(m, tmp_path / "e", "ank", layout=layout)
    manifest = json.loads((tmp_path / "e" / "ank.json").read_text())
    (tmp_path / "m.c").write_text(MAIN)
    exe = tmp_path / "m"
    subprocess.run([cc, *WARNING_FLAGS, "-Wno-sign-conversion", "-Wno-conversion", f"-I{tmp_path / 'e'}",
                    str(tmp_path / "m.c"), str(tmp_path / "e" / "ank.c"), "-o", str(exe)], check=True)
    lines = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split("\n")
    want = manifest["tables_crc32"]
    assert int(lines[5]) == want and re.search(f"0x{want:08X}u", (tmp_path / "e" / "ank.h").read_text())
    total = sum(4 * (t.nodes.size + t.roots.size) + (0 if t.leaves is None else 2 * t.leaves.size)
                for t in res.forest.tables)
    for line in lines[:5]:
        budget, crc, calls = (int(v) for v in line.split())
        assert crc == want, budget
        assert calls >= 2 * -(-total // min(budget, total))  # no pass read more than the budget per call
    assert len(res.forest.segments) == 2 and (layout != "heap" or res.forest.tables[0].layout == "heap")
    nodes = (tmp_path / "e" / "ank.c").read_text()
    bad = re.sub(r"(ank_seg1_nodes\[\d+\] = \{\s*)0x([0-9A-F]+)u", lambda g: f"{g[1]}0x{int(g[2], 16) ^ 1:08X}u", nodes,
                 count=1)
    assert bad != nodes
    (tmp_path / "e" / "ank.c").write_text(bad)
    subprocess.run([cc, *WARNING_FLAGS, "-Wno-sign-conversion", "-Wno-conversion", f"-I{tmp_path / 'e'}",
                    str(tmp_path / "m.c"), str(tmp_path / "e" / "ank.c"), "-o", str(exe)], check=True)
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split("\n")
    assert int(out[0].split()[1]) != want  # one bit of one word
