"""A register-level model of the STM32F4 flash controller for the unicorn emulator (RM0090 Rev 19 §3,
DS8626 Rev 12 Table 40), to run the device's flash driver (``firmware_sim/fg_flash_stm32f4.c``) and the
A/B layer on the parts' real sector geometry without a board.

What is modelled (everything the driver touches, from the reference manual):

* the main flash array at 0x08000000 (a ``bytearray``, memory-mapped into the emulator), its sectors
  and their ``FLASH_CR.SNB`` numbers (F42x/43x: the second bank's sectors numbered from 16), banks;
* ``FLASH_KEYR`` unlock (KEY1 0x45670123 then KEY2 0xCDEF89AB; any other write locks ``FLASH_CR``
  until reset and is a bus error), ``FLASH_CR`` (PG, SER, MER, SNB, PSIZE, MER1, STRT, EOPIE, ERRIE,
  LOCK: writes ignored while LOCK, a write while BSY stalls the bus until BSY clears), ``FLASH_SR``
  (EOP, OPERR, WRPERR, PGAERR, PGPERR, PGSERR, RDERR on F42x; write 1 to clear; BSY read-only),
  ``FLASH_ACR`` (LATENCY, PRFTEN, ICEN, DCEN, ICRST / DCRST only while the cache is off), the write
  protection of the option bytes (``nWRP``: WRPERR);
* programming: a write to the array with PG set, of the PSIZE access size (else PGPERR), inside one
  128-bit row (else PGAERR), clearing bits only (new = old & data); a write without PG, or while
  locked, is PGSERR; every error sets OPERR too when ERRIE is set; EOP when EOPIE is set;
* timing (DS8626 Table 40, by PSIZE; ``timing="typ"`` or ``"max"``): a word 16 / 100 µs; a 16 KB
  sector 400/800, 300/600, 250/500 ms (x8, x16, x32), 64 KB 1200/2400, 700/1400, 550/1100 ms, 128 KB
  4, 2.6, 2 s max (2, 1.3, 1 s typ); BSY is set for that long in virtual time;
* the stall: a read of a bank while it is being erased or programmed waits for the operation (the
  other bank of a dual-bank part does not); the ART data cache (8 lines of 16 bytes, LRU): with
  DCEN a line read before an erase or program keeps its old bytes until DCRST (conservative: RM0090
  asks for the reset after an erase; the model asks it after a program too);
* injected faults (:meth:`Stm32f4Flash.inject`): the n-th operation ends with an error flag and
  nothing written, BSY stuck, or a word that reads back wrong (a weak cell); power cuts
  (:meth:`Stm32f4Flash.cut`): the n-th operation is torn (an erase leaves some words erased, one
  word half-erased, the rest old; a program leaves a random subset of its bits cleared) and the
  emulation stops, as at a brown-out; the array keeps what was torn.

* the independent watchdog (RM0090 §19, ``IWDG_KR/PR/RLR/SR`` at 0x40003000, :class:`Iwdg`): started by
  0xCCCC, fed by 0xAAAA, PR/RLR written only after 0x5555 (else ignored: a violation), a new value in
  effect only once PVU/RVU has cleared (5 cycles of the LSI at its slowest, 17 kHz: a reload before then
  still loads the old value), the counter running at the LSI's fastest (47 kHz, DS8626: the shortest
  timeout, reload 50 at /32 = 34 ms); the emulated firmware's 1 kHz tick, which the rig does not run, is
  modelled as feeding the watchdog whenever it can run: not while the CPU waits on a stalled bus, nor while
  a bank the tick reads (``tick_banks``, by default the code's bank 0) is being erased or programmed. A
  watchdog that expires stops the emulation (:class:`WatchdogReset`, :attr:`Iwdg.resets`);
  every erase is logged with the word the rig's ``erase_probe`` reads at its start (the tick's hold) and
  the watchdog timeout then in effect (:attr:`Stm32f4Flash.erases`);

Time: a virtual clock in ns advanced by the flash operations and by ``poll_ns`` per register read (the
CPU time of one poll); the Cortex-M4's DWT cycle counter (``DWT_CYCCNT``) reads that clock at the core
clock. While BSY, a status read jumps the clock to the end of the operation (the CPU would only have
polled), so a 2 s erase costs a few callbacks. Everything RM0090 leaves undefined (an invalid SNB, SER
and MER together, programming a word that is not erased) is a
*violation* (:attr:`Stm32f4Flash.violations`), and so is programming a sector whose erase a power cut
tore before it is erased again: the driver must cause none.
Not modelled: option-byte programming, mass erase timing beyond the table, the I-cache (the rig's code
runs from its own memory), PCROP reads other than the injected RDERR, the prefetch buffer.
"""

