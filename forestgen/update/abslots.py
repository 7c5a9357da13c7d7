"""Host driver of the C update loader and A/B slots (``templates/runtime/fg_segment.h``,
``firmware_sim/ab/``), built with cffi: a simulated flash device with power cuts.

:class:`AbDevice` is one device: base model and root key compiled in, its provisioning record in a
dedicated area, two update slots, commit and key-set records in a simulated flash, optionally an
OTP area for the anti-rollback floor. ``install`` / ``confirm`` / ``rotate`` / ``boot`` call the
firmware code; ``power_cut_at`` makes the n-th flash operation the last one (the OTP area shares the
supply). :func:`c_validate` runs ``fg_segment_validate()``.
Two builds: the production loader, and ``dev=True`` (``-DFG_ALLOW_UNSIGNED_DEV``, accepts unsigned
blobs). Both compile Monocypher (``forestgen.core.paths.monocypher_dir``) for Ed25519.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache
from typing import Any, Callable, Sequence

import numpy as np

from ..core.cbuild import cffi_module
from ..core.errors import VerificationError
from ..core.paths import firmware_dir, monocypher_dir, runtime_dir
from .blob import HEADER_SIZE, AbiRef, BaseAbi, LoaderLimits, Status, Totals, Trust, base_identity
from .keyset import KeySet
from .provision import Provision
from .wireformat import CLINIC_COMMAND, COMMIT_RECORD, KEYSET_MAX, KEYSET_RECORD, OTP_FLOOR_ENTRY

AB_SOURCES = ("fg_ab.c", "fg_flash_sim.c", "fg_latch.c")
LOADER_HEADERS = ("fg_runtime.h", "fg_segment.h", "fg_sha512.h")
DEV_DEFINE = "FG_ALLOW_UNSIGNED_DEV"

CDEF_TYPES = """
typedef int32_t fg_status_t;
typedef struct { const uint32_t *nodes; const uint32_t *roots; uint32_t n_nodes; uint16_t n_trees;
                 uint16_t weight; uint8_t layout; uint8_t n_features; uint16_t n_heap;
                 const int16_t *leaves; uint32_t heap_depth; } fg_segment_t;
typedef struct { uint32_t epoch; uint8_t state[4]; uint8_t keys[4][32]; } fg_keyset_t;
typedef struct { uint32_t abi_id; uint32_t n_features; uint32_t max_depth; uint32_t max_nodes;
                 uint32_t max_total_trees; const uint8_t *public_key; const uint8_t *base_id;
                 uint32_t min_security_counter; const uint8_t *local_key; const fg_keyset_t *keyset;
                 const uint8_t *device_id; uint32_t device_class; } fg_abi_t;
typedef struct { uint32_t n_trees; uint32_t total_weight; uint32_t leaf_mass; } fg_totals_t;
typedef struct { uint64_t state[8]; ...; } fg_sha512_t;
typedef struct fg_flash_s { uint8_t *mem; uint32_t size; uint32_t sector_size; uint32_t prog_unit; uint32_t ops;
                 uint32_t cut_at; uint32_t tear_bytes; uint8_t dead; uint32_t bank_size;
                 uint32_t tick_banks; const volatile uint32_t *tick_hold; struct fg_flash_s *otp;
                 void (*on_op)(void *ctx, uint32_t addr, uint32_t erase); void *on_op_ctx;
                 struct fg_flash_s *power; const uint32_t *sectors; uint32_t n_sectors; uint32_t hw_status; } fg_flash_t;
typedef struct { uint32_t record[2]; uint32_t slot[2]; uint32_t slot_bytes; } fg_ab_map_t;
typedef struct { uint32_t magic, seq, image_len, image_crc; uint32_t slot, state, n_blobs;
                 uint32_t security_counter; } fg_ab_record_t;
typedef int... fg_ab_boot_t;
typedef struct { uint32_t n_base; uint32_t n_segs; fg_totals_t totals; fg_ab_record_t active;
                 uint32_t trial; uint32_t next_seq; fg_ab_boot_t boot; fg_status_t last_error;
                 uint32_t security_floor; fg_keyset_t keyset; uint32_t otp_floor; uint32_t boot_presigned;
                 uint32_t writes; ...; } fg_ab_t;
typedef struct { uint32_t steps; uint32_t phase; fg_status_t status; uint32_t presigned; ...; } fg_ab_verify_t;
typedef struct { uint32_t slot, pos, flushed, erased, hole, hole_len, open; fg_status_t status; ...; } fg_ab_stage_t;
typedef struct { uint32_t total_len, abi_id, seq, security_counter, n_nodes, payload_len, tests_len, layout_info,
                 device_class; uint16_t version, header_size, n_trees, weight, n_tests, n_blobs;
                 int16_t leaf_min, leaf_max; uint8_t max_depth, n_features, sig_kind, flags, layout, band;
                 } fg_blob_header_t;
