"""Scoring a stride and the statistics of the reports (forestgen.study.evaluation), on known answers."""

import numpy as np
import pytest

from forestgen.study.evaluation import (
    holm,
    paired_contrast,
    paired_subject_bootstrap,
    per_subject,
    stride_metrics,
    subject_bootstrap_ci,
    wilcoxon_paired,
)


def test_stride_metrics_known_answers():
    n = 100
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    measured = np.sin(np.pi * t) ** 2 * 1.5  # peak 1.5 N·m/kg at 50 %
    shifted = np.roll(measured, 5)  # the same curve 5 % late
    m = stride_metrics(measured, shifted)
    assert m["peak_error"] == pytest.approx(0.0, abs=1e-12) and m["peak_timing_error_pct"] == 5.0
    assert m["rmse"] > 0 and m["r2"] < 1
    scaled = stride_metrics(measured, 1.1 * measured)
    assert scaled["peak_error"] == pytest.approx(0.15) and scaled["peak_timing_error_pct"] == 0.0
    assert scaled["rmse"] == pytest.approx(0.1 * np.sqrt(np.mean(measured**2)))
    assert stride_metrics(measured, measured)["r2"] == 1.0


def test_positive_work_is_torque_times_plantar_flexion_velocity():
    dt = 0.01
    ankle = -np.linspace(0.0, 10.0, 101)  # plantar-flexing 10° over 1 s: omega_pf = +10°/s
    torque = np.full(101, 1.0)  # 1 N·m/kg plantar flexion: positive work 1 × 10° in rad per second
    m = stride_metrics(torque, 2 * torque, ankle, dt)
    assert m["positive_work_measured"] == pytest.approx(np.deg2rad(10.0) * 101 * dt, rel=1e-9)
    assert m["positive_work_error"] == pytest.approx(m["positive_work_measured"])
    assert stride_metrics(torque, torque, -ankle, dt)["positive_work_measured"] == 0.0  # dorsiflexing: negative work
    with pytest.raises(ValueError, match="dt_s"):
        stride_metrics(torque, torque, ankle)
    with pytest.raises(ValueError, match="samples"):
        stride_metrics(torque, torque[:-1])


def test_subject_bootstrap_draws_whole_subjects():
    # two subjects: all of one at 0, all of the other at 1; the median of a resample is 0, 0.5 or 1
    est, lo, hi = subject_bootstrap_ci({"a": [0.0] * 10, "b": [1.0] * 10}, n_boot=2000, seed=0)
    assert est == 0.5 and (lo, hi) == (0.0, 1.0)
    # one value per subject, a constant: a zero-width interval
    assert subject_bootstrap_ci([0.3] * 12, n_boot=200) == (0.3, 0.3, 0.3)
    assert subject_bootstrap_ci({"a": [1.0, 2.0]}, statistic=np.mean, n_boot=10) == (1.5, 1.5, 1.5)
    assert all(np.isnan(v) for v in subject_bootstrap_ci({"a": [np.nan]}))
    one = subject_bootstrap_ci(list(np.random.default_rng(0).normal(size=18)), seed=4)
    assert one == subject_bootstrap_ci(list(np.random.default_rng(0).normal(size=18)), seed=4)
    assert one[1] < one[0] < one[2]


def test_wilcoxon_counts_only_subjects_that_contributed():
    before = {s: 0.9 for s in "abcdefgh"}
    after = {**before, "a": 0.95, "b": 0.96, "c": 0.97, "d": 0.85}  # 4 differ, 4 tie
    w = wilcoxon_paired(after, before)
    assert w["n"] == 4 and w["n_paired"] == 8 and 0 < w["p"] <= 1 and w["median_diff"] == 0.0
    assert wilcoxon_paired({"a": 1.0, "b": 2.0}, {"a": 1.0, "b": 2.0}) is None  # nobody contributed
    assert wilcoxon_paired({"a": 1.0, "z": 2.0}, {"a": 0.0, "b": 2.0}) is None  # one pair only


