"""Build a minimal STM32F4-class Cortex-M4F image from C sources and measure flash and RAM.

Flash = ``.isr_vector + .text + .rodata + .ARM.exidx + .data`` (the load image);
RAM = ``.data + .bss + .stack`` (``arm-none-eabi-size -A``). The linker script is
``firmware_sim/fg_m4.ld``; the memory sizes come from :class:`MemoryConfig` (written to
``fg_m4_memory.ld`` in the build folder), so a model that does not fit fails at link time with
:class:`~forestgen.core.errors.BudgetError`.
"""

from __future__ import annotations

import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from ..core.cbuild import CPU_FLAGS, TARGET_OPT_FLAGS, compile_flags
from ..core.errors import BudgetError, ToolchainError
from ..core.paths import firmware_dir, mains_dir
from .toolchain import Toolchain, find_toolchain

FLASH_SECTIONS = (".isr_vector", ".text", ".rodata", ".ARM.exidx", ".data")
RAM_SECTIONS = (".data", ".bss", ".noinit", ".ccmbss", ".stack")
_OVERFLOW = re.compile(r"region `(\w+)' overflowed by (\d+) bytes")


@dataclass(frozen=True)
class MemoryConfig:
    """Memory map of the target part (defaults: 1 MB flash @0x08000000, 192 KB RAM @0x20000000; a board's
    ``fg_m4_memory.ld`` adds the STM32F4's 64 KB core-coupled RAM, ``ccm_*``, and puts the stack there)."""

    flash_origin: int = 0x08000000
    flash_size: int = 1024 * 1024
    ram_origin: int = 0x20000000
    ram_size: int = 192 * 1024
    stack_size: int = 4096
    ccm_origin: int = 0
    ccm_size: int = 0  # 0: no CCM region
    stack_in_ccm: bool = False

    def __post_init__(self) -> None:
        for name in ("flash_size", "ram_size", "stack_size"):
            value = getattr(self, name)
            if value <= 0 or value % 4:
                raise BudgetError(f"{name} must be a positive multiple of 4 bytes, got {value}")
        if self.stack_in_ccm and not self.ccm_size:
            raise BudgetError("stack_in_ccm needs a CCM region (ccm_size > 0)")
        room = self.ccm_size if self.stack_in_ccm else self.ram_size
        if self.stack_size >= room:
            raise BudgetError(f"stack_size {self.stack_size} B does not fit in the stack's region ({room} B)")

    def linker_text(self) -> str:
        """Contents of ``fg_m4_memory.ld`` for this configuration."""
        ccm = f"  CCM   (rw)  : ORIGIN = {self.ccm_origin:#010x}, LENGTH = {self.ccm_size}\n" if self.ccm_size else ""
        return (
            "MEMORY\n{\n"
            f"  FLASH (rx)  : ORIGIN = {self.flash_origin:#010x}, LENGTH = {self.flash_size}\n"
            f"  RAM   (rwx) : ORIGIN = {self.ram_origin:#010x}, LENGTH = {self.ram_size}\n"
            f"{ccm}"
            "}\n"
            f'REGION_ALIAS("STACK_RAM", {"CCM" if self.stack_in_ccm else "RAM"});\n'
            f"__fg_stack_size = {self.stack_size};\n"
        )

    def regions(self) -> list[tuple[int, int]]:
        """(origin, size) of every region: flash, RAM and, if present, CCM."""
        out = [(self.flash_origin, self.flash_size), (self.ram_origin, self.ram_size)]
        return out + ([(self.ccm_origin, self.ccm_size)] if self.ccm_size else [])

    def in_flash(self, address: int) -> bool:
        return self.flash_origin <= address < self.flash_origin + self.flash_size

    def in_ram(self, address: int) -> bool:
        return self.ram_origin <= address < self.ram_origin + self.ram_size or \
            self.ccm_origin <= address < self.ccm_origin + self.ccm_size


@dataclass(frozen=True)
class Symbol:
    """One ``nm -S`` entry of the linked image."""

    name: str
    address: int
    size: int
    kind: str  # nm type letter: t/T code, r/R read-only data, d/D data, b/B bss


