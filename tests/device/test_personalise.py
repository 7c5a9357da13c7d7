"""On-device personalisation (docs/personalise.md): the C task
(firmware_sim/fg_personalise.c, cffi) against its Python specification (forestgen.device.personalise) on real
gait, the device-local trust path (sig_kind 2) and the speed-band views of the A/B layer."""

from __future__ import annotations

import numpy as np
import pytest

import forestgen
from forestgen.device import personalise as P
from forestgen.device.envelope import delta_clamp
from forestgen.device.features import DeviceFeatureConfig
from forestgen.fixed.fixedpoint import FixedPointForest
from forestgen.update.abslots import AbDevice, BootKind, c_local_seal, c_validate
from forestgen.update.provision import Provision
from forestgen.update.blob import (
    HEADER_OFFSETS,
    HEADER_SIZE,
    SIG_LOCAL,
    BaseAbi,
    LoaderLimits,
    Status,
    Totals,
    Trust,
    base_identity,
    check_blob,
    link,
    local_key_id,
    reseal,
    seal_local,
    write_segment_blob,
)

UNIT = Provision.new()  # the unit of this run: a fresh device id and board key
OTHER = Provision.new()  # another unit
KEY, OTHER_KEY = UNIT.board_key, OTHER.board_key
SUBJECT = "2014001"


@pytest.fixture(scope="module")
def world():
    """A causal thigh4 base (10 trees, depth 6, subject 2014001 held out), its normative table, the
    default configuration and a real walking stream of the held-out subject."""
    fp, table, X_ref, y_ref = P.held_out_base(SUBJECT)
    cfg = P.default_config(fp, X_ref)
    stream = P.walking_stream(SUBJECT, DeviceFeatureConfig.from_forest(fp))
    return {"fp": fp, "abi": BaseAbi.from_forest(fp), "table": table, "cfg": cfg, "stream": stream,
            "X_ref": X_ref, "y_ref": y_ref}


def _both(w, X, cfg=None, fallback=None, tau=None, **device):
    """(Python task, C task, Python events, C events, C model outputs) over the ticks X (tau: the rig's torque)."""
    from forestgen.firmware.personalise_c import CPersonaliser

    cfg = cfg or w["cfg"]
    py = P.Personaliser(cfg, w["fp"].segments[:1], w["abi"], w["table"], UNIT)
    ev_py = P.run_stream(py, X, fallback, tau)
    c = CPersonaliser(cfg, w["fp"].segments[:1], w["abi"], w["table"], UNIT, **device)
    ev_c, out = c.run(X, fallback, tau)
    return py, c, ev_py, ev_c, out


def _same(py, c, ev_py, ev_c):
    assert ev_c == ev_py
    assert c.counters == py.counters
    assert c.last_sse == py.last_sse  # the gate's and the judge's errors, on the same targets
    assert len(c.blobs) == len(py.blobs)
    for a, b in zip(c.blobs, py.blobs):
        wa, wb = np.frombuffer(a, "<u4"), np.frombuffer(b, "<u4")
        assert wa.shape == wb.shape and int(np.count_nonzero(wa != wb)) == 0  # 0 mismatching words


# ------------------------------------------------------------------------------ real gait


def test_real_gait_c_task_equals_python_installs_and_confirms(world):
    py, c, ev_py, ev_c, out = _both(world, world["stream"].X)
    _same(py, c, ev_py, ev_c)
    assert [e for _, e in ev_c][:4] == ["installed", "good", "good", "confirmed"]
    # the detector fires 10-20 ms after each annotated heel strike (the filtered shank velocity's zero crossing)
    hs = world["stream"].heel_strikes[1:]
    fired = np.array([k for k, _ in ev_c])
    assert np.all((fired - hs[1 : 1 + fired.size] >= 0) & (fired - hs[1 : 1 + fired.size] <= 40))
    # the device runs what Python says: after the confirm, the model is base + the fitted segment
    seg = py.log[0]["segment"]
    after = FixedPointForest.from_words([world["fp"].segments[0], seg], world["abi"].input_frac_bits,
                                        world["abi"].leaf_frac_bits)
    k = ev_c[-1][0] + 1
    assert np.array_equal(out[k:], after.predict_q(world["stream"].X[k:]))
    assert np.array_equal(out[: ev_c[0][0] + 1], world["fp"].predict_q(world["stream"].X[: ev_c[0][0] + 1]))
    st = c.device.state
    assert st["trial"] == 0 and st["security_floor"] == 1 and st["slot"] >= 0
    # and it survives a reboot (the confirmed local image is verified with the board key again)
    assert c.device.boot() == Status.OK and c.device.state["boot"] == BootKind.CONFIRMED


def test_study_size_update_streams_through_a_small_buffer_into_the_slot(world):
    """The study's update, 100 trees of depth 10 (a ~77 KB blob), fitted 5 trees at a time into the
    task's 8 KiB chunk buffer and streamed into a 128 KiB slot, header programmed last, validated there:
    C == Python byte for byte, and the loop then runs base + that segment from flash."""
    from forestgen.update.abslots import FlashGeometry

    cfg = P.PersonaliseConfig(**{**world["cfg"].__dict__, "n_trees": 100, "max_depth": 10})
    X = world["stream"].X[:2300]
    py, c, ev_py, ev_c, out = _both(world, X, cfg, geometry=FlashGeometry(sector_size=16384, slot_sectors=8))
    _same(py, c, ev_py, ev_c)
    assert [e for _, e in ev_c] == ["installed"] and c.device.state["trial"] == 1
    seg = py.log[0]["segment"]
    assert c._p.chunk_trees == 5 and len(c.blobs[0]) > 8 * 4 * c.lib.FG_PERS_CHUNK_WORDS and seg.nodes.size > 15000
    k = ev_c[0][0] + 1
    after = FixedPointForest.from_words([world["fp"].segments[0], seg], world["abi"].input_frac_bits,
                                        world["abi"].leaf_frac_bits)
    assert np.array_equal(out[k:], after.predict_q(X[k:]))


def test_normative_shift_reads_the_curve_later_and_the_c_task_still_equals_python(world):
    """The detector's lag (docs/personalise.md): the table read ``lag`` later is a circular shift by
    lag / the band's median stride (a whole number of rows = a roll over the 199 intervals); the C
    task and Python give the same blobs on it; hslag's detector fires where the task's events are."""
    from forestgen.data.gait import load_cycles
    from forestgen.data.normative import band_normative, shift_cycle
    from forestgen.study import hslag

    x = np.sin(2 * np.pi * np.arange(200) / 199.0) + np.arange(200) % 7
    x[199] = x[0]
    assert np.allclose(shift_cycle(x, 5 / 199.0)[:199], np.roll(x[:199], -5))
    assert np.allclose(shift_cycle(x, 5 / 199.0)[199], x[5])
    cycles = load_cycles()
    f = world["fp"].leaf_frac_bits
    t0, _ = P.normative_table(cycles, f, [SUBJECT], lag_ms=0.0)
    for band, name in enumerate(("comfortable", "fast")):
        stride = band_normative(cycles, name, P.ROWS, [SUBJECT]).stride_s
        t3, _ = P.normative_table(cycles, f, [SUBJECT], lag_ms=1000.0 * stride * 3 / 199)
        assert np.abs(t3[band, :199].astype(int) - np.roll(t0[band, :199], -3)).max() <= 1
        assert t3[band, 199] == t3[band, 0]
    shifted = dict(world, table=P.normative_table(cycles, f, [SUBJECT], lag_ms=10.0)[0])
    py, c, ev_py, ev_c, _ = _both(shifted, world["stream"].X)
    _same(py, c, ev_py, ev_c)
    assert c.blobs and not np.array_equal(py.log[0]["target"], t0[py.log[0]["band"] - 1])
    fires = hslag.detector_fires(world["fp"], world["cfg"], world["stream"].X)
    assert np.array_equal(fires[1:], [k for k, _ in ev_c])  # the first strike only starts a cycle


def test_heel_strike_lag_on_whole_trials_and_the_shifted_target_fits_the_measured_torque_better(world):
    """hslag on 2014001's four whole trials: the second strike of every trial is detected 0-40 ms late
    (a multiple of the 10 ms kept-sample period), and on the cycles cut by the detector the table read
    10 ms late is closer to the measured torque than the unshifted one."""
    from forestgen.data.gait import load_cycles
    from forestgen.study import hslag

    f = world["fp"].leaf_frac_bits
    tables = {lag: P.normative_table(load_cycles(), f, [SUBJECT], lag_ms=lag)[0] for lag in (0.0, 10.0)}
    rows = hslag.heel_strike_lags(world["fp"], world["cfg"], [SUBJECT], tables=tables)
    assert len(rows) == 8
    second = np.array([r["lag_ms"] for r in rows if r["which"] == 1])
    assert np.all((second >= 0) & (second <= 40) & (second % 10 == 0))
    scored = [r["r2"] for r in rows if "r2" in r]
    assert scored and np.median([s[10.0] - s[0.0] for s in scored]) > 0
    assert "| all |" in "\n".join(hslag.lag_summary(rows)) and hslag.alignment_summary(rows)


