"""Feature pipeline (resample, filter, deg/s velocities, feature sets, Dataset) and the ablation command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from forestgen.cli import main
from forestgen.core.errors import DataError, OutputError
from forestgen.data.features import (
    FEATURE_SETS,
    FEATURE_UNITS,
    FeatureConfig,
    build_dataset,
    cycle_features,
    derivative,
    filter_signal,
    resample_cycle,
)
from forestgen.data.gait import GaitCycle, load_cycles
from forestgen.data.synthetic import make_synthetic_cycles
from forestgen.study.ablation import markdown_table, run_ablation
from forestgen.study.report import write_json

from helpers import lerp_by_hand

PCT = np.linspace(0.0, 1.0, 101)


def _replace(cycle: GaitCycle, duration_s: float | None = None, **channels) -> GaitCycle:
    merged = {**cycle.channels, **channels}
    merged = {k: v for k, v in merged.items() if v is not None}
    return GaitCycle(**{**cycle.__dict__, "channels": merged,
                        "duration_s": cycle.duration_s if duration_s is None else duration_s})


@pytest.fixture(scope="module")
def synthetic():
    return make_synthetic_cycles(n_subjects=4, seed=1)


def test_feature_sets_are_known_and_have_units():
    assert FEATURE_SETS["study4"] == ("hip_angle", "knee_velocity", "shank_velocity", "hip_velocity")
    assert FEATURE_SETS["thigh4"] == ("thigh_angle", "knee_velocity", "shank_velocity", "thigh_velocity")
    assert len(FEATURE_SETS["study9"]) == 9
    for names in FEATURE_SETS.values():
        assert all(FEATURE_UNITS[n] in ("deg", "deg/s", "m", "kg", "1") for n in names)
    assert FeatureConfig("study9").units[-3:] == ("m", "kg", "m")


@pytest.mark.parametrize("duration", [0.8, 1.6])
@pytest.mark.parametrize("causal", [False, True])
def test_velocity_is_deg_per_second_of_an_analytic_sinusoid(synthetic, duration, causal):
    amp = 20.0  # deg; one period per cycle -> f = 1/duration Hz, well below the 6 Hz cutoff
    cycle = _replace(synthetic[0], duration_s=duration, hip=amp * np.sin(2 * np.pi * PCT))
    config = FeatureConfig("study4", causal=causal)
    X, _ = cycle_features(cycle, config)
    t = np.linspace(0.0, duration, config.n_samples)
    expected = amp * 2 * np.pi / duration * np.cos(2 * np.pi * t / duration)
    if causal:  # a causal filter lags: compare amplitudes after the start-up, not phases
        assert np.ptp(X[60:, 3]) / 2 == pytest.approx(amp * 2 * np.pi / duration, rel=0.05)
    else:
        # whole cycle, ends included (full-length odd padding: no filtfilt edge transient)
        np.testing.assert_allclose(X[:, 3], expected, atol=0.01 * np.abs(expected).max())
        np.testing.assert_allclose(X[:, 0], amp * np.sin(2 * np.pi * t / duration), atol=0.05)


def test_derivative_helpers():
    x = np.array([0.0, 1.0, 4.0, 9.0])
    np.testing.assert_allclose(derivative(x, 0.5, causal=True), [0.0, 2.0, 6.0, 10.0])
    np.testing.assert_allclose(derivative(x, 0.5, causal=False), [2.0, 4.0, 8.0, 10.0])


def test_causal_filter_depends_only_on_the_past():
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.standard_normal(200))
    future = x.copy()
    future[121:] += rng.standard_normal(79) * 10
    causal, zero_phase = FeatureConfig(causal=True), FeatureConfig(causal=False)
    a, b = filter_signal(x, 200.0, causal), filter_signal(future, 200.0, causal)
    np.testing.assert_array_equal(a[:121], b[:121])
    assert not np.allclose(a[121:], b[121:])
    # the zero-phase path does look ahead (so the check above can fail)
    assert not np.allclose(filter_signal(x, 200.0, zero_phase)[:121], filter_signal(future, 200.0, zero_phase)[:121])
    # steady-state start: a constant input passes unchanged from the first sample
    np.testing.assert_allclose(filter_signal(np.full(50, 7.0), 200.0, causal), 7.0)


def test_causal_features_of_a_cycle_depend_only_on_the_past(synthetic):
    config = FeatureConfig("thigh_knee_shank", causal=True)
    base = synthetic[2]
    changed = {ch: np.r_[base.channels[ch][:60], base.channels[ch][60:] + 15.0] for ch in ("thigh", "knee", "shank")}
    Xa, _ = cycle_features(base, config)
    Xb, _ = cycle_features(_replace(base, **changed), config)
    past = np.linspace(0, 100, config.n_samples) <= 59  # resampled rows that use points 0..59 only
    np.testing.assert_array_equal(Xa[past], Xb[past])
    assert not np.allclose(Xa[~past], Xb[~past])


def test_zero_phase_has_no_lag_but_causal_does():
    fs, f = 200.0, 1.0
    t = np.arange(400) / fs
    x = np.sin(2 * np.pi * f * t)
    lags = np.arange(-20, 21)

    def lag(y):
        core = slice(100, 300)
        return lags[np.argmax([np.dot(x[core], np.roll(y, -k)[core]) for k in lags])]

    assert lag(filter_signal(x, fs, FeatureConfig(causal=False))) == 0
    assert lag(filter_signal(x, fs, FeatureConfig(causal=True))) > 0



def test_resample_is_linear_interpolation():
    np.testing.assert_allclose(resample_cycle(np.linspace(0.0, 100.0, 101), 201), np.linspace(0.0, 100.0, 201),
                               atol=1e-12)  # a ramp stays the same ramp
    x = np.cos(np.linspace(0, 3, 101)) ** 3
    np.testing.assert_allclose(resample_cycle(x, 37), lerp_by_hand(x, 37), rtol=0, atol=1e-12)
    assert resample_cycle(x, 37)[0] == x[0] and resample_cycle(x, 37)[-1] == x[-1]


def test_target_is_resampled_torque_unfiltered(synthetic):
    config = FeatureConfig("study9", n_samples=150)
    X, y = cycle_features(synthetic[5], config)
    np.testing.assert_allclose(y, lerp_by_hand(synthetic[5].channels["ankle_torque"], 150), rtol=0, atol=1e-12)
    assert X.shape == (150, 9) and X.dtype == np.float64
    c = synthetic[5]
    np.testing.assert_array_equal(X[:, 6:], np.tile([c.height_m, c.mass_kg, c.leg_length_m], (150, 1)))


@pytest.mark.parametrize("feature_set", sorted(FEATURE_SETS))
def test_real_and_synthetic_features_are_finite(synthetic, feature_set):
    for causal in (False, True):
        config = FeatureConfig(feature_set, causal=causal)
        for cycles in (synthetic, load_cycles()):
            ds = build_dataset(cycles, config)
            assert ds.X.shape == (len(cycles) * 200, len(config.names))
            assert np.all(np.isfinite(ds.X)) and np.all(np.isfinite(ds.y))


def test_real_velocities_are_physical():
    ds = build_dataset(load_cycles(), FeatureConfig("thigh_knee_shank"))
    knee_velocity = ds.X[:, 4]
    assert 300 < np.abs(knee_velocity).max() < 800  # deg/s, not deg per % of the cycle
    assert 1.0 < ds.y.max() < 2.2  # N·m/kg, plantar flexion positive


def test_config_and_feature_errors(synthetic):
    with pytest.raises(DataError, match="unknown feature set 'nope'; known: study4, study9"):
        FeatureConfig("nope")
    with pytest.raises(DataError, match="n_samples must be at least 10"):
        FeatureConfig(n_samples=5)
    with pytest.raises(DataError, match="cutoff_hz must be a positive"):
        FeatureConfig(cutoff_hz=0.0)
    with pytest.raises(DataError, match="filter_order must be 1..8"):
        FeatureConfig(filter_order=0)
    with pytest.raises(DataError, match="not below the Nyquist"):
        cycle_features(synthetic[0], FeatureConfig(cutoff_hz=150.0))
    with pytest.raises(DataError, match="feature thigh_angle needs channel 'thigh'"):
        cycle_features(_replace(synthetic[0], thigh=None), FeatureConfig("thigh4"))
    with pytest.raises(DataError, match="channel knee: expected 101 finite values"):
        build_dataset([_replace(synthetic[0], knee=np.full(101, np.nan))], FeatureConfig("study4"))
    with pytest.raises(DataError, match="no gait cycles"):
        build_dataset([], FeatureConfig())
    # a set that does not use a channel does not need it
    X, _ = cycle_features(_replace(synthetic[0], hip=None, pelvis_tilt=None), FeatureConfig("thigh4"))
    assert X.shape == (200, 4)


def test_dataset_subsets(synthetic):
    ds = build_dataset(synthetic, FeatureConfig("thigh4", n_samples=50))
    assert ds.n_cycles == 16 and ds.subjects == ["S00", "S01", "S02", "S03"]
    sub = ds.for_subject("S02")
    assert sub.n_cycles == 4 and set(sub.groups) == {"S02"} and sorted(set(sub.cycle_id)) == [0, 1, 2, 3]
    np.testing.assert_array_equal(sub.cycle(1)[0], ds.cycle(9)[0])
    picked = ds.subset([3, 7])
    assert [c.key for c in picked.cycles] == [ds.cycles[3].key, ds.cycles[7].key]
    np.testing.assert_array_equal(picked.cycle(1)[1], ds.cycle(7)[1])
    half = ds.subset(np.arange(ds.y.shape[0]) % 50 < 25)
    assert half.y.shape == (16 * 25,) and half.n_cycles == 16
    with pytest.raises(DataError, match="subject S09 is not in this dataset"):
        ds.for_subject("S09")
    with pytest.raises(DataError, match="cycle index 16 is outside 0..15"):
        ds.cycle(16)
    with pytest.raises(DataError, match="cycle ids must be in 0..15"):
        ds.subset([99])
    with pytest.raises(DataError, match="row mask has shape"):
        ds.subset(np.ones(3, dtype=bool))
    with pytest.raises(ValueError):
        ds.X[0, 0] = 1.0


def test_synthetic_torque_is_learnable_across_subjects():
    cycles = make_synthetic_cycles(n_subjects=5, seed=2)
    (result,) = run_ablation(cycles, ["thigh4"], n_estimators=10, max_depth=6, show_progress=False)
    assert result.pooled_r2 > 0.8 and result.rmse < 0.25
    assert result.median_subject_r2 < 1.0 and set(result.subject_r2) == {f"S0{i}" for i in range(5)}
    assert sum(result.importances.values()) == pytest.approx(1.0)
    table = markdown_table([result])
    assert table.splitlines()[2].startswith(f"| thigh4 | {result.pooled_r2:.3f} |")


def test_nested_depth_is_chosen_on_the_training_subjects_only(monkeypatch):
    """--nested-depths: each fold's grid search sees its training subjects' rows only; the chosen depth
    is the one the forest of that fold is fitted with; per-cycle R² beside the per-subject one."""
    from forestgen.study import ablation

    cycles = make_synthetic_cycles(n_subjects=4, seed=2)
    seen = []
    search = ablation.grid_search_base

    def spy(X, y, groups, grid, **kw):
        seen.append(sorted(set(groups)))
        return search(X, y, groups, grid, **kw)

    monkeypatch.setattr(ablation, "grid_search_base", spy)
    (r,) = run_ablation(cycles, ["thigh4"], n_estimators=5, max_depth=6, show_progress=False, depth_grid=(2, 8))
    assert seen == [sorted({f"S0{i}" for i in range(4)} - {s}) for s in ("S00", "S01", "S02", "S03")]
    assert set(r.chosen_depths) == {"S00", "S01", "S02", "S03"} and set(r.chosen_depths.values()) <= {2, 8}
    assert len(r.cycle_r2) == 16 and r.median_cycle_r2 == pytest.approx(np.median(list(r.cycle_r2.values())))
    assert "depths chosen (folds)" in markdown_table([r])


def test_ablation_command_writes_json(tmp_path, capsys):
    out = tmp_path / "ablation.json"
    rc = main(["ablation", "--feature-sets", "shank2", "--n-estimators", "3", "--subjects", "2014001,2014004,2014007",
               "--importance", "permutation", "--out", str(out), "--no-progress"])
    assert rc == 0
    payload = json.loads(out.read_text())
    (res,) = payload["results"]
    assert res["feature_set"] == "shank2" and set(res["subject_r2"]) == {"2014001", "2014004", "2014007"}
    assert res["importance_kind"] == "permutation" and res["feature_config"]["n_estimators"] == 3
    assert "| shank2 |" in capsys.readouterr().out
    assert [p.name for p in tmp_path.iterdir()] == ["ablation.json"]  # no temp file left


def test_ablation_command_errors(tmp_path, capsys):
    assert main(["ablation", "--feature-sets", "bogus", "--no-progress"]) == 2
    assert "unknown feature set 'bogus'" in capsys.readouterr().err
    assert main(["ablation", "--subjects", "123", "--no-progress"]) == 2
    assert "unknown subject(s) 123" in capsys.readouterr().err
    assert main(["ablation", "--feature-sets", " , ", "--no-progress"]) == 2
    with pytest.raises(OutputError, match="folder .* does not exist"):
        write_json(tmp_path / "missing" / "x.json", {})
    target = tmp_path / "keep.json"
    target.write_text("old")
    with pytest.raises(TypeError):
        write_json(target, {"x": object()})
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["keep.json"]
