"""Every command × every bad input: exit 2, exactly one line on stderr, no traceback, nothing written.

In-process (``forestgen.cli.main``) except where only a real process shows it (SIGPIPE, a missing
emulator package)."""

import base64
import hashlib
import json
import os
import zlib
import shutil
import stat
import subprocess
import sys

import numpy as np
import pytest

from forestgen.cli import main
from forestgen.codegen.export import export
from forestgen.data.features import FEATURE_UNITS, FeatureConfig, build_dataset
from forestgen.fixed.fixedpoint import quantize
from forestgen.forest.hybrid import HybridForestRegressor
from forestgen.forest.modelio import feature_pipeline, save_model

from helpers import gait_like


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """A small model file, its export folder and broken copies of the export's manifest."""
    root = tmp_path_factory.mktemp("bad")
    X, y = gait_like(300)
    model = HybridForestRegressor(n_estimators=3, max_depth=4, update_n_estimators=2, random_state=0).fit(X, y)
    model.adapt(X[:80], y[:80] + 0.2)
    config = FeatureConfig(feature_set="thigh4", causal=True)
    save_model(model, root / "m.npz", {"feature_names": list(config.names), "feature_pipeline": feature_pipeline(config),
                                       "feature_units": [FEATURE_UNITS[n] for n in config.names]})
    export(model, root / "exp", name="m")
    manifest = json.loads((root / "exp" / "m.json").read_text())
    broken = {
        "nokey": {k: v for k, v in manifest.items() if k != "segments"},
        "wrongtype": dict(manifest, features="thigh_angle"),
        "badweight": dict(manifest, segments=[dict(manifest["segments"][0], weight=0)]),
        "strint": dict(manifest, n_features="4"),
    }
    for key, m in broken.items():
        shutil.copytree(root / "exp", root / key)
        (root / key / "m.json").write_text(json.dumps(m))
    (root / "blobsfile").mkdir()
    (root / "blobsfile" / "m_blobs").write_text("a file, not a folder")
    (root / "afolder").mkdir()
    (root / "empty.fgsb").write_bytes(b"")
    os.symlink(root / "nowhere", root / "dangling")
    stale = dict(manifest, walk_choice={"budget": {"flash_bytes": "256k"}})
    shutil.copytree(root / "exp", root / "stale")
    (root / "stale" / "m.json").write_text(json.dumps(stale))
    assert main(["device", "--flash", str(root / "dev_ok.json"), "--base", str(root / "exp"), "status"]) == 0
    good = json.loads((root / "dev_ok.json").read_text())
    geometry = good["geometry"]
    devices = {  # broken device files
        "dev_truncated": dict(good, flash_at_boot=base64.b64encode(zlib.compress(b"\xff" * 100)).decode()),
        "dev_nogeometry": {k: v for k, v in good.items() if k != "geometry"},
        "dev_badb64": dict(good, flash_at_boot="!!not base64!!"),
        "dev_badzlib": dict(good, flash_at_boot=base64.b64encode(b"not zlib").decode()),
        "dev_wrongtype": dict(good, geometry=dict(geometry, sector_size="16384")),
        "dev_booltype": dict(good, dev="yes"),
        "dev_badgeometry": dict(good, geometry=dict(geometry, sector_size=100)),
        "dev_badsession": dict(good, session=[{"op": "erase"}]),
        "dev_list": [good],
    }
    for name, st in devices.items():
        (root / f"{name}.json").write_text(json.dumps(st))
    return root


def _state(root):
    """Path -> (mode, sha256) of everything under root."""
    out = {}
    for d, dirs, files in os.walk(root):
        for n in dirs + files:
            p = os.path.join(d, n)
            st = os.lstat(p)
            digest = hashlib.sha256(open(p, "rb").read()).hexdigest() if stat.S_ISREG(st.st_mode) else ""
            out[os.path.relpath(p, root)] = (st.st_mode, digest)
    return out