@pytest.mark.parametrize("low", [0xFFFE, 0xFFFF])
def test_local_fits_never_take_the_clinics_next_release_counter(world, low):
    """Security counter = release << 16 | local: on a device whose floor is release 7's counter with
    local part ``low``, a local fit takes floor + 1 only while the low half has room (0xFFFE -> the
    trial carries 7 << 16 | 0xFFFF); at 0xFFFF it is refused (ROLLBACK, counted as failed) in C and
    Python alike, so the clinic's release 8 (8 << 16) stays above every local counter."""
    import forestgen.update.blob as fb
    from forestgen.firmware.personalise_c import CPersonaliser
    from forestgen.update.blob import release_counter

    from forestgen.fixed.fixedpoint import FixedSegment

    floor = release_counter(7) | low
    X = world["stream"].X[:2600]
    fp, abi = world["fp"], world["abi"]
    # the device runs a confirmed local image of that counter (one zero leaf, not carried: band 0)
    zero = FixedSegment(np.zeros(1, np.uint32), np.zeros(1, np.uint32), 1, 1)
    tx = X[:1]
    running = write_segment_blob(zero, abi, 1, security_counter=floor, base_id=base_identity(fp.segments[:1], abi),
                                 local_key=KEY, tests_x=tx, device_id=UNIT.device_id,
                                 tests_y=FixedPointForest.from_words([fp.segments[0], zero], abi.input_frac_bits,
                                                                     abi.leaf_frac_bits).predict_q(tx))
    py = P.Personaliser(world["cfg"], fp.segments[:1], abi, world["table"], UNIT)
    py.fall_back([(zero, 0, tx)], floor)
    py.ab.floor = floor
    ev_py = P.run_stream(py, X)
    c = CPersonaliser(world["cfg"], fp.segments[:1], abi, world["table"], UNIT)
    assert c.device.install(running) == Status.OK and c.device.confirm() == Status.OK
    c.init()
    ev_c, _ = c.run(X)
    _same(py, c, ev_py, ev_c)
    if low == 0xFFFF:
        assert [e for _, e in ev_c] and {e for _, e in ev_c} == {"failed"} and c.last_status == Status.ROLLBACK
        assert c.device.state["trial"] == 0 and not c.blobs
    else:
        assert [e for _, e in ev_c][0] == "installed" and c.device.state["trial"] == 1
        assert fb.read_blob(fb.split_image(c.blobs[0])[-1]).security_counter == release_counter(8) - 1


def test_strict_trial_rule_and_envelope_fallback_roll_back(world):
    X = world["stream"].X
    strict = P.PersonaliseConfig(**{**world["cfg"].__dict__, "worse_pct": 0})
    # with the default (lag-shifted) target every trial of this walk is at least as good as the base on
    # the next cycle; the unshifted one makes the first trial worse, which is what this test needs
    from forestgen.data.gait import load_cycles

    unshifted = dict(world, table=P.normative_table(load_cycles(), world["fp"].leaf_frac_bits, [SUBJECT], lag_ms=0.0)[0])
    py, c, ev_py, ev_c, _ = _both(unshifted, X, strict)
    _same(py, c, ev_py, ev_c)
    assert "rolled_back" in [e for _, e in ev_c] and c.counters["confirmed"] == 0
    k = next(k for k, e in ev_c if e == "rolled_back")
    py, c, ev_py, ev_c, _ = _both(unshifted, X[: k + 1], strict)  # the walk up to the rollback
    _same(py, c, ev_py, ev_c)
    assert ev_c[-1] == (k, "rolled_back")
    assert c.device.state["slot"] == -1 and c.device.state["trial"] == 0  # back on the base model
    fb = np.zeros(X.shape[0], np.uint8)
    fb[2500:] = 1  # the control loop's envelope fell back during the trial
    py, c, ev_py, ev_c, _ = _both(world, X, fallback=fb)
    _same(py, c, ev_py, ev_c)
    assert [e for _, e in ev_c][:2] == ["installed", "rolled_back"]


# ------------------------------------------------------------------------------ a rig that measures torque


def _rig(w, **kw):
    """The rig configuration: the torque channel's envelope from the reference torques (other subjects)."""
    return P.default_config(w["fp"], w["X_ref"], y_reference=w["y_ref"], rig_torque=1, **kw)


def test_rig_measured_target_fits_the_measured_torque_c_equals_python(world):
    """target_measured: the recorded ankle moment as the rig's torque channel is buffered beside x,
    resampled by the same rule, fitted to and judged on; C == Python (events, counters, blob bytes)."""
    s = world["stream"]
    tau = P.rig_torque_q(s.torque, world["fp"].leaf_frac_bits)
    cfg = _rig(world, target_measured=1)
    py, c, ev_py, ev_c, out = _both(world, s.X, cfg, tau=tau)
    _same(py, c, ev_py, ev_c)
    assert [e for _, e in ev_c][:4] == ["installed", "good", "good", "confirmed"]
    first = py.log[0]
    # the target is the cycle's own torque, resampled like X: the buffered ticks of that cycle
    a = next(k for k, _ in ev_c) - (first["samples"] - 1) * cfg.decimate
    kept = tau[a : a + first["samples"] * cfg.decimate : cfg.decimate]
    assert np.array_equal(first["target"], P.resample_q(kept[:, None].astype(np.int16))[:, 0])
    assert not np.array_equal(first["target"], world["table"][first["band"] - 1])
    seg = forestgen.fit_segment_q(first["X"], first["target"], cfg.n_trees, cfg.max_depth, cfg.seed, threshold="mid",
                                  max_features=cfg.max_features, weight=cfg.weight)
    assert np.array_equal(first["segment"].nodes, seg.nodes)
    # fitted to the user's torque, the device after the confirm explains the measured torque better than the base
    from forestgen.core.metrics import r2_score

    k = ev_c[3][0] + 1
    assert r2_score(s.torque[k:], out[k:] * 2.0**-world["fp"].leaf_frac_bits) > r2_score(
        s.torque[k:], world["fp"].predict_q(s.X[k:]) * 2.0**-world["fp"].leaf_frac_bits)


def test_rig_adversarial_torque_is_rejected_and_saturated_in_c_and_python(world):
    """Saturated (beyond the envelope, int32 extremes), stuck or missing torque: the cycle is rejected
    (reason torque), nothing is fitted on it; C == Python."""
    s = world["stream"]
    tau = P.rig_torque_q(s.torque, world["fp"].leaf_frac_bits)
    cfg = _rig(world, target_measured=1)
    a, b = _cycle_ticks(world, 1)
    spike, stuck, extreme = tau.copy(), tau.copy(), tau.copy()
    spike[a + 300] = cfg.tau_max + 1  # one tick beyond the envelope (a saturated sensor)
    stuck[a + 20 : b + 20] = tau[a + 20]  # the channel stuck for one cycle
    extreme[a + 300], extreme[a + 310] = 2**31 - 1, -(2**31)  # int32 extremes (the latter = no torque)
    for name, t in (("spike", spike), ("stuck", stuck), ("extreme", extreme)):
        py, c, ev_py, ev_c, _ = _both(world, s.X, cfg, tau=t)
        _same(py, c, ev_py, ev_c)
        assert c.counters["rejected"]["torque"] == 1, name
    edge = tau.copy()
    edge[a + 300], edge[a + 310] = cfg.tau_max, cfg.tau_min  # at the envelope's ends: valid
    py, c, ev_py, ev_c, _ = _both(world, s.X, cfg, tau=edge)
    _same(py, c, ev_py, ev_c)
    assert c.counters["rejected"]["torque"] == 0 and c.counters["installed"] >= 1
    py, c, ev_py, ev_c, _ = _both(world, s.X, cfg)  # a rig configuration fed without torque (fg_pers_sample)
    _same(py, c, ev_py, ev_c)
    assert c.counters["rejected"]["torque"] == c.counters["cycles"] > 0 and not c.blobs
    with pytest.raises(forestgen.core.errors.DataError):
        P.PersonaliseConfig(**{**world["cfg"].__dict__, "target_measured": 1})  # measured target without a rig


