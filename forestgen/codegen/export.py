"""C code generation: render ``templates/c`` for a :class:`FixedPointForest` and :func:`export` it.

``export(model, out_dir, name, walk=...)`` writes ``NAME.h``, ``NAME.c``, copies of ``fg_runtime.h`` and
the update-blob loader (``fg_segment.h``, ``fg_sha512.h``, Monocypher 4.0.3's ``monocypher.c/.h`` and its
licence), ``NAME_trust.h``/``.c`` (the trusted Ed25519 key, if any, and the base identity), ``NAME.cmake`` (the
CMake targets ``NAME::model`` and ``NAME::loader``) and the manifest ``NAME.json``. Three walks, same ``NAME.h`` API
and bit-exact results
(docs/target.md has the measured trade-off):

* ``table`` (default): node-word tables (pair layout, forestgen.fixed.pair) walked by ``fg_forest_predict`` (4 B/node,
  ~9-10 cycles per comparison on the M4);
* ``unrolled``: every tree as nested if/else code (~7.5 B/node, ~3.2 cycles/node);
* ``hybrid``: the base segment unrolled, the update segments as tables (one accumulator).

``NAME_segments`` (all segments as tables, needed by firmware that appends runtime update blobs) is
always defined by the table walk and, for the other walks, when ``NAME.c`` is compiled with
``-DUPPERNAME_WITH_SEGMENTS``. Tables are formatted with ``str.join`` (not per-node template loops), so an
800-tree forest renders in well under a second.

An export is one **set** of files (``export_files`` + ``extra_files``, e.g. update blobs in
``NAME_blobs/``), listed in the manifest's ``files`` and written by :func:`forestgen.core.outputs.write_set`:
the folder holds the old complete set or the new one, never a mix; files of the previous set of
``NAME`` that the new one lacks are removed; concurrent exports into one folder wait for each other.
``NAME.c`` refuses to compile (``#error``) against a ``NAME.h`` of another export (``UPPER_EXPORT_ID``).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..core.errors import ExportError, ModelFormatError
from ..core.outputs import read_bounded, set_lock, write_set
from ..core.paths import monocypher_dir, runtime_dir, templates_dir
from ..core.version import __version__
from ..data.features import TARGET_CONVENTION, feature_convention
from ..device.envelope import envelope_manifest
from ..fixed.fixedpoint import SEGMENT_STRUCT_BYTES, FixedPointForest, quantize
from ..fixed.heap import heap_check, heap_decode
from ..fixed.nodeword import HEAP, PAIR, PREORDER, SegmentTables
from ..fixed.pair import pair_decode
from ..forest.modelio import load_model
from ..update.blob import FORMAT_VERSION, MAX_RELEASE, BaseAbi, base_identity, blob_files, release_counter
from ..update.signing import check_public_key, key_id
from .unrolled import POSTAMBLE, PREAMBLE, accumulate_lines, tree_functions

WALKS = ("table", "unrolled", "hybrid")
RUNTIME_HEADER = "fg_runtime.h"
SEGMENT_HEADER = "fg_segment.h"  # runtime update-blob loader, for firmware that accepts updates
LOADER_FILES = ("fg_sha512.h",)  # used by fg_segment.h, copied from templates/c
RESERVED_SUFFIXES = ("_trust", "_blobs")  # NAME_trust.h, NAME_blobs/: no model may be called m_trust or m_blobs
MONOCYPHER_FILES = {"monocypher.c": "monocypher.c", "monocypher.h": "monocypher.h",
                    "LICENSE.txt": "monocypher_LICENSE.txt"}  # vendored file -> exported name
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if inline int "
    "long register restrict return short signed sizeof static struct switch typedef union unsigned void "
    "volatile while _Bool _Complex _Imaginary _Alignas _Alignof _Atomic _Generic _Noreturn _Static_assert "
    "_Thread_local bool true false NULL main".split()
)
# NAME.h must not shadow a header of the C (C99/C11) or POSIX library for code that includes the folder
C_HEADERS = frozenset(
    "assert complex ctype errno fenv float inttypes iso646 limits locale math setjmp signal stdalign stdarg "
    "stdatomic stdbool stddef stdint stdio stdlib stdnoreturn string tgmath threads time uchar wchar wctype "
    "unistd fcntl strings alloca malloc memory endian".split()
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
    extra: tuple[Path, ...] = ()  # the set's other files (update blobs, ...)

    @property
    def files(self) -> list[Path]:
        loader = [SEGMENT_HEADER, *LOADER_FILES, f"{self.name}_trust.h", f"{self.name}_trust.c", f"{self.name}.cmake",
                  *MONOCYPHER_FILES.values()]
        return [self.header, self.source, self.runtime, *(self.runtime.parent / f for f in loader), self.manifest,
                *self.extra]


def validate_name(name: str) -> str:
    """Return ``name`` if it is a usable C identifier prefix, else raise ExportError."""
    if not isinstance(name, str) or not _IDENT.match(name) or len(name) > 40:
        raise ExportError(f"model name {name!r} is not a C identifier (letters, digits, _; at most 40 chars)")
    if name in C_KEYWORDS:
        raise ExportError(f"model name {name!r} is a C keyword or reserved name; choose another --name")
    if name.lower() in C_HEADERS:
        raise ExportError(f"model name {name!r}: {name}.h would shadow the C library header <{name.lower()}.h>; "
                          "choose another --name")
    if name.lower().startswith("fg_") or name.startswith("_"):
        raise ExportError(f"model name {name!r}: the prefixes 'fg_' and '_' are reserved (runtime, C library)")
    shipped = {Path(f).stem.lower() for f in (RUNTIME_HEADER, SEGMENT_HEADER, *LOADER_FILES, *MONOCYPHER_FILES.values())}
    if name.lower() in shipped or name.lower().startswith("monocypher"):
        raise ExportError(f"model name {name!r} is the stem of a file the export ships ({', '.join(sorted(shipped))}); "
                          "choose another --name")
    if any(name.lower().endswith(suffix) for suffix in RESERVED_SUFFIXES):
        raise ExportError(f"model name {name!r} ends in {', '.join(RESERVED_SUFFIXES)}: another model's generated files "
                          "have that form (m_trust.h, m_blobs/); choose another --name")
    return name


def _comment_safe(text: str) -> str:
    """Printable ASCII for C comments (a few unit symbols transliterated, '*/' broken)."""
    for a, b in (("·", "."), ("°", "deg"), ("²", "^2"), ("µ", "u")):
        text = str(text).replace(a, b)
    return re.sub(r"[^\x20-\x7e]", "?", str(text)).replace("*/", "* /")


def _c_string(text: str) -> str:
    """A C string literal's body: the comment-safe ASCII text with backslash and quote escaped."""
    return _comment_safe(text).replace("\\", "\\\\").replace('"', '\\"')


