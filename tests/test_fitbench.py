"""``forestgen fitbench``'s accuracy run (forestgen.fitcost, docs/fit-q.md): which fitters, each
fitted once per stream, with the max_features and threshold rule it is named for."""

from __future__ import annotations

import numpy as np
import pytest

from forestgen import fitcost
from forestgen.features import FeatureConfig, build_dataset
from forestgen.protocol import ProtocolConfig
from forestgen.synthetic import make_synthetic_cycles


def test_accuracy_fitters_reference_once_then_float_and_each_rule_per_subset():
    got = fitcost.accuracy_fitters((1, 2, 1), ("lower", "mid"))
    assert got == {"float (fastfit)": ("fast", None),
                   "float (fastfit), max_features=1": ("fast", 1),
                   "integer, lower threshold, max_features=1": ("integer", 1),
                   "integer, mid threshold, max_features=1": ("integer-mid", 1),
                   "float (fastfit), max_features=2": ("fast", 2),
                   "integer, lower threshold, max_features=2": ("integer", 2),
                   "integer, mid threshold, max_features=2": ("integer-mid", 2)}
    # 0 = all features: the table of before (the float reference is not repeated)
    assert list(fitcost.accuracy_fitters()) == ["float (fastfit)", "integer, lower threshold", "integer, mid threshold"]
    with pytest.raises(ValueError, match="threshold"):
        fitcost.accuracy_fitters((1,), ("upper",))


def test_protocol_accuracy_fits_each_configuration_as_named(monkeypatch):
    data = build_dataset(make_synthetic_cycles(n_subjects=3, seed=2), FeatureConfig(n_samples=50, feature_set="thigh4"))
    from forestgen import hybrid

    seen = []
    fit = hybrid.HybridForestRegressor._fit_segment_trees

    def spy(self, *a, **k):
        seen.append((self.fitter, repr(self.max_features)))  # 1.0 (all, the default) != 1
        return fit(self, *a, **k)

    monkeypatch.setattr(hybrid.HybridForestRegressor, "_fit_segment_trees", spy)
    cfg = ProtocolConfig(n_estimators=4, max_depth=3, update_n_estimators=4, update_max_depth=4)
    acc = fitcost.protocol_accuracy(data, ["S00"], cfg, progress=False, max_features=(1,), thresholds=("lower", "mid"))
    assert acc["n_streams"] == 12  # 4 held-out cycles × 3 rotations of the other 3
    # every configuration once per update of every stream: 12 streams × 3 updates
    assert set(seen) == {("fast", "1.0"), ("fast", "1"), ("integer", "1"), ("integer-mid", "1")}
    assert all(seen.count(c) == 36 for c in set(seen))
    f = acc["fitters"]
    ref = np.array(f["float (fastfit)"]["r2_median"])
    for name, row in f.items():
        assert row["r2_median"][0] == ref[0]  # k = 0 is the same base
        assert np.allclose(row["median_minus_float"], np.array(row["r2_median"]) - ref)
    same = f["float (fastfit), max_features=1"]["r2_median"]
    lower = f["integer, lower threshold, max_features=1"]
    assert np.allclose(lower["vs_float_same_max_features"]["median_minus"], np.array(lower["r2_median"]) - same)
    assert lower["r2_median"][1:] != f["integer, mid threshold, max_features=1"]["r2_median"][1:]
    text = "\n".join(fitcost.accuracy_markdown(acc))
    assert "| integer, mid threshold, max_features=1 |" in text and "same max_features" in text


def test_soft_float_helpers_are_recognised_and_integer_helpers_are_not():
    """The M4 fitter image must not link soft-float helpers (fitcost.measure_m4 refuses it): an FPU
    instruction count of 0 says nothing about float arithmetic done in library calls."""
    from forestgen.fitcost import soft_float_symbols

    floats = ["__aeabi_fdiv", "__aeabi_fmul", "__aeabi_i2f", "__aeabi_f2iz", "__aeabi_dadd", "__aeabi_l2d",
              "__aeabi_ui2d", "__aeabi_ul2f", "__aeabi_dcmplt", "__addsf3", "__divdf3", "__floatsisf", "__floatunsidf",
              "__fixdfsi", "__fixunssfsi", "__extendsfdf2", "__truncdfsf2", "__ltdf2", "__unordsf2"]
    integers = ["__aeabi_idiv", "__aeabi_uidivmod", "__aeabi_ldivmod", "__aeabi_lmul", "__aeabi_llsl", "__aeabi_memcpy",
                "__fg_stack_size", "fg_fit_segment", "__divsi3", "__udivdi3", "floatish", "wk.0"]
    assert soft_float_symbols(floats + integers) == sorted(floats)


def test_m4_over_cycles_reports_the_worst_cycle_and_how_many_exceed_100_ms(monkeypatch):
    """fitbench --cycles all: the distribution per max_features and the worst cycle (the M4 emulation
    itself is replaced by a table here; tests/test_fit_q.py runs it)."""
    from forestgen import fitcost

    cycles = [("S/a", None, None, np.zeros((3, 2)), np.zeros(3)), ("S/b", None, None, np.ones((3, 2)), np.zeros(3))]
    cost = {("S/a", 0): 120.0, ("S/b", 0): 110.0, ("S/a", 2): 99.0, ("S/b", 2): 101.5}
    monkeypatch.setattr(fitcost, "quantized_cycles", lambda data, subject: cycles)

    def fake(Xq, yq, n_trees, max_depth, threshold, max_features):
        key = "S/a" if not Xq.any() else "S/b"
        ms = cost[(key, max_features)]
        return {"n_nodes": int(ms * 10), "ms": ms, "ms_5ws": ms + 15, "instructions": 1}

    monkeypatch.setattr(fitcost, "measure_m4", fake)
    over = fitcost.m4_over_cycles(None, ["S"], max_features=[0, 2], threshold="mid", progress=False)
    s0, s2 = over["summary"]["0"], over["summary"]["2"]
    assert (s0["ms_max"], s0["over_100ms"], s0["worst_cycle"], s0["ms_median"]) == (120.0, 2, "S/a", 115.0)
    assert (s2["ms_max"], s2["over_100ms"], s2["worst_cycle"], s2["worst_nodes"], s2["ms_5ws_max"]) == (101.5, 1, "S/b", 1015, 116.5)
    md = "\n".join(fitcost.cycles_markdown(over))
    assert "| 2 | 2 | 99.0 / 100.2 / **101.5** | 1 | 116.5 | S/b (1015) |" in md
