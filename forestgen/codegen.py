"""C code generation: render ``templates/c`` for a :class:`FixedPointForest` and :func:`export` it.

``export(model, out_dir, name, walk=...)`` writes ``NAME.h``, ``NAME.c``, copies of ``fg_runtime.h`` and
``fg_segment.h`` and the manifest ``NAME.json``. Three walks, same ``NAME.h`` API and bit-exact results
(docs/target.md has the measured trade-off):

* ``table`` (default): node-word tables walked by ``fg_forest_predict`` (4 B/node, ~15 cycles/node on the M4);
* ``unrolled``: every tree as nested if/else code (~7.5 B/node, ~3.2 cycles/node);
* ``hybrid``: the base segment unrolled, the update segments as tables (one accumulator).

``NAME_segments`` (all segments as tables, needed by firmware that appends runtime update blobs) is
always defined by the table walk and, for the other walks, when ``NAME.c`` is compiled with
``-DUPPERNAME_WITH_SEGMENTS``. Tables are formatted with ``str.join`` (not per-node template loops), so an
800-tree forest renders in well under a second. Files are written to a temporary folder next to
``out_dir`` and moved into place only when everything rendered, so a failed export leaves nothing.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ExportError
from .paths import templates_dir
from .fixedpoint import SEGMENT_STRUCT_BYTES, FixedPointForest, quantize

WALKS = ("table", "unrolled", "hybrid")
RUNTIME_HEADER = "fg_runtime.h"
SEGMENT_HEADER = "fg_segment.h"  # runtime update-blob loader, for firmware that accepts updates
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if inline int "
    "long register restrict return short signed sizeof static struct switch typedef union unsigned void "
    "volatile while _Bool _Complex _Imaginary _Alignas _Alignof _Atomic _Generic _Noreturn _Static_assert "
    "_Thread_local bool true false NULL main".split()
)


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export` wrote, and the fixed-point model it wrote."""

    out_dir: Path
    name: str
    header: Path
    source: Path
    runtime: Path
    manifest: Path
    forest: FixedPointForest
    seconds: float
    walk: str = "table"

    @property
    def files(self) -> list[Path]:
        return [self.header, self.source, self.runtime, self.runtime.parent / SEGMENT_HEADER, self.manifest]


def validate_name(name: str) -> str:
    """Return ``name`` if it is a usable C identifier prefix, else raise ExportError."""
    if not isinstance(name, str) or not _IDENT.match(name) or len(name) > 40:
        raise ExportError(f"model name {name!r} is not a C identifier (letters, digits, _; at most 40 chars)")
    if name in C_KEYWORDS:
        raise ExportError(f"model name {name!r} is a C keyword or reserved name; choose another --name")
    if name.lower().startswith("fg_") or name.startswith("_"):
        raise ExportError(f"model name {name!r}: the prefixes 'fg_' and '_' are reserved (runtime, C library)")
    return name


def _comment_safe(text: str) -> str:
    """Printable ASCII for C comments (a few unit symbols transliterated, '*/' broken)."""
    for a, b in (("·", "."), ("°", "deg"), ("²", "^2"), ("µ", "u")):
        text = str(text).replace(a, b)
    return re.sub(r"[^\x20-\x7e]", "?", str(text)).replace("*/", "* /")


def c_words(values: np.ndarray, fmt: str = "0x{:08X}u", per_line: int = 8) -> str:
    """Comma-separated C literals, ``per_line`` per line (fast: one join over a list)."""
    items = [fmt.format(v) for v in np.asarray(values).tolist()]
    lines = (", ".join(items[i : i + per_line]) for i in range(0, len(items), per_line))
    return ",\n    ".join(lines)


def validate_walk(walk: str) -> str:
    """Return ``walk`` if it is one of :data:`WALKS`, else raise ExportError."""
    if walk not in WALKS:
        raise ExportError(f"unknown walk {walk!r}; choose one of {', '.join(WALKS)}")
    return walk


def resident_segments(fp: FixedPointForest, walk: str) -> list[int]:
    """Indices of the segments whose tables a walk compiles in by default (the rest are code)."""
    return {"table": list(range(len(fp.segments))), "unrolled": [], "hybrid": list(range(1, len(fp.segments)))}[
        validate_walk(walk)]


