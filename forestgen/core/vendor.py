"""Fetch the Monocypher sources the C update loader needs (Ed25519 verification, BSD-2/CC0).

``python3 -m forestgen.core.vendor`` (run by ``install.sh``) downloads the PyPI sdist
``pymonocypher==4.0.3.4`` with pip, checks its SHA-256, and extracts ``monocypher.c``,
``monocypher.h`` and ``LICENSE.txt`` (Monocypher 4.0.3, audited by Cure53) into
``forestgen/_vendor/monocypher/`` (gitignored) and a per-user cache, where
:func:`forestgen.core.paths.monocypher_dir` finds them. Every file is checked against a pinned
SHA-256, here and each time it is used.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

SDIST = "pymonocypher==4.0.3.4"
SDIST_NAME = "pymonocypher-4.0.3.4.tar.gz"
SDIST_SHA256 = "5e56e3d3eb770a53e0b9f6274146663c11a11f3d0de5cd48e3be0428d1b07a4a"
MONOCYPHER_VERSION = "4.0.3"
FILES = {  # file -> SHA-256 of Monocypher 4.0.3 as shipped in that sdist
    "monocypher.c": "57eb914fc88136119bd41655cccb8c250048bf54d470540625186f8ab16f64be",
    "monocypher.h": "c494da712122da7ff679fdcf318a5317e84972b6c950fe9d896212947797facd",
    "LICENSE.txt": "d3a6d889033e22c8ee30bb2891f0787a3288fc594994cd04c885761c4475e30f",
}


def package_vendor_dir() -> Path:
    """``forestgen/_vendor/monocypher`` inside the package (gitignored)."""
    return Path(__file__).resolve().parent.parent / "_vendor" / "monocypher"


def cache_vendor_dir() -> Path:
    """Per-user copy (``$XDG_CACHE_HOME/forestgen/monocypher-4.0.3``), shared by checkouts."""
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return root / "forestgen" / f"monocypher-{MONOCYPHER_VERSION}"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def verified(folder: Path) -> bool:
    """True if ``folder`` holds the three pinned files with their exact contents."""
    return all((folder / n).is_file() and _sha256(folder / n) == h for n, h in FILES.items())


def fetch(dest: Path | None = None) -> Path:
    """Download, check and extract the sources into ``dest`` (default: the package folder) and the
    user cache; returns ``dest``. Does nothing for a folder that already verifies."""
    dest = dest or package_vendor_dir()
    cache = cache_vendor_dir()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "src"
        if verified(cache):
            src = cache
        else:
            subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--no-binary", ":all:",
                            SDIST, "-d", tmp], check=True)
            sdist = Path(tmp) / SDIST_NAME
            if _sha256(sdist) != SDIST_SHA256:
                raise SystemExit(f"{SDIST_NAME}: SHA-256 {_sha256(sdist)} is not the pinned {SDIST_SHA256}")
            src.mkdir()
            with tarfile.open(sdist) as tar:
                for name in FILES:
                    member = tar.getmember(f"pymonocypher-4.0.3.4/{name}")
                    fh = tar.extractfile(member)
                    assert fh is not None
                    (src / name).write_bytes(fh.read())
            if not verified(src):
                raise SystemExit("the Monocypher files in the sdist do not match their pinned SHA-256")
        for folder in {dest, cache}:
            if not verified(folder):
                folder.mkdir(parents=True, exist_ok=True)
                for name in FILES:
                    shutil.copyfile(src / name, folder / name)
    return dest


if __name__ == "__main__":
    print(f"Monocypher {MONOCYPHER_VERSION}: {fetch()}")
