"""Train ↔ device consistency: the model file and the manifest record the feature pipeline; anything
that goes to a device refuses a zero-phase (or unrecorded) model unless --allow-zero-phase."""

import json

import pytest

from forestgen.cli import main
from forestgen.core.errors import ModelFormatError
from forestgen.data.features import FeatureConfig
from forestgen.data.synthetic import make_synthetic_cycles
from forestgen.forest.hybrid import HybridForestRegressor
from forestgen.forest.modelio import feature_pipeline, read_header, save_model

TRAIN = ["train", "--subjects", "2014001", "2014004", "--n-estimators", "5", "--max-depth", "4", "--quiet"]


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipeline")
    for kind, extra in (("default", []), ("causal", ["--causal"]), ("zero", ["--zero-phase"])):
        assert main([*TRAIN, *extra, "--out", str(d / f"{kind}.npz")]) == 0
    return d


def test_train_defaults_to_the_device_pipeline_and_records_it(models):
    default = read_header(models / "default.npz")["feature_pipeline"]
    assert default == read_header(models / "causal.npz")["feature_pipeline"]
    assert default["mode"] == "causal" and default["feature_set"] == "study4"
    assert [(f["name"], f["unit"]) for f in default["features"]] == [
        ("hip_angle", "deg"), ("knee_velocity", "deg/s"), ("shank_velocity", "deg/s"), ("hip_velocity", "deg/s")]
    assert default["filter"]["order"] == 2 and default["filter"]["cutoff_hz"] == 6.0
    assert default["n_samples_per_cycle"] == 200 and "backward" in default["velocity"]
    fs = default["sample_rate_hz"]
    assert 100 < fs["min"] <= fs["median"] <= fs["max"] < 400  # 199 intervals over a ~1 s gait cycle
    zero = read_header(models / "zero.npz")["feature_pipeline"]
    assert zero["mode"] == "zero-phase" and "central" in zero["velocity"]


def test_export_refuses_zero_phase_and_unrecorded_models(models, tmp_path, capsys):
    assert main(["export", str(models / "zero.npz"), "--out", str(tmp_path / "z")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "zero-phase" in err and "--allow-zero-phase" in err
    assert not (tmp_path / "z").exists()
    X, y = make_xy()
    bare = save_model(HybridForestRegressor(n_estimators=3, max_depth=3, random_state=0).fit(X, y), tmp_path / "old.npz")
    assert main(["export", str(bare), "--out", str(tmp_path / "o")]) == 2
    assert "does not record its feature pipeline" in capsys.readouterr().err
    assert main(["export", str(models / "zero.npz"), "--out", str(tmp_path / "z"), "--allow-zero-phase"]) == 0
    assert json.loads((tmp_path / "z" / "model.json").read_text())["feature_pipeline"]["mode"] == "zero-phase"


def test_manifest_carries_the_models_pipeline(models, tmp_path, capsys):
    assert main(["export", str(models / "default.npz"), "--out", str(tmp_path / "e"), "--name", "ank"]) == 0
    assert "feature pipeline: causal, 2-pole Butterworth 6 Hz (study4)" in capsys.readouterr().out
    manifest = json.loads((tmp_path / "e" / "ank.json").read_text())
    assert manifest["feature_pipeline"] == read_header(models / "default.npz")["feature_pipeline"]


def test_adapt_keeps_the_pipeline(models, tmp_path):
    out = tmp_path / "me.npz"
    assert main(["adapt", str(models / "default.npz"), "--subject", "2014007", "--cycles", "C4", "--out", str(out)]) == 0
    assert read_header(out)["feature_pipeline"] == read_header(models / "default.npz")["feature_pipeline"]


def test_firmware_write_features_refuses_zero_phase(models, tmp_path, capsys):
    assert main(["export", str(models / "zero.npz"), "--out", str(tmp_path / "z"), "--allow-zero-phase"]) == 0
    fw = ["firmware", str(tmp_path / "z"), "--subject", "2014007", "--write-features", str(tmp_path / "f")]
    assert main(fw) == 2
    assert "zero-phase" in capsys.readouterr().err and not (tmp_path / "f").exists()
    assert main([*fw, "--allow-zero-phase"]) == 0 and (tmp_path / "f" / "fg_features.c").is_file()
    causal = ["firmware", str(models / "default.npz"), "--subject", "2014007", "--write-features", str(tmp_path / "c")]
    assert main([*causal, "--cutoff", "5"]) == 2
    assert "training cutoff 6 Hz" in capsys.readouterr().err
    assert main(causal) == 0 and (tmp_path / "c" / "fg_features.h").is_file()


def test_malformed_pipeline_records_are_refused(tmp_path):
    X, y = make_xy()
    model = HybridForestRegressor(n_estimators=3, max_depth=3, random_state=0).fit(X, y)
    good = feature_pipeline(FeatureConfig(causal=True))
    names = [f["name"] for f in good["features"]]
    assert read_header(save_model(model, tmp_path / "ok.npz", {"feature_names": names, "feature_pipeline": good}))[
        "feature_pipeline"]["sample_rate_hz"] is None  # no cycles given: rate unknown
    for bad in (dict(good, mode="acausal"), dict(good, features=good["features"][:2]), dict(good, filter={})):
        with pytest.raises(ModelFormatError):
            save_model(model, tmp_path / "bad.npz", {"feature_names": names, "feature_pipeline": bad})


def make_xy():
    from forestgen.data.features import build_dataset

    data = build_dataset(make_synthetic_cycles(n_subjects=2, seed=1), FeatureConfig(n_samples=30))
    return data.X, data.y