def walk_manifest(fp: FixedPointForest, walk: str) -> dict[str, Any]:
    """Manifest fields of a walk: ``walk``, resident table bytes, and that code bytes need a compile."""
    keep = resident_segments(fp, walk)
    segs = [fp.segments[k] for k in keep]
    table = sum(4 * s.n_nodes + 4 * s.n_trees + SEGMENT_STRUCT_BYTES for s in segs)
    return {
        "walk": walk,
        "resident_table_bytes": int(table),
        "code_bytes": None,
        "sizes_note": "table_bytes = all segments as tables (NAME_segments); resident_table_bytes = the tables "
                      f"the {walk} walk compiles in by default; code bytes are known only after compiling "
                      "(forestgen target DIR measures them)",
    }


_WALK_NOTES = {
    "table": "table (node-word tables walked by fg_forest_predict, 4 B/node); {name}_segments always defined.",
    "unrolled": "unrolled (every tree as if/else code, ~7.5 B/node, no tables); {name}_segments only with "
                "-D{upper}_WITH_SEGMENTS.",
    "hybrid": "hybrid (base segment as if/else code, update segments as tables); {name}_segments only with "
              "-D{upper}_WITH_SEGMENTS.",
}


def _context(fp: FixedPointForest, name: str, walk: str = "table") -> dict[str, Any]:
    manifest = fp.to_manifest()
    features = [dict(f, name=_comment_safe(f["name"]), unit=_comment_safe(f["unit"])) for f in manifest["features"]]
    keep = set(resident_segments(fp, walk))
    segments = [
        {"index": k, "label": _comment_safe(s.label), "n_trees": s.n_trees, "n_nodes": s.n_nodes, "weight": s.weight,
         "nodes": c_words(s.nodes), "roots": c_words(s.roots, "{}u", 16), "resident": k in keep}
        for k, s in enumerate(fp.segments)
    ]
    from .blob import BaseAbi

    upper = name.upper()
    return dict(
        manifest, name=name, version=manifest["forestgen_version"], abi_id=f"0x{BaseAbi.from_forest(fp).abi_id:08X}", guard=f"{upper}_H",
        prefixes=[name] if name == upper else [name, upper], features=features, segments=segments,
        target_name=_comment_safe(fp.target_name), target_unit=_comment_safe(fp.target_unit),
        input_formats=", ".join(f"{f['name']} {f['q_format']}" for f in features),
        walk=walk, upper=upper, walk_note=_WALK_NOTES[walk].format(name=name, upper=upper),
    )


def _unrolled_context(fp: FixedPointForest, name: str, walk: str, trees_per_function: int) -> dict[str, str]:
    from .target.unrolled import POSTAMBLE, PREAMBLE, accumulate_lines, tree_functions

    coded = [k for k in range(len(fp.segments)) if k not in set(resident_segments(fp, walk))]
    code, calls = tree_functions(fp, name, coded, trees_per_function)
    return {"unrolled_code": "\n".join([*PREAMBLE, *code, *POSTAMBLE]), "accumulate": "\n".join(accumulate_lines(calls))}


def render(fp: FixedPointForest, name: str, walk: str = "table", trees_per_function: int = 50) -> dict[str, str]:
    """File name -> text of the exported C model (header, source, runtime copies) for ``walk``."""
    import jinja2

    validate_name(name)
    validate_walk(walk)
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(templates_dir())), undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True, autoescape=False,
    )
    ctx = _context(fp, name, walk)
    if walk == "table":
        source = env.get_template("model.c.j2").render(ctx)
    else:
        ctx["table_segments"] = [s for s in ctx["segments"] if s["resident"]]
        source = env.get_template("model_unrolled.c.j2").render(ctx, **_unrolled_context(fp, name, walk,
                                                                                          trees_per_function))
    return {
        f"{name}.h": env.get_template("model.h.j2").render(ctx),
        f"{name}.c": source,
        RUNTIME_HEADER: (templates_dir() / RUNTIME_HEADER).read_text(),
        SEGMENT_HEADER: (templates_dir() / SEGMENT_HEADER).read_text(),
    }


def _prepare_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ExportError(f"--out {out_dir} exists and is not a directory; give a folder path")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"cannot create output folder {out_dir}: {exc.strerror}") from exc


