"""Cortex-M4 cost of checking a runtime update blob (docs/blob-format.md, "Validation cost").

:func:`measure_validation` emulates ``fg_segment_validate()`` (``templates/runtime/fg_segment.h``)
on the loader bench image ``firmware_sim/mains/fg_validate_bench.c`` and counts instructions and
cycles (:mod:`forestgen.target`); the emulated status must equal the Python verdict
(:func:`forestgen.update.blob.check_blob`). With the base segments it also measures
``fg_segment_selftest()`` (the self-test vectors run after validation).
``python -m forestgen.target.blobcost`` prints the table of docs/blob-format.md.
"""

from __future__ import annotations

import argparse
import struct
import sys
import tempfile
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.errors import ExportError, VerificationError
from ..core.paths import firmware_dir, mains_dir, monocypher_dir, runtime_dir
from ..fixed.fixedpoint import FixedPointForest, FixedSegment, quantize
from ..forest.modelio import load_model
from ..update.blob import (
    HEADER_SIZE,
    SIG_ED25519,
    BaseAbi,
    LoaderLimits,
    Status,
    Totals,
    Trust,
    base_identity,
    check_blob,
    export_blobs,
    read_header,
    validate_blob,
)
from ..update.signing import SigningKey
from . import Emulator, MemoryConfig, build_image, estimate_cycles

PARAM_BYTES = 160  # FG_VB_PARAM_BYTES in fg_validate_bench.c
BENCH_SOURCE = "fg_validate_bench.c"
_GRANULE = 4096  # input buffer sizes are rounded up to this, so one image serves many blobs


def _pad4(n: int) -> int:
    return (n + 3) & ~3


@dataclass(frozen=True)
class LoaderBench:
    """The loader bench image and its emulators (validate, selftest, the boot's check of an image validated once);
    ``capacity`` = buffer bytes."""

    image: Any
    validate: Any
    selftest: Any
    capacity: int
    once: Any

    def code_bytes(self) -> dict[str, int]:
        """Flash bytes of the loader in the image: validator code (+ the bench's few unpacking
        instructions; fg_sha512 is inlined here), its constant tables (CRC nibble table, SHA-512
        constants), the self-test, and the Monocypher functions and tables the linker kept."""
        def syms(stem: str) -> list[Any]:
            return [self.image.symbols[n] for n in self.image.object_symbols.get(stem, ()) if n in self.image.symbols]

        bench = syms(Path(BENCH_SOURCE).stem) + syms("fg_mem")  # memset/memcpy counted with the validator, as before
        code = {s.name: s.size for s in bench if s.kind.lower() == "t"}
        selftest = code.pop("fg_vb_selftest", 0)
        code.pop("main", None)
        code.pop("fg_vb_validate_once", None)  # the bench's second entry into the same validator
        tables = sum(s.size for s in bench if s.kind.lower() == "r")
        mono = syms("monocypher")
        mono_code = sum(s.size for s in mono if s.kind.lower() == "t")
        mono_tables = sum(s.size for s in mono if s.kind.lower() == "r")
        return {"validate_code": sum(code.values()), "tables": tables, "selftest_code": selftest,
                "monocypher_code": mono_code, "monocypher_tables": mono_tables,
                "total": sum(code.values()) + tables + selftest + mono_code + mono_tables}


def _needed_bytes(blob: bytes, base: Sequence[Any]) -> int:
    words = sum(int(np.asarray(s.nodes).size) + int(np.asarray(s.roots).size) for s in base[:1])
    return PARAM_BYTES + _pad4(len(blob)) + 4 * words


# The loader's crypto footprint switches (docs/blob-format.md "Footprint"): Monocypher's BLAKE2b serves only the
# device-sealed blobs (sig_kind 2); Ed25519 verification hashes with fg_sha512.h.
FOOTPRINTS = {"as shipped": (), "no device MAC (-DFG_NO_DEVICE_MAC)": ("FG_NO_DEVICE_MAC",),
              "BLAKE2b not unrolled (-DBLAKE2_NO_UNROLLING)": ("BLAKE2_NO_UNROLLING",)}