def test_rig_judges_a_harmful_segment_on_later_cycles_and_rolls_it_back(world):
    """A harmful update: during the first cycle the torque channel lags 100 ms (a latency fault; in
    range, so every gate passes), and the segment fitted to it would look better than the base on that
    cycle. The trial is judged on the measured torque of the *following* cycle (held out) and rolled
    back at the default slack; C == Python."""
    s = world["stream"]
    tau = P.rig_torque_q(s.torque, world["fp"].leaf_frac_bits)
    cfg = _rig(world, target_measured=1)
    a, b = _cycle_ticks(world, 1)
    bad = tau.copy()
    bad[a - 100 : b + 100] = tau[a - 200 : b]
    py, c, ev_py, ev_c, _ = _both(world, s.X, cfg, tau=bad)
    _same(py, c, ev_py, ev_c)
    assert [e for _, e in ev_c][:2] == ["installed", "rolled_back"]
    fitted, judged = py.log[0], py.log[1]
    trial = FixedPointForest.from_words([world["fp"].segments[0], fitted["segment"]], world["abi"].input_frac_bits,
                                        world["abi"].leaf_frac_bits)
    assert P.r2_at_least(trial.predict_q(fitted["X"]), fitted["target"], 0)[1] < fitted["sse_base"]  # looks good there
    assert judged["sse_active"] * 100 > judged["sse_base"] * (100 + cfg.worse_pct)  # worse on the next cycle
    assert np.array_equal(judged["target"], judged["measured"])
    k = ev_c[1][0]
    py, c, ev_py, ev_c, _ = _both(world, s.X[: k + 1], cfg, tau=bad[: k + 1])  # the walk up to the rollback
    _same(py, c, ev_py, ev_c)
    assert c.device.state["slot"] == -1 and c.device.state["trial"] == 0  # back on the base model
    # normative fit, the rig's torque only judges: the same walk, C == Python on the judge's errors too
    py, c, ev_py, ev_c, _ = _both(world, s.X, _rig(world), tau=tau)
    _same(py, c, ev_py, ev_c)
    assert py.log[1]["target"] is not py.log[1]["measured"] and c.last_sse[0] == P.r2_at_least(
        world["fp"].predict_q(py.log[-1]["X"]), py.log[-1]["measured"], 0)[1]


def _cycle_ticks(w, i):
    hs = w["stream"].heel_strikes
    return hs[i], hs[i + 1]


def test_adversarial_cycles_are_rejected_with_their_reason_in_c_and_python(world):
    X = world["stream"].X.copy()
    a, b = _cycle_ticks(world, 1)
    truncated = np.concatenate([X[: a + 200], X[b - 150 :]])  # the middle of a cycle lost: too short
    stuck = X.copy()
    stuck[a + 20 : b + 20, 0] = stuck[a + 20, 0]  # thigh angle sensor stuck for one cycle
    pause = np.concatenate([X[: a + 600], np.repeat(X[a + 600 : a + 601], 1500, axis=0), X[a + 600 :]])  # > 2 s
    for name, Xa, reason in (("truncated", truncated, "short"), ("stuck", stuck, "range"), ("long", pause, "long")):
        py, c, ev_py, ev_c, _ = _both(world, Xa)
        _same(py, c, ev_py, ev_c)
        assert c.counters["rejected"][reason] >= 1, name
    gate = P.PersonaliseConfig(**{**world["cfg"].__dict__, "r2_min_q15": 32768})  # base fit must be perfect (R^2 >= 1)
    py, c, ev_py, ev_c, _ = _both(world, X, gate)
    _same(py, c, ev_py, ev_c)
    assert c.counters["rejected"]["fit"] == c.counters["cycles"] > 0 and not c.blobs


def test_power_cut_during_install_keeps_the_running_model(world):
    """Every flash operation of the first install cut once (light sweep): the device reboots on the
    model it ran before (base), and the task installs and confirms on the next cycles."""
    from forestgen.firmware.personalise_c import CPersonaliser

    X = world["stream"].X
    probe = CPersonaliser(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], UNIT)
    ev, _ = probe.run(X)
    k_install = ev[0][0]
    n_ops = probe.device.flash_ops  # install + confirm
    assert n_ops > 4
    for cut in sorted({1, 2, n_ops // 3, n_ops // 2, n_ops - 5, n_ops - 4}):
        c = CPersonaliser(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], UNIT)
        c.run(X[:k_install])
        c.device.power_cut_at(cut)
        c.run(X[k_install : k_install + 1])
        assert c.counters["failed"] + c.counters["installed"] == 1
        c.device.boot()
        assert c.device.state["slot"] == -1 or c.device.state["boot"] == BootKind.ROLLBACK
        assert np.array_equal(c.device.predict(X[:50]), world["fp"].predict_q(X[:50])), cut


# ------------------------------------------------------------------------------ integer pieces


def test_resample_and_r2_gate_equal_python_on_extremes(world):
    from forestgen.firmware.personalise_c import CPersonaliser

    c = CPersonaliser(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], UNIT)
    rng = np.random.default_rng(0)
    for m in (2, 3, 199, 200, 201, 256):
        buf = rng.integers(-32768, 32768, size=(m, 4)).astype(np.int16)
        buf[0] = -32768
        buf[-1] = 32767
        assert np.array_equal(c.resample(buf), P.resample_q(buf)), m
    ref = P.resample_q(np.array([[0], [1]], np.int16))  # half-way rows round up
    assert ref[0, 0] == 0 and ref[-1, 0] == 1 and ref[100, 0] == 1 and ref[99, 0] == 0
    t = np.arange(200, dtype=np.int16) * 100
    for r in (-32768, 0, 16384, 32767, 32768):
        for pred in (t.astype(np.int32), t.astype(np.int32) + 500, np.zeros(200, np.int32),
                     np.full(200, -32768, np.int32)):
            assert c.r2_at_least(pred, t, r) == P.r2_at_least(pred, t, r)
    # exactly at the boundary: R^2 = 1 - SSE/SST = 0.5 passes 0.5 and fails just above
    sst = float(np.sum((t - t.mean()) ** 2))
    pred = t.astype(np.int32).copy()
    assert c.r2_at_least(pred, t, 32768) == (True, 0)
    assert not c.r2_at_least(np.full(200, int(t.mean()) + 1, np.int32), t, 0)[0] and sst > 0


# ------------------------------------------------------------------------------ trust of local blobs


@pytest.fixture(scope="module")
def local_blob(world):
    fp, abi = world["fp"], world["abi"]
    X = world["stream"].X[1000:1200]
    seg = forestgen.fit_segment_q(X, world["table"][1], 3, 4, 7)
    rows = X[::25]
    y = FixedPointForest.from_words([fp.segments[0], seg], abi.input_frac_bits, abi.leaf_frac_bits).predict_q(rows)
    base_id = base_identity(fp.segments[:1], abi)
    blob = write_segment_blob(seg, abi, 1, security_counter=1, base_id=base_id, local_key=KEY, tests_x=rows,
                              tests_y=y, band=2, device_id=UNIT.device_id)
    return blob, base_id, seg


def test_local_blob_seal_is_the_devices_and_verifies(world, local_blob):
    blob, base_id, _ = local_blob
    abi = world["abi"]
    assert blob[HEADER_OFFSETS["sig_kind"]] == SIG_LOCAL and blob[HEADER_OFFSETS["band"]] == 2
    assert c_local_seal(blob, KEY) == blob == seal_local(blob, KEY)
    assert blob[56:64] == local_key_id(KEY)
    trust = Trust(base_id=base_id, local_key=KEY, device_id=UNIT.device_id)
    assert c_validate(blob, abi, trust=trust)[0] == Status.OK == check_blob(blob, abi, trust=trust)


def _codes(blob, abi, trust):
    return c_validate(blob, abi, LoaderLimits(), Totals.of_segments([]), trust)[0], check_blob(blob, abi, trust=trust)


def test_forged_flipped_other_device_and_foreign_base_local_blobs_are_refused(world, local_blob):
    blob, base_id, _ = local_blob
    abi = world["abi"]
    trust = Trust(base_id=base_id, local_key=KEY, device_id=UNIT.device_id)
    end = len(blob) - 68
    forged = reseal(blob[:end] + bytes(64) + blob[-4:])  # our key id, no key: a made-up MAC
    flipped = bytearray(blob)
    flipped[HEADER_OFFSETS["weight"]] ^= 1  # weight changed behind a valid CRC
    other_device = write_segment_blob_kw(_same_segment(local_blob, world), local_key=OTHER_KEY)
    claims_ours = bytearray(other_device)
    claims_ours[56:64] = local_key_id(KEY)
    foreign_base = write_segment_blob_kw(_same_segment(local_blob, world, base_id=bytes(32)), local_key=KEY)
    cases = {
        "forged MAC": (forged, Status.SIGNATURE),
        "bit flipped (CRC recomputed)": (reseal(bytes(flipped)), Status.SIGNATURE),
        "sealed by another device": (other_device, Status.KEY),
        "another device claiming our key id": (reseal(bytes(claims_ours)), Status.SIGNATURE),
        "our key, another base": (foreign_base, Status.BASE),
        "on a board without a local key": (blob, Status.KEY),
        "counter below the floor": (blob, Status.ROLLBACK),
    }
    for name, (data, want) in cases.items():
        t = trust
        if name == "on a board without a local key":
            t = Trust(base_id=base_id, device_id=UNIT.device_id)
        if name == "counter below the floor":
            t = Trust(base_id=base_id, local_key=KEY, min_counter=2, device_id=UNIT.device_id)
        assert _codes(data, abi, t) == (want, want), name
    # an Ed25519-only build (no local key) never lets a local blob near the motor, nor an unsigned one
    assert _codes(seal_local(blob, OTHER_KEY), abi, Trust(base_id=base_id, local_key=KEY, device_id=UNIT.device_id)) == \
        (Status.KEY,) * 2


