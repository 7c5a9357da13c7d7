"""The headline results table: drawn from the protocol's and the bench's outputs, and the README shows the snapshot's."""

import json
from pathlib import Path

import pytest

from forestgen.core.errors import DataError
from forestgen.data.features import FeatureConfig, build_dataset
from forestgen.data.synthetic import make_synthetic_cycles
from forestgen.study.evaluation import subject_bootstrap_ci
from forestgen.study.judgesweep import METRICS
from forestgen.study.protocol import ProtocolConfig, run_protocol
from forestgen.study.report import make_dir, write_json
from forestgen.study.summary import (BEGIN, END, load_rows, markdown_table, readme_with_table, summarize,
                                     write_summary)

ROOT = Path(__file__).resolve().parents[2]
SMALL = dict(n_estimators=5, max_depth=4, update_n_estimators=4, update_max_depth=4, n_jobs=1)


def _bench_result() -> dict:
    row = dict(subject="S01", iteration=0, n_trees=100, n_nodes=12550, m4_us_typical=27.4, m4_us_flash=46.2,
               model_bytes=38502, mismatches=0)
    return dict(config=dict(budget=dict(latency_us=200.0, flash_bytes=256 * 1024)),
                rows=[row, {**row, "iteration": 1, "mismatches": 2}],
                fits={"always": dict(fits=True, fits_auto=False), "drop-oldest": dict(fits=False, fits_auto=True)})


def _heldout_result() -> dict:
    """Two settings, three subjects, two folds; the device gains 0.01·subject R² on the scored strides."""
    def stride(subject: int, deviation: float) -> dict:
        out = {"deviation": deviation}
        for key, *_ in METRICS:
            out.update({f"base_{key}": 0.9, f"device_{key}": 0.9 + 0.01 * subject})
        return out
    rows = [dict(subject=f"S{s}", setting=setting, fold=f"f{f}", same=True, fitted_on_fit=True, confirmed=f == 0,
                 rolled_back=0, judged=[stride(s, 0.0)], scored=[stride(s, 0.05 * s), stride(s, 0.01)])
            for setting in ("normative, before", "normative (defaults)") for s in (1, 2, 3) for f in (0, 1)]
    return dict(settings=["normative, before", "normative (defaults)"], rows=rows)


def test_the_device_rows_come_from_the_held_out_evaluation(tmp_path):
    write_json(make_dir(tmp_path / "personalise") / "heldout.json", _heldout_result())
    (row,) = summarize(tmp_path)  # the defaults' setting only
    est, lo, hi = subject_bootstrap_ci([0.01, 0.02, 0.03])
    assert row.result.startswith(f"ΔR² {est:+.4f} [{lo:+.4f}, {hi:+.4f}], Δ peak PF error {est:+.3f}")
    assert row.result.endswith("; 3 of 6 folds confirmed; ≤ 0.15 N·m/kg from the base")
    assert "towards the normative torque" in row.what
    assert row.scored_on.startswith("3 subjects × 2 folds") and row.command == "python -m forestgen.study.judgesweep"


@pytest.fixture(scope="module")
def protocol():
    data = build_dataset(make_synthetic_cycles(n_subjects=4, seed=3), FeatureConfig(n_samples=60))
    cfg = ProtocolConfig(policies={"always (ζ=1.0)": "threshold:1.0"}, cross_speed=False, remaining=False, **SMALL)
    return run_protocol(data, cfg, progress=False)


def test_rows_come_from_the_protocol_and_the_bench_outputs(protocol, tmp_path):
    for folder, result in (("protocol", protocol), ("bench", _bench_result())):
        write_json(make_dir(tmp_path / folder) / f"{folder}.json", result)
    rows = load_rows(write_summary(tmp_path))
    assert rows == summarize(tmp_path)
    side = protocol["summary"]["side_by_side"]
    base = side["models"][side["protocol_base"]]["r2_subject"]
    assert rows[0].result == f"{base[0]:.3f} [{base[1]:.3f}, {base[2]:.3f}]" and rows[0].command == "forestgen evaluate --feature-set study4"
    tested = [t for t in side["primary"] if "same_as" not in t]
    contrasts = [r for r in rows if r.what.startswith("P")]
    assert [r.what.split(":")[0] for r in contrasts] == [t["id"] for t in tested]
    for r, t in zip(contrasts, tested):
        assert f"{t['median_diff']:+.3f}" in r.result and f"Holm p {t['p_holm']:.2g}" in r.result
    m4, exact, fits = rows[-3:]
    assert "27 µs zero-wait, 46 µs" in m4.result and "37.6 KiB" in m4.result
    assert exact.result.startswith("2 mismatching outputs (2 models)")
    assert fits.result == "1 of 2 fit: drop-oldest — not: always"  # walk auto's verdict where the bench has one


def test_nothing_to_summarise_writes_nothing(tmp_path):
    assert write_summary(tmp_path) is None and not (tmp_path / "summary.json").exists()


def test_the_readme_table_is_the_snapshot(tmp_path):
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    rows = load_rows(ROOT / "docs" / "results" / "summary.json")
    assert rows, "docs/results/summary.json holds no rows"
    assert f"{BEGIN}\n{markdown_table(rows)}\n{END}" in readme, \
        "README's results table differs from docs/results/summary.json: python -m forestgen.study.summary --readme README.md"
    assert readme_with_table(readme, rows) == readme


def test_bad_summaries_and_readmes_are_refused(tmp_path):
    (tmp_path / "s.json").write_text(json.dumps([{"what": "x"}]))
    with pytest.raises(DataError, match="not a results summary"):
        load_rows(tmp_path / "s.json")
    (tmp_path / "t.json").write_text("[{")
    with pytest.raises(DataError, match="not a results summary"):
        load_rows(tmp_path / "t.json")
    with pytest.raises(DataError, match="no results markers"):
        readme_with_table("# a README\n", [])
