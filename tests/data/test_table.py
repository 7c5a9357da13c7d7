"""Your own gait data (forestgen.data.table): the long-format table in LocoHub's naming, its checks, the
bundled example, and the protocol, export and device paths on it unchanged."""

import json

import numpy as np
import pytest

from forestgen.cli import main
from forestgen.core.errors import DataError
from forestgen.core.paths import datasets_dir
from forestgen.data.synthetic import make_synthetic_cycles
from forestgen.data.table import load_table, write_table

EXAMPLE = datasets_dir() / "example_table" / "cycles.csv"


def test_round_trip_units_and_the_ankle_moment_sign(tmp_path):
    cycles = make_synthetic_cycles(n_subjects=2, seed=4)
    path = write_table(cycles, tmp_path / "t.csv", points=150, decimals=6)
    header = path.read_text().splitlines()[0].split(",")
    assert "knee_flexion_angle_ipsi_rad" in header and "ankle_dorsiflexion_moment_ipsi_Nm_kg" in header
    first = dict(zip(header, path.read_text().splitlines()[75].split(",")))  # mid-cycle of the first cycle
    torque = np.interp(float(first["phase_ipsi"]), np.linspace(0, 100, 101), cycles[0].channels["ankle_torque"])
    assert float(first["ankle_dorsiflexion_moment_ipsi_Nm_kg"]) == pytest.approx(-torque, abs=1e-5)  # LocoHub: dorsiflexor +
    for points, tol in ((101, 1e-3), (150, 0.5)):  # exact but for the rounding; 101 → 150 → 101 points, linear
        back = load_table(write_table(cycles, tmp_path / "t.csv", points=points, decimals=6))
        assert [c.key for c in back] == [c.key for c in cycles]
        for a, b in zip(cycles, back):
            assert (b.duration_s, b.speed_m_s, b.condition, b.mass_kg) == (a.duration_s, a.speed_m_s, a.condition, a.mass_kg)
            for ch in ("hip", "knee", "ankle", "thigh", "shank", "ankle_torque"):
                np.testing.assert_allclose(b.channels[ch], a.channels[ch], atol=tol)  # deg (from rad), N·m/kg


def test_time_index_side_names_and_subjects(tmp_path):
    t = np.linspace(0.2, 1.3, 40)
    lines = ["subject,trial,side,speed_m_s,time_s,shank_sagittal_angle_ipsi_deg,ankle_dorsiflexion_moment_ipsi_Nm_kg"]
    for subj, side in (("A", "left"), ("B", "Right")):
        lines += [f"{subj},w1,{side},1.2,{v:.4f},{10 * np.sin(v):.4f},{-np.cos(v):.4f}" for v in t]
    (tmp_path / "t.csv").write_text("\n".join(lines) + "\n")
    cycles = load_table(tmp_path / "t.csv")
    assert [(c.subject, c.side, c.condition) for c in cycles] == [("A", "l", "w1"), ("B", "r", "w1")]
    assert cycles[0].duration_s == pytest.approx(1.1) and np.isnan(cycles[0].mass_kg)
    np.testing.assert_allclose(cycles[0].channels["ankle_torque"], np.cos(np.linspace(0.2, 1.3, 101)), atol=1e-3)
    assert [c.subject for c in load_table(tmp_path / "t.csv", ["B"])] == ["B"]
    with pytest.raises(DataError, match="unknown subject"):
        load_table(tmp_path / "t.csv", ["C"])


@pytest.mark.parametrize("edit, match", [
    (lambda h, r: (h.replace("speed_m_s,", ""), [x.split(",", 1)[0] + "," + ",".join(x.split(",")[5:]) for x in r]),
     "missing column"),
    (lambda h, r: (h, [r[1], r[0], *r[2:]]), "increase strictly"),
    (lambda h, r: (h, [r[0].replace(",r,", ",x,"), *r[1:]]), "side 'x'"),
    (lambda h, r: (h, [r[0].replace("1.15", "1.2", 1), *r[1:]]), "differs within the cycle"),
    (lambda h, r: (h, r[:5]), "needs at least 10"),
    (lambda h, r: (h, [r[0].replace("0.0,", "nan,", 1), *r[1:]]), "not finite"),
])
def test_bad_tables_say_what_is_wrong(tmp_path, edit, match):
    lines = EXAMPLE.read_text().splitlines()
    head, rows = edit(lines[0], lines[1:102])
    (tmp_path / "bad.csv").write_text("\n".join([head, *rows]) + "\n")
    with pytest.raises(DataError, match=match):
        load_table(tmp_path / "bad.csv")


def test_the_example_table():
    cycles = load_table(EXAMPLE)
    assert len(cycles) == 16 and sorted({c.subject for c in cycles}) == ["S00", "S01", "S02", "S03"]
    assert {c.condition for c in cycles} == {"C4", "C5"} and {c.side for c in cycles} == {"r", "l"}


def test_protocol_export_and_device_paths_on_the_example_table(tmp_path, capsys):
    """The same commands as on the bundled data, with --data: the protocol (side-by-side block
    included), train → export → verify (C == Python on the table's rows), and the exported model with
    the device's fixed-point features over the table's cycles streamed at 1 kHz (C == Python)."""
    from forestgen.device.features import quantize_sensors
    from forestgen.firmware.host import HostFirmware, cycle_stream, loop_reference

    out = tmp_path / "ev"
    small = ["--n-estimators", "5", "--max-depth", "4", "--update-n-estimators", "4", "--update-max-depth", "4"]
    assert main(["evaluate", "--data", str(EXAMPLE), "--out", str(out), "--policies", "always=threshold:1.0",
                 "--no-cross-speed", "--jobs", "1", "--quiet", *small]) == 0
    res = json.loads((out / "protocol.json").read_text())
    assert res["data"] == str(EXAMPLE) and res["subjects"] == ["S00", "S01", "S02", "S03"]
    assert len(res["summary"]["side_by_side"]["primary"]) == 8 and f"data: {EXAMPLE}" in capsys.readouterr().out
    model = tmp_path / "m.npz"
    assert main(["train", "--data", str(EXAMPLE), "--exclude-subjects", "S00", "--feature-set", "thigh4_phase",
                 "--n-estimators", "5", "--max-depth", "4", "--quiet", "--out", str(model)]) == 0
    exp = tmp_path / "exp"
    assert main(["export", str(model), "--out", str(exp), "--name", "ank"]) == 0
    assert main(["verify", str(exp), "--data", str(EXAMPLE), "--subject", "S00", "--random", "200", "--quiet"]) == 0
    assert "real rows: 800 (thigh4_phase, causal, S00)" in capsys.readouterr().out
    fw = HostFirmware(exp, "ank", build_dir=tmp_path / "fw")
    from forestgen.codegen.export import load_export

    sig = cycle_stream([c for c in load_table(EXAMPLE, ["S00"]) if c.condition == "C4"], fw.config.channels, 1000)
    raw = quantize_sensors(sig.angles_deg)
    tr = fw.trace(raw, sig.mass_kg)
    ref, nm, X, _ = loop_reference(fw.config, fw.envelope, raw, sig.mass_kg, load_export(exp))
    np.testing.assert_array_equal(tr.features, X)
    np.testing.assert_array_equal(tr.torque, ref.command)
    np.testing.assert_array_equal(tr.torque_nm, nm)
    assert X[:, -1].min() == 0  # the device found heel strikes in the streamed cycles
