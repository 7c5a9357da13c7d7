"""Torque safety envelope of the firmware loop (``firmware_sim/fg_control.c``) and its exact Python reference.

Every control step holds the model output within ``delta`` of the base segment's output for the same
inputs (the **do-no-harm bound**: whatever update segments the running model holds, clinic or
device-fitted, it cannot move the command further than that from the validated base), saturates it to
``[torque_min, torque_max]`` and then limits its change to ``slew_max`` per step; a watchdog drops a
runtime update model for the safe model (the base segment; latched, like a sensor plausibility fault,
:mod:`forestgen.device.plausibility`) when more than ``fault_limit`` of the last ``fault_window`` steps
had an update output outside the range. The defaults go into the export manifest
(``"torque_envelope"``): the range of the model's leaves (each leaf is a mean of training torques, so
this is inside the training data's torque range and the exported model itself can never leave it),
widened to contain 0, a slew limit of :data:`DEFAULT_SLEW_PER_S` (the bundled training torques change
by at most 30.0 N·m/kg/s), and ``delta`` = :data:`DEFAULT_DELTA` (:func:`default_delta`: the median over
the bundled subjects and speeds of the RMS difference between the left and the right leg's ankle torque
over the gait cycle, the stride-to-stride variability a user already walks with).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..core.errors import DataError
from ..data.gait import load_cycles
from .plausibility import CAUSE_ENVELOPE

DEFAULT_SLEW_PER_S = 40.0  # N·m/kg per second; bundled data: max |dτ/dt| = 30.0 N·m/kg/s (100 Hz cycles)
DEFAULT_FAULT_WINDOW = 32  # steps
DEFAULT_FAULT_LIMIT = 16  # more than this many out-of-range update outputs in the window -> base model
LIMIT_MAX = (1 << 30) - 1  # |torque_min|, |torque_max|, slew_max (fg_control.h FG_ENVELOPE_LIMIT_MAX)
WINDOW_MAX = 32
DEFAULT_DELTA = 0.12  # N·m/kg: default_delta() rounded to 0.01 (tests/device/test_envelope.py checks it)


def default_delta() -> float:
    """The do-no-harm bound's default from the bundled data: the median over subjects and speeds of the RMS
    (over the 101 points of the cycle) of the left leg's ankle torque minus the right leg's, N·m/kg."""
    legs: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    for c in load_cycles():
        legs.setdefault((c.subject, c.condition), {})[c.side] = np.asarray(c.channels["ankle_torque"], float)
    rms = [float(np.sqrt(np.mean((d["l"] - d["r"]) ** 2))) for d in legs.values() if len(d) == 2]
    return float(np.median(rms))


def envelope_manifest(fp: Any, slew_per_s: float = DEFAULT_SLEW_PER_S) -> dict[str, Any]:
    """The manifest's ``"torque_envelope"`` defaults for a :class:`~forestgen.fixed.fixedpoint.FixedPointForest`."""
    lo, hi = (int(v) for v in fp.leaf_range())
    f = int(fp.output_frac_bits)
    lo, hi = min(lo, 0), max(hi, 0)
    delta_q = delta_to_q(DEFAULT_DELTA, f)
    return {"min_q": lo, "max_q": hi, "slew_q_per_s": int(math.ceil(slew_per_s * 2.0**f)), "frac_bits": f,
            "unit": f"{fp.target_unit}", "min": lo / 2.0**f, "max": hi / 2.0**f, "slew_per_s": float(slew_per_s),
            "delta_q": delta_q, "delta": delta_q / 2.0**f,
            "source": "range of the leaves (means of training torques) widened to contain 0; slew default",
            "delta_source": DELTA_SOURCE}


DELTA_SOURCE = ("do-no-harm bound: the median RMS difference of the left and right leg's ankle torque of the "
                "bundled subjects (default_delta)")


def delta_to_q(delta: float, frac_bits: int) -> int:
    """A do-no-harm bound in N·m/kg as the loop's integer (Q(frac_bits), rounded, capped at 2^30 - 1)."""
    if not (delta >= 0):
        raise DataError(f"the do-no-harm bound must be >= 0 N·m/kg, got {delta}")
    return int(min(LIMIT_MAX, round(delta * 2.0**frac_bits)))


