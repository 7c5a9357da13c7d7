"""The personalisation task over a subject's recorded walk: the C build and its Python
specification side by side (events, counters, blob words), R² of the base and of the model the
device ran, and the Cortex-M4 cost of the installing step; the device model of a model file or
export folder as ``forestgen personalise`` reads it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..codegen.export import load_export, model_metadata
from ..core.errors import DataError, ModelFormatError
from ..core.metrics import r2_score
from ..data.features import FEATURE_SETS, FeatureConfig, build_dataset
from ..data.gait import check_subjects, list_subjects, load_cycles
from ..device.features import DeviceFeatureConfig
from ..device.personalise import (
    NORMATIVE_LAG_MS,
    ROWS,
    PersonaliseConfig,
    Personaliser,
    default_config,
    normative_table,
    render_normative,
    rig_torque_q,
    run_stream,
    walking_stream,
)
from ..fixed.fixedpoint import FixedPointForest, quantize
from ..forest.modelio import load_model, save_model
from ..forest.training import base_metadata, train_base
from ..update.abslots import FlashGeometry
from ..update.blob import BaseAbi
from ..update.provision import Provision
from .personalise_c import CPersonaliser
from .personalise_m4 import measure_step_m4


def load_base(path: Path) -> FixedPointForest:
    """The device's model from a trained model file (in its export's Q formats; its first segment is
    the base) or from an export folder, as ``forestgen personalise MODEL`` reads it."""
    if path.is_dir():
        return load_export(path)
    if not path.is_file():
        raise ModelFormatError(f"{path}: no such model file or export folder")
    model = load_model(path)
    return quantize(model, **model_metadata(model))


def main_job_base(subject: str, work: Path) -> FixedPointForest:
    """The main job's base for ``subject``: trained as ``forestgen train --exclude-subjects S
    --feature-set thigh4 --causal`` trains it, written to ``work`` and loaded as ``forestgen
    personalise`` loads it."""
    config = FeatureConfig("thigh4", causal=True)
    data = build_dataset(load_cycles([s for s in list_subjects() if s != subject]), config)
    path = work / f"base_{subject}.npz"
    save_model(train_base(data), path, base_metadata(data, "train"))
    return load_base(path)


def replay(fp: Any, subject: str, cycles: Sequence[tuple[str, str]] = (("C4", "r"), ("C4", "l")), repeats: int = 3,
           unit: Provision | None = None, fs_hz: int = 1000, normative_lag_ms: float = NORMATIVE_LAG_MS,
           m4_work: Any = None, target: str = "normative", rig: bool = False,
           **overrides: Any) -> dict[str, Any]:
    """Run the device task (the C build, :mod:`forestgen.firmware.personalise_c`) and its Python specification
    over ``subject``'s recorded cycles with base model ``fp`` (a FixedPointForest; its first segment is
    the base) on the provisioned ``unit`` (default: a new one, :meth:`Provision.new`): counters, events,
    whether C == Python (events, counters, blob words), and R² of the base
    vs the model the device ran on the ticks after the confirm (measured torque and normative target).
    The reference data (feature envelope, normative table shifted by ``normative_lag_ms``) leaves
    ``subject`` out. With ``m4_work`` (a folder), also the Cortex-M4 cost of the step that installs
    first (:mod:`forestgen.firmware.personalise_m4`). ``target="measured"``: the rig's torque channel (the recorded
    ankle moment, :func:`rig_torque_q`) is the fit target and judges the trial; ``rig=True`` with the
    normative target: the rig's torque only judges the trial."""

    names = tuple(fp.feature_names)
    fset = next((k for k, v in FEATURE_SETS.items() if tuple(v) == names), None)
    if fset is None:
        raise DataError(f"the model's inputs {list(names)} are no bundled feature set: no reference data")
    check_subjects(subject)
    ref = load_cycles()
    if target not in ("normative", "measured"):
        raise DataError(f"target is 'normative' or 'measured', not {target!r}")
    ds = build_dataset(ref, FeatureConfig(fset, causal=True))
    others = ds.groups != subject
    measured = target == "measured"
    overrides = {"rig_torque": int(measured or rig), "target_measured": int(measured), **overrides}
    cfg = default_config(fp, ds.X[others], fs_hz, y_reference=ds.y[others], **overrides)
    table, counts = normative_table(ref, fp.leaf_frac_bits, exclude_subjects=[subject], lag_ms=normative_lag_ms)
    stream = walking_stream(subject, DeviceFeatureConfig.from_forest(fp, fs_hz), cycles, repeats)
    base = list(fp.segments[:1])
    abi = BaseAbi.from_forest(fp)
    tau = rig_torque_q(stream.torque, fp.leaf_frac_bits) if cfg.rig_torque else None
    unit = unit or Provision.new()
    py = Personaliser(cfg, base, abi, table, unit)
    ev_py = run_stream(py, stream.X, tau=tau)
    # 16 KiB sectors, 192 KiB slots: room for two bands of the study's 100 x depth-10 update
    c = CPersonaliser(cfg, base, abi, table, unit, geometry=FlashGeometry(sector_size=16384, slot_sectors=12))
    ev_c, out = c.run(stream.X, tau=tau)
    mismatched = sum(int(np.count_nonzero(np.frombuffer(a, "<u4") != np.frombuffer(b, "<u4")))
                     if len(a) == len(b) else max(len(a), len(b)) // 4 for a, b in zip(c.blobs, py.blobs))
    base_out = FixedPointForest.from_words(base, abi.input_frac_bits, abi.leaf_frac_bits).predict_q(stream.X)
    confirm = next((k for k, e in ev_c if e == "confirmed"), None)
    r2: dict[str, float] = {}
    if confirm is not None and confirm + 1 < stream.X.shape[0]:
        after = slice(confirm + 1, None)
        scale = 2.0**-fp.leaf_frac_bits
        r2 = {"base_measured": r2_score(stream.torque[after], base_out[after] * scale),
              "device_measured": r2_score(stream.torque[after], out[after] * scale),
              "ticks_after": int(stream.X.shape[0] - confirm - 1)}
    header = render_normative(table, fp.leaf_frac_bits, counts,
                              f"forestgen.data.normative.band_normative of the bundled cycles, subject {subject} left out, "
                              f"read {normative_lag_ms:g} ms late (the heel-strike detector's lag)")
    return {"subject": subject, "cycles": list(stream.keys), "ticks": int(stream.X.shape[0]), "config": cfg,
            "normative_header": header,
            "counters": c.counters, "events": ev_c, "normative_cycles": counts,
            "c_equals_python": ev_c == ev_py and c.counters == py.counters and len(c.blobs) == len(py.blobs)
            and mismatched == 0, "mismatched_words": mismatched, "blobs": [len(b) for b in c.blobs], "r2": r2,
            "measured": stream.torque, "device_output": out * 2.0**-fp.leaf_frac_bits,
            "base_output": base_out * 2.0**-fp.leaf_frac_bits,
            "device": c.device.state,
            "m4": None if m4_work is None else _m4_runs(cfg, base, abi, table, unit, stream.X, tau, Path(m4_work))}


def _m4_runs(cfg: PersonaliseConfig, base: Any, abi: BaseAbi, table: np.ndarray, unit: Provision, X: np.ndarray,
             tau: np.ndarray | None, work: Path) -> list[dict[str, Any]]:
    """``replay``'s Cortex-M4 columns: the task's default chunk buffer and one chunk for the whole segment;
    with a rig's torque, first the same walk with the normative target and no torque channel beside them."""
    runs = [measure_step_m4(cfg, base, abi, table, unit, X, work / "chunked", tau=tau),
            measure_step_m4(cfg, base, abi, table, unit, X, work / "one_chunk", chunk_words=cfg.n_trees * (2 * ROWS - 1),
                            tau=tau)]
    if cfg.rig_torque:
        plain = replace(cfg, rig_torque=0, target_measured=0)
        runs.insert(0, measure_step_m4(plain, base, abi, table, unit, X, work / "normative"))
    return runs


__all__ = ["load_base", "main_job_base", "replay"]
