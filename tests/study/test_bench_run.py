"""The policy bench (small synthetic run through the real M4 image) and the main job's model steps."""

import json

import numpy as np
import pytest

from forestgen.cli import main
from forestgen.core.errors import DataError
from forestgen.data.features import FeatureConfig, build_dataset
from forestgen.data.synthetic import make_synthetic_cycles
from forestgen.study import bench
from forestgen.study.bench import BenchConfig, Budget, bench_markdown, bench_plots, fits_budget, run_bench

from helpers import assert_png_drawn, record_figures

SMALL = dict(n_estimators=6, max_depth=4, update_n_estimators=5, update_max_depth=5, rows_emulated=4)


@pytest.mark.target
def test_bench_rows_policies_and_budget(tmp_path, monkeypatch):
    data = build_dataset(make_synthetic_cycles(n_subjects=3, seed=2), FeatureConfig(n_samples=50, feature_set="thigh4"))
    policies = {"always": "threshold:1.0", "weighted 2×3": "threshold:1.0,weighted:2x3", "tree budget": "threshold:1.0,tree-budget:11"}
    cfg = BenchConfig(subjects=("S01",), policies=policies, budget=Budget(flash_bytes=10**6), auto=False, **SMALL)
    res = run_bench(data, cfg, progress=False, workdir=tmp_path / "w")
    rows = res["rows"]
    assert len(rows) == 3 * 4
    assert all(r["mismatches"] == 0 for r in rows)
    always = [r for r in rows if r["policy"] == "always"]
    assert [r["n_trees"] for r in always] == [6, 11, 16, 21]
    # flash and M4 cost grow with the model; host timing is positive
    assert always[0]["model_bytes"] < always[-1]["model_bytes"]
    assert always[0]["m4_instructions_mean"] < always[-1]["m4_instructions_mean"]
    assert all(r["host_ns"] > 0 and r["ram_bytes"] > 0 for r in rows)
    budget = [r for r in rows if r["policy"] == "tree budget"]
    assert max(r["n_trees"] for r in budget) == 11
    assert res["fits"]["always"]["fits"] is True
    tight = fits_budget(rows, Budget(flash_bytes=always[1]["model_bytes"]))
    assert tight["always"]["fits"] is False and tight["tree budget"]["fits"] is True
    assert tight["always"]["why"].startswith("k=2: flash") and tight["tree budget"]["why"] == ""
    slow = fits_budget(rows, Budget(loop_hz=1e6))  # 0.2 µs per tick: nothing fits, each says why
    assert not any(p["fits"] for p in slow.values()) and all("µs with flash wait states" in p["why"] for p in slow.values())
    # the previous (pre-order) table walk on the same rows in the same run (on these 6-21 tiny trees the pair
    # walk's fixed per-call/per-tree work can cost more; docs/target.md has the real models)
    assert all(r["preorder_instructions_mean"] > 0 and r["preorder_us_flash"] > 0 for r in rows)
    assert all(r["m4_instructions_per_cmp"] > 0 for r in rows) and "fits_preorder" in res["fits"]["always"]
    md = bench_markdown(res)
    assert "| S01 | always | 3 |" in md and "Which policies fit" in md and "Side by side with emlearn" in md
    assert "pre-order walk (before)" in md and "why not" in md
    # the heap layout beside the default walk, same rows, same run (fewer table bytes where trees are complete)
    assert all(r["heap_instructions_mean"] > 0 and r["heap_us_flash"] > 0 and r["heap_bytes_per_node"] > 0 for r in rows)
    assert "heap layout: B/node" in md
    # the unrolled walk: faster per visited node, more flash per node (on the largest model: on the smallest the
    # table walk's code, 0.7 KB with the M4 four-tree schedule, weighs more than a few tiny trees)
    assert all(r["unrolled_instructions_mean"] < r["m4_instructions_mean"] for r in rows)
    assert always[-1]["unrolled_model_bytes"] > always[-1]["model_bytes"]
    assert "fits_unrolled" in res["fits"]["always"]
    # emlearn side by side on the base and the final unweighted hybrid, same rows
    assert [p["n_trees"] for p in res["peers"]] == [6, 21]
    for p in res["peers"]:  # emlearn on the same model, its ratio = emlearn's count over ours (None: no emlearn)
        if p["ratios"] is not None:
            assert p["peer"]["n_trees"] == p["n_trees"] and p["peer"]["rows"] == SMALL["rows_emulated"]
            assert p["ratios"]["instructions_mean_ratio"] == pytest.approx(
                p["peer"]["instructions_mean"] / p["ours"]["instructions_mean"], rel=1e-9)
    seen = record_figures(monkeypatch, bench)
    paths = bench_plots(res, tmp_path)
    assert [p.name for p in paths] == ["policies_per_update.png", "pareto_r2_flash.png"]
    per_update, pareto = seen
    assert len(per_update["titles"]) == 3 and len(per_update["lines"][0]) == len(policies)
    always_r2 = [r["r2"] for r in always]
    assert any(np.allclose(y, always_r2) for _, y in per_update["lines"][0])  # the R² curve of 'always'
    assert pareto["collections"] == [len(policies)]  # one scatter per policy
    for p in paths:
        assert_png_drawn(p)
    with pytest.raises(DataError):
        run_bench(data, BenchConfig(subjects=("nobody",), policies=policies, **SMALL), progress=False)


