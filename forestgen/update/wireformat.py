"""The binary layouts the device and the host share, declared once (docs/blob-format.md).

Every byte layout the C loader and the A/B layer read or write — the blob header, the provisioning
record, the key-rotation record, the A/B commit and key-set records, the OTP floor entry, the safety
latch's record and the clinic's signed command — and the status codes are tables here. The C side is
generated from them: the marked blocks of ``templates/runtime/fg_runtime.h`` (status codes),
``templates/runtime/fg_segment.h`` (blob header, provisioning and rotation records),
``firmware_sim/ab/fg_ab.h`` (A/B records) and ``firmware_sim/ab/fg_latch.h`` (latch record, clinic
command), and the header
listing of ``docs/blob-format.md``. ``python -m forestgen.update.wireformat --write`` rewrites the
blocks; ``tests/update/test_wireformat.py`` checks that every block equals its table and compiles a
probe that decodes random bytes in C and in Python field by field.
"""

from __future__ import annotations

import argparse
import struct
import sys
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any

from ..core.errors import ModelFormatError
from ..core.paths import REPO_DIR

_STRUCT = {"u8": "B", "u16": "H", "u32": "I", "i16": "h"}
_CTYPE = {"u8": "uint8_t", "u16": "uint16_t", "u32": "uint32_t", "i16": "int16_t"}
_SIZE = {"u8": 1, "u16": 2, "u32": 4, "i16": 2}


@dataclass(frozen=True)
class Field:
    """One field: byte offset, size, type (``u8``/``u16``/``u32``/``i16`` little-endian, or ``bytes``)."""

    name: str
    offset: int
    size: int
    kind: str
    meaning: str


@dataclass(frozen=True)
class Layout:
    """A fixed-size little-endian record: its fields tile ``[0, size)`` in order, without gaps."""

    title: str
    prefix: str  # C macro prefix, e.g. FG_BLOB
    size: int
    fields: tuple[Field, ...]

    def __post_init__(self) -> None:
        at = 0
        for f in self.fields:
            if f.offset != at or (f.kind != "bytes" and f.size != _SIZE[f.kind]):
                raise AssertionError(f"{self.title}: field {f.name} at {f.offset} (size {f.size}) does not tile")
            at += f.size
        if at != self.size or struct.calcsize(self.format) != self.size:
            raise AssertionError(f"{self.title}: fields cover {at} bytes, not {self.size}")

    @property
    def format(self) -> str:
        return "<" + "".join(f"{f.size}s" if f.kind == "bytes" else _STRUCT[f.kind] for f in self.fields)

    @property
    def names(self) -> list[str]:
        return [f.name for f in self.fields]

    def offset(self, name: str) -> int:
        return self.field(name).offset

    def field(self, name: str) -> Field:
        return next(f for f in self.fields if f.name == name)

    def unpack(self, data: bytes, offset: int = 0) -> dict[str, Any]:
        return dict(zip(self.names, struct.unpack_from(self.format, data, offset)))

    def pack(self, **values: Any) -> bytes:
        """The record with ``values`` (missing fields: 0 / zero bytes)."""
        unknown = set(values) - set(self.names)
        if unknown:
            raise KeyError(f"{self.title} has no field(s) {sorted(unknown)}")
        return struct.pack(self.format, *(values.get(f.name, bytes(f.size) if f.kind == "bytes" else 0)
                                          for f in self.fields))

    def c_macros(self) -> list[str]:
        """``#define PREFIX_OFF_NAME`` / ``PREFIX_SIZE_NAME`` per field and ``PREFIX_SIZE``."""
        out = [f"/* {self.title}: {self.size} bytes, little-endian (forestgen.update.wireformat). */",
               f"#define {self.prefix}_SIZE {self.size}u"]
        for f in self.fields:
            out.append(f"#define {self.prefix}_OFF_{f.name.upper()} {f.offset}u /* {f.size} B {f.kind}: {f.meaning} */")
        return out


def _layout(title: str, prefix: str, rows: list[tuple[str, str, int, str]]) -> Layout:
    """A layout from (name, kind, size for bytes, meaning) rows laid out back to back."""
    fields, at = [], 0
    for name, kind, size, meaning in rows:
        size = size if kind == "bytes" else _SIZE[kind]
        fields.append(Field(name, at, size, kind, meaning))
        at += size
    return Layout(title, prefix, at, tuple(fields))


