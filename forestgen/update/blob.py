"""Runtime model-update blobs: one update segment as a signed, self-checking binary (docs/blob-format.md).

:func:`write_segment_blob` packs a segment (the node words and roots the C runtime walks), its
self-test vectors, the security counter, base identity, the unit it is for and its place in its
release, an Ed25519 signature (:mod:`forestgen.update.signing`) and the CRC-32 trailer;
:func:`blob_files` writes a whole release. :func:`validate_blob` is the Python mirror of the C loader
``fg_segment_validate()`` (``templates/runtime/fg_segment.h``), :func:`validate_image` of the A/B
layer's image check: same checks, same order, same :class:`Status` codes, so the first failure
reported by both is identical for any input bytes. The header layout is
:data:`forestgen.update.wireformat.BLOB_HEADER`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.errors import ExportError
from ..core.limits import LoaderLimits
from ..core.outputs import write_atomic
from ..fixed.fixedpoint import FixedPointForest, FixedSegment
from ..fixed.nodeword import PREORDER, SegmentTables, decode_nodes
from .bloblayout import canonical, check_layout, heap_fields_bad, pack_tables, payload_length
from .keyset import KeySet
from .signing import SIGNATURE_SIZE, SigningKey, verify
from .wireformat import BLOB_HEADER, BlobError, Status, fail

__all__ = ["BlobError", "Status"]  # re-exported: defined with the layouts (forestgen.update.wireformat)

MAGIC = b"FGSB"
FORMAT_VERSION = 3
HEADER_SIZE = BLOB_HEADER.size
CRC_SIZE = 4
SIG_SIZE = SIGNATURE_SIZE
SIG_NONE = 0  # unsigned: accepted only by loaders built with -DFG_ALLOW_UNSIGNED_DEV
SIG_ED25519 = 1
SIG_LOCAL = 2  # device-local: keyed BLAKE2b-512 MAC under the board's secret key (docs/personalise.md)
LOCAL_KEY_SIZE = 32
# Security counter = release << 16 | local: the clinic's releases own the high half (local = 0), the
# device's own fits count in the low half under the running release, so a clinic release always
# outranks every local fit of the releases before it (docs/blob-format.md "Security counter").
COUNTER_LOCAL_BITS = 16
COUNTER_LOCAL_MASK = (1 << COUNTER_LOCAL_BITS) - 1
MAX_RELEASE = 0xFFFF
BANDS = {"": 0, "any": 0, "comfortable": 1, "fast": 2}  # header byte 47: speed band of the segment
BAND_NAMES = {0: "any", 1: "comfortable", 2: "fast"}
BASE_ID_SIZE = 32
DEVICE_ID_SIZE = 16
LINK_SIZE = 32  # prev_sig: the first half of the previous blob's signature / MAC
FLAG_SELFTEST = 0x01
MAX_FEATURES = 16
LOADER_MAX_DEPTH = 16  # FG_SEGMENT_MAX_DEPTH in fg_segment.h (size of the validator's stack)
INT32_MAX = 0x7FFFFFFF

HEADER_OFFSETS = {f.name: f.offset for f in BLOB_HEADER.fields}


@dataclass(frozen=True)
class BaseAbi:
    """What an update segment must agree on with the base model it extends.

    ``abi_id`` binds the input Q formats, the leaf Q format and the feature set; a blob built
    for another base model (other scaling or features) is refused with ``Status.ABI``.
    """

    n_features: int
    input_frac_bits: tuple[int, ...]
    leaf_frac_bits: int
    feature_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not 1 <= self.n_features <= MAX_FEATURES:
            raise ExportError(f"n_features must be in 1..{MAX_FEATURES}, got {self.n_features}")
        if len(self.input_frac_bits) != self.n_features:
            raise ExportError("input_frac_bits needs one entry per feature")
        if self.feature_names and len(self.feature_names) != self.n_features:
            raise ExportError("feature_names needs one entry per feature (or none)")

    @property
    def text(self) -> str:
        """Canonical text of the fields (hashed into ``abi_id`` and the base identity)."""
        return "fgabi1|{}|{}|{}|{}".format(
            self.n_features,
            ",".join(str(int(b)) for b in self.input_frac_bits),
            int(self.leaf_frac_bits),
            ",".join(self.feature_names),
        )

    @property
    def abi_id(self) -> int:
        """First 4 bytes (little-endian) of SHA-256 over :attr:`text`."""
        return int.from_bytes(hashlib.sha256(self.text.encode()).digest()[:4], "little")

    @classmethod
    def from_forest(cls, forest: Any, feature_names: Sequence[str] | None = None) -> "BaseAbi":
        """ABI of a quantized forest (``forestgen.fixed.fixedpoint`` result or any object alike)."""
        bits = np.atleast_1d(np.asarray(forest.input_frac_bits, dtype=np.int64))
        n_features = int(getattr(forest, "n_features", bits.shape[0]))
        if bits.shape[0] == 1 and n_features > 1:
            bits = np.repeat(bits, n_features)
        names = feature_names if feature_names is not None else getattr(forest, "feature_names", ())
        return cls(n_features, tuple(int(b) for b in bits), int(forest.leaf_frac_bits), tuple(names or ()))


def base_identity(base_segments: Sequence[Any], base_abi: BaseAbi) -> bytes:
    """32-byte identity of a base model: SHA-256 of its ABI text (input and leaf Q formats, features)
    and, per base segment, weight, tree and node counts, node words and roots (little-endian).
    Bound into every blob's signed header; ``NAME_BASE_ID`` in the exported ``NAME_trust.h``."""
    h = hashlib.sha256(b"fgbase2|" + base_abi.text.encode() + b"|")
    for s in base_segments:
        nodes = np.ascontiguousarray(s.nodes, dtype="<u4")
        roots = np.ascontiguousarray(s.roots, dtype="<u4")
        h.update(struct.pack("<III", int(s.weight), int(s.n_trees), nodes.shape[0]))
        h.update(nodes.tobytes())
        h.update(roots.tobytes())
    return h.digest()


