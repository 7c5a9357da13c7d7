"""Loader of the bundled Schreiber & Moissenet (2019) gait data → :class:`GaitCycle`.

The data lives in ``forestgen/datasets/schreiber2019`` (see its README for provenance, signs and
units). Channel names are canonical across forestgen:

* angles in degrees: ``pelvis_tilt``, ``hip``, ``knee``, ``ankle``, ``thigh``, ``shank``, ``foot``;
* ``hip_moment``, ``knee_moment`` in N·m/kg with the source's sign;
* ``ankle_torque`` in N·m/kg, **plantar-flexion positive** — the negated source
  ``ankle_dorsiflexion_moment``. This module is the one place where that sign flips;
* ``vgrf`` in N/kg.

Parsed files are cached per (path, modification time), so repeated loads are cheap; the returned
arrays are read-only and shared between calls.
"""

from __future__ import annotations

import csv
import functools
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..core.errors import DataError
from ..core.paths import datasets_dir

CYCLE_POINTS = 101
CHANNELS: tuple[str, ...] = (
    "pelvis_tilt", "hip", "knee", "ankle", "thigh", "shank", "foot",
    "hip_moment", "knee_moment", "ankle_torque", "vgrf",
)
SIDES: tuple[str, ...] = ("r", "l")
CONDITIONS: tuple[str, ...] = ("C4", "C5")

PLANTAR_FLEXION_SIGN = -1.0  # forestgen's ankle_torque = this × an ankle dorsiflexion moment


def plantar_flexion_torque(dorsiflexion_moment: np.ndarray) -> np.ndarray:
    """forestgen's ``ankle_torque`` (plantar flexion positive) of an ankle *dorsiflexion* moment
    (dorsiflexor positive, the source's and LocoHub's convention): the one place the sign flips."""
    return PLANTAR_FLEXION_SIGN * np.asarray(dorsiflexion_moment, dtype=np.float64)


# canonical channel -> (cycles_101.csv column, time-series column template with {s} = side, sign)
_SOURCE_COLUMNS: dict[str, tuple[str, str, float]] = {
    "pelvis_tilt": ("pelvis_tilt_deg", "pelvis_tilt_deg", 1.0),
    "hip": ("hip_flexion_deg", "hip_flexion_{s}_deg", 1.0),
    "knee": ("knee_flexion_deg", "knee_angle_{s}_deg", 1.0),
    "ankle": ("ankle_dorsiflexion_deg", "ankle_angle_{s}_deg", 1.0),
    "thigh": ("thigh_angle_deg", "thigh_angle_{s}_deg", 1.0),
    "shank": ("shank_angle_deg", "shank_angle_{s}_deg", 1.0),
    "foot": ("foot_angle_deg", "foot_angle_{s}_deg", 1.0),
    "hip_moment": ("hip_flexion_moment_Nm_kg", "hip_flexion_{s}_moment_Nm_kg", 1.0),
    "knee_moment": ("knee_flexion_moment_Nm_kg", "knee_angle_{s}_moment_Nm_kg", 1.0),
    "ankle_torque": ("ankle_dorsiflexion_moment_Nm_kg", "ankle_angle_{s}_moment_Nm_kg", PLANTAR_FLEXION_SIGN),
    "vgrf": ("vgrf_N_kg", "vgrf_{s}_N_kg", 1.0),
}


@dataclass(frozen=True, eq=False)
class GaitCycle:
    """One gait cycle (foot strike to next foot strike of the same side), 101 points per channel."""

    subject: str
    trial: str
    condition: str  # 'C4' (comfortable) | 'C5' (fast)
    side: str  # 'r' | 'l'
    speed_m_s: float
    duration_s: float
    mass_kg: float
    height_m: float
    leg_length_m: float  # leg of that side
    channels: Mapping[str, np.ndarray]

    @property
    def key(self) -> str:
        """Unique name of the cycle, e.g. ``"2014001/C4_05/r"``."""
        return f"{self.subject}/{self.trial}/{self.side}"


@dataclass(frozen=True)
class CycleEvents:
    """Gait events (trial time, s) of the one cycle per side of a trial."""

    foot_strike_s: float
    foot_off_s: float
    next_foot_strike_s: float

    @property
    def duration_s(self) -> float:
        return self.next_foot_strike_s - self.foot_strike_s


@dataclass(frozen=True, eq=False)
class TrialTimeseries:
    """A whole trial at 100 Hz, both legs; ``channels[side][name]`` uses the canonical names."""

    subject: str
    trial: str
    condition: str
    time_s: np.ndarray
    channels: Mapping[str, Mapping[str, np.ndarray]]
    events: Mapping[str, CycleEvents]
    mass_kg: float
    height_m: float
    leg_length_m: Mapping[str, float]

    def cycle_slice(self, side: str) -> slice:
        """Samples from the side's foot strike to its next foot strike (both included)."""
        ev = self.events[side]
        first = int(np.searchsorted(self.time_s, ev.foot_strike_s - 1e-9))
        last = int(np.searchsorted(self.time_s, ev.next_foot_strike_s + 1e-9))
        return slice(first, last)