from __future__ import annotations

import random
from collections import OrderedDict
from dataclasses import dataclass, field

FLASH_BASE = 0x08000000
REG_BASE = 0x40023C00
IWDG_BASE = 0x40003000
DBGMCU_BASE = 0xE0042000
LSI_HZ = (17_000, 47_000)  # DS8626 Table 36: the LSI's spread (the watchdog's clock)
IWDG_UPDATE_LSI = 5  # RM0090 §19.4.4: PVU/RVU clear within 5 LSI cycles
DWT_BASE = 0xE0001000
SCS_BASE = 0xE000E000
DEMCR = 0xE000EDFC
KEY1, KEY2 = 0x45670123, 0xCDEF89AB

# FLASH_SR / FLASH_CR / FLASH_ACR bits (RM0090 §3.9)
EOP, OPERR, WRPERR, PGAERR, PGPERR, PGSERR, RDERR, BSY = 1 << 0, 1 << 1, 1 << 4, 1 << 5, 1 << 6, 1 << 7, 1 << 8, 1 << 16
SR_ERRORS = OPERR | WRPERR | PGAERR | PGPERR | PGSERR | RDERR
CR_PG, CR_SER, CR_MER, CR_MER1, CR_STRT, CR_EOPIE, CR_ERRIE, CR_LOCK = 1, 2, 4, 1 << 15, 1 << 16, 1 << 24, 1 << 25, 1 << 31
ACR_DCEN, ACR_ICEN, ACR_ICRST, ACR_DCRST = 1 << 10, 1 << 9, 1 << 11, 1 << 12
FLAGS = {"EOP": EOP, "OPERR": OPERR, "WRPERR": WRPERR, "PGAERR": PGAERR, "PGPERR": PGPERR, "PGSERR": PGSERR,
         "RDERR": RDERR}

# DS8626 Rev 12 Table 40 (x8, x16, x32): typ and max, in µs
PROG_US = {"typ": 16, "max": 100}
ERASE_US = {
    16 << 10: {"typ": (400_000, 300_000, 250_000), "max": (800_000, 600_000, 500_000)},
    64 << 10: {"typ": (1_200_000, 700_000, 550_000), "max": (2_400_000, 1_400_000, 1_100_000)},
    128 << 10: {"typ": (2_000_000, 1_300_000, 1_000_000), "max": (4_000_000, 2_600_000, 2_000_000)},
}
PSIZE_BYTES = (1, 2, 4, 8)  # FLASH_CR.PSIZE 0..3


@dataclass(frozen=True)
class Part:
    """A flash organisation of RM0090: sectors (bytes, SNB, bank) from FLASH_BASE."""

    name: str
    dev_id: int
    sectors: tuple[tuple[int, int, int], ...]  # (bytes, SNB, bank)
    rderr: bool  # FLASH_SR.RDERR exists (F42x/43x)
    snb_bits: int  # FLASH_CR.SNB width: 4 (F40x, bits 6:3) or 5 (F42x, bits 7:3)

    @property
    def size(self) -> int:
        return sum(s[0] for s in self.sectors)

    def starts(self) -> list[int]:
        out, a = [], 0
        for b, _, _ in self.sectors:
            out.append(a)
            a += b
        return out

    def sector_of(self, offset: int) -> int:
        """Index of the sector holding byte ``offset`` of the array."""
        for i, (start, (b, _, _)) in enumerate(zip(self.starts(), self.sectors)):
            if start <= offset < start + b:
                return i
        raise ValueError(f"offset {offset:#x} outside the {self.name} array")


