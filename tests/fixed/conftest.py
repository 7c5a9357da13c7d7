"""Fixtures of the fixed-point tests."""

import pytest

from forestgen.codegen.fit_harness import build_fit_harness


@pytest.fixture(scope="module")
def c():
    """The host build of the integer fitter ``fg_fit.h`` (cffi)."""
    return build_fit_harness()