typedef struct { fg_flash_t *flash; uint32_t seq, latched, cause; } fg_latch_t;
"""
CDEF_FUNCS = """
fg_status_t fg_segment_validate(const uint8_t *blob, uint32_t len, const fg_abi_t *abi, fg_totals_t *totals,
                                fg_segment_t *out);
fg_status_t fg_segment_selftest(const uint8_t *blob, const fg_segment_t *segs, uint32_t n_segs, uint32_t total_weight);
uint32_t fg_crc32_update(uint32_t crc, const uint8_t *p, uint32_t n);
void fg_sha512_init(fg_sha512_t *c);
void fg_sha512_update(fg_sha512_t *c, const uint8_t *p, uint32_t n);
void fg_sha512_final(fg_sha512_t *c, uint8_t digest[64]);
void fg_blob_local_seal(uint8_t *blob, uint32_t len, const uint8_t key[32]);
fg_status_t fg_ed25519_verify(const uint8_t sig[64], const uint8_t pub[32], const uint8_t *msg, uint32_t len);
const char *fg_status_str(fg_status_t st);
int sizeof_fg_status(void);
int32_t fg_forest_predict(const fg_segment_t *segs, uint32_t n_segs, uint32_t total_weight, const int16_t *x);
fg_status_t fg_ab_boot(fg_ab_t *ab, fg_flash_t *flash, uint32_t slot_sectors, const fg_abi_t *abi,
                       const fg_segment_t *base, uint32_t n_base);
fg_status_t fg_ab_boot_map(fg_ab_t *ab, fg_flash_t *flash, const fg_ab_map_t *map, const fg_abi_t *abi,
                           const fg_segment_t *base, uint32_t n_base);
