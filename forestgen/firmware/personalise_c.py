"""Host build of the device's personalisation task (``firmware_sim/fg_personalise.c`` with the A/B
loader, ``fg_fit.h`` and Monocypher) through cffi, driven like :class:`forestgen.device.personalise.Personaliser`.

:class:`CPersonaliser` boots an :class:`forestgen.update.abslots.AbDevice` (the real loader, with the board's
local key) on the same cffi module and runs the C task over a stream of feature vectors:
:meth:`~CPersonaliser.run` loops in C (one sample + one step per tick) and stops at every event, so the
events, counters and every blob the device built can be compared with the Python specification.
"""

from __future__ import annotations

import os
from functools import lru_cache
from typing import Any, Sequence

import numpy as np

from ..core.cbuild import cffi_module
from ..core.errors import ToolchainError
from ..core.paths import firmware_dir, monocypher_dir, runtime_dir
from ..device.personalise import EVENTS, REASONS, PersonaliseConfig
from ..update import abslots
from ..update.abslots import AbDevice, FlashGeometry
from ..update.blob import BaseAbi, LoaderLimits, Status
from ..update.provision import Provision

SOURCES = ("fg_personalise.c", *(f"ab/{n}" for n in abslots.AB_SOURCES))
_CDEF = """
typedef struct { uint16_t n_trees, max_depth, n_features, min_samples_split, min_samples_leaf, threshold_rule,
                 max_features, first_tree, keep_sort; } fg_fit_config_t;
typedef struct { uint16_t n_features, hs_feature; int16_t hs_arm, hs_fire; uint16_t decimate, min_samples,
                 max_samples, fast_below, confirm_cycles, weight, speed_aware, worse_pct, rig_torque,
                 target_measured; int16_t tau_min, tau_max; uint16_t tau_span_min; int32_t r2_min_q15,
                 r2_skip_q15; int16_t feat_min[...]; int16_t feat_max[...]; uint16_t span_min[...]; uint32_t seed;
                 fg_fit_config_t fit; uint16_t still_samples; int16_t still_vel; uint16_t window_request;
                 uint16_t release_step; int32_t delta; uint16_t bound_pct, confirm_mode; }
                 fg_pers_config_t;
typedef struct { uint32_t n_segs, total_weight, band; ...; } fg_ab_view_t;
typedef struct { uint32_t cycles; uint32_t rejected[6]; uint32_t skipped, fitted, installed, confirmed, rolled_back,
                 failed, last_reason; fg_status_t last_status; uint32_t last_len; uint32_t band; uint32_t chunk_trees;
                 int64_t last_sse_base, last_sse_active; uint32_t pending, deferred, held_ticks, ramping;
                 uint32_t awaiting, latched, last_beyond; ...; } fg_pers_t;
void fg_ab_view(const fg_ab_t *ab, uint32_t band, fg_ab_view_t *out);
int32_t fg_ab_view_predict(const void *view, const int16_t *x);
fg_status_t fg_pers_init(fg_pers_t *p, const fg_pers_config_t *cfg, fg_ab_t *ab, const int16_t *normative);
void fg_pers_sample(fg_pers_t *p, const int16_t *x);
void fg_pers_request_install(fg_pers_t *p, uint32_t on);
void fg_pers_sample_rig(fg_pers_t *p, const int16_t *x, int32_t tau);
uint32_t fg_pers_step(fg_pers_t *p, uint32_t envelope_fallback);
fg_status_t fg_pers_clinic_confirm(fg_pers_t *p, const fg_latch_t *latch, const uint8_t sig[64]);
int32_t fg_pers_predict(const void *p, const int16_t *x, int32_t *base);
void fg_pers_resample(const int16_t *in, uint32_t in_stride, uint32_t m, uint32_t n_features, int16_t *out);
uint32_t fg_pers_r2_at_least(const int32_t *pred, const int16_t *target, int32_t r2_q15, int64_t *sse);
uint32_t fg_pers_host_run(fg_pers_t *p, const int16_t *X, const int32_t *tau, uint32_t start, uint32_t n,
                          uint32_t nf, const uint8_t *fallback, int32_t *model_out, int32_t *base_out,
                          int32_t *motor_out, uint32_t *event);
#define FG_PERS_MAX_FEATURES ...
#define FG_PERS_CHUNK_WORDS ...
"""
_SOURCE = """#include "fg_personalise.h"
int sizeof_fg_status(void) { return (int)sizeof(fg_status_t); }
/* Ticks start..n-1 as the personalising firmware runs them: the model the loop runs (model_out[k], and the
 * base segment's output base_out[k]), held within the task's delta of the base (fg_control.h step 4; range
 * and slew are the loop's, not modelled here), through fg_pers_output (motor_out[k]: what reaches the
 * motor), then sample (with the rig's torque tau[k] unless tau is NULL) + step; stops after the first step
 * that did something (returns its tick, *event). */
uint32_t fg_pers_host_run(fg_pers_t *p, const int16_t *X, const int32_t *tau, uint32_t start, uint32_t n,
                          uint32_t nf, const uint8_t *fallback, int32_t *model_out, int32_t *base_out,
                          int32_t *motor_out, uint32_t *event)
{
    uint32_t k;
    for (k = start; k < n; ++k) {
        const int32_t d = p->cfg->delta;
        int32_t y = fg_pers_predict(p, X + (size_t)k * nf, &base_out[k]);
        model_out[k] = y;
        y = (y > base_out[k] + d) ? base_out[k] + d : ((y < base_out[k] - d) ? base_out[k] - d : y);
        motor_out[k] = fg_pers_output(p, y);
        if (tau != NULL) {
            fg_pers_sample_rig(p, X + (size_t)k * nf, tau[k]);
        } else {
            fg_pers_sample(p, X + (size_t)k * nf);
        }
        *event = fg_pers_step(p, fallback[k]);
        if (*event != FG_PERS_EV_NONE) {
            return k;
        }
    }
    *event = FG_PERS_EV_NONE;
    return n;
}
"""


