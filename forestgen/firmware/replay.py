"""The personalisation task over a subject's recorded walk: the C build and its Python
specification side by side (events, counters, blob words), R² of the base and of the model the
device ran, and the Cortex-M4 cost of the installing step; the device model of a model file or
export folder as ``forestgen personalise`` reads it.

**Held out** (:func:`held_out`, :data:`FOLDS`): the data hold one stride per subject, speed and leg, so
a walk that fits, judges and scores on the same recorded strides scores a replay of the fitted one. A
fold fits on one stride F (the walk ``F F J J J J``: the first F only arms the heel-strike detector, the
last J only ends the third judged cycle), judges on the other leg's stride J of the same speed (the
judge's cycles are of the trial's band; the data have no other stride of that speed and leg, so the
three judged cycles are one recorded stride) and scores the confirmed model on the two strides of the
other speed, which neither the fit nor the judge saw. On those the speed-aware device would run the
base alone (no segment of that band): the scored model is base + the confirmed segment(s) as the loop
runs them in plain mode (through the do-no-harm bound), a cross-speed test of what the update does on
strides it never saw; the judged stride is scored too, labelled (the judge selected the update on it).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..codegen.export import load_export, model_metadata
from ..core.errors import DataError, ModelFormatError
from ..data.features import FEATURE_SETS, FeatureConfig, build_dataset
from ..data.gait import check_subjects, list_subjects, load_cycles
from ..device.envelope import delta_clamp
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


def device_world(fp: Any, subject: str, cycles: Sequence[tuple[str, str]], repeats: int = 1, fs_hz: int = 1000,
                 normative_lag_ms: float = NORMATIVE_LAG_MS, target: str = "normative", rig: bool = False,
                 **overrides: Any) -> dict[str, Any]:
    """What a walk of ``subject`` gives the device task with ``fp``: its configuration (the reference data's
    envelope, ``subject`` left out; ``overrides``), the normative table (read ``normative_lag_ms`` late) and
    its cycle counts, the walk's stream and, on a rig, its torque channel."""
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
    tau = rig_torque_q(stream.torque, fp.leaf_frac_bits) if cfg.rig_torque else None
    return {"config": cfg, "table": table, "normative_cycles": counts, "stream": stream, "tau": tau}