@dataclass(frozen=True)
class Trust:
    """What the device trusts beyond the ABI (``fg_abi_t``: the root ``public_key`` or the ``keyset``,
    ``base_id``, ``min_security_counter``, the unit's ``device_id`` / ``device_class`` and board key
    ``local_key`` from its provisioning record; ``allow_unsigned`` = a loader built with
    -DFG_ALLOW_UNSIGNED_DEV). ``verify=False`` skips signature, base, device and counter checks
    (inspection of a blob's structure)."""

    public_key: bytes | None = None
    base_id: bytes | None = None
    min_counter: int = 0
    allow_unsigned: bool = False
    verify: bool = True
    local_key: bytes | None = None  # the board's secret for sig_kind 2 (fg_abi_t.local_key)
    device_id: bytes | None = None  # the unit's 16-byte id (None: not provisioned, every blob is DEVICE)
    device_class: int = 0
    keyset: KeySet | None = None  # the trusted key set (None: public_key alone, fg_keyset_root)
    check_seal: bool = True  # False: skip the signature / MAC step alone (inspect without the key)

    @property
    def keys(self) -> KeySet:
        return self.keyset if self.keyset is not None else KeySet.root(self.public_key)


def local_key_id(key: bytes) -> bytes:
    """Key id of a device-local key: BLAKE2b-512 keyed with it over ``b"fgkeyid1"``, first 8 bytes
    (``fg_blob_local_key_id``)."""
    return hashlib.blake2b(b"fgkeyid1", key=_local_key(key), digest_size=64).digest()[:8]


def local_mac(key: bytes, message: bytes) -> bytes:
    """The 64-byte MAC of a local blob: keyed BLAKE2b-512 (Monocypher ``crypto_blake2b_keyed``)."""
    return hashlib.blake2b(bytes(message), key=_local_key(key), digest_size=64).digest()


def _local_key(key: bytes) -> bytes:
    key = bytes(key)
    if len(key) != LOCAL_KEY_SIZE:
        raise ExportError(f"a device-local key is {LOCAL_KEY_SIZE} bytes, got {len(key)}")
    return key


def link(blob: bytes) -> bytes:
    """``fg_blob_link``: the 32 bytes the next blob of a release names this one by (its ``prev_sig``)."""
    if blob[HEADER_OFFSETS["sig_kind"]] == SIG_NONE:
        return bytes(blob[-CRC_SIZE:]).ljust(LINK_SIZE, b"\0")
    return bytes(blob[-CRC_SIZE - SIG_SIZE : -CRC_SIZE - SIG_SIZE + LINK_SIZE])


def seal_local(blob: bytes, key: bytes) -> bytes:
    """Mirror of ``fg_blob_local_seal``: key id, MAC of ``[0, len-68)`` and CRC of a sig_kind-2 blob."""
    b = bytearray(blob)
    b[HEADER_OFFSETS["key_id"] : HEADER_OFFSETS["key_id"] + 8] = local_key_id(key)
    end = len(b) - CRC_SIZE - SIG_SIZE
    b[end : end + SIG_SIZE] = local_mac(key, bytes(b[:end]))
    b[-CRC_SIZE:] = struct.pack("<I", zlib.crc32(bytes(b[:-CRC_SIZE])))
    return bytes(b)


@dataclass(frozen=True)
class Totals:
    """Running totals of the active forest: trees, ``W`` and ``Σ weight·n_trees·max|leaf|``."""

    n_trees: int = 0
    total_weight: int = 0
    leaf_mass: int = 0

    @classmethod
    def of_segments(cls, segments: Sequence[Any]) -> "Totals":
        """Totals of already-trusted segments (e.g. the compiled-in base forest)."""
        t = cls()
        for s in segments:
            r, _, v = decode_nodes(s.nodes)
            leaves = v[r == 0]
            m = int(np.abs(leaves).max(initial=0))
            t = cls(t.n_trees + int(s.n_trees), t.total_weight + int(s.weight) * int(s.n_trees),
                    t.leaf_mass + int(s.weight) * int(s.n_trees) * m)
        return t


