"""The example firmware as a bring-up: builds for every board with gcc and clang, out of tree, required
hooks, safe stop; runs on qemu mps2-an386 over a real recording bit-exact with the Python reference
(command stream, N·m, envelope counters), and a predict-only image over adversarial rows."""

from __future__ import annotations

import os
import shutil
import subprocess

import numpy as np
import pytest
from fwmodels import base_and_bad_update

from forestgen.codegen import read_manifest
from forestgen.device_features import DeviceFeatureConfig, quantize_sensors
from forestgen.envelope import TorqueEnvelope
from forestgen.errors import ToolchainError
from forestgen.firmware import loop_reference, trial_signals
from forestgen.firmware_qemu import build_example, example_dir, qemu_predict, qemu_replay, stage_model
from forestgen.harness import adversarial_rows

pytestmark = pytest.mark.target

BOARD_IRQS = {"stm32f405": 82, "stm32f407": 82, "stm32f429": 91, "mps2_an386": 32}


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
    ref, nm, _ = loop_reference(cfg, env, raw, mass, models[1], models[3] if update else None)
    np.testing.assert_array_equal(tr.model_output, ref.model_output)
    np.testing.assert_array_equal(tr.torque, ref.command)
    np.testing.assert_array_equal(tr.torque_nm, nm)
    assert [tr.stats[k] for k in ("range_clips", "slew_clips", "window_faults", "fallback", "fallback_step")] == \
        [ref.range_clips, ref.slew_clips, ref.window_faults, int(ref.fallback), ref.fallback_step]
    assert ref.fallback == update and ref.slew_clips > 0


def test_qemu_predict_adversarial_rows(models, recording, tmp_path):
    need("qemu-system-arm")
    cfg, _, raw, _ = recording
    from forestgen.device_features import device_features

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
    for board, n_irq in BOARD_IRQS.items():
        elf = build_example(model_dir, "qm", tmp_path / board, board, compiler, REPLAY_DATA=data)
        syms = subprocess.run(["arm-none-eabi-nm", "-S", str(elf)], capture_output=True, text=True).stdout
        table = [ln.split() for ln in syms.splitlines() if ln.endswith(" fg_vector_table")]
        assert int(table[0][1], 16) == 4 * (16 + n_irq), board
        assert "__aeabi_ldivmod" not in syms and "__aeabi_uldivmod" not in syms and " memcpy" not in syms
        stack = [ln.split() for ln in syms.splitlines() if ln.endswith(" _estack")][0]
        if board.startswith("stm32"):
            assert 0x10000000 < int(stack[0], 16) <= 0x10010000  # the stack lives in the CCM RAM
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
