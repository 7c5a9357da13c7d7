"""Gait phase: the true phase of a cycle and the causal estimate a device can compute.

* :func:`oracle_phase`: 0 at the annotated heel strike, 1 at the next (the cycle's own timing: no
  device knows it while walking).
* The **causal gait phase** is the time since the heel-strike detector last fired over the previous
  stride time, saturated at 1. The detector (:func:`detector_fires`) runs on the filtered shank
  velocity: armed above ``HS_ARM_DEG_S`` (swing), it fires at the first sample at or below
  ``HS_FIRE_DEG_S`` (terminal swing, ≈ 10 ms after heel strike) and disarms. :func:`phase_counts`
  turns the firings into the elapsed and stride sample counts (a firing sooner than ``MIN_STRIDE_S``
  after the last accepted one is ignored; a stride longer than ``MAX_STRIDE_S``, a pause, resets the
  count but keeps the previous stride; before the second firing the stride is ``NOMINAL_STRIDE_S``).
  The same integer rule runs on the device (``forestgen.device.features``, ``fg_features.c``).
* :func:`cycle_phase` is that estimate on one recorded cycle, for training: the bundled cycles do
  not record the stride before them, so the cycle is repeated (a periodic walk, the previous stride
  equals this one) and the detector run causally over the repetitions; the last one is returned.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

HS_ARM_DEG_S = 150.0  # the detector arms above this shank velocity (swing) ...
HS_FIRE_DEG_S = 0.0  # ... and fires when it falls to <= this (terminal swing)
MIN_STRIDE_S, MAX_STRIDE_S = 0.6, 2.0  # accepted stride times
NOMINAL_STRIDE_S = 1.1  # the stride assumed before two heel strikes were seen (the bundled median)
PERIODS = 4  # repetitions of a cycle in cycle_phase: the last has two accepted strides before it


def oracle_phase(n_samples: int) -> np.ndarray:
    """0 .. 1 over a heel-strike-to-heel-strike cycle of ``n_samples`` samples (both ends included)."""
    return np.linspace(0.0, 1.0, int(n_samples))


def detector_fires(velocity: np.ndarray, arm: float, fire: float) -> np.ndarray:
    """Per sample: whether the heel-strike detector fires (armed by ``velocity > arm``, fires at the
    first later sample with ``velocity <= fire`` and disarms). Exact on integer arrays."""
    out = np.zeros(len(velocity), dtype=bool)
    armed = False
    for k, v in enumerate(velocity):
        if not armed:
            armed = bool(v > arm)
        elif v <= fire:
            armed = False
            out[k] = True
    return out


def stride_ticks(fs_hz: float) -> tuple[int, int, int]:
    """``(min, max, nominal)`` stride in samples at ``fs_hz`` (rounded half up)."""
    return tuple(int(np.floor(s * fs_hz + 0.5)) for s in (MIN_STRIDE_S, MAX_STRIDE_S, NOMINAL_STRIDE_S))  # type: ignore[return-value]


def phase_counts(fires: np.ndarray, min_ticks: int, max_ticks: int, nominal_ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """``(elapsed, stride)`` sample counts after each sample (see the module doc): starts with
    ``elapsed = max_ticks + 1`` (no heel strike yet: phase 1) and ``stride = nominal_ticks``."""
    n = len(fires)
    elapsed_out = np.empty(n, dtype=np.int64)
    stride_out = np.empty(n, dtype=np.int64)
    elapsed, stride = max_ticks + 1, nominal_ticks
    for k in range(n):
        elapsed = min(elapsed + 1, max_ticks + 1)  # samples since the last accepted firing, this one included
        if fires[k] and elapsed >= min_ticks:
            if elapsed <= max_ticks:
                stride = elapsed
            elapsed = 0
        elapsed_out[k], stride_out[k] = elapsed, stride
    return elapsed_out, stride_out


def causal_phase(shank_velocity_deg_s: np.ndarray, fs_hz: float) -> np.ndarray:
    """The causal gait phase (0 .. 1) of a shank-velocity stream sampled at ``fs_hz``."""
    fires = detector_fires(np.asarray(shank_velocity_deg_s, dtype=np.float64), HS_ARM_DEG_S, HS_FIRE_DEG_S)
    elapsed, stride = phase_counts(fires, *stride_ticks(fs_hz))
    return np.minimum(elapsed / stride, 1.0)


def cycle_phase(shank_deg: np.ndarray, dt_s: float, b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The causal gait phase on one cycle (``shank_deg``: the shank angle, heel strike to heel strike,
    both ends included, sample period ``dt_s``) in a periodic walk: the cycle repeated ``PERIODS``
    times, low-passed causally with ``(b, a)`` from the steady state of the first sample, backward
    differences; the phase of the last repetition."""
    x = np.asarray(shank_deg, dtype=np.float64)
    period = x[:-1]
    walk = np.concatenate([np.tile(period, PERIODS), x[:1]])
    filt, _ = signal.lfilter(b, a, walk, zi=signal.lfilter_zi(b, a) * walk[0])
    velocity = np.concatenate([[0.0], np.diff(filt) / dt_s])
    return causal_phase(velocity, 1.0 / dt_s)[-x.shape[0]:]


__all__ = ["HS_ARM_DEG_S", "HS_FIRE_DEG_S", "MIN_STRIDE_S", "MAX_STRIDE_S", "NOMINAL_STRIDE_S", "oracle_phase",
           "detector_fires", "stride_ticks", "phase_counts", "causal_phase", "cycle_phase"]