def _c_int(value: int) -> str:
    """An int literal usable in any expression (INT16_MIN as ``(-32767 - 1)`` keeps it an int)."""
    return "(-32767 - 1)" if value == -32768 else (f"({value})" if value < 0 else str(value))


def feature_descriptors(fp: FixedPointForest) -> list[dict[str, Any]]:
    """Per input, the manifest entry (index, name, unit, frac_bits, q_format) plus ``ident`` (its
    macro name part) and the training range, physical (``train_min``/``train_max``) and in int16
    (``train_min_q``/``train_max_q``, quantize_inputs' rounding); the range is None when the model
    carries none."""
    feats = [dict(f) for f in fp.to_manifest()["features"]]
    idents = [re.sub(r"[^A-Za-z0-9]", "_", f["name"]).upper() for f in feats]
    lo = hi = None
    ir = fp.ir
    if ir is not None and ir.feature_min is not None and ir.feature_max is not None:
        lo, hi = np.asarray(ir.feature_min, dtype=np.float64), np.asarray(ir.feature_max, dtype=np.float64)
        qlo, qhi = fp.quantize_inputs(lo)[0], fp.quantize_inputs(hi)[0]
    for k, f in enumerate(feats):
        unique = idents.count(idents[k]) == 1 and not idents[k][:1].isdigit() and idents[k]
        f["ident"] = idents[k] if unique else f"{idents[k]}_{k}".lstrip("_") or f"X{k}"
        f["train_min"] = None if lo is None else float(lo[k])
        f["train_max"] = None if hi is None else float(hi[k])
        f["train_min_q"] = None if lo is None else int(qlo[k])
        f["train_max_q"] = None if hi is None else int(qhi[k])
    return feats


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


PLACES = ("flash", "ram")
DEFAULT_RAM_TABLE_KIB = 112  # STM32F4: 128 KiB SRAM + 64 KiB CCM; leaves room for stack and application


def _segment_table_bytes(fp: FixedPointForest, k: int) -> int:
    return fp.tables[k].table_bytes


def ram_segments(fp: FixedPointForest, walk: str, place: str = "flash") -> list[int]:
    """Segments whose tables ``place`` puts in RAM (copied from flash at boot, read with no wait states):
    ``flash`` none; ``ram`` or ``ram:KIB`` the resident segments in order (base first) while their
    tables fit KIB (default 112 KiB). ExportError on another spec."""
    mode, _, kib = str(place).partition(":")
    if mode not in PLACES or (mode == "flash" and kib) or (kib and not kib.isdigit()):
        raise ExportError(f"unknown placement {place!r}; use flash, ram or ram:KIB (RAM for tables, KiB)")
    if mode == "flash":
        return []
    budget, used, out = 1024 * (int(kib) if kib else DEFAULT_RAM_TABLE_KIB), 0, []
    for k in resident_segments(fp, walk):
        size = _segment_table_bytes(fp, k)
        if used + size > budget:
            break
        used += size
        out.append(k)
    return out


