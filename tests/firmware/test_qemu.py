"""The example firmware as a bring-up: builds for every board with gcc and clang, out of tree, required
hooks, safe stop; runs on qemu mps2-an386 over a real recording bit-exact with the Python reference
(command stream, N·m, envelope counters), and a predict-only image over adversarial rows."""

from __future__ import annotations

import os
import shutil
import subprocess

import numpy as np
import pytest

import forestgen
from forestgen.codegen.export import read_manifest
from forestgen.codegen.harness import adversarial_rows
from forestgen.core.errors import ToolchainError
from forestgen.device.envelope import TorqueEnvelope
from forestgen.device.features import DeviceFeatureConfig, quantize_sensors
from forestgen.firmware.host import loop_reference, trial_signals
from forestgen.core.paths import example_dir
from forestgen.firmware.qemu import build_example, qemu_predict, qemu_replay, stage_model
from forestgen.target.boards import board, board_names
from forestgen.update.provision import Provision

from helpers import base_and_bad_update

pytestmark = pytest.mark.target


def need(tool: str) -> None:
    """Skip without ``tool`` (install.sh installs it), fail under CI=true."""
    if shutil.which(tool) is None:
        msg = f"{tool} not found; install.sh installs it (apt-get install {tool})"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return base_and_bad_update(tmp_path_factory.mktemp("qbase"), tmp_path_factory.mktemp("qupd"), "qm", "qupd",
                               n_trees=8)


@pytest.fixture(scope="module")
def recording(models):
    manifest = read_manifest(models[0], "qm")
    cfg = DeviceFeatureConfig.from_manifest(manifest, 1000, 6.0)
    sig = trial_signals("2014001", "C4", cfg.channels, 1000)
    return cfg, TorqueEnvelope.from_manifest(manifest, 1000), quantize_sensors(sig.angles_deg), sig.mass_kg


@pytest.mark.parametrize("update", [False, True], ids=["base", "bad-update"])
def test_qemu_firmware_replays_recording_bit_exact(models, recording, tmp_path, update):
    need("qemu-system-arm")
    cfg, env, raw, mass = recording
    kw = dict(update_dir=models[2], update_name="qupd") if update else {}
    tr = qemu_replay(models[0], "qm", raw, int(round(mass * 1000)), tmp_path, **kw)
    assert tr.exit_code == 0 and tr.stats["steps"] == len(raw) and tr.stats["overruns"] == 0
    ref, nm, _, _ = loop_reference(cfg, env, raw, mass, models[1], models[3] if update else None)
    np.testing.assert_array_equal(tr.model_output, ref.model_output)
    np.testing.assert_array_equal(tr.torque, ref.command)
    np.testing.assert_array_equal(tr.torque_nm, nm)
    assert [tr.stats[k] for k in ("range_clips", "slew_clips", "window_faults", "fallback", "fallback_step")] == \
        [ref.range_clips, ref.slew_clips, ref.window_faults, int(ref.fallback), ref.fallback_step]
    assert ref.fallback == update and ref.slew_clips > 0


def test_qemu_predict_adversarial_rows(models, recording, tmp_path):
    need("qemu-system-arm")
    cfg, _, raw, _ = recording
    from forestgen.device.features import device_features

    fp = models[1]
    rows = adversarial_rows(fp, device_features(cfg, raw)[::40])
    rng = np.random.default_rng(0)
    rows = np.concatenate([rows, rng.integers(-32768, 32768, (200, fp.n_features)),
                           np.array([[-32768, 32767] * 2, [32767, -32768] * 2])]).astype(np.int16)
    y = qemu_predict(models[0], "qm", rows, tmp_path)
    assert y.shape == (len(rows),) and len(rows) > 500
    assert int(np.sum(y != fp.predict_q(rows))) == 0


def test_qemu_safe_stop_when_init_fails(models, recording, tmp_path):
    """Body mass 0 g: fg_control_init fails, main stops safely (torque 0, motor disabled: exit code 2)."""
    need("qemu-system-arm")
    raw = recording[2][:10]
    tr = qemu_replay(models[0], "qm", raw, 0, tmp_path)
    assert tr.exit_code == 2 and tr.stats == {}