@dataclass(frozen=True)
class BlobInfo:
    """A validated blob: header fields, the segment arrays, self-tests and the new totals."""

    header: dict[str, Any]
    nodes: np.ndarray  # uint32 node words
    roots: np.ndarray  # uint32
    tests_x: np.ndarray  # int16 (n_tests, n_features)
    tests_y: np.ndarray  # int32 (n_tests,)
    totals: Totals  # after adding this segment
    sizes: dict[str, int] = field(default_factory=dict)
    tables: SegmentTables | None = None  # the pair/heap tables as carried (None: pre-order words)

    @property
    def seq(self) -> int:
        return int(self.header["seq"])

    @property
    def security_counter(self) -> int:
        return int(self.header["security_counter"])

    @property
    def signed(self) -> bool:
        return self.header["sig_kind"] == SIG_ED25519

    @property
    def n_blobs(self) -> int:
        return int(self.header["n_blobs"])

    @property
    def n_trees(self) -> int:
        return int(self.header["n_trees"])

    @property
    def weight(self) -> int:
        return int(self.header["weight"])

    @property
    def overhead(self) -> int:
        """Bytes beyond the node words and roots (header + self-tests + signature + CRC)."""
        return self.sizes["total"] - self.sizes["payload"]


def release_counter(release: int) -> int:
    """Security counter of the clinic's release number ``release`` (1..65535): ``release << 16``."""
    if not 1 <= int(release) <= MAX_RELEASE:
        raise ValueError(f"release must be in 1..{MAX_RELEASE}, got {release}")
    return int(release) << COUNTER_LOCAL_BITS


def _pad4(n: int) -> int:
    return (n + 3) & ~3


def tests_length(n_tests: int, n_features: int) -> int:
    """Bytes of the self-test section: int16 inputs (padded to 4) then int32 outputs."""
    return _pad4(2 * n_features * n_tests) + 4 * n_tests


def reseal(blob: bytes, key: SigningKey | None = None) -> bytes:
    """Recompute the signature (with ``key``, if the header asks for one) and the CRC-32 trailer.

    For tests and fuzzing: turns any edited blob into one whose integrity checks pass.
    """
    b = bytearray(blob)
    if key is not None and len(b) >= HEADER_SIZE + CRC_SIZE + SIG_SIZE and b[HEADER_OFFSETS["sig_kind"]] == SIG_ED25519:
        end = len(b) - CRC_SIZE - SIG_SIZE
        b[end : end + SIG_SIZE] = key.sign(bytes(b[:end]))
    if len(b) >= CRC_SIZE:
        b[-CRC_SIZE:] = struct.pack("<I", zlib.crc32(bytes(b[:-CRC_SIZE])))
    return bytes(b)


# ------------------------------------------------------------------------------------- writer


def tree_depths(nodes: np.ndarray, roots: np.ndarray) -> list[int]:
    """Depth of each pre-order tree (a lone leaf has depth 0); ExportError if malformed."""
    nodes = np.asarray(nodes, dtype=np.uint32).tolist()
    starts = [int(r) for r in np.asarray(roots).tolist()]
    out = []
    for start, end in zip(starts, starts[1:] + [len(nodes)]):
        i, d, maxd, stack = start, 0, 0, []
        while 0 <= i < end:
            maxd = max(maxd, d)
            r = nodes[i] >> 20
            if r:
                stack.append((i + r, d + 1))
                i, d = i + 1, d + 1
            elif stack and stack[-1][0] == i + 1:
                i, d = stack.pop()
            else:
                break
        if stack or i + 1 != end:
            raise ExportError(f"tree at node {start} is not a contiguous pre-order tree")
        out.append(maxd)
    return out