def walk_manifest(fp: FixedPointForest, walk: str, place: str = "flash") -> dict[str, Any]:
    """Manifest fields of a walk: ``walk``, placement, resident table bytes, and that code bytes need a compile."""
    keep = resident_segments(fp, walk)
    table = sum(_segment_table_bytes(fp, k) + SEGMENT_STRUCT_BYTES for k in keep)
    ram = ram_segments(fp, walk, place)
    return {
        "walk": walk,
        "place": str(place),
        "ram_segments": ram,
        "ram_table_bytes": int(sum(_segment_table_bytes(fp, k) for k in ram)),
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


def _context(fp: FixedPointForest, name: str, walk: str = "table", place: str = "flash") -> dict[str, Any]:
    manifest = fp.to_manifest()
    features = [dict(f, name=_comment_safe(f["name"]), unit=_comment_safe(f["unit"]), c_name=_c_string(f["name"]),
                     convention=_comment_safe(feature_convention(f["name"])),
                     c_unit=_c_string(f["unit"]),
                     c_train=None if f["train_min"] is None else
                     {"min_q": _c_int(f["train_min_q"]), "max_q": _c_int(f["train_max_q"]),
                      "min": repr(f["train_min"]), "max": repr(f["train_max"])})
                for f in feature_descriptors(fp)]
    keep = set(resident_segments(fp, walk))
    in_ram = set(ram_segments(fp, walk, place))
    segments = [
        {"index": k, "label": _comment_safe(s.label), "n_trees": s.n_trees, "n_nodes": s.n_nodes, "weight": s.weight,
         "n_words": int(t.nodes.size), "nodes": c_words(t.nodes), "roots": c_words(t.roots, "{}u", 16),
         "resident": k in keep, "layout": t.layout, "n_heap": t.n_heap,
         "n_leaves": 0 if t.leaves is None else int(t.leaves.size),
         "leaves": "" if t.leaves is None else c_words(t.leaves, "{}", 16),
         "init": f"{{{name}_seg{k}_nodes, {f'{name}_seg{k}_roots' if t.roots.size else 'NULL'}, {t.nodes.size}u, "
                 f"{s.n_trees}u, {s.weight}u, "
                 f"FG_LAYOUT_{t.layout.upper()}, {fp.n_features}u, {t.n_heap}u, "
                 f"{'NULL' if t.leaves is None else f'{name}_seg{k}_leaves'}, {t.heap_depth}u}}",
         "n_roots": int(t.roots.size), "heap_depth": t.heap_depth,
         "qual": "FG_MODEL_RAM " if k in in_ram else "const ", "in_ram": k in in_ram}
        for k, (s, t) in enumerate(zip(fp.segments, fp.tables))
    ]
    upper = name.upper()
    return dict(
        manifest, name=name, version=manifest["forestgen_version"], abi_id=f"0x{BaseAbi.from_forest(fp).abi_id:08X}",
        export_id=export_id(fp, name, walk), guard=f"{upper}_H",
        prefixes=[name] if name == upper else [name, upper], features=features, segments=segments,
        heap_only=all(t.layout == "heap" and t.n_heap == s.n_trees for s, t in zip(fp.segments, fp.tables)),
        target_name=_comment_safe(fp.target_name), target_unit=_comment_safe(fp.target_unit),
        c_target_unit=_c_string(fp.target_unit), output_one=2 ** fp.output_frac_bits,
        input_formats=", ".join(f"{f['name']} {f['q_format']}" for f in features),
        walk=walk, upper=upper, walk_note=_WALK_NOTES[walk].format(name=name, upper=upper),
        tables_crc32=f"0x{tables_crc32(fp):08X}",
    )


def tables_crc32(fp: FixedPointForest) -> int:
    """CRC-32 of the forest's tables as ``fg_tables_crc_step`` (fg_runtime.h) reads them: per segment the node
    words, the root words, the heap leaves, little-endian (``NAME_TABLES_CRC32``)."""
    crc = 0
    for t in fp.tables:
        crc = zlib.crc32(np.asarray(t.nodes, dtype="<u4").tobytes(), crc)
        crc = zlib.crc32(np.asarray(t.roots, dtype="<u4").tobytes(), crc)
        if t.leaves is not None:
            crc = zlib.crc32(np.asarray(t.leaves, dtype="<i2").tobytes(), crc)
    return crc


def export_id(fp: FixedPointForest, name: str, walk: str) -> str:
    """32-bit id of one export (model hash, name, walk, version): ``NAME.c`` checks ``NAME.h`` carries it."""
    return hashlib.sha256(f"{fp.model_hash}|{name}|{walk}|{__version__}".encode()).hexdigest()[:8].upper()


def _unrolled_context(fp: FixedPointForest, name: str, walk: str, trees_per_function: int) -> dict[str, str]:
    coded = [k for k in range(len(fp.segments)) if k not in set(resident_segments(fp, walk))]
    code, calls = tree_functions(fp, name, coded, trees_per_function)
    lines = accumulate_lines(calls)  # one per unrolled segment, the base (segment 0) first
    return {"unrolled_code": "\n".join([*PREAMBLE, *code, *POSTAMBLE]), "accumulate": "\n".join(lines),
            "accumulate_base": lines[0], "accumulate_rest": "\n".join(lines[1:])}


def trust_manifest(fp: FixedPointForest, public_key: bytes | None) -> dict[str, Any]:
    """Manifest ``trust`` section: blob format, base identity, trusted Ed25519 key (hex) or None."""
    return {"blob_format": FORMAT_VERSION,
            "base_id": base_identity(fp.segments[:1], BaseAbi.from_forest(fp)).hex(),
            "public_key": None if public_key is None else bytes(public_key).hex(),
            "key_id": None if public_key is None else key_id(public_key).hex()}


def _loader_files(fp: FixedPointForest, name: str, env: Any, public_key: bytes | None) -> dict[str, str]:
    """The update-blob loader next to the model: fg_segment.h + fg_sha512.h, Monocypher, NAME_trust.h."""
    if public_key is not None:
        check_public_key(public_key, "the key NAME_trust.h would trust")
    mono = monocypher_dir()
    files = {f: (runtime_dir() / f).read_text() for f in (SEGMENT_HEADER, *LOADER_FILES)}
    files.update({out: (mono / src).read_text(encoding="utf-8") for src, out in MONOCYPHER_FILES.items()})
    trust = trust_manifest(fp, public_key)
    base_id = bytes.fromhex(trust["base_id"])
    ctx = dict(name=name, upper=name.upper(), version=fp.to_manifest()["forestgen_version"],
               abi_id=f"0x{BaseAbi.from_forest(fp).abi_id:08X}", has_key=public_key is not None,
               public_key=c_words(list(public_key or b""), "0x{:02X}u", 8), key_id=trust["key_id"],
               base_id=c_words(list(base_id), "0x{:02X}u", 8), base_id_hex=trust["base_id"])
    files[f"{name}_trust.h"] = env.get_template("model_trust.h.j2").render(ctx)
    files[f"{name}_trust.c"] = env.get_template("model_trust.c.j2").render(ctx)
    files[f"{name}.cmake"] = env.get_template("model.cmake.j2").render(ctx)
    return files


def runtime_version() -> int:
    """``FG_RUNTIME_VERSION`` of the shipped ``fg_runtime.h`` (every ``NAME.h`` checks it at compile time)."""
    m = re.search(r"#define FG_RUNTIME_VERSION (\d+)u", (runtime_dir() / RUNTIME_HEADER).read_text())
    if m is None:
        raise ExportError(f"{runtime_dir() / RUNTIME_HEADER} defines no FG_RUNTIME_VERSION")
    return int(m[1])


def pipeline_lines(pipeline: Mapping[str, Any] | None) -> list[str]:
    """The feature pipeline a device must run, as comment lines of ``NAME.h``."""
    if not pipeline:
        return ["not recorded with the model: compute the features exactly as its training data was"]
    f, rate = pipeline.get("filter") or {}, pipeline.get("sample_rate_hz") or {}
    lines = [f"{pipeline.get('mode', '?')} (the device's: each output depends on past samples only)"
             if pipeline.get("mode") == "causal" else f"{pipeline.get('mode', '?')} (NOT what a device can run)",
             f"angles low-passed: {f.get('kind', '?')}, order {f.get('order', '?')}, cutoff {f.get('cutoff_hz', '?')} Hz, "
             f"{f.get('applied', '')}",
             f"velocities: {pipeline.get('velocity', '?')}"]
    if rate:
        lines.append(f"trained at {rate.get('min', 0):.0f}-{rate.get('max', 0):.0f} Hz (median {rate.get('median', 0):.0f}); "
                     "the cutoff in Hz and velocities in deg/s make the features rate-independent")
    return lines + ["on the device: fg_features.c at the loop rate (forestgen firmware --write-features)"]


def render(fp: FixedPointForest, name: str, walk: str = "table", trees_per_function: int = 50,
           public_key: bytes | None = None, place: str = "flash", pipeline: Mapping[str, Any] | None = None
           ) -> dict[str, str]:
    """File name -> text of the exported C model (header, source, runtime and loader copies) for
    ``walk``; ``public_key`` (32 bytes) is the Ed25519 key the update loader trusts (NAME_trust.h);
    the tables :func:`ram_segments` picks for ``place`` go to RAM (non-const: copied from flash at boot)."""
    import jinja2

    validate_name(name)
    validate_walk(walk)
    env = jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(templates_dir())), undefined=jinja2.StrictUndefined,
        keep_trailing_newline=True, autoescape=False,
    )
    ctx = _context(fp, name, walk, place)
    ctx.update(runtime_version=runtime_version(), pipeline_lines=[_comment_safe(x) for x in pipeline_lines(pipeline)],
               target_convention=_comment_safe(TARGET_CONVENTION))
    if walk == "table":
        source = env.get_template("model.c.j2").render(ctx)
    else:
        ctx["table_segments"] = [s for s in ctx["segments"] if s["resident"]]
        source = env.get_template("model_unrolled.c.j2").render(ctx, **_unrolled_context(fp, name, walk,
                                                                                          trees_per_function))
    return {
        f"{name}.h": env.get_template("model.h.j2").render(ctx),
        f"{name}.c": source,
        RUNTIME_HEADER: (runtime_dir() / RUNTIME_HEADER).read_text(),
        **_loader_files(fp, name, env, public_key),
    }