@pytest.mark.parametrize("compiler", ["gcc", "clang"])
def test_example_builds_for_every_board_out_of_tree(models, tmp_path, compiler):
    if compiler == "clang":
        need("clang")
    model_dir = stage_model(models[0], "qm", tmp_path / "model")
    data = tmp_path / "fg_replay_data.c"
    data.write_text("#include <stdint.h>\nconst uint32_t fg_replay_n = 1u;\nconst int16_t fg_replay_samples[3];\n"
                    "int32_t fg_replay_trace[10];\n")
    before = subprocess.run(["git", "status", "--porcelain", "--ignored"], cwd=example_dir(), capture_output=True,
                            text=True).stdout
    for name in board_names():
        b = board(name)
        elf = build_example(model_dir, "qm", tmp_path / name, name, compiler, REPLAY_DATA=data)
        syms = subprocess.run(["arm-none-eabi-nm", "-S", str(elf)], capture_output=True, text=True).stdout
        table = [ln.split() for ln in syms.splitlines() if ln.endswith(" fg_vector_table")]
        assert int(table[0][1], 16) == 4 * (16 + b.device_irqs), name
        assert "__aeabi_ldivmod" not in syms and "__aeabi_uldivmod" not in syms and " memcpy" not in syms
        stack = [ln.split() for ln in syms.splitlines() if ln.endswith(" _estack")][0]
        if b.memory.stack_in_ccm:
            assert 0x10000000 < int(stack[0], 16) <= 0x10010000  # the stack lives in the CCM RAM
        if b.family == "stm32f4":  # the clinic's update path on the board's flash driver links too
            clinic = build_example(model_dir, "qm", tmp_path / f"{name}_clinic", name, compiler, CLINIC=1)
            syms = subprocess.run(["arm-none-eabi-nm", str(clinic)], capture_output=True, text=True).stdout
            assert " fg_flash_erase" in syms and " fg_ab_verify_step" in syms and " fg_update_poll" in syms
            addr = {ln.split()[-1]: int(ln.split()[0], 16) for ln in syms.splitlines() if len(ln.split()) == 3}
            end = addr["_sidata"] + addr["_edata"] - addr["_sdata"]  # the load image: below the update region
            assert end <= {"stm32f429": 0x08100000}.get(name, 0x08040000), (name, hex(end))
    after = subprocess.run(["git", "status", "--porcelain", "--ignored"], cwd=example_dir(), capture_output=True,
                           text=True).stdout
    assert after == before  # nothing written inside the repository


def test_missing_board_hook_is_a_link_error(models, tmp_path):
    model_dir = stage_model(models[0], "qm", tmp_path / "model")
    hooks = tmp_path / "hooks.c"
    hooks.write_text('#include "fg_board.h"\nvoid fg_board_read_sensor(int16_t *raw) { (void)raw; }  /* misspelled */\n'
                     "void fg_board_read_sensor(int16_t *raw);\n"
                     "void fg_board_write_torque(int32_t t) { (void)t; }\nvoid fg_board_motor_disable(void) {}\n")
    with pytest.raises(ToolchainError, match="undefined reference to `fg_board_read_sensors'"):
        build_example(model_dir, "qm", tmp_path / "b", "stm32f407", HOOKS=hooks)
    with pytest.raises(ToolchainError, match="BOARD must be"):
        build_example(model_dir, "qm", tmp_path / "c", "stm32f999")


# ------------------------------------------------ the personalising firmware (-DFG_FIRMWARE_PERSONALISE)

PERS_UNIT = Provision.new()  # the unit of this run


@pytest.fixture(scope="module")
def pers_world(tmp_path_factory):
    """The task's test world (tests/device/test_personalise.py): a causal thigh4 base (10 trees, depth 6, 2014001
    held out) exported for the firmware, its normative table, the default task configuration and the
    subject's real walking stream (raw sensor samples and the device features computed from them)."""
    from forestgen.codegen.export import export_forest
    from forestgen.device import personalise as P
    from forestgen.device.features import DeviceFeatureConfig

    fp, table, X_ref, _ = P.held_out_base("2014001")
    d = tmp_path_factory.mktemp("pexp")
    export_forest(fp, d, "pm")
    stream = P.walking_stream("2014001", DeviceFeatureConfig.from_forest(fp))
    return {"fp": fp, "dir": d, "table": table, "cfg": P.default_config(fp, X_ref), "stream": stream}


def _pers_run(w, work, in_isr=False, raw=None, **kw):
    from forestgen.firmware.personalise_qemu import qemu_personalise

    s = w["stream"]
    return qemu_personalise(w["dir"], "pm", s.raw if raw is None else raw, int(round(s.mass_kg * 1000)), work,
                            w["cfg"], w["table"], PERS_UNIT, in_isr=in_isr, **kw)