@lru_cache(maxsize=8)
def loader_bench(capacity: int, dev: bool = False, switches: tuple[str, ...] = ()) -> LoaderBench:
    """Build (once per capacity) the bench image with an input buffer of ``capacity`` bytes;
    ``dev``: the -DFG_ALLOW_UNSIGNED_DEV loader; ``switches``: footprint macros (:data:`FOOTPRINTS`)."""
    if capacity < PARAM_BYTES or capacity % 4:
        raise ExportError(f"bench buffer must be a multiple of 4 bytes >= {PARAM_BYTES}, got {capacity}")
    ram = max(MemoryConfig().ram_size, -(-(capacity + 16384) // _GRANULE) * _GRANULE)
    defines = {"FG_VB_INPUT_BYTES": str(capacity), **({"FG_ALLOW_UNSIGNED_DEV": ""} if dev else {}),
               **{s: "" for s in switches}}
    image = build_image([mains_dir() / BENCH_SOURCE, firmware_dir() / "fg_mem.c", monocypher_dir() / "monocypher.c"],
                        tempfile.mkdtemp(prefix="fg_blobcost_"), include_dirs=[runtime_dir(), monocypher_dir()],
                        defines=defines, memory=MemoryConfig(ram_size=ram), name="fg_validate_bench")
    return LoaderBench(image, Emulator(image, "fg_vb_validate"), Emulator(image, "fg_vb_selftest"), capacity,
                       Emulator(image, "fg_vb_validate_once"))


def loader_footprint(capacity: int = 4096) -> dict[str, dict[str, int]]:
    """Flash of the loader bench image and of Monocypher's code and tables in it, per :data:`FOOTPRINTS`."""
    out = {}
    for label, switches in FOOTPRINTS.items():
        image = loader_bench(capacity, switches=switches).image
        mono = image.bytes_of("monocypher")
        out[label] = {"image_flash": image.flash_bytes, "monocypher_code": mono["code"],
                      "monocypher_tables": mono["rodata"], "blake2b": int(any("blake2b" in n for n in image.symbols))}
    return out


def pack_input(blob: bytes, abi: BaseAbi, totals: Totals, limits: LoaderLimits,
               base: Sequence[Any], capacity: int, trust: Trust = Trust()) -> np.ndarray:
    """The bench's input buffer (layout in fg_validate_bench.c) as int16 values."""
    seg = base[0] if base else None
    n_nodes = int(np.asarray(seg.nodes).size) if seg is not None else 0
    params = struct.pack("<15I", len(blob), abi.abi_id, abi.n_features, limits.max_depth, limits.max_nodes,
                         limits.max_total_trees, totals.n_trees, totals.total_weight, totals.leaf_mass, n_nodes,
                         int(seg.n_trees) if seg is not None else 0, int(seg.weight) if seg is not None else 0,
                         trust.min_counter, int(trust.public_key is not None), trust.device_class)
    params = params.ljust(64, b"\0") + bytes(trust.public_key or bytes(32)) + bytes(trust.base_id or bytes(32)) \
        + bytes(trust.device_id or bytes(16)).ljust(32, b"\0")
    data = params + bytes(blob).ljust(_pad4(len(blob)), b"\0")
    if seg is not None:
        data += np.asarray(seg.nodes, dtype="<u4").tobytes() + np.asarray(seg.roots, dtype="<u4").tobytes()
    if len(data) > capacity:
        raise ExportError(f"blob + base segment need {len(data)} B, the bench buffer holds {capacity} B")
    return np.frombuffer(data.ljust(capacity, b"\0"), dtype="<i2")


def _cost(emulator: Any, stats: Any) -> dict[str, float]:
    est = estimate_cycles(emulator, stats, flash_reads=[])  # buffer in RAM: only code fetches wait
    return {"instructions": stats.instructions, "cycles": est.typical, "cycles_min": est.min,
            "cycles_max": est.max, "cycles_5ws": est.typical_flash, "us": est.us(est.typical),
            "us_5ws": est.us(est.typical_flash)}


def _python_selftest(blob: bytes, abi: BaseAbi, base: Sequence[Any], totals: Totals, limits: LoaderLimits,
                     trust: Trust) -> Status:
    info = validate_blob(blob, abi, limits, totals, trust)
    if info.tests_y.size == 0:
        return Status.OK
    seg = FixedSegment(info.nodes, info.roots, info.n_trees, info.weight, "update")
    forest = FixedPointForest.from_words([*base[:1], seg], abi.input_frac_bits, abi.leaf_frac_bits)
    return Status.OK if np.array_equal(forest.predict_q(info.tests_x), info.tests_y) else Status.SELFTEST


def measure_validation(
    blob: bytes,
    abi: BaseAbi,
    totals: Totals = Totals(),
    limits: LoaderLimits = LoaderLimits(),
    *,
    trust: Trust = Trust(),
    base_segments: Sequence[Any] = (),
    bench: LoaderBench | None = None,
) -> dict[str, Any]:
    """Emulated cost of ``fg_segment_validate(blob)`` on the Cortex-M4 (buffer in RAM).

    ``totals`` are those of the forest the blob joins, ``limits`` the loader's budgets, ``trust``
    the key / base identity / counter floor the device trusts (``allow_unsigned``: the dev build).
    With ``base_segments`` (the base forest: at most one segment) a valid blob's self-test is
    measured too (``selftest``), and a valid signed blob's check at the boot of an image validated once
    (``once``: every check but the Ed25519 arithmetic, firmware_sim/ab/fg_ab.h). Raises VerificationError
    when the emulated status differs from :func:`check_blob`.
    """
    blob = bytes(blob)
    if len(blob) < HEADER_SIZE:
        raise ExportError(f"a blob has at least {HEADER_SIZE} bytes, got {len(blob)}")
    header = read_header(blob)
    if len(base_segments) > 1:
        raise ExportError("the bench holds one base segment (the compiled-in base forest)")
    needed = _needed_bytes(blob, base_segments)
    bench = bench or loader_bench(-(-needed // _GRANULE) * _GRANULE, trust.allow_unsigned)
    expected = check_blob(blob, abi, limits, totals, trust)
    buffer = pack_input(blob, abi, totals, limits, base_segments, bench.capacity, trust)
    status, stats = bench.validate.call(buffer)
    if Status(status) != expected:
        raise VerificationError(f"emulated fg_segment_validate returned {Status(status).name}, "
                                f"Python validate_blob says {expected.name}")
    n_nodes = int(header["n_nodes"])
    out: dict[str, Any] = {"status": expected, "blob_bytes": len(blob), "n_nodes": n_nodes,
                           "n_trees": int(header["n_trees"]), "signed": header["sig_kind"] == SIG_ED25519,
                           **_cost(bench.validate, stats), "loader_bytes": bench.code_bytes()}
    out["instructions_per_node"] = out["instructions"] / n_nodes if n_nodes else float("nan")
    out["instructions_per_byte"] = out["instructions"] / len(blob)
    if base_segments and expected == Status.OK:
        out["selftest"] = _measure_selftest(bench, buffer, blob, abi, base_segments, totals, limits, trust)
    if expected == Status.OK and out["signed"]:
        status, stats = bench.once.call(buffer)
        if Status(status) != Status.OK:
            raise VerificationError(f"emulated validation of a validated-once blob returned {Status(status).name}")
        out["once"] = {**out, **_cost(bench.once, stats), "status": Status.OK}
        out["once"]["instructions_per_node"] = out["once"]["instructions"] / n_nodes if n_nodes else float("nan")
        out["once"].pop("selftest", None)
    return out


def _measure_selftest(bench: LoaderBench, buffer: np.ndarray, blob: bytes, abi: BaseAbi, base: Sequence[Any], totals: Totals,
                      limits: LoaderLimits, trust: Trust) -> dict[str, Any]:
    expected = _python_selftest(blob, abi, base, totals, limits, trust)
    status, stats = bench.selftest.call(buffer)
    if Status(status) != expected:
        raise VerificationError(f"emulated fg_segment_selftest returned {Status(status).name}, "
                                f"Python predict_q says {expected.name}")
    return {"status": expected, "n_tests": int(read_header(blob)["n_tests"]), **_cost(bench.selftest, stats)}


# ----------------------------------------------------------------------------- command line


MEASURE_DEVICE = bytes(range(1, 17))  # the unit of the measurement (the cost does not depend on it)


def update_blobs(forest: Any, key: Any, n_trees: int | None = None, n_selftest: int = 8) -> dict[bool, bytes]:
    """Blob of the first update segment of a quantized forest (optionally its first ``n_trees``
    trees only), unsigned (False) and signed with ``key`` (True); self-tests of base + segment."""
    if len(forest.segments) < 2:
        raise ExportError("the forest has no update segment")
    seg = forest.segments[1]
    if n_trees is not None and n_trees < int(seg.n_trees):
        roots = np.asarray(seg.roots)[:n_trees]
        seg = FixedSegment(np.asarray(seg.nodes)[: int(np.asarray(seg.roots)[n_trees])], roots, n_trees,
                           seg.weight, "small")
    fp = FixedPointForest.from_words([forest.segments[0], seg], forest.input_frac_bits, forest.leaf_frac_bits,
                                     feature_names=forest.feature_names)
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for signed in (False, True):
            out[signed] = export_blobs(fp, tmp, BaseAbi.from_forest(forest), n_selftest=n_selftest,
                                       key=key if signed else None, security_counter=1, device_id=MEASURE_DEVICE,
                                       prefix=f"s{int(signed)}")[0].read_bytes()
    return out


def flip_bit(blob: bytes, offset: int, bit: int = 0) -> bytes:
    """``blob`` with one bit flipped (negative offsets count from the end)."""
    b = bytearray(blob)
    b[offset] ^= 1 << bit
    return bytes(b)


def recrc(blob: bytes) -> bytes:
    """``blob`` with only its CRC-32 trailer recomputed (the signature is left as it is)."""
    return blob[:-4] + struct.pack("<I", zlib.crc32(blob[:-4]))


def _fmt(x: float) -> str:
    return f"{x:,.0f}".replace(",", " ")


def _row(label: str, m: dict[str, Any]) -> str:
    st = m.get("selftest")
    test = f"{_fmt(st['instructions'])} / {st['n_tests']} ({_fmt(st['us'])} µs)" if st else "–"
    return (f"| {label} | {m['n_trees']} / {m['n_nodes']} | {m['blob_bytes']} | "
            f"{'Ed25519 + CRC-32' if m['signed'] else 'unsigned (dev build)'} | {m['status'].name} | "
            f"{_fmt(m['instructions'])} | {m['instructions_per_node']:.1f} | {_fmt(m['cycles'])} ({_fmt(m['us'])} µs) | "
            f"{_fmt(m['cycles_5ws'])} ({_fmt(m['us_5ws'])} µs) | {test} |")


def cost_rows(forest: Any, small_trees: int = 10) -> tuple[list[str], dict[str, int]]:
    """Table rows (Markdown) for the first update segment of ``forest`` and a ``small_trees``
    prefix of it: signed and unsigned (dev build) blobs, plus the cost of the early stages alone
    (a corrupted CRC trailer; a payload byte altered behind a valid CRC, refused by the signature)."""
    key = SigningKey.generate()  # a measurement key of this run: the cost does not depend on it
    base = forest.segments[:1]
    totals = Totals.of_segments(base)
    abi = BaseAbi.from_forest(forest)
    trust = Trust(key.public_key, base_identity(base, abi), device_id=MEASURE_DEVICE)
    dev = Trust(key.public_key, base_identity(base, abi), allow_unsigned=True, device_id=MEASURE_DEVICE)
    rows, measured = [], None
    for label, n in (("update segment", None), ("small segment", small_trees)):
        blobs = update_blobs(forest, key, n)
        for signed, blob in blobs.items():
            measured = measure_validation(blob, abi, totals, trust=trust if signed else dev, base_segments=base)
            rows.append(_row(label, measured))
            if "once" in measured:
                rows.append(_row("  same, validated once (the A/B boot of a committed image)", measured["once"]))
        if n is None:
            rows.append(_row("  same, CRC trailer corrupted", measure_validation(flip_bit(blobs[True], -1), abi, totals,
                                                                                 trust=trust)))
            altered = recrc(flip_bit(blobs[True], HEADER_SIZE + 8))
            rows.append(_row("  same, a node word altered (valid CRC)", measure_validation(altered, abi, totals,
                                                                                          trust=trust)))
    return rows, measured["loader_bytes"]


def main(argv: Sequence[str] | None = None) -> int:
    """Print the validation-cost table for the first update segment of MODEL (a forestgen .npz)."""
    p = argparse.ArgumentParser(prog="python -m forestgen.target.blobcost", description=main.__doc__)
    p.add_argument("model", help="adapted model (.npz) with at least one update segment")
    p.add_argument("--small-trees", type=int, default=10, help="trees of the small segment (default 10)")
    args = p.parse_args(argv)
    rows, lb = cost_rows(quantize(load_model(args.model)), args.small_trees)
    print("| blob | trees / nodes | bytes | signature | status | validate instr. | instr./node "
          "| cycles typ. 0 WS | + code fetch 5 WS | self-test instr. / vectors |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    print("\n".join(rows))
    print(f"\nloader flash (signed loader): validate {lb['validate_code']} B code + {lb['tables']} B tables, "
          f"self-test {lb['selftest_code']} B, Monocypher (kept by the linker) {lb['monocypher_code']} B code + "
          f"{lb['monocypher_tables']} B tables (firmware_sim/mains/fg_validate_bench.c, arm-none-eabi-gcc -Os)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
