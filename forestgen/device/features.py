"""The device's causal feature pipeline in fixed point: the exact Python reference of the C in
``templates/c/fg_features.{h,c}.j2`` (rendered per model). Formats (docs/target.md):

* raw sensor angles: int16 **Q9.6 deg** (±512 deg, 1/64 deg), one channel per distinct angle source
  of the model's features (e.g. hip, knee, shank for 'study4'), sampled at ``fs_hz`` (integer Hz);
* 2nd-order Butterworth low-pass (``cutoff_hz``), direct form I per channel: coefficients
  ``a1, a2`` in Q28 (int32), the numerator ``g·[1, 2, 1]`` as one gain ``G`` in Q43 (int64) chosen
  so that the DC gain is exactly 1; state ``y`` in **Q10.21 deg** (int32), accumulator int64 (Q49),
  ``y = floor((acc + 2^27) / 2^28)`` (round half up); bounds on acc and y are proven here;
* started in steady state at the first sample (velocities 0 there), like ``lfilter`` with zi;
* angle feature = ``sat16(round_half_up(y / 2^(21 - f)))``; velocity feature (deg/s) =
  ``sat16(round_half_up((y - y_prev) · fs / 2^(21 - f)))``, ``f`` = the model's input frac bits;
  sat16 clamps to [-32768, 32767]: out-of-range values saturate, nothing overflows;
* ``gait_phase`` (docs/features.md, :mod:`forestgen.data.phase`): the heel-strike detector on the
  shank channel's velocity ``v = (y - y_prev) · fs`` (Q21 deg/s, int64): armed when ``v > 150·2^21``,
  fires at the first tick with ``v <= 0``; ``elapsed`` (ticks since the last accepted firing, this one
  included, saturated at ``max + 1``) and ``stride`` (uint32) follow :func:`forestgen.data.phase.phase_counts`
  with the stride bounds in ticks at ``fs``; the feature is
  ``sat16(min(floor((elapsed · 2^f + floor(stride / 2)) / stride), 2^f))``, 1.0 before a heel strike.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from scipy import signal

from ..core.errors import DataError
from ..data.features import ANGLE_FEATURES, PHASE_CHANNEL, PHASE_FEATURE, VELOCITY_FEATURES
from ..data.phase import HS_ARM_DEG_S, HS_FIRE_DEG_S, causal_phase, detector_fires, phase_counts, stride_ticks

SENSOR_FRAC_BITS = 6  # raw angles: Q9.6 deg in int16
STATE_FRAC_BITS = 21  # filter state: Q10.21 deg in int32
COEF_FRAC_BITS = 28  # a1, a2 in Q28 (|a| < 4)
GAIN_FRAC_BITS = COEF_FRAC_BITS + STATE_FRAC_BITS - SENSOR_FRAC_BITS  # G in Q43
ACC_LIMIT = 2**62  # |acc| must stay below this (int64 with the biased shift of the C)
INT16_MIN, INT16_MAX = -32768, 32767
MAX_FS_HZ = 65535


def _kind_channel(name: str) -> tuple[str, str]:
    if name in ANGLE_FEATURES:
        return "angle", ANGLE_FEATURES[name]
    if name in VELOCITY_FEATURES:
        return "velocity", VELOCITY_FEATURES[name]
    if name == PHASE_FEATURE:
        return "phase", PHASE_CHANNEL
    raise DataError(f"feature {name!r} is not an angle, an angular velocity or the gait phase; the device pipeline "
                    f"computes only <segment>_angle, <segment>_velocity and {PHASE_FEATURE} features")


@dataclass(frozen=True)
class FilterCoefficients:
    """Integer coefficients of the fixed-point Butterworth section (see the module doc)."""

    a1: int  # Q28, the float a1 (negative for a low-pass)
    a2: int  # Q28
    gain: int  # Q43, numerator g·[1, 2, 1] with 4·G = (2^28 + a1 + a2)·2^15 exactly
    float_b: tuple[float, float, float]
    float_a: tuple[float, float, float]


def filter_coefficients(fs_hz: int, cutoff_hz: float) -> FilterCoefficients:
    """Quantize the 2nd-order Butterworth low-pass and prove the int64/int32 bounds, or raise DataError."""
    if not 0 < cutoff_hz < fs_hz / 2:
        raise DataError(f"cutoff {cutoff_hz} Hz must be between 0 and fs/2 = {fs_hz / 2} Hz")
    b, a = signal.butter(2, cutoff_hz / (fs_hz / 2), btype="low")
    a1, a2 = (int(round(v * 2**COEF_FRAC_BITS)) for v in a[1:])
    gain = (2**COEF_FRAC_BITS + a1 + a2) << (GAIN_FRAC_BITS - COEF_FRAC_BITS - 2)
    if gain <= 0:
        raise DataError(f"cutoff {cutoff_hz} Hz is too low for fs = {fs_hz} Hz in Q{COEF_FRAC_BITS} coefficients")
    coefs = FilterCoefficients(a1, a2, gain, tuple(map(float, b)), tuple(map(float, a)))
    _check_bounds(coefs)
    return coefs


def _check_bounds(c: FilterCoefficients) -> None:
    """|y| < 2^31 for any int16 input (L1 norm of the quantized impulse response) and |acc| < 2^62."""
    n = 200_000
    imp = np.zeros(n)
    imp[0] = 1.0
    h = signal.lfilter([c.gain / 2.0**GAIN_FRAC_BITS * k for k in (1, 2, 1)],
                       [1.0, c.a1 / 2.0**COEF_FRAC_BITS, c.a2 / 2.0**COEF_FRAC_BITS], imp)
    rec = signal.lfilter([1.0], [1.0, c.a1 / 2.0**COEF_FRAC_BITS, c.a2 / 2.0**COEF_FRAC_BITS], imp)
    if abs(h[-1]) > 1e-12:
        raise DataError("the quantized filter is not stable enough (impulse response does not decay)")
    y_max = np.abs(h).sum() * 32768 * 2.0 ** (STATE_FRAC_BITS - SENSOR_FRAC_BITS) + np.abs(rec).sum()
    if y_max >= 2**31:
        raise DataError(f"filter state bound {y_max:.3g} exceeds int32 in Q{STATE_FRAC_BITS}")
    acc_max = c.gain * 4 * 32768 + (abs(c.a1) + abs(c.a2)) * 2**31 + 2**27
    if acc_max >= ACC_LIMIT:
        raise DataError(f"accumulator bound {acc_max:.3g} exceeds 2^62")


@dataclass(frozen=True)
class DeviceFeatureConfig:
    """What the device computes: features (names, input frac bits), loop rate and filter."""

    feature_names: tuple[str, ...]
    input_frac_bits: tuple[int, ...]
    fs_hz: int = 1000
    cutoff_hz: float = 6.0
    coefficients: FilterCoefficients = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if len(self.feature_names) != len(self.input_frac_bits) or not self.feature_names:
            raise DataError("feature_names and input_frac_bits must be non-empty and of equal length")
        if any(not 0 <= int(f) <= 15 for f in self.input_frac_bits):
            raise DataError(f"input_frac_bits must be in 0..15, got {list(self.input_frac_bits)}")
        if int(self.fs_hz) != self.fs_hz or not 1 <= self.fs_hz <= MAX_FS_HZ:
            raise DataError(f"fs_hz must be an integer rate in 1..{MAX_FS_HZ} Hz, got {self.fs_hz}")
        for name in self.feature_names:
            _kind_channel(name)
        object.__setattr__(self, "coefficients", filter_coefficients(int(self.fs_hz), float(self.cutoff_hz)))

    @classmethod
    def from_forest(cls, forest: Any, fs_hz: int = 1000, cutoff_hz: float = 6.0) -> "DeviceFeatureConfig":
        """From a FixedPointForest (feature_names, input_frac_bits)."""
        return cls(tuple(forest.feature_names), tuple(int(f) for f in forest.input_frac_bits), fs_hz, cutoff_hz)

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any] | Path | str, fs_hz: int = 1000,
                      cutoff_hz: float = 6.0) -> "DeviceFeatureConfig":
        """From an exported NAME.json manifest (its ``features`` list) or its path."""
        if not isinstance(manifest, Mapping):
            manifest = json.loads(Path(manifest).read_text())
        try:
            feats = sorted(manifest["features"], key=lambda f: int(f["index"]))
            return cls(tuple(f["name"] for f in feats), tuple(int(f["frac_bits"]) for f in feats), fs_hz, cutoff_hz)
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"manifest has no usable 'features' list ({exc})") from None

    @property
    def channels(self) -> tuple[str, ...]:
        """Raw sensor channels, in order of first use by the features."""
        out: list[str] = []
        for name in self.feature_names:
            ch = _kind_channel(name)[1]
            if ch not in out:
                out.append(ch)
        return tuple(out)

    @property
    def feature_plan(self) -> tuple[tuple[str, int, int], ...]:
        """Per feature: (kind, channel index, right shift 21 - f; for the phase: f itself)."""
        chans = self.channels
        return tuple((kind, chans.index(ch), int(f) if kind == "phase" else STATE_FRAC_BITS - int(f))
                     for (kind, ch), f in ((_kind_channel(n), f) for n, f in zip(self.feature_names,
                                                                                 self.input_frac_bits)))

    @property
    def phase(self) -> dict[str, int] | None:
        """The gait-phase detector in the state's units (Q21 deg/s thresholds, stride bounds in ticks) and
        its channel, or None when no feature is the phase."""
        plan = [p for p in self.feature_plan if p[0] == "phase"]
        if not plan:
            return None
        lo, hi, nominal = stride_ticks(self.fs_hz)
        return {"channel": plan[0][1], "arm": int(round(HS_ARM_DEG_S * 2**STATE_FRAC_BITS)),
                "fire": int(round(HS_FIRE_DEG_S * 2**STATE_FRAC_BITS)), "min_ticks": lo, "max_ticks": hi,
                "nominal_ticks": nominal, "div32": ((hi + 1) << 15) + (hi >> 1) < 2**32}


def quantize_sensors(angles_deg: np.ndarray) -> np.ndarray:
    """Float angles (deg) -> raw int16 Q9.6 samples, round half up, saturating."""
    q = np.floor(np.asarray(angles_deg, dtype=np.float64) * 2**SENSOR_FRAC_BITS + 0.5)
    return np.clip(q, INT16_MIN, INT16_MAX).astype(np.int16)


def _round_shift(v: np.ndarray, s: int) -> np.ndarray:
    """floor((v + 2^(s-1)) / 2^s) on int64 (s >= 1)."""
    return (v + (1 << (s - 1))) >> s


def _sat16(v: np.ndarray) -> np.ndarray:
    return np.clip(v, INT16_MIN, INT16_MAX).astype(np.int16)


def filter_states(config: DeviceFeatureConfig, raw: np.ndarray) -> np.ndarray:
    """Filtered angles y (int64 values of the int32 Q21 state), shape (n_samples, n_channels)."""
    raw = _check_raw(config, raw).astype(np.int64)
    c = config.coefficients
    n, m = raw.shape
    y = np.empty((n, m), dtype=np.int64)
    if n == 0:
        return y
    x1 = x2 = raw[0]
    y1 = y2 = raw[0] << (STATE_FRAC_BITS - SENSOR_FRAC_BITS)
    half = 1 << (COEF_FRAC_BITS - 1)
    for k in range(n):
        x = raw[k]
        acc = c.gain * (x + 2 * x1 + x2) - c.a1 * y1 - c.a2 * y2
        yk = (acc + half) >> COEF_FRAC_BITS
        y[k] = yk
        x2, x1, y2, y1 = x1, x, y1, yk
    return y


def _check_raw(config: DeviceFeatureConfig, raw: np.ndarray) -> np.ndarray:
    raw = np.asarray(raw)
    if raw.ndim != 2 or raw.shape[1] != len(config.channels):
        raise DataError(f"raw samples must have shape (n, {len(config.channels)}) for channels "
                        f"{', '.join(config.channels)}, got {raw.shape}")
    if raw.size and (not np.issubdtype(raw.dtype, np.integer) or raw.min() < INT16_MIN or raw.max() > INT16_MAX):
        raise DataError("raw samples must be int16 values (Q9.6 deg); use quantize_sensors")
    return raw


def device_features(config: DeviceFeatureConfig, raw: np.ndarray) -> np.ndarray:
    """The int16 feature rows the device computes from raw Q9.6 samples (bit-exact with the C)."""
    y = filter_states(config, raw)
    dy = np.diff(y, axis=0, prepend=y[:1])
    out = np.empty((y.shape[0], len(config.feature_names)), dtype=np.int16)
    for j, (kind, ch, shift) in enumerate(config.feature_plan):
        if kind == "phase":
            out[:, j] = _phase_q(config, dy[:, ch] * int(config.fs_hz), shift)
            continue
        v = y[:, ch] if kind == "angle" else dy[:, ch] * int(config.fs_hz)
        out[:, j] = _sat16(_round_shift(v, shift))
    return out


def _phase_q(config: DeviceFeatureConfig, velocity_q21: np.ndarray, frac_bits: int) -> np.ndarray:
    """The gait-phase feature (int16, ``frac_bits``) of a Q21 deg/s shank-velocity stream (the module doc)."""
    ph = config.phase
    assert ph is not None
    fires = detector_fires(velocity_q21, ph["arm"], ph["fire"])
    elapsed, stride = phase_counts(fires, ph["min_ticks"], ph["max_ticks"], ph["nominal_ticks"])
    q = ((elapsed << frac_bits) + (stride >> 1)) // stride
    return _sat16(np.minimum(q, 1 << frac_bits))


def float_features(config: DeviceFeatureConfig, angles_deg: np.ndarray) -> np.ndarray:
    """The float causal pipeline (lfilter from steady state, backward difference × fs) in deg, deg/s."""
    angles = np.asarray(angles_deg, dtype=np.float64)
    b, a = config.coefficients.float_b, config.coefficients.float_a
    zi = signal.lfilter_zi(b, a)
    filt = np.column_stack([signal.lfilter(b, a, angles[:, i], zi=zi * angles[0, i])[0]
                            for i in range(angles.shape[1])])
    vel = np.diff(filt, axis=0, prepend=filt[:1]) * config.fs_hz
    cols = [filt[:, ch] if kind == "angle" else causal_phase(vel[:, ch], config.fs_hz) if kind == "phase"
            else vel[:, ch] for kind, ch, _ in config.feature_plan]
    return np.column_stack(cols)


def dequantize_features(config: DeviceFeatureConfig, X: np.ndarray) -> np.ndarray:
    """int16 feature rows -> physical values (deg, deg/s)."""
    return np.asarray(X, dtype=np.float64) / np.ldexp(1.0, np.asarray(config.input_frac_bits))


def template_context(config: DeviceFeatureConfig) -> dict[str, Any]:
    """Values the C feature templates are rendered with."""
    c = config.coefficients
    return {
        "fs_hz": int(config.fs_hz), "cutoff_hz": config.cutoff_hz,
        "channels": config.channels, "features": [
            {"name": n, "kind": k, "channel": ch, "shift": s, "frac_bits": int(f)}
            for n, (k, ch, s), f in zip(config.feature_names, config.feature_plan, config.input_frac_bits)],
        "a1": c.a1, "a2": c.a2, "gain": c.gain, "phase": config.phase,
        "sensor_frac_bits": SENSOR_FRAC_BITS, "state_frac_bits": STATE_FRAC_BITS,
        "coef_frac_bits": COEF_FRAC_BITS, "gain_frac_bits": GAIN_FRAC_BITS,
        "float_b": c.float_b, "float_a": c.float_a,
    }
