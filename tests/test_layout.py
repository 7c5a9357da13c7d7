"""Module layout rules: commands stay thin (no library module imports from ``forestgen.commands``)
and the shared pieces exist once (R², C warning flags)."""

import ast
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import r2_score as sk_r2

import forestgen
from forestgen.core.metrics import r2_score

PKG = Path(forestgen.__file__).parent


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            out.add("." * node.level + (node.module or ""))
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_no_library_module_imports_from_commands():
    offenders = {}
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG)
        if rel.parts[0] == "commands" or rel.name == "cli.py":
            continue
        bad = [m for m in _imports(path) if "commands" in m.split(".")]
        if bad:
            offenders[str(rel)] = bad
    assert not offenders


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
    sources = {p: p.read_text(encoding="utf-8") for p in PKG.rglob("*.py")}
    r2_defs = [str(p.relative_to(PKG)) for p, s in sources.items()
               if "(y - y.mean()) ** 2" in s or "def _r2" in s or "ss_tot" in s or "sklearn.metrics import r2" in s]
    assert r2_defs == ["core/metrics.py"]
    flag_defs = [str(p.relative_to(PKG)) for p, s in sources.items() if '"-Wconversion"' in s]
    assert flag_defs == ["target/toolchain.py"]