BLOB_HEADER = _layout("blob header (format version 3)", "FG_BLOB", [
    ("magic", "bytes", 4, '"FGSB"'),
    ("version", "u16", 0, "format version: 3"),
    ("header_size", "u16", 0, "160"),
    ("total_len", "u32", 0, "whole blob, trailer included"),
    ("abi_id", "u32", 0, "BaseAbi.abi_id of the base model (Q formats, features)"),
    ("seq", "u32", 0, "position of the blob in its release, 1..n_blobs"),
    ("security_counter", "u32", 0, "anti-rollback counter (release << 16 | local), the same for every blob of a release"),
    ("n_nodes", "u32", 0, "node words"),
    ("payload_len", "u32", 0, "node words, roots and layout tables in bytes"),
    ("n_trees", "u16", 0, ">= 1"),
    ("weight", "u16", 0, ">= 1"),
    ("leaf_min", "i16", 0, "lowest leaf value (leaf Q format)"),
    ("leaf_max", "i16", 0, "highest leaf value"),
    ("max_depth", "u8", 0, "deepest tree (a lone leaf has depth 0)"),
    ("n_features", "u8", 0, "= the base model's"),
    ("sig_kind", "u8", 0, "1 Ed25519 (clinic), 2 device-local MAC, 0 unsigned (dev builds only)"),
    ("flags", "u8", 0, "bit 0: self-tests present (others 0)"),
    ("n_tests", "u16", 0, "self-test vectors (>= 1 when signed)"),
    ("layout", "u8", 0, "node layout: 0 pre-order, 1 pair, 2 heap (+ pair trees)"),
    ("band", "u8", 0, "speed band fitted on: 0 any, 1 comfortable, 2 fast"),
    ("tests_len", "u32", 0, "self-test bytes: pad4(2 n_tests n_features) + 4 n_tests"),
    ("layout_info", "u32", 0, "layout 2: n_heap | heap_depth << 16 (top byte 0); else 0"),
    ("key_id", "bytes", 8, "kind 1: first 8 bytes of the signing key; kind 2: the board key's id; 0 unsigned"),
    ("base_id", "bytes", 32, "identity of the base model (base_identity)"),
    ("device_id", "bytes", 16, "the unit the blob is for (its provisioning record's device id)"),
    ("device_class", "u32", 0, "0: any class, else the unit's provisioned device class"),
    ("n_blobs", "u16", 0, "blobs in the release (its manifest: count)"),
    ("reserved", "u16", 0, "0"),
    ("origin_key_id", "bytes", 8, "kind 2 carrying a clinic segment: the clinic key that signed it; else 0"),
    ("prev_sig", "bytes", 32, "first 32 bytes of the previous blob's signature / MAC (seq 1: 0): the release chain"),
])

PROVISION = _layout("provisioning record", "FG_PROV", [
    ("magic", "bytes", 4, '"FGPR"'),
    ("version", "u16", 0, "1"),
    ("size", "u16", 0, "96"),
    ("device_class", "u32", 0, "device class of the unit (hardware revision; 0: none)"),
    ("flags", "u32", 0, "0"),
    ("device_id", "bytes", 16, "the unit's id (not 0): every update names it"),
    ("board_key", "bytes", 32, "the unit's secret MAC key (sig_kind 2 blobs)"),
    ("reserved", "bytes", 28, "0"),
    ("crc", "u32", 0, "CRC-32 of bytes [0, 92)"),
])

KEYSET_MAX = 4  # keys the device trusts at once (active or revoked slots)
ROTATION_MAX_REVOKE = KEYSET_MAX - 1

ROTATION = _layout("key-rotation record", "FG_ROT", [
    ("magic", "bytes", 4, '"FGRR"'),
    ("version", "u16", 0, "1"),
    ("size", "u16", 0, "228"),
    ("epoch", "u32", 0, "key-set epoch after the rotation (> the device's)"),
    ("n_revoke", "u8", 0, f"key ids in revoke (0..{ROTATION_MAX_REVOKE})"),
    ("reserved", "bytes", 3, "0"),
    ("device_id", "bytes", 16, "the unit the rotation is for"),
    ("new_key", "bytes", 32, "Ed25519 key added to the set"),
    ("signer_key_id", "bytes", 8, "id of the active key that signed the rotation"),
    ("revoke", "bytes", 8 * ROTATION_MAX_REVOKE, "ids of the active keys revoked (n_revoke of them, rest 0)"),
    ("signer_sig", "bytes", 64, "Ed25519 signature of bytes [0, 96) by the signer"),
    ("new_sig", "bytes", 64, "Ed25519 signature of bytes [0, 96) by new_key (possession of the new key)"),
    ("crc", "u32", 0, "CRC-32 of bytes [0, 224)"),
])
ROTATION_SIGNED_BYTES = ROTATION.offset("signer_sig")

