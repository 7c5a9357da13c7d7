"""The evaluation protocol on small synthetic data: structure, pairing and statistics."""

import numpy as np
import pytest
from scipy.stats import wilcoxon

from forestgen.core.errors import DataError
from forestgen.data.features import FeatureConfig, build_dataset
from forestgen.data.synthetic import make_synthetic_cycles
from forestgen.study import report
from forestgen.study.evaluation import holm
from forestgen.study.protocol import ProtocolConfig, evaluate_subject, rotations, run_protocol, summarize
from forestgen.study.report import protocol_markdown, protocol_plots

from helpers import assert_png_drawn, record_figures

SMALL = dict(n_estimators=5, max_depth=4, update_n_estimators=4, update_max_depth=4, n_jobs=1)
POLICIES = {"always (ζ=1.0)": "threshold:1.0", "ζ=0.95": "threshold:0.95", "weighted 2×2": "threshold:1.0,weighted:2x2"}


@pytest.fixture(scope="module")
def data():
    return build_dataset(make_synthetic_cycles(n_subjects=4, seed=3), FeatureConfig(n_samples=60))


def test_rotations_cover_every_start():
    assert rotations([1, 2, 3]) == [[1, 2, 3], [2, 3, 1], [3, 1, 2]]


def test_subject_evaluations_are_paired_and_grow(data):
    cfg = ProtocolConfig(policies=POLICIES, **SMALL)
    res = evaluate_subject(data, "S00", cfg)
    ev = res["evaluations"]
    held = [e for e in ev if e["design"] == "held-out" and e["policy"] == "always (ζ=1.0)"]
    # 4 held-out cycles × 3 rotations × iterations 0..3
    assert len(held) == 4 * 3 * 4
    for e in held:
        assert e["n_trees"] == 5 + 4 * e["iteration"]
        assert e["updated"] == (e["iteration"] > 0)
    weighted = [e for e in ev if e["design"] == "held-out" and e["policy"] == "weighted 2×2"]
    assert {e["n_trees"] for e in weighted if e["iteration"] == 3} == {5 + 3 * 2}
    # iteration 0 is the same base model for every policy: identical scores per (sequence, cycle)
    base = {(e["sequence"], e["eval_cycle"], e["policy"]): e["r2"] for e in ev if e["iteration"] == 0 and e["design"] == "held-out"}
    by_key = {}
    for (seq, cyc, _), r2 in base.items():
        by_key.setdefault((seq, cyc), set()).add(round(r2, 12))
    assert all(len(v) == 1 for v in by_key.values())
    assert {e["design"] for e in ev} == {"held-out", "remaining", "same-speed", "cross-speed", "normative"}
    rem = [e for e in ev if e["design"] == "remaining" and e["policy"] == "always (ζ=1.0)"]
    # 4 rotations; state k is scored on the 4 - k cycles not yet shown
    assert len(rem) == 4 * (4 + 3 + 2 + 1)
    for seq in {e["sequence"] for e in rem}:
        per_k = [sum(1 for e in rem if e["sequence"] == seq and e["iteration"] == k) for k in range(4)]
        assert per_k == [4, 3, 2, 1]
    same = [e for e in ev if e["design"] == "same-speed" and e["policy"] == "always (ζ=1.0)"]
    assert len(same) == 4 * 2 and {e["iteration"] for e in same} == {0, 1}
    assert all(e["r2_vs_normative"] is not None for e in ev if e["design"] == "normative")
    assert len(res["individual"]) == 4