M, E, OUT = "{model}", "{export}", "{out}"
BAD = [  # (argv with placeholders, a fragment of the one error line)
    (["train", "--seed", "-1", "--out", OUT], "--seed: must be 0..4294967295, got -1"),
    (["train", "--max-depth", "0", "--out", OUT], "--max-depth: must be 1..16, got 0"),
    (["train", "--n-jobs", "0", "--out", OUT], "--n-jobs: must be 1..64, got 0"),
    (["train", "--n-estimators", "0", "--out", OUT], "--n-estimators: must be 1..4096"),
    (["train", "--update-max-depth", "40", "--out", OUT], "--update-max-depth: must be 1..12"),
    (["train", "--seed", "x", "--out", OUT], "expected an integer, got 'x'"),
    (["train", "--out", "/dev/full"], "/dev/full is not a regular file"),
    (["train", "--out", "/proc/forestgen.npz"], "cannot write /proc/forestgen.npz"),
    (["train", "--out", "{root}/afolder"], "is a folder"),
    (["train", "--out", "{root}/missing/m.npz"], "does not exist"),
    (["train", "--policy", "weighted:99999x1", "--out", OUT], "at most 4096 trees per segment"),
    (["train", "--policy", "weighted:20x5d40", "--out", OUT], "depth at most 12"),
    (["adapt", M, "--subject", "2014001", "--out", "/dev/full"], "/dev/full is not a regular file"),
    (["adapt", M, "--subject", "2014001", "--out", "/proc/x.npz"], "cannot write /proc/x.npz"),
    (["adapt", M, "--subject", "2014001", "--policy", "weighted:99999x1", "--out", OUT], "at most 4096"),
    (["adapt", "/dev/zero", "--subject", "2014001", "--out", OUT], "/dev/zero is not a regular file"),
    (["export", M, "--out", "/dev/full"], "/dev/full exists and is not a folder"),
    (["export", M, "--out", "/proc/fgx"], "/proc"),
    (["export", M, "--out", OUT, "--name", "stdint"], "would shadow the C library header <stdint.h>"),
    (["export", M, "--out", OUT, "--name", "int"], "C keyword"),
    (["export", M, "--out", "{root}/blobsfile", "--name", "m", "--blob", "--device-id", "ab" * 16],
     "m_blobs exists and is not a folder"),
    (["export", M, "--out", OUT, "--blob"], "--blob needs --device-id"),
    (["export", M, "--out", OUT, "--blob", "--device-id", "00" * 16], "not all zero"),
    (["export", M, "--out", OUT, "--blob", "--device-id", "xyz"], "32 hex digits"),
    (["export", M, "--out", OUT, "--device-id", "ab" * 16], "need --blob"),
    (["export", M, "--out", OUT, "--name", "monocypher"], "stem of a file the export ships"),
    (["export", M, "--out", OUT, "--name", "fg_segment"], "reserved"),
    (["export", M, "--out", OUT, "--name", "m_trust"], "ends in _trust"),
    (["export", M, "--out", OUT, "--name", "m_blobs"], "ends in _trust, _blobs"),
    (["export", M, "--out", OUT, "--walk", "auto", "--flash-budget-kb", "nan"], "--flash-budget-kb: must be a finite"),
    (["export", M, "--out", OUT, "--walk", "auto", "--flash-budget-kb", "inf"], "--flash-budget-kb: must be a finite"),
    (["export", M, "--out", OUT, "--walk", "auto", "--latency-us", "-1"], "--latency-us: must be a finite"),
    (["export", M, "--out", "{root}/stale", "--name", "m", "--walk", "auto"], "walk_choice.budget.flash_bytes = '256k'"),
    (["export", M, "--out", "{root}/dangling"], "is a symbolic link"),
    (["adapt", M, "--subject", "2014001", "--policy", "threshold:2", "--out", OUT], "R² level in -1..1"),
    (["adapt", M, "--subject", "2014001", "--out", M], "is the input model"),
    (["export", "/dev/zero", "--out", OUT], "/dev/zero is not a regular file"),
    (["export", M, "--out", OUT, "--input-frac-bits", "15,15,15,15"], "would collapse"),
    (["export", M, "--out", OUT, "--headroom", "1e-300"], "would collapse"),
    (["export", M, "--out", OUT, "--headroom", "nan"], "--headroom: must be a finite number"),
    (["export", M, "--out", OUT, "--headroom", "0"], "--headroom: must be a finite number > 0"),
    (["export", M, "--out", OUT, "--input-frac-bits", "16,0,0,0"], "each value must be 0..15"),
    (["export", M, "--out", OUT, "--input-frac-bits", "a,b"], "comma-separated integers"),
    (["export", M, "--out", OUT, "--input-frac-bits", "8,8"], "input_frac_bits must be 4 integers"),
    (["export", M, "--out", OUT, "--leaf-frac-bits", "16"], "--leaf-frac-bits: must be 0..15"),
    (["verify", M, "--random", "-1"], "--random: must be 0..10000000, got -1"),
    (["verify", M, "--export-dir", "/dev/full"], "/dev/full exists and is not a folder"),
    (["verify", "{root}/nokey"], "has no 'segments'"),
    (["verify", "{root}/wrongtype"], "features = 'thigh_angle' is not valid"),
    (["verify", "{root}/strint"], "n_features = '4' is not valid"),
    (["target", E, "--mhz", "0"], "--mhz: must be a finite number > 0"),
    (["target", E, "--mhz", "nan"], "--mhz: must be a finite number"),
    (["target", E, "--mhz", "inf"], "--mhz: must be a finite number"),
    (["target", E, "--wait-states", "-1"], "--wait-states: must be 0..15, got -1"),
    (["target", E, "--rows", "0"], "--rows: must be 1..5000"),
    (["target", "{root}/nokey"], "has no 'segments'"),
    (["target", "{root}/badweight"], "segments[0].weight = '0' is not valid"),
    (["firmware", "{root}/wrongtype", "--subject", "2014001"], "features = 'thigh_angle' is not valid"),
    (["firmware", "{root}/badweight", "--subject", "2014001"], "segments[0].weight"),
    (["firmware", E, "--subject", "2014001", "--fs", "0"], "--fs: must be 100..100000"),
    (["firmware", E, "--subject", "2014001", "--cutoff", "-1"], "--cutoff: must be a finite number > 0"),
    (["firmware", E, "--subject", "2014001", "--write-features", "/dev/full"], "/dev/full exists and is not a folder"),
    (["firmware", E], "--subject is required to replay a trial"),
    (["firmware", E, "--write-features", "{root}/wf", "--m4"], "--subject is required to replay a trial"),
    (["inspect", "/dev/zero"], "/dev/zero is not a regular file"),
    (["inspect", "{root}/missing.fgsb"], "it does not exist"),
    (["inspect", M, "--max-depth", "-1"], "--max-depth: must be 0..255"),
    (["ablation", "--out", "/dev/full"], "/dev/full is not a regular file"),
    (["ablation", "--seed", "-1"], "--seed: must be"),
    (["ablation", "--n-estimators", "0"], "--n-estimators: must be 1..4096"),
    (["evaluate", "--out", "/dev/full"], "/dev/full exists and is not a folder"),
    (["evaluate", "--jobs", "0"], "--jobs: must be 1..64"),
    (["evaluate", "--scheduler", "local:0"], "--scheduler: local:N needs N >= 1"),
    (["evaluate", "--scheduler", "nowhere"], "--scheduler: takes local:N or a dask scheduler address"),
    (["evaluate", "--compare-feature-sets", "thigh5", "--out", "{root}/newdir"], "unknown feature set 'thigh5'"),
    (["evaluate", "--data", "{root}/afolder", "--out", "{root}/newdir"], "is not a regular file"),
    (["train", "--scheduler", "local:x", "--out", OUT], "--scheduler: local:N needs N >= 1"),
    (["train", "--data", "/dev/zero", "--out", OUT], "/dev/zero is not a regular file"),
    (["evaluate", "--policies", "x=weighted:20x5d40", "--out", "{root}/newdir"], "depth at most 12"),
    (["bench", "--out", "/dev/full"], "/dev/full exists and is not a folder"),
    (["bench", "--tick-share", "1.5"], "--tick-share: must be a finite number > 0 and <= 1"),
    (["run", "--out", "/dev/full"], "/dev/full exists and is not a folder"),
    (["run", "--policy", "weighted:99999x1", "--out", "{root}/newdir"], "at most 4096"),
    (["inspect", "{root}/empty.fgsb"], "is empty (0 bytes)"),
    (["fitbench", "--depth", "0"], "--depth: must be 1..16, got 0"),
    (["fitbench", "--trees", "0"], "--trees: must be 1..256, got 0"),
    (["fitbench", "--threshold", "upper"], "--threshold: invalid choice: 'upper'"),
    (["fitbench", "--seeds", "0"], "--seeds: must be 1..64, got 0"),
    (["fitbench", "--seeds", "two"], "--seeds: expected an integer, got 'two'"),
    (["fitbench", "--out", "/dev/full"], "/dev/full exists and is not a folder"),
    (["device", "--flash", "/dev/full", "status"], "device file /dev/full is not a regular file"),
    (["device", "--flash", "/dev/zero", "status"], "device file /dev/zero is not a regular file"),
    (["device", "--flash", "{root}/nodev.json", "status"], "does not exist yet: pass --base DIR"),
    (["device", "--flash", "{root}/dev.json", "install"], "install and rotate take one file"),
    (["device", "--flash", "{root}/dev.json", "--base", E, "--sector-size", "100", "status"], "must be 256..262144"),
    (["device", "--flash", "{root}/dev.json", "--base", E, "--sector-size", "1000", "status"], "multiple of 32"),
    (["device", "--flash", "{root}/dev.json", "--base", E, "--otp-bytes", "12", "status"], "multiple of 8"),
    (["device", "--flash", "{root}/dev.json", "--base", E, "--provision", "{root}/m.npz", "status"],
     "more than the 4096 a provisioning record may have"),
    (["device", "--flash", "{root}/dev.json", "--base", E, "--provision", "{root}/empty.fgsb", "status"],
     "PROVISION: a provisioning record is 96 bytes, got 0"),
    (["device", "--flash", "{root}/dev_truncated.json", "status"], "holds 100 bytes, its geometry says"),
    (["device", "--flash", "{root}/dev_nogeometry.json", "status"], "is missing 'geometry'"),
    (["device", "--flash", "{root}/dev_badb64.json", "status"], "flash_at_boot is not base64"),
    (["device", "--flash", "{root}/dev_badzlib.json", "status"], "flash_at_boot is not base64 of zlib data"),
    (["device", "--flash", "{root}/dev_wrongtype.json", "status"], "geometry.sector_size has the wrong type"),
    (["device", "--flash", "{root}/dev_booltype.json", "status"], "dev has the wrong type"),
    (["device", "--flash", "{root}/dev_badgeometry.json", "status"], "sector_size = 100 is outside"),
    (["device", "--flash", "{root}/dev_badsession.json", "status"], "unknown session operation 'erase'"),
    (["device", "--flash", "{root}/dev_list.json", "status"], "is not a forestgen device file"),
    (["device", "--flash", "{root}/dev_ok.json", "--sector-size", "1024", "status"], "its geometry cannot change"),
    (["device", "--flash", "{root}/dev_ok.json", "--dev", "status"], "only create a device"),
    (["device", "--flash", "{root}/dev_ok.json", "rotate", "{root}/missing.fgrr"], "it does not exist"),
    (["device", "--flash", "{root}/dev.json", "--base", E, "--slot-sectors", "0", "status"],
     "--slot-sectors: must be 1..64, got 0"),
    (["device", "--flash", "{root}/dev.json", "--base", E, "--dev", "install", "/dev/zero"],
     "blob /dev/zero is not a regular file"),
    (["keygen", "--out", "{root}/missing/k"], "folder {root}/missing does not exist"),
    (["keygen", "--out", ""], "is not a file stem"),
    (["keygen", "--out", "/dev/full"], "is an existing folder, device or link"),
    (["keygen", "--out", "/dev/fgkey"], "is a system folder"),
    (["keygen", "--out", "{root}/afolder"], "is an existing folder"),
    (["keygen", "--out", "{root}/dangling"], "is an existing folder, device or link"),
    (["provision", "--out", "/dev/full"], "is an existing folder, device or link"),
    (["provision", "--out", "{root}/u", "--device-id", "00" * 16], "not all zero"),
    (["provision", "--out", "{root}/u", "--device-class", "-1"], "--device-class: must be"),
    (["rotate", "--sign", "{root}/missing.pem", "--new", "{root}/missing.pem", "--device-id", "ab" * 16, "--epoch", "1",
      "--out", "{root}/r.fgrr"], "cannot read signing key"),
    (["rotate", "--sign", "{root}/m.npz", "--new", "{root}/m.npz", "--device-id", "ab", "--epoch", "1",
      "--out", "{root}/r.fgrr"], "32 hex digits"),
    (["rotate", "--sign", "{root}/m.npz", "--new", "{root}/m.npz", "--device-id", "ab" * 16, "--epoch", "0",
      "--out", "{root}/r.fgrr"], "--epoch: must be 1..4294967295"),
    (["rotate", "--sign", "{root}/m.npz", "--new", "{root}/m.npz", "--device-id", "ab" * 16, "--epoch", "1",
      "--revoke", "xyz", "--out", "{root}/r.fgrr"], "a key id is 16 hex digits"),
    (["inspect", "{root}/empty.fgsb", "--device-id", "ab" * 16, "--provision", "{root}/m.npz"], "not both"),
    (["personalise", "{root}/m.npz", "--subject", "nobody"], "unknown subject(s) nobody"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--provision", "{root}/empty.fgsb"],
     "PROVISION: a provisioning record is 96 bytes, got 0"),
    (["personalise", "{root}/missing.npz", "--subject", "2014001"], "no such model file or export folder"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--cycles", "C9/r"], "a cycle is CONDITION/SIDE"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--trees", "129"], "--trees: must be 1..128, got 129"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--skip-above", "2"], "--skip-above: must be"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--normative-lag-ms", "600"], "--normative-lag-ms: must be"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--write-normative", "{root}/missing/n.h"],
     "folder {root}/missing does not exist"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--device", "{root}/d.json"],
     "--device writes the device after one walk: give --cycles too"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--bound-pct", "101"], "--bound-pct: must be 0..100"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--delta", "-1"], "--delta: must be"),
    (["personalise", "{root}/m.npz", "--subject", "2014001", "--confirm-mode", "nobody"], "invalid choice"),
    (["device", "--flash", "{root}/dev.json", "--base", E, "confirm-trial"], "--sign KEY.pem goes with confirm-trial"),
    (["device", "--flash", "{root}/dev.json", "--base", E, "--sign", "{root}/k.pem", "status"],
     "--sign KEY.pem goes with confirm-trial"),
    (["nosuchcommand"], "invalid choice"),
]


