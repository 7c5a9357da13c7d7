"""Sensor plausibility of the firmware loop (``firmware_sim/fg_control.c``, step 2) and its exact Python
reference.

Every control step checks each raw sensor channel (int16, Q9.6 deg): **range** (the sample inside
``[raw_min, raw_max]``), **rate** (``|raw - previous raw| <= rate_max``, from the second step on) and
**stuck** (unchanged for ``stuck_ticks`` steps while another channel changed within them: the gait goes
on). Any fault latches the loop's fallback (the safe model, the base segment alone; the cause recorded)
and drives that step's command to 0 (docs/personalise.md "Sensor plausibility").

Defaults from the bundled data (:func:`default_plausibility`): the range is each channel's angle range over
all bundled cycles widened by one span on each side (:data:`RANGE_MARGIN`: postures outside walking, such as
sitting with the thigh near 90 deg, stay plausible; a sensor at an int16 extreme does not), the rate
:data:`RATE_MARGIN` times the largest angular speed of the bundled cycles, per step at the loop rate, and
the stuck window :data:`STUCK_S` (the longest unchanged run of a channel while walking, at 1 kHz, is 38 ms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from ..core.errors import DataError
from ..data.gait import load_cycles
from .features import SENSOR_FRAC_BITS

CAUSE_ENVELOPE, CAUSE_RANGE, CAUSE_RATE, CAUSE_STUCK = 1, 2, 4, 8  # FG_CAUSE_* (fg_control.h)
CAUSES = {CAUSE_ENVELOPE: "envelope", CAUSE_RANGE: "range", CAUSE_RATE: "rate", CAUSE_STUCK: "stuck"}
RANGE_MARGIN = 1.0  # spans of the bundled angle range added on each side
RATE_MARGIN = 3.0  # times the bundled cycles' largest angular speed
STUCK_S = 0.25  # a channel unchanged this long while another one moves is stuck


def cause_names(bits: int) -> list[str]:
    """The FG_CAUSE_* bits as names (``["range", "stuck"]``)."""
    return [name for bit, name in CAUSES.items() if int(bits) & bit]


@dataclass(frozen=True)
class Plausibility:
    """``fg_plausibility_t``: per raw channel (Q9.6 deg) the range, the largest change per step, and the
    stuck window in steps (the rules of ``fg_control_set_plausibility``)."""

    raw_min: tuple[int, ...]
    raw_max: tuple[int, ...]
    rate_max: tuple[int, ...]
    stuck_ticks: int
    source: str = "given"

    def __post_init__(self) -> None:
        n = len(self.raw_min)
        ok = (n >= 1 and len(self.raw_max) == n == len(self.rate_max) and 2 <= self.stuck_ticks <= 65535
              and all(-32768 <= lo <= hi <= 32767 for lo, hi in zip(self.raw_min, self.raw_max))
              and all(1 <= r <= 65535 for r in self.rate_max))
        if not ok:
            raise DataError("invalid sensor plausibility: per channel raw_min <= raw_max (int16), rate_max in "
                            "1..65535 per step, stuck_ticks in 2..65535")

    @property
    def n_channels(self) -> int:
        return len(self.raw_min)

    def c_fields(self) -> dict[str, Any]:
        """The ``fg_plausibility_t`` initialiser (cffi)."""
        return {"raw_min": list(self.raw_min), "raw_max": list(self.raw_max), "rate_max": list(self.rate_max),
                "stuck_ticks": int(self.stuck_ticks)}

    def template(self, fs_hz: int) -> dict[str, Any]:
        """What ``fg_features.h.j2`` prints (the values and their physical units)."""
        deg = 2.0**-SENSOR_FRAC_BITS
        return {"raw_min": [str(v) for v in self.raw_min], "raw_max": [str(v) for v in self.raw_max],
                "rate_max": [f"{v}u" for v in self.rate_max], "stuck_ticks": int(self.stuck_ticks),
                "raw_min_deg": [f"{v * deg:.1f}" for v in self.raw_min],
                "raw_max_deg": [f"{v * deg:.1f}" for v in self.raw_max],
                "rate_max_deg_s": [f"{v * deg * fs_hz:.0f}" for v in self.rate_max], "source": self.source}

    def manifest(self, channels: Sequence[str], fs_hz: int) -> dict[str, Any]:
        """JSON record (units spelled out) for review pages and reports."""
        deg = 2.0**-SENSOR_FRAC_BITS
        return {"channels": list(channels), "raw_min_deg": [v * deg for v in self.raw_min],
                "raw_max_deg": [v * deg for v in self.raw_max],
                "rate_max_deg_s": [v * deg * fs_hz for v in self.rate_max],
                "stuck_ms": self.stuck_ticks * 1000.0 / fs_hz, "source": self.source}


def default_plausibility(channels: Sequence[str], fs_hz: int = 1000) -> Plausibility:
    """Defaults for the raw ``channels`` at ``fs_hz`` from every bundled cycle (see the module doc)."""
    cycles = load_cycles()
    lo, hi, rate = [], [], []
    for ch in channels:
        if ch not in cycles[0].channels:
            raise DataError(f"no bundled angle data for sensor channel {ch!r}")
        angle = np.concatenate([np.asarray(c.channels[ch], float) for c in cycles])
        speed = max(float(np.max(np.abs(np.diff(np.asarray(c.channels[ch], float))))) * (len(c.channels[ch]) - 1)
                    / c.duration_s for c in cycles)  # deg/s, 101 points per cycle
        span = float(angle.max() - angle.min())
        q = 2.0**SENSOR_FRAC_BITS
        lo.append(int(max(-32768, math.floor((angle.min() - RANGE_MARGIN * span) * q))))
        hi.append(int(min(32767, math.ceil((angle.max() + RANGE_MARGIN * span) * q))))
        rate.append(int(min(65535, math.ceil(RATE_MARGIN * speed * q / fs_hz))))
    return Plausibility(tuple(lo), tuple(hi), tuple(rate), max(2, int(round(STUCK_S * fs_hz))),
                        source=f"bundled cycles: angle range ± {RANGE_MARGIN:g} span, {RATE_MARGIN:g} × the largest "
                               f"angular speed, stuck after {STUCK_S * 1000:g} ms")


@dataclass(frozen=True)
class PlausibilityTrace:
    """Per step the FG_CAUSE_* bits of the raw samples (0: plausible) and ``fg_envelope_stats_t``'s counters."""

    causes: np.ndarray  # uint8 per step
    range_faults: int
    rate_faults: int
    stuck_faults: int
    fault_channels: int  # bit c: channel c implausible in some step
    channel_steps: np.ndarray  # steps each channel was implausible (a report; not a C counter)


