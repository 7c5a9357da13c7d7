"""Where the bundled data, the C templates, the firmware sources and the build cache live.

``templates/c`` (jinja2 templates), ``templates/runtime`` (hand-written C shipped verbatim) and
``firmware_sim`` sit at the repository top; the wheel maps them inside the package
(``forestgen/templates/...``, ``forestgen/firmware_sim``; see ``pyproject.toml``). Each lookup takes
the installed package's copy first, then the checkout's.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from .errors import ExportError, ToolchainError
from .vendor import ENV_DIR, VendorError, cache_vendor_dir, fetch, package_vendor_dir, verified

PACKAGE_DIR = Path(__file__).resolve().parent.parent  # forestgen/
REPO_DIR = PACKAGE_DIR.parent


def _shipped(*parts: str) -> Path:
    """``PACKAGE_DIR/parts`` (installed wheel) if it is a folder, else ``REPO_DIR/parts`` (checkout)."""
    inside = PACKAGE_DIR.joinpath(*parts)
    return inside if inside.is_dir() else REPO_DIR.joinpath(*parts)


def datasets_dir() -> Path:
    """Folder of the bundled real gait data (shipped as package data)."""
    return PACKAGE_DIR / "datasets"


def templates_dir() -> Path:
    """Folder of the jinja2 C templates (``templates/c``)."""
    path = _shipped("templates", "c")
    if not path.is_dir():
        raise ExportError(f"C templates not found in {PACKAGE_DIR} nor at {path}; reinstall forestgen "
                          f"(pip install forestgen, or pip install -e . from a checkout)")
    return path


def runtime_dir() -> Path:
    """Folder of the hand-written C that ships verbatim with every export and device image
    (``templates/runtime``: ``fg_runtime.h``, the update loader ``fg_segment.h`` + ``fg_sha512.h``,
    the integer fitter ``fg_fit.h`` + ``fg_fit_job.h``)."""
    path = _shipped("templates", "runtime")
    if not path.is_dir():
        raise ExportError(f"C runtime headers not found in {PACKAGE_DIR} nor at {path}; reinstall forestgen "
                          f"(pip install forestgen, or pip install -e . from a checkout)")
    return path


def mains_dir() -> Path:
    """Folder of the benchmark, proof and sanitizer mains (``firmware_sim/mains``)."""
    return firmware_dir() / "mains"


def firmware_dir() -> Path:
    """Folder of the firmware-shaped C sources (``firmware_sim``)."""
    path = _shipped("firmware_sim")
    if not path.is_dir():
        raise ToolchainError(f"firmware sources not found in {PACKAGE_DIR} nor at {path}; reinstall forestgen")
    return path


def example_dir() -> Path:
    """The example Cortex-M4 firmware project (``examples/m4_firmware``: its Makefile builds an export
    into an image for a board; shipped in the wheel beside ``firmware_sim``)."""
    path = _shipped("examples", "m4_firmware")
    if not (path / "Makefile").is_file():
        raise ToolchainError(f"the firmware example is not in {PACKAGE_DIR} nor at {path}; reinstall forestgen")
    return path


def include_dirs() -> list[Path]:
    """The folders a firmware build adds with ``-I`` for the runtime, the control loop, the A/B loader
    and Monocypher (``forestgen paths --include``)."""
    return [runtime_dir(), firmware_dir(), firmware_dir() / "ab", monocypher_dir()]


def vendor_dir() -> Path:
    """Folder of third-party C sources fetched by ``install.sh`` (gitignored, shipped when present)."""
    return PACKAGE_DIR / "_vendor"


def cache_dir(what: str) -> Path:
    """Per-user folder for compiled artefacts (``$FORESTGEN_CACHE`` or the temp folder) / ``what``;
    never inside the package, which may be read-only once installed."""
    base = os.environ.get("FORESTGEN_CACHE") or os.path.join(tempfile.gettempdir(), f"forestgen-{os.getuid()}")
    return Path(base) / what


def monocypher_dir() -> Path:
    """Folder of the Monocypher 4.0.3 sources (``monocypher.c``, ``monocypher.h``, ``LICENSE.txt``):
    the package's ``_vendor/monocypher`` (a wheel carries it; ``install.sh`` fills it in a checkout),
    else the per-user cache, else a copy of ``$FORESTGEN_MONOCYPHER_DIR``. Each C file must match its
    pinned SHA-256 (:mod:`forestgen.core.vendor`)."""
    for path in (package_vendor_dir(), cache_vendor_dir()):
        if verified(path):
            return path
    if os.environ.get(ENV_DIR):
        try:
            return fetch(cache_vendor_dir())
        except VendorError as exc:
            raise ToolchainError(str(exc)) from None
    raise ToolchainError("Monocypher sources (Ed25519 verification of update blobs) are missing or altered: "
                         "run `python3 -m forestgen.core.vendor` (part of install.sh; offline: set "
                         f"{ENV_DIR} to a Monocypher 4.0.3 folder)")
