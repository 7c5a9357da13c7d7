"""Host builds of cffi modules: compile in a private folder, rename into place, import.

Every cffi module forestgen builds (the export harness, the fitter, the A/B loader and the
personalisation task) goes through :func:`compile_module`: each build compiles in its own
temporary folder next to its target and the finished module is renamed into place in one step,
so builds of the same sources with other flags (the ``FG_ALLOW_UNSIGNED_DEV`` loader, sanitized
builds) or other processes sharing the cache never mix object files, and nobody imports a
half-written module.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from .errors import ToolchainError

#: The project's C warning flags (docs/architecture.md): every host and target build of generated or
#: hand-written C uses them.
WARNING_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Wconversion", "-Wsign-conversion", "-Wshadow", "-Werror")
#: AddressSanitizer + UndefinedBehaviorSanitizer, aborting on the first finding.
SANITIZE_FLAGS = ("-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=address,undefined", "-fno-sanitize-recover=all")
#: Optimisation of the cffi host modules.
CFFI_FLAGS = ("-O2",)
#: The host C compiler (``$CC``, default gcc).
HOST_CC = os.environ.get("CC", "gcc")


def compile_module(ffi: Any, target: Path, what: str) -> None:
    """``ffi.compile`` (sources set) in a private folder beside ``target``, then an atomic rename to
    ``target``; ToolchainError naming ``what`` if the compiler fails."""
    with tempfile.TemporaryDirectory(prefix="forestgen-build-", dir=target.parent) as tmp:
        try:
            built = Path(ffi.compile(tmpdir=tmp, verbose=False))
        except Exception as exc:  # noqa: BLE001 - distutils raises many types
            raise ToolchainError(f"{what} failed: {exc}") from exc
        os.replace(built, target)


def load_module(path: Path, module_name: str) -> Any:
    """Import the compiled module at ``path`` (registered in ``sys.modules`` as ``module_name``)."""
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise ToolchainError(f"cannot load the compiled module {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return module