def _same_segment(local_blob, world, base_id=None):
    blob, bid, seg = local_blob
    from forestgen.update.blob import read_blob

    info = read_blob(blob)
    return (seg, world["abi"], 1), {"security_counter": 1, "base_id": base_id if base_id is not None else bid,
                                    "tests_x": info.tests_x, "tests_y": info.tests_y, "band": 2,
                                    "device_id": UNIT.device_id}


def write_segment_blob_kw(args_kwargs, **extra):
    (args, kwargs) = args_kwargs
    return write_segment_blob(*args, **{**kwargs, **extra})


def test_replayed_local_blob_is_refused_after_confirm_and_reboot(world, local_blob):
    blob, _, _ = local_blob
    dev = AbDevice(world["fp"].segments[:1], world["abi"], provision=UNIT)
    assert dev.install(blob) == Status.OK and dev.confirm() == Status.OK
    assert dev.install(blob) == Status.ROLLBACK
    dev.boot()
    assert dev.state["boot"] == BootKind.CONFIRMED and dev.install(blob) == Status.ROLLBACK
    other = AbDevice(world["fp"].segments[:1], world["abi"], provision=OTHER)
    assert other.install(blob) == Status.KEY and other.state["slot"] == -1
    same_key = AbDevice(world["fp"].segments[:1], world["abi"], provision=Provision(OTHER.device_id, KEY))
    assert same_key.install(blob) == Status.DEVICE  # even a unit holding the same key: it names another unit


def test_band_views_use_the_base_and_the_segments_of_the_band(world, local_blob):
    """An image with a comfortable and a fast segment: view(1) = base + comfortable, view(2) = base +
    fast, view(0) = everything (plain averaging), each equal to the Python reference."""
    from forestgen.firmware.personalise_c import CPersonaliser

    fp, abi = world["fp"], world["abi"]
    X = world["stream"].X[::37]
    base_id = base_identity(fp.segments[:1], abi)
    segs = {b: forestgen.fit_segment_q(world["stream"].X[b * 900 : b * 900 + 200], world["table"][b - 1], 2, 3, b)
            for b in (1, 2)}
    blobs = []
    for seq, b in ((1, 1), (2, 2)):
        upto = [fp.segments[0]] + [segs[k] for k in (1, 2)[:seq]]
        y = FixedPointForest.from_words(upto, abi.input_frac_bits, abi.leaf_frac_bits).predict_q(X[:4])
        blobs.append(write_segment_blob(segs[b], abi, seq, security_counter=1, base_id=base_id, local_key=KEY,
                                        tests_x=X[:4], tests_y=y, band=b, device_id=UNIT.device_id, n_blobs=2,
                                        prev_sig=link(blobs[-1]) if blobs else bytes(32)))
    c = CPersonaliser(world["cfg"], fp.segments[:1], abi, world["table"], UNIT)
    assert c.device.install(b"".join(blobs)) == Status.OK
    for band, use in ((1, [1]), (2, [2]), (0, [1, 2])):
        ref = FixedPointForest.from_words([fp.segments[0]] + [segs[k] for k in use], abi.input_frac_bits,
                                          abi.leaf_frac_bits).predict_q(X)
        assert np.array_equal(c.view_predict(band, X), ref), band
    py = P.Personaliser(world["cfg"], fp.segments[:1], abi, world["table"], UNIT)
    py.ab.active = [(segs[1], 1, None), (segs[2], 2, None)]
    py.band = 2
    assert np.array_equal(py.model().predict_q(X), c.view_predict(2, X))


def test_detector_thresholds_are_exact(world):
    """Synthetic shank velocity: swings peaking exactly at hs_arm (must not arm) or one above (arms),
    falling exactly to hs_fire (fires): C and Python see the same heel strikes."""
    cfg = world["cfg"]
    period = 1000
    t = np.arange(period)
    X = []
    for k, peak in enumerate([cfg.hs_arm + 1, cfg.hs_arm, cfg.hs_arm + 1, cfg.hs_arm + 1, cfg.hs_arm, cfg.hs_arm + 1]):
        sv = np.where(t < 700, cfg.hs_fire + 1 + (peak - cfg.hs_fire - 1) * t // 700,
                      np.where(t < 800, peak, cfg.hs_fire)).astype(np.int64)
        x = np.zeros((period, 4), np.int64)
        x[:, cfg.hs_feature] = sv
        x[:, [f for f in range(4) if f != cfg.hs_feature]] = (t[:, None] * 7 + 1000 * k) % 3000
        X.append(x)
    X = np.concatenate(X).astype(np.int16)
    py, c, ev_py, ev_c, _ = _both(world, X)
    _same(py, c, ev_py, ev_c)
    assert c.counters["cycles"] >= 2


SANITIZED_TESTS = "real_gait or adversarial or resample or power or detector or two_speed or study_size or clinic_segments or rig_"