def export_files(fp: FixedPointForest, name: str, walk: str = "table", trees_per_function: int = 50,
                 extra_files: Mapping[str, str | bytes] | None = None,
                 pipeline: dict[str, Any] | None = None, public_key: bytes | None = None,
                 place: str = "flash", extra_manifest: Mapping[str, Any] | None = None) -> dict[str, str | bytes]:
    """The whole export set, relative path -> content: the rendered C (with the update loader trusting
    ``public_key``), ``extra_files`` and the manifest ``NAME.json`` (whose ``files`` lists the set;
    ``feature_pipeline`` is ``pipeline``; ``trust`` the blob format, base identity and key)."""
    files: dict[str, str | bytes] = {**render(fp, name, walk, trees_per_function, public_key, place, pipeline),
                                        **(extra_files or {})}
    mname = f"{name}.json"
    manifest = dict(fp.to_manifest(), features=feature_descriptors(fp), name=name, **walk_manifest(fp, walk, place),
                    torque_envelope=envelope_manifest(fp), feature_pipeline=pipeline, tables_crc32=tables_crc32(fp),
                    trust=trust_manifest(fp, public_key), **(extra_manifest or {}), files=sorted([*files, mname]))
    files[mname] = json.dumps(manifest, indent=2, ensure_ascii=False) + "\n"
    return files