def patch_everywhere(monkeypatch, original, replacement) -> None:
    """Replace ``original`` in every forestgen module that binds it (modules import names at the top:
    patching the defining module alone would miss them). Every module is imported first, so none
    binds the replacement for good."""
    import importlib
    import pkgutil
    import sys

    import forestgen

    for info in pkgutil.walk_packages(forestgen.__path__, "forestgen."):
        importlib.import_module(info.name)
    for name, module in list(sys.modules.items()):
        if name.split(".")[0] == "forestgen":
            for attr, value in list(vars(module).items()):
                if value is original:
                    monkeypatch.setattr(module, attr, replacement)


@pytest.mark.parametrize("argv,fragment", BAD, ids=[" ".join(a[:3]) + f" #{k}" for k, (a, _) in enumerate(BAD)])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(work, capsys, monkeypatch, argv, fragment):
    def work_started(*a, **k):
        raise AssertionError("the bad input was found only after the work started")
    monkeypatch.setattr(HybridForestRegressor, "fit", work_started)  # every check comes before any training,
    monkeypatch.setattr(HybridForestRegressor, "adapt", work_started)
    patch_everywhere(monkeypatch, build_dataset, work_started)  # data loading
    if "collapse" not in fragment and "input_frac_bits" not in fragment:  # ... and before quantizing
        patch_everywhere(monkeypatch, quantize, work_started)
    subs = {"model": str(work / "m.npz"), "export": str(work / "exp"), "out": str(work / "new_out"),
            "root": str(work)}
    argv = [a.format(**subs) for a in argv]
    before = _state(work)
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse
        code = exc.code
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert code == 2, captured.err
    assert len(lines) == 1 and "Traceback" not in captured.err, captured.err
    assert fragment.format(**subs) in lines[0], lines[0]
    assert lines[0].startswith("forestgen")
    assert _state(work) == before  # nothing written, nothing removed
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode) and not os.path.exists("/proc/forestgen.npz")


