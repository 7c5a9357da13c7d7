"""Normative ankle torque: speed-window median of able-bodied cycles."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from forestgen.core.errors import DataError
from forestgen.data.gait import GaitCycle, load_cycles
from forestgen.data.normative import normative_torque
from forestgen.data.synthetic import make_synthetic_cycles

from helpers import lerp_by_hand


def _at_speed(cycle: GaitCycle, speed: float, subject: str | None = None) -> GaitCycle:
    return GaitCycle(**{**cycle.__dict__, "speed_m_s": speed, "subject": subject or cycle.subject})


@pytest.fixture(scope="module")
def reference():
    return load_cycles()


def test_median_of_cycles_within_the_window(reference):
    speed = 1.2
    chosen = [c for c in reference if abs(c.speed_m_s - speed) <= 0.1]
    assert len(chosen) >= 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        target = normative_torque(reference, speed)
    expected = np.median([lerp_by_hand(c.channels["ankle_torque"], 200) for c in chosen], axis=0)
    np.testing.assert_allclose(target.torque, expected, rtol=0, atol=1e-12)
    assert target.n_cycles == len(chosen) and target.window_used == 0.1
    assert target.torque.shape == (200,) and not target.torque.flags.writeable
    assert 1.2 < target.torque.max() < 1.8 and 80 < np.argmax(target.torque) < 110  # PF positive, ~45-55 %


def test_median_is_sample_by_sample():
    base = make_synthetic_cycles(n_subjects=1, conditions=("C4",), sides=("r",))[0]
    curves = [np.full(101, v) for v in (1.0, 5.0, 2.0)]
    ref = [GaitCycle(**{**base.__dict__, "speed_m_s": 1.0, "channels": {**base.channels, "ankle_torque": c}})
           for c in curves]
    ref[0] = GaitCycle(**{**ref[0].__dict__, "channels": {**base.channels, "ankle_torque": np.linspace(0, 9, 101)}})
    target = normative_torque(ref, 1.0, n_samples=101)
    np.testing.assert_allclose(target.torque, np.median(np.stack([np.linspace(0, 9, 101)] + curves[1:]), axis=0))


def test_window_widens_with_a_warning():
    base = make_synthetic_cycles(n_subjects=1, conditions=("C4",), sides=("r",))[0]
    ref = [_at_speed(base, 1.0), _at_speed(base, 1.35), _at_speed(base, 1.38)]
    with pytest.warns(UserWarning, match=r"no reference cycle within ±0.1 m/s of 1.7 m/s; window widened to ±0.4"):
        target = normative_torque(ref, 1.7)
    assert target.window_used == pytest.approx(0.4) and target.n_cycles == 2


def test_exclude_subjects(reference):
    subject = "2014001"
    mine = [c for c in reference if c.subject == subject]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        all_in = normative_torque(reference, mine[2].speed_m_s, window_m_s=0.02)
        without = normative_torque(reference, mine[2].speed_m_s, window_m_s=0.02, exclude_subjects=[subject])
    assert without.n_cycles < all_in.n_cycles or without.window_used > all_in.window_used


def test_errors(reference):
    with pytest.raises(DataError, match="reference set of able-bodied cycles is empty"):
        normative_torque([], 1.2)
    with pytest.raises(DataError, match="is empty"):
        normative_torque(reference[:4], 1.2, exclude_subjects=reference[0].subject)
    with pytest.raises(DataError, match="speed_m_s must be a positive number"):
        normative_torque(reference, float("nan"))
    with pytest.raises(DataError, match="window_m_s must be a positive number"):
        normative_torque(reference, 1.2, window_m_s=0.0)
    with pytest.raises(DataError, match="n_samples must be at least 2"):
        normative_torque(reference, 1.2, n_samples=1)
    bad = GaitCycle(**{**reference[0].__dict__, "channels": {k: v for k, v in reference[0].channels.items()
                                                            if k != "ankle_torque"}})
    with pytest.raises(DataError, match=f"without a finite speed and ankle_torque: {bad.key}"):
        normative_torque([bad], 1.2)