@pytest.mark.target
def test_bench_fits_table_lets_walk_auto_place_the_tables_and_says_why_not(tmp_path):
    data = build_dataset(make_synthetic_cycles(n_subjects=3, seed=2), FeatureConfig(n_samples=50, feature_set="thigh4"))
    cfg = BenchConfig(subjects=("S01",), policies={"always": "threshold:1.0"}, preorder=False, unrolled=False,
                      peers=False, budget=Budget(flash_bytes=10**6, ram_kib=1), **SMALL)
    rows = run_bench(data, cfg, progress=False, workdir=tmp_path / "w")["rows"]
    cands = [{(c["walk"], c["place"].split(":")[0]): c for c in r["auto_candidates"] if c["layout"] == "auto"}
             for r in rows]
    # the table walk is measured in the other node layouts too (here heap trees beside pair ones)
    assert all({c["layout"] for c in r["auto_candidates"] if c["walk"] == "table"} > {"auto"} for r in rows)
    assert all(c[("table", "flash")]["us_flash"] > 0 for c in cands)
    # 1 KiB of RAM holds the 6-tree base's tables (base first): RAM reads without wait states, same flash
    first = cands[0][("table", "ram")]
    assert first["ram_table_bytes"] > 0 and first["us_flash"] < cands[0][("table", "flash")]["us_flash"]
    last = cands[-1][("table", "flash")]
    # a latency budget only the RAM placement meets at k=0: auto picks it where the flash-only column says no
    tight = Budget(flash_bytes=10**6, ram_kib=1, tick_share=(first["us_flash"] + 0.01) / 1000)
    fits = fits_budget(rows, tight)["always"]
    ok = [c for c in cands[0].values() if c["us_flash"] is not None and c["us_flash"] <= tight.latency_us]
    best = min(ok, key=lambda c: c["us_flash"])
    assert fits["auto_picks"][0] == f"{best['walk']}/{best['place']}" and fits["why"].startswith("k=0: ")
    # over budget at the last iteration whatever the walk and layout: the table says so and gives every candidate's cost
    smallest = min(c["model_bytes"] for c in rows[-1]["auto_candidates"] if c["us_flash"] is not None)
    small = Budget(flash_bytes=smallest - 1, ram_kib=1)
    fits = fits_budget(rows, small)["always"]
    assert not fits["fits_auto"] and fits["auto_picks"][-1] == "none" and fits["why_auto"].startswith("k=3: nothing fits")
    assert f"table/flash ({last['layouts']}) {last['model_bytes'] / 1024:.0f} KiB > {(smallest - 1) / 1024:.0f}" in \
        fits["why_auto"]
    labels = {c["layouts"] for c in rows[-1]["auto_candidates"] if c["walk"] == "table"}
    assert len(labels) == 2 and all(f"table/flash ({lab})" in fits["why_auto"] for lab in labels)  # each layout listed
    res = dict(config=bench._config_dict(BenchConfig(budget=small)), rows=rows, fits={"always": fits}, peers=[])
    assert "fits (walk auto, placement per iteration)" in bench_markdown(res)


