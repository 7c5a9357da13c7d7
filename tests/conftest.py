"""Shared test policy: tests marked ``target`` need the Cortex-M4 cross toolchain and the emulator
packages (unicorn, capstone, pyelftools).

Without either they are skipped with the install hint, except under ``CI=true``, where a missing
one is a failure (CI installs both: see install.sh)."""

import os

import pytest


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("target") is None:
        return
    from forestgen.core.errors import ToolchainError
    from forestgen.target.emulator import require_emulator
    from forestgen.target.toolchain import find_toolchain

    try:
        find_toolchain()
        require_emulator()
    except ToolchainError as exc:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but the cross toolchain or emulator is missing: {exc}")
        pytest.skip(str(exc))