def test_qemu_personalising_firmware_installs_and_confirms_with_no_late_tick(pers_world, tmp_path):
    """fg_firmware_main.c with -DFG_FIRMWARE_PERSONALISE on qemu over 5 780 ticks of real gait: the tick
    (control step on the task's model view, the sampler on the step's features, fg_pers_output) in the
    SysTick ISR, fg_pers_step in the background loop; the task installs its fit through the A/B loader
    and confirms it, 0 late ticks, the longest tick a small part of the period; the events, counters
    and the image in the slot are the Python specification's, and the model the tick ran is the base
    before the install and base + the fitted segment after the confirm."""
    from forestgen.device import personalise as P
    from forestgen.fixed.fixedpoint import FixedPointForest
    from forestgen.update.blob import BaseAbi

    need("qemu-system-arm")
    w, fp = pers_world, pers_world["fp"]
    X = w["stream"].X
    q = _pers_run(w, tmp_path)
    py = P.Personaliser(w["cfg"], fp.segments[:1], BaseAbi.from_forest(fp), w["table"], PERS_UNIT)
    ev = P.run_stream(py, X)
    tr = q.trace
    assert tr.exit_code == 0 and tr.stats["steps"] == len(X) and tr.stats["overruns"] == 0
    assert q.late == 0 and 0 < q.tick_max_counts < q.period_counts // 10
    assert [e for _, e in q.events] == [e for _, e in ev] == ["installed", "good", "good", "confirmed"]
    assert q.counters == py.counters and q.last_status == 0
    assert q.image == py.blobs[-1]  # the same node words, the same sealed image, validated by the loader
    k_inst, k_conf = q.events[0][0], q.events[-1][0]
    assert np.array_equal(tr.model_output[: k_inst - 1], fp.predict_q(X[: k_inst - 1]))
    after = FixedPointForest.from_words([fp.segments[0], py.log[0]["segment"]], fp.input_frac_bits, fp.leaf_frac_bits)
    assert np.array_equal(tr.model_output[k_conf:], after.predict_q(X[k_conf:]))
    assert not np.array_equal(tr.model_output[k_conf:], fp.predict_q(X[k_conf:]))
    assert tr.stats["fallback"] == 0 and np.array_equal(tr.torque_nm != 0, tr.torque != 0)
    assert q.unfed == 0 and q.latch == (0, 0)  # the background kept checking in; nothing latched


def test_qemu_personalising_firmware_with_the_task_in_the_tick_is_late(pers_world, tmp_path):
    """The negative control: the same image with fg_pers_step called from the SysTick ISR
    (PERS_IN_ISR=1) - the fit runs inside a tick and the next tick fires before it ends."""
    need("qemu-system-arm")
    q = _pers_run(pers_world, tmp_path, in_isr=True)
    assert q.counters["installed"] == 1 and q.late >= 1


@pytest.mark.parametrize("clinic", [False, True], ids=["base", "base+clinic"])
def test_qemu_personalising_firmware_starts_from_exactly_the_exported_model(pers_world, tmp_path, clinic):
    """One model per export: the personalising firmware boots the A/B layer with every segment of the export
    (FG_MODEL_SEGMENTS, FG_MODEL_N_SEGMENTS), so until the first install the tick runs exactly the exported
    model - with a clinic segment in the export too - and the command is the Python reference's (the
    do-no-harm bound around the base segment, range, slew)."""
    from forestgen.codegen.export import export_forest
    from forestgen.device import personalise as P
    from forestgen.device.envelope import TorqueEnvelope, envelope_reference
    from forestgen.device.features import DeviceFeatureConfig
    from forestgen.firmware.personalise_qemu import qemu_personalise
    from forestgen.fixed.fixedpoint import FixedPointForest
    from forestgen.update.blob import BaseAbi

    need("qemu-system-arm")
    w, fp = pers_world, pers_world["fp"]
    s = w["stream"]
    if clinic:  # a clinic's update of the base, fitted on another subject's cycle, compiled into the export
        other = P.walking_stream("2014004", DeviceFeatureConfig.from_forest(fp), repeats=1)
        rows = P.resample_q(other.X[other.heel_strikes[0] : other.heel_strikes[1] : 10])
        seg = P.Personaliser(w["cfg"], fp.segments[:1], BaseAbi.from_forest(fp), w["table"], PERS_UNIT).fit(
            rows, w["table"][0], 7)
        fp = FixedPointForest.from_words([fp.segments[0], seg], fp.input_frac_bits, fp.leaf_frac_bits,
                                         feature_names=fp.feature_names)
    d = tmp_path / "export"
    export_forest(fp, d, "pm")
    q = qemu_personalise(d, "pm", s.raw, int(round(s.mass_kg * 1000)), tmp_path / "run", w["cfg"], w["table"], PERS_UNIT)
    tr, X = q.trace, s.X
    k = q.events[0][0] - 1  # the first install publishes its view after this step
    assert q.events[0][1] == "installed" and k > 1000 and q.late == 0
    np.testing.assert_array_equal(tr.model_output[:k], fp.predict_q(X[:k]))
    env = TorqueEnvelope.from_manifest(__import__("json").loads((d / "pm.json").read_text()), 1000)
    ref = envelope_reference(env, fp.predict_q_base(X[:k]), fp.predict_q(X[:k]))
    np.testing.assert_array_equal(tr.torque[:k], ref.command)
    if clinic:  # the clinic segment did change the model, and the bound held it near the base
        assert not np.array_equal(fp.predict_q(X[:k]), fp.predict_q_base(X[:k])) and ref.delta_clips >= 0