def plausibility_reference(pl: Plausibility, raw: np.ndarray) -> PlausibilityTrace:
    """Exact model of ``fg_plausibility_step`` from ``fg_control_init`` over raw samples (steps × channels)."""
    raw = np.asarray(raw, dtype=np.int64)
    if raw.ndim != 2 or raw.shape[1] != pl.n_channels:
        raise DataError(f"raw samples must have shape (n, {pl.n_channels}), got {raw.shape}")
    lo, hi, rate = (np.asarray(v, np.int64) for v in (pl.raw_min, pl.raw_max, pl.rate_max))
    n = raw.shape[0]
    out_range = (raw < lo) | (raw > hi)
    d = np.diff(raw, axis=0, prepend=raw[:1])
    out_rate = np.abs(d) > rate
    out_rate[0] = False  # the first step has no previous sample
    changed = d != 0
    changed[0] = True
    same = np.zeros_like(raw)
    run = np.zeros(pl.n_channels, np.int64)
    for k in range(n):  # steps since the channel last changed, saturating at stuck_ticks
        run = np.where(changed[k], 0, np.minimum(run + 1, pl.stuck_ticks))
        same[k] = run
    moving = same < pl.stuck_ticks
    others = (moving.sum(axis=1, keepdims=True) - moving) > 0
    stuck = ~moving & others
    causes = (CAUSE_RANGE * out_range.any(axis=1) | CAUSE_RATE * out_rate.any(axis=1)
              | CAUSE_STUCK * stuck.any(axis=1)).astype(np.uint8)
    bad = out_range | out_rate | stuck
    bits = int(np.bitwise_or.reduce((bad * (1 << np.arange(pl.n_channels))).max(axis=0))) if n else 0
    return PlausibilityTrace(causes, int(out_range.any(axis=1).sum()), int(out_rate.any(axis=1).sum()),
                             int(stuck.any(axis=1).sum()), bits, bad.sum(axis=0))


__all__ = ["Plausibility", "PlausibilityTrace", "default_plausibility", "plausibility_reference", "cause_names",
           "CAUSES", "CAUSE_ENVELOPE", "CAUSE_RANGE", "CAUSE_RATE", "CAUSE_STUCK"]
