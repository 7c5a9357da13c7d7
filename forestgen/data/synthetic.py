"""Seeded, gait-like :class:`~forestgen.data.gait.GaitCycle` generator — for fast tests only.

Every cycle is built from a phase variable that is time-warped per subject and speed, so the
kinematics (hip ±25°, knee 0–65°, shank ≈ −55…+20°, thigh = pelvis + hip, shank = thigh − knee,
foot = shank + ankle) encode where in the cycle the leg is. The ankle torque (N·m/kg,
plantar-flexion positive) is a push-off pulse in the same warped phase, peaking ≈ 1.5 N·m/kg near
50 % and growing with speed, so a forest can learn it from the kinematics. Per-subject offsets
(pelvis tilt, timing, peak torque) make inter-subject error exist. Never use for reported numbers.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Sequence

import numpy as np

from ..core.errors import DataError
from .gait import CYCLE_POINTS, GaitCycle, validate_cycle

_SPEED = {"C4": (1.10, 0.15), "C5": (1.55, 0.20)}  # mean, sd (m/s), as measured in schreiber2019


def _bump(phase: np.ndarray, centre: float, width: float) -> np.ndarray:
    return np.exp(-(((phase - centre) / width) ** 2))


def _smooth_noise(rng: np.random.Generator, phase: np.ndarray, scale: float) -> np.ndarray:
    """A random low-order Fourier series over the cycle (stride-to-stride variability)."""
    k = np.arange(1, 4)[:, None]
    a, b = rng.normal(0.0, scale / k[:, 0], (2, 3))
    return (a[:, None] * np.cos(2 * np.pi * k * phase) + b[:, None] * np.sin(2 * np.pi * k * phase)).sum(0)


def _kinematics(phase: np.ndarray, pelvis_offset: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    pelvis = pelvis_offset + 2.0 * np.sin(4 * np.pi * phase) + _smooth_noise(rng, phase, 0.3)
    hip = -3.0 + 21.0 * np.cos(2 * np.pi * (phase - 0.9)) + _smooth_noise(rng, phase, 0.8)
    knee = 3.0 + 14.0 * _bump(phase, 0.15, 0.07) + 60.0 * _bump(phase, 0.72, 0.10) + _smooth_noise(rng, phase, 0.8)
    ankle = 3.0 + 8.0 * _bump(phase, 0.45, 0.10) - 22.0 * _bump(phase, 0.64, 0.05) - 4.0 * _bump(phase, 0.05, 0.04)
    thigh = pelvis + hip
    shank = thigh - knee
    return {"pelvis_tilt": pelvis, "hip": hip, "knee": knee, "ankle": ankle + _smooth_noise(rng, phase, 0.5),
            "thigh": thigh, "shank": shank, "foot": shank + ankle}


def _kinetics(phase: np.ndarray, peak: float, stance_end: float) -> dict[str, np.ndarray]:
    stance = phase < stance_end
    off = 1.0 / (1.0 + np.exp((phase - stance_end + 0.03) / 0.012))  # smooth unloading before toe-off
    push = (peak * _bump(phase, stance_end - 0.13, 0.085) - 0.15 * _bump(phase, 0.05, 0.03)) * off
    vgrf = np.where(stance, 10.5 * _bump(phase, 0.13, 0.08) + 10.0 * _bump(phase, stance_end - 0.14, 0.08)
                    + 7.0 * _bump(phase, 0.3, 0.12), 0.0)
    return {
        "ankle_torque": push,
        "hip_moment": -0.9 * np.cos(2 * np.pi * (phase - 0.05)) * stance + 0.1 * np.sin(2 * np.pi * phase),
        "knee_moment": (-0.6 * _bump(phase, 0.15, 0.07) + 0.3 * _bump(phase, 0.45, 0.1)) * stance,
        "vgrf": vgrf,
    }


def _cycle(subject: str, condition: str, side: str, rng: np.random.Generator, subj: dict[str, float]) -> GaitCycle:
    mean, sd = _SPEED[condition]
    speed = float(np.clip(mean + sd * rng.standard_normal(), 0.5, 2.4))
    duration = float(np.clip(1.55 - 0.4 * speed + 0.02 * rng.standard_normal(), 0.7, 1.6))
    pct = np.linspace(0.0, 1.0, CYCLE_POINTS)
    # time warp: a subject/speed specific phase shift that vanishes at 0 and 100 %
    phase = pct + (subj["timing"] - 0.02 * (speed - 1.2)) * np.sin(np.pi * pct)
    stance_end = 0.64 - 0.03 * (speed - 1.2)
    peak = subj["peak"] + 0.3 * (speed - 1.2)
    channels = {**_kinematics(phase, subj["pelvis"], rng), **_kinetics(phase, peak, stance_end)}
    for arr in channels.values():
        arr.flags.writeable = False
    cycle = GaitCycle(
        subject=subject, trial=f"{condition}_01", condition=condition, side=side,
        speed_m_s=round(speed, 3), duration_s=round(duration, 2),
        mass_kg=subj["mass"], height_m=subj["height"], leg_length_m=subj["leg"] + (0.005 if side == "l" else 0.0),
        channels=MappingProxyType(channels),
    )
    validate_cycle(cycle)
    return cycle


def make_synthetic_cycles(
    n_subjects: int = 6,
    conditions: Sequence[str] = ("C4", "C5"),
    sides: Sequence[str] = ("r", "l"),
    seed: int = 0,
) -> list[GaitCycle]:
    """``n_subjects × len(conditions) × len(sides)`` seeded synthetic cycles (subjects ``S00``, ...)."""
    if n_subjects < 1:
        raise DataError(f"n_subjects must be at least 1, got {n_subjects}")
    bad = [c for c in conditions if c not in _SPEED] + [s for s in sides if s not in ("r", "l")]
    if bad:
        raise DataError(f"unknown condition/side {', '.join(map(str, bad))}; use C4/C5 and r/l")
    rng = np.random.default_rng(seed)
    cycles = []
    for i in range(n_subjects):
        height = float(np.round(rng.normal(1.72, 0.08), 2))
        subj = {"pelvis": rng.normal(9.0, 5.0), "timing": rng.normal(0.0, 0.025), "peak": rng.normal(1.45, 0.12),
                "height": height, "mass": float(np.round(rng.normal(70.0, 10.0), 1)), "leg": round(0.47 * height, 3)}
        cycles.extend(_cycle(f"S{i:02d}", c, s, rng, subj) for c in conditions for s in sides)
    return cycles
