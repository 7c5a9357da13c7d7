"""Golden values of the integer fitter's specification (docs/fit-q.md, "Golden values").

Every other fitter test compares the C with the Python reference, so a change made to both passes
them. These CRC-32s of the node words freeze the specification itself: a change to the PRNG, the
bootstrap, the criterion, the tie-breaks, the thresholds or the leaf rounding fails here, in C and in
Python alike. Inputs come from an integer LCG (no floats, no library RNG), so they are the same on
every platform. If the specification changes on purpose, update the values here and in the docs."""

from __future__ import annotations

import zlib

import numpy as np
import pytest

from forestgen.fixed.fit_q import fit_segment_q


def lcg_cycle(n: int, nf: int, seed: int, lo: int = -3000, hi: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """n rows x nf features and n targets in [lo, hi) from Numerical Recipes' 32-bit LCG."""
    state, out = seed & 0xFFFFFFFF, []
    for _ in range(n * (nf + 1)):
        state = (1664525 * state + 1013904223) & 0xFFFFFFFF
        out.append(lo + (state >> 8) % (hi - lo))
    a = np.array(out, dtype=np.int64).reshape(n, nf + 1)
    return a[:, :nf].astype(np.int16), a[:, nf].astype(np.int16)


# name: (n, nf, input seed, value range, fit keywords, CRC-32 of nodes || roots (little-endian uint32), node count)
GOLDEN = {
    "all-lower": (200, 4, 1, (-3000, 3000), dict(n_trees=10, max_depth=10, seed=7), 0x43C1F4DA, 1892),
    "mf2-mid": (200, 4, 2, (-3000, 3000), dict(n_trees=10, max_depth=10, seed=8, max_features=2, threshold="mid"), 0x659CC347, 1820),
    "min-samples": (120, 3, 3, (-50, 50), dict(n_trees=6, max_depth=8, seed=9, min_samples_split=9, min_samples_leaf=3), 0x8BC28DAD, 166),
    "extremes-256": (256, 2, 4, (-32768, 32768), dict(n_trees=4, max_depth=12, seed=10), 0x4471094E, 946),
}


def golden_input(name: str) -> tuple[np.ndarray, np.ndarray]:
    n, nf, seed, (lo, hi) = GOLDEN[name][:4]
    X, y = lcg_cycle(n, nf, seed, lo, hi)
    if name.startswith("extremes"):  # the int16 ends themselves, in features and targets
        X[::7, 0], X[1::11, 1], y[::5], y[1::9] = -32768, 32767, 32767, -32768
    return X, y


def crc_of(seg) -> int:
    return zlib.crc32(np.concatenate([seg.nodes, seg.roots]).astype("<u4").tobytes())


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_node_words(c, name):
    kw, crc, n_nodes = GOLDEN[name][4:]
    X, y = golden_input(name)
    kw = dict(kw)
    args = (kw.pop("n_trees"), kw.pop("max_depth"), kw.pop("seed"))
    seg = fit_segment_q(X, y, *args, **kw)
    assert (crc_of(seg), len(seg.nodes)) == (crc, n_nodes)  # the specification's own words
    st, nodes, roots = c.fit(X, y, *args, **kw)
    assert st == 0 and np.array_equal(nodes, seg.nodes) and np.array_equal(roots, seg.roots)