SANITIZE_ENV = "FORESTGEN_PERSONALISE_SANITIZE"  # "1": build with ASan/UBSan (run under LD_PRELOAD=libasan)


@lru_cache(maxsize=1)
def load_lib() -> tuple[Any, Any]:
    """Build (cached by the sources' hash) and import the cffi module: loader + A/B + task; with
    ``$FORESTGEN_PERSONALISE_SANITIZE=1`` the ASan/UBSan build (``tests/device/test_personalise.py`` runs it in a
    child process with the sanitizer runtime preloaded)."""
    fw, mono = firmware_dir(), monocypher_dir()
    module = cffi_module("_fg_pers", abslots.c_cdef(abslots.CDEF_TYPES + abslots.CDEF_FUNCS + _CDEF), _SOURCE,
                         [fw / n for n in SOURCES] + [mono / "monocypher.c"], [fw, fw / "ab", runtime_dir(), mono],
                         kind="personalise", what="the personalisation task",
                         sanitize=os.environ.get(SANITIZE_ENV) == "1")
    return module.ffi, module.lib


class CPersonaliser:
    """The C task on a simulated device (base model in ROM, A/B slots in flash, the unit's provisioning
    record: its device id and board key; ``unit=None``: an unprovisioned unit, whose task refuses to start)."""

    def __init__(self, cfg: PersonaliseConfig, base_segments: Sequence[Any], base_abi: BaseAbi,
                 normative: np.ndarray, unit: Provision | None, limits: LoaderLimits = LoaderLimits(),
                 geometry: FlashGeometry = FlashGeometry(sector_size=4096, slot_sectors=4),
                 public_key: bytes | None = None) -> None:
        self.ffi, self.lib = load_lib()
        if cfg.n_features > self.lib.FG_PERS_MAX_FEATURES:
            raise ToolchainError(f"the task is built for {self.lib.FG_PERS_MAX_FEATURES} features")
        self.cfg = cfg
        self.device = AbDevice(base_segments, base_abi, limits, geometry, provision=unit, public_key=public_key,
                               libs=(self.ffi, self.lib))
        self._cfg = self.ffi.new("fg_pers_config_t *", cfg.c_fields())
        self._norm = self.ffi.new("int16_t[]", [int(v) for v in np.asarray(normative, np.int16).reshape(-1)])
        self._p = self.ffi.new("fg_pers_t *")
        self.blobs: list[bytes] = []
        self.flash_before_install: bytes | None = None  # the A/B flash right before the last install
        self.init()

    def init(self) -> None:
        st = self.lib.fg_pers_init(self._p, self._cfg, self.device._ab, self._norm)
        if st != Status.OK:
            raise ToolchainError(f"fg_pers_init refused the configuration: {Status(st).name}")

    def sample(self, x: np.ndarray, tau: int | None = None) -> None:
        cx = self.ffi.new("int16_t[]", [int(v) for v in x])
        if tau is None:
            self.lib.fg_pers_sample(self._p, cx)
        else:
            self.lib.fg_pers_sample_rig(self._p, cx, int(tau))

    def step(self, envelope_fallback: bool = False) -> str:
        ev = EVENTS[self.lib.fg_pers_step(self._p, int(bool(envelope_fallback)))]
        if ev == "installed":
            self.blobs.append(self.last_blob())
        return ev

    def last_blob(self) -> bytes:
        """The image the task just installed, read from the slot it staged it into."""
        return self.device.active_image()

    def run(self, X: np.ndarray, fallback: np.ndarray | None = None,
            tau: np.ndarray | None = None) -> tuple[list[tuple[int, str]], np.ndarray]:
        """All ticks of ``X`` in C (``tau``: the rig's torque channel per tick, int32 leaf Q); ``(tick,
        event)`` of every step that did something and the output of the model the loop ran at every
        tick (int32, leaf Q format, before the do-no-harm bound; :attr:`last_run` holds the base
        segment's output and the command through the bound and ``fg_pers_output`` too)."""
        X = np.ascontiguousarray(X, dtype=np.int16)
        n, nf = X.shape
        fb = np.zeros(n, np.uint8) if fallback is None else np.ascontiguousarray(fallback, dtype=np.uint8)
        out, base, motor = np.zeros(n, np.int32), np.zeros(n, np.int32), np.zeros(n, np.int32)
        cx = self.ffi.from_buffer("int16_t[]", X)
        cf = self.ffi.from_buffer("uint8_t[]", fb)
        co, cb, cm = (self.ffi.from_buffer("int32_t[]", a) for a in (out, base, motor))
        ct = self.ffi.NULL
        if tau is not None:
            t = np.ascontiguousarray(tau, dtype=np.int32)
            if t.shape != (n,):
                raise ValueError("tau: one int32 torque per tick")
            ct = self.ffi.from_buffer("int32_t[]", t)
        ev = self.ffi.new("uint32_t *")
        events, k = [], 0
        while k < n:
            before = self.device.flash_image()  # only events write flash: this is the flash before the next one
            k = self.lib.fg_pers_host_run(self._p, cx, ct, k, n, nf, cf, co, cb, cm, ev)
            if k < n:
                events.append((k, EVENTS[ev[0]]))
                if ev[0] == EVENTS.index("installed"):
                    self.blobs.append(self.last_blob())
                    self.flash_before_install = before
                k += 1
        self.last_run = {"model": out, "base": base, "motor": motor}
        return events, out

    def clinic_confirm(self, signature: bytes) -> Status:
        """``fg_pers_clinic_confirm``: the clinic's signed confirmation of the trial awaiting it."""
        return Status(self.lib.fg_pers_clinic_confirm(self._p, self.device._latch, bytes(signature)))

    @property
    def counters(self) -> dict[str, Any]:
        p = self._p
        return {"cycles": p.cycles, "rejected": {r: int(p.rejected[i]) for i, r in enumerate(REASONS)},
                "skipped": p.skipped, "fitted": p.fitted, "installed": p.installed, "confirmed": p.confirmed,
                "rolled_back": p.rolled_back, "failed": p.failed}

    def view_predict(self, band: int, Xq: np.ndarray) -> np.ndarray:
        """Outputs of ``fg_ab_view(ab, band)`` (base + that band's segments; 0: all) for int16 rows."""
        view = self.ffi.new("fg_ab_view_t *")
        self.lib.fg_ab_view(self.device._ab, int(band), view)
        X = np.ascontiguousarray(Xq, dtype=np.int16)
        return np.array([self.lib.fg_ab_view_predict(view, self.ffi.from_buffer("int16_t[]", row)) for row in X],
                        dtype=np.int32)

    def resample(self, buf: np.ndarray) -> np.ndarray:
        """``fg_pers_resample`` of m rows (int16, m x n_features) to 200 rows."""
        b = np.ascontiguousarray(buf, dtype=np.int16)
        out = np.zeros((200, b.shape[1]), np.int16)
        self.lib.fg_pers_resample(self.ffi.from_buffer("int16_t[]", b), b.shape[1], b.shape[0], b.shape[1],
                                  self.ffi.from_buffer("int16_t[]", out))
        return out

    def r2_at_least(self, pred: np.ndarray, target: np.ndarray, r2_q15: int) -> tuple[bool, int]:
        """``fg_pers_r2_at_least`` on 200 values."""
        sse = self.ffi.new("int64_t *")
        p = np.ascontiguousarray(pred, dtype=np.int32)
        t = np.ascontiguousarray(target, dtype=np.int16)
        ok = self.lib.fg_pers_r2_at_least(self.ffi.from_buffer("int32_t[]", p), self.ffi.from_buffer("int16_t[]", t),
                                          int(r2_q15), sse)
        return bool(ok), int(sse[0])

    @property
    def last_sse(self) -> tuple[int, int]:
        """(SSE of the base, of the running model) of the last cycle that reached them (trial: on the judge's target)."""
        return int(self._p.last_sse_base), int(self._p.last_sse_active)

    @property
    def last_status(self) -> Status:
        return Status(self._p.last_status)