def _bank(runs: list[tuple[int, int, int]], bank: int) -> list[tuple[int, int, int]]:
    out, snb = [], 0
    for count, kb, first in runs:
        out += [(kb << 10, first + k, bank) for k in range(count)]
        snb = first + count
    del snb
    return out


_F4_BANK = [(4, 16, 0), (1, 64, 4), (7, 128, 5)]
PARTS = {
    # RM0090 table 5: STM32F405/407/415/417, 1 MB single bank
    "stm32f40x_1m": Part("stm32f40x_1m", 0x413, tuple(_bank(_F4_BANK, 0)), False, 4),
    # RM0090 table 6: STM32F42x/43x 2 MB, two banks, bank 2's SNB from 16
    "stm32f42x_2m": Part("stm32f42x_2m", 0x419, tuple(_bank(_F4_BANK, 0) + _bank([(4, 16, 16), (1, 64, 20),
                                                                                     (7, 128, 21)], 1)), True, 5),
    # RM0090 table 7: STM32F42x/43x 1 MB with DB1M: two 512 KB banks, sectors 0-7 and 12-19
    "stm32f42x_1m_db": Part("stm32f42x_1m_db", 0x419, tuple(_bank([(4, 16, 0), (1, 64, 4), (3, 128, 5)], 0)
                                                            + _bank([(4, 16, 16), (1, 64, 20), (3, 128, 21)], 1)),
                            True, 5),
}


class BusError(Exception):
    """An access the hardware answers with a bus error (a HardFault on the device)."""


class PowerCut(Exception):
    """The model cut the power (the emulation was stopped)."""


class WatchdogReset(Exception):
    """The independent watchdog expired (the emulation was stopped)."""


@dataclass
class Iwdg:
    """The independent watchdog's registers and counter, in the flash model's virtual time (ns)."""

    lsi_hz: int = LSI_HZ[1]  # the counter's clock: the fastest LSI, the shortest timeout
    update_ns: int = IWDG_UPDATE_LSI * 1_000_000_000 // LSI_HZ[0]  # PVU/RVU at the slowest LSI
    running: bool = False
    unlocked: bool = False
    pr: int = 0
    rlr: int = 0xFFF
    reload_ns: int = 0  # when the counter was last reloaded
    loaded_ns: int = 0  # the timeout it was reloaded with
    pending: dict = field(default_factory=dict)  # "pr"/"rlr" -> (value, in effect from ns)
    resets: list = field(default_factory=list)  # virtual times at which it expired

    def _settle(self, now: int) -> None:
        for reg, (value, at) in list(self.pending.items()):
            if now >= at:
                setattr(self, reg, value)
                del self.pending[reg]

    def timeout_ns(self, now: int) -> int:
        """The time from a reload to the reset at the values in effect at ``now``."""
        self._settle(now)
        return self.rlr * (4 << self.pr) * 1_000_000_000 // self.lsi_hz

    def status(self, now: int) -> int:
        self._settle(now)
        return (1 if "pr" in self.pending else 0) | (2 if "rlr" in self.pending else 0)

    def reload(self, now: int) -> None:
        """The counter loads the reload value in effect at ``now``."""
        self.reload_ns, self.loaded_ns = now, self.timeout_ns(now)

    def key(self, value: int, now: int) -> None:
        self.unlocked = value == 0x5555
        if value == 0xCCCC:
            self.running = True
        if value in (0xAAAA, 0xCCCC):
            self.reload(now)

    def expired(self, now: int) -> bool:
        """The counter reached 0 by ``now`` (no reload since :attr:`reload_ns`)."""
        return self.running and now - self.reload_ns > self.loaded_ns


