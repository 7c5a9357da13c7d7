"""The C build front end: the one table of compiler flags, the one cache key, and the host builders.

Flags (every host and target build of forestgen's C uses these, and the example Makefile the same
ones, checked by a test):

* :data:`WARNING_FLAGS` — the project's warnings as errors, for generated and hand-written C alike;
* :data:`CPU_FLAGS`, :data:`TARGET_OPT_FLAGS` — Cortex-M4F code generation and size optimisation;
* :data:`SANITIZE_FLAGS` — AddressSanitizer + UndefinedBehaviorSanitizer, aborting at the first finding;
* the third-party rule (:func:`compile_flags`): vendored C (:data:`THIRD_PARTY_SOURCES`, Monocypher)
  gets the project's warnings too, except the conversion warnings in sanitized builds, where UBSan's
  instrumentation makes gcc 12 flag Monocypher's ``(u8)x << 7``; ``-Werror`` stays on. A peer's C that
  is only measured (emlearn, ``foreign``) is compiled without warnings: its code, its warnings.

Builds are cached under :func:`forestgen.core.paths.cache_dir` by :func:`cache_key` (the builder,
the flags, the compiler, every source and every header of every include folder). Each build compiles
in a private temporary folder beside its target and the finished file is renamed into place in one
step, so builds of the same sources with other flags, or other processes sharing the cache, never mix
object files, and nobody loads a half-written module.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterable, Sequence, Union

from .errors import ToolchainError
from .paths import cache_dir

#: The project's C warning flags (docs/architecture.md).
WARNING_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Wconversion", "-Wsign-conversion", "-Wshadow", "-Werror")
#: The warnings the third-party rule drops from sanitized builds of vendored C.
CONVERSION_WARNINGS = ("-Wconversion", "-Wsign-conversion")
#: Vendored C files (by name: Monocypher may come from the package, the user cache or an export).
THIRD_PARTY_SOURCES = frozenset({"monocypher.c"})
#: AddressSanitizer + UndefinedBehaviorSanitizer, aborting on the first finding.
SANITIZE_FLAGS = ("-O1", "-g", "-fno-omit-frame-pointer", "-fsanitize=address,undefined", "-fno-sanitize-recover=all")
#: Optimisation of the cffi host modules.
CFFI_FLAGS = ("-O2",)
#: Cortex-M4F code generation flags of every forestgen image.
CPU_FLAGS = ("-mthumb", "-mcpu=cortex-m4", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16")
#: Optimisation of the Cortex-M4 images (-Os beat -O2 for the walks; sections for --gc-sections).
TARGET_OPT_FLAGS = ("-Os", "-ffunction-sections", "-fdata-sections")
#: The host C compiler (``$CC``, default gcc).
HOST_CC = os.environ.get("CC", "gcc")

#: A source: a file, or ``(file name, text)`` of a generated one (written into the build folder).
Source = Union[Path, str, tuple]


def compile_flags(source: Path | str | None = None, sanitize: bool = False, foreign: bool = False) -> list[str]:
    """The warning and sanitizer flags of one source file (the third-party rule applied; ``foreign``:
    a peer's code, no warnings)."""
    flags = ["-w"] if foreign else list(WARNING_FLAGS)
    if sanitize:
        if source is not None and Path(source).name in THIRD_PARTY_SOURCES:
            flags = [f for f in flags if f not in CONVERSION_WARNINGS]
        flags += SANITIZE_FLAGS
    return flags


def _digest_parts(h: Any, parts: Iterable[Any]) -> None:
    for part in parts:
        if isinstance(part, tuple):  # a generated source
            _digest_parts(h, part)
        elif isinstance(part, Path):
            try:
                h.update(part.read_bytes())
            except OSError as exc:
                raise ToolchainError(f"cannot read {part} ({exc.strerror})") from exc
        else:
            h.update(str(part).encode())
        h.update(b"\0")


def cache_key(*parts: Any, include_dirs: Sequence[Path | str] = ()) -> str:
    """The one cache key: SHA-256 of ``parts`` (strings as text, paths by content, generated sources
    by name and text), the host compiler, and every ``*.h`` of every include folder, 16 hex digits."""
    h = hashlib.sha256()
    _digest_parts(h, [HOST_CC, *parts])
    for d in include_dirs:
        _digest_parts(h, sorted(Path(d).glob("*.h")))
    return h.hexdigest()[:16]


def _need_compiler() -> None:
    if shutil.which(HOST_CC) is None:
        raise ToolchainError(f"host compiler {HOST_CC!r} not found; install gcc")


def _materialise(sources: Sequence[Source], folder: Path) -> list[Path]:
    out = []
    for s in sources:
        if isinstance(s, tuple):
            path = folder / s[0]
            path.write_text(s[1])
            out.append(path)
        else:
            out.append(Path(s))
    return out


def _run(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise ToolchainError(f"{what} failed: {' '.join(cmd)}\n{proc.stderr[:2000]}")


def load_module(path: Path, module_name: str) -> Any:
    """Import the compiled module at ``path`` (registered in ``sys.modules`` as ``module_name``)."""
    spec = importlib.util.spec_from_file_location(module_name, path)
    if spec is None or spec.loader is None:
        raise ToolchainError(f"cannot load the compiled module {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return module


def _sources(sources: Sequence[Source]) -> list[Path | tuple]:
    return [s if isinstance(s, tuple) else Path(s) for s in sources]


def cffi_module(name: str, cdef: str, source: str, sources: Sequence[Source], include_dirs: Sequence[Path | str],
                *, kind: str, what: str, defines: Sequence[str] = (), sanitize: bool = False,
                foreign: bool = False) -> Any:
    """Build (once per :func:`cache_key`, under ``cache_dir(kind)``) and import a cffi module: ``source``
    (the wrapper) and ``sources`` compiled with the project's flags (``defines``: ``-D`` values; with
    ``sanitize``, ASan/UBSan-instrumented, to be run with the sanitizer runtime preloaded). Vendored
    sources are compiled apart with their own flags (the third-party rule) and linked in; ``foreign``:
    a peer's C, compiled without warnings."""
    import cffi

    _need_compiler()
    sources = _sources(sources)
    opt = [] if sanitize else list(CFFI_FLAGS)
    dflags = [f"-D{d}" for d in defines]
    key = cache_key("cffi", name, cdef, source, *opt, *dflags, sanitize, foreign, *sources, include_dirs=include_dirs)
    module_name = f"{name}_{key}"
    folder = cache_dir(kind)
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{module_name}.so"
    if not target.exists():
        with tempfile.TemporaryDirectory(prefix="forestgen-build-", dir=folder) as tmp:
            files = _materialise(sources, Path(tmp))
            own = [f for f in files if f.name not in THIRD_PARTY_SOURCES]
            objects = []
            for f in files:
                if f.name in THIRD_PARTY_SOURCES and sanitize:
                    obj = Path(tmp) / f"{f.stem}_3p.o"
                    _run([HOST_CC, *compile_flags(f, sanitize), *opt, *dflags, "-fPIC",
                          *(f"-I{d}" for d in include_dirs), "-c", str(f), "-o", str(obj)], f"building {what}")
                    objects.append(str(obj))
                elif f.name in THIRD_PARTY_SOURCES:
                    own.append(f)
            ffi = cffi.FFI()
            ffi.cdef(cdef)
            ffi.set_source(module_name, source, sources=[str(f) for f in own],
                           include_dirs=[str(d) for d in include_dirs], extra_objects=objects,
                           extra_compile_args=[*compile_flags(sanitize=sanitize, foreign=foreign), *opt, *dflags],
                           extra_link_args=list(SANITIZE_FLAGS) if sanitize else [])
            try:
                built = Path(ffi.compile(tmpdir=tmp, verbose=False))
            except Exception as exc:  # noqa: BLE001 - distutils raises many types
                raise ToolchainError(f"building {what} failed: {exc}") from exc
            os.replace(built, target)
    return load_module(target, module_name)


def sanitized_program(name: str, sources: Sequence[Source], include_dirs: Sequence[Path | str], *, kind: str,
                      what: str, defines: Sequence[str] = ()) -> Path:
    """Build (once per :func:`cache_key`, under ``cache_dir(kind)``) a host program with ASan/UBSan and the
    project's warnings as errors, each source with its own flags (the third-party rule); its path."""
    _need_compiler()
    sources = _sources(sources)
    dflags = [f"-D{d}" for d in defines]
    key = cache_key("sanitized", name, *dflags, *sources, include_dirs=include_dirs)
    folder = cache_dir(kind)
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / f"{name}_{key}"
    if not target.exists():
        with tempfile.TemporaryDirectory(prefix="forestgen-asan-", dir=folder) as tmp:
            objects = []
            for f in _materialise(sources, Path(tmp)):
                obj = Path(tmp) / f"{f.stem}.o"
                _run([HOST_CC, *compile_flags(f, sanitize=True), *dflags, *(f"-I{d}" for d in include_dirs), "-c",
                      str(f), "-o", str(obj)], f"sanitizer build of {what}")
                objects.append(str(obj))
            out = Path(tmp) / name
            _run([HOST_CC, *SANITIZE_FLAGS, *objects, "-o", str(out)], f"sanitizer link of {what}")
            os.replace(out, target)
    return target


__all__ = ["WARNING_FLAGS", "CONVERSION_WARNINGS", "THIRD_PARTY_SOURCES", "SANITIZE_FLAGS", "CFFI_FLAGS", "CPU_FLAGS",
           "TARGET_OPT_FLAGS", "HOST_CC", "compile_flags", "cache_key", "cffi_module", "sanitized_program",
           "load_module"]
