"""firmware_sim: the control loop on the host (cffi) over a real trial, loop mechanics, M4 build."""

from __future__ import annotations

import numpy as np
import pytest

from forestgen.core.errors import DataError
from forestgen.device.envelope import TorqueEnvelope, envelope_reference, mass_q16, torque_nm_q
from forestgen.device.features import quantize_sensors
from forestgen.firmware.host import (
    HostFirmware,
    build_firmware_image,
    loop_reference,
    replay_trial,
    torque_nm_reference,
    trial_signals,
)
from forestgen.target import Emulator

from helpers import base_and_bad_update


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return base_and_bad_update(tmp_path_factory.mktemp("export"), tmp_path_factory.mktemp("update"), "fwm", "upd")


@pytest.fixture(scope="module")
def guarded(model, tmp_path_factory):
    """The loop with the bad update model installed (fg_control_set_model)."""
    return HostFirmware(model[0], "fwm", build_dir=tmp_path_factory.mktemp("fwu"), update_dir=model[2],
                        update_name="upd")


@pytest.fixture(scope="module")
def host(model, tmp_path_factory):
    return HostFirmware(model[0], "fwm", build_dir=tmp_path_factory.mktemp("fw"))


def test_replay_real_trial_is_bit_exact(host, model):
    rep = replay_trial(host, model[1], "2014001", "C4", "r")
    assert rep.features_bit_exact and rep.model_bit_exact and rep.torque_bit_exact and rep.torque_nm_bit_exact
    assert rep.range_clips == 0 and not rep.fallback  # the base model never leaves its own leaf range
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
    assert "features == Python fixed-point reference: True; torque == predict_q: True; command == envelope reference: True" in out
    assert "0 range clips" in out and "fallback False" in out
    assert "RMSE" in out


def test_write_features_from_the_model_alone(model, tmp_path, capsys):
    """--write-features without --subject: the same fg_features.h/.c as after a replay, from the manifest."""
    from forestgen.cli import main

    assert main(["firmware", str(model[0]), "--write-features", str(tmp_path / "alone"), "--allow-zero-phase"]) == 0
    assert "no trial replayed" in capsys.readouterr().out
    assert main(["firmware", str(model[0]), "--subject", "2014001", "--write-features", str(tmp_path / "replay"),
                 "--allow-zero-phase"]) == 0
    for f in ("fg_features.h", "fg_features.c"):
        assert (tmp_path / "alone" / f).read_text() == (tmp_path / "replay" / f).read_text()
    assert "FG_MODEL_TABLES_CRC32" in (tmp_path / "alone" / "fg_features.h").read_text()


def test_envelope_clips_slews_and_falls_back_to_base(guarded, model):
    """A bad update jumps out of the envelope: the command is clipped and slew-limited, the watchdog
    latches the base model, and the C equals the Python reference step for step (and its counters)."""
    env = guarded.envelope
    sig = trial_signals("2014001", "C4", guarded.config.channels, 1000)
    raw = quantize_sensors(sig.angles_deg)
    tr = guarded.trace(raw, sig.mass_kg)
    ref, nm_ref, _, _ = loop_reference(guarded.config, guarded.envelope, raw, sig.mass_kg, model[1], model[3])
    np.testing.assert_array_equal(tr.model_output, ref.model_output)
    np.testing.assert_array_equal(tr.torque, ref.command)
    np.testing.assert_array_equal(tr.torque_nm, nm_ref)
    assert (tr.stats["range_clips"], tr.stats["slew_clips"], tr.stats["window_faults"], tr.stats["fallback"],
            tr.stats["fallback_step"]) == (ref.range_clips, ref.slew_clips, ref.window_faults, 1, ref.fallback_step)
    k = tr.stats["fallback_step"]  # steps 1..k ran the update, k+1.. the base
    assert env.fault_limit < k < len(raw) - 100
    X = guarded.trace(raw, sig.mass_kg).features
    upd_y, base_y = model[3].predict_q(X), model[1].predict_q(X)
    np.testing.assert_array_equal(tr.model_output[:k], upd_y[:k])
    np.testing.assert_array_equal(tr.model_output[k:], base_y[k:])
    assert upd_y[:k].max() > env.torque_max and tr.stats["range_clips"] > env.fault_limit  # it did leave the range
    assert tr.torque.max() <= env.torque_max and tr.torque.min() >= env.torque_min
    assert np.abs(np.diff(tr.torque.astype(np.int64), prepend=0)).max() == env.slew_max
    assert tr.stats["slew_clips"] > 0


