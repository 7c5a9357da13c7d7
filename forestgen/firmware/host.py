"""Host driver of ``firmware_sim/``: render the per-model feature C, build the control loop for
the host (shared library, driven through cffi) or the Cortex-M4, and replay real trials.

The same C sources (``fg_features.c`` rendered from ``templates/c/fg_features.c.j2``,
``firmware_sim/fg_control.c``, the exported ``NAME.c``) build for both targets.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..codegen.export import read_manifest
from ..core.cbuild import WARNING_FLAGS
from ..core.errors import DataError, ToolchainError, VerificationError
from ..core.metrics import r2_score
from ..core.outputs import write_atomic
from ..core.paths import firmware_dir, templates_dir
from ..data.gait import SIDES, load_trial_timeseries
from ..device.envelope import DELTA_SOURCE, EnvelopeTrace, TorqueEnvelope, envelope_reference, torque_nm_q
from ..device.features import (
    DeviceFeatureConfig,
    dequantize_features,
    device_features,
    float_features,
    quantize_sensors,
    template_context,
)
from ..device.plausibility import Plausibility, PlausibilityTrace, default_plausibility, plausibility_reference
from ..target.boards import build_board_image
from ..target.image import MemoryConfig

EMULATED_PART = "stm32f407"  # the board whose bring-up the unicorn firmware image links

_CDEF = """
typedef int32_t (*fg_control_model_t)(const void *ctx, const int16_t *x, int32_t *base);
typedef struct { int32_t torque_min, torque_max, slew_max; uint32_t fault_window, fault_limit; int32_t delta; }
                 fg_envelope_t;
typedef struct { int16_t raw_min[%(n)d]; int16_t raw_max[%(n)d]; uint16_t rate_max[%(n)d]; uint16_t stuck_ticks; }
                 fg_plausibility_t;
typedef struct { uint32_t steps, range_clips, slew_clips, window_faults, fallback, fallback_step;
                 int32_t model_output; uint32_t delta_clips, range_faults, rate_faults, stuck_faults, fallback_cause,
                 fault_channels, implausible; int32_t base_output; } fg_envelope_stats_t;
int32_t fg_control_init(uint32_t body_mass_g);
int32_t fg_control_set_envelope(const fg_envelope_t *env);
void fg_control_envelope(fg_envelope_t *out);
int32_t fg_control_set_plausibility(const fg_plausibility_t *pl);
const fg_plausibility_t *fg_control_plausibility(void);
void fg_control_set_model(fg_control_model_t predict, const void *ctx);
void fg_control_latch(uint32_t cause);
void fg_control_clear_latch(void);
void fg_control_stats(fg_envelope_stats_t *out);
uint32_t fg_mass_q16(uint32_t mass_g);
int32_t fg_torque_nm(int32_t torque, uint32_t mass_q16);
int32_t fg_control_update_predict(const void *ctx, const int16_t *x, int32_t *base);
int32_t fg_control_step(const int16_t *raw);
void fg_control_tick(void);
uint32_t fg_control_pending(void);
uint32_t fg_control_poll(const int16_t *raw, int32_t *torque_nm);
int32_t fg_control_torque(void);
int32_t fg_control_torque_nm(void);
uint32_t fg_control_overruns(void);
void fg_control_features(int16_t *out);
int16_t fg_sensor_saturate(int32_t q6);
"""


def render_features(config: DeviceFeatureConfig, name: str, out_dir: Path | str, envelope: TorqueEnvelope,
                    output_frac_bits: int, plausibility: Plausibility | None = None, walk: str = "table") -> list[Path]:
    """Write ``fg_features.h`` (with the envelope and sensor plausibility defaults and, for a table walk, the
    model's segments and their CRC; ``plausibility`` None:
    :func:`~forestgen.device.plausibility.default_plausibility` of the config's channels) and
    ``fg_features.c`` for model ``name``, exported with ``walk``."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(templates_dir())), trim_blocks=True,
                             lstrip_blocks=True, undefined=jinja2.StrictUndefined, keep_trailing_newline=True)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pl = plausibility or default_plausibility(config.channels, config.fs_hz)
    ctx = dict(template_context(config), name=name, envelope=envelope, output_frac_bits=int(output_frac_bits), walk=walk,
               envelope_source="the model's leaf range widened to contain 0, slew limit", delta_source=DELTA_SOURCE,
               plausibility=pl.template(config.fs_hz))
    paths = []
    for fname in ("fg_features.h", "fg_features.c"):
        paths.append(write_atomic(out / fname, env.get_template(fname + ".j2").render(**ctx)))
    return paths


