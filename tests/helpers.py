"""Helpers shared by the tests: small data and models, figures, tools that install.sh installs.

Fixtures live in ``conftest.py``; everything a test file needs from another lives here."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from sklearn.ensemble import RandomForestRegressor

import forestgen
from forestgen.forest.trees import TreeArrays, from_sklearn


def gait_like(n=400, seed=0):
    """Small gait-shaped rows: hip angle (deg), knee/shank/hip velocity (deg/s); torque N·m/kg."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, n)
    X = np.c_[25 * np.sin(phase), 350 * np.cos(phase), 250 * np.sin(2 * phase), 150 * np.cos(phase + 1)]
    X += rng.normal(size=X.shape) * [1, 10, 10, 5]
    y = 1.5 * np.maximum(np.sin(phase - 1), 0) - 0.1 + 0.02 * rng.normal(size=n)
    return X, y


def hybrid(segments, X):
    """A duck-typed HybridForestRegressor: segments given as (trees, weight, label)."""
    return SimpleNamespace(
        segments_=[SimpleNamespace(trees=list(t), weight=w, label=l) for t, w, l in segments],
        n_features_in_=X.shape[1], feature_min_=X.min(axis=0), feature_max_=X.max(axis=0),
    )


def sk_trees(X, y, n=10, depth=6, seed=0):
    rf = RandomForestRegressor(n, max_depth=depth, random_state=seed).fit(X, y)
    return rf, [from_sklearn(t) for t in rf.estimators_]


def leaf_tree(value):
    return TreeArrays(np.array([-2], np.int32), np.array([-2.0]), np.array([-1], np.int32),
                      np.array([-1], np.int32), np.array([float(value)]))


def edge_rows(fp, rng, n=3000):
    """Random int16 rows plus every stored threshold T at T-1, T, T+1 and the int16 extremes."""
    rows = [rng.integers(-32768, 32768, (n, fp.n_features))]
    for seg in fp.segments:
        w = seg.nodes.astype(np.int64)
        r, f, v = w >> 20, (w >> 16) & 0xF, ((w & 0xFFFF) ^ 0x8000) - 0x8000
        for d in (-1, 0, 1):
            x = rng.integers(-2000, 2000, (int((r != 0).sum()), fp.n_features))
            x[np.arange(x.shape[0]), f[r != 0]] = np.clip(v[r != 0] + d, -32768, 32767)
            rows.append(x)
    rows.append(np.array([[-32768] * fp.n_features, [32767] * fp.n_features, [0] * fp.n_features]))
    return np.concatenate(rows).astype(np.int16)


