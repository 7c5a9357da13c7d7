"""The package's layering, read from every import (module level and inside functions): no import
cycles, no import from a higher layer, no private name imported across packages, no library module
calling the command line; and docs/architecture.md names every module."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import r2_score as sk_r2

import forestgen
from forestgen.core.metrics import r2_score

PKG = Path(forestgen.__file__).resolve().parent
DOCS = PKG.parent / "docs" / "architecture.md"
# lowest first: a module may import from its own layer and the layers before it
LAYERS = ("core", "data", "forest", "fixed", "update", "device", "codegen", "target", "firmware", "study",
          "commands")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in PKG.rglob("*.py") if "_vendor" not in p.parts}


def _imports(name: str, path: Path, modules: set[str]) -> list[tuple[str, str]]:
    """(imported module, imported name or '') for every internal import of one module."""
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(a.name, "") for a in node.names if a.name.split(".")[0] == "forestgen"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "forestgen":
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.append((sub, "") if sub in modules else (target, a.name))
    return out


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if len(parts) < 2:
        return None  # forestgen itself (the lazy public API)
    if parts[1] == "cli":
        return LAYERS.index("commands")
    return LAYERS.index(parts[1]) if parts[1] in LAYERS else None


def _graph() -> dict[str, list[tuple[str, str]]]:
    mods = _modules()
    return {m: _imports(m, p, set(mods)) for m, p in mods.items()}


def test_every_module_sits_in_a_layer():
    stray = sorted(m for m in _modules() if m != "forestgen" and _layer(m) is None)
    assert not stray, f"modules outside the layer packages {LAYERS}: {stray}"


def test_no_import_from_a_higher_layer():
    up = [f"{m} -> {t}" for m, edges in _graph().items() for t, _ in edges
          if _layer(m) is not None and _layer(t) is not None and _layer(t) > _layer(m)]
    assert not up, "imports running up the layers:\n" + "\n".join(sorted(set(up)))


def test_no_library_module_imports_the_command_line():
    bad = [f"{m} -> {t}" for m, edges in _graph().items() for t, _ in edges
           if _layer(m) is not None and _layer(m) < LAYERS.index("commands") and _layer(t) == LAYERS.index("commands")]
    assert not bad, bad


def test_library_modules_import_at_the_top():
    """Only the command modules import inside functions (a sub-command loads its library when it runs, so
    ``forestgen --help`` starts fast); a library module's internal imports sit at its top."""
    inner = []
    for m, path in _modules().items():
        if _layer(m) in (None, LAYERS.index("commands")):
            continue
        for fn in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                inner += [f"{m}.{fn.name}:{n.lineno}" for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))
                          and (isinstance(n, ast.ImportFrom) and (n.level or (n.module or "").startswith("forestgen"))
                               or isinstance(n, ast.Import) and any(a.name.startswith("forestgen") for a in n.names))]
    assert not inner, "internal imports inside library functions (hoist them):\n" + "\n".join(sorted(set(inner)))


def test_no_import_cycles():
    graph = {m: {t for t, _ in edges if t != m} for m, edges in _graph().items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_no_private_name_imported_across_packages():
    def package(m: str) -> str:
        return m.rsplit(".", 1)[0]

    bad = [f"{m} imports {t}.{n}" for m, edges in _graph().items() for t, n in edges
           if n.startswith("_") and not n.startswith("__") and package(t if t in _modules() else t) != package(m)]
    bad += [f"{m} imports {t}" for m, edges in _graph().items() for t, _ in edges
            if t.rsplit(".", 1)[-1].startswith("_") and not t.endswith("__init__") and package(t) != package(m)]
    assert not bad, "\n".join(sorted(set(bad)))


def test_the_architecture_map_names_every_module():
    text = DOCS.read_text(encoding="utf-8")
    named = set(re.findall(r"`([a-z0-9_]+(?:/[a-z0-9_]+)*\.py)`", text))
    missing = sorted(str(p.relative_to(PKG)) for p in PKG.rglob("*.py")
                     if "_vendor" not in p.parts and p.name != "__init__.py" and str(p.relative_to(PKG)) not in named)
    assert not missing, f"docs/architecture.md does not name: {missing}"


def test_one_r2_equal_to_scikit_learn_including_a_constant_target():
    rng = np.random.default_rng(0)
    y, p = rng.normal(size=50), rng.normal(size=50)
    assert r2_score(y, p) == pytest.approx(sk_r2(y, p), rel=1e-12)
    assert r2_score(y, y) == 1.0
    const = np.full(10, 0.25)
    assert r2_score(const, const) == sk_r2(const, const) == 1.0
    assert r2_score(const, const + 0.1) == sk_r2(const, const + 0.1) == 0.0  # finite, documented
    assert r2_score(np.full(10, 0.3), np.full(10, 0.4)) == 0.0  # exact test (scikit-learn: -3e30 from rounding)
    assert np.isnan(r2_score([], []))
    with pytest.raises(ValueError, match="3 targets but 2 predictions"):
        r2_score([1, 2, 3], [1, 2])


def test_r2_and_warning_flags_are_defined_once():
    sources = {p: p.read_text(encoding="utf-8") for p in PKG.rglob("*.py") if "_vendor" not in p.parts}
    r2_defs = [str(p.relative_to(PKG)) for p, s in sources.items()
               if "(y - y.mean()) ** 2" in s or "def _r2" in s or "ss_tot" in s or "sklearn.metrics import r2" in s]
    assert r2_defs == ["core/metrics.py"]
    flag_defs = [str(p.relative_to(PKG)) for p, s in sources.items() if '"-Wconversion"' in s]
    assert flag_defs == ["core/cbuild.py"]