def test_holm_step_down_by_hand():
    # sorted 0.005, 0.01, 0.03, 0.04 -> ×4, ×3, ×2, ×1 = 0.02, 0.03, 0.06, 0.04 -> monotone 0.06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm([0.5, 0.9]) == [1.0, 1.0] and holm([]) == []


def test_paired_bootstrap_resamples_subjects_with_their_streams():
    """Known answers: a constant shift has a zero-width CI at the shift; two subjects whose streams sit at
    0 and at 1 (the reference at 0) give the resamples {0,0}, {1,1}, {0,1} (median 0, 1, 0.5 with
    probability 1/4, 1/4, 1/2), so the 95 % CI is [0, 1] and half the resamples are 0.5. Resampling the
    streams instead of the subjects would put nearly every resample near 0.5."""
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(30, 3))
    groups = np.repeat(["a", "b", "c"], 10)
    shift = paired_subject_bootstrap(ref - 0.25, ref, groups, n_boot=300)
    assert np.allclose(shift["ci"], -0.25) and np.allclose(shift["worst_ci"], -0.25)
    a = np.repeat([[0.0], [1.0]], 20, axis=0)
    two = paired_subject_bootstrap(a, np.zeros_like(a), np.repeat([1, 2], 20), n_boot=2000, seed=3)
    assert two["ci"] == [[0.0, 1.0]]
    # the middle 40 %: only the mixed resample {0,1} (median 0.5; resampled streams would give 0 or 1 there)
    assert paired_subject_bootstrap(a, np.zeros_like(a), np.repeat([1, 2], 20), n_boot=2000, seed=3, level=0.4)["ci"] == [[0.5, 0.5]]
    # seeded: the same seed the same resamples, another seed others
    noisy = ref + rng.normal(size=ref.shape)
    one = paired_subject_bootstrap(noisy, ref, groups, 200, seed=1)
    assert one == paired_subject_bootstrap(noisy, ref, groups, 200, seed=1) != paired_subject_bootstrap(noisy, ref, groups, 200, seed=2)
    with pytest.raises(ValueError, match="pair up"):
        paired_subject_bootstrap(a, a[:-1], np.repeat([1, 2], 20))


def test_per_subject_median_of_its_strides_with_transform_and_gaps():
    rows = [dict(subject="b", v=-3.0), dict(subject="a", v=1.0), dict(subject="a", v=5.0), dict(subject="a", v=2.0),
            dict(subject="b", v=None), dict(subject="c", v=float("nan"))]
    assert per_subject(rows, "v") == {"a": 2.0, "b": -3.0}
    assert per_subject(rows, "v", transform=abs) == {"a": 2.0, "b": 3.0}
    assert per_subject(rows, "v", statistic=np.mean) == {"a": pytest.approx(8 / 3), "b": -3.0}


def test_paired_contrast_is_the_bootstrap_ci_beside_the_wilcoxon_test():
    rng = np.random.default_rng(3)
    b = {f"s{i}": float(v) for i, v in enumerate(rng.normal(0.9, 0.05, 12))}
    a = {s: v + 0.02 + 0.01 * rng.standard_normal() for s, v in b.items()}
    a["s0"] = b["s0"]  # one subject without a difference: not counted in n
    c = paired_contrast(a, b, n_boot=500)
    d = [a[s] - b[s] for s in sorted(b)]
    assert c["median_diff"] == pytest.approx(np.median(d))
    assert (c["median_diff"], *c["ci"]) == pytest.approx(subject_bootstrap_ci(d, n_boot=500))
    w = wilcoxon_paired(a, b)
    assert c["p"] == w["p"] and c["n"] == 11 == w["n"] and c["n_paired"] == 12
    assert c["ci"][0] > 0  # a clear gain
    one = paired_contrast({"x": 1.0, "y": 2.0}, {"x": 1.0, "y": 1.0})
    assert one["p"] is None and one["n"] == 1  # fewer than 2 subjects differ: no test, the CI still given
