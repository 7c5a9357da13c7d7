"""The feature pipeline: gait cycle → (X, y), as the study does and as a device can.

Per cycle (details and rationale in ``docs/features.md``):

1. resample each 101-point channel linearly to ``n_samples`` points over the cycle; the real sample
   period is ``dt = duration_s / (n_samples - 1)``;
2. low-pass the angles with a Butterworth filter (``cutoff_hz``, ``filter_order``) at
   ``fs = 1 / dt``: causal ``lfilter`` started in steady state at the first sample (the default,
   what the device runs), or zero-phase ``filtfilt`` (``causal=False``, the study's offline path);
3. angular velocities are the time derivative of the filtered angles in **deg/s** (backward
   differences for causal, central differences for zero-phase);
4. the target is ``ankle_torque`` (N·m/kg, plantar-flexion positive), resampled the same way and
   **not** filtered (it is the quantity to reproduce, already low-passed at 10 Hz by the source);
5. anthropometric features (``height`` m, ``mass`` kg, ``leg_length`` m) are constant per cycle;
6. ``gait_phase`` (0 .. 1) is the causal gait phase a device computes from the shank velocity
   (:mod:`forestgen.data.phase`), in a periodic walk and always from the causal filter (it is a
   device quantity, also in zero-phase mode).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy import signal

from ..core.errors import DataError
from .gait import CYCLE_POINTS, GaitCycle
from .phase import cycle_phase

TARGET = "ankle_torque"
MIN_SAMPLES = 10  # per cycle; fewer cannot resolve a gait cycle (the study uses 200)

# feature name -> source channel (angles, deg; velocities, deg/s)
_ANGLE_SOURCES = {"hip": "hip", "knee": "knee", "ankle": "ankle", "thigh": "thigh", "shank": "shank",
                  "foot": "foot", "pelvis": "pelvis_tilt"}
ANGLE_FEATURES: dict[str, str] = {f"{k}_angle": ch for k, ch in _ANGLE_SOURCES.items()}
VELOCITY_FEATURES: dict[str, str] = {f"{k}_velocity": ch for k, ch in _ANGLE_SOURCES.items()}
ANTHROPOMETRIC_FEATURES: dict[str, str] = {"height": "height_m", "mass": "mass_kg", "leg_length": "leg_length_m"}
PHASE_FEATURE, PHASE_CHANNEL = "gait_phase", "shank"  # the causal gait phase, from the shank velocity

FEATURE_UNITS: dict[str, str] = {
    **{name: "deg" for name in ANGLE_FEATURES},
    **{name: "deg/s" for name in VELOCITY_FEATURES},
    "height": "m", "mass": "kg", "leg_length": "m", PHASE_FEATURE: "1",
}

# Sign and zero of each source channel (the bundled data's OpenSim Rajagopal model, datasets/schreiber2019/README.md):
# what a device's sensors must report for the model to see its training inputs.
CHANNEL_CONVENTIONS: dict[str, str] = {
    "hip": "sagittal hip flexion, + flexion, 0 = thigh along the pelvis frame (carries the pelvis tilt)",
    "knee": "knee flexion, + flexion, 0 = straight leg",
    "ankle": "ankle dorsiflexion, + dorsiflexion, 0 = foot at right angles to the shank",
    "thigh": "global sagittal thigh angle from vertical, + knee anterior (walking direction), 0 = vertical",
    "shank": "global sagittal shank angle from vertical, + ankle anterior (walking direction), 0 = vertical",
    "foot": "global heel-to-toe angle from horizontal, + toes up",
    "pelvis_tilt": "pelvis tilt, the model's pelvis_tilt coordinate",
}
TARGET_CONVENTION = "net ankle moment, + plantar flexion (push-off), N*m per kg of body mass"


def feature_convention(name: str) -> str:
    """Sign, zero and unit of a feature as the sensors must give it (velocities: d/dt of that angle)."""
    if name in ANGLE_FEATURES:
        return CHANNEL_CONVENTIONS[ANGLE_FEATURES[name]]
    if name in VELOCITY_FEATURES:
        return "d/dt of the " + CHANNEL_CONVENTIONS[VELOCITY_FEATURES[name]].split(",")[0] + ", deg/s, same sign"
    return {"height": "body height, m", "mass": "body mass, kg", "leg_length": "leg length, m"}.get(name, "as trained")


FEATURE_SETS: dict[str, tuple[str, ...]] = {
    # the study's 4 inputs
    "study4": ("hip_angle", "knee_velocity", "shank_velocity", "hip_velocity"),
    # the study's full 9 inputs
    "study9": ("hip_angle", "knee_angle", "shank_angle", "hip_velocity", "knee_velocity", "shank_velocity",
               "height", "mass", "leg_length"),
    # global thigh angle instead of pelvis-relative hip (no subject pelvis-tilt offset)
    "thigh4": ("thigh_angle", "knee_velocity", "shank_velocity", "thigh_velocity"),
    # the study's 9 with thigh instead of hip
    "thigh9": ("thigh_angle", "knee_angle", "shank_angle", "thigh_velocity", "knee_velocity", "shank_velocity",
               "height", "mass", "leg_length"),
    # segment/joint angles + velocities only (IMU on thigh and shank + knee encoder)
    "thigh_knee_shank": ("thigh_angle", "knee_angle", "shank_angle", "thigh_velocity", "knee_velocity",
                         "shank_velocity"),
    # shank IMU only (angle + rate): the least instrumentation
    "shank2": ("shank_angle", "shank_velocity"),
    # thigh4 and the causal gait phase (time since the detected heel strike / previous stride)
    "thigh4_phase": ("thigh_angle", "knee_velocity", "shank_velocity", "thigh_velocity", PHASE_FEATURE),
}


#: The feature set of the main job, the protocol, the bench and fitbench (docs/protocol.md, "Primary analysis").
DEFAULT_FEATURE_SET = "thigh4"


@dataclass(frozen=True)
class FeatureConfig:
    """How cycles become features (see the module doc); validated on construction."""

    feature_set: str = "study4"
    n_samples: int = 200
    cutoff_hz: float = 6.0
    filter_order: int = 2
    causal: bool = True

    def __post_init__(self) -> None:
        if self.feature_set not in FEATURE_SETS:
            raise DataError(f"unknown feature set {self.feature_set!r}; known: {', '.join(FEATURE_SETS)}")
        if not 1 <= self.filter_order <= 8:
            raise DataError(f"filter_order must be 1..8, got {self.filter_order}")
        if not (np.isfinite(self.cutoff_hz) and self.cutoff_hz > 0):
            raise DataError(f"cutoff_hz must be a positive number of Hz, got {self.cutoff_hz}")
        if self.n_samples < MIN_SAMPLES:
            raise DataError(f"n_samples must be at least {MIN_SAMPLES} per cycle, got {self.n_samples}")

    @property
    def names(self) -> tuple[str, ...]:
        """Feature names, in column order of X."""
        return FEATURE_SETS[self.feature_set]

    @property
    def units(self) -> tuple[str, ...]:
        return tuple(FEATURE_UNITS[n] for n in self.names)


def resample_cycle(x: np.ndarray, n_samples: int) -> np.ndarray:
    """Linear interpolation of a 0..100 % cycle curve to ``n_samples`` evenly spaced points."""
    x = np.asarray(x, dtype=np.float64)
    return np.interp(np.linspace(0.0, 1.0, n_samples), np.linspace(0.0, 1.0, x.shape[0]), x)


def butter_coefficients(fs: float, config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """Low-pass Butterworth ``(b, a)`` of ``config`` at sample rate ``fs`` (Hz)."""
    nyquist = 0.5 * fs
    if not config.cutoff_hz < nyquist:
        raise DataError(f"cutoff {config.cutoff_hz} Hz is not below the Nyquist frequency {nyquist:.3g} Hz "
                        f"(fs = {fs:.3g} Hz); lower cutoff_hz or raise n_samples")
    b, a = signal.butter(config.filter_order, config.cutoff_hz / nyquist, btype="low")
    return b, a


def filter_signal(x: np.ndarray, fs: float, config: FeatureConfig) -> np.ndarray:
    """Low-pass ``x`` sampled at ``fs`` Hz: zero-phase ``filtfilt``, or causal ``lfilter`` when
    ``config.causal`` (initial state = steady state at the first sample, so no start-up transient).

    The zero-phase path pads with the odd reflection of the whole signal (``padlen = len(x) - 1``):
    scipy's default of 3·(order+1) samples leaves start-up transients that distort velocities near
    the cycle ends by up to 50 % (a 1.25 Hz sinusoid over a 0.8 s cycle; 0.2 % with full padding)."""
    b, a = butter_coefficients(fs, config)
    x = np.asarray(x, dtype=np.float64)
    if config.causal:
        y, _ = signal.lfilter(b, a, x, zi=signal.lfilter_zi(b, a) * x[0])
        return y
    return signal.filtfilt(b, a, x, padtype="odd", padlen=x.shape[0] - 1)


def derivative(x: np.ndarray, dt: float, causal: bool) -> np.ndarray:
    """d x / d t per second: backward difference (``causal``; 0 at the first sample, matching the
    steady-state filter start) or second-order central differences (``np.gradient``)."""
    x = np.asarray(x, dtype=np.float64)
    if causal:
        return np.concatenate([[0.0], np.diff(x) / dt])
    return np.gradient(x, dt)


def _sample_period(cycle: GaitCycle, config: FeatureConfig) -> float:
    return cycle.duration_s / (config.n_samples - 1)


def _channel(cycle: GaitCycle, channel: str, feature: str) -> np.ndarray:
    if channel not in cycle.channels:
        raise DataError(f"feature {feature} needs channel {channel!r}, which cycle {cycle.key} lacks")
    x = np.asarray(cycle.channels[channel])
    if x.shape != (CYCLE_POINTS,) or not np.all(np.isfinite(x)):
        raise DataError(f"cycle {cycle.key}, channel {channel}: expected {CYCLE_POINTS} finite values")
    return x


def cycle_features(cycle: GaitCycle, config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """``X`` (n_samples, n_features) float64 and target ``y`` (n_samples,) of one cycle."""
    if not (np.isfinite(cycle.duration_s) and cycle.duration_s > 0):
        raise DataError(f"cycle {cycle.key}: duration_s must be positive, got {cycle.duration_s}")
    dt = _sample_period(cycle, config)
    filtered: dict[str, np.ndarray] = {}

    def angle(channel: str, feature: str) -> np.ndarray:
        if channel not in filtered:
            filtered[channel] = filter_signal(resample_cycle(_channel(cycle, channel, feature), config.n_samples),
                                              1.0 / dt, config)
        return filtered[channel]

    columns = []
    for name in config.names:
        if name in ANGLE_FEATURES:
            columns.append(angle(ANGLE_FEATURES[name], name))
        elif name in VELOCITY_FEATURES:
            columns.append(derivative(angle(VELOCITY_FEATURES[name], name), dt, config.causal))
        elif name == PHASE_FEATURE:
            shank = resample_cycle(_channel(cycle, PHASE_CHANNEL, name), config.n_samples)
            columns.append(cycle_phase(shank, dt, *butter_coefficients(1.0 / dt, config)))
        else:
            value = float(getattr(cycle, ANTHROPOMETRIC_FEATURES[name]))
            if not np.isfinite(value):
                raise DataError(f"feature {name} needs the subject's {ANTHROPOMETRIC_FEATURES[name]}, which cycle "
                                f"{cycle.key} lacks")
            columns.append(np.full(config.n_samples, value))
    y = resample_cycle(_channel(cycle, TARGET, "target"), config.n_samples)
    return np.column_stack(columns), y


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class Dataset:
    """Rows of many cycles. ``cycle_id[r]`` indexes ``cycles``; ``groups[r]`` is the row's subject."""

    X: np.ndarray
    y: np.ndarray
    groups: np.ndarray
    cycle_id: np.ndarray
    cycles: tuple[GaitCycle, ...]
    config: FeatureConfig = field(default_factory=FeatureConfig)

    @property
    def n_cycles(self) -> int:
        return len(self.cycles)

    @property
    def subjects(self) -> list[str]:
        """Distinct subjects, in order of first appearance."""
        return list(dict.fromkeys(c.subject for c in self.cycles))

    def subset(self, mask_or_cycle_ids: np.ndarray | Sequence[int]) -> "Dataset":
        """Rows selected by a boolean row mask, or all rows of the given cycle ids.

        Kept cycles are renumbered ``0..k-1`` in their original order."""
        sel = np.asarray(mask_or_cycle_ids)
        if sel.dtype == bool:
            if sel.shape != self.y.shape:
                raise DataError(f"row mask has shape {sel.shape}, expected {self.y.shape}")
            rows = sel
        else:
            ids = sel.astype(np.int64).reshape(-1)
            if np.any((ids < 0) | (ids >= self.n_cycles)):
                raise DataError(f"cycle ids must be in 0..{self.n_cycles - 1}")
            rows = np.isin(self.cycle_id, ids)
        kept = np.unique(self.cycle_id[rows])
        remap = np.full(self.n_cycles, -1, dtype=np.int64)
        remap[kept] = np.arange(kept.shape[0])
        return Dataset(_readonly(self.X[rows]), _readonly(self.y[rows]), _readonly(self.groups[rows]),
                       _readonly(remap[self.cycle_id[rows]]), tuple(self.cycles[i] for i in kept), self.config)

    def for_subject(self, subject: str) -> "Dataset":
        """All rows of one subject."""
        if subject not in self.subjects:
            raise DataError(f"subject {subject} is not in this dataset; it has {', '.join(self.subjects)}")
        return self.subset(self.groups == subject)

    def cycle(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """``(X, y)`` of cycle ``i``."""
        if not 0 <= i < self.n_cycles:
            raise DataError(f"cycle index {i} is outside 0..{self.n_cycles - 1}")
        rows = self.cycle_id == i
        return self.X[rows], self.y[rows]


def build_dataset(cycles: Sequence[GaitCycle], config: FeatureConfig | None = None) -> Dataset:
    """Features of every cycle, stacked; ``cycle_id`` follows the order of ``cycles``.

    Only the channels the feature set uses (and the target) are required and checked."""
    config = config or FeatureConfig()
    if len(cycles) == 0:
        raise DataError("no gait cycles to build a dataset from")
    Xs, ys = [], []
    for c in cycles:
        X, y = cycle_features(c, config)
        Xs.append(X)
        ys.append(y)
    n = config.n_samples
    return Dataset(
        X=_readonly(np.vstack(Xs)), y=_readonly(np.concatenate(ys)),
        groups=_readonly(np.repeat(np.array([c.subject for c in cycles], dtype=str), n)),
        cycle_id=_readonly(np.repeat(np.arange(len(cycles), dtype=np.int64), n)),
        cycles=tuple(cycles), config=config,
    )