def write_segment_blob(
    segment: Any,
    base_abi: BaseAbi,
    seq: int,
    *,
    security_counter: int,
    base_id: bytes,
    key: SigningKey | None = None,
    tests_x: np.ndarray | None = None,
    tests_y: np.ndarray | None = None,
    max_depth: int | None = None,
    local_key: bytes | None = None,
    band: int = 0,
    tables: SegmentTables | None = None,
    device_id: bytes,
    device_class: int = 0,
    n_blobs: int = 1,
    prev_sig: bytes = bytes(LINK_SIZE),
    origin_key_id: bytes = bytes(8),
) -> bytes:
    """Pack one segment (``nodes``, ``roots``, ``n_trees``, ``weight``) as a blob (bytes).

    ``seq`` is the segment's position in its release of ``n_blobs`` blobs (1..n_blobs; ``prev_sig`` = the
    :func:`link` of the blob before it, zero for the first), ``security_counter`` (>= 1) the
    anti-rollback counter, ``base_id`` the :func:`base_identity` of the base it extends, ``device_id``
    (16 bytes) the unit it is for and ``device_class`` (0: any) its class. With
    ``key`` the blob is signed (and must carry self-tests); without, it is an unsigned dev blob.
    ``tests_x`` (int16, n × n_features) and ``tests_y`` (int32, n) are the self-test vectors of
    the whole model after activation. With ``local_key`` instead of ``key`` it is a device-local
    blob (sig_kind 2, MAC'd with that board secret, as the device's ``fg_blob_local_seal``);
    ``band`` (0 any, 1 comfortable, 2 fast) is the speed band it was fitted on. ``tables`` (the
    segment's C tables, ``FixedPointForest.tables[k]``) carries them in their pair or heap layout
    instead of the pre-order words. The result is checked with :func:`validate_blob`.
    """
    nodes = np.ascontiguousarray(segment.nodes, dtype="<u4")
    roots = np.ascontiguousarray(segment.roots, dtype="<u4")
    n_trees, weight = int(segment.n_trees), int(segment.weight)
    if roots.shape[0] != n_trees or n_trees == 0 or not 1 <= weight <= 0xFFFF or n_trees > 0xFFFF:
        raise ExportError("segment needs 1..65535 trees, one root each, and a weight in 1..65535")
    if not 1 <= int(security_counter) <= 0xFFFFFFFF:
        raise ExportError(f"security counter must be in 1..2^32-1, got {security_counter}")
    if len(bytes(base_id)) != BASE_ID_SIZE:
        raise ExportError(f"base identity must be {BASE_ID_SIZE} bytes (forestgen.update.blob.base_identity)")
    if len(bytes(device_id)) != DEVICE_ID_SIZE or not any(device_id):
        raise ExportError(f"a blob names its unit: device id of {DEVICE_ID_SIZE} bytes, not all zero "
                          "(forestgen provision prints it)")
    if not 1 <= int(seq) <= int(n_blobs) <= 0xFFFF or (int(seq) == 1) != (not any(prev_sig)) \
            or len(bytes(prev_sig)) != LINK_SIZE:
        raise ExportError(f"blob {seq} of a release of {n_blobs}: seq in 1..n_blobs, prev_sig the link of the blob before")
    depth = max(tree_depths(nodes, roots)) if max_depth is None else int(max_depth)
    r, _, v = decode_nodes(nodes)
    leaves = v[r == 0]
    tx, ty = _tests_arrays(tests_x, tests_y, base_abi.n_features)
    if key is not None and local_key is not None:
        raise ExportError("a blob is signed by the clinic's key or sealed by the device's key, not both")
    sealed = key is not None or local_key is not None
    if sealed and not ty.size:
        raise ExportError("a signed blob needs self-test vectors (the device refuses one without)")
    if int(band) not in BAND_NAMES:
        raise ExportError(f"band must be one of {sorted(BAND_NAMES)}, got {band}")
    kind = SIG_ED25519 if key is not None else SIG_LOCAL if local_key is not None else SIG_NONE
    tests = tx.astype("<i2").tobytes().ljust(_pad4(tx.size * 2), b"\0") + ty.astype("<i4").tobytes()
    trailer = CRC_SIZE + (SIG_SIZE if sealed else 0)
    payload, layout, layout_info, n_words = nodes.tobytes() + roots.tobytes(), 0, 0, nodes.shape[0]
    if tables is not None and tables.layout != PREORDER:
        payload, layout, layout_info = pack_tables(tables)
        n_words = int(tables.nodes.size)
    header = BLOB_HEADER.pack(
        magic=MAGIC, version=FORMAT_VERSION, header_size=HEADER_SIZE,
        total_len=HEADER_SIZE + len(payload) + len(tests) + trailer, abi_id=base_abi.abi_id, seq=int(seq),
        security_counter=int(security_counter), n_nodes=n_words, payload_len=len(payload), n_trees=n_trees,
        weight=weight, leaf_min=int(leaves.min()), leaf_max=int(leaves.max()), max_depth=depth,
        n_features=base_abi.n_features, sig_kind=kind, flags=FLAG_SELFTEST if ty.size else 0, n_tests=ty.size,
        layout=layout, band=int(band), tests_len=len(tests), layout_info=layout_info,
        key_id=bytes(8) if key is None else key.key_id, base_id=bytes(base_id), device_id=bytes(device_id),
        device_class=int(device_class), n_blobs=int(n_blobs), origin_key_id=bytes(origin_key_id),
        prev_sig=bytes(prev_sig),
    )
    raw = header + payload + tests + bytes(trailer)
    blob = seal_local(raw, local_key) if local_key is not None else reseal(raw, key)
    validate_blob(blob, base_abi, LoaderLimits(max_depth=LOADER_MAX_DEPTH, max_nodes=1 << 31, max_total_trees=1 << 31),
                  trust=Trust(None if key is None else key.public_key, bytes(base_id), allow_unsigned=True,
                              local_key=local_key, device_id=bytes(device_id), device_class=int(device_class),
                              verify=not any(origin_key_id)))
    return blob


def _tests_arrays(tests_x, tests_y, n_features: int) -> tuple[np.ndarray, np.ndarray]:
    if tests_x is None and tests_y is None:
        return np.zeros((0, n_features), np.int16), np.zeros(0, np.int32)
    tx = np.asarray(tests_x)
    ty = np.asarray(tests_y)
    if tx.ndim != 2 or tx.shape[1] != n_features or ty.shape != (tx.shape[0],) or tx.shape[0] > 0xFFFF:
        raise ExportError(f"self-tests need X of shape (n, {n_features}) and y of shape (n,), n <= 65535")
    if np.any(tx < -32768) or np.any(tx > 32767) or np.any(ty < -(2**31)) or np.any(ty > INT32_MAX):
        raise ExportError("self-test inputs must fit int16 and outputs int32")
    return tx.astype(np.int16), ty.astype(np.int32)


