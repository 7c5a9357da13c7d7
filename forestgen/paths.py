"""Where the bundled data, the C templates and the firmware sources live."""

from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
REPO_DIR = PACKAGE_DIR.parent


def datasets_dir() -> Path:
    """Folder of the bundled real gait data (shipped as package data)."""
    return PACKAGE_DIR / "datasets"


def templates_dir() -> Path:
    """Folder of the jinja2 C templates (``templates/c`` at the repository top)."""
    path = REPO_DIR / "templates" / "c"
    if not path.is_dir():
        from .errors import ExportError

        raise ExportError(f"C templates not found at {path}; install forestgen from a checkout (pip install -e .)")
    return path


def firmware_dir() -> Path:
    """Folder of the firmware-shaped C sources (``firmware_sim`` at the repository top)."""
    return REPO_DIR / "firmware_sim"