def test_c_task_is_clean_under_asan_ubsan():
    """The C tests above again, on the -fsanitize=address,undefined build of the task + loader +
    fitter (a child process with the ASan runtime preloaded; any report fails it)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from forestgen.firmware.personalise_c import SANITIZE_ENV

    libasan = subprocess.run(["gcc", "-print-file-name=libasan.so"], capture_output=True, text=True).stdout.strip()
    if not Path(libasan).is_file():
        if os.environ.get("CI") == "true":  # as needs.tool_or_skip: CI must run it (install.sh's gcc has it)
            pytest.fail("CI=true but gcc's libasan.so is missing")
        pytest.skip("gcc's libasan.so is not installed")
    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, SANITIZE_ENV: "1"}
    # compile first without the preloaded runtime (gcc must not run under it); importing it here fails, fine
    subprocess.run([sys.executable, "-c", "from forestgen.firmware.personalise_c import load_lib; load_lib()"], env=env,
                   cwd=repo, capture_output=True, timeout=600)
    env.update(LD_PRELOAD=libasan, ASAN_OPTIONS="detect_leaks=0", UBSAN_OPTIONS="halt_on_error=1")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", str(Path(__file__)),
                        "-k", SANITIZED_TESTS], env=env, cwd=repo, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0 and "11 passed" in r.stdout, (r.stdout[-3000:], r.stderr[-3000:])


def test_personalise_command_prints_the_table(tmp_path, capsys):
    from forestgen.cli import main
    from forestgen.data.features import FEATURE_UNITS, FeatureConfig, build_dataset
    from forestgen.data.gait import load_cycles
    from forestgen.forest.hybrid import HybridForestRegressor
    from forestgen.forest.modelio import feature_pipeline, save_model

    config = FeatureConfig("thigh4", causal=True)
    ds = build_dataset(load_cycles(), config)
    train = ds.groups != "2014004"
    model = HybridForestRegressor(n_estimators=10, max_depth=6, random_state=0).fit(ds.X[train], ds.y[train])
    save_model(model, tmp_path / "m.npz", {"feature_names": list(config.names), "feature_pipeline": feature_pipeline(config),
                                           "feature_units": [FEATURE_UNITS[n] for n in config.names]})
    assert main(["personalise", str(tmp_path / "m.npz"), "--subject", "2014004", "--cycles", "C4/r", "C4/l",
                 "--repeats", "4", "--write-normative", str(tmp_path / "fg_normative.h")]) == 0
    out = capsys.readouterr().out
    header = (tmp_path / "fg_normative.h").read_text()
    assert "2014004 left out" in header and "#define FG_NORMATIVE_ROWS 200u" in header
    assert "| cycles seen | rejected short |" in out and "installed" in out
    assert "yes, 0 mismatching words" in out and "not scored" in out and "R²" not in out
    # the held-out folds: every fold's walk, C == Python, the scored strides base -> device
    assert main(["personalise", str(tmp_path / "m.npz"), "--subject", "2014004"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| fit C")]
    assert len(rows) == 4 and all("| yes |" in r for r in rows)  # C == Python on every fold
    assert "fit C4/r, judge C4/l" in out and "fit C5/l, judge C5/r" in out and "→" in rows[0]


@pytest.mark.target
def test_qemu_study_update_in_thread_mode_never_delays_a_tick(world, tmp_path):
    """The study's update (100 trees of depth 10) fitted and streamed into the slot in thread mode while
    the tick runs from SysTick, on qemu (-icount: 1 instruction = 1 ns; a tick every 100 000
    instructions, fewer than 1 ms of a 168 MHz M4), the flash stalling its bank as an STM32F4's
    typically does (a 128 KB sector erase 1 s, a word 16 µs) in a bank the tick does not read: every one
    of the 5 780 ticks meets its deadline while the install runs for over a thousand ticks, and the
    device does exactly what the Python specification does. With a period shorter than the ISR the
    check fails."""
    from forestgen.firmware.personalise_qemu import STM32F4_TYPICAL, run_on_qemu

    from helpers import tool_or_skip

    tool_or_skip("qemu-system-arm", "the interrupt-driven personalisation proof")
    tool_or_skip("arm-none-eabi-gcc", "the interrupt-driven personalisation proof")
    X = world["stream"].X
    cfg = P.PersonaliseConfig(**{**world["cfg"].__dict__, "n_trees": 100, "max_depth": 10})
    q = run_on_qemu(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT, X, tmp_path / "ok",
                    flash=STM32F4_TYPICAL)
    py = P.Personaliser(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT)
    ev = P.run_stream(py, X)
    assert q.status == 0 and q.ticks == X.shape[0] and q.late == 0
    assert q.max_latency_instr + q.max_isr_instr < q.period_instr
    assert [e for _, e in q.events] == [e for _, e in ev] and q.counters == py.counters
    assert q.blobs == py.blobs and len(q.blobs[0]) > 80_000
    # the flash stalled for more than a thousand ticks (one sector erase, ~10 700 program units),
    # the fit and install ran across them, and the model the tick walked afterwards was base + 100 trees
    assert q.erases == 1 and q.programs > 10_000 and q.stall_instr > 1_000 * q.period_instr
    assert q.events[0][0] - ev[0][0] > 1_000 and q.first_erase_tick >= ev[0][0]
    assert q.max_isr_instr > 5_000
    tight = run_on_qemu(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], UNIT, X[:300],
                        tmp_path / "tight", instr_per_tick=400)
    assert tight.max_isr_instr > tight.period_instr and tight.late > 0


@pytest.mark.target
def test_qemu_measured_torque_target_never_delays_a_tick_and_equals_python(world, tmp_path):
    """The rig's path on qemu: the SysTick ISR feeds the recorded ankle moment to fg_pers_sample_rig
    beside x, the task gates it (one cycle carries int32 extremes: TORQUE), fits the study's update
    (100 trees, depth 10) to the next cycle's measured torque, streams it into the slot while the flash
    stalls at the STM32F4's typical times, and judges the trial on later cycles' measured torque:
    0 late ticks, the events, counters and image of the Python specification (confirm after 2 good
    cycles, so that the 5 780-tick stream holds the rejection, the install and the confirm)."""
    from forestgen.firmware.personalise_qemu import STM32F4_TYPICAL, run_on_qemu

    from helpers import tool_or_skip

    tool_or_skip("qemu-system-arm", "the interrupt-driven personalisation proof")
    tool_or_skip("arm-none-eabi-gcc", "the interrupt-driven personalisation proof")
    s = world["stream"]
    tau = P.rig_torque_q(s.torque, world["fp"].leaf_frac_bits)
    a, _ = _cycle_ticks(world, 1)
    tau[a + 300], tau[a + 310] = 2**31 - 1, -(2**31)  # the first detected cycle: beyond the envelope, no torque
    cfg = _rig(world, target_measured=1, n_trees=100, max_depth=10, confirm_cycles=2)
    q = run_on_qemu(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT, s.X, tmp_path / "rig",
                    flash=STM32F4_TYPICAL, tau=tau)
    py = P.Personaliser(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT)
    ev = P.run_stream(py, s.X, tau=tau)
    assert q.status == 0 and q.ticks == s.X.shape[0] and q.late == 0
    assert q.max_latency_instr + q.max_isr_instr < q.period_instr
    assert [e for _, e in q.events] == [e for _, e in ev] == ["rejected", "installed", "good", "confirmed"]
    assert q.counters == py.counters and q.counters["rejected"]["torque"] == 1
    assert q.blobs == py.blobs and len(q.blobs[0]) > 80_000  # the same node words, the same sealed image
    fitted = next(e for e in py.log if e["event"] == "installed")
    assert np.array_equal(fitted["target"], fitted["measured"])  # fitted to the cycle's measured torque
    assert not np.array_equal(fitted["target"], world["table"][fitted["band"] - 1])
    assert q.erases == 1 and q.programs > 10_000 and q.events[1][0] - ev[1][0] > 1_000  # the stalls ran


@pytest.mark.target
def test_qemu_erasing_the_bank_the_tick_reads_is_refused_or_delays_ticks(world, tmp_path):
    """One flash bank holds the tick's code and both slots (a single-bank STM32F405/407 with the ISR in
    flash): with the board descriptor saying so, the task's install is refused (FG_ERR_BANK) before
    anything is erased and no tick is late; with a descriptor that wrongly puts the tick elsewhere the
    erase's stall (5 ms here) reaches the ISR and ticks are late: the stall model can fail."""
    import dataclasses

    from forestgen.firmware.personalise_qemu import FlashModel, run_on_qemu
    from forestgen.update.blob import Status

    from helpers import tool_or_skip

    tool_or_skip("qemu-system-arm", "the interrupt-driven personalisation proof")
    tool_or_skip("arm-none-eabi-gcc", "the interrupt-driven personalisation proof")
    X = world["stream"].X[900:2200]  # from just before a heel strike: the first cycle ends at tick ~1 030
    single = FlashModel(sector_size=4096, slot_sectors=4, bank_size=10 * 4096, tick_banks=1, erase_us=5_000,
                        word_us=16)
    args = (world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], UNIT, X)
    safe = run_on_qemu(*args, tmp_path / "refused", flash=single)
    assert safe.late == 0 and safe.erases == 0 and safe.last_status == Status.BANK
    assert safe.counters["failed"] == 1 and safe.counters["installed"] == 0 and not safe.blobs
    wrong = run_on_qemu(*args, tmp_path / "wrong", flash=dataclasses.replace(single, tick_banks=0, tick_in_banks=1))
    assert wrong.counters["installed"] == 1 and wrong.isr_stalled > 0 and wrong.late > 0
    assert wrong.max_isr_instr > wrong.period_instr


