"""Short fuzz runs of the C loader (ASan + UBSan) and of Python-vs-C agreement; the fuzzer itself
must catch a planted loader bug (so a clean run means something)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

from forestgen.core.cbuild import SANITIZE_FLAGS
from forestgen.core.paths import REPO_DIR, runtime_dir

sys.path.insert(0, str(REPO_DIR))
from fuzz import run  # noqa: E402


def _sanitizers_work(tmp_path) -> bool:
    src = tmp_path / "t.c"
    src.write_text("int main(void) { return 0; }\n")
    return subprocess.run(["gcc", *SANITIZE_FLAGS, str(src), "-o", str(tmp_path / "t")], capture_output=True).returncode == 0


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    if shutil.which("gcc") is None or not _sanitizers_work(d):
        if os.environ.get("CI") == "true":
            pytest.fail("gcc with the ASan/UBSan runtime is required in CI")
        pytest.skip("gcc with ASan/UBSan runtime not available")
    return d


def test_short_sanitized_fuzz_run_has_no_findings(workdir):
    res = run.run_c(10_000, seed=7, out=workdir)
    assert res["inputs"] == 10_000 and res["findings"] == 0
    codes = res["codes"]
    assert codes["OK"] > 0  # mutations that stay valid are walked and self-tested
    deep = {"ROOT", "CHILD", "FEATURE", "DEPTH", "LEAF", "OVERFLOW", "ROLLBACK"}
    assert deep <= set(codes), codes  # re-signing + resealing gets past the signature to the semantic checks
    assert {"SIGNATURE", "KEY", "BASE", "UNSIGNED"} <= set(codes), codes


def test_python_mirror_agrees_with_c_on_mutated_blobs(workdir):
    res = run.run_diff(1500, seed=3, out=workdir)
    assert res["findings"] == 0 and len(res["codes"]) >= 8


PLANTED = {
    "no per-node depth check": ("if (depth >= depth_limit) {", "if (depth >= depth_limit + 255u) {"),
    "sections may overrun the blob": ("+ trailer != (uint64_t)len) {", "+ trailer < (uint64_t)len) {"),
    "no leaf range check": ("if (fg_node_value(w) < (int32_t)h->leaf_min ||", "if (0 &&"),
}


@pytest.mark.parametrize("bug", sorted(PLANTED))
def test_fuzzer_catches_a_planted_bug(bug, workdir, tmp_path, monkeypatch):
    """A loader with one check removed must make the run abort (oracle finding or ASan)."""
    inc = tmp_path / "inc"
    inc.mkdir()
    for name in ("fg_runtime.h", "fg_sha512.h"):
        shutil.copy(runtime_dir() / name, inc)
    text = (runtime_dir() / "fg_segment.h").read_text()
    old, new = PLANTED[bug]
    assert text.count(old) == 1
    (inc / "fg_segment.h").write_text(text.replace(old, new))
    monkeypatch.setattr(run, "runtime_dir", lambda: inc)
    with pytest.raises(AssertionError, match="FINDING|AddressSanitizer"):
        run.run_c(100_000, seed=7, out=tmp_path)