@pytest.mark.parametrize("window,limit", [(1, 0), (4, 2), (32, 31)])
def test_envelope_watchdog_window_matches_reference(guarded, model, window, limit):
    env = guarded.envelope
    guarded.envelope = TorqueEnvelope(env.torque_min, env.torque_max // 2, env.slew_max, window, limit)
    try:
        sig = trial_signals("2014001", "C4", guarded.config.channels, 1000)
        raw = quantize_sensors(sig.angles_deg)[:1500]
        tr = guarded.trace(raw, sig.mass_kg)
        ref, _, _, _ = loop_reference(guarded.config, guarded.envelope, raw, sig.mass_kg, model[1], model[3])
    finally:
        guarded.envelope = env
    np.testing.assert_array_equal(tr.torque, ref.command)
    assert (tr.stats["fallback"], tr.stats["fallback_step"], tr.stats["window_faults"]) == \
        (int(ref.fallback), ref.fallback_step, ref.window_faults)
    assert ref.fallback


def test_envelope_reference_window_semantics():
    env = TorqueEnvelope(-100, 100, 1000, fault_window=32, fault_limit=16)
    base = np.zeros(200, dtype=np.int64)
    alternating = np.where(np.arange(200) % 2 == 0, 500, 0)  # 16 of every 32 steps out of range: never more
    r = envelope_reference(env, base, alternating)
    assert not r.fallback and r.range_clips == 100 and r.window_faults == 16
    burst = np.where(np.arange(200) >= 50, -500, 0)  # out of range from step 51 on: the 17th trips
    r = envelope_reference(env, base, burst)
    assert r.fallback and r.fallback_step == 50 + 17 and np.all(r.model_output[67:] == 0)
    assert r.command.min() == -100 and r.slew_clips == 0


def test_envelope_refuses_bad_limits(host):
    lib, ffi = host.lib, host.ffi
    host.init(70.0)
    good = ffi.new("fg_envelope_t *")
    lib.fg_control_envelope(good)
    assert lib.fg_control_set_envelope(good) == 0
    e = host.envelope
    for bad in ([1, 10, 1, 32, 16], [-10, -1, 1, 32, 16], [-10, 10, 0, 32, 16], [-10, 10, 1, 0, 0],
                [-10, 10, 1, 33, 16], [-10, 10, 1, 8, 8], [-(2**30), 10, 1, 8, 0], [-10, 2**30, 1, 8, 0], [-10, 10, 2**30, 8, 0]):
        assert lib.fg_control_set_envelope(ffi.new("fg_envelope_t *", bad)) == -1, bad
        with pytest.raises(DataError):
            TorqueEnvelope(*bad)
    assert lib.fg_control_set_envelope(ffi.NULL) == -1
    kept = ffi.new("fg_envelope_t *")
    lib.fg_control_envelope(kept)
    assert (kept.torque_min, kept.torque_max, kept.slew_max) == (e.torque_min, e.torque_max, e.slew_max)


def test_manifest_carries_the_envelope(model, host):
    import json

    env = json.loads((model[0] / "fwm.json").read_text())["torque_envelope"]
    lo, hi = model[1].leaf_range()
    assert (env["min_q"], env["max_q"]) == (min(lo, 0), max(hi, 0)) and env["slew_per_s"] == 40.0
    assert host.envelope.slew_max == -(-env["slew_q_per_s"] // 1000)
    header = (host.build_dir / "fg_features.h").read_text()
    assert f"#define FG_ENVELOPE_TORQUE_MAX ({hi})" in header and "#define FG_ENVELOPE_FAULT_LIMIT 16u" in header


def test_newton_metres_multiply_shift_equals_reference(host):
    """fg_mass_q16 for every gram 1..500 kg, fg_torque_nm at the extremes of every mass decade."""
    lib = host.lib
    grams = np.arange(1000, 500_001)
    c_mass = np.array([lib.fg_mass_q16(int(g)) for g in grams[::7]])
    np.testing.assert_array_equal(c_mass, [mass_q16(int(g)) for g in grams[::7]])
    assert mass_q16(70_000) == 70 * 65536 and lib.fg_mass_q16(600_000) == mass_q16(500_000)
    t = np.array([-(2**31), -(2**31) + 1, -(2**30), -32769, -32768, -1, 0, 1, 32767, 2**30, 2**31 - 1]
                 + list(np.random.default_rng(0).integers(-(2**31), 2**31, 200)), dtype=np.int64)
    for g in (1000, 1001, 69_999, 70_000, 123_457, 500_000):
        m = mass_q16(g)
        c = np.array([lib.fg_torque_nm(int(v), m) for v in t])
        np.testing.assert_array_equal(c, torque_nm_q(t, g))
        small = np.abs(t) < 2**20  # no saturation: within 1/2 + |t|·2^-17 of the exact t·g/1000
        assert np.all(np.abs(c[small] - t[small] * g / 1000) <= 0.5 + np.abs(t[small]) * 2.0**-17 + 1e-9)
    assert lib.fg_torque_nm(2**31 - 1, mass_q16(500_000)) == 2**31 - 1
    assert lib.fg_torque_nm(-(2**31), mass_q16(500_000)) == -(2**31)


@pytest.mark.target
def test_m4_tick_has_no_64bit_division(model, tmp_path):
    img = build_firmware_image(model[0], "fwm", out_dir=tmp_path)
    helpers = [n for n in img.symbols if "div" in n.lower() and n.startswith("__")]
    assert "fg_control_step" in img.symbols and "fg_torque_nm" in img.symbols
    assert not [n for n in helpers if "ldiv" in n or "uldiv" in n or "divdi" in n], helpers


@pytest.mark.target
def test_bench_harness_survives_lto(model, tmp_path):
    """-flto sees the whole program: the harness must keep an out-of-line NAME_predict that computes."""
    from forestgen.core.paths import mains_dir
    from forestgen.target.image import build_image

    img = build_image([model[0] / "fwm.c", mains_dir() / "fg_bench_main.c"], tmp_path, include_dirs=[model[0]],
                      extra_cflags=["-flto"], name="lto",
                      defines={"FG_MODEL_HEADER": '"fwm.h"', "FG_MODEL_PREDICT": "fwm_predict",
                               "FG_MODEL_N_FEATURES": "FWM_N_FEATURES"})
    assert img.symbol("fwm_predict").size > 16 and img.symbol("fwm_seg0_nodes").size == 4 * model[1].tables[0].nodes.size
    rows = np.random.default_rng(1).integers(-3000, 3000, (20, model[1].n_features)).astype(np.int16)
    em = Emulator(img, "fwm_predict", input_symbol="fg_bench_input")
    got = [em.call(r) for r in rows]
    np.testing.assert_array_equal([g[0] for g in got], model[1].predict_q(rows))
    assert min(g[1].instructions for g in got) > 10 * model[1].n_trees  # it walks the trees, nothing folded


def test_envelope_under_sanitizers(host, tmp_path):
    """The widest envelope, 500 kg, int16-extreme samples, an update that outputs the int32 extremes:
    invariants hold on every step and ASan/UBSan find nothing (fg_control_sanitize_main.c)."""
    import subprocess

    from forestgen.core.cbuild import sanitized_program
    from forestgen.core.paths import firmware_dir, mains_dir

    fw = firmware_dir()
    exe = sanitized_program("fg_control_stress", [host.build_dir / "fg_features.c", fw / "fg_control.c",
                                                  host.export_dir / "fwm.c", mains_dir() / "fg_control_sanitize_main.c"],
                            [host.build_dir, host.export_dir, fw], kind="firmware", what="the control loop")
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "steps 20000" in proc.stdout and "fallback 1" in proc.stdout and "runtime error" not in proc.stderr


# ------------------------------------------------ do-no-harm bound, sensor plausibility, the latch


def test_do_no_harm_bound_holds_an_update_within_delta_of_the_base(guarded, model):
    """An update trained on 1.5x the torque runs in the loop: every command stays within delta of the base
    segment's output (unless the slew limit holds it back), the clamp is counted, C == the Python
    reference step for step; with the bound off (2^30 - 1) nothing is clamped."""
    from forestgen.device.envelope import LIMIT_MAX

    sig = trial_signals("2014001", "C4", guarded.config.channels, 1000)
    raw = quantize_sensors(sig.angles_deg)[:2500]
    env = guarded.envelope
    assert 0 < env.delta < LIMIT_MAX  # the manifest's default
    tr = guarded.trace(raw, sig.mass_kg)
    ref, _, X, _ = loop_reference(guarded.config, env, raw, sig.mass_kg, model[1], model[3])
    np.testing.assert_array_equal(tr.torque, ref.command)
    np.testing.assert_array_equal(tr.base_output, model[1].predict_q_base(X))
    assert tr.stats["delta_clips"] == ref.delta_clips > 100
    k = tr.stats["fallback_step"] or len(raw)
    upd, base = tr.model_output[:k].astype(int), tr.base_output[:k].astype(int)
    assert np.abs(upd - base).max() > 2 * env.delta  # the update wanted far more than the bound
    held = np.clip(upd, base - env.delta, base + env.delta)
    free = np.abs(np.diff(tr.torque[:k].astype(int), prepend=0)) < env.slew_max  # the slew limit did not bind
    assert np.array_equal(tr.torque[:k][free], np.clip(held, env.torque_min, env.torque_max)[free])
    guarded.envelope = TorqueEnvelope(env.torque_min, env.torque_max, env.slew_max, env.fault_window, env.fault_limit,
                                      LIMIT_MAX)
    try:
        off = guarded.trace(raw, sig.mass_kg)
        ref_off, _, _, _ = loop_reference(guarded.config, guarded.envelope, raw, sig.mass_kg, model[1], model[3])
    finally:
        guarded.envelope = env
    assert off.stats["delta_clips"] == ref_off.delta_clips == 0
    np.testing.assert_array_equal(off.torque, ref_off.command)
    assert not np.array_equal(off.torque, tr.torque)


def _faulty(raw: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
    """The trial with three sensor faults (ticks): channel 0 at INT16_MIN (stuck at the rail) for 300
    ticks, a 20 deg spike on channel 1 for one tick, channel 2 frozen at a plausible value for 400 ticks."""
    bad = raw.copy()
    bad[1000:1300, 0] = -32768
    bad[1800, 1] += 20 * 64
    bad[2500:2900, 2] = bad[2500, 2]
    return bad, {"rail": 1000, "spike": 1800, "frozen": 2500}


def test_sensor_plausibility_counts_each_fault_forces_the_safe_state_and_latches(host, model):
    """Stuck at the rail (range), a spike (rate, on it and back) and a frozen channel while the others move
    (stuck, after stuck_ticks): each counted, its cause and channel recorded, the command driven to 0 while
    the sample is implausible, the fallback latched (the safe model: the base segment) for the rest; C ==
    the Python reference (plausibility_reference, envelope_reference) at every step."""
    from forestgen.device.personalise import walking_stream
    from forestgen.device.plausibility import CAUSE_RANGE, CAUSE_RATE, CAUSE_STUCK, plausibility_reference

    walk = walking_stream("2014001", host.config)  # real gait, 5 780 ticks
    raw = walk.raw[:3200]
    clean = plausibility_reference(host.plausibility, walk.raw)
    assert not clean.causes.any()  # real gait is plausible
    bad, at = _faulty(raw)
    pl = plausibility_reference(host.plausibility, bad)
    tr = host.trace(bad, walk.mass_kg)
    ref, _, _, _ = loop_reference(host.config, host.envelope, bad, walk.mass_kg, model[1], None, host.plausibility)
    np.testing.assert_array_equal(tr.torque, ref.command)
    st = tr.stats
    assert (st["range_faults"], st["rate_faults"], st["stuck_faults"], st["fault_channels"]) == \
        (pl.range_faults, pl.rate_faults, pl.stuck_faults, pl.fault_channels)
    # rate: into and out of the rail, the spike and back, out of the frozen value; stuck: the rail (300 ticks)
    # and the frozen channel (400), each after stuck_ticks
    n = host.plausibility.stuck_ticks
    assert pl.range_faults == 300 and pl.rate_faults == 5 and pl.fault_channels == 0b111
    assert pl.stuck_faults == (300 - n) + (400 - n) and list(pl.channel_steps) == [301, 2, 400 - n + 1]
    assert st["fallback"] == 1 and st["fallback_step"] == at["rail"] + 1
    assert st["fallback_cause"] == CAUSE_RANGE | CAUSE_RATE | CAUSE_STUCK == ref.fallback_cause
    assert np.all(pl.causes[1000:1300] & CAUSE_RANGE) and pl.causes[1800] & CAUSE_RATE
    # the safe state: no torque while implausible (reached through the slew limit), the base segment afterwards
    assert np.all(tr.torque[1100:1300] == 0) and np.all(tr.torque[2500 + n + 50 : 2900] == 0) and tr.torque[1400] != 0
    np.testing.assert_array_equal(tr.model_output[1300:], tr.base_output[1300:])


def test_the_latch_is_cleared_only_by_the_clinic_reset_not_by_a_new_model(guarded):
    """fg_control_set_model (what the device does when it installs a trial) and fg_control_set_envelope no
    longer clear the latched fallback; fg_control_latch restores a persisted one before the first step;
    only fg_control_clear_latch clears it."""
    from forestgen.device.plausibility import CAUSE_STUCK

    lib, ffi = guarded.lib, guarded.ffi
    sig = trial_signals("2014001", "C4", guarded.config.channels, 1000)
    raw = quantize_sensors(sig.angles_deg)[:50]
    guarded.init(sig.mass_kg)
    lib.fg_control_latch(CAUSE_STUCK)  # restored from the persistent record
    nm = ffi.new("int32_t *")
    buf = ffi.new(f"int16_t[{raw.shape[1]}]")
    for row in raw[:10]:
        buf[0 : raw.shape[1]] = row.tolist()
        lib.fg_control_tick()
        lib.fg_control_poll(buf, nm)
    lib.fg_control_set_model(lib.fg_control_update_predict, ffi.NULL)
    env = ffi.new("fg_envelope_t *")
    lib.fg_control_envelope(env)
    assert lib.fg_control_set_envelope(env) == 0
    st = guarded.stats()
    assert st["fallback"] == 1 and st["fallback_cause"] == CAUSE_STUCK and st["fallback_step"] == 0
    assert st["model_output"] == st["base_output"]  # the safe model ran, not the update
    lib.fg_control_clear_latch()
    assert guarded.stats()["fallback"] == 0


def test_plausibility_refuses_bad_limits(host):
    from forestgen.device.plausibility import Plausibility

    lib, ffi = host.lib, host.ffi
    pl = host.plausibility
    n = pl.n_channels
    goods = dict(raw_min=pl.raw_min, raw_max=pl.raw_max, rate_max=pl.rate_max, stuck_ticks=pl.stuck_ticks)
    for bad in (dict(raw_min=(10,) * n, raw_max=(9,) * n), dict(rate_max=(0,) * n), dict(stuck_ticks=1),
                dict(stuck_ticks=0)):
        fields = {**goods, **bad}
        c = ffi.new("fg_plausibility_t *", {k: list(v) if isinstance(v, tuple) else v for k, v in fields.items()})
        assert lib.fg_control_set_plausibility(c) == -1, bad
        with pytest.raises(DataError):
            Plausibility(**fields)
    assert lib.fg_control_set_plausibility(ffi.NULL) == -1
    for bad in ([-10, 10, 1, 8, 0, -1], [-10, 10, 1, 8, 0, 2**30]):
        assert lib.fg_control_set_envelope(ffi.new("fg_envelope_t *", bad)) == -1, bad
        with pytest.raises(DataError):
            TorqueEnvelope(*bad)