def previous_set(name: str):
    """``previous(out)`` for :func:`write_set`: the top-level entries of the set ``NAME`` in ``out`` now
    (from its manifest's ``files``; exports older than that list: NAME.h/.c/.json and NAME_blobs/)."""
    def previous(out: Path) -> set[str]:
        entries = {f"{name}.h", f"{name}.c", f"{name}.json"}
        if (out / f"{name}_blobs").is_dir() and not (out / f"{name}_blobs").is_symlink():
            entries.add(f"{name}_blobs")
        try:
            listed = json.loads((out / f"{name}.json").read_text(encoding="utf-8")).get("files", [])
            entries |= {Path(str(f)).parts[0] for f in listed if str(f) and not Path(str(f)).is_absolute()
                        and ".." not in Path(str(f)).parts}
        except (OSError, ValueError, AttributeError, TypeError):
            pass  # no readable previous manifest: the default entries
        return entries
    return previous


def export_forest(fp: FixedPointForest, out_dir: str | os.PathLike, name: str = "model", walk: str = "table",
                  trees_per_function: int = 50, extra_files: Mapping[str, str | bytes] | None = None,
                  pipeline: dict[str, Any] | None = None, public_key: bytes | None = None,
                  place: str = "flash", extra_manifest: Mapping[str, Any] | None = None) -> ExportResult:
    """Export an already quantized forest with the given walk (and table ``place``: flash, ram, ram:KIB)
    as one set (see the module doc);
    ``extra_files`` (relative path -> content, e.g. ``NAME_blobs/segment_0001.fgsb``) join the set;
    ``pipeline`` is the model's feature-pipeline record (``modelio.feature_pipeline``), kept in the manifest;
    the update loader trusts ``public_key`` (Ed25519, 32 bytes; None: no key, signed blobs are refused)."""
    start = time.perf_counter()
    out = Path(out_dir)
    files = export_files(fp, name, walk, trees_per_function, extra_files, pipeline, public_key, place, extra_manifest)
    write_set(out, files, previous_set(name))
    return ExportResult(out, name, out / f"{name}.h", out / f"{name}.c", out / RUNTIME_HEADER, out / f"{name}.json",
                        fp, time.perf_counter() - start, walk, tuple(out / rel for rel in (extra_files or {})))


def model_pipeline(model: Any) -> dict[str, Any] | None:
    """The feature-pipeline record of a model loaded from a model file (``model_info_``), else None."""
    return (getattr(model, "model_info_", None) or {}).get("feature_pipeline")


def security_counter_of(model: Any, override: int | None = None) -> int:
    """Security counter of a model's blobs: ``release << 16`` (:func:`forestgen.update.blob.release_counter`;
    the low half is the device's own fits, docs/blob-format.md) for the release ``override``, else the
    model's update history (``last_seq_``: updates ever applied, never reused by later updates of the
    same model file), so a later export never restarts at 1; a model without a history (a
    FixedPointForest, scikit-learn forests) counts its update segments (the device refuses it if that
    is not above what it confirmed: pass ``override``). ExportError outside 1..65535."""
    if override is not None:
        release = int(override)
    elif hasattr(model, "last_seq_"):
        release = max(1, int(model.last_seq_))  # 0 only without updates: blob_files says so
    else:
        release = max(1, len(getattr(model, "segments", ())) - 1)
    if not 1 <= release <= MAX_RELEASE:
        raise ExportError(f"release (security counter >> 16) must be in 1..{MAX_RELEASE}, got {release}")
    return release_counter(release)