def _run(code, *args, **kw):
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, **kw)


def test_closed_stdout_is_quiet(work):
    """``forestgen inspect ... | head -0``: no BrokenPipeError traceback, exit 141 (as SIGPIPE)."""
    r, w = os.pipe()
    os.close(r)
    proc = subprocess.run([sys.executable, "-m", "forestgen.cli", "export", str(work / "m.npz"), "--out",
                           str(work / "pipe_out")], stdout=w, stderr=subprocess.PIPE, text=True)
    os.close(w)
    assert proc.returncode == 141 and proc.stderr == "", proc.stderr
    shutil.rmtree(work / "pipe_out")


def test_target_without_unicorn_is_the_toolchain_error_line(work):
    code = ("import sys; sys.modules['unicorn'] = None\n"
            "from forestgen.cli import main; sys.exit(main(sys.argv[1:]))")
    proc = _run(code, "target", str(work / "exp"))
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "the emulator needs unicorn, capstone and pyelftools" in lines[0] or "not found on PATH" in lines[0]
    proc = _run("import sys; sys.modules['unicorn'] = None\nimport forestgen.target.measure")
    assert proc.returncode == 0, proc.stderr  # no module-level unicorn import left


def test_library_parameters_are_checked_too():
    from forestgen.core.errors import ForestgenError

    X, y = gait_like(50)
    for bad in [dict(random_state=-1), dict(max_depth=0), dict(n_jobs=0), dict(random_state=2**32)]:
        with pytest.raises(ForestgenError, match=next(iter(bad))):
            HybridForestRegressor(n_estimators=2, **bad).fit(X, y)
    assert np.isfinite(HybridForestRegressor(n_estimators=2, n_jobs=-1, random_state=2**32 - 1).fit(X, y).predict(X)).all()


def test_allow_collapse_overrides_the_refusal(work, capsys, tmp_path):
    args = ["export", str(work / "m.npz"), "--out", str(tmp_path / "e"), "--headroom", "1e-300"]
    assert main(args) == 2 and "would collapse" in capsys.readouterr().err
    assert main([*args, "--allow-collapse"]) == 0
    m = json.loads((tmp_path / "e" / "model.json").read_text())
    assert [f["frac_bits"] for f in m["features"]] == [15] * 4
