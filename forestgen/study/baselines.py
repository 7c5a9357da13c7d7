"""The controllers a prosthesis team would use instead of a learned model, scored like the forest.

Every baseline predicts the ankle torque (N·m/kg, plantar flexion positive) of a test cycle from
what it was fitted on (docs/protocol.md, "Primary analysis"):

* **oracle template**: the normative median torque of the training subjects' cycles at the cycle's
  measured speed (:func:`forestgen.data.normative.normative_torque`), read at the true phase: an upper
  bound (no device knows the speed or the heel strike's time exactly);
* **causal template**: the same cycles' median on the device's phase axis (each curve read from its
  own detected heel strike, :func:`on_causal_axis`), read at the test cycle's causal gait phase;
* **band template** (the table a device stores): the median of the training cycles of the test
  cycle's speed band (from its stride time) on the causal axis, read at the causal phase;
* **individual template**: the subject's other cycle at the same speed on its causal phase axis,
  read at the test cycle's causal phase (``individual oracle``: both at the true phase);
* **impedance law** (:class:`PhaseImpedance`): 4 states by causal gait phase, in each a spring and a
  damper ``τ = k·(θ − θ₀) + b·θ̇`` on the ankle angle and velocity, boundaries and coefficients fitted
  on the training subjects' rows. Scored open loop on the recorded kinematics, like every model here.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.errors import DataError
from ..data.features import PHASE_CHANNEL, FeatureConfig, butter_coefficients, derivative, filter_signal, resample_cycle
from ..data.gait import GaitCycle
from ..data.normative import normative_cycles, speed_band
from ..data.phase import cycle_phase, oracle_phase

#: Baseline names, in report order.
BASELINES = ("oracle template", "causal template", "band template", "individual template", "individual oracle",
             "impedance law")


@dataclass(frozen=True, eq=False)
class Stride:
    """What the baselines and the scores need of one cycle, resampled to ``n`` samples."""

    cycle: GaitCycle
    torque: np.ndarray  # N·m/kg, plantar flexion positive
    ankle: np.ndarray  # deg, dorsiflexion positive, as recorded (the positive work is computed on it)
    ankle_causal: np.ndarray  # deg, causal low-pass (what the impedance law sees)
    ankle_velocity: np.ndarray  # deg/s, backward differences of ankle_causal
    phase: np.ndarray  # causal gait phase, 0 .. 1
    dt_s: float

    @property
    def n(self) -> int:
        return int(self.torque.shape[0])


def make_stride(cycle: GaitCycle, config: FeatureConfig) -> Stride:
    """The :class:`Stride` of ``cycle`` with the causal filter of ``config`` (its n_samples, cutoff, order)."""
    lacking = [ch for ch in ("ankle", PHASE_CHANNEL, "ankle_torque") if ch not in cycle.channels]
    if lacking:
        raise DataError(f"the baselines need the ankle and {PHASE_CHANNEL} angles and the ankle torque; cycle {cycle.key} "
                        f"lacks {', '.join(lacking)} (run the protocol with baselines off)")
    cfg = FeatureConfig(config.feature_set, config.n_samples, config.cutoff_hz, config.filter_order, causal=True)
    n = cfg.n_samples
    dt = cycle.duration_s / (n - 1)
    ankle = resample_cycle(cycle.channels["ankle"], n)
    ankle_f = filter_signal(ankle, 1.0 / dt, cfg)
    phase = cycle_phase(resample_cycle(cycle.channels[PHASE_CHANNEL], n), dt, *butter_coefficients(1.0 / dt, cfg))
    return Stride(cycle, resample_cycle(cycle.channels["ankle_torque"], n), ankle, ankle_f,
                  derivative(ankle_f, dt, causal=True), phase, dt)


def on_causal_axis(torque: np.ndarray, phase: np.ndarray, n: int) -> np.ndarray:
    """``torque`` (one cycle) as a curve over the causal phase: ``n`` samples at phase 0 .. 1
    (circular interpolation: the cycle repeats)."""
    order = np.argsort(phase, kind="stable")
    return np.interp(oracle_phase(n), phase[order], torque[order], period=1.0)


def read_at(template: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """A template over phase 0 .. 1 (``len(template)`` samples) read at ``phase`` (clamped to 0 .. 1)."""
    return np.interp(np.clip(phase, 0.0, 1.0), oracle_phase(template.shape[0]), template)


def _causal_median(strides: Sequence[Stride], n: int) -> np.ndarray:
    return np.median(np.stack([on_causal_axis(s.torque, s.phase, n) for s in strides]), axis=0)


@dataclass(frozen=True)
class PhaseImpedance:
    """A 4-state phase-based impedance law: ``bounds`` (3 causal-phase boundaries), per state
    ``stiffness`` k (N·m/kg/deg), ``damping`` b (N·m/kg/(deg/s)) and ``equilibrium`` θ₀ (deg)."""

    bounds: tuple[float, float, float]
    stiffness: tuple[float, ...]
    damping: tuple[float, ...]
    equilibrium: tuple[float, ...]

    @classmethod
    def fit(cls, strides: Sequence[Stride], grid: float = 0.05, ridge: float = 1e-9) -> "PhaseImpedance":
        """Least squares per state; the boundaries on a ``grid`` of the phase minimise the total squared
        error (every state at least one grid step wide)."""
        if not strides:
            raise DataError("the impedance law needs training strides")
        z = np.concatenate([np.column_stack([s.ankle_causal, s.ankle_velocity, np.ones(s.n)]) for s in strides])
        y = np.concatenate([s.torque for s in strides])
        ph = np.concatenate([s.phase for s in strides])
        n_bins = int(round(1.0 / grid))
        bins = np.minimum((ph * n_bins).astype(np.int64), n_bins - 1)
        A = np.zeros((n_bins, 3, 3))
        r = np.zeros((n_bins, 3))
        ss = np.zeros(n_bins)
        np.add.at(A, bins, z[:, :, None] * z[:, None, :])
        np.add.at(r, bins, z * y[:, None])
        np.add.at(ss, bins, y * y)
        cA, cr, cs = (np.concatenate([np.zeros((1, *a.shape[1:])), np.cumsum(a, axis=0)]) for a in (A, r, ss))

        def solve(i: int, j: int) -> tuple[float, np.ndarray]:
            Aij, rij = cA[j] - cA[i], cr[j] - cr[i]
            coef = np.linalg.lstsq(Aij + ridge * np.diag(np.diag(Aij)), rij, rcond=None)[0]  # a relative ridge per input
            return float(cs[j] - cs[i] - 2 * coef @ rij + coef @ Aij @ coef), coef

        sse = {(i, j): solve(i, j)[0] for i in range(n_bins) for j in range(i + 1, n_bins + 1)}
        best = min(itertools.combinations(range(1, n_bins), 3),
                   key=lambda b: sse[0, b[0]] + sse[b[0], b[1]] + sse[b[1], b[2]] + sse[b[2], n_bins])
        edges = (0, *best, n_bins)
        coefs = [solve(edges[s], edges[s + 1])[1] for s in range(4)]
        k = tuple(float(c[0]) for c in coefs)
        return cls(tuple(b / n_bins for b in best), k, tuple(float(c[1]) for c in coefs),
                   tuple(float(-c[2] / c[0]) if c[0] != 0 else float("nan") for c in coefs))

    def state(self, phase: np.ndarray) -> np.ndarray:
        """The state (0..3) at each causal phase."""
        return np.searchsorted(np.asarray(self.bounds), np.asarray(phase), side="right")

    def predict(self, stride: Stride) -> np.ndarray:
        s = self.state(stride.phase)
        k, b, t0 = (np.asarray(v)[s] for v in (self.stiffness, self.damping, self.equilibrium))
        return k * (stride.ankle_causal - t0) + b * stride.ankle_velocity


def _other_same_speed(stride: Stride, own: Sequence[Stride]) -> Stride | None:
    c = stride.cycle
    return next((o for o in own if o.cycle.condition == c.condition and o.cycle.side != c.side), None)


def baseline_predictions(test: Sequence[Stride], train: Sequence[Stride], window_m_s: float = 0.1) -> dict[str, list]:
    """Per baseline, the prediction for each of ``test`` (one subject's strides) from ``train`` (the
    training subjects' strides); None where a baseline has nothing to go on (no other stride)."""
    law = PhaseImpedance.fit(train)
    by_cycle = {id(s.cycle): s for s in train}
    ref = [s.cycle for s in train]
    out: dict[str, list] = {name: [] for name in BASELINES}
    for s in test:
        with warnings.catch_warnings():  # a widened window is part of the method (docs/protocol.md)
            warnings.simplefilter("ignore", UserWarning)
            chosen, _ = normative_cycles(ref, s.cycle.speed_m_s, window_m_s, s.n)
        near = [by_cycle[id(c)] for c in chosen]
        out["oracle template"].append(np.median(np.stack([t.torque for t in near]), axis=0))
        out["causal template"].append(read_at(_causal_median(near, s.n), s.phase))
        band = speed_band(s.cycle.duration_s)
        out["band template"].append(read_at(_causal_median([t for t in train if speed_band(t.cycle.duration_s) == band]
                                                           or train, s.n), s.phase))
        other = _other_same_speed(s, test)
        out["individual template"].append(None if other is None else
                                          read_at(on_causal_axis(other.torque, other.phase, s.n), s.phase))
        out["individual oracle"].append(None if other is None else other.torque.copy())
        out["impedance law"].append(law.predict(s))
    return out


__all__ = ["BASELINES", "Stride", "make_stride", "on_causal_axis", "read_at", "PhaseImpedance", "baseline_predictions"]