def test_main_job_model_steps_on_real_data(tmp_path, capsys):
    """forestgen run without the long protocol and bench: train, adapt, export, verify, firmware replay."""
    assert main(["run", "--out", str(tmp_path), "--skip-protocol", "--skip-bench", "--skip-held-out"]) == 0
    out = capsys.readouterr().out
    assert "OK: 0 mismatches" in out and "error bound" in out
    assert "features == Python fixed-point reference: True; torque == predict_q: True" in out
    manifest = json.loads((tmp_path / "export" / "ankle.json").read_text())
    assert manifest["name"] == "ankle"
    assert manifest["feature_pipeline"]["mode"] == "causal"  # the device's pipeline, else export refuses
    assert (tmp_path / "model" / "personalised.npz").stat().st_size > 0
    assert "signed (Ed25519" in out and "install: OK" in out and "confirm: OK" in out
    assert "boot: CONFIRMED; highest confirmed security counter 65536" in out  # release 1
    assert "last refused: ERR_ROLLBACK" in out  # the replay after the reboot
    assert "C task == Python specification (events, counters, blob words): yes, 0 mismatching words" in out
    assert (tmp_path / "review" / "review.html").is_file()  # written before the release was signed
    assert out.index("2g. the review page") < out.index("2g. the release for this unit")


def test_bench_consolidation_rows_device_fitter_bound_and_baselines(tmp_path, monkeypatch):
    """The consolidating policies of the bench: base + one segment at every iteration, the device's
    integer fitter (midpoint rule, 2 features per node) where the policy says so, a worst-case bound
    that covers every measured size; and the baselines' R² on the same held-out cycle. The M4
    measurement is replaced by a size model here (the target tests above run it)."""
    from forestgen.fixed.fit_q import IntegerFitter
    from forestgen.forest import hybrid

    data = build_dataset(make_synthetic_cycles(n_subjects=3, seed=2), FeatureConfig(n_samples=50, feature_set="thigh4"))
    fake = dict(mismatches=0, r2_fixed=0.0, flash_bytes=0, ram_bytes=0, bytes_per_node=4.0, m4_instructions_mean=1.0,
                m4_instructions_worst=1, m4_us_typical=1.0, m4_us_flash=1.0, m4_cycles_per_visited_node=1.0,
                m4_instructions_per_cmp=1.0, m4_cycles_per_cmp=1.0, host_ns=1.0)
    monkeypatch.setattr(bench._Measurer, "__call__",
                        lambda self, model, X, y, R: dict(fake, model_bytes=4 * (model.n_nodes_ + model.n_trees_)))
    seen = []
    fit = hybrid.HybridForestRegressor._fit_segment_trees

    def spy(self, X, y, shape, seq):
        seen.append((str(self.fitter), self.max_features, X.shape[0]))
        return fit(self, X, y, shape, seq)

    monkeypatch.setattr(hybrid.HybridForestRegressor, "_fit_segment_trees", spy)
    pol = {"always": "threshold:1.0", "consolidate K=3 (≤ 256 rows)": "threshold:1.0,consolidate:3r256",
           "consolidate K=3, device fitter": "threshold:1.0,consolidate:3"}
    cfg = BenchConfig(subjects=("S01",), policies=pol, peers=False, auto=False, unrolled=False, preorder=False,
                      heap=False, **SMALL)
    res = run_bench(data, cfg, progress=False, workdir=tmp_path)
    for name in list(pol)[1:]:
        rows = [r for r in res["rows"] if r["policy"] == name]
        assert [r["n_trees"] for r in rows] == [6, 11, 11, 11]  # base + one consolidated segment
        assert res["fits"][name]["bound_bytes"] >= max(r["model_bytes"] for r in rows)
    assert "bound_bytes" not in res["fits"]["always"]
    assert seen[3:6] == [("fast", 1.0, 50), ("fast", 1.0, 100), ("fast", 1.0, 150)]  # the pooled strides
    assert seen[6:9] == [(str(IntegerFitter("mid")), 2, 50), (str(IntegerFitter("mid")), 2, 100),
                         (str(IntegerFitter("mid")), 2, 150)]
    names = [b["baseline"] for b in res["baselines"]]
    assert names[0] == "oracle template" and "impedance law" in names and all(b["subject"] == "S01" for b in res["baselines"])
    md = bench_markdown(res)
    assert "worst-case KiB (bound)" in md and "## Baselines on the same held-out cycles" in md