def test_a_missed_heel_strike_merges_two_strides_and_is_rejected_long(world):
    """Fast walking with one heel strike the detector misses (the shank velocity kept just above the fire
    level from one swing to the next): the merged cycle is two strides, short enough for max_samples
    (~1.9 s < 2.0 s) and banded comfortable by its length; it holds two swings (rises above hs_arm from
    below hs_arm / 2), which no real stride has, and is rejected LONG by C and Python alike."""
    cfg = world["cfg"]
    st = P.walking_stream(SUBJECT, DeviceFeatureConfig.from_forest(world["fp"]), (("C5", "r"), ("C5", "l")), 3)
    X, hs = st.X.copy(), cfg.hs_feature
    v = X[:, hs].astype(int)
    k = int(st.heel_strikes[3])  # a heel strike in the middle of the stream
    before = k - int(np.flatnonzero(v[:k][::-1] > cfg.hs_arm)[0])  # the end of the swing before it
    after = k + int(np.flatnonzero(v[k:] > cfg.hs_arm)[0])  # the start of the next swing
    lift = max(1, cfg.hs_arm // 8)  # above the fire level (0), below the re-arm level (hs_arm / 2)
    X[before:after, hs] = np.maximum(X[before:after, hs], lift)
    py, c, ev_py, ev_c, _ = _both(world, X)
    _same(py, c, ev_py, ev_c)
    merged = [e for e in py.log if e["event"] == "rejected"]
    assert py.counters["rejected"]["long"] == 1 and len(merged) == 1
    span = int(st.heel_strikes[4] - st.heel_strikes[2]) // cfg.decimate  # its samples: two strides
    assert span < cfg.max_samples and span > cfg.fast_below  # too short for the length rule, banded comfortable
    plain = P.Personaliser(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT)
    P.run_stream(plain, st.X)  # the same walk with the strike detected: one cycle more, none too long
    assert plain.counters["rejected"]["long"] == 0 and plain.counters["cycles"] == py.counters["cycles"] + 1


STILL_SAMPLES = round(P.STILL_S * P.KEEP_HZ)  # the safe window: 1 s standing still (docs/personalise.md)


def _single_bank(w, **kw):
    """The configuration of a single-bank part: an install the bank rule refuses waits for the window."""
    return P.single_bank_config(w["cfg"], w["fp"], **kw)


def test_unsafe_configurations_are_refused_in_c_and_python(world):
    """A deferred install holds the motor at zero: it needs the application's consent (window_request = 1)
    and a ramp back (release_step >= 1); the do-no-harm bound, the bound check and the confirm mode have
    their ranges. fg_pers_init and PersonaliseConfig refuse the same configurations."""
    from forestgen.core.errors import DataError
    from forestgen.firmware.personalise_c import CPersonaliser
    from forestgen.update.abslots import FlashGeometry

    good = _single_bank(world)
    assert good.window_request == 1 and good.release_step >= 1
    CPersonaliser(good, world["fp"].segments[:1], world["abi"], world["table"], UNIT)  # accepted
    for bad in (dict(window_request=0), dict(release_step=0), dict(delta=-1), dict(delta=2**30), dict(bound_pct=101),
                dict(confirm_mode=2)):
        fields = {**good.__dict__, **bad}
        with pytest.raises(DataError):
            P.PersonaliseConfig(**fields)
        c = CPersonaliser(good, world["fp"].segments[:1], world["abi"], world["table"], UNIT,
                          geometry=FlashGeometry(sector_size=4096, slot_sectors=4))
        raw = c.ffi.new("fg_pers_config_t *", {**good.c_fields(), **bad})
        assert c.lib.fg_pers_init(c._p, raw, c.device._ab, c._norm) == Status.STATE, bad


def _walk_stop_walk(w):
    return P.walk_stop_walk(w["stream"].X, w["fp"].feature_names)


def test_single_bank_install_waits_for_the_window_and_never_comes_without_it(world):
    """A single-bank part (one bank: the tick's code and both slots): while walking the bank rule refuses
    the install (FG_ERR_BANK, nothing erased) and the task keeps the gated cycle pending; later cycles are
    counted BUSY and the flash is untouched. It is installed only in the window - standing still, and
    with window_request only once the application asks - with the motor output at zero while it runs;
    a power cut during that install reboots the model the device ran before."""
    from forestgen.firmware.personalise_c import CPersonaliser
    from forestgen.update.abslots import FlashGeometry

    geo = FlashGeometry(sector_size=4096, slot_sectors=4, bank_size=10 * 4096, tick_banks=1)
    X = world["stream"].X
    assert _single_bank(world).window_request == 1  # the motor is held for the install: consent by default
    walking = CPersonaliser(_single_bank(world), world["fp"].segments[:1], world["abi"], world["table"], UNIT,
                            geometry=geo)
    walking.lib.fg_pers_request_install(walking._p, 1)  # consent given, but walking never looks still
    flash = walking.device.flash_image()
    ev, _ = walking.run(X)  # the window never comes
    assert [e for _, e in ev] == ["deferred"] + ["rejected"] * (len(ev) - 1) and len(ev) >= 4
    assert walking.counters["rejected"]["busy"] == len(ev) - 1 and walking.counters["fitted"] == 0
    assert walking._p.pending == 1 and walking.last_status == Status.BANK
    assert walking.device.flash_ops == 0 and walking.device.flash_image() == flash
    motor = walking.last_run["motor"]
    assert np.array_equal(motor, world["fp"].predict_q(X))  # no hold: the motor got the model's command
    v = np.abs(X[::10, world["cfg"].hs_feature].astype(int)) <= _single_bank(world).still_vel
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], v.astype(int), [0]]))))[::2]
    assert runs.max() * 10 < STILL_SAMPLES  # walking never looks still for long (2014001: at most 2 samples)
    Xs, n_walk = _walk_stop_walk(world)
    ask = CPersonaliser(_single_bank(world, release_step=10), world["fp"].segments[:1], world["abi"],
                        world["table"], UNIT, geometry=geo)
    ev, _ = ask.run(Xs[: n_walk + 1400])  # standing, but the application has not asked
    assert [e for _, e in ev] == ["deferred"] and ask.device.flash_ops == 0
    ask.lib.fg_pers_request_install(ask._p, 1)
    rest = Xs[n_walk + 1400 :]
    ev, _ = ask.run(rest)
    out = ask.last_run["motor"]  # what reached the motor (the model's output through the bound and the hold)
    k = ev[0][0]
    assert [e for _, e in ev][:1] == ["installed"] and ask._p.held_ticks >= 1 and out[k] == 0
    # into the hold: the standing command (~ -0.01 N·m/kg, more than the step of 10 here) falls to 0 by
    # at most release_step a tick, and only then is the hold acknowledged (the erase may start)
    first0 = int(np.flatnonzero(out[: k + 1] == 0)[0])
    assert first0 > 2 and abs(int(out[0])) > 2 * ask.cfg.release_step
    assert np.abs(np.diff(out[: first0 + 1].astype(int))).max() <= ask.cfg.release_step
    py = P.Personaliser(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], UNIT)
    P.run_stream(py, Xs[:n_walk])
    assert ask.blobs[:1] == py.blobs[:1]  # the pending cycle's segment, as the specification fits it at once
    # after the hold the command returns from 0 by at most release_step a tick (10 here: the standing
    # command, -0.01 N·m/kg, is within the default step), then follows base + segment
    after = FixedPointForest.from_words([world["fp"].segments[0], py.log[0]["segment"]],
                                        world["abi"].input_frac_bits, world["abi"].leaf_frac_bits).predict_q(rest)
    step = ask.cfg.release_step
    after = delta_clamp(after, world["fp"].predict_q(rest), ask.cfg.delta)  # through the do-no-harm bound
    ramp = np.flatnonzero(out[k + 1 :] == after[k + 1 :])[0]
    assert ramp > 1 and np.abs(np.diff(out[k : k + 2 + ramp])).max() <= step and ask._p.ramping == 0
    j = ev[1][0] + 1  # (until the stop's cycle, of the fast band by its length, switches the speed-aware view)
    assert ramp < 50 and np.array_equal(out[k + 1 + ramp : j], after[k + 1 + ramp : j])
    # power cut during the window's install: the pending cycle lived in RAM, the half-written slot has no
    # record, the loader boots what ran before (the base)
    probe = CPersonaliser(_single_bank(world), world["fp"].segments[:1], world["abi"], world["table"], UNIT,
                          geometry=geo)
    probe.lib.fg_pers_request_install(probe._p, 1)  # consent given up front: the standstill opens the window
    ev, _ = probe.run(Xs)
    k = [t for t, e in ev if e == "installed"][0]
    n_ops = probe.device.flash_ops
    for cut in (1, n_ops // 2, n_ops - 5):
        c = CPersonaliser(_single_bank(world), world["fp"].segments[:1], world["abi"], world["table"], UNIT,
                          geometry=geo)
        c.lib.fg_pers_request_install(c._p, 1)
        c.run(Xs[:k])
        c.device.power_cut_at(cut)
        c.run(Xs[k : k + 1])
        assert c.counters["installed"] + c.counters["failed"] == 1
        c.device.boot()
        assert c.device.state["slot"] == -1 and np.array_equal(c.device.predict(X[:50]),
                                                                world["fp"].predict_q(X[:50])), cut


@pytest.mark.target
def test_qemu_single_bank_install_is_deferred_to_a_stop_with_the_motor_held(world, tmp_path):
    """The deferred install on qemu (a single-bank STM32F405/407: the tick's code and both slots in one
    bank, typical times: the 128 KB sector erase stalls the bank 1 s): while the user walks the install is
    deferred and no tick is late; after 1 s of standing still the task holds the motor output, the tick
    acknowledges, the erase stalls the tick (late, expected) and no nonzero command reaches the motor while
    the model asks for torque; walking resumes on the trial, which is confirmed. Walking on instead, the
    install stays pending and the flash untouched. A period of 20 000 instructions (a 10-tree update):
    fewer than a 168 MHz M4's 1 ms."""
    from forestgen.firmware.personalise_qemu import STM32F405_SINGLE_BANK, run_on_qemu

    from helpers import tool_or_skip

    tool_or_skip("qemu-system-arm", "the interrupt-driven personalisation proof")
    tool_or_skip("arm-none-eabi-gcc", "the interrupt-driven personalisation proof")
    Xs, n_walk = _walk_stop_walk(world)
    q = run_on_qemu(_single_bank(world), world["fp"].segments[:1], world["abi"], world["table"], UNIT, Xs,
                    tmp_path / "single", instr_per_tick=20_000, flash=STM32F405_SINGLE_BANK,
                    request_tick=n_walk)  # the application consents as the user stops (sits down)
    assert q.status == 0 and q.ticks == Xs.shape[0]
    assert [e for _, e in q.events] == ["deferred", "installed", "rejected", "good", "good", "confirmed"]
    deferred, installed = q.events[0][0], q.events[1][0]
    assert deferred < n_walk and q.deferred == 1 and q.pending == 0
    # walking (and standing before the window): every tick on time
    assert q.late == 0 and q.hold_first >= n_walk + 10 * (STILL_SAMPLES - 1)
    # the window: the erase ran while the tick held the motor at zero; the model asked for torque meanwhile
    assert q.hold_first <= q.first_erase_tick <= q.hold_last < installed and q.erases == 1
    assert q.erases_unheld == 0 and q.isr_stalled >= 1 and q.late_held >= 1
    assert q.max_isr_stall_instr > 900 * q.period_instr  # the 1 s erase stalled the tick
    assert q.motor_held == 0 and q.motor_stalled == 0 and q.model_held == q.held > 0
    py = P.Personaliser(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], UNIT)
    P.run_stream(py, Xs[:n_walk])
    assert q.blobs[:1] == py.blobs[:1] and q.counters["confirmed"] == 1
    # the window never comes (walking on): the install stays pending, nothing is erased or programmed
    walk = run_on_qemu(_single_bank(world), world["fp"].segments[:1], world["abi"], world["table"], UNIT,
                       world["stream"].X[900:3900], tmp_path / "walking", instr_per_tick=20_000,
                       flash=STM32F405_SINGLE_BANK, request_tick=0)  # consent, but the user never stops
    assert [e for _, e in walk.events] == ["deferred", "rejected", "rejected"] and walk.pending == 1
    assert walk.erases == walk.programs == walk.held == walk.late == 0 and walk.counters["fitted"] == 0