def test_qemu_the_tick_feeds_the_watchdog_only_while_the_background_checks_in(pers_world, tmp_path):
    """With a check-in window of one tick, the ticks that run while the background loop is inside its long
    fg_pers_step (the fit and install) do not feed the watchdog; the feeds resume when it checks in again
    (the default window, 8 000 ticks, is longer than any step: 0 unfed ticks in the test above)."""
    from dataclasses import replace

    need("qemu-system-arm")
    w = dict(pers_world, cfg=replace(pers_world["cfg"], n_trees=30))  # an install of several ticks
    q = _pers_run(w, tmp_path, checkin_ticks=1)
    assert q.counters["installed"] == 1 and q.late == 0
    assert 0 < q.unfed < len(pers_world["stream"].raw) // 10


def test_qemu_a_stuck_sensor_latches_the_safe_model_persists_it_and_stops_personalisation(pers_world, tmp_path):
    """A sensor channel freezes at a plausible value while the others move (before the first install): the
    loop flags it stuck after stuck_ticks, drives the command to 0 while it lasts, latches the fallback (the
    base segment) - persisted in the latch record by the background loop - and the task uses no later cycle:
    nothing is fitted or installed. The commands are the Python reference's at every tick."""
    from forestgen.device.envelope import TorqueEnvelope, envelope_reference
    from forestgen.device.plausibility import CAUSE_RATE, CAUSE_STUCK, default_plausibility, plausibility_reference
    from forestgen.device.features import DeviceFeatureConfig

    need("qemu-system-arm")
    w, fp = pers_world, pers_world["fp"]
    raw = w["stream"].raw.copy()
    raw[500:900, 2] = raw[500, 2]
    q = _pers_run(w, tmp_path, raw=raw)
    cfg = DeviceFeatureConfig.from_forest(fp)
    pl = plausibility_reference(default_plausibility(cfg.channels), raw)
    assert pl.stuck_faults == 400 - default_plausibility(cfg.channels).stuck_ticks and pl.fault_channels == 0b100
    tr = q.trace
    assert tr.stats["stuck_faults"] == pl.stuck_faults and tr.stats["fallback_cause"] == CAUSE_STUCK | CAUSE_RATE
    assert q.latch == (1, CAUSE_STUCK | CAUSE_RATE)  # persisted by the background loop
    assert q.counters["installed"] == 0 and q.counters["fitted"] == 0 and q.latched_cycles >= 3
    env = TorqueEnvelope.from_manifest(__import__("json").loads((w["dir"] / "pm.json").read_text()), 1000)
    from forestgen.device.features import device_features

    Xr = device_features(cfg, raw)
    ref = envelope_reference(env, fp.predict_q_base(Xr), fp.predict_q(Xr), causes=pl.causes)
    np.testing.assert_array_equal(tr.torque, ref.command)
    assert np.all(tr.torque[850:900] == 0) and tr.stats["fallback_step"] == int(np.flatnonzero(pl.causes)[0]) + 1


# ------------------------------------------------ the fault path (fg_fault.c) and the attended restart

@pytest.mark.parametrize("kind", [1, 2, 3, 4, 5, 6, 7, 8, 9, 12])
def test_qemu_every_fault_disables_the_motor_first_and_no_torque_follows_the_reset(models, recording, tmp_path, kind):
    """A fault injected at step 100 of the replay (fg_board_replay.c -DFG_REPLAY_FAULT): the exception that
    catches it (HardFault, MemManage, BusFault, UsageFault, an unused IRQ, NMI; a stack overflow into the
    MPU guard; a hung loop by the watchdog's NMI; a bit flipped in the model's tables by the background
    CRC) calls fg_board_motor_disable within a few SysTick counts (40 ns each of qemu time; the watchdog:
    its 50 ms time-out; the CRC: within one pass over the tables), records itself and resets; the next
    boot sees FG_RESET_FAULT and runs 300 steps with the motor never enabled and no nonzero torque written."""
    from forestgen.firmware.qemu import FAULT_EXCEPTIONS, qemu_fault

    need("qemu-system-arm")
    _, _, raw, mass = recording
    r = qemu_fault(models[0], "qm", raw, int(round(mass * 1000)), tmp_path, kind)
    assert r.step == 100 and r.reset_cause == 3 and r.record["kind"] == FAULT_EXCEPTIONS[kind]
    if kind == 9:
        assert 30_000 < r.to_safe_us < 100_000 and r.record["nmi"] == 2  # the watchdog's NMI
    elif kind == 12:  # FG_FAULT_SW_CRC: 8 trees of ~5 KB at 256 B a step
        assert 0 < r.to_safe_us < 30_000 and r.record["detail"] != 0
    else:
        assert 0 < r.to_safe_us <= 0.2 + 1e-9
    assert r.steps_after == 300 and r.motor_enables == 0 and r.nonzero_torques == 0


