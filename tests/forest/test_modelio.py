"""Model files: round trip, atomic writes, and every corruption class → ModelFormatError."""

import io
import json
import os
import zipfile

import numpy as np
import pytest

from forestgen.core.errors import ModelFormatError, OutputError
from forestgen.forest.hybrid import HybridForestRegressor, ModelNotFittedError
from forestgen.forest.modelio import (
    FORMAT_VERSION,
    MAGIC,
    archive_bytes,
    arrays_digest,
    load_model,
    read_header,
    save_model,
)
from forestgen.forest.policies import Compose, ThresholdPolicy, TreeBudget, WeightedSegments


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(300, 4)) * [10, 100, 1, 5]
    y = np.sin(X[:, 0] / 5) + X[:, 2] + 0.1 * rng.normal(size=300)
    pol = Compose(ThresholdPolicy(1.0), WeightedSegments(6, 3), TreeBudget(40))
    m = HybridForestRegressor(n_estimators=8, max_depth=5, update_n_estimators=6, policy=pol, random_state=3).fit(X, y)
    m.adapt(X[:200] + 1.0, y[:200] * 0.5)
    m.adapt(X[100:], y[100:] + 0.3)
    m.X_test = rng.normal(size=(500, 4)) * [12, 120, 1.2, 6]
    return m


META = {"feature_names": ["ank", "ank_vel", "shank", "thigh"], "feature_units": ["deg", "deg/s", "deg", "deg"],
        "provenance": {"data": "synthetic", "subjects": ["S1", "S2"]}, "note": "test"}


def _saved(model, tmp_path, name="m.npz"):
    return save_model(model, tmp_path / name, META)