fg_status_t fg_ab_install(fg_ab_t *ab, const uint8_t *image, uint32_t len);
fg_status_t fg_ab_confirm(fg_ab_t *ab);
fg_status_t fg_ab_rotate(fg_ab_t *ab, const uint8_t *rec, uint32_t len);
fg_status_t fg_keyset_apply(const fg_abi_t *abi, const uint8_t *rec, uint32_t len, fg_keyset_t *next);
fg_status_t fg_provision_read(const uint8_t *area, uint32_t len, fg_abi_t *abi);
uint32_t fg_ed25519_key_ok(const uint8_t pub[32]);
void fg_blob_header_read(const uint8_t *p, fg_blob_header_t *h);
fg_status_t fg_ab_stage_begin(fg_ab_t *ab, fg_ab_stage_t *s);
fg_status_t fg_ab_stage_write(fg_ab_t *ab, fg_ab_stage_t *s, const uint8_t *data, uint32_t n);
fg_status_t fg_ab_stage_reserve(fg_ab_t *ab, fg_ab_stage_t *s, uint32_t n);
fg_status_t fg_ab_stage_fill(fg_ab_t *ab, fg_ab_stage_t *s, uint32_t off, const uint8_t *data, uint32_t n);
fg_status_t fg_ab_stage_commit(fg_ab_t *ab, fg_ab_stage_t *s);
fg_status_t fg_ab_stage_verify(fg_ab_t *ab, fg_ab_stage_t *s, fg_ab_verify_t *v);
uint32_t fg_ab_verify_step(fg_ab_verify_t *v);
fg_status_t fg_ab_stage_finish(fg_ab_t *ab, fg_ab_stage_t *s, fg_ab_verify_t *v);
int32_t fg_ab_predict(const fg_ab_t *ab, const int16_t *x);
const uint8_t *fg_ab_active_image(const fg_ab_t *ab, uint32_t *len);
fg_status_t fg_latch_boot(fg_latch_t *l, fg_flash_t *flash);
fg_status_t fg_latch_set(fg_latch_t *l, uint32_t cause);
fg_status_t fg_latch_clear(fg_latch_t *l, const fg_abi_t *abi, const uint8_t sig[64]);
fg_status_t fg_latch_install(const fg_latch_t *l, fg_ab_t *ab, const uint8_t *image, uint32_t len);
fg_status_t fg_clinic_confirm(const fg_latch_t *l, fg_ab_t *ab, const uint8_t sig[64]);
void fg_clinic_message(const fg_abi_t *abi, uint32_t kind, uint32_t a, uint32_t b, uint8_t *msg);
fg_status_t fg_clinic_verify(const fg_abi_t *abi, uint32_t kind, uint32_t a, uint32_t b, const uint8_t sig[64]);
#define FG_AB_MAX_SEGS ...
#define FG_AB_NO_SLOT ...
#define FG_AB_STATE_TEST ...
#define FG_AB_STATE_CONFIRMED ...
"""


class BootKind(IntEnum):
    """How a boot chose its model (``fg_ab_boot_t``)."""

    BASE = 0
    CONFIRMED = 1
    ROLLBACK = 2
    FALLBACK = 3


@lru_cache(maxsize=4)
def load_lib(dev: bool = False, heap_only: bool = False, every_boot: bool = False) -> tuple[Any, Any]:
    """Build (once per source version, cached under ``build/``) and import the cffi module; ``dev``
    builds the loader with -DFG_ALLOW_UNSIGNED_DEV, ``heap_only`` with -DFG_WALK_HEAP_ONLY (the walk
    without pair and pre-order code: the loader refuses every blob that is not all heap trees),
    ``every_boot`` with -DFG_AB_VALIDATE_EVERY_BOOT (every signature verified at every boot, fg_ab.h)."""
    ab = firmware_dir() / "ab"
    mono = monocypher_dir()
    module = cffi_module("_fg_ab", c_cdef(CDEF_TYPES + CDEF_FUNCS),
                         '#include "fg_latch.h"\nint sizeof_fg_status(void) { return (int)sizeof(fg_status_t); }\n',
                         [ab / n for n in AB_SOURCES] + [mono / "monocypher.c"], [runtime_dir(), ab, mono],
                         kind="abslots", what="the C loader",
                         defines=([DEV_DEFINE] if dev else []) + (["FG_WALK_HEAP_ONLY"] if heap_only else [])
                         + (["FG_AB_VALIDATE_EVERY_BOOT"] if every_boot else []))
    _check_status_values(module.lib)
    return module.ffi, module.lib


def c_cdef(cdef: str) -> str:
    """``cdef`` plus the ``fg_status_t`` codes as cffi constants (checked against :class:`Status`)."""
    return cdef + "".join(f"static const int FG_{'OK' if s == Status.OK else 'ERR_' + s.name};\n" for s in Status)


def _check_status_values(lib: Any) -> None:
    for s in Status:
        c = getattr(lib, f"FG_{'OK' if s == Status.OK else 'ERR_' + s.name}")
        if c != int(s):
            raise VerificationError(f"fg_status_t {s.name} is {c} in C but {int(s)} in forestgen.update.blob.Status")


def c_keyset(ffi: Any, ks: KeySet) -> Any:
    """An ``fg_keyset_t`` holding ``ks``."""
    c = ffi.new("fg_keyset_t *")
    c.epoch = ks.epoch
    for k in range(KEYSET_MAX):
        c.state[k] = ks.states[k]
        ffi.memmove(c.keys[k], bytes(ks.keys[k]), 32)
    return c


def py_keyset(c: Any) -> KeySet:
    """The :class:`KeySet` of an ``fg_keyset_t``."""
    return KeySet(int(c.epoch), tuple(int(c.state[k]) for k in range(KEYSET_MAX)),
                  tuple(bytes(c.keys[k]) for k in range(KEYSET_MAX)))


class _CAbi:
    """An ``fg_abi_t`` and the key / base id / device buffers it points to (kept alive together)."""

    def __init__(self, ffi: Any, abi: Any, limits: LoaderLimits, trust: Trust) -> None:
        self.c = ffi.new("fg_abi_t *")
        self.c.abi_id, self.c.n_features, self.c.max_depth = abi.abi_id, abi.n_features, limits.max_depth
        self.c.max_nodes = min(limits.max_nodes, 0xFFFFFFFF)
        self.c.max_total_trees = min(limits.max_total_trees, 0xFFFFFFFF)
        self._key = ffi.new("uint8_t[32]", trust.public_key) if trust.public_key is not None else ffi.NULL
        self._base = ffi.new("uint8_t[32]", bytes(trust.base_id)) if trust.base_id is not None else ffi.NULL
        self.c.public_key, self.c.base_id = self._key, self._base
        self._local = ffi.new("uint8_t[32]", bytes(trust.local_key)) if trust.local_key is not None else ffi.NULL
        self.c.local_key = self._local
        self._device = ffi.new("uint8_t[16]", bytes(trust.device_id)) if trust.device_id is not None else ffi.NULL
        self.c.device_id, self.c.device_class = self._device, int(trust.device_class)
        self._keyset = c_keyset(ffi, trust.keyset) if trust.keyset is not None else ffi.NULL
        self.c.keyset = self._keyset
        self.c.min_security_counter = min(int(trust.min_counter), 0xFFFFFFFF)


def aligned_copy(ffi: Any, data: bytes) -> Any:
    """``data`` in a fresh 4-byte-aligned C buffer of exactly ``len(data)`` bytes (kept alive by the result)."""
    buf = ffi.new("uint32_t[]", max(1, (len(data) + 3) // 4))
    ffi.memmove(buf, data, len(data))
    return buf


def c_validate(data: bytes, base_abi: Any, limits: LoaderLimits = LoaderLimits(),
               totals: Totals = Totals(), trust: Trust = Trust(), heap_only: bool = False) -> tuple[Status, Totals]:
    """Run the C ``fg_segment_validate()`` on ``data`` (the dev build if ``trust.allow_unsigned``, the
    heap-only build if ``heap_only``); returns its status and the totals after."""
    ffi, lib = load_lib(trust.allow_unsigned, heap_only)
    buf = aligned_copy(ffi, data)
    t = ffi.new("fg_totals_t *", [totals.n_trees, totals.total_weight, totals.leaf_mass])
    seg = ffi.new("fg_segment_t *")
    abi = _CAbi(ffi, base_abi, limits, trust)
    st = lib.fg_segment_validate(ffi.cast("uint8_t *", buf), len(data), abi.c, t, seg)
    return Status(st), Totals(t.n_trees, t.total_weight, t.leaf_mass)


def c_sha512(data: bytes) -> bytes:
    """SHA-512 of ``data`` computed by ``fg_sha512.h``."""
    ffi, lib = load_lib()
    ctx = ffi.new("fg_sha512_t *")
    out = ffi.new("uint8_t[64]")
    lib.fg_sha512_init(ctx)
    lib.fg_sha512_update(ctx, data, len(data))
    lib.fg_sha512_final(ctx, out)
    return bytes(ffi.buffer(out, 64))


def c_ed25519_verify(public_key: bytes, signature: bytes, message: bytes) -> bool:
    """The device's ``fg_ed25519_verify`` (fg_sha512 + Monocypher) on host."""
    ffi, lib = load_lib()
    msg = ffi.new("uint8_t[]", max(1, len(message)))
    ffi.memmove(msg, message, len(message))
    return lib.fg_ed25519_verify(bytes(signature), bytes(public_key), msg, len(message)) == Status.OK