def test_two_speed_bands_keep_one_local_segment_each(world):
    """Comfortable then fast walking (2014004 C4 then C5): the comfortable segment is confirmed, then
    carried (re-sequenced, re-sealed, same node words) into the image after the new fast one; a trial
    ended by a cycle of the other band is rolled back; the band views run base + that band's segment."""
    from forestgen.update.blob import read_blob, split_image

    cycles = [("C4", "r"), ("C4", "l")] * 3 + [("C5", "r"), ("C5", "l")] * 3
    stream = P.walking_stream("2014004", DeviceFeatureConfig.from_forest(world["fp"]), cycles, 1)
    py, c, ev_py, ev_c, _ = _both(world, stream.X)
    _same(py, c, ev_py, ev_c)
    assert [e for _, e in ev_c] == ["installed", "good", "good", "confirmed", "installed", "other_band", "installed",
                                    "good", "good", "confirmed"]
    first, last = split_image(c.blobs[0]), split_image(c.blobs[-1])
    assert len(first) == 1 and len(last) == 2
    new, carried = read_blob(last[0]), read_blob(last[1])
    assert carried.header["band"] == 1 and new.header["band"] == 2 and new.seq == 1 and carried.seq == 2
    assert np.array_equal(carried.nodes, read_blob(first[0]).nodes)
    assert carried.security_counter == new.security_counter == 2 and c.device.state["n_segments"] == 3
    X = stream.X[::50]
    fp, abi = world["fp"], world["abi"]
    from forestgen.fixed.fixedpoint import FixedSegment

    for band, blob in ((1, carried), (2, new)):
        ref = FixedPointForest.from_words([fp.segments[0], FixedSegment(blob.nodes, blob.roots, blob.n_trees, blob.weight)],
                                          abi.input_frac_bits, abi.leaf_frac_bits).predict_q(X)
        assert np.array_equal(c.view_predict(band, X), ref), band


@pytest.mark.target
@pytest.mark.parametrize("target", ["normative", "measured"])
def test_m4_cost_of_the_installing_step_is_measured_on_the_devices_bytes(world, tmp_path, target):
    """`forestgen personalise --m4-cost`'s measurement on the small segment: the emulated step installs
    exactly the Python specification's image, integer only, and its cost splits into the named parts;
    with the rig's torque channel fed by the tick side (fg_pers_sample_rig) and the measured target too."""
    from forestgen.firmware.personalise_m4 import markdown, measure_step_m4

    from helpers import tool_or_skip

    tool_or_skip("arm-none-eabi-gcc", "the Cortex-M4 cost of the personalisation step")
    X, cfg, tau = world["stream"].X[:2300], world["cfg"], None
    if target == "measured":
        cfg, tau = _rig(world, target_measured=1), P.rig_torque_q(world["stream"].torque[:2300], world["fp"].leaf_frac_bits)
    m = measure_step_m4(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT, X, tmp_path, tau=tau)
    assert m["target"] == target
    assert m["image_bytes"] > 3000 and m["chunk_trees"] == 10 and m["flash_ops"] > m["image_bytes"] // 8
    assert sum(m["groups"].values()) == m["instructions"] and m["groups"]["fit (fg_fit_segment in chunks)"] > m["instructions"] / 3
    assert m["groups"]["MAC (BLAKE2b, Monocypher)"] > 0 and m["groups"]["validation from flash"] > 0
    assert 0 < m["ms"] < m["ms_5ws"] and 1000 < m["stack_bytes"] < 16384 and m["ram"]["task (fg_pers_t)"] > 8192
    table = markdown(m, "forestgen personalise base.npz --subject 2014001 --m4-cost")
    assert "| peak RAM (static + stack) |" in table and "ms** at 168 MHz" in table


def test_clinic_segments_are_carried_into_local_images_resealed(world):
    """A confirmed clinic update (an Ed25519-signed pair-layout segment, release 1) is carried into the
    device's own image after the new segment: the same bytes (node words, layout table, self-test
    inputs) re-sealed with the board key, seq 2, counter release 1 | 1 (the clinic's release 2 still
    outranks it); C == Python byte for byte; the loop runs base + clinic + local segment, also after a
    reboot (the carried blob verified by its MAC); a cycle of the other band carries it again."""
    import sys

    from forestgen.core.paths import REPO_DIR
    from forestgen.firmware.personalise_c import CPersonaliser
    from forestgen.update.blob import SIG_ED25519, read_blob, release_counter, split_image

    sys.path.insert(0, str(REPO_DIR))
    from fuzz import seeds

    key = seeds.test_key()
    fp, abi, X = world["fp"], world["abi"], world["stream"].X
    seg = forestgen.fit_segment_q(X[500:700], world["table"][0], 6, 4, 99)
    two = FixedPointForest([fp.segments[0], seg], abi.input_frac_bits, abi.leaf_frac_bits, layout=["preorder", "pair"])
    tx = X[::700][:6]
    clinic = write_segment_blob(seg, abi, 1, security_counter=release_counter(1), base_id=base_identity(fp.segments[:1], abi),
                                key=key, tests_x=tx, tests_y=two.predict_q(tx), tables=two.tables[1],
                                device_id=UNIT.device_id)
    assert clinic[HEADER_OFFSETS["sig_kind"]] == SIG_ED25519 and clinic[HEADER_OFFSETS["layout"]] == 1
    cfg = P.PersonaliseConfig(**{**world["cfg"].__dict__, "worse_pct": 1000, "bound_pct": 100})  # the carry, not the fit
    py = P.Personaliser(cfg, fp.segments[:1], abi, world["table"], UNIT)
    py.install_clinic(clinic, key.public_key)
    c = CPersonaliser(cfg, fp.segments[:1], abi, world["table"], UNIT, public_key=key.public_key)
    assert c.device.install(clinic) == Status.OK and c.device.confirm() == Status.OK
    c.init()
    ev_py = P.run_stream(py, X)
    ev_c, out = c.run(X)
    _same(py, c, ev_py, ev_c)
    assert [e for _, e in ev_c][:4] == ["installed", "good", "good", "confirmed"]
    new, carried = (read_blob(b) for b in split_image(c.blobs[0]))
    assert carried.header["sig_kind"] == SIG_LOCAL and carried.seq == 2 and new.seq == 1
    assert carried.security_counter == new.security_counter == release_counter(1) + 1
    assert carried.header["layout"] == 1 and np.array_equal(carried.nodes, seg.nodes)
    assert split_image(c.blobs[0])[1][HEADER_SIZE:-68 - 4 * 6] == clinic[HEADER_SIZE:-68 - 4 * 6]  # same payload, tests x
    model = FixedPointForest.from_words([fp.segments[0], seg, py.log[0]["segment"]], abi.input_frac_bits,
                                        abi.leaf_frac_bits)
    k = ev_c[3][0] + 1
    assert np.array_equal(out[k:], model.predict_q(X[k:]))
    assert c.device.boot() == Status.OK and c.device.state["boot"] == BootKind.CONFIRMED
    assert c.device.state["n_segments"] == 3 and np.array_equal(c.device.predict(X[:300]), model.predict_q(X[:300]))
    release2 = write_segment_blob(seg, abi, 1, security_counter=release_counter(2), base_id=base_identity(fp.segments[:1], abi),
                                  key=key, tests_x=tx, tests_y=two.predict_q(tx), device_id=UNIT.device_id)
    assert c.device.install(release2) == Status.OK  # the clinic's next release outranks every local fit


def test_devicefit_outputs_are_what_the_c_loop_ran_and_the_host_fit_is_fastfits_trees(world):
    """forestgen.study.devicefit's measurement: run_outputs of the Python task equals the C loop's model
    output at every tick; the host fit's segment is fastfit's trees on the same cycle, leaves rounded."""
    from forestgen.firmware.personalise_c import CPersonaliser
    from forestgen.fixed.fixedpoint import FixedSegment
    from forestgen.forest.fastfit import fit_forest
    from forestgen.study.devicefit import HostFitPersonaliser, run_outputs

    X, cfg, abi = world["stream"].X, world["cfg"], world["abi"]
    ev, out = run_outputs(P.Personaliser(cfg, world["fp"].segments[:1], abi, world["table"], UNIT), X)
    ev_c, out_c = CPersonaliser(cfg, world["fp"].segments[:1], abi, world["table"], UNIT).run(X)
    assert ev == ev_c and np.array_equal(out, out_c)
    host = HostFitPersonaliser(cfg, world["fp"].segments[:1], abi, world["table"], UNIT)
    run_outputs(host, X[: ev[0][0] + 1])  # up to the first install
    first = host.log[0]
    seg = first["segment"]
    trees = fit_forest(first["X"].astype(float), first["target"].astype(float), cfg.n_trees, cfg.max_depth, cfg.seed)
    ends = [*seg.roots[1:].tolist(), seg.nodes.size]
    for t, tree in enumerate(trees):
        one = FixedSegment(seg.nodes[seg.roots[t] : ends[t]], np.zeros(1, np.uint32), 1, 1)
        walk = FixedPointForest.from_words([one], abi.input_frac_bits, abi.leaf_frac_bits).predict_q(first["X"])
        assert np.array_equal(walk, np.rint(tree.predict(first["X"].astype(float))).astype(np.int64)), t


