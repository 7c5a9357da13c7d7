"""The baselines of the side-by-side table (forestgen.study.baselines) on known answers and synthetic cycles."""

import warnings

import numpy as np
import pytest

from forestgen.data.features import FeatureConfig
from forestgen.data.normative import normative_torque
from forestgen.data.synthetic import make_synthetic_cycles
from forestgen.study.baselines import (
    BASELINES,
    PhaseImpedance,
    Stride,
    baseline_predictions,
    make_stride,
    on_causal_axis,
    read_at,
)


@pytest.fixture(scope="module")
def strides():
    cfg = FeatureConfig("thigh4", n_samples=80)
    return [make_stride(c, cfg) for c in make_synthetic_cycles(n_subjects=4, seed=5)]


def _stride(phase, ankle, velocity, torque):
    n = phase.size
    return Stride(make_synthetic_cycles(1)[0], torque, ankle, ankle, velocity, phase, 1.0 / (n - 1))


def test_impedance_law_recovers_a_known_4_state_law():
    rng = np.random.default_rng(0)
    truth = PhaseImpedance((0.2, 0.45, 0.65), (0.02, 0.05, 0.01, 0.0), (0.002, 0.004, -0.001, 0.001), (-5.0, 3.0, -20.0, 0.0))
    data = []
    for _ in range(6):
        n = 200
        phase = np.mod(np.linspace(0, 1, n) + rng.uniform(0, 0.1), 1.0)
        ankle = 10 * np.sin(2 * np.pi * phase) + rng.normal(0, 2, n)
        vel = rng.normal(0, 100, n)
        s = _stride(phase, ankle, vel, np.zeros(n))
        data.append(_stride(phase, ankle, vel, truth.predict(s)))
    law = PhaseImpedance.fit(data)
    assert law.bounds == pytest.approx(truth.bounds)
    # the last state's stiffness is 0: its equilibrium is undefined, the others come back
    np.testing.assert_allclose(law.stiffness, truth.stiffness, atol=1e-6)
    np.testing.assert_allclose(law.damping, truth.damping, atol=1e-7)
    np.testing.assert_allclose(law.equilibrium[:3], truth.equilibrium[:3], atol=1e-4)
    for s in data:
        np.testing.assert_allclose(law.predict(s), s.torque, atol=1e-6)
    assert law.state(np.array([0.0, 0.2, 0.44, 0.45, 0.99])).tolist() == [0, 1, 1, 2, 3]


def test_causal_axis_round_trip_and_read_at(strides):
    s = strides[0]
    curve = on_causal_axis(s.torque, s.phase, s.n)
    # the phases fall on the template's grid; the first and the last sample are the same heel strike
    # (one phase, two recorded torques), so the round trip is exact in between
    np.testing.assert_allclose(read_at(curve, s.phase)[1:-1], s.torque[1:-1], atol=1e-9)
    ramp = np.linspace(0, 1, 11)
    assert read_at(ramp, np.array([-0.5, 0.25, 2.0])).tolist() == [0.0, 0.25, 1.0]  # clamped


def test_baselines_on_synthetic_cycles(strides):
    test = [s for s in strides if s.cycle.subject == "S00"]
    train = [s for s in strides if s.cycle.subject != "S00"]
    preds = baseline_predictions(test, train)
    assert list(preds) == list(BASELINES) and all(len(v) == len(test) for v in preds.values())
    for s, p in zip(test, preds["oracle template"]):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            ref = normative_torque([t.cycle for t in train], s.cycle.speed_m_s, n_samples=s.n).torque
        np.testing.assert_allclose(p, ref)
    for s, p in zip(test, preds["individual oracle"]):  # the other leg at the same speed, as recorded
        other = next(o for o in test if o.cycle.condition == s.cycle.condition and o.cycle.side != s.cycle.side)
        np.testing.assert_array_equal(p, other.torque)
    # the causal templates read each curve from its own detection: on the subject's own curve alone,
    # reading at the phase gives the curve back
    own = preds["individual template"]
    assert all(p is not None and p.shape == (s.n,) for s, p in zip(test, own))
    alone = baseline_predictions(test[:1], train)
    assert alone["individual template"] == [None] and alone["individual oracle"] == [None]
