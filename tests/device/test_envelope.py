"""The Python references of the loop's risk controls (forestgen.device.envelope, forestgen.device.plausibility):
the do-no-harm bound's default from data and its semantics, the plausibility defaults, the latch in the
reference. The C against them: tests/firmware/test_firmware.py."""

from __future__ import annotations

import numpy as np

from forestgen.device.envelope import (
    DEFAULT_DELTA,
    LIMIT_MAX,
    TorqueEnvelope,
    default_delta,
    delta_clamp,
    envelope_manifest,
    envelope_reference,
)
from forestgen.device.plausibility import CAUSE_ENVELOPE, CAUSE_RANGE, default_plausibility, plausibility_reference

from helpers import gait_like, hybrid, sk_trees


def test_the_default_bound_is_the_datas_left_right_torque_difference():
    d = default_delta()
    assert round(d, 2) == DEFAULT_DELTA and 0.05 < d < 0.3  # 0.120 N·m/kg on the bundled data


def test_the_manifest_and_the_envelope_carry_the_bound():
    from forestgen.fixed.fixedpoint import quantize

    X, y = gait_like(300, seed=3)
    fp = quantize(hybrid([(sk_trees(X, y, 3, 4, 0)[1], 1, "base"), (sk_trees(X, y * 1.3, 2, 3, 1)[1], 1, "update")], X),
                  X_train=X)
    env = envelope_manifest(fp)
    f = fp.output_frac_bits
    assert env["delta_q"] == round(DEFAULT_DELTA * 2**f) and abs(env["delta"] - DEFAULT_DELTA) <= 2.0**-f
    manifest = {"torque_envelope": env, "output_frac_bits": f}
    assert TorqueEnvelope.from_manifest(manifest, 1000).delta == env["delta_q"]
    older = {"leaf_range": list(fp.leaf_range()), "output_frac_bits": f}  # an export from before the bound
    assert TorqueEnvelope.from_manifest(older, 1000).delta == env["delta_q"]


def test_the_reference_holds_the_command_within_delta_of_the_base_and_latches_on_a_fault():
    env = TorqueEnvelope(-10_000, 10_000, 10_000, delta=100)
    base = np.arange(-50, 50) * 10
    image = base + 500  # a clinic segment pulls the exported model 500 away
    r = envelope_reference(env, base, image=image)
    assert np.array_equal(r.command, delta_clamp(image, base, 100)) and r.delta_clips == 100 and not r.fallback
    causes = np.zeros(100, np.uint8)
    causes[30] = CAUSE_RANGE
    r = envelope_reference(env, base, image=image, causes=causes)
    assert r.fallback and r.fallback_step == 31 and r.fallback_cause == CAUSE_RANGE and r.command[30] == 0
    assert np.array_equal(r.model_output[31:], base[31:])  # the safe model: the base segment alone
    r = envelope_reference(env, base, image=image, latched=CAUSE_ENVELOPE)  # a persisted latch
    assert r.fallback and r.fallback_step == 0 and np.array_equal(r.command, base)
    off = TorqueEnvelope(-10_000, 10_000, 10_000, delta=LIMIT_MAX)
    assert np.array_equal(envelope_reference(off, base, image=image).command, image)


def test_plausibility_defaults_keep_real_postures_and_refuse_the_rails():
    pl = default_plausibility(("thigh", "knee", "shank"))
    deg = 64.0
    assert pl.raw_max[0] / deg > 90 and pl.raw_max[1] / deg > 120  # sitting: thigh ~90 deg, knee ~110 deg
    assert min(pl.raw_min) > -32768 and max(pl.raw_max) < 32767  # a sensor at an int16 rail is out of range
    assert pl.stuck_ticks == 250 and all(40 <= r <= 200 for r in pl.rate_max)  # 0.6-3 deg per 1 ms tick
    raw = np.tile(np.array([[100, 200, 300]], np.int16), (300, 1))
    raw[:, 1] = np.arange(300)  # channel 1 moves: channels 0 and 2 are stuck after 250 ticks
    tr = plausibility_reference(pl, raw)
    assert tr.stuck_faults == 300 - 250 and tr.fault_channels == 0b101 and tr.rate_faults == 0
    still = np.tile(np.array([[100, 200, 300]], np.int16), (300, 1))  # nothing moves: standing, not stuck
    assert not plausibility_reference(pl, still).causes.any()


def test_real_gait_of_every_subject_is_plausible():
    """No false alarm: the defaults flag nothing on any bundled subject's walk at either speed (both legs,
    the device's raw sensor samples at 1 kHz)."""
    from forestgen.data.gait import list_subjects
    from forestgen.device.features import DeviceFeatureConfig
    from forestgen.device.personalise import walking_stream

    cfg = DeviceFeatureConfig(("thigh_angle", "knee_velocity", "shank_velocity", "thigh_velocity"), (8, 4, 4, 4))
    pl = default_plausibility(cfg.channels)
    for s in list_subjects():
        for speed in ("C4", "C5"):
            raw = walking_stream(s, cfg, ((speed, "r"), (speed, "l")), 2).raw
            assert not plausibility_reference(pl, raw).causes.any(), (s, speed)