def c_local_seal(data: bytes, key: bytes) -> bytes:
    """``fg_blob_local_seal`` (key id, keyed BLAKE2b MAC, CRC) applied by the C loader header."""
    ffi, lib = load_lib()
    buf = ffi.new("uint8_t[]", bytes(data))
    lib.fg_blob_local_seal(buf, len(data), bytes(key))
    return bytes(ffi.buffer(buf, len(data)))


def c_keyset_apply(trust: Trust, record: bytes) -> tuple[Status, KeySet | None]:
    """``fg_keyset_apply`` of a rotation record against ``trust`` (its key set or root key, device id)."""
    ffi, lib = load_lib()
    abi = _CAbi(ffi, AbiRef(0, 1), LoaderLimits(), trust)  # a rotation does not use the ABI
    nxt = ffi.new("fg_keyset_t *")
    buf = ffi.new("uint8_t[]", max(1, len(record)))
    ffi.memmove(buf, bytes(record), len(record))
    st = Status(lib.fg_keyset_apply(abi.c, buf, len(record), nxt))
    return st, (py_keyset(nxt) if st == Status.OK else None)


def c_provision_read(area: bytes) -> tuple[Status, bytes | None, int, bytes | None]:
    """``fg_provision_read`` of an area: status, device id, device class, board key."""
    ffi, lib = load_lib()
    abi = ffi.new("fg_abi_t *")
    buf = ffi.new("uint8_t[]", max(1, len(area)))
    ffi.memmove(buf, bytes(area), len(area))
    st = Status(lib.fg_provision_read(buf, len(area), abi))
    if st != Status.OK:
        return st, None, int(abi.device_class), None
    return st, bytes(ffi.buffer(abi.device_id, 16)), int(abi.device_class), bytes(ffi.buffer(abi.local_key, 32))


def c_crc32(data: bytes) -> int:
    """CRC-32 of ``data`` computed by the C implementation in fg_segment.h."""
    ffi, lib = load_lib()
    return int(lib.fg_crc32_update(0, data, len(data)))


@dataclass(frozen=True)
class FlashGeometry:
    """Simulated flash: sector (erase) size, program unit, sectors per update slot; the board's bank
    descriptor (``fg_flash_t``): banks of ``bank_size`` bytes from the region's start (0: none declared)
    and ``tick_banks``, the banks the tick reads outside the slots (bit b = bank b)."""

    sector_size: int = 1024
    prog_unit: int = 8
    slot_sectors: int = 8
    bank_size: int = 0
    tick_banks: int = 0
    otp_size: int = 0  # bytes of the OTP floor area (0: the part has none), 8 per entry
    sectors: tuple[int, ...] = ()  # a sector table (fg_flash_t.sectors), e.g. an STM32F4 bank; () = uniform
    ab_map: tuple[int, int, int, int, int] | None = None  # fg_ab_map_t (record0, record1, slot0, slot1, slot_bytes)
    latch_sectors: tuple[int, int] | None = None  # the latch region's two sectors (None: two of sector_size)

    @property
    def size(self) -> int:
        return sum(self.sectors) if self.sectors else (2 + 2 * self.slot_sectors) * self.sector_size

    @property
    def latch_size(self) -> int:
        """The persistent latch's own region (``fg_latch.h``): two sectors."""
        return sum(self.latch_sectors) if self.latch_sectors else 2 * self.sector_size