@dataclass(frozen=True)
class Image:
    """A linked ELF with its section sizes and symbols."""

    elf: Path
    sections: Mapping[str, int]
    symbols: Mapping[str, Symbol]
    memory: MemoryConfig
    object_symbols: Mapping[str, tuple[str, ...]] = field(default_factory=dict)  # source stem -> names

    @property
    def flash_bytes(self) -> int:
        return sum(self.sections.get(s, 0) for s in FLASH_SECTIONS)

    @property
    def ram_bytes(self) -> int:
        return sum(self.sections.get(s, 0) for s in RAM_SECTIONS)

    def symbol(self, name: str) -> Symbol:
        try:
            return self.symbols[name]
        except KeyError:
            raise ToolchainError(f"symbol {name!r} not found in {self.elf.name}") from None

    def bytes_of(self, stem: str) -> dict[str, int]:
        """Code and data bytes that the object built from source ``stem`` occupies in the image."""
        out = {"code": 0, "rodata": 0, "data": 0, "bss": 0}
        key = {"t": "code", "r": "rodata", "d": "data", "b": "bss"}
        for name in self.object_symbols.get(stem, ()):
            sym = self.symbols.get(name)
            if sym is not None and sym.kind.lower() in key:
                out[key[sym.kind.lower()]] += sym.size
        return out


def _parse_size_a(text: str) -> dict[str, int]:
    sections: dict[str, int] = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0].startswith(".") and parts[1].isdigit():
            sections[parts[0]] = int(parts[1])
    return sections


def _parse_nm(text: str) -> dict[str, Symbol]:
    symbols: dict[str, Symbol] = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 4:
            addr, size, kind, name = parts
            symbols.setdefault(name, Symbol(name, int(addr, 16), int(size, 16), kind))
        elif len(parts) == 3 and len(parts[1]) == 1:
            addr, kind, name = parts
            symbols.setdefault(name, Symbol(name, int(addr, 16), 0, kind))
    return symbols


def _defined_names(tc: Toolchain, obj: Path) -> tuple[str, ...]:
    out = tc.run([tc.nm, "--defined-only", str(obj)])
    return tuple(line.split()[-1] for line in out.splitlines() if len(line.split()) == 3)


def _link(tc: Toolchain, objects: Sequence[Path], out: Path, build: Path, memory: MemoryConfig) -> None:
    (build / "fg_m4_memory.ld").write_text(memory.linker_text())
    cmd = [tc.gcc, *CPU_FLAGS, "-nostdlib", "-Wl,--gc-sections", f"-L{build}", f"-L{firmware_dir()}",
           "-T", "fg_m4.ld", *map(str, objects), "-lgcc", "-o", str(out)]
    try:
        tc.run(cmd)
    except ToolchainError as exc:
        over = _OVERFLOW.findall(str(exc))
        if not over:
            raise
        size = {"FLASH": memory.flash_size, "RAM": memory.ram_size, "CCM": memory.ccm_size}
        parts = [f"{region.lower()} needs {size.get(region, 0) + int(n)} B > {size.get(region, 0)} B available "
                 f"(over by {n} B)" for region, n in over]
        raise BudgetError("image does not fit the configured memory: " + "; ".join(parts)
                          + " (use a smaller model or a larger MemoryConfig)") from None


def build_image(
    sources: Sequence[Path | str],
    out_dir: Path | str | None = None,
    *,
    include_dirs: Sequence[Path | str] = (),
    defines: Mapping[str, str] | None = None,
    memory: MemoryConfig = MemoryConfig(),
    extra_cflags: Sequence[str] = (),
    name: str = "image",
    toolchain: Toolchain | None = None,
    fault_path: bool = False,
) -> Image:
    """Compile ``sources`` (plus ``firmware_sim/fg_startup.c``) for the Cortex-M4F and link an image.

    ``fault_path``: the sources include the firmware's fault path (``fg_fault.c``); without it (a
    measurement or proof image, no motor) an unexpected exception spins (``FG_IMAGE_WITHOUT_FAULT_PATH``).
    Raises BudgetError when the image does not fit ``memory`` and ToolchainError on any
    compiler failure (the message carries the compiler's diagnostics).
    """
    tc = toolchain or find_toolchain()
    build = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="fg_m4_"))
    build.mkdir(parents=True, exist_ok=True)
    cflags = [*CPU_FLAGS, *TARGET_OPT_FLAGS, *extra_cflags, f"-I{firmware_dir()}"]
    if not fault_path:
        cflags.append("-DFG_IMAGE_WITHOUT_FAULT_PATH")
    cflags += [f"-I{d}" for d in include_dirs]
    cflags += [f"-D{k}={v}" if v != "" else f"-D{k}" for k, v in (defines or {}).items()]
    objects, object_symbols = [], {}
    all_sources = [firmware_dir() / "fg_startup.c", *map(Path, sources)]
    for src in all_sources:
        if not src.is_file():
            raise ToolchainError(f"C source not found: {src}")
        obj = build / (src.stem + ".o")
        tc.run([tc.gcc, *compile_flags(src), *cflags, "-c", str(src), "-o", str(obj)])
        objects.append(obj)
        object_symbols[src.stem] = _defined_names(tc, obj)
    elf = build / f"{name}.elf"
    _link(tc, objects, elf, build, memory)
    image = Image(
        elf=elf,
        sections=_parse_size_a(tc.run([tc.size, "-A", str(elf)])),
        symbols=_parse_nm(tc.run([tc.nm, "-S", str(elf)])),
        memory=memory,
        object_symbols=object_symbols,
    )
    _check_budget(image)
    return image