def export(model: Any, out_dir: str | os.PathLike, name: str = "model", walk: str = "table", blobs: bool = False,
           pipeline: dict[str, Any] | None = None, key: Any = None, security_counter: int | None = None,
           place: str = "flash", extra_manifest: Mapping[str, Any] | None = None,
           device_id: bytes | None = None, device_class: int = 0, **quantize_kwargs: Any) -> ExportResult:
    """Quantize ``model`` (our HybridForestRegressor, a fitted sklearn forest/tree, a list of them, or a
    FixedPointForest) and write the C model to ``out_dir`` with ``walk`` ("table", "unrolled" or
    "hybrid"); ``blobs=True`` adds one update blob per update segment in ``NAME_blobs/`` to the set,
    signed with ``key`` (a :class:`forestgen.update.signing.SigningKey`, whose public key NAME_trust.h then
    trusts; None: unsigned dev blobs) under the raw counter ``security_counter`` (default:
    :func:`security_counter_of`, the model's release << 16), for the unit ``device_id`` (16 bytes, needed
    with ``blobs``: its provisioning record's id) of class ``device_class`` (0: any).
    ``quantize_kwargs`` go to :func:`quantize` (``X_train`` or ``input_frac_bits`` are
    needed when the model carries no training range). The manifest's ``feature_pipeline`` is
    ``pipeline``, else that of a loaded model file (``model.model_info_``), else null. ``place``:
    where the tables live at run time (:func:`ram_segments`: flash, ram, ram:KIB)."""
    if pipeline is None:
        pipeline = model_pipeline(model)
    validate_name(name)
    validate_walk(walk)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} exists and is not a directory; give a folder path")
    start = time.perf_counter()
    fp = model if isinstance(model, FixedPointForest) else quantize(model, **quantize_kwargs)
    extra = None
    if blobs:
        if device_id is None:
            raise ExportError("update blobs name the unit they are for: pass its device id (forestgen provision)")
        counter = security_counter_of(model) if security_counter is None else int(security_counter)
        extra = {f"{name}_blobs/{fname}": data
                 for fname, data in blob_files(fp, key=key, security_counter=counter, device_id=device_id,
                                               device_class=device_class).items()}
    result = export_forest(fp, out, name, walk, extra_files=extra, pipeline=pipeline,
                           public_key=None if key is None else key.public_key, place=place,
                           extra_manifest=extra_manifest)
    return ExportResult(**{**result.__dict__, "seconds": time.perf_counter() - start})


def model_metadata(model: Any) -> dict[str, Any]:
    """Feature names/units stored in a model file's header (if any), as quantize() keywords."""
    info = getattr(model, "model_info_", None) or {}
    out = {}
    if info.get("feature_names"):
        out["feature_names"] = list(info["feature_names"])
    if info.get("feature_units") and len(info["feature_units"]) == len(info.get("feature_names") or []):
        out["feature_units"] = list(info["feature_units"])
    return out


def export_dir_of(path: Path, name: str | None) -> tuple[Path, str, Any]:
    """(export folder, name, FixedPointForest) for an export folder or a model file (exported to a temp dir)."""
    import tempfile

    if path.is_dir():
        manifest = read_manifest(path, name)
        return path, manifest["name"], load_export(path, manifest["name"])
    if not path.is_file():
        raise ExportError(f"{path} is neither an export folder nor a model file")
    model = load_model(path)
    out = Path(tempfile.mkdtemp(prefix="fg_target_export_"))
    res = export(model, out, name=name or "model", **model_metadata(model))
    return out, res.name, res.forest


def read_manifest(export_dir: str | os.PathLike, name: str | None = None) -> dict[str, Any]:
    """The manifest of an export folder (the only ``*.json`` there, or ``NAME.json``)."""
    with set_lock(export_dir):
        return _read_manifest(Path(export_dir), name)


def _read_manifest(d: Path, name: str | None) -> dict[str, Any]:
    if name is None:
        found = sorted(p for p in d.glob("*.json") if (d / (p.stem + ".c")).exists())
        if len(found) != 1:
            raise ExportError(f"{d}: expected one exported model (NAME.json + NAME.c), found {len(found)}; pass --name")
        name = found[0].stem
    path = d / f"{name}.json"
    try:
        manifest = json.loads(read_bounded(path, MAX_MANIFEST_BYTES, "manifest", ExportError).decode("utf-8"))
    except ValueError as exc:
        if isinstance(exc, ExportError):
            raise
        raise ExportError(f"cannot read manifest {path}: {exc}") from exc
    check_manifest(manifest, path)
    return dict(manifest, name=name, walk=manifest.get("walk", "table"))  # exports before walks were table walks


MAX_MANIFEST_BYTES = 64 << 20
MAX_SOURCE_BYTES = 512 << 20