class AbDevice:
    """A simulated device: base segments and root key in 'ROM', its provisioning record in its own area,
    A/B slots + commit and key-set records in flash, optionally an OTP floor area.

    ``public_key`` (32 bytes) is the root key of the trust header; ``provision`` (a
    :class:`forestgen.update.provision.Provision` or the raw bytes of the provisioning area; None: an
    unprovisioned unit) is read by ``fg_provision_read`` at power-on: the unit's device id, class and
    board key (sig_kind 2); ``dev=True`` runs the loader built with -DFG_ALLOW_UNSIGNED_DEV; ``libs`` =
    another cffi build holding the same loader (``forestgen.firmware.personalise_c``). ``base_segments``: the
    exported model the device starts from (base first); the base identity is its first segment's, as the
    export's ``NAME_BASE_ID``. The persistent safety latch (``fg_latch.h``) has its own two-sector region."""

    def __init__(self, base_segments: Sequence[Any], base_abi: BaseAbi, limits: LoaderLimits = LoaderLimits(),
                 geometry: FlashGeometry = FlashGeometry(), *, public_key: bytes | None = None,
                 dev: bool = False, provision: Provision | bytes | None = None,
                 libs: tuple[Any, Any] | None = None) -> None:
        self.ffi, self.lib = libs if libs is not None else load_lib(dev)
        self.geometry = geometry
        self.n_features = base_abi.n_features
        self.base_id = base_identity(base_segments[:1], base_abi)  # the validated base's (NAME_BASE_ID)
        self._abi_keep = _CAbi(self.ffi, base_abi, limits, Trust(public_key, self.base_id))
        self._abi = self._abi_keep.c
        area = provision.record() if isinstance(provision, Provision) else bytes(provision or b"")
        self._prov = self.ffi.new("uint8_t[]", max(1, len(area)))
        self.ffi.memmove(self._prov, area, len(area))
        self.provision_status = Status(self.lib.fg_provision_read(self._prov if area else self.ffi.NULL, len(area),
                                                                  self._abi))
        self._keep: list[Any] = []
        self.base_segments = list(base_segments)
        self._base = self.ffi.new("fg_segment_t[]", len(base_segments))
        for c, s in zip(self._base, base_segments):
            nodes = self.ffi.new("uint32_t[]", [int(w) for w in np.asarray(s.nodes, dtype=np.uint32)])
            roots = self.ffi.new("uint32_t[]", [int(r) for r in np.asarray(s.roots, dtype=np.uint32)])
            self._keep += [nodes, roots]
            c.nodes, c.roots, c.n_nodes, c.n_trees, c.weight = nodes, roots, len(nodes), int(s.n_trees), int(s.weight)
        self._mem = self.ffi.new("uint8_t[]", geometry.size)
        self.ffi.memmove(self._mem, b"\xff" * geometry.size, geometry.size)
        self._flash = self.ffi.new("fg_flash_t *")
        self._flash.mem, self._flash.size = self._mem, geometry.size
        self._flash.sector_size, self._flash.prog_unit = geometry.sector_size, geometry.prog_unit
        self._flash.bank_size, self._flash.tick_banks = geometry.bank_size, geometry.tick_banks
        if geometry.otp_size:
            self._otp_mem = self.ffi.new("uint8_t[]", geometry.otp_size)
            self.ffi.memmove(self._otp_mem, b"\xff" * geometry.otp_size, geometry.otp_size)
            self._otp = self.ffi.new("fg_flash_t *")
            self._otp.mem, self._otp.size, self._otp.sector_size = self._otp_mem, geometry.otp_size, geometry.otp_size
            self._otp.prog_unit, self._otp.power = 8, self._flash
            self._flash.otp = self._otp
        if geometry.sectors:
            self._sectors = self.ffi.new("uint32_t[]", list(geometry.sectors))
            self._flash.sectors, self._flash.n_sectors, self._flash.sector_size = self._sectors, len(geometry.sectors), 0
        self._ab = self.ffi.new("fg_ab_t *")
        self._lmem = self.ffi.new("uint8_t[]", geometry.latch_size)
        self.ffi.memmove(self._lmem, b"\xff" * geometry.latch_size, geometry.latch_size)
        self._lflash = self.ffi.new("fg_flash_t *")
        self._lflash.mem, self._lflash.size = self._lmem, geometry.latch_size
        self._lflash.sector_size, self._lflash.prog_unit = geometry.sector_size, geometry.prog_unit
        if geometry.latch_sectors:
            self._lsectors = self.ffi.new("uint32_t[]", list(geometry.latch_sectors))
            self._lflash.sectors, self._lflash.n_sectors, self._lflash.sector_size = self._lsectors, 2, 0
        self._latch = self.ffi.new("fg_latch_t *")
        self._image: Any = None
        self.boot()

    # -- power and flash
    def power_cut_at(self, op: int, tear_bytes: int = 0, latch: bool = False) -> None:
        """Cut power during the ``op``-th flash operation from now (1 = the next one) of the A/B region, or of
        the latch's region (``latch``)."""
        fl = self._lflash if latch else self._flash
        fl.cut_at = fl.ops + op if op > 0 else 0
        fl.tear_bytes = tear_bytes

    @property
    def flash_ops(self) -> int:
        """Erase/program operations performed since the device was created."""
        return int(self._flash.ops)

    @property
    def powered(self) -> bool:
        return not self._flash.dead

    def flash_image(self) -> bytes:
        return bytes(self.ffi.buffer(self._mem, self.geometry.size))

    def restore_flash(self, content: bytes) -> None:
        """Overwrite the simulated flash contents (to replay a scenario from a snapshot)."""
        if len(content) != self.geometry.size:
            raise VerificationError(f"a flash image of this device is {self.geometry.size} bytes, got {len(content)}")
        self.ffi.memmove(self._mem, content, self.geometry.size)

    def otp_image(self) -> bytes:
        """The OTP floor area (empty when the part has none)."""
        return bytes(self.ffi.buffer(self._otp_mem, self.geometry.otp_size)) if self.geometry.otp_size else b""

    def restore_otp(self, content: bytes) -> None:
        """Overwrite the OTP floor area (a snapshot of :meth:`otp_image`)."""
        if len(content) != self.geometry.otp_size:
            raise VerificationError(f"the OTP area of this device is {self.geometry.otp_size} bytes, got {len(content)}")
        if content:
            self.ffi.memmove(self._otp_mem, content, len(content))

    def latch_image(self) -> bytes:
        """The persistent latch's region (two sectors)."""
        return bytes(self.ffi.buffer(self._lmem, self.geometry.latch_size))

    def restore_latch(self, content: bytes) -> None:
        self.ffi.memmove(self._lmem, content, self.geometry.latch_size)

    # -- firmware calls
    def boot(self) -> Status:
        """Power on (restore power, clear RAM) and run ``fg_ab_boot``."""
        self._flash.dead, self._flash.cut_at = 0, 0
        self._lflash.dead, self._lflash.cut_at = 0, 0
        self._ab = self.ffi.new("fg_ab_t *")
        st = Status(self.lib.fg_latch_boot(self._latch, self._lflash))
        if st != Status.OK:
            raise VerificationError(f"fg_latch_boot refused the latch region: {st.name}")
        if self.geometry.ab_map is not None:
            m = self.ffi.new("fg_ab_map_t *")
            r0, r1, s0, s1, m.slot_bytes = self.geometry.ab_map
            m.record, m.slot = [r0, r1], [s0, s1]
            return Status(self.lib.fg_ab_boot_map(self._ab, self._flash, m, self._abi, self._base, len(self._base)))
        return Status(self.lib.fg_ab_boot(self._ab, self._flash, self.geometry.slot_sectors, self._abi,
                                          self._base, len(self._base)))

    def install(self, image: bytes) -> Status:
        """Install an update image (blobs back to back) and run it as a trial: the clinic's path,
        ``fg_latch_install`` (refused with STATE while the safety latch is set)."""
        self._image = aligned_copy(self.ffi, image)
        return Status(self.lib.fg_latch_install(self._latch, self._ab, self.ffi.cast("uint8_t *", self._image),
                                                len(image)))

    # -- the persistent safety latch and the clinic's commands (fg_latch.h)
    def latch(self, cause: int) -> Status:
        """Persist the safety latch with FG_CAUSE_* bits (what the firmware does when its loop latched)."""
        return Status(self.lib.fg_latch_set(self._latch, int(cause)))

    @property
    def latch_state(self) -> dict[str, int]:
        """The newest latch record: ``latched``, ``cause`` (FG_CAUSE_* bits), ``seq``."""
        return {"latched": int(self._latch.latched), "cause": int(self._latch.cause), "seq": int(self._latch.seq)}

    def clinic_message(self, kind: int, a: int, b: int) -> bytes:
        """``fg_clinic_message``: the bytes the clinic signs for a command to this device (CLINIC_COMMAND)."""
        out = self.ffi.new("uint8_t[]", CLINIC_COMMAND.size)
        self.lib.fg_clinic_message(self._abi, int(kind), int(a), int(b), out)
        return bytes(self.ffi.buffer(out, CLINIC_COMMAND.size))

    @property
    def clinic_key_id(self) -> bytes:
        """The key id this device's clinic commands name (its board key's, ``fg_blob_local_key_id``)."""
        return bytes(CLINIC_COMMAND.unpack(self.clinic_message(1, 0, 0))["key_id"])

    def clear_latch(self, signature: bytes) -> Status:
        """``fg_latch_clear``: the clinic's signed reset of the newest latch record."""
        return Status(self.lib.fg_latch_clear(self._latch, self._abi, bytes(signature)))

    def clinic_confirm(self, signature: bytes) -> Status:
        """``fg_clinic_confirm``: the clinic's signed confirmation of the running trial."""
        return Status(self.lib.fg_clinic_confirm(self._latch, self._ab, bytes(signature)))

    def active_image(self) -> bytes:
        """The running image's bytes in flash (b"" when the base alone runs)."""
        n = self.ffi.new("uint32_t *")
        img = self.lib.fg_ab_active_image(self._ab, n)
        return bytes(self.ffi.buffer(img, n[0])) if img != self.ffi.NULL else b""

    @property
    def trial_image(self) -> tuple[int, int]:
        """(security counter, image CRC) of the running image: what a clinic confirmation names."""
        return int(self._ab.active.security_counter), int(self._ab.active.image_crc)

    def install_racing(self, image: bytes, changed: bytes) -> Status:
        """``install(image)`` while something still writes the caller's buffer (a transport, a DMA): at the
        first flash operation the buffer becomes ``changed`` (same length). The loader must decide on what
        it wrote to flash, not on what it checked in RAM."""
        if len(changed) != len(image):
            raise VerificationError("the changed buffer must have the image's length")
        self._image = aligned_copy(self.ffi, image)
        buf, done = self._image, []

        def dma(_ctx: Any, _addr: int, _erase: int) -> None:
            if not done:
                self.ffi.memmove(buf, changed, len(changed))
                done.append(1)

        hook = self.ffi.callback("void(void *, uint32_t, uint32_t)", dma)
        self._flash.on_op = hook
        try:
            return Status(self.lib.fg_ab_install(self._ab, self.ffi.cast("uint8_t *", self._image), len(image)))
        finally:
            self._flash.on_op = self.ffi.NULL

    def stage(self, image: bytes, chunk: int = 1000, header: int = 160,
              between: Callable[[int], None] | None = None) -> Status:
        """Install ``image`` through the staging API (``fg_ab_stage_*``), as a device streams an image too
        large for RAM: its first ``header`` bytes reserved and programmed last, the rest written in
        ``chunk``-byte pieces, then validated in flash in slices (``fg_ab_stage_verify``, ``fg_ab_verify_step``
        until the verdict, ``fg_ab_stage_finish``) and committed as a trial. ``between(k)`` runs after the k-th
        slice (what the background loop does between two). The first failing call's status (the stage is
        sticky: a failure mid-way is what finish returns); the slices it took in :attr:`verify_steps`."""
        s = self.ffi.new("fg_ab_stage_t *")
        lib, ab = self.lib, self._ab
        st = lib.fg_ab_stage_begin(ab, s)
        if st == Status.OK and header:
            st = lib.fg_ab_stage_reserve(ab, s, header)
        for off in range(header, len(image), chunk):
            if st == Status.OK:
                st = lib.fg_ab_stage_write(ab, s, image[off : off + chunk], len(image[off : off + chunk]))
        if st == Status.OK and header:
            st = lib.fg_ab_stage_fill(ab, s, 0, image[:header], header)
        v = self.ffi.new("fg_ab_verify_t *")
        if st == Status.OK:
            st = lib.fg_ab_stage_verify(ab, s, v)
        while st == Status.OK and not lib.fg_ab_verify_step(v):
            if between is not None:
                between(int(v.steps))
        if st == Status.OK:
            st = lib.fg_ab_stage_finish(ab, s, v)
        self.verify_steps = int(v.steps)
        return Status(st)

    def confirm(self) -> Status:
        return Status(self.lib.fg_ab_confirm(self._ab))

    def rotate(self, record: bytes) -> Status:
        """Apply a key-rotation record (``fg_ab_rotate``)."""
        buf = self.ffi.new("uint8_t[]", max(1, len(record)))
        self.ffi.memmove(buf, bytes(record), len(record))
        return Status(self.lib.fg_ab_rotate(self._ab, buf, len(record)))

    @property
    def keyset(self) -> KeySet:
        """The key set the device trusts now (``fg_ab_t.keyset``)."""
        return py_keyset(self._ab.keyset)

    @property
    def trust(self) -> Trust:
        """What this device trusts, as the Python validator's :class:`Trust` (its floor + 1 as the minimum)."""
        a = self._abi
        dev = bytes(self.ffi.buffer(a.device_id, 16)) if a.device_id != self.ffi.NULL else None
        local = bytes(self.ffi.buffer(a.local_key, 32)) if a.local_key != self.ffi.NULL else None
        return Trust(None, self.base_id, self.state["security_floor"] + 1, local_key=local, device_id=dev,
                     device_class=int(a.device_class), keyset=self.keyset)

    def predict(self, Xq: np.ndarray) -> np.ndarray:
        """Active model's int32 outputs for int16 rows ``Xq`` (n, n_features)."""
        X = np.ascontiguousarray(Xq, dtype=np.int16).reshape(-1, self.n_features)
        x = self.ffi.new("int16_t[]", self.n_features)
        out = np.empty(X.shape[0], dtype=np.int32)
        for i, row in enumerate(X):
            self.ffi.memmove(x, row.tobytes(), 2 * self.n_features)
            out[i] = self.lib.fg_ab_predict(self._ab, x)
        return out

    # -- state
    @property
    def state(self) -> dict[str, Any]:
        """Active slot (-1: base only), seq of its record, segments, trial flag, boot kind, last error,
        the active image's security counter and the highest confirmed one (the floor)."""
        a = self._ab
        base_only = a.active.slot == self.lib.FG_AB_NO_SLOT
        return {"slot": -1 if base_only else int(a.active.slot),
                "record_seq": int(a.active.seq), "n_segments": int(a.n_segs), "trial": int(a.trial),
                "boot": BootKind(a.boot), "last_error": Status(a.last_error), "total_weight": int(a.totals.total_weight),
                "security_counter": 0 if base_only else int(a.active.security_counter),
                "security_floor": int(a.security_floor), "otp_floor": int(a.otp_floor),
                "key_epoch": int(a.keyset.epoch), "presigned": int(a.boot_presigned)}

    def records(self) -> list[dict[str, int]]:
        """Every complete commit record in flash (Python decoder of the 32-byte record)."""
        return read_records(self.flash_image(), self.geometry)


