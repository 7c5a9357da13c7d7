"""Normative ankle torque: the sample-by-sample median of able-bodied cycles at a similar speed."""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.errors import DataError
from .features import TARGET, resample_cycle
from .gait import GaitCycle

#: Stride time (s) below which a cycle is in the 'fast' band (bundled data: comfortable-speed strides
#: 0.93–1.50 s, median 1.10; fast 0.75–1.08 s, median 0.92).
FAST_STRIDE_S = 1.0


def speed_band(stride_time_s: float, fast_below_s: float = FAST_STRIDE_S) -> str:
    """The speed band of a gait cycle from its stride time (what the device measures): 'fast' or 'comfortable'."""
    if not stride_time_s > 0:
        raise DataError(f"stride time must be positive, got {stride_time_s!r}")
    return "fast" if stride_time_s < fast_below_s else "comfortable"


@dataclass(frozen=True, eq=False)
class NormativeTarget:
    """Median torque curve (N·m/kg, plantar-flexion positive) over ``n_cycles`` cycles whose speed
    was within ±``window_used`` m/s of the requested speed."""

    torque: np.ndarray
    n_cycles: int
    window_used: float
    stride_s: float = float("nan")  # median stride time of the cycles (band_normative)


def _check_inputs(reference: Sequence[GaitCycle], speed_m_s: float, window_m_s: float, n_samples: int) -> None:
    if not (np.isfinite(speed_m_s) and speed_m_s > 0):
        raise DataError(f"speed_m_s must be a positive number, got {speed_m_s}")
    if not (np.isfinite(window_m_s) and window_m_s > 0):
        raise DataError(f"window_m_s must be a positive number, got {window_m_s}")
    if n_samples < 2:
        raise DataError(f"n_samples must be at least 2, got {n_samples}")
    if len(reference) == 0:
        raise DataError("the reference set of able-bodied cycles is empty (after exclusions)")
    bad = [c.key for c in reference if not np.isfinite(c.speed_m_s) or TARGET not in c.channels
           or not np.all(np.isfinite(c.channels[TARGET]))]
    if bad:
        raise DataError(f"reference cycle(s) without a finite speed and {TARGET}: {', '.join(bad)}")


def _widened_window(nearest: float, window: float) -> float:
    """``window`` doubled as often as needed to reach the nearest speed difference."""
    while nearest > window:
        window *= 2.0
    return window


def window_for(reference: Sequence[GaitCycle], speed_m_s: float, window_m_s: float = 0.1) -> tuple[float, int]:
    """The window ``normative_torque`` uses for ``speed_m_s`` (``window_m_s`` or widened) and how many
    ``reference`` cycles fall in it."""
    speeds = np.array([c.speed_m_s for c in reference])
    window = _widened_window(float(np.min(np.abs(speeds - speed_m_s))), float(window_m_s))
    return window, int(np.count_nonzero(np.abs(speeds - speed_m_s) <= window))


def normative_torque(
    reference: Sequence[GaitCycle],
    speed_m_s: float,
    window_m_s: float = 0.1,
    n_samples: int = 200,
    exclude_subjects: Sequence[str] = (),
) -> NormativeTarget:
    """Median ankle torque of the ``reference`` cycles within ±``window_m_s`` of ``speed_m_s``.

    Cycles of ``exclude_subjects`` are left out (e.g. the user being evaluated). If no cycle is in
    the window, the window is doubled until some are, with a warning."""
    chosen, window = normative_cycles(reference, speed_m_s, window_m_s, n_samples, exclude_subjects)
    if window != window_m_s:
        warnings.warn(f"no reference cycle within ±{window_m_s} m/s of {speed_m_s} m/s; "
                      f"window widened to ±{window:g} m/s ({len(chosen)} cycles)", stacklevel=2)
    curves = np.stack([resample_cycle(c.channels[TARGET], n_samples) for c in chosen])
    torque = np.median(curves, axis=0)
    torque.flags.writeable = False
    return NormativeTarget(torque=torque, n_cycles=len(chosen), window_used=window)


def normative_cycles(
    reference: Sequence[GaitCycle],
    speed_m_s: float,
    window_m_s: float = 0.1,
    n_samples: int = 200,
    exclude_subjects: Sequence[str] = (),
) -> tuple[list[GaitCycle], float]:
    """The ``reference`` cycles :func:`normative_torque` takes the median of, and its window (m/s)."""
    excluded = set([exclude_subjects] if isinstance(exclude_subjects, str) else exclude_subjects)
    cycles = [c for c in reference if c.subject not in excluded]
    _check_inputs(cycles, speed_m_s, window_m_s, n_samples)
    window, _ = window_for(cycles, speed_m_s, window_m_s)
    return [c for c in cycles if abs(c.speed_m_s - speed_m_s) <= window], window


def band_normative(
    reference: Sequence[GaitCycle],
    band: str,
    n_samples: int = 200,
    exclude_subjects: Sequence[str] = (),
) -> NormativeTarget:
    """Median ankle torque of the ``reference`` cycles of one speed band (:func:`speed_band` of their
    stride time: 'comfortable' or 'fast'), ``exclude_subjects`` left out: the target the device
    personalises towards (exported into flash, docs/personalise.md). ``window_used`` is 0."""

    excluded = set([exclude_subjects] if isinstance(exclude_subjects, str) else exclude_subjects)
    cycles = [c for c in reference if c.subject not in excluded and speed_band(c.duration_s) == band]
    if band not in ("comfortable", "fast"):
        raise DataError(f"band must be 'comfortable' or 'fast', got {band!r}")
    _check_inputs(cycles, 1.0, 1.0, n_samples)
    torque = np.median(np.stack([resample_cycle(c.channels[TARGET], n_samples) for c in cycles]), axis=0)
    torque.flags.writeable = False
    return NormativeTarget(torque=torque, n_cycles=len(cycles), window_used=0.0,
                           stride_s=float(np.median([c.duration_s for c in cycles])))


def shift_cycle(curve: np.ndarray, phase: float) -> np.ndarray:
    """A heel-strike-to-heel-strike curve (both ends included) read ``phase`` of a cycle later,
    circularly: ``out[j] = curve(j/(n−1) + phase mod 1)``, linear between samples."""
    x = np.asarray(curve, dtype=np.float64)
    grid = np.linspace(0.0, 1.0, x.shape[0])
    return np.interp(np.mod(grid + float(phase), 1.0), grid, x)