def write_files(files: dict[str, str], out_dir: Path) -> list[Path]:
    """Write all files into a temp folder inside ``out_dir``, then move each into place."""
    _prepare_out_dir(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=".forestgen-export-", dir=out_dir))
    try:
        for fname, text in files.items():
            (tmp / fname).write_text(text, encoding="utf-8")
        paths = []
        for fname in files:
            os.replace(tmp / fname, out_dir / fname)
            paths.append(out_dir / fname)
        return paths
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def export_forest(fp: FixedPointForest, out_dir: str | os.PathLike, name: str = "model", walk: str = "table",
                  trees_per_function: int = 50) -> ExportResult:
    """Export an already quantized forest with the given walk (see the module doc)."""
    start = time.perf_counter()
    out = Path(out_dir)
    files = render(fp, name, walk, trees_per_function)
    manifest = dict(fp.to_manifest(), name=name, **walk_manifest(fp, walk))
    files[f"{name}.json"] = json.dumps(manifest, indent=2, ensure_ascii=False) + "\n"
    write_files(files, out)
    return ExportResult(out, name, out / f"{name}.h", out / f"{name}.c", out / RUNTIME_HEADER, out / f"{name}.json",
                        fp, time.perf_counter() - start, walk)


def export(model: Any, out_dir: str | os.PathLike, name: str = "model", walk: str = "table",
           **quantize_kwargs: Any) -> ExportResult:
    """Quantize ``model`` (our HybridForestRegressor, a fitted sklearn forest/tree, a list of them, or a
    FixedPointForest) and write the C model to ``out_dir`` with ``walk`` ("table", "unrolled" or
    "hybrid"). ``quantize_kwargs`` go to :func:`quantize` (``X_train`` or ``input_frac_bits`` are
    needed when the model carries no training range)."""
    validate_name(name)
    validate_walk(walk)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} exists and is not a directory; give a folder path")
    start = time.perf_counter()
    fp = model if isinstance(model, FixedPointForest) else quantize(model, **quantize_kwargs)
    result = export_forest(fp, out, name, walk)
    return ExportResult(**{**result.__dict__, "seconds": time.perf_counter() - start})


def read_manifest(export_dir: str | os.PathLike, name: str | None = None) -> dict[str, Any]:
    """The manifest of an export folder (the only ``*.json`` there, or ``NAME.json``)."""
    d = Path(export_dir)
    if name is None:
        found = sorted(p for p in d.glob("*.json") if (d / (p.stem + ".c")).exists())
        if len(found) != 1:
            raise ExportError(f"{d}: expected one exported model (NAME.json + NAME.c), found {len(found)}; pass --name")
        name = found[0].stem
    path = d / f"{name}.json"
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ExportError(f"cannot read manifest {path}: {exc}") from exc
    return dict(manifest, name=name, walk=manifest.get("walk", "table"))  # exports before walks were table walks


_TABLE = re.compile(r"static const uint32_t (\w+)_seg(\d+)_(nodes|roots)\[(\d+)\] = \{([^}]*)\};")


def load_export(export_dir: str | os.PathLike, name: str | None = None) -> FixedPointForest:
    """Rebuild the FixedPointForest from an export folder's C tables; the hash must match the manifest."""
    manifest = read_manifest(export_dir, name)
    name = manifest["name"]
    text = (Path(export_dir) / f"{name}.c").read_text(encoding="utf-8")
    tables: dict[tuple[int, str], np.ndarray] = {}
    for m in _TABLE.finditer(text):
        body = m.group(5).replace("u", "").split(",")
        tables[(int(m.group(2)), m.group(3))] = np.array([int(v, 0) for v in body if v.strip()], dtype=np.uint32)
    segs = manifest["segments"]
    try:
        words = [(tables[(k, "nodes")], tables[(k, "roots")], s["weight"], s["label"]) for k, s in enumerate(segs)]
    except KeyError as exc:
        raise ExportError(f"{name}.c does not hold the tables its manifest lists ({exc}); re-export") from exc
    feats = manifest["features"]
    fp = FixedPointForest.from_words(
        words, [f["frac_bits"] for f in feats], manifest["leaf_frac_bits"],
        feature_names=[f["name"] for f in feats], feature_units=[f["unit"] for f in feats],
        target_name=manifest["target"]["name"], target_unit=manifest["target"]["unit"],
    )
    if fp.model_hash != manifest["model_hash"]:
        raise ExportError(f"{export_dir}: tables in {name}.c do not match the manifest hash; re-export")
    return fp