# ---------------------------------------------------------------------------------- validator


_fail = fail


def read_header(data: bytes) -> dict[str, Any]:
    """Header fields of ``data`` (no checks beyond its length)."""
    if len(data) < HEADER_SIZE:
        _fail(Status.LENGTH, f"{len(data)} bytes is shorter than the {HEADER_SIZE}-byte header")
    return BLOB_HEADER.unpack(data)


def _check_envelope(data: bytes, trust: Trust) -> dict[str, Any]:
    """Length, magic, version, CRC-32, field kinds and the signature (steps 2-10 of the C loader)."""
    n = len(data)
    if n < HEADER_SIZE + CRC_SIZE:
        _fail(Status.LENGTH, f"{n} bytes is shorter than header + CRC ({HEADER_SIZE + CRC_SIZE})")
    h = read_header(data)
    if h["magic"] != MAGIC:
        _fail(Status.MAGIC, f"magic is {h['magic']!r}, not {MAGIC!r}: not a forestgen segment blob")
    if h["version"] != FORMAT_VERSION:
        _fail(Status.VERSION, f"format version {h['version']} (this loader reads {FORMAT_VERSION})")
    if h["header_size"] != HEADER_SIZE or h["total_len"] != n:
        _fail(Status.LENGTH, f"blob is {n} bytes but its header says {h['total_len']} (truncated or padded?)")
    if zlib.crc32(data[:-CRC_SIZE]) != struct.unpack_from("<I", data, n - CRC_SIZE)[0]:
        _fail(Status.CRC, "CRC-32 mismatch: the blob is corrupt")
    if h["sig_kind"] not in (SIG_NONE, SIG_ED25519, SIG_LOCAL) or h["flags"] & ~FLAG_SELFTEST or h["layout"] > 2 \
            or (h["layout"] != 2 and h["layout_info"]) or h["layout_info"] >> 24 \
            or h["band"] not in BAND_NAMES or h["reserved"] or (h["sig_kind"] != SIG_LOCAL and any(h["origin_key_id"])):
        _fail(Status.VERSION, "unknown signature kind, flags, layout, band or non-zero reserved fields (newer format?)")
    if h["sig_kind"] == SIG_NONE:
        if trust.verify and not trust.allow_unsigned:
            _fail(Status.UNSIGNED, "unsigned blob: only a loader built with -DFG_ALLOW_UNSIGNED_DEV accepts it")
        return h
    if n < HEADER_SIZE + SIG_SIZE + CRC_SIZE:
        _fail(Status.LENGTH, "too short for a signature")
    if not trust.verify or not trust.check_seal:
        return h
    end = n - CRC_SIZE - SIG_SIZE
    if h["sig_kind"] == SIG_LOCAL:
        if trust.local_key is None or h["key_id"] != local_key_id(trust.local_key):
            _fail(Status.KEY, f"sealed by device key {h['key_id'].hex()}, this device's is "
                              f"{'none' if trust.local_key is None else local_key_id(trust.local_key).hex()}")
        if not hmac.compare_digest(local_mac(trust.local_key, data[:end]), data[end : end + SIG_SIZE]):
            _fail(Status.SIGNATURE, "device-local MAC does not verify: the blob was forged or altered")
        if any(h["origin_key_id"]):  # a clinic segment the device carried: its signer must still be trusted
            trust.keys.find(h["origin_key_id"])
        return h
    public_key = trust.keys.find(h["key_id"])
    if not verify(public_key, data[end : end + SIG_SIZE], data[:end]):
        _fail(Status.SIGNATURE, "Ed25519 signature does not verify (strict rules): the blob was forged or altered")
    return h