COMMIT_RECORD = _layout("A/B commit record", "FG_AB_REC", [
    ("magic", "u32", 0, '"FGCR" read as a little-endian uint32'),
    ("seq", "u32", 0, "record sequence number (commit and key-set records share it)"),
    ("image_len", "u32", 0, "bytes of the image in the slot"),
    ("image_crc", "u32", 0, "CRC-32 of the image"),
    ("slot", "u8", 0, "0 or 1"),
    ("state", "u8", 0, "1 TEST, 2 CONFIRMED, 3 ERASED (older records of the slot are void)"),
    ("n_blobs", "u16", 0, "blobs of the image"),
    ("security_counter", "u32", 0, "of every blob of the image"),
    ("reserved", "u32", 0, "0"),
    ("crc", "u32", 0, "CRC-32 of bytes [0, 28)"),
])

KEYSET_RECORD = _layout("A/B key-set record", "FG_AB_KS", [
    ("magic", "u32", 0, '"FGKS" read as a little-endian uint32'),
    ("seq", "u32", 0, "record sequence number"),
    ("epoch", "u32", 0, "key-set epoch (0: the trust header's root key alone)"),
    ("states", "bytes", KEYSET_MAX, "per key slot: 0 empty, 1 active, 2 revoked"),
    ("reserved", "bytes", 12, "0"),
    ("crc", "u32", 0, "CRC-32 of bytes [0, 28) and [32, 160)"),
    ("keys", "bytes", 32 * KEYSET_MAX, "the Ed25519 keys of the slots (empty slot: 0)"),
])

OTP_FLOOR_ENTRY = _layout("OTP floor entry", "FG_AB_OTP", [
    ("counter", "u32", 0, "a confirmed release's security counter (low half 0)"),
    ("check", "u32", 0, "~counter (a torn entry does not match)"),
])

LATCH_RECORD = _layout("safety latch record", "FG_LATCH_REC", [
    ("magic", "u32", 0, '"FGLT" read as a little-endian uint32'),
    ("seq", "u32", 0, "record sequence number (the newest valid record is the latch's state)"),
    ("state", "u32", 0, "1 SET (latched), 2 CLEARED (the clinic's reset)"),
    ("cause", "u32", 0, "FG_CAUSE_* bits of the fallback (fg_control.h); 0 when cleared"),
    ("reserved", "bytes", 12, "0"),
    ("crc", "u32", 0, "CRC-32 of bytes [0, 28)"),
])

CLINIC_COMMAND = _layout("clinic command (the bytes the clinic signs)", "FG_CLINIC_MSG", [
    ("magic", "u32", 0, '"FGCK" read as a little-endian uint32'),
    ("kind", "u32", 0, "1 reset the safety latch, 2 confirm the running device-fitted trial"),
    ("base_id", "bytes", 32, "identity of the device's base model (base_identity)"),
    ("key_id", "bytes", 8, "the unit the command is for: the id of its board key (fg_blob_local_key_id)"),
    ("a", "u32", 0, "reset: the latch record's seq; confirm: the trial image's security counter"),
    ("b", "u32", 0, "reset: the latch record's cause; confirm: the trial image's CRC-32"),
])


class Status(IntEnum):
    """Loader status codes; values and names equal ``fg_status_t`` / ``fg_status_str`` in C."""

    OK = 0
    NULL = 1
    LENGTH = 2
    MAGIC = 3
    VERSION = 4
    ABI = 5
    CRC = 6
    SIGNATURE = 7
    ROOT = 8
    CHILD = 9
    FEATURE = 10
    DEPTH = 11
    LEAF = 12
    OVERFLOW = 13
    BUDGET = 14
    WEIGHT = 15
    SELFTEST = 16
    FLASH = 17
    STATE = 18
    KEY = 19
    BASE = 20
    ROLLBACK = 21
    UNSIGNED = 22
    BANK = 23
    DEVICE = 24
    RELEASE = 25
    REVOKED = 26
    KEYSET = 27
    PROVISION = 28
    RANGE = 29