def _clinic_release(world, release: int, seed: int = 99) -> bytes:
    """A clinic release for this run's unit: one Ed25519-signed segment fitted on a cycle (release << 16)."""
    import sys

    from forestgen.core.paths import REPO_DIR
    from forestgen.update.blob import release_counter

    sys.path.insert(0, str(REPO_DIR))
    from fuzz import seeds

    fp, abi, X = world["fp"], world["abi"], world["stream"].X
    seg = forestgen.fit_segment_q(X[500:700], world["table"][0], 6, 4, seed)
    two = FixedPointForest.from_words([fp.segments[0], seg], abi.input_frac_bits, abi.leaf_frac_bits)
    tx = X[::700][:6]
    return write_segment_blob(seg, abi, 1, security_counter=release_counter(release), key=seeds.test_key(),
                              base_id=base_identity(fp.segments[:1], abi), tests_x=tx, tests_y=two.predict_q(tx),
                              device_id=UNIT.device_id)


def test_a_carried_clinic_segment_is_verified_again_in_the_slot(world):
    """What the task seals is what the clinic signed: the running clinic segment altered in flash after it
    was validated (no reboot since) is not carried into the device's image - its signature, checked again
    on the bytes in the slot, fails (SIGNATURE) and nothing is installed."""
    import sys

    from forestgen.core.paths import REPO_DIR
    from forestgen.firmware.personalise_c import CPersonaliser

    sys.path.insert(0, str(REPO_DIR))
    from fuzz import seeds

    cfg = P.PersonaliseConfig(**{**world["cfg"].__dict__, "worse_pct": 1000})
    c = CPersonaliser(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT,
                      public_key=seeds.test_key().public_key)
    clinic = _clinic_release(world, 1)
    assert c.device.install(clinic) == Status.OK and c.device.confirm() == Status.OK
    c.init()
    flash = bytearray(c.device.flash_image())
    slot0 = 2 * c.device.geometry.sector_size
    assert bytes(flash[slot0 : slot0 + len(clinic)]) == clinic
    leaf = next(i for i in range(clinic[HEADER_OFFSETS["n_nodes"]]) if i > 3)
    flash[slot0 + HEADER_SIZE + 4 * leaf] ^= 0x01  # one node word: the walk and the self-tests still run
    c.device.restore_flash(bytes(flash))
    events, _ = c.run(world["stream"].X[:2600])
    assert [e for _, e in events][0] == "failed" and c.last_status == Status.SIGNATURE
    assert not c.blobs and c.device.state["trial"] == 0 and c.counters["installed"] == 0


def test_after_a_fallback_below_the_floor_the_task_seals_nothing(world):
    """Release 1 confirmed, release 2 confirmed, release 2 rots, the boot falls back to release 1 (its
    counter below the floor): the task does not fit, carry or seal (ROLLBACK), C and Python alike, so
    release 1 is never laundered under floor + 1; the clinic's release 3 installs."""
    import sys

    from forestgen.core.paths import REPO_DIR
    from forestgen.firmware.personalise_c import CPersonaliser
    from forestgen.update.blob import read_blob, release_counter

    sys.path.insert(0, str(REPO_DIR))
    from fuzz import seeds

    key = seeds.test_key()
    r1, r2, r3 = (_clinic_release(world, r, 99 + r) for r in (1, 2, 3))
    c = CPersonaliser(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], UNIT, public_key=key.public_key)
    for r in (r1, r2):
        assert c.device.install(r) == Status.OK and c.device.confirm() == Status.OK
    flash = bytearray(c.device.flash_image())
    slot1 = (2 + c.device.geometry.slot_sectors) * c.device.geometry.sector_size
    flash[slot1 + HEADER_SIZE + 8] ^= 0x40  # bit rot in release 2
    c.device.restore_flash(bytes(flash))
    assert c.device.boot() == Status.OK and c.device.state["boot"] == BootKind.FALLBACK
    assert c.device.state["security_counter"] == release_counter(1) < c.device.state["security_floor"] == release_counter(2)
    c.init()
    py = P.Personaliser(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], UNIT)
    py.install_clinic(r1, key.public_key)
    py.ab.floor = release_counter(2)
    X = world["stream"].X[:2600]
    ev_py = P.run_stream(py, X)
    ev_c, _ = c.run(X)
    _same(py, c, ev_py, ev_c)
    assert ev_c and {e for _, e in ev_c} <= {"failed", "rejected", "skipped"} and "failed" in {e for _, e in ev_c}
    assert c.last_status == Status.ROLLBACK and not c.blobs and c.device.state["security_floor"] == release_counter(2)
    assert c.device.install(r2) == Status.ROLLBACK  # the floor does not go back ...
    assert c.device.install(r3) == Status.OK and read_blob(r3).security_counter == release_counter(3)  # ... a new release


def test_an_unprovisioned_unit_neither_fits_nor_seals(world):
    from forestgen.core.errors import ToolchainError
    from forestgen.firmware.personalise_c import CPersonaliser

    with pytest.raises(ToolchainError, match="PROVISION"):
        CPersonaliser(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], None)
    broken = Provision(UNIT.device_id, UNIT.board_key).record()
    broken = broken[:20] + bytes([broken[20] ^ 1]) + broken[21:]  # one bit of the device id, CRC not fixed
    with pytest.raises(ToolchainError, match="PROVISION"):
        CPersonaliser(world["cfg"], world["fp"].segments[:1], world["abi"], world["table"], broken)


# ------------------------------------------------------------------------------ latch, clinic confirmation


def test_a_latched_device_neither_fits_nor_installs_and_rolls_a_trial_back(world):
    """The loop's fallback latched (envelope or sensor, also restored at boot): a running trial is rolled back
    at once and every later cycle is taken unused (LATCHED), nothing is fitted or installed; C == Python."""
    X = world["stream"].X
    fb = np.zeros(X.shape[0], np.uint8)
    fb[2500:] = 1  # latched during the first trial
    py, c, ev_py, ev_c, _ = _both(world, X, fallback=fb)
    _same(py, c, ev_py, ev_c)
    names = [e for _, e in ev_c]
    assert names[0] == "installed" and ev_c[1] == (2500, "rolled_back") and set(names[2:]) == {"latched"}
    assert c.counters["installed"] == 1 and c._p.latched == py.latched == len(names) - 2 >= 2
    assert c.device.state["slot"] == -1  # back on the base
    fb[:] = 1  # latched from the first tick (a persisted latch): nothing ever fitted
    py, c, ev_py, ev_c, _ = _both(world, X, fallback=fb)
    _same(py, c, ev_py, ev_c)
    assert {e for _, e in ev_c} == {"latched"} and c.counters["fitted"] == 0 and c.device.flash_ops == 0


def test_clinic_mode_waits_for_the_clinics_signed_confirmation(world):
    """confirm_mode clinic: the judged trial keeps running as a trial (AWAITING) and is confirmed only by the
    clinic's Ed25519 signature over this device, base and trial image (counter, CRC); an unsigned, a
    foreign or a stale confirmation is refused; a reboot before it rolls the trial back (TEST record)."""
    from forestgen.firmware.personalise_c import CPersonaliser
    from forestgen.update.blob import local_key_id
    from forestgen.update.clinic import CONFIRM_TRIAL, sign_command
    from forestgen.update.signing import SigningKey

    clinic, other = SigningKey.from_seed(bytes(range(1, 33))), SigningKey.from_seed(bytes(range(2, 34)))
    cfg = P.PersonaliseConfig(**{**world["cfg"].__dict__, "confirm_mode": 1})
    X = world["stream"].X
    py = P.Personaliser(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT)
    ev_py = P.run_stream(py, X)
    c = CPersonaliser(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT, public_key=clinic.public_key)
    ev_c, _ = c.run(X)
    _same(py, c, ev_py, ev_c)
    assert [e for _, e in ev_c][:4] == ["installed", "good", "good", "awaiting"] and c.counters["confirmed"] == 0
    assert c.device.state["trial"] == 1 and c._p.awaiting == 1 and py.awaiting
    counter, crc = c.device.trial_image

    def sign(key, a=counter, b=crc):
        return sign_command(key, c.device.base_id, local_key_id(KEY), CONFIRM_TRIAL, a, b)

    assert crc == __import__("zlib").crc32(c.blobs[-1]) and counter == py.ab.trial_counter
    for bad in (sign(other), sign(clinic, a=counter - 1), sign(clinic, b=crc ^ 1), bytes(64)):
        assert c.clinic_confirm(bad) == Status.SIGNATURE and not py.clinic_confirm(bad, clinic.public_key)
    assert c.clinic_confirm(sign(clinic)) == Status.OK and py.clinic_confirm(sign(clinic), clinic.public_key)
    assert c.counters == py.counters and c.counters["confirmed"] == 1 and c.device.state["trial"] == 0
    assert c.clinic_confirm(sign(clinic)) == Status.STATE  # nothing awaits any more
    assert c.device.boot() == Status.OK and c.device.state["boot"] == BootKind.CONFIRMED
    waiting = CPersonaliser(cfg, world["fp"].segments[:1], world["abi"], world["table"], UNIT,
                            public_key=clinic.public_key)
    waiting.run(X)
    assert waiting.device.boot() == Status.OK and waiting.device.state["slot"] == -1  # the reboot rolled it back
