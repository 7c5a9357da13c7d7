"""The pinned Monocypher sources: the offline folder ($FORESTGEN_MONOCYPHER_DIR), the cache, the checks."""

import shutil

import pytest

from forestgen.core import paths, vendor
from forestgen.core.errors import ToolchainError


@pytest.fixture
def upstream(tmp_path):
    """A folder laid out like the upstream 4.0.3 release tarball (src/, LICENCE.md)."""
    have = paths.monocypher_dir()
    top = tmp_path / "monocypher-4.0.3"
    (top / "src").mkdir(parents=True)
    for n in vendor.CODE:
        shutil.copyfile(have / n, top / "src" / n)
    (top / "LICENCE.md").write_text("BSD-2-Clause OR CC0-1.0\n")
    return top


def test_offline_folder_is_hash_checked_and_copied(upstream, tmp_path, monkeypatch):
    monkeypatch.setenv(vendor.ENV_DIR, str(upstream))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    dest = vendor.fetch(tmp_path / "dest")
    assert vendor.verified(dest) and vendor.verified(vendor.cache_vendor_dir())
    assert (dest / vendor.LICENCE).read_text() == "BSD-2-Clause OR CC0-1.0\n"


def test_offline_folder_with_other_sources_is_refused(upstream, tmp_path, monkeypatch):
    monkeypatch.setenv(vendor.ENV_DIR, str(upstream))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    source = upstream / "src" / "monocypher.c"
    good = source.read_bytes()
    source.write_bytes(good + b"/* changed */\n")
    with pytest.raises(vendor.VendorError, match="monocypher.c is not Monocypher 4.0.3"):
        vendor.fetch(tmp_path / "dest")
    assert not (tmp_path / "dest").exists()  # nothing half-copied
    source.write_bytes(good)
    (upstream / "src" / "monocypher.h").unlink()
    with pytest.raises(vendor.VendorError, match="no monocypher.h"):
        vendor.fetch(tmp_path / "dest")


def test_monocypher_dir_falls_back_to_the_offline_folder(upstream, tmp_path, monkeypatch):
    monkeypatch.setattr(paths, "package_vendor_dir", lambda: tmp_path / "nopkg")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv(vendor.ENV_DIR, raising=False)
    with pytest.raises(ToolchainError, match="FORESTGEN_MONOCYPHER_DIR"):
        paths.monocypher_dir()
    monkeypatch.setenv(vendor.ENV_DIR, str(upstream))
    assert paths.monocypher_dir() == vendor.cache_vendor_dir() and vendor.verified(paths.monocypher_dir())


def test_a_verified_folder_is_left_alone(tmp_path, monkeypatch):
    monkeypatch.delenv(vendor.ENV_DIR, raising=False)
    dest = tmp_path / "dest"
    shutil.copytree(paths.monocypher_dir(), dest)
    before = {p.name: p.stat().st_mtime_ns for p in dest.iterdir()}
    assert vendor.fetch(dest) == dest and {p.name: p.stat().st_mtime_ns for p in dest.iterdir()} == before
    (dest / "monocypher.h").write_text("altered\n")
    assert not vendor.verified(dest)
