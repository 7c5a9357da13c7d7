"""The package version (one place; the top-level package and every written file read it here)."""

__version__ = "0.1.0"