def test_qemu_ram_model_tables_are_read_only_and_run_bit_exact(models, recording, tmp_path):
    """--place ram: the tables in .fg_model_ram, read-only by the MPU after the start-up copy - the
    replay is bit-exact with them, and a store into them is a MemManage fault (motor off, reset)."""
    from forestgen.codegen.export import export_forest
    from forestgen.firmware.qemu import qemu_fault

    need("qemu-system-arm")
    cfg, env, raw, mass = recording
    e = tmp_path / "ram"
    export_forest(models[1], e, "qm", place="ram")
    tr = qemu_replay(e, "qm", raw[:400], int(round(mass * 1000)), tmp_path / "replay")
    ref, nm, _, _ = loop_reference(cfg, env, raw[:400], mass, models[1])
    assert tr.exit_code == 0 and np.array_equal(tr.model_output, ref.model_output) and np.array_equal(tr.torque_nm, nm)
    r = qemu_fault(e, "qm", raw, int(round(mass * 1000)), tmp_path / "fault", 10)
    assert r.record["kind"] == 4 and r.record["mmfar"] == 0x20000000 and r.nonzero_torques == 0
    r = qemu_fault(e, "qm", raw, int(round(mass * 1000)), tmp_path / "flip", 11)  # a memory upset behind the MPU
    assert r.record["kind"] == 0x100 and 0 < r.to_safe_us < 30_000 and r.nonzero_torques == 0


def test_qemu_attended_restart_resumes_only_on_request_from_zero(models, recording, tmp_path):
    """After a fault's reset the motor stays off until fg_board_resume_request() (step 150 here): then it
    is enabled once and the command slews from zero (the first nonzero torque within one slew step)."""
    from forestgen.device.envelope import torque_nm_q
    from forestgen.firmware.qemu import qemu_fault

    need("qemu-system-arm")
    _, env, raw, mass = recording
    r = qemu_fault(models[0], "qm", raw, int(round(mass * 1000)), tmp_path, 4, resume=150)
    assert r.motor_enables == 1 and r.first_torque[0] == 151 and r.nonzero_torques > 100
    assert 0 < abs(r.first_torque[1]) <= abs(int(torque_nm_q(np.array([env.slew_max]), int(round(mass * 1000)))[0]))


# ------------------------------------------------ the clinic's update path (-DFG_FIRMWARE_CLINIC_UPDATE)

@pytest.fixture(scope="module")
def clinic_world(tmp_path_factory):
    """tests/helpers.clinic_release: the clinic firmware's base export, a signed release image of one update."""
    from helpers import clinic_release

    return clinic_release(tmp_path_factory.mktemp("clinic"), tmp_path_factory.mktemp("release"))


def test_qemu_clinic_install_while_the_tick_runs(clinic_world, tmp_path):
    """The clinic's signed update streamed over the UART (115 200 Bd, from step 200; one frame corrupted and
    resent, one repeated) while the 1 kHz tick runs in its interrupt: the background loop boots the slots,
    stages the image, validates it from flash and publishes it; 0 late ticks; every step's model output is
    the base model's (predict_q) up to the swap and base + update's from it - exactly one switch, no step
    that is neither (no torn model); the trial confirmed; the tick ran from the first step (boot-to-torque
    does not wait for a signature); every tick fed the watchdog (the background loop checked in within the
    default window throughout the install)."""
    from forestgen.firmware.qemu import qemu_clinic
    from forestgen.update import transport

    need("qemu-system-arm")
    w = clinic_world
    data = transport.stream(w["image"], corrupt=[3], repeat=[5])
    r = qemu_clinic(w["dir"], "qm", w["raw"], w["mass_g"], tmp_path, data, 200, w["unit"])
    y = r.trace.model_output
    assert r.trace.exit_code == 0 and r.trace.stats["steps"] == len(w["raw"]) and r.trace.stats["overruns"] == 0
    assert r.late == 0 and r.delivered == len(data) and r.unfed == 0
    assert [e for _, e in r.events] == ["booted", "begin", "bad_frame", "committed", "confirmed"]
    k = next(s for s, e in r.events if e == "committed")
    base, full = y == w["base_y"], y == w["full_y"]
    assert not np.any(~base & ~full)  # never a torn model
    switch = np.flatnonzero(full & ~base)[0]
    assert np.all(base[:switch]) and np.all(full[switch:]) and switch <= k  # one swap, at the commit
    assert not np.array_equal(w["base_y"][switch:], w["full_y"][switch:])  # the update changes the output
    assert r.status["dropped"] == 2 and r.status["next"] == len(w["image"]) and r.status["last_error"] == 0
    assert r.ab["trial"] == 0 and r.ab["security_floor"] == 1 and r.status["overruns"] == 0
    assert 0 < r.boot_to_torque_ns < 5_000_000  # virtual time (the emulated timer under -icount): deterministic
    assert r.slices >= 4  # framing, hash, curve, checks: one slice per background poll
    print(f"\nclinic install: committed at step {k}, {r.slices} verification slices, longest background step "
          f"{r.longest_step} ms, longest tick {r.tick_max_counts} of {r.period_counts} counts, boot-to-torque "
          f"{r.boot_to_torque_ns / 1e6:.2f} ms")
    assert r.image_bytes == len(w["image"]) and r.image_passes >= 1  # the installed image checked, no false alarm