def _check_header(h: dict[str, Any], n: int, base_abi: BaseAbi, limits: LoaderLimits, totals: Totals,
                  trust: Trust) -> int:
    """ABI, base identity, counter, layout, budgets and the accumulator bound; returns the depth limit."""
    if h["abi_id"] != base_abi.abi_id or h["n_features"] != base_abi.n_features:
        _fail(Status.ABI, f"blob ABI {h['abi_id']:#010x}/{h['n_features']} features does not match the base "
                          f"model's {base_abi.abi_id:#010x}/{base_abi.n_features} (other Q formats or features)")
    if trust.verify and (trust.base_id is None or h["base_id"] != bytes(trust.base_id)):
        _fail(Status.BASE, f"made for base model {h['base_id'][:8].hex()}…, the device runs "
                           f"{'an unknown base' if trust.base_id is None else bytes(trust.base_id)[:8].hex() + '…'}")
    if trust.verify and (trust.device_id is None or not any(trust.device_id) or h["device_id"] != bytes(trust.device_id)
                         or h["device_class"] not in (0, trust.device_class)):
        _fail(Status.DEVICE, f"made for unit {h['device_id'].hex()} (class {h['device_class']}), this is "
                             + ("a unit without a provisioning record" if not trust.device_id else
                                f"{bytes(trust.device_id).hex()} (class {trust.device_class})"))
    if trust.verify and h["security_counter"] < max(1, trust.min_counter):
        _fail(Status.ROLLBACK, f"security counter {h['security_counter']} is below the lowest accepted "
                               f"{max(1, trust.min_counter)} (an older or already installed update)")
    if not 1 <= h["seq"] <= h["n_blobs"] or (h["seq"] == 1) != (not any(h["prev_sig"])):
        _fail(Status.RELEASE, f"blob {h['seq']} of {h['n_blobs']}: not a position of a release")
    if h["n_trees"] == 0 or h["weight"] == 0:
        _fail(Status.WEIGHT, "a segment needs n_trees >= 1 and weight >= 1")
    trailer = CRC_SIZE + (SIG_SIZE if h["sig_kind"] != SIG_NONE else 0)
    if (h["n_nodes"] < h["n_trees"] or heap_fields_bad(h) or h["payload_len"] != payload_length(h)
            or bool(h["flags"] & FLAG_SELFTEST) != (h["n_tests"] > 0)
            or h["tests_len"] != tests_length(h["n_tests"], h["n_features"])
            or HEADER_SIZE + h["payload_len"] + h["tests_len"] + trailer != n):
        _fail(Status.LENGTH, "section lengths in the header are inconsistent with the blob length")
    if h["sig_kind"] != SIG_NONE and h["n_tests"] == 0:
        _fail(Status.SELFTEST, "a signed blob must carry self-test vectors")
    depth_limit = min(limits.max_depth, LOADER_MAX_DEPTH)
    if h["max_depth"] > depth_limit:
        _fail(Status.DEPTH, f"declared depth {h['max_depth']} exceeds the loader's {depth_limit}")
    if h["leaf_min"] > h["leaf_max"]:
        _fail(Status.LEAF, "leaf_min > leaf_max")
    if h["n_nodes"] > limits.max_nodes or totals.n_trees + h["n_trees"] > limits.max_total_trees:
        _fail(Status.BUDGET, f"{h['n_nodes']} nodes / {totals.n_trees + h['n_trees']} trees exceed the budget "
                             f"({limits.max_nodes} nodes, {limits.max_total_trees} trees)")
    wn = h["weight"] * h["n_trees"]
    mass = totals.leaf_mass + wn * max(abs(h["leaf_min"]), abs(h["leaf_max"]))
    w_after = totals.total_weight + wn
    if 2 * mass + w_after > INT32_MAX or 2 * w_after > INT32_MAX:
        _fail(Status.OVERFLOW, f"2·Σ w·n·max|leaf| + W = {2 * mass + w_after} or 2·W = {2 * w_after} would exceed "
                               "INT32_MAX after adding this segment")
    return min(h["max_depth"], depth_limit)


def _check_roots(roots: np.ndarray, n_nodes: int) -> None:
    prev = -1
    for t, r in enumerate(roots.tolist()):
        if (t == 0 and r != 0) or r <= prev or r >= n_nodes:
            _fail(Status.ROOT, f"root {t} = {r} is not 0 / increasing / < {n_nodes}")
        prev = r


def _check_tree(fields: tuple[list[int], list[int], list[int]], start: int, end: int, h: dict[str, Any],
                depth_limit: int) -> None:
    """Pre-order shape, features, depth and leaf range of one tree (mirror of fg__tree_check);
    ``fields`` = the decoded (r, f, v) of every node word."""
    offsets, features, values = fields
    stack: list[tuple[int, int]] = []
    i, depth, nf = start, 0, h["n_features"]
    while True:
        r, f, v = offsets[i], features[i], values[i]
        if r:
            if f >= nf:
                _fail(Status.FEATURE, f"node {i}: feature {f} >= n_features {nf}")
            if depth >= depth_limit:
                _fail(Status.DEPTH, f"node {i}: tree deeper than {depth_limit}")
            if r < 2 or r >= end - i:
                _fail(Status.CHILD, f"node {i}: right child {i}+{r} is not inside its tree [{start}, {end})")
            stack.append((i + r, depth + 1))
            i, depth = i + 1, depth + 1
            continue
        if f:
            _fail(Status.FEATURE, f"node {i}: leaf with a non-zero feature field")
        if not h["leaf_min"] <= v <= h["leaf_max"]:
            _fail(Status.LEAF, f"node {i}: leaf {v} outside [{h['leaf_min']}, {h['leaf_max']}]")
        if not stack:
            if i + 1 != end:
                _fail(Status.CHILD, f"tree [{start}, {end}) ends at node {i}: unreachable nodes")
            return
        nxt, depth = stack.pop()
        if nxt != i + 1:
            _fail(Status.CHILD, f"node {i + 1}: expected the right child at {nxt} (shared or misplaced child)")
        i = nxt


