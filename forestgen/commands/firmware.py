"""``forestgen firmware MODEL --subject S``: run the firmware control loop over a real trial;
``forestgen firmware MODEL --write-features DIR``: only write the device's feature C (no recording needed)."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from ..core import options

HELP = "replay a real trial through the firmware control loop (host build): bit-exactness and torque error"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, help="an export folder (NAME.h/.c/.json) or a model file")
    p.add_argument("--subject", default=None,
                   help="bundled subject id, e.g. 2014001 (required unless --write-features alone)")
    p.add_argument("--condition", default="C4", choices=("C4", "C5"), help="trial condition (default C4)")
    p.add_argument("--side", default="r", choices=("r", "l"), help="leg (default r)")
    p.add_argument("--name", default=None, help="model name inside the export folder")
    p.add_argument("--fs", type=options.int_range(100, 100_000), default=1000,
                   help="control loop rate in Hz (default 1000)")
    p.add_argument("--cutoff", type=options.float_range(0.0, 1000.0, lo_open=True), default=None,
                   help="feature low-pass cutoff in Hz (default: the model's training cutoff, else 6)")
    p.add_argument("--update", type=Path, default=None, metavar="DIR",
                   help="an export folder run as the loop's update model, guarded by the torque envelope")
    p.add_argument("--m4", action="store_true", help="also build the Cortex-M4 firmware image and count a step")
    p.add_argument("--write-features", type=Path, default=None, metavar="DIR",
                   help="write the rendered fg_features.h/.c (for examples/m4_firmware) into DIR")
    p.add_argument("--allow-zero-phase", action="store_true",
                   help="write device features for a model trained on zero-phase features (or one that does not "
                        "record its feature pipeline)")


def run(args: argparse.Namespace) -> int:
    from ..codegen.export import export_dir_of
    from ..core.errors import DataError, VerificationError
    from ..firmware.host import HostFirmware, replay_trial

    if args.subject is None and (args.write_features is None or args.m4 or args.update is not None):
        raise DataError("--subject is required to replay a trial (only --write-features works from the model alone)")
    if args.m4:
        from ..target.emulator import require_emulator
        from ..target.toolchain import find_toolchain

        find_toolchain()
        require_emulator()
    if args.write_features is not None:
        from ..core.outputs import check_output_dir

        check_output_dir(args.write_features)
    export_dir, name, fp = export_dir_of(args.model, args.name)
    args.cutoff = device_cutoff(export_dir, name, args)
    if args.subject is None:
        return _write_features_only(export_dir, name, args)
    upd_dir, upd_name, upd_fp = export_dir_of(args.update, None) if args.update is not None else (None, None, None)
    fw = HostFirmware(export_dir, name, fs_hz=args.fs, cutoff_hz=args.cutoff,
                      build_dir=tempfile.mkdtemp(prefix="fg_firmware_"), update_dir=upd_dir, update_name=upd_name)
    rep = replay_trial(fw, fp, args.subject, args.condition, args.side, update_forest=upd_fp)
    print(f"trial {args.subject} {args.condition} side {args.side}: {rep.n_samples} samples at {rep.fs_hz} Hz "
          f"through fg_control_step (host build)")
    print(f"features == Python fixed-point reference: {rep.features_bit_exact}; torque == predict_q: "
          f"{rep.model_bit_exact}; command == envelope reference: {rep.torque_bit_exact}; N·m == reference: "
          f"{rep.torque_nm_bit_exact}")
    e = fw.envelope
    print(f"torque envelope [{e.torque_min}, {e.torque_max}] Q{fw.output_frac_bits}, slew {e.slew_max}/step: "
          f"{rep.range_clips} range clips, {rep.slew_clips} slew clips, fallback {rep.fallback}"
          + (f" (update {upd_name} dropped for the base model at step {rep.fallback_step})" if rep.fallback else ""))
    print("feature error vs float causal pipeline (rms / max): " + ", ".join(
        f"{n} {r:.3g}/{m:.3g}" for n, r, m in zip(rep.feature_names, rep.feature_rms_error, rep.feature_max_error)))
    print(f"torque vs measured: RMSE {rep.torque_rmse:.3f} N·m/kg (whole trial), {rep.torque_rmse_cycle:.3f} N·m/kg "
          f"in the gait cycle (R² {rep.torque_r2_cycle:.3f}); peak command {rep.peak_torque_nm:.1f} N·m")
    if args.m4:
        _m4_report(export_dir, name, args)
    if args.write_features is not None:
        from ..firmware.host import render_features

        paths = render_features(fw.config, name, args.write_features, fw.envelope, fw.output_frac_bits,
                                fw.plausibility, walk=fw.walk)
        print("wrote " + ", ".join(str(p) for p in paths))
    if not (rep.features_bit_exact and rep.model_bit_exact and rep.torque_bit_exact and rep.torque_nm_bit_exact):
        raise VerificationError("the firmware does not reproduce the Python fixed-point reference")
    return 0


def _write_features_only(export_dir: Path, name: str, args: argparse.Namespace) -> int:
    """``fg_features.h/.c`` from the export's manifest alone: pipeline, envelope, walk."""
    from ..codegen.export import read_manifest
    from ..device.envelope import TorqueEnvelope
    from ..device.features import DeviceFeatureConfig
    from ..firmware.host import render_features

    manifest = read_manifest(export_dir, name)
    paths = render_features(DeviceFeatureConfig.from_manifest(manifest, args.fs, args.cutoff), name,
                            args.write_features, TorqueEnvelope.from_manifest(manifest, args.fs),
                            int(manifest["output_frac_bits"]), walk=manifest.get("walk", "table"))
    print("wrote " + ", ".join(str(p) for p in paths) + f" ({args.fs} Hz, cutoff {args.cutoff:g} Hz; no trial replayed)")
    return 0


def device_cutoff(export_dir: Path, name: str, args: argparse.Namespace) -> float:
    """The feature cutoff for the device: ``--cutoff``, else the model's training cutoff, else 6 Hz.
    With ``--write-features`` (the device's code) the model must be causal and the cutoff its own."""
    from ..codegen.export import read_manifest
    from ..core.errors import ExportError
    from ..forest.modelio import check_device_pipeline

    pipeline = read_manifest(export_dir, name).get("feature_pipeline")
    trained = None if pipeline is None else float(pipeline["filter"]["cutoff_hz"])
    if args.write_features is not None:
        check_device_pipeline(pipeline, f"model {args.model}", args.allow_zero_phase)
        if trained is not None and args.cutoff is not None and args.cutoff != trained and not args.allow_zero_phase:
            raise ExportError(f"--cutoff {args.cutoff:g} Hz differs from the model's training cutoff {trained:g} Hz: "
                              f"the device would compute other features; drop --cutoff")
    if args.cutoff is not None:
        return float(args.cutoff)
    return trained if trained is not None else 6.0


def _m4_report(export_dir: Path, name: str, args: argparse.Namespace) -> None:
    import numpy as np

    from ..firmware.host import build_firmware_image
    from ..target.emulator import Emulator

    img = build_firmware_image(export_dir, name, args.fs, args.cutoff)
    em = Emulator(img, "fg_control_step", input_symbol="fg_firmware_raw")
    n_ch = img.symbol("fg_firmware_raw").size // 2
    counts = [em.call(np.full(n_ch, 64 * k, dtype=np.int16))[1].instructions for k in range(20)]
    print(f"Cortex-M4 firmware image: flash {img.flash_bytes} B, RAM {img.ram_bytes} B; fg_control_step "
          f"{np.mean(counts):.0f} instructions (mean of 20 steps)")