# field -> (type, check) of every manifest field a reader uses; sub-lists are checked item by item
_INT = (int,)
_MANIFEST_FIELDS: dict[str, tuple[type | tuple, Any]] = {
    "model_hash": (str, lambda v: re.fullmatch(r"[0-9a-f]{64}", v)),
    "n_features": (_INT, lambda v: 1 <= v <= 16),
    "leaf_frac_bits": (_INT, lambda v: 0 <= v <= 15),
    "output_frac_bits": (_INT, lambda v: 0 <= v <= 31),
    "features": (list, lambda v: len(v) >= 1),
    "segments": (list, lambda v: len(v) >= 1),
    "target": (dict, None),
}
_FEATURE_FIELDS = {"index": (_INT, lambda v: 0 <= v < 16), "name": (str, None), "unit": (str, None),
                   "frac_bits": (_INT, lambda v: 0 <= v <= 15)}
_SEGMENT_FIELDS = {"weight": (_INT, lambda v: 1 <= v <= 65535), "label": (str, None)}
_TARGET_FIELDS = {"name": (str, None), "unit": (str, None)}


def _check_fields(obj: Any, fields: dict, where: str, path: Path) -> None:
    if not isinstance(obj, dict):
        raise ExportError(f"manifest {path}: {where} must be an object, got {type(obj).__name__}; re-export")
    for key, (kind, ok) in fields.items():
        if key not in obj:
            raise ExportError(f"manifest {path}: {where} has no {key!r}; re-export")
        v = obj[key]
        if isinstance(v, bool) or not isinstance(v, kind) or (ok is not None and not ok(v)):
            raise ExportError(f"manifest {path}: {where}{key} = {str(v)[:40]!r} is not valid; re-export")


def check_manifest(manifest: Any, path: Path) -> None:
    """ExportError (one line) unless every manifest field a reader uses is there with a valid type/range."""
    _check_fields(manifest, _MANIFEST_FIELDS, "", path)
    if len(manifest["features"]) != manifest["n_features"]:
        raise ExportError(f"manifest {path}: {len(manifest['features'])} features listed but n_features = "
                          f"{manifest['n_features']}; re-export")
    for k, f in enumerate(manifest["features"]):
        _check_fields(f, _FEATURE_FIELDS, f"features[{k}].", path)
    for k, s in enumerate(manifest["segments"]):
        _check_fields(s, _SEGMENT_FIELDS, f"segments[{k}].", path)
    _check_fields(manifest["target"], _TARGET_FIELDS, "target.", path)
    if manifest.get("walk", "table") not in WALKS:
        raise ExportError(f"manifest {path}: walk {str(manifest.get('walk'))[:20]!r} is not one of {', '.join(WALKS)}")


def _exported_tables(tables: dict[tuple[int, str], np.ndarray], k: int, seg: dict[str, Any]) -> SegmentTables:
    """Segment k's tables as exported (KeyError if one is missing)."""
    layout = seg.get("layout", PREORDER)
    if layout == HEAP:
        kinds = str(seg.get("tree_layouts", ""))
        depth = seg.get("heap_depth")
        return SegmentTables(HEAP, tables[(k, "nodes")], tables.get((k, "roots"), np.zeros(0, np.uint32)),
                             tables.get((k, "leaves")), kinds.count("h"), kinds, depth if type(depth) is int else -1)
    return SegmentTables(layout, tables[(k, "nodes")], tables[(k, "roots")])


def _canonical(tab: SegmentTables, n_features: int) -> tuple[np.ndarray, np.ndarray]:
    """Pre-order (nodes, roots) of exported tables in their layout (heap tables are checked first)."""
    if tab.layout == PAIR:
        return pair_decode(tab.nodes, tab.roots)
    if tab.layout == HEAP:
        if tab.leaves is None:
            raise ValueError("heap leaves missing")
        heap_check(tab, n_features, "exported tables")
        return heap_decode(tab)
    if tab.layout != PREORDER:
        raise ValueError(f"unknown node layout {tab.layout!r}")
    return tab.nodes, tab.roots


def _layout_request(layouts: list[str]) -> list[str]:
    """The ``layout`` argument that reproduces an export's per-segment layouts."""
    return [str(x) for x in layouts]


def _same_tables(a: SegmentTables, b: SegmentTables) -> bool:
    """Exactly the same C tables (words, roots, heap leaves and per-tree kinds)."""
    leaves = [np.zeros(0) if t.leaves is None else t.leaves for t in (a, b)]
    return (np.array_equal(a.nodes, b.nodes) and np.array_equal(a.roots, b.roots) and np.array_equal(*leaves)
            and a.kinds == b.kinds and a.n_heap == b.n_heap and a.heap_depth == b.heap_depth)


_TABLE = re.compile(r"static (?:const )?(uint32_t|int16_t) (\w+)_seg(\d+)_(nodes|roots|leaves)\[(\d+)\] = \{([^}]*)\};")


_TRUSTED_KEY = re.compile(r"^const uint8_t (\w+)_trusted_key\[32\] = \{([^}]*)\};", re.MULTILINE)
_NO_KEY = re.compile(r"#define (\w+)_TRUSTED_KEY \(\(const uint8_t \*\)0\)")