def validate_blob(
    data: bytes, base_abi: "BaseAbi | AbiRef", limits: LoaderLimits = LoaderLimits(), totals: Totals = Totals(),
    trust: Trust = Trust(),
) -> BlobInfo:
    """Check ``data`` exactly as ``fg_segment_validate()`` does; raise :class:`BlobError` on the
    first failure, else return the parsed :class:`BlobInfo` (with ``totals`` after activation)."""
    data = bytes(data)
    h = _check_envelope(data, trust)
    depth_limit = _check_header(h, len(data), base_abi, limits, totals, trust)
    n_nodes, n_trees = h["n_nodes"], h["n_trees"]
    if h["layout"]:  # pair or heap tables (docs/blob-format.md, "Layouts"); BlobInfo holds the pre-order words
        tables = check_layout(data, h, depth_limit, lambda code, msg: _fail(Status[code], msg), HEADER_SIZE)
        return _info(data, h, *canonical(tables), totals, tables)
    words = np.frombuffer(data, dtype="<u4", count=n_nodes + n_trees, offset=HEADER_SIZE)
    nodes, roots = words[:n_nodes], words[n_nodes:]
    _check_roots(roots, n_nodes)
    fields = tuple(a.tolist() for a in decode_nodes(nodes))
    ends = roots[1:].tolist() + [n_nodes]
    for start, end in zip(roots.tolist(), ends):
        _check_tree(fields, start, end, h, depth_limit)
    return _info(data, h, nodes, roots, totals)


def _info(data: bytes, h: dict[str, Any], nodes: np.ndarray, roots: np.ndarray, totals: Totals,
          tables: SegmentTables | None = None) -> BlobInfo:
    nt, nf = h["n_tests"], h["n_features"]
    off = HEADER_SIZE + h["payload_len"]
    tx = np.frombuffer(data, dtype="<i2", count=nt * nf, offset=off).reshape(nt, nf)
    ty = np.frombuffer(data, dtype="<i4", count=nt, offset=off + _pad4(2 * nt * nf))
    wn = h["weight"] * h["n_trees"]
    after = Totals(totals.n_trees + h["n_trees"], totals.total_weight + wn,
                   totals.leaf_mass + wn * max(abs(h["leaf_min"]), abs(h["leaf_max"])))
    sizes = {"header": HEADER_SIZE, "payload": h["payload_len"], "tests": h["tests_len"],
             "integrity": len(data) - HEADER_SIZE - h["payload_len"] - h["tests_len"], "total": len(data)}
    return BlobInfo(h, nodes.astype(np.uint32), roots.astype(np.uint32), tx.astype(np.int16),
                    ty.astype(np.int32), after, sizes, tables)


def check_blob(data: bytes, base_abi: "BaseAbi | AbiRef", limits: LoaderLimits = LoaderLimits(),
               totals: Totals = Totals(), trust: Trust = Trust()) -> Status:
    """:func:`validate_blob` as a status code (``Status.OK`` when valid)."""
    try:
        validate_blob(data, base_abi, limits, totals, trust)
    except BlobError as exc:
        return exc.status
    return Status.OK


def read_blob(data: bytes) -> BlobInfo:
    """Parse and structurally validate a blob against the ABI it declares, without checking its
    signature, base identity or counter (for inspection: :func:`validate_blob` decides)."""
    unchecked = Trust(verify=False)
    h = _check_envelope(bytes(data), unchecked)
    if not 1 <= h["n_features"] <= MAX_FEATURES:
        _fail(Status.ABI, f"declared n_features {h['n_features']} is outside 1..{MAX_FEATURES}")
    return validate_blob(data, AbiRef(h["abi_id"], h["n_features"]),
                         LoaderLimits(max_depth=LOADER_MAX_DEPTH, max_nodes=1 << 32, max_total_trees=1 << 32),
                         trust=unchecked)


@dataclass(frozen=True)
class AbiRef:
    """Just the two numbers the loader compares (``fg_abi_t.abi_id`` and ``n_features``)."""

    abi_id: int
    n_features: int


def split_image(image: bytes) -> list[bytes]:
    """Split an update image (blobs back to back, as stored in an A/B slot) into its blobs."""
    out, off = [], 0
    while off < len(image):
        if len(image) - off < HEADER_SIZE + CRC_SIZE:
            _fail(Status.LENGTH, f"trailing {len(image) - off} bytes are not a blob")
        n = struct.unpack_from("<I", image, off + 8)[0]
        if n < HEADER_SIZE + CRC_SIZE or n > len(image) - off:
            _fail(Status.LENGTH, f"blob at offset {off} declares {n} bytes")
        out.append(bytes(image[off : off + n]))
        off += n
    return out


