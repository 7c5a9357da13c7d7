"""firmware_sim: the control loop on the host (cffi) over a real trial, loop mechanics, M4 build."""

from __future__ import annotations


import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor

import forestgen
from forestgen.device_features import quantize_sensors
from forestgen.errors import DataError
from forestgen.firmware import HostFirmware, build_firmware_image, replay_trial, torque_nm_reference, trial_signals
from forestgen.target import Emulator


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from forestgen.data import load_cycles
    from forestgen.features import FeatureConfig, build_dataset

    ds = build_dataset(load_cycles(), FeatureConfig("study4"))
    train = ds.groups != "2014001"
    rf = RandomForestRegressor(n_estimators=10, max_depth=6, random_state=0, n_jobs=1).fit(ds.X[train], ds.y[train])
    out = tmp_path_factory.mktemp("export")
    res = forestgen.export(rf, out, "fwm", X_train=ds.X[train], feature_names=ds.config.names)
    return out, res.forest


@pytest.fixture(scope="module")
def host(model, tmp_path_factory):
    return HostFirmware(model[0], "fwm", build_dir=tmp_path_factory.mktemp("fw"))


def test_replay_real_trial_is_bit_exact(host, model):
    rep = replay_trial(host, model[1], "2014001", "C4", "r")
    assert rep.features_bit_exact and rep.torque_bit_exact and rep.torque_nm_bit_exact
    assert rep.n_samples > 1000 and rep.fs_hz == 1000
    assert rep.torque_rmse_cycle < 0.4 and rep.torque_r2_cycle > 0.5  # held-out subject, small forest
    assert np.all(rep.feature_rms_error[1:] < 0.2)


def test_torque_in_newton_metres(host, model):
    sig = trial_signals("2014001", "C4", host.config.channels, 1000)
    raw = quantize_sensors(sig.angles_deg)[:400]
    kg, nm, _ = host.run(raw, 80.0)
    np.testing.assert_array_equal(nm, torque_nm_reference(kg, 80.0))
    big = np.abs(kg) > 200
    assert big.any() and np.allclose(nm[big] / kg[big], 80.0, rtol=0.01)


def test_loop_counts_overruns_and_idles(host):
    lib, ffi = host.lib, host.ffi
    host.init(70.0)
    raw, nm = ffi.new("int16_t[3]", [0, 0, 0]), ffi.new("int32_t *")
    assert lib.fg_control_poll(raw, nm) == 0  # no tick, no step
    for _ in range(3):
        lib.fg_control_tick()
    assert lib.fg_control_pending() == 3
    assert lib.fg_control_poll(raw, nm) == 1 and lib.fg_control_overruns() == 2
    assert lib.fg_control_pending() == 0


def test_bad_mass_and_sensor_saturation(host):
    with pytest.raises(DataError, match="outside 1..500 kg"):
        host.init(0.5)
    assert [host.lib.fg_sensor_saturate(v) for v in (40000, -40000, 123)] == [32767, -32768, 123]
    with pytest.raises(DataError, match=r"shape \(n, 3\)"):
        host.run(np.zeros((4, 2), dtype=np.int16), 70.0)


def test_unknown_subject(host, model):
    with pytest.raises(DataError):
        replay_trial(host, model[1], "nobody")


@pytest.mark.target
def test_m4_firmware_matches_host(host, model, tmp_path):
    img = build_firmware_image(model[0], "fwm", out_dir=tmp_path)
    assert img.memory.in_flash(img.symbol("fg_control_step").address)
    assert img.ram_bytes < 8192 and img.flash_bytes < 4 * model[1].n_nodes + 8192
    sig = trial_signals("2014001", "C4", host.config.channels, 1000)
    raw = quantize_sensors(sig.angles_deg)[:60]
    kg_host, _, _ = host.run(raw, 70.0)
    em = Emulator(img, "fg_control_step", input_symbol="fg_firmware_raw")
    kg_m4 = [em.call(row)[0] for row in raw]  # state persists in the image's RAM across calls
    np.testing.assert_array_equal(kg_m4, kg_host)


def test_cli_firmware(model, capsys):
    from forestgen.cli import main

    assert main(["firmware", str(model[0]), "--subject", "2014001"]) == 0
    out = capsys.readouterr().out
    assert "features == Python fixed-point reference: True; torque == predict_q: True" in out
    assert "RMSE" in out
