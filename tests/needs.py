"""Test helper: a tool install.sh installs — its path, a skip without it, a failure under CI=true."""

import os
import shutil

import pytest


def tool_or_skip(name: str, unchecked: str) -> str:
    """Path of the ``name`` executable; skip (``unchecked`` says what is then not checked), or fail on CI."""
    exe = shutil.which(name)
    if exe is None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but {name} is missing (install.sh installs it)")
        pytest.skip(f"{name} not installed (install.sh installs it): {unchecked}")
    return exe