def validate_image(image: bytes, base_abi: "BaseAbi | AbiRef", limits: LoaderLimits, base_segments: Sequence[Any],
                   trust: Trust, *, selftest: bool = True) -> list[BlobInfo]:
    """Python mirror of the A/B layer's image check (``fg_ab_verify_step`` run to its verdict): every blob validated
    with running totals from the base, then the release rules (``Status.RELEASE``: blob j is seq j + 1
    of one release under one counter, naming blob j - 1 by its :func:`link`, and the image holds all
    ``n_blobs``), then each blob's self-tests on base + segments so far (``Status.SELFTEST``; needs a
    :class:`BaseAbi` with Q formats)."""
    totals = Totals.of_segments(base_segments)
    infos: list[BlobInfo] = []
    blobs = split_image(image)
    for j, blob in enumerate(blobs):
        info = validate_blob(blob, base_abi, limits, totals, trust)
        if info.seq != j + 1 or (infos and (info.n_blobs != infos[0].n_blobs
                                            or info.security_counter != infos[0].security_counter)):
            _fail(Status.RELEASE, f"blob {j + 1} of the image is blob {info.seq} of a release of {info.n_blobs} "
                                  f"(counter {info.security_counter}): not the release's blobs in order")
        if j and info.header["prev_sig"] != link(blobs[j - 1]):
            _fail(Status.RELEASE, f"blob {j + 1} names another predecessor: a mix of releases")
        infos.append(info)
        if selftest and info.tests_y.size:
            segs = [*base_segments, *(FixedSegment(i.nodes, i.roots, i.n_trees, i.weight) for i in infos)]
            forest = FixedPointForest.from_words(segs, base_abi.input_frac_bits, base_abi.leaf_frac_bits)
            if not np.array_equal(forest.predict_q(info.tests_x), info.tests_y):
                _fail(Status.SELFTEST, f"blob seq {info.seq}: its self-test vectors do not reproduce on this base")
        totals = info.totals
    if not infos or len(infos) != infos[-1].n_blobs:
        _fail(Status.RELEASE, f"the image holds {len(infos)} blob(s) of a release of "
                              f"{infos[-1].n_blobs if infos else '?'}: a prefix of the release")
    return infos


# ---------------------------------------------------------------------------------- exporting


def selftest_inputs(segments: Sequence[Any], n_features: int, n: int, seed: int = 0) -> np.ndarray:
    """int16 inputs that sit on and next to the thresholds the segments use (seeded)."""
    rng = np.random.default_rng(seed)
    X = rng.integers(-32768, 32768, size=(n, n_features)).astype(np.int64)
    for f in range(n_features):
        thr = []
        for s in segments:
            r, feat, v = decode_nodes(s.nodes)
            thr.append(v[(r != 0) & (feat == f)])
        cand = np.concatenate(thr + [np.zeros(1, np.int64)])
        pick = rng.integers(0, cand.shape[0], size=n)
        X[:, f] = np.clip(cand[pick] + rng.integers(-1, 2, size=n), -32768, 32767)
    return X.astype(np.int16)


def _prefix_forest(forest: Any, k: int) -> Any:
    """The forest with only its first ``k`` segments (base + updates 1..k-1)."""
    if k == len(forest.segments):
        return forest
    if hasattr(type(forest), "from_words"):  # forestgen.fixed.fixedpoint.FixedPointForest
        meta = {n: getattr(forest, n) for n in ("feature_names", "feature_units") if hasattr(forest, n)}
        return type(forest).from_words(list(forest.segments[:k]), forest.input_frac_bits,
                                       forest.leaf_frac_bits, **meta)
    if dataclasses.is_dataclass(forest):
        return dataclasses.replace(forest, segments=type(forest.segments)(forest.segments[:k]))
    raise ExportError("export_blobs needs a FixedPointForest (forestgen.fixed.fixedpoint) to build prefix models")


def blob_files(
    forest: Any,
    base_abi: BaseAbi | None = None,
    *,
    security_counter: int,
    device_id: bytes,
    device_class: int = 0,
    key: SigningKey | None = None,
    n_selftest: int = 8,
    seed: int = 0,
    prefix: str = "segment",
) -> dict[str, bytes]:
    """One release for unit ``device_id``: one blob per update segment of a quantized forest
    (segments[1:]; segment 0 is the compiled-in base) as ``{"<prefix>_<seq:04d>.fgsb": bytes}``, all
    under one ``security_counter``, chained (each names the one before it) and signed with ``key``
    (unsigned dev blobs without); blob ``k`` carries self-tests of the model base + updates 1..k,
    computed with ``forest.predict_q``. The device installs them only all together, in order."""
    base_abi = base_abi or BaseAbi.from_forest(forest)
    segments = list(forest.segments)
    if len(segments) < 2:
        raise ExportError("the forest has no update segments to export as blobs")
    if n_selftest < 1:
        raise ExportError("blobs need at least one self-test vector")
    base_id = base_identity(segments[:1], base_abi)
    files, prev = {}, bytes(LINK_SIZE)
    for k in range(1, len(segments)):
        X = selftest_inputs(segments[: k + 1], base_abi.n_features, n_selftest, seed + k)
        y = np.asarray(_prefix_forest(forest, k + 1).predict_q(X)).astype(np.int64).reshape(-1)
        tables = forest.tables[k] if hasattr(forest, "tables") else None  # the segment's layout (pair/heap)
        blob = write_segment_blob(segments[k], base_abi, k, security_counter=security_counter, base_id=base_id,
                                  key=key, tests_x=X, tests_y=y, tables=tables, device_id=device_id,
                                  device_class=device_class, n_blobs=len(segments) - 1, prev_sig=prev)
        files[f"{prefix}_{k:04d}.fgsb"] = blob
        prev = link(blob)
    return files


def export_blobs(forest: Any, out_dir: str | Path, base_abi: BaseAbi | None = None, **kwargs: Any) -> list[Path]:
    """Write :func:`blob_files` into ``out_dir`` (each file atomically); returns the paths."""
    files = blob_files(forest, base_abi, **kwargs)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"cannot create {out}: {exc.strerror}") from exc
    return [write_atomic(out / fname, data) for fname, data in files.items()]