def export_trust(export_dir: str | os.PathLike, name: str | None = None) -> bytes | None:
    """The Ed25519 key an export's update loader trusts (None: none): the key the firmware compiles
    (``NAME_trust.c`` defines it, ``NAME_trust.h`` declares it or says there is none), which must equal the
    manifest's ``trust.public_key`` (ExportError when they differ, a field has the wrong type, or the key is
    not one a device accepts)."""
    with set_lock(export_dir):
        manifest = _read_manifest(Path(export_dir), name)
        name = manifest["name"]
        texts = []
        for path in (Path(export_dir) / f"{name}_trust.h", Path(export_dir) / f"{name}_trust.c"):
            try:
                texts.append(read_bounded(path, 1 << 20, "trust data", ExportError).decode("utf-8"))
            except UnicodeDecodeError as exc:
                raise ExportError(f"cannot read {path}: {exc}") from exc
    trust = manifest.get("trust")
    listed = trust.get("public_key") if isinstance(trust, dict) else None
    if trust is not None and not isinstance(trust, dict) or \
            (listed is not None and not (isinstance(listed, str) and re.fullmatch(r"[0-9a-f]{64}", listed))):
        raise ExportError(f"{name}.json: trust.public_key must be 64 hex digits or null; re-export")
    m, none = _TRUSTED_KEY.search(texts[1]), _NO_KEY.search(texts[0])
    if m is not None and m.group(1) == name and none is None:
        path = path.with_name(f"{name}_trust.c")
        try:
            header_key: bytes | None = bytes(int(v.strip().rstrip("u"), 0) for v in m.group(2).split(",") if v.strip())
        except ValueError:
            header_key = b""
        if len(header_key or b"") != 32:
            raise ExportError(f"{path}: the trusted key is not 32 bytes; re-export")
    elif m is None and none is not None and none.group(1) == name:
        path = path.with_name(f"{name}_trust.h")
        header_key = None
    else:
        raise ExportError(f"{name}_trust.h / {name}_trust.c name no trusted key of model {name!r}; re-export")
    manifest_key = None if listed is None else bytes.fromhex(listed)
    if manifest_key != header_key:
        raise ExportError(f"{name}.json trusts key {manifest_key.hex()[:16] if manifest_key else 'none'} but "
                          f"{path.name}, which the firmware compiles, trusts "
                          f"{header_key.hex()[:16] if header_key else 'none'}: re-export the folder")
    return None if header_key is None else check_public_key(header_key, f"the key of {path}")


def load_export(export_dir: str | os.PathLike, name: str | None = None) -> FixedPointForest:
    """Rebuild the FixedPointForest from an export folder's C tables; the hash must match the manifest."""
    with set_lock(export_dir):  # the manifest and NAME.c of one set (write_set swaps under LOCK_EX)
        manifest = _read_manifest(Path(export_dir), name)
        name = manifest["name"]
        source = Path(export_dir) / f"{name}.c"
        try:
            text = read_bounded(source, MAX_SOURCE_BYTES, "C source", ExportError).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ExportError(f"cannot read {source}: {exc}") from exc
    tables: dict[tuple[int, str], np.ndarray] = {}
    for m in _TABLE.finditer(text):
        body = m.group(6).replace("u", "").split(",")
        tables[(int(m.group(3)), m.group(4))] = np.array([int(v, 0) for v in body if v.strip()],
                                                         dtype=np.uint32 if m.group(1) == "uint32_t" else np.int16)
    segs = manifest["segments"]
    feats = manifest["features"]
    try:
        exported = [_exported_tables(tables, k, s) for k, s in enumerate(segs)]
        words = [(*_canonical(t, len(feats)), s["weight"], s["label"]) for t, s in zip(exported, segs)]
    except KeyError as exc:
        raise ExportError(f"{name}.c does not hold the tables its manifest lists ({exc}); re-export") from exc
    except (IndexError, ValueError, ModelFormatError, OverflowError) as exc:
        raise ExportError(f"{name}.c: a table does not decode in its manifest's layout ({exc}); re-export") from exc
    fp = FixedPointForest.from_words(
        words, [f["frac_bits"] for f in feats], manifest["leaf_frac_bits"],
        feature_names=[f["name"] for f in feats], feature_units=[f["unit"] for f in feats],
        target_name=manifest["target"]["name"], target_unit=manifest["target"]["unit"],
        layout=_layout_request([s.get("layout", PREORDER) for s in segs]),
    )
    if fp.model_hash != manifest["model_hash"]:
        raise ExportError(f"{export_dir}: tables in {name}.c do not match the manifest hash; re-export")
    if fp.layouts != [s.get("layout", PREORDER) for s in segs] or any(not _same_tables(t, e) for t, e in zip(fp.tables, exported)):
        raise ExportError(f"{export_dir}: tables in {name}.c are not the {'/'.join(sorted(set(fp.layouts)))} "
                          "layout of the model they decode to; re-export")
    return fp