def replay(fp: Any, subject: str, cycles: Sequence[tuple[str, str]] = (("C4", "r"), ("C4", "l")), repeats: int = 3,
           unit: Provision | None = None, fs_hz: int = 1000, normative_lag_ms: float = NORMATIVE_LAG_MS,
           m4_work: Any = None, target: str = "normative", rig: bool = False, public_key: bytes | None = None,
           **overrides: Any) -> dict[str, Any]:
    """Run the device task (the C build, :mod:`forestgen.firmware.personalise_c`) and its Python specification
    over ``subject``'s recorded cycles with ``fp`` (a FixedPointForest: the exported model the device starts
    from, its first segment the base) on the provisioned ``unit`` (default: a new one,
    :meth:`Provision.new`): counters, events, whether C == Python (events, counters, blob
    words), what the device ran at every tick (through the do-no-harm bound) and the Python task (its
    log and confirmed segments). Nothing is scored here: every stride the walk replays is one the task
    fitted or judged (:func:`held_out` and :mod:`forestgen.study.judgesweep` score on strides it never saw).
    The reference data (feature envelope, normative table shifted by ``normative_lag_ms``) leaves
    ``subject`` out. With ``m4_work`` (a folder), also the Cortex-M4 cost of the step that installs
    first (:mod:`forestgen.firmware.personalise_m4`). ``target="measured"``: the rig's torque channel (the recorded
    ankle moment, :func:`rig_torque_q`) is the fit target and judges the trial; ``rig=True`` with the
    normative target: the rig's torque only judges the trial. ``public_key``: the clinic's key the C device
    trusts (its signed commands, clinic blobs)."""

    w = device_world(fp, subject, cycles, repeats, fs_hz, normative_lag_ms, target, rig, **overrides)
    cfg, table, counts, stream, tau = w["config"], w["table"], w["normative_cycles"], w["stream"], w["tau"]
    base, abi = list(fp.segments), BaseAbi.from_forest(fp)
    unit = unit or Provision.new()
    py = Personaliser(cfg, base, abi, table, unit)
    ev_py = run_stream(py, stream.X, tau=tau)
    # 16 KiB sectors, 192 KiB slots: room for two bands of the study's 100 x depth-10 update
    c = CPersonaliser(cfg, base, abi, table, unit, geometry=FlashGeometry(sector_size=16384, slot_sectors=12),
                      public_key=public_key)
    ev_c, _ = c.run(stream.X, tau=tau)
    mismatched = sum(int(np.count_nonzero(np.frombuffer(a, "<u4") != np.frombuffer(b, "<u4")))
                     if len(a) == len(b) else max(len(a), len(b)) // 4 for a, b in zip(c.blobs, py.blobs))
    header = render_normative(table, fp.leaf_frac_bits, counts,
                              f"forestgen.data.normative.band_normative of the bundled cycles, subject {subject} left out, "
                              f"read {normative_lag_ms:g} ms late (the heel-strike detector's lag)")
    scale = 2.0**-fp.leaf_frac_bits
    return {"subject": subject, "cycles": list(stream.keys), "ticks": int(stream.X.shape[0]), "config": cfg,
            "normative_header": header,
            "counters": c.counters, "events": ev_c, "normative_cycles": counts,
            "c_equals_python": ev_c == ev_py and c.counters == py.counters and len(c.blobs) == len(py.blobs)
            and mismatched == 0, "mismatched_words": mismatched, "blobs": [len(b) for b in c.blobs],
            "measured": stream.torque, "device_output": c.last_run["motor"] * scale,
            "base_output": delta_clamp(fp.predict_q(stream.X), fp.predict_q_base(stream.X), cfg.delta) * scale,
            "device": c.device.state, "python": py, "stream": stream, "c_device": c.device, "images": c.blobs,
            "flash_before_install": c.flash_before_install, "forest": fp, "unit": unit,
            "public_key": None if public_key is None else bytes(public_key).hex(),
            "m4": None if m4_work is None else _m4_runs(cfg, base, abi, table, unit, stream.X, tau, Path(m4_work))}


@dataclass(frozen=True)
class Fold:
    """One held-out design of a subject's four strides: fit on ``fit``, judge on ``judge`` (the other leg,
    the same speed), score on ``scored`` (the other speed's two strides)."""

    fit: tuple[str, str]
    judge: tuple[str, str]
    scored: tuple[tuple[str, str], ...]

    @property
    def walk(self) -> tuple[tuple[str, str], ...]:
        """What the device walks: F (arms the detector), F (fitted), J × 3 (judged), J (ends the third)."""
        return (self.fit, self.fit, self.judge, self.judge, self.judge, self.judge)

    @property
    def name(self) -> str:
        return f"fit {'/'.join(self.fit)}, judge {'/'.join(self.judge)}"


FOLDS = tuple(Fold((c, s), (c, o), ((oc, "r"), (oc, "l"))) for c, oc in (("C4", "C5"), ("C5", "C4"))
              for s, o in (("r", "l"), ("l", "r")))


@dataclass(frozen=True)
class StrideOutputs:
    """A model on recorded strides (device features at the loop rate): per tick the measured torque, the
    ankle angle and the outputs of the base (the exported model as the loop runs it) and of the device
    (the base + the confirmed segments through the do-no-harm bound), N·m/kg; the strides' tick slices."""

    keys: tuple[str, ...]
    strides: tuple[slice, ...]
    measured: np.ndarray
    ankle_deg: np.ndarray
    base: np.ndarray
    device: np.ndarray
    dt_s: float


def stride_outputs(fp: FixedPointForest, segments: Sequence[Any], subject: str, cycles: Sequence[tuple[str, str]],
                   delta: int, fs_hz: int = 1000) -> StrideOutputs:
    """:class:`StrideOutputs` of ``fp`` (the exported model) and of ``fp`` + ``segments`` on ``subject``'s
    recorded ``cycles`` (each once, back to back)."""
    st = walking_stream(subject, DeviceFeatureConfig.from_forest(fp, fs_hz), cycles, 1)
    dev = FixedPointForest.from_words(list(fp.segments) + list(segments), fp.input_frac_bits, fp.leaf_frac_bits)
    scale = 2.0**-fp.leaf_frac_bits
    run = [delta_clamp(m.predict_q(st.X), m.predict_q_base(st.X), delta) * scale for m in (fp, dev)]
    return StrideOutputs(st.keys, tuple(st.strides()), st.torque, st.ankle_deg, run[0], run[1], 1.0 / fs_hz)


def fold_outcome(fp: FixedPointForest, subject: str, fold: Fold, stream: Any, events: Sequence[tuple[int, str]],
                 confirmed: Sequence[Any], delta: int) -> dict[str, Any]:
    """What a fold's walk (``stream``, the task's ``events``, its ``confirmed`` segments) gives on the judged
    and scored strides (:func:`stride_outputs`). ``fitted_on_fit``: the first install came from the fit
    stride (if a gate rejected it the walk fitted the judged stride: no held-out update); ``segments``: the
    confirmed segments (empty: the device kept the base)."""
    strides = stream.strides()
    installs = [k for k, e in events if e == "installed"]
    fitted_on_fit = bool(installs) and strides[2].start <= installs[0] < strides[3].start
    ok = fitted_on_fit and any(e == "confirmed" for _, e in events)
    segments = list(confirmed) if ok else []
    return {"fold": fold, "fitted_on_fit": fitted_on_fit, "confirmed": ok, "segments": segments,
            "judged": stride_outputs(fp, segments, subject, [fold.judge], delta),
            "scored": stride_outputs(fp, segments, subject, fold.scored, delta)}


def held_out(fp: FixedPointForest, subject: str, fold: Fold, **replay_kw: Any) -> dict[str, Any]:
    """One fold: :func:`replay` of ``fold.walk`` (C and Python), then :func:`fold_outcome`."""
    res = replay(fp, subject, fold.walk, 1, **replay_kw)
    return dict(res, **fold_outcome(fp, subject, fold, res["stream"], res["events"],
                                    [a[0] for a in res["python"].ab.confirmed], res["config"].delta))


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


__all__ = ["load_base", "main_job_base", "device_world", "replay", "held_out", "fold_outcome", "stride_outputs", "Fold",
           "FOLDS", "StrideOutputs"]
