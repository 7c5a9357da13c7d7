"""The device personalises itself: the Python specification of ``firmware_sim/fg_personalise.c``
(docs/personalise.md). Same heel-strike detector, cycle buffer, integer resampling, gates, fit
(:func:`forestgen.fit_segment_q`), self-tests, device-local blob (sig_kind 2,
:func:`forestgen.update.blob.write_segment_blob` with ``local_key``: the board key of the unit's
provisioning record), trial, confirm and rollback, so the C task and :class:`Personaliser` produce the
same events, node words and blob bytes.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np

from ..core.errors import DataError
from ..core.paths import templates_dir
from ..core.version import __version__
from ..data.features import FeatureConfig, build_dataset
from ..data.gait import load_cycles, load_trial_timeseries
from ..data.normative import FAST_STRIDE_S, band_normative, shift_cycle
from ..fixed.fit_q import fit_segment_q
from ..fixed.fixedpoint import FixedPointForest, FixedSegment, quantize
from ..update.blob import (
    COUNTER_LOCAL_MASK,
    HEADER_OFFSETS,
    HEADER_SIZE,
    LINK_SIZE,
    SIG_ED25519,
    SIG_LOCAL,
    BaseAbi,
    LoaderLimits,
    Trust,
    base_identity,
    link,
    local_key_id,
    read_header,
    seal_local,
    split_image,
    validate_image,
    write_segment_blob,
)
from ..update.clinic import CONFIRM_TRIAL, verify_command
from ..update.provision import Provision
from .envelope import DEFAULT_DELTA, LIMIT_MAX, delta_clamp, delta_to_q
from .features import device_features, quantize_sensors

ROWS = 200
N_TESTS = 8
MAX_SAMPLES = 256  # FG_PERS_MAX_SAMPLES
MAX_TREES = 128  # FG_PERS_MAX_TREES
BAND_ANY, BAND_COMFORTABLE, BAND_FAST = 0, 1, 2
REASONS = ("short", "long", "range", "fit", "busy", "torque")
TAU_NONE = -(2**31)  # FG_PERS_TAU_NONE: a tick without a torque (fg_pers_sample on a rig)
EVENTS = ("none", "rejected", "skipped", "installed", "failed", "good", "confirmed", "rolled_back", "other_band",
          "deferred", "latched", "awaiting")
EV = {name: i for i, name in enumerate(EVENTS)}


@dataclass(frozen=True)
class PersonaliseConfig:
    """Mirror of ``fg_pers_config_t`` (units: the model's input / leaf Q formats, kept samples)."""

    n_features: int
    hs_feature: int
    hs_arm: int
    hs_fire: int
    decimate: int
    min_samples: int
    max_samples: int
    fast_below: int
    confirm_cycles: int
    feat_min: tuple[int, ...]
    feat_max: tuple[int, ...]
    span_min: tuple[int, ...]
    r2_min_q15: int = 0
    r2_skip_q15: int = 32769  # > 32768: never skip
    weight: int = 1
    speed_aware: int = 1
    worse_pct: int = 0  # no slack: a trial is confirmed only if no worse than the base (docs/personalise.md)
    rig_torque: int = 0  # 1: a measured torque channel beside x (gated, resampled; judges the trial)
    target_measured: int = 0  # 1 (needs rig_torque): fit to the cycle's measured torque, not the normative table
    tau_min: int = -32768  # rig_torque: a sample is valid in [tau_min, tau_max] (leaf Q format)
    tau_max: int = 32767
    tau_span_min: int = 0  # rig_torque: the cycle's torque span must reach this (stuck channel)
    seed: int = 0
    n_trees: int = 10
    max_depth: int = 6
    min_samples_split: int = 2
    min_samples_leaf: int = 1
    threshold_rule: int = 1  # FG_FIT_THRESHOLD_MID and 2 features per node: the configuration that meets issue
    max_features: int = 2  # 11's accuracy bar at the least M4 cost (docs/fit-q.md, "on-device candidates")
    # deferred install on a single-bank part (docs/personalise.md "Single-bank parts"; the C task only: the
    # specification has no flash banks, so it never defers): the safe window opens after still_samples kept
    # samples with |x[hs_feature]| <= still_vel (and the application's request with window_request); 0 = off
    still_samples: int = 0
    still_vel: int = 0
    window_request: int = 0
    release_step: int = 0  # after the hold the command returns from 0 by at most this per tick (leaf Q; >= 1 with a hold)
    delta: int = LIMIT_MAX  # the loop's do-no-harm bound (leaf Q); default_config: the export's default
    bound_pct: int = 25  # its bound held: at most this % of a judged cycle's rows needed the clamp (docs/personalise.md)
    confirm_mode: int = 0  # 0 device, 1 clinic: a judged trial waits for the clinic's signed confirmation

    def __post_init__(self) -> None:
        nf = self.n_features
        ok = (1 <= nf <= 16 and 0 <= self.hs_feature < nf and self.decimate >= 1
              and 2 <= self.min_samples <= self.max_samples <= MAX_SAMPLES and self.confirm_cycles >= 1
              and self.weight >= 1 and self.speed_aware in (0, 1) and 0 <= self.worse_pct <= 1000 and -32768 <= self.r2_min_q15 <= 32768
              and 1 <= self.n_trees <= MAX_TREES and len(self.feat_min) == nf == len(self.feat_max) == len(self.span_min)
              and self.threshold_rule in (0, 1) and 0 <= self.max_features <= 16
              and self.rig_torque in (0, 1) and self.target_measured in (0, self.rig_torque)
              and -32768 <= self.tau_min <= self.tau_max <= 32767 and 0 <= self.tau_span_min <= 65535
              and 0 <= self.still_samples <= 65535 and 0 <= self.still_vel <= 32767 and self.window_request in (0, 1)
              and 0 <= self.release_step <= 32767 and 0 <= self.delta <= LIMIT_MAX and 0 <= self.bound_pct <= 100
              and self.confirm_mode in (0, 1)
              # a deferred install holds the motor at zero: the application's consent and a ramp back
              and (self.still_samples == 0 or (self.window_request == 1 and self.release_step >= 1)))
        if not ok:
            raise DataError("invalid personalisation configuration (fg_pers_config_t rules, docs/personalise.md)")

    def c_fields(self) -> dict[str, Any]:
        """The ``fg_pers_config_t`` initialiser (cffi)."""
        names = ("n_features hs_feature hs_arm hs_fire decimate min_samples max_samples fast_below confirm_cycles "
                 "weight speed_aware worse_pct rig_torque target_measured tau_min tau_max tau_span_min r2_min_q15 "
                 "r2_skip_q15 seed still_samples still_vel window_request release_step delta bound_pct "
                 "confirm_mode").split()
        out: dict[str, Any] = {n: int(getattr(self, n)) for n in names}
        out.update(feat_min=list(self.feat_min), feat_max=list(self.feat_max), span_min=list(self.span_min),
                   fit={"n_trees": self.n_trees, "max_depth": self.max_depth, "n_features": self.n_features,
                        "min_samples_split": self.min_samples_split, "min_samples_leaf": self.min_samples_leaf,
                        "threshold_rule": self.threshold_rule, "max_features": self.max_features})
        return out


def resample_q(buf: np.ndarray, rows: int = ROWS) -> np.ndarray:
    """``fg_pers_resample``: m >= 2 int16 rows to ``rows`` rows, linear, rounded half up, exactly."""
    x = np.asarray(buf, dtype=np.int64)
    m, d = x.shape[0], rows - 1
    num = np.arange(rows, dtype=np.int64) * (m - 1)
    i, r = num // d, num % d
    nxt = np.minimum(i + 1, m - 1)
    v = x[i] * (d - r)[:, None] + x[nxt] * r[:, None]
    out = np.floor_divide(2 * v + d, 2 * d)
    return np.where((r == 0)[:, None], x[i], out).astype(np.int16)


def r2_at_least(pred: np.ndarray, target: np.ndarray, r2_q15: int) -> tuple[bool, int]:
    """``fg_pers_r2_at_least``: (R² >= r2_q15/32768 exactly, SSE) with n·SSE·2^15 <= (2^15 − r)·n·SST."""
    p, t = (np.asarray(a, dtype=np.int64) for a in (pred, target))
    sse = int(np.sum((p - t) ** 2))
    n = t.shape[0]
    sst_n = n * int(np.sum(t * t)) - int(np.sum(t)) ** 2
    return (sst_n != 0 and n * sse * 32768 <= (32768 - int(r2_q15)) * sst_n), sse


@dataclass
class _Ab:
    """What the task needs of the A/B layer: running segments (+ bands), trial, floor. An entry is
    (segment, band, self-test x) for a local blob, + its bytes for a clinic (Ed25519) blob."""

    base: list[FixedSegment]
    confirmed: list[tuple[Any, ...]] = field(default_factory=list)
    active: list[tuple[Any, ...]] = field(default_factory=list)
    trial: bool = False
    floor: int = 0
    trial_counter: int = 0
    running: int = 0  # security counter of the running image (0: the base alone)
    confirmed_counter: int = 0


class Personaliser:
    """The task of ``fg_personalise.c`` on a base model (its segments, Q formats, ABI) and a provisioned
    unit (its device id and board key: :class:`forestgen.update.provision.Provision`).

    Feed :meth:`sample` every tick and call :meth:`step` after it; the counters, events and
    blobs equal the C task's for the same inputs."""

    def __init__(self, cfg: PersonaliseConfig, base_segments: Sequence[Any], base_abi: BaseAbi,
                 normative: np.ndarray, unit: Provision, limits: LoaderLimits = LoaderLimits()) -> None:
        self.cfg, self.abi, self.unit, self.limits = cfg, base_abi, unit, limits
        self.key = unit.board_key
        self.clinic_key: bytes | None = None  # the root key the device trusts (install_clinic)
        self.normative = np.asarray(normative, dtype=np.int16).reshape(2, ROWS)
        self.base = [FixedSegment(np.asarray(s.nodes, np.uint32), np.asarray(s.roots, np.uint32), int(s.n_trees),
                                  int(s.weight)) for s in base_segments]
        self.base_id = base_identity(self.base[:1], base_abi)  # the validated base's (NAME_BASE_ID)
        self.ab = _Ab(self.base)
        self.phase = self.armed = self.recording = self.swings = self.in_swing = 0
        self.rows: list[np.ndarray] = []
        self.taus: list[int] = []
        self.overflow = self.tbad = False
        self.ready: tuple[np.ndarray, bool, np.ndarray, bool] | None = None
        self.band = BAND_ANY
        self.trial_band = BAND_ANY
        self.good = 0
        self.cycles = self.skipped = self.fitted = self.installed = self.confirmed = self.rolled_back = self.failed = 0
        self.latched = 0  # cycles not used because the loop's fallback was latched
        self.awaiting = False  # confirm_mode clinic: the judged trial waits for the clinic
        self.last_beyond = 0  # rows of the last judged cycle that needed the delta clamp
        self.rejected = dict.fromkeys(REASONS, 0)
        self.blobs: list[bytes] = []  # every image built (its blobs back to back), in order
        self.log: list[dict[str, Any]] = []  # one entry per step that did something

    # ------------------------------------------------------------------ models
    def _forest(self, segs: Sequence[tuple[Any, ...]]) -> FixedPointForest:
        return FixedPointForest.from_words(self.base + [s[0] for s in segs], self.abi.input_frac_bits,
                                           self.abi.leaf_frac_bits)

    def model(self) -> FixedPointForest:
        """What the loop runs now (``fg_pers_model``): base + active segments of the band (speed-aware)."""
        band = self.band if self.cfg.speed_aware else BAND_ANY
        return self._forest([a for a in self.ab.active if band == BAND_ANY or a[1] in (BAND_ANY, band)])

    def run(self, forest: FixedPointForest, X: np.ndarray) -> tuple[np.ndarray, int]:
        """``fg__pers_predict``: what the loop runs on ``forest`` for the rows ``X`` (its output held within
        ``delta`` of the base segment's, :func:`forestgen.device.envelope.delta_clamp`) and the rows that
        needed the clamp."""
        y = forest.predict_q(X)
        out = delta_clamp(y, forest.predict_q_base(X), self.cfg.delta)
        return out, int(np.count_nonzero(out != y))

    # ------------------------------------------------------------------ tick side
    def sample(self, x: np.ndarray, tau: int | None = None) -> None:
        """``fg_pers_sample`` (``tau`` None) / ``fg_pers_sample_rig``: one feature vector (int16,
        n_features) and the rig's torque (int32, leaf Q format, before saturation)."""
        tau = TAU_NONE if tau is None else int(tau)
        c = self.cfg
        keep = self.phase == 0
        self.phase = 0 if self.phase + 1 >= c.decimate else self.phase + 1
        if not keep:
            return
        v = int(x[c.hs_feature])
        if v > c.hs_arm:  # a swing; a new one only after falling below hs_arm / 2 (C's int division)
            if not self.in_swing:
                self.in_swing, self.swings = 1, min(self.swings + 1, 0xFFFF)
        elif v < int(c.hs_arm / 2):
            self.in_swing = 0
        if not self.armed:
            self.armed = int(v > c.hs_arm)
        elif v <= c.hs_fire:
            self.armed = 0
            if self.recording:
                self._push(x, tau)
                if self.ready is None:  # two swings: two strides merged by a missed heel strike, too long
                    self.ready = (np.array(self.rows, dtype=np.int16), self.overflow or self.swings > 1,
                                  np.array(self.taus, dtype=np.int16), self.tbad)
                else:
                    self.rejected["busy"] += 1
            self.recording, self.rows, self.taus, self.overflow, self.tbad = 1, [], [], False, False
            self.swings = 0
        if self.recording:
            self._push(x, tau)

    def _push(self, x: np.ndarray, tau: int) -> None:
        c = self.cfg
        if len(self.rows) >= c.max_samples:
            self.overflow = True
            return
        self.rows.append(np.asarray(x[: c.n_features], dtype=np.int16).copy())
        if c.rig_torque:  # saturated into [tau_min, tau_max]; a value outside marks the cycle
            self.tbad = self.tbad or not c.tau_min <= tau <= c.tau_max
            self.taus.append(min(max(tau, c.tau_min), c.tau_max))

    # ------------------------------------------------------------------ task side
    def step(self, envelope_fallback: bool = False) -> str:
        """``fg_pers_step``: process at most one finished cycle; returns the event name. ``envelope_fallback``:
        the loop's latched fallback (a running trial is rolled back, no cycle is fitted)."""
        if envelope_fallback:
            return self._latched_step()
        if self.ready is None:
            return "none"
        buf, too_long, taus, tbad = self.ready
        self.ready = None
        self.cycles += 1
        ev, info = self._process(buf, too_long, taus, tbad)
        self.log.append(dict(info, event=ev, cycle=self.cycles))
        return ev

    def _latched_step(self) -> str:
        if self.ab.trial:
            self._rollback()
            ev = "rolled_back"
        elif self.ready is not None:
            self.ready = None
            self.cycles += 1
            self.latched += 1
            ev = "latched"
        else:
            return "none"
        self.log.append({"event": ev, "cycle": self.cycles})
        return ev

    def clinic_confirm(self, signature: bytes, public_key: bytes) -> bool:
        """``fg_pers_clinic_confirm``: the clinic's signed confirmation of the trial awaiting it."""
        if not (self.awaiting and self.ab.trial):
            return False
        if not verify_command(public_key, signature, self.base_id, local_key_id(self.key), CONFIRM_TRIAL,
                              self.ab.trial_counter, zlib.crc32(self.blobs[-1])):
            return False
        self.ab.confirmed, self.ab.trial, self.ab.floor = list(self.ab.active), False, self.ab.trial_counter
        self.awaiting, self.confirmed = False, self.confirmed + 1
        return True

    def _gate(self, buf: np.ndarray, too_long: bool, taus: np.ndarray, tbad: bool) -> str | None:
        c = self.cfg
        if too_long:
            return "long"
        if buf.shape[0] < c.min_samples:
            return "short"
        lo, hi = buf.min(axis=0).astype(int), buf.max(axis=0).astype(int)
        for f in range(c.n_features):
            if lo[f] < c.feat_min[f] or hi[f] > c.feat_max[f] or hi[f] - lo[f] < c.span_min[f]:
                return "range"
        if c.rig_torque and (tbad or int(taus.max()) - int(taus.min()) < c.tau_span_min):
            return "torque"
        return None

    def _process(self, buf: np.ndarray, too_long: bool, taus: np.ndarray,
                 tbad: bool) -> tuple[str, dict[str, Any]]:
        c = self.cfg
        reason = self._gate(buf, too_long, taus, tbad)
        if reason is not None:
            self.rejected[reason] += 1
            return "rejected", {"reason": reason, "samples": int(buf.shape[0])}
        m = buf.shape[0]
        X = resample_q(buf)
        self.band = BAND_FAST if m - 1 < c.fast_below else BAND_COMFORTABLE
        norm = self.normative[self.band - 1]
        tq = resample_q(taus[:, None])[:, 0] if c.rig_torque else None  # the same rows, the same rule
        target = tq if c.target_measured else norm  # what the fit and the gates use
        judge = tq if c.rig_torque else norm  # what a trial cycle is judged on
        info: dict[str, Any] = {"samples": m, "band": self.band, "X": X, "target": target, "measured": tq}
        base_pred = self.run(self._forest([]), X)[0]
        ok, sse_base = r2_at_least(base_pred, target, c.r2_min_q15)
        info["sse_base"] = sse_base
        if not ok:
            self.rejected["fit"] += 1
            return "rejected", dict(info, reason="fit")
        if self.ab.trial:
            if self.band != self.trial_band:
                self._rollback()  # a trial is judged on consecutive cycles of its band
                return "other_band", info
            if judge is not target:
                sse_base = info["sse_base"] = r2_at_least(base_pred, judge, 0)[1]
            pred, beyond = self.run(self.model(), X)
            _, sse = r2_at_least(pred, judge, 0)
            info.update(sse_active=sse, beyond=beyond)
            self.last_beyond = beyond
            if beyond * 100 > c.bound_pct * ROWS or sse * 100 > sse_base * (100 + c.worse_pct):
                self._rollback()
                return "rolled_back", info
            self.good += 1
            if self.good < c.confirm_cycles or self.awaiting:
                return "good", info
            if c.confirm_mode:
                self.awaiting = True  # the trial keeps running until the clinic confirms it
                return "awaiting", info
            self.ab.confirmed, self.ab.trial, self.ab.floor = list(self.ab.active), False, self.ab.trial_counter
            self.ab.confirmed_counter = self.ab.trial_counter
            self.confirmed += 1
            return "confirmed", info
        if c.r2_skip_q15 <= 32768:
            ok, sse = r2_at_least(self.run(self.model(), X)[0], target, c.r2_skip_q15)
            if ok:
                self.skipped += 1
                return "skipped", dict(info, sse_active=sse)
        return self._fit_install(X, target, info)

    def _fit_install(self, X: np.ndarray, target: np.ndarray, info: dict[str, Any]) -> tuple[str, dict[str, Any]]:
        c = self.cfg
        if self.ab.floor & COUNTER_LOCAL_MASK == COUNTER_LOCAL_MASK or self.ab.running < self.ab.floor:
            # the running release's local counters are used up (the next one is the clinic's), or the
            # running image is older than the floor (a fallback): sealing it would launder it
            self.failed += 1
            return "failed", dict(info, status="ROLLBACK")
        seg = self.fit(X, target, (c.seed + self.fitted) & 0xFFFFFFFF)
        self.fitted += 1
        rows = np.arange(N_TESTS) * (ROWS // N_TESTS)
        counter = self.ab.floor + 1
        # the image: the new segment first (seq 1; the device streams it into the slot, its header known
        # last), then the running clinic segments and the local ones of the other band (at their place in
        # the new release, re-sealed with the board's key, self-tests on base + the new one + the carried ones)
        image = [(seg, self.band, X[rows])] + [a for a in self.ab.active
                                               if len(a) > 3 or a[1] not in (BAND_ANY, self.band)]
        blobs, prev = [], bytes(LINK_SIZE)
        for k, a in enumerate(image):
            y = self._forest(image[: k + 1]).predict_q(a[2])
            blobs.append(_reseal_local(a[3], k + 1, counter, y, self.key, len(image), prev) if len(a) > 3 else
                         write_segment_blob(a[0], self.abi, k + 1, security_counter=counter, base_id=self.base_id,
                                            local_key=self.key, tests_x=a[2], tests_y=y, band=a[1],
                                            device_id=self.unit.device_id, n_blobs=len(image), prev_sig=prev))
            prev = link(blobs[-1])
        self.blobs.append(b"".join(blobs))
        validate_image(self.blobs[-1], self.abi, self.limits, self.base, self.trust(counter))
        self.ab.active, self.ab.trial, self.ab.trial_counter, self.ab.running = image, True, counter, counter
        self.installed += 1
        self.trial_band, self.good = self.band, 0
        return "installed", dict(info, segment=seg, image=self.blobs[-1])

    def trust(self, min_counter: int) -> Trust:
        """What the unit trusts: its base, device id and board key, the clinic's root key."""
        return Trust(self.clinic_key, self.base_id, min_counter=min_counter, local_key=self.key,
                     device_id=self.unit.device_id, device_class=self.unit.device_class)

    def install_clinic(self, image: bytes, public_key: bytes) -> None:
        """A clinic image (Ed25519-signed blobs) installed and confirmed on the device (``fg_ab_install`` +
        ``fg_ab_confirm``): it runs, raises the floor, and its segments are carried into local images."""
        self.clinic_key = bytes(public_key)
        infos = validate_image(image, self.abi, self.limits, self.base, self.trust(self.ab.floor + 1))
        self.ab.active = [(FixedSegment(i.nodes, i.roots, i.n_trees, i.weight), int(i.header["band"]), i.tests_x, raw)
                          for i, raw in zip(infos, split_image(image))]
        self.ab.confirmed, self.ab.trial, self.ab.floor = list(self.ab.active), False, infos[0].security_counter
        self.ab.running = self.ab.confirmed_counter = infos[0].security_counter

    def fall_back(self, entries: list[tuple[Any, ...]], counter: int) -> None:
        """The boot fell back to an older confirmed image (``entries``, its ``counter``; the newest one rotted):
        it runs, the floor stays."""
        self.ab.active, self.ab.confirmed, self.ab.trial = list(entries), list(entries), False
        self.ab.running = self.ab.confirmed_counter = counter

    def fit(self, X: np.ndarray, target: np.ndarray, seed: int) -> FixedSegment:
        """The update of one cycle: ``fg_fit_segment`` (:func:`forestgen.fit_segment_q`) with the
        configuration's fitter settings (a subclass may fit otherwise: forestgen.study.devicefit)."""
        c = self.cfg
        return fit_segment_q(X, target, c.n_trees, c.max_depth, seed, n_features=c.n_features,
                             min_samples_split=c.min_samples_split, min_samples_leaf=c.min_samples_leaf,
                             threshold=("lower", "mid")[c.threshold_rule], max_features=c.max_features,
                             weight=c.weight)

    def _rollback(self) -> None:
        self.ab.active, self.ab.trial, self.ab.running = list(self.ab.confirmed), False, self.ab.confirmed_counter
        self.rolled_back += 1
        self.good, self.awaiting = 0, False

    @property
    def last_sse(self) -> tuple[int, int]:
        """``fg_pers_t.last_sse_base / last_sse_active``: the SSEs of the last step that computed them."""
        return tuple(next((e[k] for e in reversed(self.log) if k in e), 0) for k in ("sse_base", "sse_active"))

    @property
    def counters(self) -> dict[str, Any]:
        """The counters of ``fg_pers_t`` (rejections per reason included)."""
        return {"cycles": self.cycles, "rejected": dict(self.rejected), "skipped": self.skipped, "fitted": self.fitted,
                "installed": self.installed, "confirmed": self.confirmed, "rolled_back": self.rolled_back,
                "failed": self.failed}


def _reseal_local(blob: bytes, seq: int, counter: int, tests_y: np.ndarray, key: bytes, n_blobs: int,
                  prev: bytes) -> bytes:
    """A validated blob (a clinic one) carried into a local image as ``fg__pers_carry_one`` does: the same
    bytes, sig_kind 2 with the clinic key's id as its origin, seq, counter, n_blobs and prev_sig of the new
    image, its self-test outputs, sealed with the board key."""
    b = bytearray(blob)
    h = read_header(blob)
    if h["sig_kind"] == SIG_ED25519:
        b[HEADER_OFFSETS["origin_key_id"] : HEADER_OFFSETS["origin_key_id"] + 8] = h["key_id"]
    b[HEADER_OFFSETS["sig_kind"]] = SIG_LOCAL
    struct.pack_into("<II", b, HEADER_OFFSETS["seq"], seq, counter)
    struct.pack_into("<H", b, HEADER_OFFSETS["n_blobs"], n_blobs)
    b[HEADER_OFFSETS["prev_sig"] : HEADER_OFFSETS["prev_sig"] + LINK_SIZE] = prev
    off = HEADER_SIZE + h["payload_len"] + ((2 * h["n_tests"] * h["n_features"] + 3) & ~3)
    b[off : off + 4 * h["n_tests"]] = np.asarray(tests_y, dtype="<i4").tobytes()
    return seal_local(bytes(b), key)


# ------------------------------------------------------------------------------ inputs

HS_ARM_DEG_S = 150.0  # the detector arms above this shank velocity (swing) ...
HS_FIRE_DEG_S = 0.0  # ... and fires when it falls to <= 0 (terminal swing, ~10-20 ms after heel strike)
KEEP_HZ = 100  # kept samples per second (the data's rate)
MIN_STRIDE_S, MAX_STRIDE_S = 0.6, 2.0
NORMATIVE_LAG_MS = 10.0  # the table is read this much late: the detector's median lag on the bundled trials (docs/personalise.md)


def normative_table(reference: Sequence[Any], leaf_frac_bits: int, exclude_subjects: Sequence[str] = (),
                    lag_ms: float = NORMATIVE_LAG_MS) -> tuple[np.ndarray, tuple[int, int]]:
    """int16 (2, 200) normative torque per band (comfortable, fast) in the leaf Q format
    (``clip(rint(t·2^f))``) from :func:`forestgen.data.normative.band_normative`, and the cycle counts.
    ``lag_ms``: the heel-strike detector's lag; each band's curve is read that much later
    (:func:`~forestgen.data.normative.shift_cycle` by ``lag / the band's median stride``), so row j is the
    torque at the device's row j (its cycle starts at the detection, not the annotated strike)."""
    rows, counts = [], []
    for band in ("comfortable", "fast"):
        nt = band_normative(reference, band, ROWS, exclude_subjects)
        torque = shift_cycle(nt.torque, lag_ms / 1000.0 / nt.stride_s) if lag_ms else nt.torque
        rows.append(np.clip(np.rint(torque * 2.0**leaf_frac_bits), -32768, 32767).astype(np.int16))
        counts.append(nt.n_cycles)
    return np.stack(rows), (counts[0], counts[1])


def render_normative(table: np.ndarray, leaf_frac_bits: int, n_cycles: tuple[int, int], source: str) -> str:
    """``fg_normative.h`` (templates/c/fg_normative.h.j2): the table in flash."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(templates_dir())), trim_blocks=True,
                             lstrip_blocks=True, undefined=jinja2.StrictUndefined, keep_trailing_newline=True)
    rows = [[", ".join(str(int(v)) for v in row[i : i + 12]) for i in range(0, row.shape[0], 12)]
            for row in np.asarray(table, np.int16)]
    return env.get_template("fg_normative.h.j2").render(table=rows, rows=ROWS, leaf_frac_bits=int(leaf_frac_bits),
                                                        n_cycles=n_cycles, source=source, version=__version__)


def rig_torque_q(torque: np.ndarray, leaf_frac_bits: int) -> np.ndarray:
    """The rig's torque channel as the task takes it (``fg_pers_sample_rig``): ``rint(t·2^f)`` in the
    leaf Q format, int32, *not* saturated (the task saturates and rejects out-of-range cycles)."""
    q = np.rint(np.asarray(torque, float) * 2.0**leaf_frac_bits)
    return np.clip(np.nan_to_num(q, nan=TAU_NONE), TAU_NONE, 2**31 - 1).astype(np.int32)


def default_config(fp: Any, X_reference: np.ndarray, fs_hz: int = 1000, n_trees: int = 10, max_depth: int = 6,
                   y_reference: np.ndarray | None = None, **overrides: Any) -> PersonaliseConfig:
    """A configuration for a quantized forest ``fp``: heel strikes from its ``shank_velocity`` input,
    100 Hz kept samples, strides of 0.6..2.0 s, feature envelope = the reference features' range
    (``X_reference``, physical units) widened by 25 % of its span (saturated int16 values excluded), a
    stuck sensor = a feature whose span over the cycle is below a tenth of that range; the segment's
    weight makes it count as much as the base (base trees / n_trees). ``y_reference`` (torques, N·m/kg):
    the rig's torque envelope the same way (range widened by 25 % of its span, a stuck channel = a span
    below a tenth of it); without it any int16 torque is valid."""
    names = list(fp.feature_names)
    if "shank_velocity" not in names:
        raise DataError("on-device personalisation detects heel strikes from the shank_velocity input; "
                        f"the model's inputs are {', '.join(names)}")
    fb = np.asarray(fp.input_frac_bits, dtype=np.int64)
    hs = names.index("shank_velocity")
    q = np.clip(np.rint(np.asarray(X_reference, float) * 2.0**fb), -32768, 32767)
    lo, hi = q.min(axis=0), q.max(axis=0)
    span = hi - lo
    decimate = max(1, int(fs_hz) // KEEP_HZ)
    keep_hz = fs_hz / decimate
    base_trees = int(sum(s.n_trees * s.weight for s in fp.segments[:1]))
    args: dict[str, Any] = dict(
        n_features=len(names), hs_feature=hs, hs_arm=int(round(HS_ARM_DEG_S * 2.0 ** fb[hs])),
        hs_fire=int(round(HS_FIRE_DEG_S * 2.0 ** fb[hs])), decimate=decimate,
        min_samples=int(round(MIN_STRIDE_S * keep_hz)) + 1, max_samples=int(round(MAX_STRIDE_S * keep_hz)) + 1,
        fast_below=int(round(FAST_STRIDE_S * keep_hz)), confirm_cycles=3,
        feat_min=tuple(int(max(-32767, v)) for v in lo - span // 4),
        feat_max=tuple(int(min(32766, v)) for v in hi + span // 4),
        span_min=tuple(int(v) for v in span // 10), weight=max(1, round(base_trees / n_trees)),
        n_trees=n_trees, max_depth=max_depth, delta=delta_to_q(DEFAULT_DELTA, int(fp.leaf_frac_bits)))
    if y_reference is not None:
        t = np.clip(np.rint(np.asarray(y_reference, float) * 2.0**fp.leaf_frac_bits), -32768, 32767)
        t_span = int(t.max() - t.min())
        args.update(tau_min=int(max(-32768, t.min() - t_span // 4)), tau_max=int(min(32767, t.max() + t_span // 4)),
                    tau_span_min=t_span // 10)
    args.update(overrides)
    return PersonaliseConfig(**args)


@dataclass(frozen=True)
class WalkStream:
    """Real gait cycles back to back at the loop rate: the device's features and the measured torque."""

    X: np.ndarray  # int16 (ticks, n_features), the device features (forestgen.device.features)
    torque: np.ndarray  # measured ankle torque, N·m/kg
    heel_strikes: np.ndarray  # annotated heel strikes, tick index
    keys: tuple[str, ...]  # the cycles, in order
    mass_kg: float
    raw: np.ndarray | None = None  # int16 (ticks, channels) Q9.6 deg, the sensor samples X was computed from
    ankle_deg: np.ndarray | None = None  # the ankle angle, deg (dorsiflexion positive): the positive work
    fs_hz: int = 1000

    def strides(self) -> list[slice]:
        """The annotated strides: tick of each heel strike to the next one (the last one to the end)."""
        ends = [*self.heel_strikes[1:], self.X.shape[0]]
        return [slice(int(a), int(b)) for a, b in zip(self.heel_strikes, ends)]


STILL_DEG_S, STILL_S = 20.0, 1.0  # the deferred install's safe window: the shank slower than this for this long
RELEASE_NM_KG_PER_MS = 0.015  # after the hold, torque returns at most this fast (1.5 N·m/kg in 100 ms)


def single_bank_config(cfg: PersonaliseConfig, fp: Any, still_deg_s: float = STILL_DEG_S, still_s: float = STILL_S,
                       **overrides: Any) -> PersonaliseConfig:
    """``cfg`` for a single-bank part (docs/personalise.md "Single-bank parts"): an install the bank rule
    refuses waits for the safe window, ``still_s`` seconds of kept samples whose heel-strike signal (the
    shank velocity, in ``fp``'s input Q format) stays within ±``still_deg_s`` **and** the application's
    consent (``window_request = 1``, ``fg_pers_request_install``: the motor is held at zero for the whole
    install, 1.6-4.5 s, so the window must be one where the user does not stand on the ankle - seated,
    docked, doffed; standing still alone never opens it unless ``window_request=0`` is passed); after the
    hold the command returns from 0 by at most ``RELEASE_NM_KG_PER_MS`` per 1 ms tick (leaf Q format)."""
    frac = int(np.asarray(fp.input_frac_bits)[cfg.hs_feature])
    step = max(1, int(round(RELEASE_NM_KG_PER_MS * 2.0**fp.leaf_frac_bits)))
    return replace(cfg, **{"still_samples": int(round(still_s * KEEP_HZ)), "window_request": 1,
                           "still_vel": int(round(still_deg_s * 2.0**frac)), "release_step": step, **overrides})


def walk_stop_walk(X: np.ndarray, feature_names: Sequence[str], walk: tuple[int, int] = (900, 2100),
                   stand_ticks: int = 1500, resume: tuple[int, int] = (1930, 5000)) -> tuple[np.ndarray, int]:
    """Ticks of a walk, a stop and a walk on: ``X[walk]``, then ``stand_ticks`` of standing still (the
    posture of ``X[walk[1]]`` with every ``*velocity`` input 0), then ``X[resume]`` (from a heel strike);
    and the first walk's length. The defaults fit :func:`walking_stream` of 2014001 (its first cycle
    ends at ~1 050 of the first walk, the second walk has three cycles and a half)."""
    stand = np.array(X[walk[1]], copy=True)
    stand[[i for i, n in enumerate(feature_names) if n.endswith("velocity")]] = 0
    out = np.concatenate([X[walk[0] : walk[1]], np.repeat(stand[None], stand_ticks, axis=0), X[resume[0] : resume[1]]])
    return out, walk[1] - walk[0]


def held_out_base(subject: str, n_trees: int = 10, max_depth: int = 6
                  ) -> tuple[FixedPointForest, np.ndarray, np.ndarray, np.ndarray]:
    """The device-side world of one held-out subject, as the tests and benchmarks of the task use it:
    a causal thigh4 scikit-learn base trained on the other subjects and quantized in the pre-order
    layout, the normative table without the subject, and the training inputs and targets."""
    from sklearn.ensemble import RandomForestRegressor

    cycles = load_cycles()
    ds = build_dataset(cycles, FeatureConfig("thigh4", causal=True))
    train = ds.groups != subject
    rf = RandomForestRegressor(n_estimators=n_trees, max_depth=max_depth, random_state=0, n_jobs=1)
    fp = quantize(rf.fit(ds.X[train], ds.y[train]), X_train=ds.X[train], feature_names=ds.config.names, layout="preorder")
    table, _ = normative_table(cycles, fp.leaf_frac_bits, exclude_subjects=[subject])
    return fp, table, ds.X[train], ds.y[train]


def walking_stream(subject: str, config: Any, cycles: Sequence[tuple[str, str]] = (("C4", "r"), ("C4", "l")),
                   repeats: int = 3) -> WalkStream:
    """The annotated heel-strike-to-heel-strike cycles of ``subject`` (``(condition, side)``, each trial
    has one per side) played ``repeats`` times back to back at 100 Hz, resampled to the loop rate
    (cubic spline, as :func:`forestgen.firmware.host.trial_signals`) and run through the device feature
    pipeline (``config``: a :class:`~forestgen.device.features.DeviceFeatureConfig`)."""
    from scipy.interpolate import CubicSpline

    trials = {c: load_trial_timeseries(subject, c) for c in {c for c, _ in cycles}}
    pieces, torque, ankle, hs, keys, n = [], [], [], [], [], 0
    for _ in range(int(repeats)):
        for cond, side in cycles:
            t = trials[cond]
            sl = t.cycle_slice(side)
            ang = np.column_stack([t.channels[side][ch] for ch in config.channels])[sl][:-1]
            pieces.append(ang)
            torque.append(np.asarray(t.channels[side]["ankle_torque"])[sl][:-1])
            ankle.append(np.asarray(t.channels[side]["ankle"])[sl][:-1])
            hs.append(n)
            keys.append(f"{subject}/{t.trial}/{side}")
            n += ang.shape[0]
    A, T = np.concatenate(pieces), np.concatenate(torque)
    t100 = np.arange(A.shape[0]) / 100.0
    t_new = np.arange(0.0, t100[-1], 1.0 / config.fs_hz)
    ang = np.column_stack([CubicSpline(t100, A[:, j])(t_new) for j in range(A.shape[1])])
    raw = quantize_sensors(ang)
    X = device_features(config, raw)
    ticks = np.rint(np.asarray(hs) * config.fs_hz / 100.0).astype(np.int64)
    return WalkStream(X, CubicSpline(t100, T)(t_new), ticks, tuple(keys), float(next(iter(trials.values())).mass_kg),
                      raw, CubicSpline(t100, np.concatenate(ankle))(t_new), int(config.fs_hz))


def run_stream(task: Any, X: np.ndarray, fallback: np.ndarray | None = None,
               tau: np.ndarray | None = None) -> list[tuple[int, str]]:
    """Feed ``X`` (ticks × n_features int16; ``tau``: the rig's torque per tick, int32 leaf Q) to a task
    (:class:`Personaliser` or the C one): sample then step every tick; returns ``(tick, event)`` for
    every step that did something."""
    out = []
    for k, x in enumerate(np.asarray(X, dtype=np.int16)):
        task.sample(x, None if tau is None else int(tau[k]))
        ev = task.step(bool(fallback[k]) if fallback is not None else False)
        if ev != "none":
            out.append((k, ev))
    return out


__all__ = ["PersonaliseConfig", "Personaliser", "resample_q", "r2_at_least", "run_stream", "REASONS", "EVENTS",
           "normative_table", "render_normative", "default_config", "rig_torque_q", "TAU_NONE", "walking_stream", "WalkStream",
           "single_bank_config", "walk_stop_walk", "STILL_DEG_S", "STILL_S"]