@dataclass(frozen=True)
class _Subject:
    height_m: float
    mass_kg: float
    right_leg_m: float
    left_leg_m: float

    def leg(self, side: str) -> float:
        return self.right_leg_m if side == "r" else self.left_leg_m


def default_data_dir() -> Path:
    """The bundled Schreiber & Moissenet 2019 folder."""
    return datasets_dir() / "schreiber2019"


def _readonly(values: Iterable[float], sign: float = 1.0) -> np.ndarray:
    arr = np.asarray(list(values), dtype=np.float64) * sign
    arr.flags.writeable = False
    return arr


@functools.lru_cache(maxsize=64)
def _read_csv_cached(path: str, mtime_ns: int) -> tuple[tuple[str, ...], tuple[tuple[str, ...], ...]]:
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise DataError(f"{path} is empty; expected a header line and data rows")
    return tuple(rows[0]), tuple(tuple(r) for r in rows[1:] if r)


def _read_csv(path: Path) -> list[dict[str, str]]:
    """Rows of a CSV file as dicts (parsed once per file version)."""
    try:
        mtime = path.stat().st_mtime_ns
    except FileNotFoundError:
        raise DataError(f"data file not found: {path}; check data_dir (default: the bundled dataset)") from None
    header, rows = _read_csv_cached(str(path), mtime)
    return [dict(zip(header, r)) for r in rows]


def _require_columns(rows: list[dict[str, str]], columns: Iterable[str], path: Path) -> None:
    present = rows[0].keys() if rows else ()
    missing = [c for c in columns if c not in present]
    if missing:
        raise DataError(f"{path.name} lacks column(s) {', '.join(missing)}")


