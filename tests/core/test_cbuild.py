"""The C build front end (forestgen.core.cbuild): one flag table, one cache key, one builder each for cffi
modules and sanitized programs."""

import re
import subprocess

import pytest

from forestgen.core import cbuild
from forestgen.core.cbuild import (
    CPU_FLAGS,
    SANITIZE_FLAGS,
    TARGET_OPT_FLAGS,
    WARNING_FLAGS,
    cache_key,
    cffi_module,
    compile_flags,
    sanitized_program,
)
from forestgen.core.paths import REPO_DIR, runtime_dir

PROBE = "int fg_probe(void) {\n#ifdef PROBE_DEV\n    return 1;\n#else\n    return 0;\n#endif\n}\n"


def test_cffi_builds_share_no_object_files_in_the_cache(monkeypatch, tmp_path):
    """Two builds of one source with other flags (the FG_ALLOW_UNSIGNED_DEV loader and the
    production one) must not share object files in the per-user cache: each build compiles in its
    own folder and only the finished module is renamed into the cache."""
    monkeypatch.setenv("FORESTGEN_CACHE", str(tmp_path))
    src = tmp_path / "probe.c"
    src.write_text(PROBE)
    cdef, source = "int fg_probe(void);\n", '#include "fg_runtime.h"\nint fg_probe(void);\n'
    prod = cffi_module("_fg_probe", cdef, source, [src], [runtime_dir()], kind="probe", what="probe")
    dev = cffi_module("_fg_probe", cdef, source, [src], [runtime_dir()], kind="probe", what="probe", defines=["PROBE_DEV"])
    assert (prod.lib.fg_probe(), dev.lib.fg_probe()) == (0, 1)
    left = sorted(p.name for p in (tmp_path / "probe").rglob("*") if p.is_file())
    assert all(n.endswith(".so") for n in left) and len(left) == 2, left


def test_one_cache_key_follows_sources_headers_and_flags(tmp_path):
    inc = tmp_path / "inc"
    inc.mkdir()
    (inc / "a.h").write_text("#define A 1\n")
    src = tmp_path / "x.c"
    src.write_text("int x;\n")
    key = cache_key("k", src, include_dirs=[inc])
    assert key == cache_key("k", src, include_dirs=[inc]) and len(key) == 16
    assert key != cache_key("k", "-DX", src, include_dirs=[inc])  # flags
    assert key != cache_key("k", ("x.c", "int x;\n"), include_dirs=[inc])  # a generated source is keyed by name too
    (inc / "a.h").write_text("#define A 2\n")
    assert key != cache_key("k", src, include_dirs=[inc])  # a header of an include folder
    (inc / "a.h").write_text("#define A 1\n")
    src.write_text("int y;\n")
    assert key != cache_key("k", src, include_dirs=[inc])  # a source's content


def test_the_third_party_rule_is_one_rule():
    own, mono = compile_flags("fg_ab.c", sanitize=True), compile_flags("/any/where/monocypher.c", sanitize=True)
    assert "-Wconversion" in own and "-Wconversion" not in mono and "-Wsign-conversion" not in mono
    assert "-Werror" in mono and all(f in mono for f in SANITIZE_FLAGS)
    assert compile_flags("monocypher.c") == list(WARNING_FLAGS)  # unsanitized: all of the project's warnings
    assert compile_flags("emlwrap.c", foreign=True) == ["-w"]


def test_the_example_makefile_uses_the_flag_table():
    text = (REPO_DIR / "examples" / "m4_firmware" / "Makefile").read_text()

    def var(name):
        m = re.search(rf"^{name}\s*=\s*(.*)$", text, re.M)
        assert m, f"no {name} = in the Makefile"
        return m.group(1).split()

    assert var("WARN") == list(WARNING_FLAGS)
    assert var("CPU") == list(CPU_FLAGS)
    assert [f for f in TARGET_OPT_FLAGS if f in var("CFLAGS")] == list(TARGET_OPT_FLAGS)


def test_sanitized_program_stops_at_an_out_of_bounds_read(monkeypatch, tmp_path):
    monkeypatch.setenv("FORESTGEN_CACHE", str(tmp_path))
    src = ("oob.c", "#include <stdio.h>\nint main(int argc, char **argv) {\n    (void)argv;\n    int a[4] = {0, 1, 2, 3};\n"
                    "    printf(\"%d\\n\", a[argc + 3]);\n    return 0;\n}\n")
    exe = sanitized_program("oob", [src], [], kind="probe", what="probe")
    proc = subprocess.run([str(exe)], capture_output=True, text=True)
    assert proc.returncode != 0 and ("AddressSanitizer" in proc.stderr or "runtime error" in proc.stderr)
    assert sanitized_program("oob", [src], [], kind="probe", what="probe") == exe  # cached


def test_warnings_are_errors_in_every_build(monkeypatch, tmp_path):
    monkeypatch.setenv("FORESTGEN_CACHE", str(tmp_path))
    bad = ("narrow.c", "int f(long x) { int y = x; return y; }\nint main(void) { return f(1); }\n")
    with pytest.raises(cbuild.ToolchainError, match="Wconversion"):
        sanitized_program("narrow", [bad], [], kind="probe", what="probe")