def _manifest(export_dir: Path, name: str | None) -> dict[str, Any]:
    return read_manifest(export_dir, name)


@dataclass(frozen=True)
class LoopTrace:
    """One run of the host-built loop: per-step command, features, raw model output; final counters."""

    torque: np.ndarray  # command, N·m/kg, int32 Q(output_frac_bits)
    torque_nm: np.ndarray  # command, N·m, int32 Q(output_frac_bits)
    features: np.ndarray  # int16 (n, n_features)
    model_output: np.ndarray  # raw output of the model that ran, before the envelope
    stats: dict[str, int]  # fg_envelope_stats_t at the end
    base_output: np.ndarray | None = None  # the base segment's output per step (the do-no-harm reference)


STATS = ("steps", "range_clips", "slew_clips", "window_faults", "fallback", "fallback_step", "model_output",
         "delta_clips", "range_faults", "rate_faults", "stuck_faults", "fallback_cause", "fault_channels", "implausible",
         "base_output")


class HostFirmware:
    """The firmware control loop built for the host as a shared library, called through cffi.

    ``update_dir``/``update_name``: an exported model compiled in as the loop's update model
    (``fg_control_set_model``), as an on-device update would run; ``envelope`` overrides the defaults
    from the export's manifest."""

    def __init__(self, export_dir: Path | str, name: str | None = None, fs_hz: int = 1000,
                 cutoff_hz: float = 6.0, build_dir: Path | str | None = None,
                 update_dir: Path | str | None = None, update_name: str | None = None,
                 envelope: TorqueEnvelope | None = None, plausibility: Plausibility | None = None) -> None:
        from cffi import FFI

        self.export_dir = Path(export_dir)
        manifest = _manifest(self.export_dir, name)
        self.name = manifest["name"]
        self.walk = manifest.get("walk", "table")
        self.output_frac_bits = int(manifest["output_frac_bits"])
        self.config = DeviceFeatureConfig.from_manifest(manifest, fs_hz, cutoff_hz)
        self.envelope = envelope or TorqueEnvelope.from_manifest(manifest, fs_hz)
        self.plausibility = plausibility or default_plausibility(self.config.channels, fs_hz)
        self.update = None if update_dir is None else _manifest(Path(update_dir), update_name)
        if self.update is not None:
            self.update_dir = Path(update_dir)  # type: ignore[arg-type]
            _check_update(manifest, self.update)
        self.build_dir = Path(build_dir) if build_dir else Path(tempfile.mkdtemp(prefix="fg_fw_"))
        lib_path = self._build()
        self.ffi = FFI()
        self.ffi.cdef(_CDEF % {"n": len(self.config.channels)})
        self.lib = self.ffi.dlopen(str(lib_path))

    def _build(self) -> Path:
        cc = shutil.which("cc") or shutil.which("gcc")
        if cc is None:
            raise ToolchainError("no host C compiler (cc/gcc) on PATH; install it with: apt-get install gcc")
        feat_c = render_features(self.config, self.name, self.build_dir, self.envelope, self.output_frac_bits,
                                 self.plausibility, walk=self.walk)[1]
        out = self.build_dir / f"libfg_firmware_{self.name}.so"
        cmd = [cc, *WARNING_FLAGS, "-O2", "-shared", "-fPIC", f"-I{self.build_dir}", f"-I{self.export_dir}",
               f"-I{firmware_dir()}", str(feat_c), str(firmware_dir() / "fg_control.c"),
               str(self.export_dir / f"{self.name}.c")]
        if self.update is not None:
            cmd += [f"-I{self.update_dir}", *update_model_flags(self.update["name"]),
                    str(firmware_dir() / "fg_control_model.c"), str(self.update_dir / f"{self.update['name']}.c")]
        proc = subprocess.run([*cmd, "-o", str(out)], capture_output=True, text=True)
        if proc.returncode != 0:
            raise ToolchainError(f"host build of the firmware failed: {proc.stderr.strip()}")
        return out

    def init(self, body_mass_kg: float) -> None:
        """Reset the controller for a body mass in kg (1..500) and select the update model if built in."""
        if self.lib.fg_control_init(int(round(body_mass_kg * 1000))) != 0:
            raise DataError(f"body mass {body_mass_kg} kg is outside 1..500 kg")
        e = self.envelope
        if self.lib.fg_control_set_envelope(self.ffi.new("fg_envelope_t *", e.c_fields())) != 0:
            raise DataError(f"the firmware refused the envelope {e}")
        self._plaus = self.ffi.new("fg_plausibility_t *", self.plausibility.c_fields())  # the loop keeps a pointer
        if self.lib.fg_control_set_plausibility(self._plaus) != 0:
            raise DataError(f"the firmware refused the plausibility limits {self.plausibility}")
        if self.update is not None:
            self.lib.fg_control_set_model(self.lib.fg_control_update_predict, self.ffi.NULL)

    def stats(self) -> dict[str, int]:
        """The loop's fg_envelope_stats_t."""
        st = self.ffi.new("fg_envelope_stats_t *")
        self.lib.fg_control_stats(st)
        return {k: int(getattr(st, k)) for k in STATS}

    def trace(self, raw: np.ndarray, body_mass_kg: float) -> LoopTrace:
        """Drive the fixed-rate loop (one tick, one poll per sample) over raw Q9.6 samples from init."""
        raw = np.ascontiguousarray(raw, dtype=np.int16)
        n_ch, n_f = len(self.config.channels), len(self.config.feature_names)
        if raw.ndim != 2 or raw.shape[1] != n_ch:
            raise DataError(f"raw samples must have shape (n, {n_ch}), got {raw.shape}")
        self.init(body_mass_kg)
        lib, ffi = self.lib, self.ffi
        nm = ffi.new("int32_t *")
        feats = ffi.new(f"int16_t[{n_f}]")
        st = ffi.new("fg_envelope_stats_t *")
        out_kg = np.empty(raw.shape[0], dtype=np.int32)
        out_nm = np.empty(raw.shape[0], dtype=np.int32)
        out_y = np.empty(raw.shape[0], dtype=np.int32)
        out_b = np.empty(raw.shape[0], dtype=np.int32)
        out_x = np.empty((raw.shape[0], n_f), dtype=np.int16)
        buf = ffi.new(f"int16_t[{n_ch}]")
        for k, row in enumerate(raw):
            buf[0:n_ch] = row.tolist()
            lib.fg_control_tick()
            if lib.fg_control_poll(buf, nm) != 1:
                raise VerificationError(f"sample {k}: the control loop did not run on its tick")
            lib.fg_control_features(feats)
            lib.fg_control_stats(st)
            out_x[k] = list(feats)
            out_nm[k] = nm[0]
            out_kg[k] = lib.fg_control_torque()
            out_y[k] = st.model_output
            out_b[k] = st.base_output
        if lib.fg_control_overruns() != 0:
            raise VerificationError(f"the control loop counted {lib.fg_control_overruns()} overruns")
        return LoopTrace(out_kg, out_nm, out_x, out_y, self.stats(), out_b)

    def run(self, raw: np.ndarray, body_mass_kg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Torque command N·m/kg and N·m (int32, Q(output_frac_bits)) and the int16 features per sample."""
        t = self.trace(raw, body_mass_kg)
        return t.torque, t.torque_nm, t.features


def update_model_flags(update_name: str) -> list[str]:
    """Compiler flags of ``firmware_sim/fg_control_model.c`` for the exported model ``update_name``."""
    return [f'-DFG_UPDATE_HEADER="{update_name}.h"', f"-DFG_UPDATE_PREDICT={update_name}_predict"]


def _check_update(base: dict[str, Any], update: dict[str, Any]) -> None:
    if update["name"] == base["name"]:
        raise DataError(f"the update model needs another name than the base model ({base['name']!r})")
    if [f["frac_bits"] for f in update["features"]] != [f["frac_bits"] for f in base["features"]] or \
            update["output_frac_bits"] != base["output_frac_bits"]:
        raise DataError("the update model must have the base model's input and output Q formats")


def loop_reference(config: DeviceFeatureConfig, envelope: TorqueEnvelope, raw: np.ndarray, body_mass_kg: float,
                   forest: Any, update_forest: Any = None, plausibility: Plausibility | None = None
                   ) -> tuple[EnvelopeTrace, np.ndarray, np.ndarray, PlausibilityTrace]:
    """Python reference of the loop from ``fg_control_init`` (:meth:`HostFirmware.trace`, the qemu
    firmware): envelope trace, N·m command, features and the sensor plausibility trace (``plausibility``
    None: the defaults of the config's channels)."""
    raw = np.asarray(raw, dtype=np.int16)
    X = device_features(config, raw)
    pl = plausibility_reference(plausibility or default_plausibility(config.channels, config.fs_hz), raw)
    upd = None if update_forest is None else update_forest.predict_q(X)
    ref = envelope_reference(envelope, forest.predict_q_base(X), upd, forest.predict_q(X), pl.causes)
    return ref, torque_nm_q(ref.command, int(round(body_mass_kg * 1000))), X, pl


def torque_nm_reference(torque_q: np.ndarray, body_mass_kg: float) -> np.ndarray:
    """N·m from N·m/kg (same Q format) as ``fg_torque_nm`` rounds it (see :func:`forestgen.device.envelope.torque_nm_q`)."""
    return torque_nm_q(torque_q, int(round(body_mass_kg * 1000)))


@dataclass(frozen=True)
class TrialSignals:
    """A bundled trial resampled to the loop rate: sensor angles (deg) and measured torque (N·m/kg)."""

    time_s: np.ndarray
    angles_deg: np.ndarray  # (n, n_channels), columns in config.channels order
    torque: np.ndarray  # measured ankle torque, N·m/kg, plantar-flexion positive
    in_cycle: np.ndarray  # bool: inside one of the trial's two annotated gait cycles
    mass_kg: float


def trial_signals(subject: str, condition: str, channels: Sequence[str], fs_hz: int, side: str = "r") -> TrialSignals:
    """Load ``subject``'s whole trial and resample it (cubic spline) from 100 Hz to ``fs_hz``."""
    from scipy.interpolate import CubicSpline

    if side not in SIDES:
        raise DataError(f"side must be one of {', '.join(SIDES)}, got {side!r}")
    trial = load_trial_timeseries(subject, condition)
    t = np.asarray(trial.time_s)
    t_new = np.arange(t[0], t[-1], 1.0 / fs_hz)
    chans = trial.channels[side]
    angles = np.column_stack([CubicSpline(t, chans[c])(t_new) for c in channels])
    torque = CubicSpline(t, chans["ankle_torque"])(t_new)
    ev = trial.events[side]
    in_cycle = (t_new >= ev.foot_strike_s) & (t_new <= ev.next_foot_strike_s)
    return TrialSignals(t_new, angles, torque, in_cycle, float(trial.mass_kg))


def cycle_stream(cycles: Sequence[Any], channels: Sequence[str], fs_hz: int) -> TrialSignals:
    """Consecutive recorded cycles (e.g. a trial's steps from a gait table, forestgen.data.table) played
    back to back at the loop rate: each cycle's 101-point curves resampled linearly over its duration
    (the next cycle starts where it ends). Body mass: the first cycle's (70 kg when it has none)."""
    if not cycles:
        raise DataError("no cycles to stream")
    parts_a, parts_t = [], []
    for c in cycles:
        n = max(2, int(round(c.duration_s * fs_hz)))
        grid = np.linspace(0.0, 1.0, n, endpoint=False)
        src = np.linspace(0.0, 1.0, len(c.channels["ankle_torque"]))
        parts_a.append(np.column_stack([np.interp(grid, src, c.channels[ch]) for ch in channels]))
        parts_t.append(np.interp(grid, src, c.channels["ankle_torque"]))
    angles, torque = np.vstack(parts_a), np.concatenate(parts_t)
    mass = float(cycles[0].mass_kg) if np.isfinite(cycles[0].mass_kg) else 70.0
    return TrialSignals(np.arange(angles.shape[0]) / fs_hz, angles, torque, np.ones(angles.shape[0], bool), mass)


@dataclass(frozen=True)
class FirmwareReport:
    """Result of replaying one trial through the host-built firmware."""

    n_samples: int
    fs_hz: int
    features_bit_exact: bool
    model_bit_exact: bool  # raw model output == predict_q of the model that ran
    torque_bit_exact: bool  # command stream and envelope counters == the Python envelope reference
    torque_nm_bit_exact: bool
    feature_names: tuple[str, ...]
    feature_rms_error: np.ndarray  # device (fixed point) vs float causal pipeline, physical units
    feature_max_error: np.ndarray
    torque_rmse: float  # N·m/kg vs measured, whole trial
    torque_rmse_cycle: float  # N·m/kg vs measured, inside the side's annotated gait cycle
    torque_r2_cycle: float
    peak_torque_nm: float
    range_clips: int  # envelope counters of the run (fg_envelope_stats_t)
    slew_clips: int
    fallback: bool
    fallback_step: int
    delta_clips: int = 0
    fallback_cause: int = 0
    plausibility_faults: tuple[int, int, int] = (0, 0, 0)  # steps with a range, rate, stuck fault


def replay_trial(fw: HostFirmware, forest: Any, subject: str, condition: str = "C4", side: str = "r",
                 update_forest: Any = None) -> FirmwareReport:
    """Run the firmware over a real trial; check features, model output and the envelope's command
    stream against the Python references (``update_forest``: the update model ``fw`` was built with)."""
    cfg = fw.config
    sig = trial_signals(subject, condition, cfg.channels, cfg.fs_hz, side)
    raw = quantize_sensors(sig.angles_deg)
    tr = fw.trace(raw, sig.mass_kg)
    ref, nm_ref, X_ref, pl = loop_reference(cfg, fw.envelope, raw, sig.mass_kg, forest, update_forest,
                                            fw.plausibility)
    err = dequantize_features(cfg, tr.features) - float_features(cfg, sig.angles_deg)
    y = tr.torque / 2.0**fw.output_frac_bits
    c = sig.in_cycle
    resid = y[c] - sig.torque[c]
    counters = (ref.range_clips, ref.slew_clips, int(ref.fallback), ref.fallback_step, ref.delta_clips,
                ref.fallback_cause, pl.range_faults, pl.rate_faults, pl.stuck_faults, pl.fault_channels)
    names = ("range_clips", "slew_clips", "fallback", "fallback_step", "delta_clips", "fallback_cause", "range_faults",
             "rate_faults", "stuck_faults", "fault_channels")
    return FirmwareReport(
        n_samples=int(raw.shape[0]), fs_hz=int(cfg.fs_hz),
        features_bit_exact=bool(np.array_equal(tr.features, X_ref)),
        model_bit_exact=bool(np.array_equal(tr.model_output, ref.model_output)),
        torque_bit_exact=bool(np.array_equal(tr.torque, ref.command)
                              and counters == tuple(tr.stats[k] for k in names)),
        torque_nm_bit_exact=bool(np.array_equal(tr.torque_nm, nm_ref)),
        feature_names=cfg.feature_names,
        feature_rms_error=np.sqrt(np.mean(err**2, axis=0)), feature_max_error=np.abs(err).max(axis=0),
        torque_rmse=float(np.sqrt(np.mean((y - sig.torque) ** 2))),
        torque_rmse_cycle=float(np.sqrt(np.mean(resid**2))) if c.any() else float("nan"),
        torque_r2_cycle=r2_score(sig.torque[c], y[c]),
        peak_torque_nm=float(np.abs(tr.torque_nm).max() / 2.0**fw.output_frac_bits),
        range_clips=tr.stats["range_clips"], slew_clips=tr.stats["slew_clips"], fallback=bool(tr.stats["fallback"]),
        fallback_step=tr.stats["fallback_step"], delta_clips=tr.stats["delta_clips"],
        fallback_cause=tr.stats["fallback_cause"],
        plausibility_faults=(tr.stats["range_faults"], tr.stats["rate_faults"], tr.stats["stuck_faults"]),
    )


def build_firmware_image(export_dir: Path | str, name: str | None = None, fs_hz: int = 1000,
                         cutoff_hz: float = 6.0, out_dir: Path | str | None = None, **image_kwargs: Any):
    """The Cortex-M4 firmware image for the unicorn emulator (fg_firmware_main.c + control loop + features +
    model, the board :data:`EMULATED_PART`'s bring-up and the emulator's explicit no-hardware hooks
    ``fg_board_emu.c``), in the default :class:`~forestgen.target.image.MemoryConfig` unless ``memory`` is given."""
    export_dir = Path(export_dir)
    manifest = _manifest(export_dir, name)
    name = manifest["name"]
    build = Path(out_dir) if out_dir else Path(tempfile.mkdtemp(prefix="fg_fw_m4_"))
    feat_c = render_features(DeviceFeatureConfig.from_manifest(manifest, fs_hz, cutoff_hz), name, build,
                             TorqueEnvelope.from_manifest(manifest, fs_hz), int(manifest["output_frac_bits"]),
                             walk=manifest.get("walk", "table"))[1]
    fw = firmware_dir()
    image_kwargs.setdefault("memory", MemoryConfig())
    return build_board_image(EMULATED_PART, [feat_c, fw / "fg_control.c", fw / "fg_firmware_main.c", fw / "fg_fault.c", fw / "fg_integrity.c",
                                             fw / "fg_board_emu.c", export_dir / f"{name}.c"], build,
                             include_dirs=[build, export_dir], name=f"{name}_firmware", fault_path=True, **image_kwargs)