class BlobError(ModelFormatError):
    """Bytes the device refuses; ``status`` is the first failed check (the same code as the C side)."""

    def __init__(self, status: Status, message: str) -> None:
        super().__init__(f"{status.name}: {message}")
        self.status = status


def fail(status: Status, message: str) -> None:
    """Raise :class:`BlobError`."""
    raise BlobError(status, message)


STATUS_MEANINGS = {
    Status.OK: "success",
    Status.NULL: "a required pointer is NULL, or the blob is not 4-byte aligned",
    Status.LENGTH: "buffer too short / length fields inconsistent",
    Status.MAGIC: "not a forestgen blob or record",
    Status.VERSION: "unsupported format version, field or flag",
    Status.ABI: "built for other input/leaf Q formats or feature set",
    Status.CRC: "CRC-32 mismatch (corrupt bytes)",
    Status.SIGNATURE: "Ed25519 signature or device MAC invalid: forged or altered (strict rules)",
    Status.ROOT: "a root index outside nodes[]",
    Status.CHILD: "a child offset outside its tree, backwards or shared",
    Status.FEATURE: "a feature index >= n_features",
    Status.DEPTH: "a tree deeper than allowed",
    Status.LEAF: "a leaf value outside the declared range",
    Status.OVERFLOW: "the int32 accumulator bound would not hold",
    Status.BUDGET: "memory / tree / node budget exceeded",
    Status.WEIGHT: "weight == 0 or n_trees == 0",
    Status.SELFTEST: "self-tests missing (signed blob) or not reproduced",
    Status.FLASH: "flash erase/program failed",
    Status.STATE: "operation not allowed in the current state",
    Status.KEY: "signed with a key the device does not trust",
    Status.BASE: "segment made for another base model",
    Status.ROLLBACK: "security counter or key epoch not above the device's",
    Status.UNSIGNED: "unsigned blob (accepted only with -DFG_ALLOW_UNSIGNED_DEV)",
    Status.BANK: "erase refused: the tick reads that flash bank (it would stall)",
    Status.DEVICE: "made for another unit or device class (or the unit is not provisioned)",
    Status.RELEASE: "not a whole release: a prefix, a mix or a reordering of its blobs",
    Status.REVOKED: "signed with (or carrying a segment of) a revoked key",
    Status.KEYSET: "key rotation refused: bad new key, unknown key to revoke, or no free key slot",
    Status.PROVISION: "no valid provisioning record (device id, board key)",
    Status.RANGE: "an argument outside its range (a conversion's den or Q format)",
}


# ------------------------------------------------------------------------------- the C blocks

_BEGIN = "/* BEGIN GENERATED {} (forestgen.update.wireformat: python -m forestgen.update.wireformat --write) */"
_END = "/* END GENERATED {} */"
_MD_BEGIN = "<!-- BEGIN GENERATED {} (python -m forestgen.update.wireformat --write) -->"
_MD_END = "<!-- END GENERATED {} -->"


def status_block() -> str:
    lines = ["typedef int32_t fg_status_t;", "#define FG_OK ((fg_status_t)0)"]
    for s in list(Status)[1:]:
        lines.append(f"#define FG_ERR_{s.name} ((fg_status_t){int(s)}) /* {STATUS_MEANINGS[s]} */")
    lines.append(f"#define FG_STATUS_COUNT {len(Status)}u")
    names = ", ".join(f'"{"OK" if s == Status.OK else "ERR_" + s.name}"' for s in Status)
    lines += ["", '/* Name of a status code ("OK", "ERR_CRC", ...; "ERR_UNKNOWN" for any other value). */',
              "static inline const char *fg_status_str(fg_status_t st)", "{",
              "    static const char *const names[FG_STATUS_COUNT] = {", *_wrap(names, 8), "    };",
              '    return (st >= 0 && (uint32_t)st < FG_STATUS_COUNT) ? names[(uint32_t)st] : "ERR_UNKNOWN";', "}"]
    return "\n".join(lines)


