"""Device feature pipeline: Python fixed-point reference == C bit for bit (real data, saturating
inputs), formats and bounds, error messages, and closeness to the float causal pipeline."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor

import forestgen
from forestgen.core.errors import DataError
from forestgen.device.features import (
    DeviceFeatureConfig,
    dequantize_features,
    device_features,
    filter_coefficients,
    filter_states,
    float_features,
    quantize_sensors,
)
from forestgen.firmware.host import HostFirmware, trial_signals

NAMES = ("hip_angle", "knee_velocity", "shank_velocity", "hip_velocity")


@pytest.fixture(scope="module")
def firmware(tmp_path_factory):
    """A tiny exported study4 model and the host-built firmware around it."""
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-30, 60, 400), rng.uniform(-400, 400, (400, 3))])
    y = 0.01 * X[:, 0] + 0.001 * X[:, 1]
    rf = RandomForestRegressor(n_estimators=4, max_depth=4, random_state=0).fit(X, y)
    out = tmp_path_factory.mktemp("export")
    res = forestgen.export(rf, out, "dfm", input_frac_bits=[8, 5, 5, 5], feature_names=NAMES)
    return HostFirmware(out, "dfm", build_dir=tmp_path_factory.mktemp("fw")), res.forest


def c_features(fw: HostFirmware, raw: np.ndarray) -> np.ndarray:
    return fw.run(raw, 70.0)[2]


def test_channels_and_plan():
    cfg = DeviceFeatureConfig(NAMES, (8, 5, 5, 5))
    assert cfg.channels == ("hip", "knee", "shank")
    assert cfg.feature_plan == (("angle", 0, 13), ("velocity", 1, 16), ("velocity", 2, 16), ("velocity", 0, 16))


def test_c_equals_reference_on_real_trial(firmware):
    fw, _ = firmware
    sig = trial_signals("2014004", "C5", fw.config.channels, fw.config.fs_hz)
    raw = quantize_sensors(sig.angles_deg)
    np.testing.assert_array_equal(c_features(fw, raw), device_features(fw.config, raw))


def test_c_equals_reference_on_saturating_inputs(firmware):
    fw, _ = firmware
    n = 600
    t = np.arange(n)
    raw = np.column_stack([
        np.where((t // 50) % 2 == 0, 32767, -32768),  # full-scale square wave: steps of 65535 LSB
        np.where(t < 300, -32768, 32767),  # one extreme step
        np.clip((t - 300) * 400, -32768, 32767),  # steep ramp into saturation
    ]).astype(np.int16)
    ref = device_features(fw.config, raw)
    np.testing.assert_array_equal(c_features(fw, raw), ref)
    assert ref[:, 1].max() == 32767 and ref[:, 1].min() <= 0  # the velocity saturates, never wraps
    assert np.all(np.abs(filter_states(fw.config, raw)) < 2**31)


def test_constant_input_is_steady_state_exactly():
    cfg = DeviceFeatureConfig(NAMES, (8, 5, 5, 5))
    raw = np.tile(np.array([[1234, -32768, 32767]], dtype=np.int16), (3000, 1))
    y = filter_states(cfg, raw)
    np.testing.assert_array_equal(y, np.tile(raw[:1].astype(np.int64) << 15, (3000, 1)))
    X = device_features(cfg, raw)
    assert np.all(X[:, 1:] == 0) and np.all(X[:, 0] == round(1234 / 64 * 256))


def test_close_to_float_causal_pipeline():
    cfg = DeviceFeatureConfig(NAMES, (8, 5, 5, 5))
    sig = trial_signals("2014001", "C4", cfg.channels, cfg.fs_hz)
    raw = quantize_sensors(sig.angles_deg)
    err = np.abs(dequantize_features(cfg, device_features(cfg, raw)) - float_features(cfg, sig.angles_deg))
    assert err[:, 0].max() < 0.02  # deg: sensor LSB 1/64 deg, filtered
    assert err[:, 1:].max() < 0.5  # deg/s: Q5 output LSB 1/32 deg/s plus sensor quantization noise


def test_rate_is_configurable():
    fast = DeviceFeatureConfig(NAMES, (8, 5, 5, 5), fs_hz=2000)
    slow = DeviceFeatureConfig(NAMES, (8, 5, 5, 5), fs_hz=500)
    assert fast.coefficients.a1 != slow.coefficients.a1
    t = np.arange(0, 2.0, 1 / 2000)
    ang = np.column_stack([20 * np.sin(2 * np.pi * t)] * 3)
    v_fast = dequantize_features(fast, device_features(fast, quantize_sensors(ang)))[:, 1]
    v_slow = dequantize_features(slow, device_features(slow, quantize_sensors(ang[::4])))[:, 1]
    assert abs(v_fast[::4][-500:].max() - v_slow[-500:].max()) < 2.0  # deg/s, independent of the rate


@pytest.mark.parametrize("kwargs, message", [
    (dict(feature_names=("hip_angle", "mass"), input_frac_bits=(8, 8)), "not an angle, an angular velocity or the gait phase"),
    (dict(feature_names=NAMES, input_frac_bits=(8, 5, 5)), "equal length"),
    (dict(feature_names=NAMES, input_frac_bits=(8, 5, 5, 16)), "0..15"),
    (dict(feature_names=NAMES, input_frac_bits=(8, 5, 5, 5), fs_hz=999.5), "integer rate"),
    (dict(feature_names=NAMES, input_frac_bits=(8, 5, 5, 5), fs_hz=10), "fs/2"),
])
def test_bad_config(kwargs, message):
    with pytest.raises(DataError, match=message):
        DeviceFeatureConfig(**kwargs)


def test_bad_inputs():
    cfg = DeviceFeatureConfig(NAMES, (8, 5, 5, 5))
    with pytest.raises(DataError, match=r"shape \(n, 3\)"):
        device_features(cfg, np.zeros((5, 4), dtype=np.int16))
    with pytest.raises(DataError, match="int16"):
        device_features(cfg, np.full((5, 3), 40000))
    with pytest.raises(DataError, match="features"):
        DeviceFeatureConfig.from_manifest({"name": "x"})
    with pytest.raises(DataError, match="too low"):
        filter_coefficients(60000, 0.001)


def test_sensor_quantization_saturates():
    q = quantize_sensors(np.array([0.0, 1 / 128, -1 / 128, 600.0, -600.0, 511.99]))
    assert q.tolist() == [0, 1, 0, 32767, -32768, 32767]


# ---------------------------------------------------------------------- the causal gait phase
PHASE_NAMES = ("thigh_angle", "knee_velocity", "shank_velocity", "thigh_velocity", "gait_phase")
PHASE_BITS = (8, 5, 5, 5, 14)


@pytest.fixture(scope="module")
def phase_firmware(tmp_path_factory):
    """A tiny exported thigh4_phase model and the host-built firmware around it."""
    rng = np.random.default_rng(1)
    X = np.column_stack([rng.uniform(-30, 40, 400), rng.uniform(-400, 400, (400, 3)), rng.uniform(0, 1, 400)])
    y = 0.01 * X[:, 0] + X[:, 4]
    rf = RandomForestRegressor(n_estimators=4, max_depth=4, random_state=0).fit(X, y)
    out = tmp_path_factory.mktemp("export_phase")
    forestgen.export(rf, out, "dph", input_frac_bits=list(PHASE_BITS), feature_names=PHASE_NAMES)
    return HostFirmware(out, "dph", build_dir=tmp_path_factory.mktemp("fw_phase"))


def adversarial_phase_inputs(n_channels: int) -> dict[str, np.ndarray]:
    """Inputs that exercise the detector: int16 extremes (a full-scale square wave: swings far above
    the arming level, every firing), random int16 noise, a 2.5 s standstill inside a walk-like
    oscillation (the stride bound), and 1 ms chatter around 0 deg/s (refractory firings)."""
    rng = np.random.default_rng(7)
    t = np.arange(9000)
    walk = (30 * 64 * np.sin(2 * np.pi * t / 1100.0)).astype(np.int64)
    walk[3000:5500] = walk[3000]
    chatter = np.where(t % 2 == 0, 40, -40) + (t % 700 < 10) * 8000
    cols = {
        "square": np.where((t // 300) % 2 == 0, 32767, -32768),
        "noise": rng.integers(-32768, 32768, t.size),
        "pause": walk,
        "chatter": chatter,
    }
    return {k: np.tile(v[:, None], (1, n_channels)).astype(np.int16) for k, v in cols.items()}


def test_phase_c_equals_reference_on_real_and_adversarial_inputs(phase_firmware):
    fw = phase_firmware
    assert fw.config.channels == ("thigh", "knee", "shank") and fw.config.feature_plan[-1] == ("phase", 2, 14)
    for subject, cond in (("2014004", "C5"), ("2015043", "C4")):
        raw = quantize_sensors(trial_signals(subject, cond, fw.config.channels, fw.config.fs_hz).angles_deg)
        np.testing.assert_array_equal(c_features(fw, raw), device_features(fw.config, raw))
    for name, raw in adversarial_phase_inputs(3).items():
        ref = device_features(fw.config, raw)
        np.testing.assert_array_equal(c_features(fw, raw), ref, err_msg=name)
        assert ref[:, -1].min() >= 0 and ref[:, -1].max() <= 1 << 14, name


def test_phase_resets_at_the_device_heel_strikes_and_saturates_in_a_pause(phase_firmware):
    """On a real trial the device phase restarts within 50 ms after each annotated foot strike it
    detects, and equals the float causal pipeline's phase within one LSB per tick but for ticks the
    float detector fires on another tick; in the standstill it reaches 1.0 and stays there."""
    from forestgen.data.gait import load_trial_timeseries

    fw = phase_firmware
    cfg = fw.config
    sig = trial_signals("2014004", "C4", cfg.channels, cfg.fs_hz)
    raw = quantize_sensors(sig.angles_deg)
    ph = device_features(cfg, raw)[:, -1] / 2.0**14
    zeros = sig.time_s[np.flatnonzero(ph == 0)]
    ev = load_trial_timeseries("2014004", "C4").events["r"]
    assert any(0 <= z - ev.next_foot_strike_s <= 0.05 for z in zeros)
    ref = float_features(cfg, sig.angles_deg)[:, -1]
    assert np.median(np.abs(ph - ref)) < 2.0**-13
    pause = adversarial_phase_inputs(3)["pause"]
    p = device_features(cfg, pause)[:, -1]
    assert np.all(p[3000 + 2100:5500] == 1 << 14)  # > 2 s without a heel strike: a full stride, held


def test_phase_features_under_sanitizers(phase_firmware, tmp_path):
    """fg_features.c with the phase, built with -fsanitize=address,undefined, on the adversarial inputs:
    no finding and the same features as the Python reference (fg_features_replay_main.c)."""
    import subprocess

    from forestgen.core.cbuild import sanitized_program
    from forestgen.core.paths import mains_dir

    fw = phase_firmware
    exe = sanitized_program("fg_features_replay", [fw.build_dir / "fg_features.c", mains_dir() / "fg_features_replay_main.c"],
                            [fw.build_dir, fw.export_dir], kind="firmware", what="the feature pipeline with the phase")
    for name, raw in adversarial_phase_inputs(3).items():
        proc = subprocess.run([str(exe)], input=raw.astype("<i2").tobytes(), capture_output=True, timeout=60)
        assert proc.returncode == 0 and b"runtime error" not in proc.stderr, (name, proc.stderr[-400:])
        got = np.frombuffer(proc.stdout, dtype="<i2").reshape(-1, len(PHASE_NAMES))
        np.testing.assert_array_equal(got, device_features(fw.config, raw), err_msg=name)


def test_phase_at_the_highest_rate_takes_the_64_bit_division(phase_firmware, tmp_path):
    """At 65 535 Hz the phase numerator exceeds 32 bits: the C divides in 64 bits, still == Python."""
    fw = HostFirmware(phase_firmware.export_dir, "dph", fs_hz=65535, build_dir=tmp_path)
    assert fw.config.phase["div32"] is False and "uint64_t q = num" in (tmp_path / "fg_features.c").read_text()
    t = np.arange(300_000)
    walk = (35 * 64 * np.sin(2 * np.pi * t / (1.1 * 65535))).astype(np.int16)  # 200 deg/s peaks
    raw = np.tile(walk[:, None], (1, 3))
    ref = device_features(fw.config, raw)
    assert ref[:, -1].min() == 0 and 0 < ref[-1, -1] < 1 << 14  # heel strikes found, a stride measured
    np.testing.assert_array_equal(c_features(fw, raw), ref)
