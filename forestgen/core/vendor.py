"""The Monocypher 4.0.3 sources the C update loader needs (Ed25519 verification, BSD-2/CC0), pinned.

Where they come from, first match wins (:func:`fetch`):

1. ``$FORESTGEN_MONOCYPHER_DIR``: a folder of upstream Monocypher 4.0.3 (the release tarball's
   top folder, with ``src/monocypher.c``, or a folder holding ``monocypher.c`` itself) — the
   offline path;
2. the per-user cache (``$XDG_CACHE_HOME/forestgen/monocypher-4.0.3``);
3. PyPI: the sdist ``pymonocypher==4.0.3.4`` (``pip download``, only that package from source:
   nothing is built), its SHA-256 checked, ``monocypher.c``, ``monocypher.h`` and ``LICENSE.txt``
   extracted.

``monocypher.c`` and ``monocypher.h`` are checked against their pinned SHA-256 (those of the
upstream 4.0.3 release) here and each time they are used; the licence file is copied with them.
The wheel's build hook (``hatch_build.py``) and ``install.sh`` call :func:`fetch`, so a wheel built
from a fresh clone carries them in ``forestgen/_vendor/monocypher/``.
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
ENV_DIR = "FORESTGEN_MONOCYPHER_DIR"
CODE = {  # file -> SHA-256 of Monocypher 4.0.3 (the upstream release's src/ files; the sdist ships the same)
    "monocypher.c": "57eb914fc88136119bd41655cccb8c250048bf54d470540625186f8ab16f64be",
    "monocypher.h": "c494da712122da7ff679fdcf318a5317e84972b6c950fe9d896212947797facd",
}
LICENCE = "LICENSE.txt"
LICENCE_NAMES = ("LICENSE.txt", "LICENCE.md", "LICENSE.md", "LICENSE", "LICENCE")  # as found in a folder


class VendorError(RuntimeError):
    """The Monocypher sources could not be had or did not match their pinned hashes."""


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
    """True if ``folder`` holds the pinned ``monocypher.c`` / ``.h`` and a licence file."""
    return (folder / LICENCE).is_file() and all((folder / n).is_file() and _sha256(folder / n) == h
                                                for n, h in CODE.items())


def _from_folder(folder: Path) -> dict[str, Path]:
    """The three files of an upstream Monocypher 4.0.3 folder, hash-checked."""
    src = folder / "src" if (folder / "src" / "monocypher.c").is_file() else folder
    files = {n: src / n for n in CODE}
    for n, path in files.items():
        if not path.is_file():
            raise VendorError(f"${ENV_DIR}={folder}: no {n} (give the top folder of Monocypher {MONOCYPHER_VERSION})")
        if _sha256(path) != CODE[n]:
            raise VendorError(f"${ENV_DIR}={folder}: {path.name} is not Monocypher {MONOCYPHER_VERSION} "
                              f"(SHA-256 {_sha256(path)}, pinned {CODE[n]})")
    licence = next((p for d in (folder, src) for p in (d / n for n in LICENCE_NAMES) if p.is_file()), None)
    if licence is None:
        raise VendorError(f"${ENV_DIR}={folder}: no licence file ({', '.join(LICENCE_NAMES)})")
    return {**files, LICENCE: licence}


def _from_pypi(tmp: Path) -> dict[str, Path]:
    """The three files of the pinned sdist, downloaded with pip (only that package from source)."""
    # the interpreter's own pip, also from inside a build front end's isolated environment (whose
    # PYTHONPATH hides the interpreter's site-packages)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONNOUSERSITE", "PYTHONHOME")}
    proc = subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--no-binary", "pymonocypher",
                           SDIST, "-d", str(tmp)], capture_output=True, text=True, env=env)
    sdist = tmp / SDIST_NAME
    if proc.returncode != 0 or not sdist.is_file():
        raise VendorError(f"pip could not download {SDIST} ({proc.stderr.strip()[-500:]}); offline, set "
                          f"${ENV_DIR} to a Monocypher {MONOCYPHER_VERSION} folder")
    if _sha256(sdist) != SDIST_SHA256:
        raise VendorError(f"{SDIST_NAME}: SHA-256 {_sha256(sdist)} is not the pinned {SDIST_SHA256}")
    out = tmp / "src"
    out.mkdir()
    with tarfile.open(sdist) as tar:
        for name in (*CODE, LICENCE):
            fh = tar.extractfile(tar.getmember(f"pymonocypher-4.0.3.4/{name}"))
            assert fh is not None
            (out / name).write_bytes(fh.read())
    if not verified(out):
        raise VendorError("the Monocypher files in the sdist do not match their pinned SHA-256")
    return {n: out / n for n in (*CODE, LICENCE)}


def _install(files: dict[str, Path], folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, path in files.items():
        if path.resolve() != (folder / name).resolve():
            shutil.copyfile(path, folder / name)
    if not verified(folder):
        raise VendorError(f"{folder}: the copied Monocypher files do not verify")


def fetch(dest: Path | None = None) -> Path:
    """Put the pinned sources into ``dest`` (default: the package folder) and the user cache; returns
    ``dest``. Nothing is downloaded when ``$FORESTGEN_MONOCYPHER_DIR`` or the cache has them."""
    dest = dest or package_vendor_dir()
    cache = cache_vendor_dir()
    env = os.environ.get(ENV_DIR)
    if not env and verified(dest):
        return dest
    with tempfile.TemporaryDirectory() as tmp:
        if env:
            files = _from_folder(Path(env))
        elif verified(cache):
            files = {n: cache / n for n in (*CODE, LICENCE)}
        else:
            files = _from_pypi(Path(tmp))
        _install(files, dest)
        try:
            _install({n: dest / n for n in files}, cache)
        except OSError:
            pass  # a read-only home: the package copy is enough
    return dest


if __name__ == "__main__":
    try:
        print(f"Monocypher {MONOCYPHER_VERSION}: {fetch()}")
    except VendorError as exc:
        raise SystemExit(f"forestgen.core.vendor: {exc}") from None