@dataclass
class Injection:
    op: int  # 1-based operation number (erase or word program) counted from the model's creation
    kind: str  # a FLAGS name, "stuck" (BSY never clears) or "weak" (one bit does not program)


@dataclass
class Stm32f4Flash:
    """The flash controller and array of one part, for :meth:`attach` to a unicorn ``Uc``."""

    part: Part
    timing: str = "typ"
    core_hz: int = 168_000_000
    poll_ns: int = 70  # CPU time between two register reads of a poll loop (≈ 12 cycles)
    protected: frozenset = frozenset()  # sector indices with nWRP = 0 (write-protected)
    seed: int = 0
    mem: bytearray = field(default_factory=bytearray)
    now_ns: int = 0
    violations: list = field(default_factory=list)
    log: list = field(default_factory=list)  # (kind, sector or address, duration ns) per operation
    tick_banks: frozenset = frozenset({0})  # the banks the (modelled) tick reads: its code, tables
    erase_probe: object = None  # None, or a callable: the tick's hold word at the start of an erase
    erases: list = field(default_factory=list)  # (sector, bank, probe value, watchdog timeout ns or None)

    def __post_init__(self) -> None:
        if self.timing not in ("typ", "max"):
            raise ValueError(f"timing must be 'typ' or 'max', got {self.timing!r}")
        if not self.mem:
            self.mem = bytearray(b"\xff" * self.part.size)
        self.acr, self.sr, self.cr = 0, 0, CR_LOCK
        self._key_stage, self._key_dead = 0, False
        self.busy_until, self._busy_bank = 0, -1
        self.ops = 0
        self._injections: dict[int, str] = {}
        self._cut: tuple[int, float] | None = None
        self._uc = None
        self.cut_happened = False
        self.stalled_ns = 0
        self._dcache: OrderedDict[int, bytes] = OrderedDict()
        self._demcr, self._dwt_ctrl = 0, 0
        self._rng = random.Random(int(self.seed))
        self._torn_sectors: set[int] = set()  # sectors a power cut tore (an operation on one is a violation)
        self._pending = None  # what completes the operation in progress
        self.pending_exception: Exception | None = None  # why the last run stopped
        self.iwdg = Iwdg()
        self._dbgmcu: dict[int, int] = {}

    # ---------------------------------------------------------------- configuration
    def inject(self, op: int, kind: str) -> None:
        """The ``op``-th operation from now (1 = the next) fails with ``kind``: a FLAGS name (the flag set,
        nothing written), "stuck" (BSY never clears) or "weak" (it completes but one bit stays 1)."""
        if kind not in FLAGS and kind not in ("stuck", "weak"):
            raise ValueError(f"unknown injection {kind!r}")
        if kind == "RDERR" and not self.part.rderr:
            raise ValueError(f"{self.part.name} has no RDERR")
        self._injections[self.ops + op] = kind

    def cut(self, op: int, fraction: float = 0.5) -> None:
        """Cut the power during the ``op``-th operation from now, ``fraction`` of the way through it."""
        self._cut = (self.ops + op, float(fraction))

    # ---------------------------------------------------------------- unicorn
    def attach(self, uc) -> None:
        """Map the array, the register block, DWT and DEMCR into ``uc``."""
        self._uc = uc
        uc.mmio_map(FLASH_BASE, _round(self.part.size), self._read_mem, None, self._write_mem, None)
        uc.mmio_map(REG_BASE, 0x400, self._read_reg, None, self._write_reg, None)
        uc.mmio_map(DWT_BASE, 0x1000, self._read_dwt, None, self._write_dwt, None)
        uc.mmio_map(SCS_BASE, 0x1000, self._read_scs, None, self._write_scs, None)
        uc.mmio_map(IWDG_BASE, 0x400, self._read_iwdg, None, self._write_iwdg, None)
        uc.mmio_map(DBGMCU_BASE, 0x1000, lambda uc, off, size, ud: self._dbgmcu.get(off, 0), None,
                    lambda uc, off, size, value, ud: self._dbgmcu.__setitem__(off, value), None)

    def _stop(self, exc: Exception) -> None:
        self.pending_exception = exc
        if self._uc is not None:
            self._uc.emu_stop()

    # ---------------------------------------------------------------- time
    def _tick(self, ns: int) -> None:
        self._elapse(self.now_ns + ns, stalled=self._busy() and self._busy_bank in self.tick_banks)
        self._finish_if_done()

    def _elapse(self, to_ns: int, stalled: bool) -> None:
        """Virtual time runs to ``to_ns``; the tick feeds the watchdog unless it is ``stalled`` all along."""
        w = self.iwdg
        if stalled and w.expired(to_ns):
            at = w.reload_ns + w.loaded_ns
            w.resets.append(at)
            self.now_ns = max(self.now_ns, at)
            self._stop(WatchdogReset(f"the IWDG expired at {at / 1e6:.3f} ms (reloaded at {w.reload_ns / 1e6:.3f} ms, "
                                     f"timeout {w.loaded_ns / 1e6:.3f} ms)"))
            return
        self.now_ns = to_ns
        if w.running and not stalled:
            w.reload(to_ns)  # the 1 kHz tick ran and fed it

    def _busy(self) -> bool:
        return self.busy_until > self.now_ns

    def _wait_idle(self) -> None:
        """The bus stalls until the operation ends (a CR write, or a read of the busy bank)."""
        if self._busy():
            if self.busy_until == _FOREVER:
                self.violations.append("the bus stalled on an operation that never ends (BSY stuck)")
                self.now_ns += 10**10
                return
            self.stalled_ns += self.busy_until - self.now_ns
            self._elapse(self.busy_until, stalled=True)  # the CPU waits on the bus: nothing runs
        self._finish_if_done()

    def _finish_if_done(self) -> None:
        if self._pending is not None and self.now_ns >= self.busy_until:
            done, self._pending = self._pending, None
            done()

    # ---------------------------------------------------------------- registers
    def _read_reg(self, uc, off: int, size: int, _ud) -> int:
        self._tick(self.poll_ns)
        if off == 0x00:
            return self.acr
        if off == 0x0C:
            if self._busy():  # the CPU only polls until the end: jump there
                step = self.busy_until - self.now_ns if self.busy_until != _FOREVER else 50_000_000
                self._tick(step)
            return self.sr | (BSY if self._busy() else 0)
        if off == 0x10:
            return self.cr
        if off == 0x14:
            return self._optcr(0)
        if off == 0x18 and self.part.rderr:
            return self._optcr(1)
        return 0

    def _optcr(self, bank: int) -> int:
        nwrp = 0
        for i, (_, snb, b) in enumerate(self.part.sectors):
            if b == bank and i not in self.protected:
                nwrp |= 1 << (snb - (16 if bank else 0))
        return (nwrp & 0xFFF) << 16

    def _write_reg(self, uc, off: int, size: int, value: int, _ud) -> None:
        self._tick(self.poll_ns)
        if size != 4:
            self.violations.append(f"{size}-byte write to flash register {off:#x}")
        if off == 0x00:
            self._write_acr(value)
        elif off == 0x04:
            self._write_key(value)
        elif off == 0x0C:
            self.sr &= ~(value & (SR_ERRORS | EOP))
        elif off == 0x10:
            self._wait_idle()
            self._write_cr(value)
        elif off in (0x08, 0x14, 0x18):
            self.violations.append(f"option-byte register {off:#x} written (not modelled)")

    def _write_acr(self, value: int) -> None:
        if value & ACR_DCRST:
            if value & ACR_DCEN or self.acr & ACR_DCEN:
                self.violations.append("DCRST written while the data cache is enabled (RM0090: only when DCEN = 0)")
            else:
                self._dcache.clear()
        if value & ACR_ICRST and (value & ACR_ICEN or self.acr & ACR_ICEN):
            self.violations.append("ICRST written while the instruction cache is enabled")
        self.acr = value & ~(ACR_DCRST | ACR_ICRST) & 0x1FFF | (value & (ACR_DCRST | ACR_ICRST))

    def _write_key(self, value: int) -> None:
        if self._key_dead:
            self._stop(BusError("FLASH_KEYR written after a wrong key sequence (locked until reset)"))
            return
        if not self.cr & CR_LOCK:
            self._key_dead = True
            self._stop(BusError("FLASH_KEYR written while FLASH_CR is unlocked"))
            return
        if self._key_stage == 0 and value == KEY1:
            self._key_stage = 1
        elif self._key_stage == 1 and value == KEY2:
            self._key_stage = 0
            self.cr &= ~CR_LOCK
        else:
            self._key_dead = True
            self._stop(BusError(f"wrong FLASH_KEYR sequence ({value:#010x}): FLASH_CR locked until reset"))

    def _write_cr(self, value: int) -> None:
        if self.cr & CR_LOCK:
            if not value & CR_LOCK:
                self.violations.append("FLASH_CR written while locked (ignored)")
            return
        mask = (1 << 32) - 1
        self.cr = value & mask
        if value & CR_STRT:
            self.cr &= ~CR_STRT
            self._start_erase(value)

    # ---------------------------------------------------------------- operations
    def _psize(self) -> int:
        return (self.cr >> 8) & 3

    def _begin_op(self, kind: str, target: int, sector: int) -> str | None:
        """Count an operation; returns an injected fault for it, or None."""
        self.ops += 1
        if kind == "program" and sector in self._torn_sectors:
            self.violations.append(f"program in sector {sector}, torn by a power cut and not erased since")
        return self._injections.pop(self.ops, None)

    def _error(self, flag: int) -> None:
        self.sr |= flag | (OPERR if self.cr & CR_ERRIE else 0)

    def _refused(self, sector: int, fault: str | None) -> bool:
        """The operation does not start: the sector is write-protected (WRPERR) or an error flag is injected."""
        flag = WRPERR if sector in self.protected else FLAGS.get(fault or "")
        if flag is not None:
            self._error(flag)
        return flag is not None

    def _start_erase(self, cr: int) -> None:
        if cr & CR_MER or cr & CR_MER1:
            self.violations.append("mass erase requested (the driver erases sectors)")
            return
        if not cr & CR_SER:
            self.violations.append("STRT without SER")
            return
        if cr & CR_PG:
            self.violations.append("SER and PG both set")
        snb = (cr >> 3) & ((1 << self.part.snb_bits) - 1)
        idx = next((i for i, s in enumerate(self.part.sectors) if s[1] == snb), None)
        if idx is None:
            self.violations.append(f"SNB {snb} is no sector of {self.part.name}")
            return
        fault = self._begin_op("erase", snb, idx)
        nbytes, _, bank = self.part.sectors[idx]
        self.erases.append((idx, bank, self.erase_probe() if callable(self.erase_probe) else None,
                            self.iwdg.timeout_ns(self.now_ns) if self.iwdg.running else None))
        start = self.part.starts()[idx]
        if self._refused(idx, fault):
            return
        dur = ERASE_US[nbytes][self.timing][min(self._psize(), 2)] * 1000
        if self._psize() == 3:
            self.violations.append("PSIZE x64 without VPP (DS8626: an external 8-9 V supply)")
        self._run(dur, bank, lambda: self._erase_done(start, nbytes, fault == "weak"), fault, ("erase", idx), start,
                  nbytes)

    def _erase_done(self, start: int, nbytes: int, weak: bool = False) -> None:
        self.mem[start : start + nbytes] = b"\xff" * nbytes
        if weak:  # one cell that does not erase: a bit of a word in the middle stays 0
            self.mem[start + nbytes // 2] = 0xFE
        self._torn_sectors.discard(self.part.sector_of(start))
        self._end_ok()

    def _end_ok(self) -> None:
        if self.cr & CR_EOPIE:
            self.sr |= EOP

    def _run(self, dur_ns: int, bank: int, done, fault: str | None, what: tuple, start: int, nbytes: int) -> None:
        """Start an operation of ``dur_ns`` on ``bank``; handles the power cut and "stuck"."""
        if self._cut is not None and self._cut[0] == self.ops:
            self._tear(what, start, nbytes)
            return
        self._busy_bank = bank
        self.log.append((what[0], what[1], dur_ns))
        if fault == "stuck":
            self.busy_until, self._pending = _FOREVER, None
            return
        self.busy_until = self.now_ns + dur_ns
        self._pending = done

    def _tear(self, what: tuple, start: int, nbytes: int) -> None:
        frac = self._cut[1] if self._cut else 0.5
        rng = self._rng
        if what[0] == "erase":
            words = nbytes // 4
            for w in range(words):
                r = rng.random()
                if r < frac:
                    self.mem[start + 4 * w : start + 4 * w + 4] = b"\xff\xff\xff\xff"
            w = rng.randrange(words)  # a half-erased word: some bits set, some not
            old = int.from_bytes(self.mem[start + 4 * w : start + 4 * w + 4], "little")
            self.mem[start + 4 * w : start + 4 * w + 4] = (old | rng.getrandbits(32)).to_bytes(4, "little")
            self._torn_sectors.add(what[1])
        else:
            new = what[2]
            old = int.from_bytes(self.mem[start : start + nbytes], "little")
            cleared = old & ~new  # bits the program clears
            keep = rng.getrandbits(8 * nbytes)
            self.mem[start : start + nbytes] = (old & ~(cleared & keep)).to_bytes(nbytes, "little")
        self.cut_happened = True
        self._cut = None
        self._stop(PowerCut(f"power cut during {what[0]} of {what[1]}"))

    # ---------------------------------------------------------------- the array
    def _read_mem(self, uc, off: int, size: int, _ud) -> int:
        if self._busy() and self.part.sectors[self.part.sector_of(off)][2] == self._busy_bank:
            self._wait_idle()  # the read stalls until the bank is free
        line = off // 16
        if self.acr & ACR_DCEN:
            if line in self._dcache:
                self._dcache.move_to_end(line)
                data = self._dcache[line]
                return int.from_bytes(data[off % 16 : off % 16 + size], "little")
            self._dcache[line] = bytes(self.mem[line * 16 : line * 16 + 16])
            if len(self._dcache) > 8:
                self._dcache.popitem(last=False)
        return int.from_bytes(self.mem[off : off + size], "little")

    def _write_mem(self, uc, off: int, size: int, value: int, _ud) -> None:
        if self.cr & CR_LOCK or not self.cr & CR_PG:
            self._error(PGSERR)
            return
        self._wait_idle()  # a second write waits for the first program to end
        if size != PSIZE_BYTES[self._psize()]:
            self._error(PGPERR)
            return
        if off // 16 != (off + size - 1) // 16:
            self._error(PGAERR)
            return
        idx = self.part.sector_of(off)
        fault = self._begin_op("program", off, idx)
        if self._refused(idx, fault):
            return
        old = int.from_bytes(self.mem[off : off + size], "little")
        if old & value != value:
            self.violations.append(f"program of {off:#x} clears no 1 it needs: the word is not erased")
        new = old & value
        if fault == "weak":
            low = (new ^ ((1 << 8 * size) - 1)) & -(new ^ ((1 << 8 * size) - 1))  # lowest 0 bit of new
            new |= low
        dur = PROG_US[self.timing] * 1000

        def done(off=off, size=size, new=new) -> None:
            self.mem[off : off + size] = new.to_bytes(size, "little")
            self._end_ok()

        self._run(dur, self.part.sectors[idx][2], done, fault, ("program", off, value), off, size)

    # ---------------------------------------------------------------- IWDG
    def _read_iwdg(self, uc, off: int, size: int, _ud) -> int:
        self._tick(self.poll_ns)
        if off == 0x04:
            return self.iwdg.pr
        if off == 0x08:
            return self.iwdg.rlr
        return self.iwdg.status(self.now_ns) if off == 0x0C else 0

    def _write_iwdg(self, uc, off: int, size: int, value: int, _ud) -> None:
        self._tick(self.poll_ns)
        w = self.iwdg
        if off == 0x00:
            w.key(value & 0xFFFF, self.now_ns)
        elif off in (0x04, 0x08):
            reg = "pr" if off == 0x04 else "rlr"
            if not w.unlocked:
                self.violations.append(f"IWDG_{reg.upper()} written while write-protected (ignored)")
            elif reg in w.pending:
                self.violations.append(f"IWDG_{reg.upper()} written while its previous update is pending")
            else:
                w.pending[reg] = (value & (7 if reg == "pr" else 0xFFF), self.now_ns + w.update_ns)

    # ---------------------------------------------------------------- DWT, DEMCR
    def cycles(self) -> int:
        return (self.now_ns * self.core_hz // 1_000_000_000) & 0xFFFFFFFF

    def _read_dwt(self, uc, off: int, size: int, _ud) -> int:
        self._tick(self.poll_ns)
        if off == 0x004:
            if not (self._demcr >> 24) & 1 or not self._dwt_ctrl & 1:
                self.violations.append("DWT_CYCCNT read while the counter is off (DEMCR.TRCENA, DWT_CTRL.CYCCNTENA)")
            return self.cycles()
        return self._dwt_ctrl if off == 0 else 0

    def _write_dwt(self, uc, off: int, size: int, value: int, _ud) -> None:
        if off == 0:
            self._dwt_ctrl = value

    def _read_scs(self, uc, off: int, size: int, _ud) -> int:
        return self._demcr if SCS_BASE + off == DEMCR else 0

    def _write_scs(self, uc, off: int, size: int, value: int, _ud) -> None:
        if SCS_BASE + off == DEMCR:
            self._demcr = value

    # ---------------------------------------------------------------- after a run
    def check(self) -> None:
        """Raise the stop reason of the last run (PowerCut, BusError), if any."""
        exc, self.pending_exception = self.pending_exception, None
        if exc is not None:
            raise exc

    def settle(self) -> None:
        """Let the operation in progress end (time passes with the CPU idle)."""
        if self._busy() and self.busy_until != _FOREVER:
            self.now_ns = self.busy_until
        self._finish_if_done()

    def reboot(self) -> "Stm32f4Flash":
        """The same array after a reset: registers, caches and clock back to their reset values."""
        fresh = Stm32f4Flash(self.part, self.timing, self.core_hz, self.poll_ns, self.protected, self.seed + 1,
                             bytearray(self.mem), tick_banks=self.tick_banks)
        fresh._torn_sectors = set(self._torn_sectors)
        return fresh


_FOREVER = 1 << 62


def _round(n: int) -> int:
    return (n + 0xFFF) // 0x1000 * 0x1000


def erase_ns(nbytes: int, timing: str = "typ", psize_bytes: int = 4) -> int:
    """DS8626 Table 40: the erase time of a sector of ``nbytes`` at that parallelism, in ns."""
    return ERASE_US[nbytes][timing][{1: 0, 2: 1, 4: 2}[psize_bytes]] * 1000


def program_ns(timing: str = "typ") -> int:
    """DS8626 Table 40: one program access (x8/x16/x32), in ns."""
    return PROG_US[timing] * 1000