RECORD_MAGIC = 0x52434746  # "FGCR"
KEYSET_MAGIC = 0x534B4746  # "FGKS"
STATE_NAMES = {1: "TEST", 2: "CONFIRMED", 3: "ERASED"}


def read_records(flash: bytes, geometry: FlashGeometry) -> list[dict[str, Any]]:
    """Decode the valid commit and key-set records of both record sectors, walked in order up to the end of
    each sector's log as ``fg__ab_item`` does (a key-set record spans ``KEYSET_RECORD.size // 32`` slots)."""
    out: list[dict[str, Any]] = []
    slot, per = COMMIT_RECORD.size, geometry.sector_size // COMMIT_RECORD.size
    for sector in (0, 1):
        i = 0
        while i < per:
            off = sector * geometry.sector_size + i * slot
            magic = int.from_bytes(flash[off : off + 4], "little")
            if magic == 0xFFFFFFFF:  # the end of the sector's log
                break
            if magic == KEYSET_MAGIC:
                span = min(KEYSET_RECORD.size // slot, per - i)
                ks = _keyset_record(flash[off : off + span * slot])
                if ks is not None:
                    out.append({"sector": sector, **ks})
                i += span
                continue
            r = COMMIT_RECORD.unpack(flash, off)
            if magic == RECORD_MAGIC and zlib.crc32(flash[off : off + COMMIT_RECORD.offset("crc")]) == r["crc"] \
                    and r["slot"] <= 1 and r["state"] in STATE_NAMES:
                out.append({"sector": sector, "offset": off, "kind": "commit", "seq": r["seq"], "slot": r["slot"],
                            "state": r["state"],
                            "image_len": r["image_len"], "n_blobs": r["n_blobs"],
                            "security_counter": r["security_counter"]})
            i += 1
    return sorted(out, key=lambda r: r["seq"])


def _keyset_record(data: bytes) -> dict[str, Any] | None:
    """A complete key-set record (``fg__ab_keyset_decode``), or None."""
    if len(data) < KEYSET_RECORD.size:
        return None
    r = KEYSET_RECORD.unpack(data)
    crc_at = KEYSET_RECORD.offset("crc")
    if zlib.crc32(data[crc_at + 4 : KEYSET_RECORD.size], zlib.crc32(data[:crc_at])) != r["crc"]:
        return None
    keys = tuple(r["keys"][32 * k : 32 * k + 32] for k in range(KEYSET_MAX))
    if any(st > 2 or (st == 0 and any(k)) for st, k in zip(r["states"], keys)) or any(r["reserved"]) \
            or 1 not in r["states"]:
        return None
    return {"kind": "keyset", "seq": r["seq"], "keyset": KeySet(r["epoch"], tuple(r["states"]), keys)}


def otp_entries(otp: bytes) -> list[int]:
    """The counters of the valid OTP floor entries (``fg__ab_otp_floor``), in order."""
    n = OTP_FLOOR_ENTRY.size
    out = []
    for off in range(0, len(otp) - n + 1, n):
        e = OTP_FLOOR_ENTRY.unpack(otp, off)
        if e["check"] == (~e["counter"]) & 0xFFFFFFFF:
            out.append(e["counter"])
    return out


def build_image(blobs: Sequence[bytes]) -> bytes:
    """An update image for one slot: blobs back to back (each a multiple of 4 bytes)."""
    if any(len(b) % 4 or len(b) < HEADER_SIZE for b in blobs):
        raise VerificationError("every blob must be a whole blob (multiple of 4 bytes)")
    return b"".join(blobs)
