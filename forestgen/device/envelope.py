"""Torque safety envelope of the firmware loop (``firmware_sim/fg_control.c``) and its exact Python reference.

Every control step saturates the model output to ``[torque_min, torque_max]`` and then limits its
change to ``slew_max`` per step; a watchdog drops a runtime update model for the image's base model
(latched) when more than ``fault_limit`` of the last ``fault_window`` steps had an update output
outside the range. The defaults go into the export manifest (``"torque_envelope"``): the range of
the model's leaves (each leaf is a mean of training torques, so this is inside the training data's
torque range and the exported model itself can never leave it), widened to contain 0, and a slew
limit of :data:`DEFAULT_SLEW_PER_S` (the bundled training torques change by at most 30.0 N·m/kg/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..core.errors import DataError

DEFAULT_SLEW_PER_S = 40.0  # N·m/kg per second; bundled data: max |dτ/dt| = 30.0 N·m/kg/s (100 Hz cycles)
DEFAULT_FAULT_WINDOW = 32  # steps
DEFAULT_FAULT_LIMIT = 16  # more than this many out-of-range update outputs in the window -> base model
LIMIT_MAX = (1 << 30) - 1  # |torque_min|, |torque_max|, slew_max (fg_control.h FG_ENVELOPE_LIMIT_MAX)
WINDOW_MAX = 32


def envelope_manifest(fp: Any, slew_per_s: float = DEFAULT_SLEW_PER_S) -> dict[str, Any]:
    """The manifest's ``"torque_envelope"`` defaults for a :class:`~forestgen.fixed.fixedpoint.FixedPointForest`."""
    lo, hi = (int(v) for v in fp.leaf_range())
    f = int(fp.output_frac_bits)
    lo, hi = min(lo, 0), max(hi, 0)
    return {"min_q": lo, "max_q": hi, "slew_q_per_s": int(math.ceil(slew_per_s * 2.0**f)), "frac_bits": f,
            "unit": f"{fp.target_unit}", "min": lo / 2.0**f, "max": hi / 2.0**f, "slew_per_s": float(slew_per_s),
            "source": "range of the leaves (means of training torques) widened to contain 0; slew default"}


@dataclass(frozen=True)
class TorqueEnvelope:
    """The envelope in the loop's integers (Q(output_frac_bits) N·m/kg, per step); rules of fg_control.h."""

    torque_min: int
    torque_max: int
    slew_max: int
    fault_window: int = DEFAULT_FAULT_WINDOW
    fault_limit: int = DEFAULT_FAULT_LIMIT

    def __post_init__(self) -> None:
        if not (-LIMIT_MAX <= self.torque_min <= 0 <= self.torque_max <= LIMIT_MAX):
            raise DataError(f"torque envelope [{self.torque_min}, {self.torque_max}] must contain 0 and lie in ±(2^30 - 1)")
        if not 1 <= self.slew_max <= LIMIT_MAX:
            raise DataError(f"slew_max must be 1..2^30 - 1 per step, got {self.slew_max}")
        if not (1 <= self.fault_window <= WINDOW_MAX and 0 <= self.fault_limit < self.fault_window):
            raise DataError(f"fault window must be 1..{WINDOW_MAX} steps with 0 <= fault_limit < window, "
                            f"got {self.fault_window}/{self.fault_limit}")

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any], fs_hz: int, **overrides: int) -> "TorqueEnvelope":
        """Defaults of an export (its ``torque_envelope``; older exports: the leaf range) at loop rate fs_hz."""
        env = manifest.get("torque_envelope")
        f = int(manifest["output_frac_bits"])
        if env is None:
            lo, hi = manifest["leaf_range"]
            env = {"min_q": min(int(lo), 0), "max_q": max(int(hi), 0),
                   "slew_q_per_s": int(math.ceil(DEFAULT_SLEW_PER_S * 2.0**f))}
        per_step = max(1, -(-int(env["slew_q_per_s"]) // int(fs_hz)))  # ceil
        values = dict(torque_min=int(env["min_q"]), torque_max=int(env["max_q"]), slew_max=per_step)
        values.update({k: int(v) for k, v in overrides.items() if v is not None})
        return cls(**values)


@dataclass(frozen=True)
class EnvelopeTrace:
    """Per-step command of the loop and the counters of ``fg_envelope_stats_t`` at the end."""

    command: np.ndarray  # int32, N·m/kg in Q(output_frac_bits)
    model_output: np.ndarray  # int32, the raw output of the model that ran in each step
    range_clips: int
    slew_clips: int
    window_faults: int
    fallback: bool
    fallback_step: int  # steps counted when the fallback latched (0 if none)


def envelope_reference(env: TorqueEnvelope, base: np.ndarray, update: np.ndarray | None = None) -> EnvelopeTrace:
    """Exact model of ``fg_control_step`` steps 2-6 from ``fg_control_init``: ``base`` and ``update`` are
    the outputs of the base and the update model on each step's features (``update=None``: base only)."""
    base = np.asarray(base, dtype=np.int64)
    upd = None if update is None else np.asarray(update, dtype=np.int64)
    if upd is not None and upd.shape != base.shape:
        raise DataError(f"update outputs {upd.shape} and base outputs {base.shape} differ in length")
    cmd = np.empty(base.shape[0], dtype=np.int32)
    raw = np.empty(base.shape[0], dtype=np.int32)
    prev, hist, faults, fallback, fallback_step, n_range, n_slew = 0, 0, 0, False, 0, 0, 0
    mask = (1 << env.fault_window) - 1
    for k in range(base.shape[0]):
        running_update = upd is not None and not fallback
        y = int(upd[k]) if running_update else int(base[k])
        c = min(max(y, env.torque_min), env.torque_max)
        out = int(c != y)
        n_range += out
        if running_update:
            faults += out - ((hist >> (env.fault_window - 1)) & 1)
            hist = ((hist << 1) | out) & mask
            if faults > env.fault_limit:
                fallback, fallback_step = True, k + 1
        if c - prev > env.slew_max:
            c, n_slew = prev + env.slew_max, n_slew + 1
        elif prev - c > env.slew_max:
            c, n_slew = prev - env.slew_max, n_slew + 1
        cmd[k], raw[k], prev = c, y, c
    return EnvelopeTrace(cmd, raw, n_range, n_slew, faults, fallback, fallback_step)


def mass_q16(mass_g: int) -> int:
    """Body mass in kg as Q16 as ``fg_mass_q16`` rounds it: floor((g·8192 + 62) / 125), g capped at 500 kg."""
    g = min(int(mass_g), 500_000)
    return (g * 8192 + 62) // 125


def torque_nm_q(torque_q: Any, mass_g: int) -> np.ndarray:
    """N·m from N·m/kg (same Q format) as ``fg_torque_nm``: floor((t·m16 + 2^15) / 2^16), saturated to int32."""
    t = np.asarray(torque_q, dtype=np.int64)
    q = (t * mass_q16(mass_g) + 32768) >> 16  # |t·m16| < 2^57: exact in int64, >> floors
    return np.clip(q, -(2**31), 2**31 - 1).astype(np.int32)