def test_qemu_clinic_reboot_runs_the_confirmed_update_validated_once(clinic_world, tmp_path):
    """The clinic's update installed and confirmed, then a system reset (the update region kept, as flash is): the
    second boot's tick runs the base from its first step, its background A/B boot publishes the confirmed update
    validated once (CRCs, key, counters, tables, self-tests; not the Ed25519 arithmetic again) and every step from
    then on is base + update's; the build that verifies every signature at every boot publishes it later, the same
    model. (mps2 has no reset-cause register: a reset without a fault record counts as a power-on.)"""
    from forestgen.firmware.qemu import qemu_clinic
    from forestgen.update import transport

    need("qemu-system-arm")
    w = clinic_world
    data = transport.stream(w["image"])
    runs = {every: qemu_clinic(w["dir"], "qm", w["raw"], w["mass_g"], tmp_path / str(every), data, 200, w["unit"],
                               reboot_step=900, every_boot=every) for every in (False, True)}
    booted = {}
    for every, r in runs.items():
        assert r.trace.exit_code == 0 and r.trace.stats["steps"] == len(w["raw"]) and r.late == 0
        assert [e for _, e in r.events] == ["booted"] and r.delivered == 0
        assert r.ab["boot"] == 1 and r.ab["active_slot"] == 0 and r.ab["trial"] == 0 and r.presigned == int(not every)
        y = r.trace.model_output
        base, full = y == w["base_y"], y == w["full_y"]
        switch = np.flatnonzero(full & ~base)[0]
        assert np.all(base[:switch]) and np.all(full[switch:])  # the base, then the update: one switch
        booted[every] = r.events[0][0]
        assert switch <= booted[every] + 1
    print(f"\nboot to the update's first step: {booted[False]} ms validated once, {booted[True]} ms every boot")
    assert booted[False] < booted[True]


