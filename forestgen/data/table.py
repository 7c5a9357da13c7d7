"""Your own gait data: one long-format table of cycles → :class:`~forestgen.data.gait.GaitCycle`.

The table is a CSV file, one row per sample of a gait cycle (heel strike to the next heel strike of
the same leg), named after LocoHub's phase-indexed standard (docs/data-table.md has the full
reference; ``forestgen/datasets/example_table/`` a small synthetic example):

* identity: ``subject``, ``trial``, ``side`` (``r``/``l`` or ``right``/``left``), ``speed_m_s``; optional
  ``step`` (the cycle's number within its trial and side, default 0), ``condition`` (a speed or task
  label: the protocol pairs cycles of one condition as "same speed"; default the trial);
* the index: ``phase_ipsi`` (0 … 100 % of the cycle) with ``stride_duration_s`` (the cycle's duration,
  needed for velocities in deg/s), or ``time_s`` (seconds; the cycle spans its first to its last);
* variables ``<joint/segment>_<motion>_<measurement>_<side>_<unit>``: the angles
  ``hip_flexion_angle_ipsi``, ``knee_flexion_angle_ipsi``, ``ankle_dorsiflexion_angle_ipsi``,
  ``thigh_sagittal_angle_ipsi``, ``shank_sagittal_angle_ipsi``, ``foot_sagittal_angle_ipsi``,
  ``pelvis_sagittal_angle`` in ``_rad`` or ``_deg``; the moments ``ankle_dorsiflexion_moment_ipsi``,
  ``knee_flexion_moment_ipsi``, ``hip_flexion_moment_ipsi`` in ``_Nm_kg``; velocity columns are not
  read (the feature pipeline differentiates the filtered angles, as the device does);
* optional per-subject ``mass_kg``, ``height_m``, ``leg_length_m`` (only the anthropometric feature
  sets need them).

Signs follow LocoHub (the OpenSim conventions): flexion, dorsiflexion and a segment's forward
rotation positive; the ankle *dorsiflexion* moment is positive dorsiflexor, so forestgen's
``ankle_torque`` (plantar flexion positive) is its negation, made by :func:`forestgen.data.gait.plantar_flexion_torque`,
the one place the sign flips. Every cycle is resampled to 101 points; a cycle needs at least
``MIN_POINTS`` samples, a finite and strictly increasing index and finite values.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from types import MappingProxyType
from typing import Sequence

import numpy as np

from ..core.errors import DataError
from ..core.outputs import read_bounded, write_atomic
from .gait import CYCLE_POINTS, GaitCycle, load_cycles, plantar_flexion_torque

MAX_TABLE_BYTES = 256 * 1024 * 1024
MIN_POINTS = 10
REQUIRED = ("subject", "trial", "side", "speed_m_s")
#: LocoHub variable (without the unit suffix) -> forestgen channel.
ANGLES = {
    "hip_flexion_angle_ipsi": "hip", "knee_flexion_angle_ipsi": "knee", "ankle_dorsiflexion_angle_ipsi": "ankle",
    "thigh_sagittal_angle_ipsi": "thigh", "shank_sagittal_angle_ipsi": "shank", "foot_sagittal_angle_ipsi": "foot",
    "pelvis_sagittal_angle": "pelvis_tilt",
}
MOMENTS = {"ankle_dorsiflexion_moment_ipsi": "ankle_torque", "knee_flexion_moment_ipsi": "knee_moment",
           "hip_flexion_moment_ipsi": "hip_moment"}
ANGLE_UNITS = {"_rad": float(np.degrees(1.0)), "_deg": 1.0}
SIDES = {"r": "r", "right": "r", "l": "l", "left": "l"}
ANTHROPOMETRICS = ("mass_kg", "height_m", "leg_length_m")


def _columns(header: Sequence[str]) -> dict[str, tuple[str, float]]:
    """Column -> (channel, scale to forestgen's units) for every variable the table has."""
    out: dict[str, tuple[str, float]] = {}
    for name in header:
        for var, ch in ANGLES.items():
            for suffix, scale in ANGLE_UNITS.items():
                if name == var + suffix:
                    out[name] = (ch, scale)
        for var, ch in MOMENTS.items():
            if name == var + "_Nm_kg":
                out[name] = (ch, 1.0)
    chans = [c for c, _ in out.values()]
    dup = sorted({c for c in chans if chans.count(c) > 1})
    if dup:
        raise DataError(f"the table gives {', '.join(dup)} twice (in _rad and _deg?); keep one column each")
    return out


def _number(text: str, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise DataError(f"{what}: {text!r} is not a number") from None
    if not np.isfinite(v):
        raise DataError(f"{what}: {text!r} is not finite")
    return v


def load_table(path: str | Path, subjects: Sequence[str] | None = None) -> list[GaitCycle]:
    """The gait cycles of a long-format table (the module doc), in the order they first appear."""
    path = Path(path)
    text = read_bounded(path, MAX_TABLE_BYTES, "gait table", DataError).decode("utf-8-sig", errors="strict")
    rows = list(csv.DictReader(io.StringIO(text)))
    if not rows:
        raise DataError(f"{path}: no data rows under a header line")
    header = list(rows[0])
    missing = [c for c in REQUIRED if c not in header]
    if "phase_ipsi" in header:
        if "stride_duration_s" not in header:
            missing.append("stride_duration_s (with phase_ipsi)")
        index = "phase_ipsi"
    elif "time_s" in header:
        index = "time_s"
    else:
        index = ""
        missing.append("phase_ipsi or time_s")
    variables = _columns(header)
    if "ankle_torque" not in {c for c, _ in variables.values()}:
        missing.append("ankle_dorsiflexion_moment_ipsi_Nm_kg")
    if missing:
        raise DataError(f"{path}: missing column(s) {', '.join(missing)} (docs/data-table.md)")
    groups: dict[tuple[str, str, str, str], list[dict[str, str]]] = {}
    for r in rows:
        side = SIDES.get(r["side"].strip().lower())
        if side is None:
            raise DataError(f"{path}: side {r['side']!r} is not r, l, right or left")
        groups.setdefault((r["subject"], r["trial"], side, r.get("step") or "0"), []).append(r)
    wanted = None if subjects is None else set(subjects)
    if wanted is not None and not wanted <= {k[0] for k in groups}:
        raise DataError(f"unknown subject(s) {', '.join(sorted(wanted - {k[0] for k in groups}))} in {path}")
    return [_cycle(key, g, index, variables, path) for key, g in groups.items() if wanted is None or key[0] in wanted]


def _cycle(key: tuple[str, str, str, str], rows: list[dict[str, str]], index: str,
           variables: dict[str, tuple[str, float]], path: Path) -> GaitCycle:
    subject, trial, side, step = key
    name = f"{path.name}: cycle {subject}/{trial}/{side}/step {step}"
    if len(rows) < MIN_POINTS:
        raise DataError(f"{name} has {len(rows)} samples; a cycle needs at least {MIN_POINTS}")
    t = np.array([_number(r[index], f"{name}, {index}") for r in rows])
    if np.any(np.diff(t) <= 0):
        raise DataError(f"{name}: {index} must increase strictly through the cycle")
    if index == "phase_ipsi":
        durations = {_number(r["stride_duration_s"], f"{name}, stride_duration_s") for r in rows}
        if len(durations) != 1:
            raise DataError(f"{name}: stride_duration_s differs within the cycle")
        duration = durations.pop()
    else:
        duration = float(t[-1] - t[0])
    if not duration > 0:
        raise DataError(f"{name}: the cycle's duration must be positive, got {duration}")
    grid = np.linspace(t[0], t[-1], CYCLE_POINTS)
    channels = {}
    for col, (ch, scale) in variables.items():
        values = np.array([_number(r[col], f"{name}, {col}") for r in rows]) * scale
        curve = np.interp(grid, t, values)
        curve = plantar_flexion_torque(curve) if ch == "ankle_torque" else curve
        curve.flags.writeable = False
        channels[ch] = curve
    meta = {}
    for col in ("speed_m_s", *ANTHROPOMETRICS):
        vals = {r[col] for r in rows} if col in rows[0] else {"nan"}
        if len(vals) != 1:
            raise DataError(f"{name}: {col} differs within the cycle")
        meta[col] = _number(vals.pop(), f"{name}, {col}") if col in rows[0] else float("nan")
    if not meta["speed_m_s"] > 0:
        raise DataError(f"{name}: speed_m_s must be positive")
    return GaitCycle(subject=subject, trial=trial, condition=rows[0].get("condition") or trial, side=side,
                     speed_m_s=meta["speed_m_s"], duration_s=duration, mass_kg=meta["mass_kg"],
                     height_m=meta["height_m"], leg_length_m=meta["leg_length_m"],
                     channels=MappingProxyType(channels))


def write_table(cycles: Sequence[GaitCycle], path: str | Path, points: int = 150, decimals: int = 5,
                channels: Sequence[str] | None = None) -> Path:
    """``cycles`` as a long-format table in LocoHub's naming (phase-indexed, ``points`` per cycle, angles
    in rad, the ankle dorsiflexion moment; ``channels``: forestgen's channels to write, default every one
    the table can name): what :func:`load_table` reads back (within ``decimals``)."""
    inverse_angles = {ch: var for var, ch in ANGLES.items()}
    inverse_moments = {ch: var for var, ch in MOMENTS.items()}
    chans = [ch for ch in (*inverse_angles, *inverse_moments) if all(ch in c.channels for c in cycles)
             and (channels is None or ch in channels)]
    cols = ["subject", "trial", "condition", "side", "step", "speed_m_s", "stride_duration_s", "phase_ipsi",
            *[inverse_angles[ch] + "_rad" if ch in inverse_angles else inverse_moments[ch] + "_Nm_kg" for ch in chans],
            *ANTHROPOMETRICS]
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(cols)
    pct = np.linspace(0.0, 100.0, points)
    src = np.linspace(0.0, 100.0, CYCLE_POINTS)
    for c in cycles:
        curves = []
        for ch in chans:
            v = np.interp(pct, src, np.asarray(c.channels[ch], dtype=np.float64))
            curves.append(np.radians(v) if ch in inverse_angles else plantar_flexion_torque(v) if ch == "ankle_torque" else v)
        for i, p in enumerate(pct):
            w.writerow([c.subject, c.trial, c.condition, c.side, 0, c.speed_m_s, c.duration_s, round(float(p), 4),
                        *[round(float(v[i]), decimals) for v in curves], c.mass_kg, c.height_m, c.leg_length_m])
    return write_atomic(Path(path), out.getvalue())


def load_gait(path: str | Path | None = None, subjects: Sequence[str] | None = None) -> list[GaitCycle]:
    """The cycles of a user's table at ``path`` (:func:`load_table`), or the bundled data without one."""
    if path is None:
        return load_cycles(subjects)
    return load_table(path, subjects)


def source_name(path: str | Path | None) -> str:
    """How a data set is named in provenance and reports: the table's path or the bundled data's name."""
    return "schreiber2019" if path is None else str(path)


__all__ = ["load_table", "write_table", "load_gait", "source_name", "ANGLES", "MOMENTS", "REQUIRED", "MIN_POINTS"]