@dataclass(frozen=True)
class TorqueEnvelope:
    """The envelope in the loop's integers (Q(output_frac_bits) N·m/kg, per step); rules of fg_control.h."""

    torque_min: int
    torque_max: int
    slew_max: int
    fault_window: int = DEFAULT_FAULT_WINDOW
    fault_limit: int = DEFAULT_FAULT_LIMIT
    delta: int = LIMIT_MAX  # do-no-harm bound; the manifest's default via from_manifest (LIMIT_MAX: none)

    def __post_init__(self) -> None:
        if not (-LIMIT_MAX <= self.torque_min <= 0 <= self.torque_max <= LIMIT_MAX):
            raise DataError(f"torque envelope [{self.torque_min}, {self.torque_max}] must contain 0 and lie in ±(2^30 - 1)")
        if not 1 <= self.slew_max <= LIMIT_MAX:
            raise DataError(f"slew_max must be 1..2^30 - 1 per step, got {self.slew_max}")
        if not (1 <= self.fault_window <= WINDOW_MAX and 0 <= self.fault_limit < self.fault_window):
            raise DataError(f"fault window must be 1..{WINDOW_MAX} steps with 0 <= fault_limit < window, "
                            f"got {self.fault_window}/{self.fault_limit}")
        if not 0 <= self.delta <= LIMIT_MAX:
            raise DataError(f"the do-no-harm bound delta must be 0..2^30 - 1 per step, got {self.delta}")

    def c_fields(self) -> list[int]:
        """The ``fg_envelope_t`` initialiser, in its member order."""
        return [self.torque_min, self.torque_max, self.slew_max, self.fault_window, self.fault_limit, self.delta]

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
        delta = int(env["delta_q"]) if "delta_q" in env else delta_to_q(DEFAULT_DELTA, f)
        values = dict(torque_min=int(env["min_q"]), torque_max=int(env["max_q"]), slew_max=per_step, delta=delta)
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
    fallback_step: int  # steps counted when the fallback latched first (0 if none, or latched before the first)
    delta_clips: int = 0
    fallback_cause: int = 0  # FG_CAUSE_* bits


def envelope_reference(env: TorqueEnvelope, base: np.ndarray, update: np.ndarray | None = None,
                       image: np.ndarray | None = None, causes: np.ndarray | None = None,
                       latched: int = 0) -> EnvelopeTrace:
    """Exact model of ``fg_control_step`` steps 3-8 from ``fg_control_init``: per step the outputs of the
    base segment (``base``: the safe model and the do-no-harm reference), of the image's model
    (``image``; None: the image is the base alone) and of an update model set with
    ``fg_control_set_model`` (``update``; None: none), and the sensor plausibility's FG_CAUSE_* bits
    (``causes``, :func:`forestgen.device.plausibility.plausibility_reference`; None: all plausible);
    ``latched``: cause bits restored with ``fg_control_latch`` before the first step (a persisted latch)."""
    base = np.asarray(base, dtype=np.int64)
    n = base.shape[0]
    img = base if image is None else np.asarray(image, dtype=np.int64)
    upd = None if update is None else np.asarray(update, dtype=np.int64)
    bad = np.zeros(n, np.int64) if causes is None else np.asarray(causes, dtype=np.int64)
    if any(a.shape != base.shape for a in (img, bad, *([] if upd is None else [upd]))):
        raise DataError("base, image, update outputs and causes must have one value per step")
    cmd = np.empty(n, dtype=np.int32)
    raw = np.empty(n, dtype=np.int32)
    prev, hist, faults, n_range, n_slew, n_delta = 0, 0, 0, 0, 0, 0
    cause, fallback_step = int(latched), 0
    mask = (1 << env.fault_window) - 1
    for k in range(n):
        if bad[k] and not cause:
            fallback_step = k + 1
        cause |= int(bad[k])
        running_update = upd is not None and not cause
        y = int(upd[k]) if running_update else int(base[k]) if cause else int(img[k])
        b = int(base[k])
        c = min(max(y, b - env.delta), b + env.delta)
        n_delta += int(c != y)
        out = int(not env.torque_min <= y <= env.torque_max)
        n_range += out
        c = min(max(c, env.torque_min), env.torque_max)
        if running_update:
            faults += out - ((hist >> (env.fault_window - 1)) & 1)
            hist = ((hist << 1) | out) & mask
            if faults > env.fault_limit:
                fallback_step, cause = k + 1, cause | CAUSE_ENVELOPE
        if bad[k]:
            c = 0  # the safe state while a sensor is implausible
        if c - prev > env.slew_max:
            c, n_slew = prev + env.slew_max, n_slew + 1
        elif prev - c > env.slew_max:
            c, n_slew = prev - env.slew_max, n_slew + 1
        cmd[k], raw[k], prev = c, y, c
    return EnvelopeTrace(cmd, raw, n_range, n_slew, faults, bool(cause), fallback_step, n_delta, cause)


def delta_clamp(y: np.ndarray, base: np.ndarray, delta: int) -> np.ndarray:
    """Step 4 alone (vectorised): ``clamp(y, base - delta, base + delta)``, int32."""
    b = np.asarray(base, np.int64)
    return np.clip(np.asarray(y, np.int64), b - int(delta), b + int(delta)).astype(np.int32)


def mass_q16(mass_g: int) -> int:
    """Body mass in kg as Q16 as ``fg_mass_q16`` rounds it: floor((g·8192 + 62) / 125), g capped at 500 kg."""
    g = min(int(mass_g), 500_000)
    return (g * 8192 + 62) // 125


def torque_nm_q(torque_q: Any, mass_g: int) -> np.ndarray:
    """N·m from N·m/kg (same Q format) as ``fg_torque_nm``: floor((t·m16 + 2^15) / 2^16), saturated to int32."""
    t = np.asarray(torque_q, dtype=np.int64)
    q = (t * mass_q16(mass_g) + 32768) >> 16  # |t·m16| < 2^57: exact in int64, >> floors
    return np.clip(q, -(2**31), 2**31 - 1).astype(np.int32)