def _rewrite(path, edit):
    """Rewrite a model file after ``edit(arrays, header)`` (a valid npz, possibly bad content)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    header = json.loads(arrays.pop("header").tobytes())
    edit(arrays, header)
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    path.write_bytes(archive_bytes(arrays))


def test_round_trip_bit_identical(model, tmp_path):
    path = _saved(model, tmp_path)
    loaded = load_model(path)
    np.testing.assert_array_equal(loaded.predict(model.X_test), model.predict(model.X_test))
    assert [(s.label, s.seq, s.weight, s.max_depth, s.n_trees) for s in loaded.segments_] == [
        (s.label, s.seq, s.weight, s.max_depth, s.n_trees) for s in model.segments_]
    assert loaded.get_params() == model.get_params()
    np.testing.assert_array_equal(loaded.feature_min_, model.feature_min_)
    np.testing.assert_array_equal(loaded.feature_max_, model.feature_max_)
    info = loaded.model_info_
    assert info["magic"] == MAGIC and info["format_version"] == FORMAT_VERSION
    assert info["feature_units"] == META["feature_units"] and info["feature_names"] == META["feature_names"]
    assert info["provenance"]["subjects"] == ["S1", "S2"] and "created" in info["provenance"]
    assert info["metadata"] == {"note": "test"} and info["policy"] == model.policy.spec
    assert read_header(path)["segments"][1]["label"] == "update-1"


def test_loaded_model_keeps_adapting_like_the_original(model, tmp_path):
    loaded = load_model(_saved(model, tmp_path))
    import copy

    original = copy.deepcopy(model)
    cyc = (model.X_test[:200], np.cos(model.X_test[:200, 0]))
    r1, r2 = original.adapt(*cyc), loaded.adapt(*cyc)
    assert r1.added_seq == r2.added_seq == 3 and r1.dropped_seqs == r2.dropped_seqs
    np.testing.assert_array_equal(original.predict(model.X_test), loaded.predict(model.X_test))


def test_file_is_plain_npz_without_pickle(model, tmp_path):
    path = _saved(model, tmp_path)
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
    assert "header.npy" in names and "seg0_threshold.npy" in names
    with np.load(path, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)


def test_default_feature_names_and_no_metadata(model, tmp_path):
    info = load_model(save_model(model, tmp_path / "plain.npz")).model_info_
    assert info["feature_names"] == ["x0", "x1", "x2", "x3"] and info["feature_units"] is None


def test_atomic_write_keeps_existing_file(model, tmp_path, monkeypatch):
    path = _saved(model, tmp_path)
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError(28, "disk full")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OutputError, match="disk full"):
        save_model(model, path, META)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["m.npz"]  # no temp file left


def test_save_errors(model, tmp_path):
    with pytest.raises(ModelNotFittedError):
        save_model(HybridForestRegressor(), tmp_path / "x.npz")
    with pytest.raises(OutputError, match="does not exist"):
        save_model(model, tmp_path / "no" / "x.npz")
    with pytest.raises(ModelFormatError, match="feature_units has 2 entries"):
        save_model(model, tmp_path / "x.npz", {"feature_units": ["a", "b"]})
    with pytest.raises(ModelFormatError, match="JSON"):
        save_model(model, tmp_path / "x.npz", {"provenance": {"when": object()}})
    with pytest.raises(ModelFormatError, match="HybridForestRegressor"):
        save_model(object(), tmp_path / "x.npz")
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.5, 0.9, 0.999])
def test_truncated(model, tmp_path, fraction):
    path = _saved(model, tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(ModelFormatError, match="truncated|not a forestgen"):  # 0 bytes: not an archive
        load_model(path)


def test_flipped_bytes_anywhere(model, tmp_path):
    path = _saved(model, tmp_path)
    data = path.read_bytes()
    rng = np.random.default_rng(1)
    for pos in list(rng.integers(0, len(data), 40)) + [0, 10, 100, len(data) // 2, len(data) - 30]:
        bad = bytearray(data)
        bad[pos] ^= 0x5A
        path.write_bytes(bytes(bad))
        with pytest.raises(ModelFormatError, match="corrupt|truncated|not a forestgen"):
            load_model(path)


def test_not_a_model_file(tmp_path):
    for name, content in (("text.npz", b"hello world"), ("empty.npz", b""), ("pk.npz", b"PK\x03\x04" + b"x" * 200)):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ModelFormatError, match="not a forestgen model file|trailer"):
            load_model(tmp_path / name)
    (tmp_path / "other.npz").write_bytes(archive_bytes({"a": np.arange(3)}))
    with pytest.raises(ModelFormatError, match="no 'header'"):
        load_model(tmp_path / "other.npz")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("readme.txt", "zip, not npz")
    (tmp_path / "zip.npz").write_bytes(buf.getvalue())
    with pytest.raises(ModelFormatError, match="trailer"):
        load_model(tmp_path / "zip.npz")
    with pytest.raises(ModelFormatError, match="does not exist"):
        load_model(tmp_path / "missing.npz")


def test_pickled_array_refused(model, tmp_path):
    path = _saved(model, tmp_path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["seg0_value"] = np.array([{"evil": 1}], dtype=object)
    path.write_bytes(archive_bytes(arrays))
    with pytest.raises(ModelFormatError, match="corrupt or non-numeric"):
        load_model(path)


def test_plain_npz_without_trailer_refused(model, tmp_path):
    path = _saved(model, tmp_path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ModelFormatError, match="checksum trailer"):
        load_model(path)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda a, h: h.update(format_version=2), "unsupported model format_version 2"),
        (lambda a, h: h.update(format_version="1"), "unsupported model format_version"),
        (lambda a, h: h.update(magic="something"), "magic"),
        (lambda a, h: h.pop("seed"), "header lacks seed"),
        (lambda a, h: h.update(arrays_sha256="0" * 64), "checksum mismatch"),
        (lambda a, h: a["seg1_threshold"].__setitem__(0, 1.5), "checksum mismatch"),
    ],
)
def test_header_and_hash_errors(model, tmp_path, edit, match):
    path = _saved(model, tmp_path)
    _rewrite(path, lambda a, h: (a.__setitem__("seg1_threshold", a["seg1_threshold"].copy()), edit(a, h)))
    with pytest.raises(ModelFormatError, match=match):
        load_model(path)


def _rehash(a, h):
    h["arrays_sha256"] = arrays_digest(a)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda a, h: a.update(seg1_value=a["seg1_value"][:-1]), "segment 1 value must be"),
        (lambda a, h: a.update(seg0_left=a["seg0_left"].astype(np.int64)), "segment 0 left must be"),
        (lambda a, h: a.update(feature_min=a["feature_min"][:2]), "feature_min must be 4"),
        (lambda a, h: a.update(feature_max=a["feature_min"] - 1), "feature_min exceeds"),
        (lambda a, h: a.pop("seg2_feature"), "missing \\['seg2_feature'\\]"),
        (lambda a, h: a.update(extra=np.zeros(2)), "unexpected \\['extra'\\]"),
        (lambda a, h: h["segments"][1].update(n_nodes=3), "header says 3 nodes"),
        (lambda a, h: h["segments"][1].update(n_trees=99), "tree_sizes must be 99"),
        (lambda a, h: h["segments"][2].update(seq=0), "unique"),
        (lambda a, h: h["segments"][1].update(weight=0), "weight must be an integer >= 1"),
        (lambda a, h: h.update(last_seq=1), "last_seq 1 is below"),
        (lambda a, h: h.update(feature_names=["a"]), "feature_names must list 4"),
        (lambda a, h: h["estimator"].update({"class": "Other"}), "estimator must be"),
        (lambda a, h: h["estimator"]["params"].update(colour="red"), "estimator parameters"),
        (lambda a, h: a["seg0_feature"].__setitem__(0, 7), "feature index is outside"),
        (lambda a, h: a["seg0_left"].__setitem__(0, 0), "child index"),
        (lambda a, h: h["segments"][0].update(max_depth=2), "deeper than max_depth 2"),
    ],
)
def test_inconsistent_content(model, tmp_path, edit, match):
    path = _saved(model, tmp_path)

    def change(a, h):
        for k in list(a):
            a[k] = a[k].copy()
        edit(a, h)
        _rehash(a, h)

    _rewrite(path, change)
    with pytest.raises(ModelFormatError, match=match):
        load_model(path)