def _float(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise DataError(f"{what}: {text!r} is not a number") from None


def _load_subjects(data_dir: Path) -> dict[str, _Subject]:
    path = data_dir / "subjects.csv"
    rows = _read_csv(path)
    _require_columns(rows, ("subject", "height_m", "mass_kg", "right_leg_length_m", "left_leg_length_m"), path)
    out = {}
    for r in rows:
        what = f"subjects.csv, subject {r['subject']}"
        out[r["subject"]] = _Subject(
            _float(r["height_m"], what), _float(r["mass_kg"], what),
            _float(r["right_leg_length_m"], what), _float(r["left_leg_length_m"], what),
        )
    return out


def list_subjects(data_dir: Path | None = None) -> list[str]:
    """Subject ids of the dataset, sorted."""
    return sorted(_load_subjects(Path(data_dir) if data_dir else default_data_dir()))


def _check_subjects(wanted: Sequence[str] | None, known: Iterable[str]) -> list[str] | None:
    if wanted is None:
        return None
    if isinstance(wanted, str):
        wanted = [wanted]
    known = sorted(known)
    unknown = [s for s in wanted if s not in known]
    if unknown:
        raise DataError(f"unknown subject(s) {', '.join(map(str, unknown))}; known subjects: {', '.join(known)}")
    return list(wanted)


def check_subjects(wanted: Sequence[str] | str, data_dir: str | Path | None = None) -> list[str]:
    """``wanted`` as a list if every id is a subject of the dataset, else DataError naming the known ones."""
    return _check_subjects(wanted, list_subjects(data_dir)) or []


def validate_cycle(cycle: GaitCycle) -> None:
    """Raise DataError unless every canonical channel is present, 1-D, 101 points and finite."""
    missing = [c for c in CHANNELS if c not in cycle.channels]
    if missing:
        raise DataError(f"cycle {cycle.key} lacks channel(s) {', '.join(missing)}")
    for name in CHANNELS:
        x = np.asarray(cycle.channels[name])
        if x.shape != (CYCLE_POINTS,):
            raise DataError(f"cycle {cycle.key}, channel {name}: shape {x.shape}, expected ({CYCLE_POINTS},)")
        if not np.all(np.isfinite(x)):
            raise DataError(f"cycle {cycle.key}, channel {name}: contains NaN or infinite values")
    scalars = {"speed_m_s": cycle.speed_m_s, "duration_s": cycle.duration_s, "mass_kg": cycle.mass_kg,
               "height_m": cycle.height_m, "leg_length_m": cycle.leg_length_m}
    bad = [k for k, v in scalars.items() if not (np.isfinite(v) and v > 0)]
    if bad:
        raise DataError(f"cycle {cycle.key}: {', '.join(bad)} must be finite and positive")


@functools.lru_cache(maxsize=8)
def _parse_cycles(path: str, mtime_ns: int, subjects_key: tuple) -> tuple[GaitCycle, ...]:
    csv_path = Path(path)
    rows = _read_csv(csv_path)
    ids = ("subject", "trial", "condition", "side", "speed_m_s", "cycle_duration_s", "cycle_pct")
    _require_columns(rows, ids + tuple(src for src, _, _ in _SOURCE_COLUMNS.values()), csv_path)
    subjects = dict(subjects_key)
    groups: dict[tuple[str, str, str], list[dict[str, str]]] = {}
    for r in rows:
        groups.setdefault((r["subject"], r["trial"], r["side"]), []).append(r)
    return tuple(_make_cycle(key, group, subjects) for key, group in groups.items())


def _make_cycle(key: tuple[str, str, str], rows: list[dict[str, str]], subjects: dict[str, _Subject]) -> GaitCycle:
    name = "/".join(key)
    subject, trial, side = key
    if len(rows) != CYCLE_POINTS:
        raise DataError(f"cycle {name} has {len(rows)} points in cycles_101.csv, expected {CYCLE_POINTS}")
    pct = [_float(r["cycle_pct"], f"cycle {name}, cycle_pct") for r in rows]
    if pct != [float(i) for i in range(CYCLE_POINTS)]:
        raise DataError(f"cycle {name}: cycle_pct is not 0, 1, ..., 100 in order")
    if subject not in subjects:
        raise DataError(f"cycle {name}: subject {subject} is missing from subjects.csv")
    info = subjects[subject]
    channels = {
        canon: _readonly((_float(r[src], f"cycle {name}, {src}") for r in rows), sign)
        for canon, (src, _, sign) in _SOURCE_COLUMNS.items()
    }
    cycle = GaitCycle(
        subject=subject, trial=trial, condition=rows[0]["condition"], side=side,
        speed_m_s=_float(rows[0]["speed_m_s"], f"cycle {name}, speed_m_s"),
        duration_s=_float(rows[0]["cycle_duration_s"], f"cycle {name}, cycle_duration_s"),
        mass_kg=info.mass_kg, height_m=info.height_m, leg_length_m=info.leg(side),
        channels=MappingProxyType(channels),
    )
    validate_cycle(cycle)
    return cycle


def load_cycles(subjects: Sequence[str] | None = None, data_dir: Path | None = None) -> list[GaitCycle]:
    """All gait cycles of the dataset (or of ``subjects``), in file order (subject, trial, side)."""
    data_dir = Path(data_dir) if data_dir else default_data_dir()
    info = _load_subjects(data_dir)
    wanted = _check_subjects(subjects, info)
    path = data_dir / "cycles_101.csv"
    try:
        mtime = path.stat().st_mtime_ns
    except FileNotFoundError:
        raise DataError(f"data file not found: {path}; check data_dir (default: the bundled dataset)") from None
    cycles = _parse_cycles(str(path), mtime, tuple(sorted(info.items())))
    if wanted is None:
        return list(cycles)
    return [c for c in cycles if c.subject in set(wanted)]


def _load_events(data_dir: Path, subject: str, trial: str) -> dict[str, CycleEvents]:
    path = data_dir / "events.csv"
    rows = _read_csv(path)
    _require_columns(rows, ("subject", "trial", "side", "foot_strike1_s", "foot_off_s", "foot_strike2_s"), path)
    events = {}
    for r in rows:
        if r["subject"] == subject and r["trial"] == trial:
            what = f"events.csv, {subject}/{trial}/{r['side']}"
            events[r["side"]] = CycleEvents(
                _float(r["foot_strike1_s"], what), _float(r["foot_off_s"], what), _float(r["foot_strike2_s"], what)
            )
    return events


def _find_trial(data_dir: Path, subject: str, condition: str) -> str:
    path = data_dir / "events.csv"
    rows = _read_csv(path)
    _require_columns(rows, ("subject", "trial", "condition"), path)
    trials = sorted({r["trial"] for r in rows if r["subject"] == subject and r["condition"] == condition})
    if not trials:
        raise DataError(f"subject {subject} has no {condition} trial; conditions are {', '.join(CONDITIONS)}")
    return trials[0]


def load_trial_timeseries(subject: str, condition: str, data_dir: Path | None = None) -> TrialTimeseries:
    """The whole 100 Hz trial of ``subject`` in ``condition`` ('C4' or 'C5'), both legs."""
    data_dir = Path(data_dir) if data_dir else default_data_dir()
    info = _load_subjects(data_dir)
    _check_subjects([subject], info)
    trial = _find_trial(data_dir, subject, condition)
    path = data_dir / "timeseries" / f"{subject}_{trial}.csv"
    rows = _read_csv(path)
    columns = {s: {c: tmpl.format(s=s) for c, (_, tmpl, _) in _SOURCE_COLUMNS.items()} for s in SIDES}
    _require_columns(rows, ["time_s"] + [col for side in columns.values() for col in side.values()], path)

    def column(col: str, sign: float = 1.0) -> np.ndarray:
        arr = _readonly((_float(r[col], f"{path.name}, {col}") for r in rows), sign)
        if not np.all(np.isfinite(arr)):
            raise DataError(f"{path.name}, column {col}: contains NaN or infinite values")
        return arr

    channels = {
        s: MappingProxyType({c: column(col, _SOURCE_COLUMNS[c][2]) for c, col in columns[s].items()}) for s in SIDES
    }
    subj = info[subject]
    return TrialTimeseries(
        subject=subject, trial=trial, condition=condition, time_s=column("time_s"),
        channels=MappingProxyType(channels), events=MappingProxyType(_load_events(data_dir, subject, trial)),
        mass_kg=subj.mass_kg, height_m=subj.height_m,
        leg_length_m=MappingProxyType({s: subj.leg(s) for s in SIDES}),
    )
