"""``forestgen fitbench``'s accuracy run (forestgen.study.fitcost, docs/fit-q.md): which fitters, each
fitted once per stream, with the max_features and threshold rule it is named for."""

from __future__ import annotations

import numpy as np
import pytest

from forestgen.data.features import FeatureConfig, build_dataset
from forestgen.data.synthetic import make_synthetic_cycles
from forestgen.fixed.fit_q import IntegerFitter
from forestgen.study import fitcost
from forestgen.study.protocol import ProtocolConfig


def test_accuracy_fitters_reference_once_then_float_and_each_rule_per_subset():
    got = fitcost.accuracy_fitters((1, 2, 1), ("lower", "mid"))
    assert got == {"float (fastfit)": ("fast", None),
                   "float (fastfit), max_features=1": ("fast", 1),
                   "integer, lower threshold, max_features=1": (IntegerFitter("lower"), 1),
                   "integer, mid threshold, max_features=1": (IntegerFitter("mid"), 1),
                   "float (fastfit), max_features=2": ("fast", 2),
                   "integer, lower threshold, max_features=2": (IntegerFitter("lower"), 2),
                   "integer, mid threshold, max_features=2": (IntegerFitter("mid"), 2)}
    # 0 = all features: the table of before (the float reference is not repeated)
    assert list(fitcost.accuracy_fitters()) == ["float (fastfit)", "integer, lower threshold", "integer, mid threshold"]
    with pytest.raises(ValueError, match="threshold"):
        fitcost.accuracy_fitters((1,), ("upper",))


def test_protocol_accuracy_fits_each_configuration_as_named(monkeypatch):
    data = build_dataset(make_synthetic_cycles(n_subjects=3, seed=2), FeatureConfig(n_samples=50, feature_set="thigh4"))
    from forestgen.forest import hybrid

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
    assert set(seen) == {("fast", "1.0"), ("fast", "1"), (IntegerFitter("lower"), "1"), (IntegerFitter("mid"), "1")}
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
    from forestgen.study.fitcost import soft_float_symbols

    floats = ["__aeabi_fdiv", "__aeabi_fmul", "__aeabi_i2f", "__aeabi_f2iz", "__aeabi_dadd", "__aeabi_l2d",
              "__aeabi_ui2d", "__aeabi_ul2f", "__aeabi_dcmplt", "__addsf3", "__divdf3", "__floatsisf", "__floatunsidf",
              "__fixdfsi", "__fixunssfsi", "__extendsfdf2", "__truncdfsf2", "__ltdf2", "__unordsf2"]
    integers = ["__aeabi_idiv", "__aeabi_uidivmod", "__aeabi_ldivmod", "__aeabi_lmul", "__aeabi_llsl", "__aeabi_memcpy",
                "__fg_stack_size", "fg_fit_segment", "__divsi3", "__udivdi3", "floatish", "wk.0"]
    assert soft_float_symbols(floats + integers) == sorted(floats)


def test_m4_over_cycles_reports_the_worst_cycle_and_how_many_exceed_100_ms(monkeypatch):
    """fitbench --cycles all: the distribution per max_features and the worst cycle (the M4 emulation
    itself is replaced by a table here; tests/fixed/test_fit_q.py runs it)."""
    from forestgen.study import fitcost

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


def test_fitting_seeds_change_both_update_fitters_and_seed_0_is_the_protocols_own():
    data = build_dataset(make_synthetic_cycles(n_subjects=3, seed=2), FeatureConfig(n_samples=50, feature_set="thigh4"))
    cfg = ProtocolConfig(n_estimators=4, max_depth=3, update_n_estimators=4, update_max_depth=4)
    run = lambda seeds: fitcost.protocol_accuracy(data, ["S00", "S01"], cfg, progress=False, thresholds=("lower",),
                                                  seeds=seeds, n_boot=50)
    one, two = run((0,)), run((0, 1))
    assert two["seeds"] == [0, 1] and two["n_streams"] == one["n_streams"] == 24
    for name in ("float (fastfit)", "integer, lower threshold"):
        s0, s1 = (two["per_seed"][name][s]["r2_median"] for s in ("0", "1"))
        assert s0[0] == s1[0] and s0[1:] != s1[1:]  # the same base, other updates
        assert s0 == one["fitters"][name]["r2_median"]
        worsts = [two["per_seed"][name][s]["worst"] for s in ("0", "1")]
        over = two["across_seeds"][name]
        assert (over["worst_min"], over["worst_max"], over["worst_mean"]) == (min(worsts), max(worsts), np.mean(worsts))
    lower = two["fitters"]["integer, lower threshold"]
    assert lower["worst"] == min(lower["median_minus_float"][1:])
    assert all(lo <= d <= hi for d, (lo, hi) in zip(lower["median_minus_float"][1:], lower["ci_median_minus_float"][1:]))
    text = "\n".join(fitcost.accuracy_markdown(two))
    assert "2 fitting seeds pooled (48 stream fits per fitter)" in text and "| integer, lower threshold | " in text
    assert "| fitter | seed 0 | seed 1 | mean | range | pooled [95 % CI] |" in text


def test_fitbench_seeds_option_parses_and_reaches_the_accuracy_run(monkeypatch, tmp_path):
    """--seeds N: fitting seeds 0..N-1 of the accuracy run (bad values: tests/commands/test_bad_inputs.py)."""
    import argparse

    from forestgen.commands import fitbench

    p = argparse.ArgumentParser()
    fitbench.add_arguments(p)
    assert p.parse_args([]).seeds == 1 and p.parse_args(["--seeds", "3"]).seeds == 3
    seen = {}

    def fake(data, subjects, progress, max_features, thresholds, seeds):
        seen["seeds"] = list(seeds)
        raise SystemExit(0)

    monkeypatch.setattr(fitcost, "protocol_accuracy", fake)
    monkeypatch.setattr(fitcost, "host_times", lambda *a, **k: {})
    with pytest.raises(SystemExit):
        fitbench.run(p.parse_args(["--no-m4", "--seeds", "3", "--out", str(tmp_path / "o")]))
    assert seen["seeds"] == [0, 1, 2]