def _wrap(text: str, indent: int, width: int = 112) -> list[str]:
    out, line = [], ""
    for word in text.split(" "):
        if line and len(line) + 1 + len(word) + indent > width:
            out.append(" " * indent + line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    return out + ([" " * indent + line] if line else [])


def blob_block() -> str:
    """Offsets of the blob header, the decoded header struct and its reader, the provisioning and rotation
    records' offsets."""
    h = BLOB_HEADER
    nums = [f for f in h.fields if f.kind != "bytes" and f.name not in ("reserved",)]
    lines = h.c_macros() + ["", "/* The numeric header fields (fg_blob_header_read; meaningful after validation). */",
                            "typedef struct {"]
    for kind in ("u32", "u16", "i16", "u8"):
        group = [f.name for f in nums if f.kind == kind]
        lines.append(f"    {_CTYPE[kind]} {', '.join(group)};")
    lines += ["} fg_blob_header_t;", "",
              f"/* Decode the numeric header fields of a blob of at least {h.size} bytes (no checks). */",
              "static inline void fg_blob_header_read(const uint8_t *p, fg_blob_header_t *h)", "{"]
    for f in nums:
        off = f"p + FG_BLOB_OFF_{f.name.upper()}"
        read = {"u8": f"p[FG_BLOB_OFF_{f.name.upper()}]", "u16": f"fg_le16_read({off})", "u32": f"fg_le32_read({off})",
                "i16": f"fg_s16_from_u16(fg_le16_read({off}))"}[f.kind]
        lines.append(f"    h->{f.name} = {read};")
    lines += ["}", ""] + PROVISION.c_macros() + [""] + ROTATION.c_macros() + [
        f"#define FG_ROT_SIGNED_BYTES {ROTATION_SIGNED_BYTES}u /* the bytes both signatures cover */",
        f"#define FG_KEYSET_MAX {KEYSET_MAX}u /* keys the device trusts at once (active or revoked) */",
        f"#define FG_ROT_MAX_REVOKE {ROTATION_MAX_REVOKE}u"]
    return "\n".join(lines)


def ab_block() -> str:
    return "\n".join(COMMIT_RECORD.c_macros() + [""] + KEYSET_RECORD.c_macros() + [""] + OTP_FLOOR_ENTRY.c_macros())


def latch_block() -> str:
    """The latch record's and the clinic command's offsets (firmware_sim/ab/fg_latch.h)."""
    return "\n".join(LATCH_RECORD.c_macros() + [""] + CLINIC_COMMAND.c_macros())


def docs_block() -> str:
    """The header listing of docs/blob-format.md."""
    rows = [f"{f.offset:<7} {f.size:<4} {f.kind:<6} {f.name:<18} {f.meaning}" for f in BLOB_HEADER.fields]
    return "\n".join(["```", "offset  size kind   field              meaning", *rows, "```"])


BLOCKS = {  # (file relative to the checkout, block name) -> generator
    ("templates/runtime/fg_runtime.h", "status"): status_block,
    ("templates/runtime/fg_segment.h", "formats"): blob_block,
    ("firmware_sim/ab/fg_ab.h", "records"): ab_block,
    ("firmware_sim/ab/fg_latch.h", "records"): latch_block,
    ("docs/blob-format.md", "header"): docs_block,
}


def _markers(path: str, name: str) -> tuple[str, str]:
    return (_MD_BEGIN, _MD_END) if path.endswith(".md") else (_BEGIN, _END)


def splice(text: str, path: str, name: str, body: str) -> str:
    """``text`` with the block ``name`` replaced by ``body`` (ValueError if the markers are missing)."""
    begin, end = (m.format(name) for m in _markers(path, name))
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"{path}: no generated block {name!r}")
    return text[: i + len(begin)] + "\n" + body + "\n" + text[j:]


def stale_blocks(root: Path = REPO_DIR) -> list[str]:
    """The ``file:block`` names whose text differs from their table (empty: all current)."""
    out = []
    for (path, name), make in BLOCKS.items():
        text = (root / path).read_text(encoding="utf-8")
        if splice(text, path, name, make()) != text:
            out.append(f"{path}:{name}")
    return out


def write_blocks(root: Path = REPO_DIR) -> list[str]:
    """Rewrite every generated block from its table; returns the files changed."""
    changed = []
    for (path, name), make in BLOCKS.items():
        p = root / path
        text = p.read_text(encoding="utf-8")
        new = splice(text, path, name, make())
        if new != text:
            p.write_text(new, encoding="utf-8")
            changed.append(path)
    return changed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="check (default) or rewrite the C blocks generated from the layouts")
    ap.add_argument("--write", action="store_true", help="rewrite the generated blocks in the checkout")
    args = ap.parse_args(argv)
    if args.write:
        print("\n".join(write_blocks()) or "all generated blocks are current")
        return 0
    stale = stale_blocks()
    print("\n".join(f"stale: {s}" for s in stale) or "all generated blocks are current")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