def test_run_protocol_summary_and_report(data, tmp_path, monkeypatch):
    cfg = ProtocolConfig(policies=POLICIES, subjects=("S00", "S01", "S02"), cross_speed=False, **SMALL)
    res = run_protocol(data, cfg, progress=False)
    rows = res["summary"]["designs"]["held-out"]["always (ζ=1.0)"]
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3]
    k1 = [e["r2"] for e in res["evaluations"] if e["design"] == "held-out" and e["policy"] == "always (ζ=1.0)" and e["iteration"] == 1]
    assert rows[1]["r2_mean"] == pytest.approx(np.mean(k1))
    # the paired test recomputed: per-subject median R² at k vs k−1, scipy's Wilcoxon signed-rank
    def subject_medians(k):
        ev = [e for e in res["evaluations"] if e["design"] == "held-out" and e["policy"] == "always (ζ=1.0)"
              and e["iteration"] == k]
        return np.array([np.median([e["r2"] for e in ev if e["subject"] == s]) for s in ("S00", "S01", "S02")])
    for k in (1, 2, 3):
        d = subject_medians(k) - subject_medians(k - 1)
        got = rows[k]["test_vs_prev"]
        assert got["n"] == 3 and got["family"] == "exploratory"
        assert got["p"] == pytest.approx(wilcoxon(d).pvalue) and got["median_diff"] == pytest.approx(np.median(d))
        assert got["ci"][0] <= got["median_diff"] <= got["ci"][1]
    md = protocol_markdown(res)
    assert "Side by side with the study" in md and "| always (ζ=1.0) | 3 |" in md
    nw = res["normative_windows"]
    assert nw["n_cycles"] == 3 * 4 and f"widened (doubled until a reference cycle is in it) for {len(nw['widened'])} of 12 cycles" in md
    seen = record_figures(monkeypatch, report)
    paths = protocol_plots(res, tmp_path)
    assert [p.name for p in paths] == ["accuracy_per_update.png", "time_per_update.png"]
    acc = seen[0]
    assert acc["titles"] == ["R² on held-out cycle", "RMSE (N·m/kg)", "trees in model"]
    held = res["summary"]["designs"]["held-out"]
    curves = {tuple(np.round(y, 9)) for _, y in acc["lines"][0]}
    for policy, prow in held.items():  # one line per policy with its mean R² per iteration
        assert tuple(np.round([e["r2_mean"] for e in prow], 9)) in curves
    assert len(acc["lines"][2]) == len(POLICIES)
    for p in paths:
        assert_png_drawn(p)


def test_protocol_rejects_unknown_subject_and_tiny_sets(data):
    with pytest.raises(DataError, match="unknown subject"):
        run_protocol(data, ProtocolConfig(policies=POLICIES, subjects=("nobody",), **SMALL), progress=False)
    two = build_dataset(make_synthetic_cycles(n_subjects=2, seed=1), FeatureConfig(n_samples=60))
    with pytest.raises(DataError, match="at least 3 subjects"):
        run_protocol(two, ProtocolConfig(policies=POLICIES, **SMALL), progress=False)


def test_summary_of_empty_individual_is_absent():
    assert "individual" not in summarize([], [])


