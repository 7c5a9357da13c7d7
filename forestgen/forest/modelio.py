"""Versioned, non-pickle model files for :class:`~forestgen.forest.hybrid.HybridForestRegressor`.

A model file is a NumPy ``.npz`` archive (zip, stored) holding plain numeric arrays and one JSON
header (as UTF-8 bytes in a ``uint8`` array); it is read with ``allow_pickle=False``. The layout
is documented in ``docs/model-format.md``. Writes are atomic; every way a file can be wrong raises
:class:`~forestgen.core.errors.ModelFormatError` with a precise message.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import struct
import zipfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.errors import ExportError, ModelFormatError
from ..core.outputs import read_bounded, write_atomic
from ..core.version import __version__
from ..data.features import FEATURE_UNITS
from .hybrid import HybridForestRegressor, Segment
from .policies import as_policy, policy_from_spec
from .trees import TreeArrays

MAGIC = "forestgen-model"
FORMAT_VERSION = 1
HEADER_KEY = "header"
TRAILER_PREFIX = b"forestgen-sha256:"
_TRAILER_SIZE = len(TRAILER_PREFIX) + 64
MAX_MODEL_BYTES = 1 << 30  # a read bound (inspect /dev/zero, a wrong path): far above any real model
_EOCD_SIZE = 22  # zip end-of-central-directory record without comment
TREE_FIELDS = ("feature", "threshold", "left", "right", "value")
_DTYPES = {"feature": np.int32, "threshold": np.float64, "left": np.int32, "right": np.int32, "value": np.float64}
PIPELINE_MODES = ("causal", "zero-phase")
DEVICE_PIPELINE = "causal"  # what firmware_sim/fg_features computes (forestgen.device.features)
_REQUIRED = ("magic", "format_version", "forestgen_version", "n_features", "feature_names", "feature_units",
             "estimator", "policy", "seed", "last_seq", "segments", "provenance", "metadata", "arrays_sha256")


# ---------------------------------------------------------------------- writing
def save_model(model: HybridForestRegressor, path: str | os.PathLike, metadata: dict | None = None) -> Path:
    """Write ``model`` to ``path`` atomically. ``metadata`` (JSON-serialisable) may hold
    ``feature_names``, ``feature_units``, ``feature_pipeline`` (:func:`feature_pipeline`) and
    ``provenance`` (dict: data, subjects, ...); other keys are kept under ``metadata``. Returns the
    path written."""
    if not isinstance(model, HybridForestRegressor):
        raise ModelFormatError(f"save_model expects a HybridForestRegressor, got {type(model).__name__}")
    model._check_fitted()
    metadata = dict(metadata or {})
    arrays = _model_arrays(model)
    header = _header(model, metadata, arrays)
    arrays[HEADER_KEY] = np.frombuffer(json.dumps(header, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    return write_atomic(Path(path), archive_bytes(arrays))


def _model_arrays(model: HybridForestRegressor) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {
        "feature_min": np.asarray(model.feature_min_, dtype=np.float64),
        "feature_max": np.asarray(model.feature_max_, dtype=np.float64),
    }
    for i, seg in enumerate(model.segments_):
        arrays[f"seg{i}_tree_sizes"] = np.array([t.node_count for t in seg.trees], dtype=np.int64)
        for name in TREE_FIELDS:
            arrays[f"seg{i}_{name}"] = np.concatenate([getattr(t, name) for t in seg.trees]).astype(_DTYPES[name])
    strides = getattr(model, "strides_", [])
    if strides:  # a consolidating policy's stored strides (forest/policies.py, Consolidate)
        arrays["strides_rows"] = np.array([len(y) for _, y, _ in strides], dtype=np.int64)
        arrays["strides_X"] = np.vstack([X for X, _, _ in strides]).astype(np.float64)
        arrays["strides_y"] = np.concatenate([y for _, y, _ in strides]).astype(np.float64)
    return arrays


def _header(model: HybridForestRegressor, metadata: dict, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    n = int(model.n_features_in_)
    names = metadata.pop("feature_names", None)
    if names is None:
        names = list(getattr(model, "feature_names_in_", [f"x{i}" for i in range(n)]))
    units = metadata.pop("feature_units", None)
    for what, value in (("feature_names", names), ("feature_units", units)):
        if value is not None and len(value) != n:
            raise ModelFormatError(f"metadata {what} has {len(value)} entries but the model has {n} features")
    pipeline = metadata.pop("feature_pipeline", None)
    if pipeline is not None:
        check_pipeline(pipeline, [str(v) for v in names], "metadata feature_pipeline")
    provenance = {"created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
    provenance.update(metadata.pop("provenance", None) or {})
    policy = None if model.policy is None else as_policy(model.policy).spec
    header = {
        "magic": MAGIC,
        "format_version": FORMAT_VERSION,
        "forestgen_version": __version__,
        "n_features": n,
        "feature_names": [str(v) for v in names],
        "feature_units": None if units is None else [str(v) for v in units],
        "feature_pipeline": pipeline,
        "estimator": {"class": type(model).__name__, "params": _json_params(model)},
        "policy": policy,
        "seed": int(model.seed_),
        "last_seq": int(model.last_seq_),
        "segments": [
            {"label": s.label, "seq": int(s.seq), "weight": int(s.weight), "max_depth": int(s.max_depth), "band": str(s.band),
             "n_trees": s.n_trees, "n_nodes": s.n_nodes}
            for s in model.segments_
        ],
        "stored_strides": [{"band": b, "rows": len(y)} for _, y, b in getattr(model, "strides_", [])],
        "provenance": provenance,
        "metadata": metadata,
        "arrays_sha256": arrays_digest(arrays),
    }
    try:
        json.dumps(header)
    except (TypeError, ValueError) as exc:
        raise ModelFormatError(f"metadata is not JSON-serialisable: {exc}") from None
    return header


def _json_params(model: HybridForestRegressor) -> dict[str, Any]:
    params = model.get_params(deep=False)
    params["policy"] = None
    if not isinstance(params["fitter"], str):
        raise ModelFormatError(f"a model fitting its updates with {params['fitter']} cannot be saved: a model file "
                               f"stores the fitter by name ('fast' or 'sklearn')")
    rs = params["random_state"]
    if not (rs is None or (isinstance(rs, (int, np.integer)) and not isinstance(rs, bool))):
        params["random_state"] = int(model.seed_)  # a RandomState object: keep the seed it gave
    for key, value in params.items():
        if isinstance(value, np.generic):
            params[key] = value.item()
    return params


def arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over every array except the header: name, dtype, shape and bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(k for k in arrays if k != HEADER_KEY):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def archive_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The .npz bytes of ``arrays`` with the whole-file SHA-256 as the zip comment (the trailer)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    body = buf.getvalue()
    if body[-_EOCD_SIZE:-_EOCD_SIZE + 4] != b"PK\x05\x06" or body[-2:] != b"\x00\x00":
        raise ModelFormatError("numpy wrote an unexpected zip layout; cannot add the checksum trailer")
    body = body[:-2] + struct.pack("<H", _TRAILER_SIZE)
    return body + TRAILER_PREFIX + hashlib.sha256(body).hexdigest().encode("ascii")


# ---------------------------------------------------------------------- feature pipeline
def feature_pipeline(config: Any, cycles: Sequence[Any] = ()) -> dict[str, Any]:
    """The record of how a model's inputs were computed (``features.FeatureConfig`` ``config`` over
    the training ``cycles``): feature set, names and units, causal or zero-phase, filter, velocity
    rule and the training sample rate (``n_samples`` points per cycle: fs = (n_samples - 1) / duration)."""
    fs = np.array([(config.n_samples - 1) / c.duration_s for c in cycles], dtype=np.float64)
    causal = bool(config.causal)
    return {
        "feature_set": config.feature_set,
        "features": [{"name": n, "unit": FEATURE_UNITS[n]} for n in config.names],
        "mode": "causal" if causal else "zero-phase",
        "filter": {"kind": "butterworth-lowpass", "order": int(config.filter_order), "cutoff_hz": float(config.cutoff_hz),
                   "applied": "lfilter from the steady state of the first sample" if causal
                   else "filtfilt, odd padding of the whole cycle"},
        "velocity": "backward difference of the filtered angle, deg/s" if causal
                    else "central differences (numpy.gradient) of the filtered angle, deg/s",
        "n_samples_per_cycle": int(config.n_samples),
        "sample_rate_hz": None if fs.size == 0 else {"min": round(float(fs.min()), 3), "median": round(float(np.median(fs)), 3),
                                                     "max": round(float(fs.max()), 3)},
    }


def check_pipeline(pipeline: Any, feature_names: Sequence[str], what: str) -> None:
    """ModelFormatError unless ``pipeline`` is a feature-pipeline record for ``feature_names``."""
    if not isinstance(pipeline, dict) or pipeline.get("mode") not in PIPELINE_MODES:
        raise ModelFormatError(f"{what} must be a dict whose mode is one of {', '.join(PIPELINE_MODES)}")
    feats = pipeline.get("features")
    if not isinstance(feats, list) or [f.get("name") if isinstance(f, dict) else f for f in feats] != list(feature_names):
        raise ModelFormatError(f"{what} features do not match the model's feature_names {list(feature_names)}")
    filt = pipeline.get("filter")
    if not isinstance(filt, dict) or not isinstance(filt.get("order"), int) or not isinstance(filt.get("cutoff_hz"), (int, float)):
        raise ModelFormatError(f"{what} needs a filter with an integer order and a cutoff_hz")


def check_device_pipeline(pipeline: dict[str, Any] | None, source: str, allow_zero_phase: bool = False) -> None:
    """ExportError unless ``pipeline`` (a model's or manifest's ``feature_pipeline``) is the device's
    causal one; ``allow_zero_phase`` accepts zero-phase and unrecorded pipelines (the caller's risk)."""
    if allow_zero_phase:
        return
    if pipeline is None:
        raise ExportError(f"{source} does not record its feature pipeline (written by an older forestgen or "
                          f"without metadata), so it may be zero-phase while the device computes causal features; "
                          f"re-train with forestgen train, or pass --allow-zero-phase")
    if pipeline.get("mode") != DEVICE_PIPELINE:
        raise ExportError(f"{source} was trained on {pipeline.get('mode')} features but the device computes causal "
                          f"ones (the deployed model would lose accuracy); re-train with forestgen train (causal by "
                          f"default), or pass --allow-zero-phase")


# ---------------------------------------------------------------------- reading
def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The validated JSON header of a model file (arrays are checked too)."""
    return _read(Path(path))[0]


def load_model(path: str | os.PathLike) -> HybridForestRegressor:
    """Read and fully validate a model file; the model carries the header as ``model_info_``."""
    header, arrays = _read(Path(path))
    params = dict(header["estimator"]["params"])
    params["policy"] = None if header["policy"] is None else policy_from_spec(header["policy"])
    try:
        model = HybridForestRegressor(**params)
    except TypeError as exc:
        raise ModelFormatError(f"{path}: estimator parameters do not match this forestgen: {exc}") from None
    model.n_features_in_ = int(header["n_features"])
    model.segments_ = _segments(header, arrays)
    model.feature_min_ = arrays["feature_min"].copy()
    model.feature_max_ = arrays["feature_max"].copy()
    model.seed_ = int(header["seed"])
    model.last_seq_ = int(header["last_seq"])
    model.update_log_ = []
    model.strides_ = _strides(header, arrays)
    model.model_info_ = header
    return model


def _strides(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """The stored strides of a consolidating model (empty for every other model and older files)."""
    meta = header.get("stored_strides") or []
    if not meta:
        return []
    cuts = np.cumsum(arrays["strides_rows"])[:-1]
    return [(X.copy(), y.copy(), m["band"]) for X, y, m in zip(np.split(arrays["strides_X"], cuts),
                                                                np.split(arrays["strides_y"], cuts), meta)]


def _read(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    arrays = _read_arrays(path)
    header = _parse_header(path, arrays.pop(HEADER_KEY, None))
    digest = arrays_digest(arrays)
    if digest != header["arrays_sha256"]:
        raise ModelFormatError(f"{path}: array checksum mismatch (SHA-256 {digest[:12]}… != header "
                               f"{str(header['arrays_sha256'])[:12]}…): the file was modified or corrupted")
    _check_consistency(path, header, arrays)
    return header, arrays


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    data = read_bounded(path, MAX_MODEL_BYTES, "model file", ModelFormatError)
    if data[:4] != b"PK\x03\x04":
        raise ModelFormatError(f"{path} is not a forestgen model file (not an .npz archive)")
    body, trailer = data[:-_TRAILER_SIZE], data[-_TRAILER_SIZE:]
    if not trailer.startswith(TRAILER_PREFIX) or body[-2:] != struct.pack("<H", _TRAILER_SIZE):
        raise ModelFormatError(f"{path} is truncated or lacks the forestgen checksum trailer (not written by save_model)")
    if hashlib.sha256(body).hexdigest().encode("ascii") != trailer[len(TRAILER_PREFIX):]:
        raise ModelFormatError(f"{path} is corrupt: file SHA-256 does not match its trailer (bytes were changed)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {name: npz[name] for name in npz.files}
    except (zipfile.BadZipFile, EOFError) as exc:
        raise ModelFormatError(f"{path} is corrupt or truncated ({exc})") from None
    except ValueError as exc:  # pickled object arrays, bad .npy headers
        raise ModelFormatError(f"{path} holds a corrupt or non-numeric array ({exc})") from None
    except Exception as exc:  # zlib/struct errors from damaged member headers
        raise ModelFormatError(f"{path} is corrupt ({type(exc).__name__}: {exc})") from None


def _parse_header(path: Path, raw: np.ndarray | None) -> dict[str, Any]:
    if raw is None:
        raise ModelFormatError(f"{path} is not a forestgen model file (no '{HEADER_KEY}' entry)")
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise ModelFormatError(f"{path}: header must be a 1-D uint8 array, got {raw.dtype} {raw.shape}")
    try:
        header = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFormatError(f"{path}: header is not valid UTF-8 JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("magic") != MAGIC:
        raise ModelFormatError(f"{path} is not a forestgen model file (magic is not {MAGIC!r})")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelFormatError(f"{path}: unsupported model format_version {version!r}; this forestgen "
                               f"({__version__}) reads version {FORMAT_VERSION}")
    missing = [k for k in _REQUIRED if k not in header]
    if missing:
        raise ModelFormatError(f"{path}: header lacks {', '.join(missing)}")
    return header


def _fail(path: Path, msg: str) -> None:
    raise ModelFormatError(f"{path}: inconsistent model: {msg}")


def _check_consistency(path: Path, header: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    n = header["n_features"]
    if not isinstance(n, int) or not 1 <= n:
        _fail(path, f"n_features must be a positive integer, got {n!r}")
    for key in ("feature_names",) + (("feature_units",) if header["feature_units"] is not None else ()):
        if not isinstance(header[key], list) or len(header[key]) != n:
            _fail(path, f"{key} must list {n} entries")
    if header.get("feature_pipeline") is not None:  # absent in files of forestgen <= 0.1.0 before it
        try:
            check_pipeline(header["feature_pipeline"], header["feature_names"], "feature_pipeline")
        except ModelFormatError as exc:
            _fail(path, str(exc))
    if header["estimator"].get("class") != HybridForestRegressor.__name__ or not isinstance(
            header["estimator"].get("params"), dict):
        _fail(path, f"estimator must be a {HybridForestRegressor.__name__} with params")
    segs = header["segments"]
    if not isinstance(segs, list) or not segs:
        _fail(path, "no segments")
    strides = header.get("stored_strides") or []  # absent in files before consolidation
    expected = {"feature_min", "feature_max"} | {f"seg{i}_{f}" for i in range(len(segs))
                                                 for f in TREE_FIELDS + ("tree_sizes",)}
    if strides:
        expected |= {"strides_rows", "strides_X", "strides_y"}
    if set(arrays) != expected:
        extra, lacking = sorted(set(arrays) - expected), sorted(expected - set(arrays))
        _fail(path, f"arrays do not match the {len(segs)} segments (unexpected {extra}, missing {lacking})")
    for key in ("feature_min", "feature_max"):
        a = arrays[key]
        if a.dtype != np.float64 or a.shape != (n,) or not np.all(np.isfinite(a)):
            _fail(path, f"{key} must be {n} finite float64 values, got {a.dtype} {a.shape}")
    if np.any(arrays["feature_min"] > arrays["feature_max"]):
        _fail(path, "feature_min exceeds feature_max")
    seqs = [s.get("seq") for s in segs]
    if seqs[0] != 0 or len(set(seqs)) != len(seqs) or any(not isinstance(q, int) or q < 0 for q in seqs):
        _fail(path, f"segment seqs must start with base 0 and be unique non-negative integers, got {seqs}")
    if not isinstance(header["last_seq"], int) or header["last_seq"] < max(seqs):
        _fail(path, f"last_seq {header['last_seq']!r} is below the newest segment seq {max(seqs)}")
    for i, seg in enumerate(segs):
        _check_segment(path, i, seg, arrays)
    if strides:
        _check_strides(path, n, strides, arrays)


def _check_strides(path: Path, n: int, strides: Any, arrays: dict[str, np.ndarray]) -> None:
    if not isinstance(strides, list) or any(not isinstance(m, dict) or not isinstance(m.get("band"), str)
                                            or not isinstance(m.get("rows"), int) for m in strides):
        _fail(path, "stored_strides must list {band, rows} entries")
    rows = arrays["strides_rows"]
    total = int(rows.sum()) if rows.dtype == np.int64 else -1
    if rows.dtype != np.int64 or rows.tolist() != [m["rows"] for m in strides] or np.any(rows < 2):
        _fail(path, "strides_rows must be the int64 row counts (>= 2) of stored_strides")
    X, y = arrays["strides_X"], arrays["strides_y"]
    if X.dtype != np.float64 or X.shape != (total, n) or y.dtype != np.float64 or y.shape != (total,) \
            or not (np.all(np.isfinite(X)) and np.all(np.isfinite(y))):
        _fail(path, f"strides_X / strides_y must be {total} finite float64 rows of {n} features and targets")


def _check_segment(path: Path, i: int, seg: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    for key, lo in (("weight", 1), ("max_depth", 1), ("n_trees", 1), ("n_nodes", 1)):
        if not isinstance(seg.get(key), int) or seg[key] < lo:
            _fail(path, f"segment {i} {key} must be an integer >= {lo}, got {seg.get(key)!r}")
    if seg["weight"] > 65535 or not isinstance(seg.get("label"), str):
        _fail(path, f"segment {i} needs a string label and a weight <= 65535")
    sizes = arrays[f"seg{i}_tree_sizes"]
    if sizes.dtype != np.int64 or sizes.shape != (seg["n_trees"],) or np.any(sizes < 1):
        _fail(path, f"segment {i} tree_sizes must be {seg['n_trees']} positive int64 values, got {sizes.dtype} {sizes.shape}")
    total = int(sizes.sum())
    if total != seg["n_nodes"]:
        _fail(path, f"segment {i} tree sizes sum to {total}, header says {seg['n_nodes']} nodes")
    for name in TREE_FIELDS:
        a = arrays[f"seg{i}_{name}"]
        if a.dtype != _DTYPES[name] or a.shape != (total,):
            _fail(path, f"segment {i} {name} must be {total} {np.dtype(_DTYPES[name])} values, got {a.dtype} {a.shape}")


def _segments(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> list[Segment]:
    out = []
    n = header["n_features"]
    for i, seg in enumerate(header["segments"]):
        cuts = np.cumsum(arrays[f"seg{i}_tree_sizes"])[:-1]
        parts = {name: np.split(arrays[f"seg{i}_{name}"], cuts) for name in TREE_FIELDS}
        trees = [TreeArrays(**{name: parts[name][k].copy() for name in TREE_FIELDS}) for k in range(seg["n_trees"])]
        for k, tree in enumerate(trees):
            try:
                tree.validate(n)
            except ModelFormatError as exc:
                raise ModelFormatError(f"segment {i} ({seg['label']}) tree {k}: {exc}") from None
            if tree.depth() > seg["max_depth"]:
                raise ModelFormatError(f"segment {i} ({seg['label']}) tree {k} is deeper than max_depth {seg['max_depth']}")
        band = seg.get("band", "")
        if not isinstance(band, str):
            raise ModelFormatError(f"segment {i} ({seg['label']}): band must be a string")
        out.append(Segment(trees, seg["weight"], seg["label"], seg["seq"], seg["max_depth"], band))
    return out


__all__ = ["save_model", "load_model", "read_header", "arrays_digest", "archive_bytes", "feature_pipeline",
           "check_pipeline", "check_device_pipeline", "MAGIC", "FORMAT_VERSION", "PIPELINE_MODES"]
