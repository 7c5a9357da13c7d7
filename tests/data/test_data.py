"""Loader of the bundled Schreiber 2019 data, and the synthetic generator."""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

from forestgen.core.errors import DataError, ForestgenError
from forestgen.data.gait import (
    CHANNELS,
    GaitCycle,
    default_data_dir,
    list_subjects,
    load_cycles,
    load_trial_timeseries,
    validate_cycle,
)
from forestgen.data.synthetic import make_synthetic_cycles

SOURCE = default_data_dir()


def _source_rows(subject: str, trial: str, side: str) -> list[dict[str, str]]:
    with open(SOURCE / "cycles_101.csv", newline="") as fh:
        return [r for r in csv.DictReader(fh) if (r["subject"], r["trial"], r["side"]) == (subject, trial, side)]


@pytest.fixture
def data_copy(tmp_path: Path):
    """A writable copy of the dataset's tables; returns (folder, header, rows) of cycles_101.csv."""
    for name in ("subjects.csv", "events.csv"):
        shutil.copyfile(SOURCE / name, tmp_path / name)
    with open(SOURCE / "cycles_101.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    return tmp_path, rows[0], rows[1:304]  # three cycles


def _write(folder: Path, header: list[str], rows: list[list[str]]) -> None:
    with open(folder / "cycles_101.csv", "w", newline="") as fh:
        csv.writer(fh).writerows([header] + rows)


def test_all_cycles_load_with_canonical_channels():
    cycles = load_cycles()
    assert len(cycles) == 72
    assert len({c.key for c in cycles}) == 72
    assert len(list_subjects()) == 18 and len({c.subject for c in cycles}) == 18
    for c in cycles:
        assert set(c.channels) == set(CHANNELS)
        assert all(a.shape == (101,) and a.dtype == np.float64 for a in c.channels.values())
    assert {c.condition for c in cycles} == {"C4", "C5"} and {c.side for c in cycles} == {"r", "l"}


def test_ankle_torque_is_plantar_flexion_positive_and_other_signs_kept():
    cycle = next(c for c in load_cycles(["2014004"]) if c.trial == "C5_01" and c.side == "l")
    rows = _source_rows("2014004", "C5_01", "l")
    source_moment = np.array([float(r["ankle_dorsiflexion_moment_Nm_kg"]) for r in rows])
    np.testing.assert_array_equal(cycle.channels["ankle_torque"], -source_moment)
    np.testing.assert_array_equal(cycle.channels["knee_moment"], [float(r["knee_flexion_moment_Nm_kg"]) for r in rows])
    np.testing.assert_array_equal(cycle.channels["hip"], [float(r["hip_flexion_deg"]) for r in rows])
    peaks = np.array([c.channels["ankle_torque"].max() for c in load_cycles()])
    where = np.array([np.argmax(c.channels["ankle_torque"]) for c in load_cycles()])
    assert 1.1 < peaks.min() and peaks.max() < 2.1  # README: 1.15–2.02 N·m/kg
    assert 40 <= where.min() and where.max() <= 56  # README: 45–52 % of the stride


def test_anthropometrics_use_the_leg_of_the_side():
    right, left = (next(c for c in load_cycles(["2014004"]) if c.side == s) for s in ("r", "l"))
    assert (right.leg_length_m, left.leg_length_m) == (0.829, 0.848)
    assert right.mass_kg == 72.5 and right.height_m == 1.77
    assert right.key.startswith("2014004/") and right.key.endswith("/r")


def test_arrays_are_read_only_and_files_cached():
    first, second = load_cycles(), load_cycles()
    assert first[0] is second[0]
    with pytest.raises(ValueError):
        first[0].channels["ankle_torque"][0] = 0.0
    with pytest.raises(TypeError):
        first[0].channels["new"] = np.zeros(101)


def test_subject_selection_and_unknown_subject():
    cycles = load_cycles(["2015043", "2014001"])
    assert {c.subject for c in cycles} == {"2015043", "2014001"} and len(cycles) == 8
    with pytest.raises(DataError, match=r"unknown subject\(s\) 9999999; known subjects: 2014001, 2014004"):
        load_cycles(["9999999"])
    with pytest.raises(DataError, match="known subjects"):
        load_trial_timeseries("9999999", "C4")


def test_timeseries_matches_the_cycle_table():
    ts = load_trial_timeseries("2014001", "C5")
    assert ts.trial == "C5_01" and ts.mass_kg == 67
    assert np.allclose(np.diff(ts.time_s), 0.01)
    cycle = next(c for c in load_cycles(["2014001"]) if c.trial == "C5_01" and c.side == "r")
    sl = ts.cycle_slice("r")
    t = ts.time_s[sl]
    assert t[0] == pytest.approx(ts.events["r"].foot_strike_s) and t[-1] == pytest.approx(ts.events["r"].next_foot_strike_s)
    assert ts.events["r"].duration_s == pytest.approx(cycle.duration_s)
    grid = np.linspace(t[0], t[-1], 101)
    for name in ("ankle_torque", "knee", "shank", "pelvis_tilt"):
        np.testing.assert_allclose(np.interp(grid, t, ts.channels["r"][name][sl]), cycle.channels[name], atol=2e-3)
    with pytest.raises(DataError, match="no C3 trial"):
        load_trial_timeseries("2014001", "C3")


def test_nan_in_a_channel(data_copy):
    folder, header, rows = data_copy
    rows[150][header.index("knee_flexion_deg")] = "nan"
    _write(folder, header, rows)
    with pytest.raises(DataError, match=r"cycle 2014001/C4_05/l, channel knee: contains NaN"):
        load_cycles(data_dir=folder)


def test_cycle_of_wrong_length(data_copy):
    folder, header, rows = data_copy
    _write(folder, header, rows[:250])
    with pytest.raises(DataError, match=r"has 48 points in cycles_101.csv, expected 101"):
        load_cycles(data_dir=folder)


def test_missing_column_and_missing_file(data_copy, tmp_path):
    folder, header, rows = data_copy
    col = header.index("vgrf_N_kg")
    _write(folder, header[:col] + header[col + 1:], [r[:col] + r[col + 1:] for r in rows])
    with pytest.raises(DataError, match="cycles_101.csv lacks column.*vgrf_N_kg"):
        load_cycles(data_dir=folder)
    (folder / "cycles_101.csv").unlink()
    with pytest.raises(DataError, match="data file not found: .*cycles_101.csv"):
        load_cycles(data_dir=folder)
    with pytest.raises(DataError, match="not found: .*subjects.csv"):
        list_subjects(tmp_path / "nowhere")


def test_edited_file_is_reparsed(data_copy):
    folder, header, rows = data_copy
    _write(folder, header, rows)
    assert len(load_cycles(data_dir=folder)) == 3
    _write(folder, header, rows[:202])
    assert len(load_cycles(data_dir=folder)) == 2


def _with_channels(cycle: GaitCycle, **changes) -> GaitCycle:
    channels = dict(cycle.channels)
    for k, v in changes.items():
        if v is None:
            del channels[k]
        else:
            channels[k] = v
    return GaitCycle(**{**cycle.__dict__, "channels": channels})


def test_validate_cycle_errors():
    cycle = load_cycles(["2014007"])[0]
    validate_cycle(cycle)
    with pytest.raises(DataError, match="lacks channel.*vgrf"):
        validate_cycle(_with_channels(cycle, vgrf=None))
    with pytest.raises(DataError, match=r"channel hip: shape \(100,\)"):
        validate_cycle(_with_channels(cycle, hip=np.zeros(100)))
    with pytest.raises(DataError, match="channel shank: contains NaN"):
        validate_cycle(_with_channels(cycle, shank=np.r_[np.zeros(100), np.inf]))
    with pytest.raises(DataError, match="duration_s must be finite and positive"):
        validate_cycle(GaitCycle(**{**cycle.__dict__, "duration_s": 0.0}))
    assert issubclass(DataError, ForestgenError)


def test_synthetic_is_seeded_and_gait_like():
    a, b, c = make_synthetic_cycles(seed=3), make_synthetic_cycles(seed=3), make_synthetic_cycles(seed=4)
    assert len(a) == 24 and len({x.key for x in a}) == 24
    assert all(np.array_equal(x.channels["knee"], y.channels["knee"]) for x, y in zip(a, b))
    assert not np.array_equal(a[0].channels["knee"], c[0].channels["knee"])
    stack = {ch: np.array([x.channels[ch] for x in a]) for ch in ("hip", "knee", "shank", "ankle_torque")}
    assert -30 < stack["hip"].min() < -15 and 15 < stack["hip"].max() < 30
    assert stack["knee"].min() > -3 and 55 < stack["knee"].max() < 70
    assert stack["shank"].min() < -40
    assert 1.3 < stack["ankle_torque"].max(1).mean() < 1.7 and 45 <= np.median(stack["ankle_torque"].argmax(1)) <= 56
    assert np.abs(np.diff(stack["ankle_torque"], axis=1)).max() < 0.3  # real data: max 0.26 per % (steep push-off)
    x = a[0].channels
    np.testing.assert_allclose(x["thigh"], x["pelvis_tilt"] + x["hip"])
    fast = np.mean([y.channels["ankle_torque"].max() for y in a if y.condition == "C5"])
    slow = np.mean([y.channels["ankle_torque"].max() for y in a if y.condition == "C4"])
    assert fast > slow  # speed effect
    assert len({round(y.channels["pelvis_tilt"].mean()) for y in a if y.side == "r" and y.condition == "C4"}) > 1


def test_synthetic_bad_arguments():
    with pytest.raises(DataError, match="n_subjects must be at least 1"):
        make_synthetic_cycles(n_subjects=0)
    with pytest.raises(DataError, match="unknown condition/side C9"):
        make_synthetic_cycles(conditions=("C9",))
    assert len(make_synthetic_cycles(n_subjects=2, conditions=("C4",), sides=("l",))) == 2