def test_evaluate_command_on_real_data(tmp_path, capsys):
    """forestgen evaluate end to end (one test subject, one policy) writes JSON, Markdown and plots."""
    import json

    from forestgen.cli import main

    out = tmp_path / "ev"
    code = main(["evaluate", "--out", str(out), "--feature-set", "thigh4", "--subjects", "2014001",
                 "--policies", "always=threshold:1.0", "--no-normative", "--no-cross-speed", "--jobs", "1", "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "Side by side with the study" in printed and "| always | 3 |" in printed
    res = json.loads((out / "protocol.json").read_text())
    assert res["subjects"] == ["2014001"] and {e["design"] for e in res["evaluations"]} == {"held-out", "remaining", "same-speed"}
    assert (out / "protocol.md").read_text() in printed
    for f in ("accuracy_per_update.png", "time_per_update.png", "torque_curves.png"):
        assert_png_drawn(out / f)


def test_evaluate_command_rejects_bad_policy_spec(tmp_path, capsys):
    from forestgen.cli import main

    assert main(["evaluate", "--out", str(tmp_path), "--policies", "nonsense"]) == 2
    assert main(["evaluate", "--out", str(tmp_path), "--policies", "x=threshold:abc"]) == 2
    assert "error" in capsys.readouterr().err


def test_statistics_vs_base_vs_individual_and_cross_speed_directions(data):
    cfg = ProtocolConfig(policies={"always (ζ=1.0)": "threshold:1.0"}, subjects=("S00", "S01", "S02"),
                         normative=False, remaining=False, baselines=False, **SMALL)
    res = run_protocol(data, cfg, progress=False)
    s, ev = res["summary"], res["evaluations"]
    conds = sorted({c.condition for c in data.cycles})
    assert {k for k in s["designs"] if k.startswith("cross-speed")} == {
        f"cross-speed {conds[0]}→{conds[1]}", f"cross-speed {conds[1]}→{conds[0]}"}

    def medians(design, k, direction=None):
        rows = [e for e in ev if e["design"] == design and e["iteration"] == k and e.get("direction") == direction]
        return np.array([np.median([e["r2"] for e in rows if e["subject"] == x]) for x in ("S00", "S01", "S02")])

    rows = s["designs"]["held-out"]["always (ζ=1.0)"]
    for k in (2, 3):
        expect = wilcoxon(medians("held-out", k), medians("held-out", 0))
        assert rows[k]["test_vs_base"]["p"] == pytest.approx(expect.pvalue)
    assert "test_vs_base" not in rows[1]  # k = 1 vs 0 is the k vs k−1 test already
    ind = np.array([np.median([i["r2"] for i in res["individual"] if i["subject"] == x]) for x in ("S00", "S01", "S02")])
    got = s["individual"]["tests_vs_hybrid"]["always (ζ=1.0)"]
    assert got["p"] == pytest.approx(wilcoxon(medians("held-out", 3), ind).pvalue)
    # no Holm without the primary family: every test here is exploratory, none corrected
    tests = [e[key] for rs in s["designs"].values() for r in rs.values() for e in r
             for key in ("test_vs_prev", "test_vs_base", "test_speed_aware") if key in e] + [got]
    assert s["multiple_comparisons"]["n_primary"] == 0
    assert all(t.get("family") == "exploratory" and "p_holm" not in t for t in tests if "same_as" not in t)
    md = protocol_markdown(res)
    assert "over the primary family only" in md and "the study used ζ = 0.99" in md
    assert f"Cross-speed {conds[0]}→{conds[1]}" in md and "hybrid policy (final k, held-out) vs individual" in md


def test_identical_models_are_tested_once_and_the_remaining_design_not_at_all(data):
    """At k = 1 always-update and drop-oldest K=1 are the same model (one update, nothing to drop):
    its test is made once, the second refers to it; the remaining design scores other cycles at each
    k, so it carries no test."""
    pol = {"always (ζ=1.0)": "threshold:1.0", "drop-oldest K=1": "threshold:1.0,drop-oldest:1"}
    cfg = ProtocolConfig(policies=pol, subjects=("S00", "S01", "S02"), normative=False, cross_speed=False,
                         baselines=False, **SMALL)
    s = run_protocol(data, cfg, progress=False)["summary"]
    held = s["designs"]["held-out"]
    assert "p" in held["always (ζ=1.0)"][1]["test_vs_prev"]
    assert held["drop-oldest K=1"][1]["test_vs_prev"] == {"same_as": "held-out always (ζ=1.0) k=1 vs k=0"}
    assert "p" in held["drop-oldest K=1"][2]["test_vs_prev"]  # from the 2nd update on they differ
    assert not any(key.startswith("test_") for rows in s["designs"]["remaining"].values() for e in rows for key in e)
    md = protocol_markdown({"summary": s, "config": dict(feature_set="x", n_estimators=1, max_depth=1,
                                                          update_n_estimators=1, update_max_depth=1),
                            "subjects": ["S00"], "elapsed_s": 0.0})
    assert "= held-out always (ζ=1.0) k=1 vs k=0" in md


def test_side_by_side_block_primary_family_and_decision(data):
    """Baselines, the compared forests and the hybrids on the same strides; the primary family holds
    exactly the 8 pre-specified contrasts, Holm over them only."""
    from forestgen.study.protocol import PRIMARY_FAMILY

    cfg = ProtocolConfig(policies={"always (ζ=1.0)": "threshold:1.0", "ζ=0.95": "threshold:0.95"},
                         cross_speed=False, remaining=False, **SMALL)
    res = run_protocol(data, cfg, progress=False)
    side = res["summary"]["side_by_side"]
    models = side["models"]
    assert {"oracle template", "causal template", "individual template", "impedance law", "forest thigh4",
            "forest thigh4_phase", "same-speed hybrid", "held-out hybrid", "amputee hybrid"} <= set(models)
    assert models["forest study4"]["protocol_base"] and all(m["n"] == 16 for m in models.values())
    # every side-by-side row of a model is on a cycle the protocol also held out
    held = {(e["subject"], e["eval_cycle"]) for e in res["evaluations"] if e["design"] == "held-out"}
    assert {(r["subject"], r["eval_cycle"]) for r in res["side_by_side"]} == held
    fam = side["primary"]
    assert [f["id"] for f in fam] == [f[0] for f in PRIMARY_FAMILY] and side["n_primary_tests"] == 8
    ps = [f["p"] for f in fam]
    assert [f["p_holm"] for f in fam] == pytest.approx(holm(ps))
    # P6: the same-speed hybrid against the protocol's base, from per-subject medians of the same strides
    base = {s: np.median([r["r2"] for r in res["side_by_side"] if r["model"] == "forest study4" and r["subject"] == s])
            for s in res["subjects"]}
    same = {s: np.median([e["r2"] for e in res["evaluations"] if e["design"] == "same-speed" and e["iteration"] == 1
                          and e["policy"] == "always (ζ=1.0)" and e["subject"] == s]) for s in res["subjects"]}
    assert fam[5]["b"] == "forest study4" and fam[5]["median_diff"] == pytest.approx(
        np.median([same[s] - base[s] for s in res["subjects"]]))
    assert side["decision"]["phase_forest_wins"] is False and side["decision"]["failed"]
    md = protocol_markdown(res)
    assert "### Primary family (pre-specified, Holm over these tests only)" in md and "| P8 | amputee hybrid" in md
    assert "Decision rule not met" in md


def test_speed_aware_prediction_uses_the_base_and_the_bands_segments(data):
    from forestgen.data.normative import speed_band
    from forestgen.forest.hybrid import HybridForestRegressor

    assert speed_band(0.9) == "fast" and speed_band(1.1) == "comfortable"
    X0, y0 = data.cycle(0)
    m = HybridForestRegressor(n_estimators=4, max_depth=3, update_n_estimators=3, update_max_depth=3,
                              policy="threshold:1.0", random_state=0).fit(data.X, data.y)
    m.adapt(*data.cycle(1), band="fast")
    m.adapt(*data.cycle(2), band="comfortable")
    base, fast, comf = (s.tree_sum(X0) for s in m.segments_)
    assert np.allclose(m.predict(X0, band="fast"), (base + fast) / 7)
    assert np.allclose(m.predict(X0, band="comfortable"), (base + comf) / 7)
    assert np.allclose(m.predict(X0), (base + fast + comf) / 10)
    # the protocol scores both on the same models: at k = 0 (base only) they agree
    cfg = ProtocolConfig(policies={"always (ζ=1.0)": "threshold:1.0"}, normative=False, remaining=False, **SMALL)
    ev = evaluate_subject(data, "S01", cfg)["evaluations"]
    held = [e for e in ev if e["design"] == "held-out"]
    assert all(e["r2_speed_aware"] is not None for e in held)
    assert all(e["r2_speed_aware"] == pytest.approx(e["r2"]) for e in held if e["iteration"] == 0)


def test_the_normative_windows_widened_on_the_bundled_data_are_the_four_docs_protocol_names():
    """docs/protocol.md: the ±0.1 m/s window is widened for 4 of the 72 cycles (the fast walkers
    2014001 and 2014025), with the other 17 subjects as references."""
    from forestgen.data.gait import load_cycles
    from forestgen.study.protocol import widened_windows

    real = build_dataset(load_cycles(), FeatureConfig(n_samples=60))
    w = widened_windows(real, sorted(np.unique(real.groups).tolist()))
    got = {(c["cycle"], c["window_m_s"], c["n_reference"]) for c in w["widened"]}
    assert w["n_cycles"] == 72
    assert got == {("2014001/C5_01/r", 0.4, 2), ("2014001/C5_01/l", 0.4, 3),
                   ("2014025/C5_02/r", 0.2, 4), ("2014025/C5_02/l", 0.2, 4)}


def _tables(res):
    """What a protocol run reports, without its wall times."""
    timing = {"fit_time_s", "predict_time_s"}
    ev = [{k: v for k, v in e.items() if k not in timing} for e in res["evaluations"]]
    designs = {d: {p: [{k: v for k, v in e.items() if not k.startswith(("fit_ms", "predict_ms"))} for e in rows]
                   for p, rows in per.items()} for d, per in res["summary"]["designs"].items()}
    return ev, designs, res["summary"]["side_by_side"], res["side_by_side"]


def test_protocol_on_a_dask_cluster_gives_the_same_tables(data):
    """The protocol's subjects as dask.distributed jobs (an in-process LocalCluster, 2 threads) give the
    tables of the local run, every number equal; the result says where it ran."""
    distributed = pytest.importorskip("distributed")
    cfg = ProtocolConfig(policies={"always (ζ=1.0)": "threshold:1.0"}, subjects=("S00", "S01", "S02"),
                         cross_speed=False, remaining=False, **SMALL)
    local = run_protocol(data, cfg, progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        with distributed.get_task_stream(client) as stream:
            remote = run_protocol(data, cfg, progress=False, scheduler=client)
    keys = [str(t["key"]) for t in stream.data]
    assert sum("evaluate_subject" in k for k in keys) >= 1  # the subjects ran as the cluster's tasks ...
    assert not any("build_trees" in k for k in keys)  # ... each whole in its worker, no tree as a task of its own
    assert _tables(remote) == _tables(local)
    assert local["executor"] == "local" and remote["executor"] == "dask"


def test_the_decision_rule_passes_only_when_every_causal_baseline_and_the_oracle_margin_are_beaten():
    """docs/protocol.md's rule: each causal-baseline contrast with its CI above 0 and Holm p < 0.05, and the
    phase forest's per-cycle median R² at least ORACLE_MARGIN over the oracle template's."""
    from forestgen.study.protocol import CAUSAL_BASELINE_CONTRASTS, ORACLE_MARGIN, PHASE_FOREST, decision_rule

    win = [dict(id=c, a=PHASE_FOREST, b="x", ci=[0.01, 0.03], p_holm=0.01) for c in CAUSAL_BASELINE_CONTRASTS]
    table = {PHASE_FOREST: {"r2_median": 0.97}, "oracle template": {"r2_median": 0.97 - ORACLE_MARGIN - 1e-9}}
    assert decision_rule(table, win) == dict(phase_forest_wins=True, failed=[], oracle_margin=pytest.approx(ORACLE_MARGIN))
    for i, broken in enumerate(({"ci": [-0.001, 0.03]}, {"p_holm": 0.06}, {"p_holm": None})):
        family = [dict(f, **broken) if j == i else f for j, f in enumerate(win)]
        out = decision_rule(table, family)
        assert not out["phase_forest_wins"] and len(out["failed"]) == 1 and CAUSAL_BASELINE_CONTRASTS[i] in out["failed"][0]
    short = {**table, "oracle template": {"r2_median": 0.965}}
    out = decision_rule(short, win)
    assert not out["phase_forest_wins"] and "needs +0.01" in out["failed"][0]
    assert not decision_rule({}, win)["phase_forest_wins"]
