"""paths.py: the installed package's copy of templates/c, templates/runtime and firmware_sim first, then the checkout's."""

import pytest

from forestgen.core import paths
from forestgen.core.errors import ExportError, ToolchainError


def test_checkout_folders_when_the_package_has_none():
    assert paths.templates_dir() == paths.REPO_DIR / "templates" / "c"
    assert paths.firmware_dir() == paths.REPO_DIR / "firmware_sim"
    assert (paths.templates_dir() / "model.h.j2").is_file()
    assert paths.runtime_dir() == paths.REPO_DIR / "templates" / "runtime"
    assert (paths.runtime_dir() / "fg_runtime.h").is_file() and not list(paths.runtime_dir().glob("*.j2"))
    assert not [p.name for p in paths.templates_dir().iterdir() if p.suffix != ".j2"]  # templates only
    assert (paths.mains_dir() / "fg_bench_main.c").is_file()


def test_installed_copy_wins(tmp_path, monkeypatch):
    pkg = tmp_path / "site-packages" / "forestgen"
    (pkg / "templates" / "c").mkdir(parents=True)
    (pkg / "templates" / "runtime").mkdir(parents=True)
    (pkg / "firmware_sim").mkdir()
    monkeypatch.setattr(paths, "PACKAGE_DIR", pkg)
    assert paths.templates_dir() == pkg / "templates" / "c"
    assert paths.runtime_dir() == pkg / "templates" / "runtime"
    assert paths.firmware_dir() == pkg / "firmware_sim"


def test_missing_everywhere_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "PACKAGE_DIR", tmp_path / "pkg")
    monkeypatch.setattr(paths, "REPO_DIR", tmp_path)
    with pytest.raises(ExportError, match="C templates not found"):
        paths.templates_dir()
    with pytest.raises(ExportError, match="C runtime headers not found"):
        paths.runtime_dir()
    with pytest.raises(ToolchainError, match="firmware sources not found"):
        paths.firmware_dir()


def test_cache_is_outside_the_package(monkeypatch, tmp_path):
    monkeypatch.setenv("FORESTGEN_CACHE", str(tmp_path))
    assert paths.cache_dir("abslots") == tmp_path / "abslots"
    monkeypatch.delenv("FORESTGEN_CACHE")
    assert paths.PACKAGE_DIR not in paths.cache_dir("harness").parents
