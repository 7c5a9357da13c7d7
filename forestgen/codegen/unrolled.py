"""The fast Cortex-M4 walk: every tree compiled to nested if/else code (``export --walk unrolled|hybrid``).

The table walk of ``fg_runtime.h`` decodes a node word per visited node (~14 instructions,
~15-17 cycles on the M4). Here each internal node becomes ``if (x_f <= v)`` with the feature in a
register and the threshold as an immediate (``movw/cmp/b<cc>``: 3 instructions), each leaf
``s += v``. Routing (go left iff ``x[f] <= v``), the weighted accumulation in one int32 ``acc``
and the output rounding (``fg_output_round`` of fg_runtime.h) are those of the table walk, so the
result is bit-exact with ``FixedPointForest.predict_q``. Cost: flash, ~7-8 bytes per node instead
of 4. :func:`tree_functions` is the code generator shared by :func:`render_unrolled` (a standalone
``NAME_predict`` source) and ``codegen.export(..., walk="unrolled"|"hybrid")``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.errors import ExportError
from ..core.outputs import write_atomic
from ..fixed.nodeword import decode_nodes

#: Lines that open the unrolled code: the optimizer barrier and GCC-only pragmas, guarded so that
#: other compilers build the same file (without the barrier, which only affects code size).
PREAMBLE = (
    "/* Hide s from the optimizer between trees: without it GCC threads the known partial sums",
    "   through the following trees and duplicates their code (3x the flash, 30x the compile time). */",
    "#if defined(__GNUC__)",
    '#define FG_OPAQUE(v) __asm__("" : "+r"(v))',
    "#if !defined(__clang__)",
    "/* Jump threading / dominator opts duplicate subtrees: 2.3x the code for no speed. */",
    "#pragma GCC push_options",
    '#pragma GCC optimize("no-thread-jumps", "no-tree-dominator-opts")',
    "#endif",
    "#else",
    "#define FG_OPAQUE(v) ((void)0)",
    "#endif",
    "",
)
#: Lines that close the unrolled code (restore the optimizer options for what follows).
POSTAMBLE = ("#if defined(__GNUC__) && !defined(__clang__)", "#pragma GCC pop_options", "#endif", "")


def _tree_code(r: np.ndarray, f: np.ndarray, v: np.ndarray, root: int, indent: str) -> list[str]:
    lines: list[str] = []

    def emit(i: int, pad: str) -> None:  # depth <= 11 (the node word's offset limit): recursion is shallow
        if r[i] == 0:
            lines.append(f"{pad}s += {int(v[i])};")
            return
        lines.append(f"{pad}if (x{int(f[i])} <= {int(v[i])}) {{")
        emit(i + 1, pad + "    ")
        lines.append(f"{pad}}} else {{")
        emit(i + int(r[i]), pad + "    ")
        lines.append(f"{pad}}}")

    emit(root, indent)
    return lines


def tree_functions(forest: Any, name: str, segments: Sequence[int] | None = None,
                   trees_per_function: int = 50) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """C lines of ``static int32_t NAME_treesK(const int16_t *features)`` functions (each the unweighted
    leaf sum of up to ``trees_per_function`` trees) for the given segment indices (default: all),
    and per segment ``(weight, [function names])``."""
    if not isinstance(trees_per_function, int) or trees_per_function < 1:
        raise ExportError(f"trees_per_function must be an integer >= 1, got {trees_per_function!r}")
    n_feat = forest.n_features
    loads = " ".join(f"const int32_t x{j} = features[{j}];" for j in range(n_feat))
    unused = " ".join(f"(void)x{j};" for j in range(n_feat))
    lines: list[str] = []
    calls: list[tuple[int, list[str]]] = []
    k = 0
    for index in range(len(forest.segments)) if segments is None else segments:
        seg = forest.segments[index]
        r, f, v = decode_nodes(seg.nodes)
        funcs = []
        for lo in range(0, seg.n_trees, trees_per_function):
            fn = f"{name}_trees{k}"
            k += 1
            lines += [f"/* segment {index}, trees {lo}..{min(lo + trees_per_function, seg.n_trees) - 1} */",
                      f"static int32_t {fn}(const int16_t *features)", "{", f"    {loads}", "    int32_t s = 0;"]
            for t in range(lo, min(lo + trees_per_function, seg.n_trees)):
                lines += _tree_code(r, f, v, int(seg.roots[t]), "    ")
                lines.append("    FG_OPAQUE(s);")
            lines += [f"    {unused}", "    return s;", "}", ""]
            funcs.append(fn)
        calls.append((int(seg.weight), funcs))
    return lines, calls


def accumulate_lines(calls: Sequence[tuple[int, Sequence[str]]], indent: str = "    ") -> list[str]:
    """``acc += weight * (f1(features) + ...);`` per segment (the one int32 accumulator ``acc``)."""
    out = []
    for weight, funcs in calls:
        total = " + ".join(f"{fn}(features)" for fn in funcs)
        out.append(f"{indent}acc += {weight} * ({total});" if weight != 1 else f"{indent}acc += {total};")
    return out


def render_unrolled(forest: Any, name: str, trees_per_function: int = 50) -> str:
    """C source defining ``int32_t NAME_predict(const int16_t *features)`` as unrolled trees
    (includes ``NAME.h``; compile it instead of a table-walk ``NAME.c``)."""
    code, calls = tree_functions(forest, name, None, trees_per_function)
    out = [f"/* {name} predict, unrolled if/else trees (forestgen.codegen.unrolled); model hash {forest.model_hash} */",
           f'#include "{name}.h"', "", *PREAMBLE, *code, *POSTAMBLE,
           f"int32_t {name}_predict(const int16_t *features)", "{", "    int32_t acc = 0;",
           *accumulate_lines(calls), f"    return fg_output_round(acc, {forest.total_weight}u);", "}", ""]
    return "\n".join(out)


def write_unrolled(forest: Any, out_dir: Path | str, name: str, trees_per_function: int = 50) -> Path:
    """Write ``out_dir/NAME_unrolled.c`` (compile it instead of NAME.c, with NAME.h and fg_runtime.h)."""
    return write_atomic(Path(out_dir) / f"{name}_unrolled.c", render_unrolled(forest, name, trees_per_function))