def test_qemu_clinic_a_bit_flipped_in_the_installed_image_stops_the_motor_and_resets(clinic_world, tmp_path):
    """The image installed and confirmed (the stream from step 200, committed near step 550), one bit of its middle
    byte flipped in its slot at step 800: the background loop's CRC of the running image (256 B a pass, one pass
    a tick while idle) finds it within two passes over the image - at most 2 * ceil(len / 256) + 1 ticks of 1 ms -
    and takes the fault path: the motor off, FG_FAULT_SW_IMAGE recorded with the CRC it computed, the reset; the
    next boot (an attended restart) runs 300 steps with the motor never enabled and no nonzero torque."""
    from forestgen.firmware.qemu import FAULT_EXCEPTIONS, qemu_fault
    from forestgen.update import transport

    need("qemu-system-arm")
    w = clinic_world
    r = qemu_fault(w["dir"], "qm", w["raw"], w["mass_g"], tmp_path, 13, step=800,
                   clinic=(transport.stream(w["image"]), 200, w["unit"]))
    slices = -(-len(w["image"]) // 256)
    assert r.step == 800 and r.reset_cause == 3 and r.record["kind"] == FAULT_EXCEPTIONS[13] == 0x103
    assert r.record["detail"] != 0 and 0 < r.to_safe_us <= (2 * slices + 1) * 1000
    assert r.steps_after == 300 and r.motor_enables == 0 and r.nonzero_torques == 0


def test_qemu_clinic_hold_that_never_comes_refuses_the_frame_and_leaves_the_walk_alone(clinic_world, tmp_path):
    """The update region in the tick's bank and a user who walks throughout: BEGIN waits for the standstill hold
    (`hold`), no standstill comes, and after HOLD_WAIT steps the frame is refused (FG_ERR_BANK) and the request
    dropped; nothing was erased or published, and every torque written is the one the same firmware writes with no
    stream at all - a request the tick cannot grant never touches the motor."""
    from forestgen.firmware.qemu import qemu_clinic
    from forestgen.update import transport
    from forestgen.update.wireformat import Status

    need("qemu-system-arm")
    w = clinic_world
    begin = transport.frame(transport.BEGIN, len(w["image"]).to_bytes(4, "little"))
    r = qemu_clinic(w["dir"], "qm", w["raw"], w["mass_g"], tmp_path / "wait", begin, 200, w["unit"], tick_bank=True,
                    hold_wait=300)
    quiet = qemu_clinic(w["dir"], "qm", w["raw"], w["mass_g"], tmp_path / "quiet", b"", 200, w["unit"],
                        tick_bank=True, hold_wait=300)
    assert r.trace.exit_code == 0 and r.late == 0 and r.unfed == 0
    assert [e for _, e in r.events] == ["booted", "hold", "refused"] and r.status["last_error"] == Status.BANK
    (k_hold, _), (k_refused, _) = r.events[1], r.events[2]
    assert 300 <= k_refused - k_hold <= 302 and r.status["state"] == 1  # back to IDLE
    assert np.array_equal(r.trace.model_output, w["base_y"]) and np.any(r.trace.torque_nm != 0)
    assert np.array_equal(r.trace.torque_nm, quiet.trace.torque_nm)


def test_qemu_clinic_install_in_the_ticks_bank_waits_for_the_standstill_hold(clinic_world, tmp_path):
    """The update region declared in the tick's bank (TICK_BANK=1: every erase refused unless the tick holds, as on
    an STM32F405/407): 2014001 walks 400 steps, stands 2 s (±0.3 deg of noise), walks again. BEGIN arrives while
    they walk (step 200): it waits (`hold`), the tick grants the hold only after 1 s of standstill, ramping its
    output to 0 by at most 1 N*m per tick; from the grant to the end of END's validation every torque written is 0;
    then the torque comes back from 0 by at most 1 N*m per tick until it meets the envelope's; 0 late ticks; the
    model output is the base's before the swap and base + update's after it (never a torn model); confirmed."""
    from forestgen.device.features import device_features
    from forestgen.firmware.qemu import qemu_clinic
    from forestgen.fixed.fixedpoint import FixedPointForest
    from forestgen.update import transport

    need("qemu-system-arm")
    w = clinic_world
    rng = np.random.default_rng(3)
    walk, stand_at, n_stand = w["raw"], 400, 2000
    raw = np.vstack([walk[:stand_at], walk[stand_at] + rng.integers(-20, 21, (n_stand, walk.shape[1])),
                     walk[stand_at : stand_at + 600]]).astype(np.int16)
    s = transport.stream(w["image"])
    begin = transport.frame(transport.BEGIN, len(w["image"]).to_bytes(4, "little"))
    assert s.startswith(begin)
    data = begin + b"\0" * 16_000 + s[len(begin):]  # BEGIN, a pause (the sender waits), the image: DATA, END, CONFIRM
    step = 1 << (w["forest"].leaf_frac_bits - 6)  # 1/64 N*m per tick: a ramp of many ticks at standing torques
    r = qemu_clinic(w["dir"], "qm", raw, w["mass_g"], tmp_path, data, 200, w["unit"], tick_bank=True, hold_step=step)
    assert r.trace.exit_code == 0 and r.late == 0 and r.unfed == 0
    ev = dict((e, k) for k, e in reversed(r.events))
    assert [e for _, e in r.events] == ["booted", "hold", "begin", "committed", "confirmed"], r.events
    assert ev["hold"] < stand_at and stand_at + 950 < ev["begin"] < ev["committed"] < stand_at + n_stand
    tq = r.trace.torque_nm
    held = np.flatnonzero(tq[: ev["begin"]] != 0)[-1] + 1  # the grant: the last nonzero torque before BEGIN ran
    assert stand_at + 950 <= held and np.all(tq[held : ev["committed"]] == 0)  # held at 0 through the install
    ramp = np.flatnonzero(np.abs(np.diff(tq[stand_at:held])) > step)
    down = stand_at + 1 + (ramp[-1] if ramp.size else 0)  # the ramp down starts after the last larger change
    assert held - down >= 10 and np.all(np.abs(np.diff(tq[down : held + 1])) <= step)  # into the hold: slewed
    back = tq[ev["committed"] : stand_at + n_stand]  # released at END: from 0, at most step per tick
    assert np.all(np.abs(np.diff(np.r_[0, back])) <= step) and np.count_nonzero(np.diff(back[:30]) == step) >= 5
    X = device_features(w["cfg"], raw)
    fp = w["forest"]
    base_y = FixedPointForest.from_words(fp.segments[:1], fp.input_frac_bits, fp.leaf_frac_bits).predict_q(X)
    y = r.trace.model_output
    base, full = y == base_y, y == fp.predict_q(X)
    switch = np.flatnonzero(full & ~base)[0]
    assert not np.any(~base & ~full) and np.all(base[:switch]) and np.all(full[switch:]) and switch <= ev["committed"]
    assert r.ab["trial"] == 0 and r.ab["security_floor"] == 1 and r.status["last_error"] == 0
    assert r.status["next"] == len(w["image"]) and r.status["overruns"] > 0  # the pause's bytes, dropped while held


def test_qemu_clinic_tick_feeds_the_watchdog_only_while_the_background_checks_in(clinic_world, tmp_path):
    """With a check-in window of one tick (CHECKIN=1), the ticks that run while the clinic's background loop is
    inside a long step (the A/B boot's validation, the install's validation from flash) do not feed the
    watchdog; the feeds resume when it checks in again, and the install still completes."""
    from forestgen.firmware.qemu import qemu_clinic
    from forestgen.update import transport

    need("qemu-system-arm")
    w = clinic_world
    r = qemu_clinic(w["dir"], "qm", w["raw"], w["mass_g"], tmp_path, transport.stream(w["image"]), 200, w["unit"],
                    checkin_ticks=1)
    assert r.trace.exit_code == 0 and r.late == 0
    assert [e for _, e in r.events] == ["booted", "begin", "committed", "confirmed"]
    assert 0 < r.unfed < len(w["raw"]) // 10


def test_qemu_clinic_refuses_a_tampered_image_and_keeps_the_base(clinic_world, tmp_path):
    """A byte of the image changed (its CRC fixed): fg_ab_stage_commit refuses it from flash
    (FG_ERR_SIGNATURE), nothing is published, the tick runs the base for the whole recording."""
    from forestgen.firmware.qemu import qemu_clinic
    from forestgen.update import blob as fb
    from forestgen.update import transport

    need("qemu-system-arm")
    w = clinic_world
    bad = bytearray(w["image"])
    bad[fb.HEADER_SIZE + 3] ^= 1
    image = fb.reseal(bytes(bad))
    r = qemu_clinic(w["dir"], "qm", w["raw"], w["mass_g"], tmp_path, transport.stream(image, confirm=False), 200,
                    w["unit"])
    assert [e for _, e in r.events] == ["booted", "begin", "refused"] and r.status["last_error"] == 7
    assert np.array_equal(r.trace.model_output, w["base_y"]) and r.late == 0


def test_qemu_clinic_refuses_another_units_image(clinic_world, tmp_path):
    """The clinic firmware reads its unit's provisioning record: on a board provisioned as another unit the same
    signed image is refused (FG_ERR_DEVICE), nothing is published, the tick runs the base throughout."""
    from forestgen.firmware.qemu import qemu_clinic
    from forestgen.update import transport
    from forestgen.update.wireformat import Status

    need("qemu-system-arm")
    w = clinic_world
    r = qemu_clinic(w["dir"], "qm", w["raw"], w["mass_g"], tmp_path, transport.stream(w["image"], confirm=False), 200,
                    Provision.new())
    assert [e for _, e in r.events] == ["booted", "begin", "refused"] and r.status["last_error"] == Status.DEVICE
    assert np.array_equal(r.trace.model_output, w["base_y"]) and r.late == 0


def test_qemu_clinic_firmware_starts_from_exactly_the_exported_model(clinic_world, tmp_path):
    """One model per export on the clinic's path too: an export with its update segment compiled in (no blob) runs
    base + update (predict_q of every segment) from the first step and through the A/B boot, not the base alone."""
    from forestgen.firmware.qemu import qemu_clinic

    need("qemu-system-arm")
    w = clinic_world
    d = tmp_path / "export"
    res = forestgen.export(w["model"], d, "qm", key=w["key"], feature_names=w["names"], device_id=w["unit"].device_id)
    assert len(res.forest.segments) == 2
    r = qemu_clinic(d, "qm", w["raw"], w["mass_g"], tmp_path / "run", b"\x00", 200, w["unit"])  # one byte of noise
    assert r.trace.exit_code == 0 and [e for _, e in r.events] == ["booted"] and r.late == 0
    np.testing.assert_array_equal(r.trace.model_output, w["full_y"])
    assert not np.array_equal(w["full_y"], w["base_y"])  # the compiled-in segment changes the output