def _check_budget(image: Image) -> None:
    mem = image.memory
    if image.flash_bytes > mem.flash_size or image.ram_bytes > mem.ram_size:
        raise BudgetError(f"image needs {image.flash_bytes} B flash / {image.ram_bytes} B RAM, "
                          f"the part has {mem.flash_size} B / {mem.ram_size} B")


def check_tables_in_flash(image: Image, stem: str, ram_ok: Sequence[str] = ()) -> list[Symbol]:
    """Data objects of source ``stem``; raise BudgetError if any of them is in RAM (not ``static const``),
    except the symbols ``ram_ok`` (tables an export places in RAM on purpose, ``--place ram``)."""
    tables = [image.symbols[n] for n in image.object_symbols.get(stem, ())
              if n in image.symbols and image.symbols[n].kind.lower() in "rdb" and image.symbols[n].size > 0]
    in_ram = [s for s in tables if not image.memory.in_flash(s.address) and s.name not in set(ram_ok)]
    if in_ram:
        names = ", ".join(f"{s.name} ({s.size} B at {s.address:#010x})" for s in in_ram)
        raise BudgetError(f"model tables in RAM instead of flash: {names}; declare them static const")
    return tables


def build_model_image(
    export_dir: Path | str,
    name: str,
    out_dir: Path | str | None = None,
    *,
    memory: MemoryConfig = MemoryConfig(),
    extra_sources: Sequence[Path | str] = (),
    source: Path | str | None = None,
    toolchain: Toolchain | None = None,
    defines: Mapping[str, str] | None = None,
) -> Image:
    """Measurement image of an exported model ``export_dir/NAME.{h,c}`` with ``fg_bench_main.c``.

    The emulator calls ``NAME_predict`` on the RAM buffer ``fg_bench_input``. The model's tables
    are checked to be in flash, except those the manifest's ``ram_segments`` places in RAM.
    ``source`` replaces NAME.c (e.g. the unrolled variant); ``defines`` adds preprocessor macros
    (e.g. ``FG_PORTABLE_WALK``).
    """
    export_dir = Path(export_dir)
    header = export_dir / f"{name}.h"
    source = Path(source) if source is not None else export_dir / f"{name}.c"
    for path in (header, source):
        if not path.is_file():
            raise ToolchainError(f"exported model file not found: {path} (run forestgen export first)")
    image = build_image(
        [source, *extra_sources, mains_dir() / "fg_bench_main.c"],
        out_dir,
        include_dirs=[export_dir],
        defines={"FG_MODEL_HEADER": f'"{name}.h"', "FG_MODEL_PREDICT": f"{name}_predict",
                 "FG_MODEL_N_FEATURES": f"{name.upper()}_N_FEATURES", **(defines or {})},
        memory=memory,
        name=name,
        toolchain=toolchain,
    )
    check_tables_in_flash(image, source.stem, _ram_tables(export_dir, name))
    return image


def _ram_tables(export_dir: Path, name: str) -> list[str]:
    """Table symbols the export's manifest places in RAM (``forestgen export --place ram``)."""
    import json

    try:
        manifest = json.loads((export_dir / f"{name}.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    return [f"{name}_seg{k}_{part}" for k in manifest.get("ram_segments") or []
            for part in ("nodes", "roots", "leaves")]
