"""The causal gait phase (forestgen.data.phase): the detector, the stride bookkeeping, the periodic
estimate on a cycle, and the feature column."""

import numpy as np
import pytest

from forestgen.data.features import FEATURE_UNITS, FeatureConfig, build_dataset, butter_coefficients, resample_cycle
from forestgen.data.phase import (
    HS_ARM_DEG_S,
    causal_phase,
    cycle_phase,
    detector_fires,
    phase_counts,
    stride_ticks,
)
from forestgen.data.synthetic import make_synthetic_cycles


def test_detector_arms_above_arm_and_fires_once_at_or_below_fire():
    v = np.array([0, 10, 200, 300, 100, 0, -5, 0, 200, 1, -1, -2])
    fires = detector_fires(v, 150, 0)
    assert np.flatnonzero(fires).tolist() == [5, 10]  # at 0 (not at -5: disarmed), then after the 2nd swing
    assert not detector_fires(np.full(20, 149), 150, 0).any()  # never armed
    assert not detector_fires(np.array([151, 150, 1]), 150, 0).any()  # armed, never at or below 0


def test_phase_counts_strides_refractory_pause_and_nominal():
    fires = np.zeros(60, dtype=bool)
    fires[[5, 8, 25, 45]] = True  # 8: 3 samples after 5 (< min 10): ignored
    elapsed, stride = phase_counts(fires, min_ticks=10, max_ticks=30, nominal_ticks=12)
    assert elapsed[:5].tolist() == [31] * 5  # no heel strike yet: saturated (phase 1)
    assert elapsed[5] == 0 and stride[5] == 12  # the first strike: elapsed was max + 1, the nominal stays
    assert elapsed[8] == 3 and stride[8] == 12  # the early firing changed nothing
    assert elapsed[25] == 0 and stride[25] == 20  # a 20-sample stride
    assert elapsed[44] == 19 and elapsed[45] == 0 and stride[45] == 20
    long = np.zeros(100, dtype=bool)
    long[[0, 50, 70]] = True
    e, st = phase_counts(long, 10, 30, 12)
    assert st[50] == 12 and e[49] == 31  # a 50-sample pause: counted to max + 1, the stride kept
    assert st[70] == 20 and e[69] == 19


def test_causal_phase_is_causal_and_saturates():
    rng = np.random.default_rng(0)
    fs = 200.0
    t = np.arange(0, 5, 1 / fs)
    v = 300 * np.sin(2 * np.pi * t / 1.1) + rng.normal(0, 5, t.size)
    ph = causal_phase(v, fs)
    assert ph.min() >= 0 and ph.max() <= 1.0
    k = 500
    v2 = v.copy()
    v2[k + 1:] = rng.normal(0, 400, v2.size - k - 1)  # a different future
    np.testing.assert_array_equal(causal_phase(v2, fs)[:k + 1], ph[:k + 1])
    assert np.all(causal_phase(np.zeros(100), fs) == 1.0)  # no heel strike: 1
    assert stride_ticks(1000) == (600, 2000, 1100)


def test_cycle_phase_on_a_periodic_shank_is_a_ramp_from_the_detection():
    n, duration = 200, 1.2
    dt = duration / (n - 1)
    pct = np.linspace(0, 1, n)
    shank = 30 * np.sin(2 * np.pi * pct)  # velocity 30·2π/1.2 ≈ 157 deg/s peak: arms, fires at the trough
    b, a = butter_coefficients(1 / dt, FeatureConfig())
    ph = cycle_phase(shank, dt, b, a)
    zero = np.flatnonzero(ph == 0)
    assert zero.size >= 1
    k0 = zero[0]
    steps = np.diff(ph[k0:])
    np.testing.assert_allclose(steps, 1 / (n - 1))  # one period per stride: the stride is this cycle
    assert 0.0 < ph[k0 - 1] < 1.0 if k0 else True
    assert HS_ARM_DEG_S < 30 * 2 * np.pi / duration


def test_gait_phase_feature_column():
    cycles = make_synthetic_cycles(n_subjects=2, seed=0)
    cfg = FeatureConfig("thigh4_phase", n_samples=80)
    data = build_dataset(cycles, cfg)
    assert cfg.names[-1] == "gait_phase" and FEATURE_UNITS["gait_phase"] == "1" and cfg.units[-1] == "1"
    c = cycles[0]
    dt = c.duration_s / 79
    expect = cycle_phase(resample_cycle(c.channels["shank"], 80), dt, *butter_coefficients(1 / dt, cfg))
    np.testing.assert_array_equal(data.cycle(0)[0][:, -1], expect)
    # the phase is a device quantity: the same column in the zero-phase replication
    zp = build_dataset(cycles[:1], FeatureConfig("thigh4_phase", n_samples=80, causal=False))
    np.testing.assert_array_equal(zp.X[:, -1], expect)
    assert np.all((data.X[:, -1] >= 0) & (data.X[:, -1] < 1))


@pytest.mark.parametrize("subject", ["2014001", "2014025", "2015043"])
def test_the_detector_fires_in_every_bundled_cycle_near_its_heel_strike(subject):
    """On the real cycles the phase resets once per stride, within 5 % of the annotated heel strike
    (from 1 sample before it to 9 samples = 4.5 % after it on the 72 cycles)."""
    from forestgen.data.gait import load_cycles

    data = build_dataset(load_cycles([subject]), FeatureConfig("thigh4_phase"))
    for i in range(data.n_cycles):
        ph = data.cycle(i)[0][:, -1]
        zero = np.flatnonzero(ph == 0)
        assert zero.size in (1, 2) and (zero[0] <= 10 or zero[0] >= 189)