def table_reads(fp, m4: bool) -> int:
    """Flash reads of node tables per call: per tree its root word, one node word per step and the leaf word;
    the M4 walk steps each group of four trees max(levels of its two pairs) times (n % 4 trees: the C walk)."""
    reads = 0
    for t in fp.tables:
        lv = (t.roots & 0xFF).astype(np.int64)
        g = 4 * (lv.size // 4) if m4 else 0
        reads += int(4 * np.maximum(lv[0:g:4], lv[2:g:4]).sum() + 2 * g + (lv[g:] + 2).sum())
    return reads


def lerp_by_hand(x, n):
    """Linear interpolation of the curve x (points at 0..1 evenly) to n points, written out per point."""
    m, out = len(x), []
    for i in range(n):
        pos = i * (m - 1) / (n - 1)
        k = min(int(pos), m - 2)
        frac = pos - k
        out.append(x[k] * (1 - frac) + x[k + 1] * frac)
    return np.array(out)


def tool_or_skip(name: str, unchecked: str) -> str:
    """Path of the ``name`` executable; skip (``unchecked`` says what is then not checked), or fail on CI."""
    exe = shutil.which(name)
    if exe is None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but {name} is missing (install.sh installs it)")
        pytest.skip(f"{name} not installed (install.sh installs it): {unchecked}")
    return exe


def record_figures(monkeypatch, module) -> list[dict]:
    """Spy on ``module.save_figure``: per saved figure its path, axes titles and line data."""
    seen: list[dict] = []
    real = module.save_figure

    def spy(fig, path):
        seen.append({"path": Path(path), "titles": [ax.get_title() for ax in fig.axes],
                     "lines": [[(np.asarray(ln.get_xdata(), float), np.asarray(ln.get_ydata(), float))
                                for ln in ax.get_lines()] for ax in fig.axes],
                     "collections": [len(ax.collections) for ax in fig.axes]})
        return real(fig, path)

    monkeypatch.setattr(module, "save_figure", spy)
    return seen


def assert_png_drawn(path: Path, min_ink: float = 0.02) -> np.ndarray:
    """Decode the PNG: a real image of plausible size with at least ``min_ink`` non-white pixels."""
    import matplotlib.image

    img = matplotlib.image.imread(str(path))
    assert img.ndim == 3 and img.shape[0] >= 300 and img.shape[1] >= 500, img.shape
    ink = float((img[..., :3].mean(axis=2) < 0.85).mean())
    assert ink >= min_ink, f"{path}: only {ink:.1%} of the pixels are drawn"
    return img


def base_and_bad_update(base_dir: Path, upd_dir: Path, base_name: str, upd_name: str, n_trees: int = 10):
    """(base export dir, base FixedPointForest, update export dir, update FixedPointForest)."""
    from forestgen.data.features import FeatureConfig, build_dataset
    from forestgen.data.gait import load_cycles

    ds = build_dataset(load_cycles(), FeatureConfig("study4"))
    train = ds.groups != "2014001"
    rf = RandomForestRegressor(n_estimators=n_trees, max_depth=6, random_state=0, n_jobs=1)
    rf.fit(ds.X[train], ds.y[train])
    res = forestgen.export(rf, base_dir, base_name, X_train=ds.X[train], feature_names=ds.config.names)
    bad = RandomForestRegressor(n_estimators=4, max_depth=5, random_state=1, n_jobs=1)
    bad.fit(ds.X[train], np.minimum(1.5 * ds.y[train], 1.95))
    ures = forestgen.export(bad, upd_dir, upd_name, input_frac_bits=list(res.forest.input_frac_bits),
                            leaf_frac_bits=res.forest.leaf_frac_bits, feature_names=ds.config.names)
    return base_dir, res.forest, upd_dir, ures.forest


def clinic_release(d: Path, rel: Path) -> dict:
    """A causal study4 hybrid (an 8-tree base without 2014001, one 8-tree update on 2014004's rows): the firmware's
    export in ``d`` is the base alone (one model per export: a firmware runs exactly what its export holds), the
    update a signed blob of the same base (the release exported in ``rel``) for a new unit; the image of that blob;
    2014001's C4 recording and the base's and base + update's outputs on it."""
    import copy
    import sys

    from forestgen.codegen.export import read_manifest
    from forestgen.core.paths import REPO_DIR
    from forestgen.data.features import FeatureConfig, build_dataset
    from forestgen.data.gait import load_cycles
    from forestgen.device.features import DeviceFeatureConfig, device_features, quantize_sensors
    from forestgen.firmware.host import trial_signals
    from forestgen.fixed.fixedpoint import FixedPointForest
    from forestgen.forest.hybrid import HybridForestRegressor
    from forestgen.update.abslots import build_image
    from forestgen.update.provision import Provision

    sys.path.insert(0, str(REPO_DIR))
    from fuzz import seeds

    ds = build_dataset(load_cycles(), FeatureConfig("study4", causal=True))
    train, other = ds.groups != "2014001", ds.groups == "2014004"
    m = HybridForestRegressor(n_estimators=8, max_depth=6, update_n_estimators=8, update_max_depth=6, random_state=0,
                              policy="always").fit(ds.X[train], ds.y[train])
    base_model = copy.deepcopy(m)
    m.adapt(ds.X[other][:200], ds.y[other][:200])
    unit = Provision.new()
    forestgen.export(base_model, d, "qm", key=seeds.test_key(), feature_names=list(ds.config.names),
                     device_id=unit.device_id)
    res = forestgen.export(m, rel, "qm", key=seeds.test_key(), blobs=True, security_counter=1,
                           feature_names=list(ds.config.names), device_id=unit.device_id)
    image = build_image([p.read_bytes() for p in sorted(rel.glob("qm_blobs/*.fgsb"))])
    cfg = DeviceFeatureConfig.from_manifest(read_manifest(d, "qm"), 1000, 6.0)
    sig = trial_signals("2014001", "C4", cfg.channels, 1000)
    raw = quantize_sensors(sig.angles_deg)
    X = device_features(cfg, raw)
    fp = res.forest
    base = FixedPointForest.from_words(fp.segments[:1], fp.input_frac_bits, fp.leaf_frac_bits)
    return {"dir": d, "image": image, "raw": raw, "mass_g": int(round(sig.mass_kg * 1000)),
            "base_y": base.predict_q(X), "full_y": fp.predict_q(X), "unit": unit, "model": m, "key": seeds.test_key(),
            "names": list(ds.config.names), "cfg": cfg, "forest": fp}
