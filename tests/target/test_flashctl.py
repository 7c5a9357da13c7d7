"""The STM32F4 flash driver (firmware_sim/fg_flash_stm32f4.c) against the register-level model of the
controller (forestgen.target.flashctl) in unicorn: the boards' sector tables are RM0090's, every sector
of every part erases exactly itself in the datasheet's time, programming clears bits only, every error
flag, a stuck BSY and a weak cell end in FG_ERR_FLASH with the reason and a locked controller, the ART
cache never serves a stale line, and the A/B layer installs, confirms and survives a power cut at any
flash operation on the parts' real geometry."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from forestgen.core.paths import REPO_DIR
from forestgen.target import flashctl as fc
from forestgen.update import blob as fb
from forestgen.update.abslots import build_image
from forestgen.update.blob import BaseAbi, Status, base_identity

from helpers import tool_or_skip

sys.path.insert(0, str(REPO_DIR))
from fuzz import seeds  # noqa: E402

pytestmark = pytest.mark.target
S = Status
KEY = seeds.test_key()
HW_TIMEOUT, HW_VERIFY, HW_NOT_ERASED = 1 << 16, 1 << 20, 1 << 21


@pytest.fixture(scope="module", autouse=True)
def _toolchain():
    tool_or_skip("arm-none-eabi-gcc", "the flash rig is built for the Cortex-M4")
    pytest.importorskip("unicorn")


def rig(board="stm32f429", **kw):
    from forestgen.target.flashrig import FlashRig

    return FlashRig(board, **kw)


@pytest.mark.parametrize("board,part", [("stm32f405", "stm32f40x_1m"), ("stm32f407", "stm32f40x_1m"),
                                        ("stm32f429", "stm32f42x_2m")])
def test_board_parts_are_rm0090s_tables(board, part):
    """fg_board_part.c of each board is the RM0090 organisation of the model (sizes, SNB numbers with the
    second bank from 16, RDERR, bank size, DEV_ID)."""
    assert rig(board).part == fc.PARTS[part]


@pytest.mark.parametrize("board", ["stm32f407", "stm32f429"])
def test_every_sector_erases_exactly_itself_in_the_datasheet_time(board):
    r = rig(board)
    part = r.part
    assert r.region(0, len(part.sectors)) == S.OK
    r.flash.mem[:] = b"\x00" * part.size
    for i, (nbytes, snb, _bank) in enumerate(part.sectors):
        start = part.starts()[i]
        t0 = r.flash.now_ns
        assert r.erase(start) == S.OK, (i, r.state())
        took = r.flash.now_ns - t0
        assert r.flash.log[-1] == ("erase", i, fc.erase_ns(nbytes, "typ"))
        assert fc.erase_ns(nbytes) <= took < fc.erase_ns(nbytes) + 20_000_000  # + the blank check's reads
        assert r.flash.mem[start : start + nbytes] == b"\xff" * nbytes
        assert r.flash.mem[:start].count(0xFF) == sum(b for b, _, _ in part.sectors[:i])  # only it, once
        assert r.flash.mem[start + nbytes :].count(0xFF) == 0
    assert r.flash.violations == [] and r.flash.cr & fc.CR_LOCK


def test_program_clears_bits_verifies_and_refuses_a_word_that_is_not_erased():
    r = rig()
    assert r.region(12, 12) == S.OK  # bank 2 of the F429: region offset 0 is chip sector 12
    assert r.erase(0) == S.OK
    data = bytes(range(256)) * 4
    t0 = r.flash.now_ns
    assert r.program(0, data) == S.OK
    assert 256 * fc.program_ns() <= r.flash.now_ns - t0 < 256 * fc.program_ns() + 2_000_000
    assert r.flash.mem[1 << 20 : (1 << 20) + len(data)] == data
    before = bytes(r.flash.mem)
    assert r.program(0, b"\x00" * 4) == S.FLASH and r.state().hw_status == HW_NOT_ERASED
    assert bytes(r.flash.mem) == before
    assert r.program(2, b"\x00" * 4) == S.FLASH and r.program(1 << 20, b"\0" * 4) == S.FLASH  # unaligned, outside
    assert r.erase(4) == S.FLASH  # not a sector start
    assert r.flash.violations == []


ERRORS = ["OPERR", "PGAERR", "PGPERR", "PGSERR", "RDERR"]


@pytest.mark.parametrize("op", ["erase", "program"])
@pytest.mark.parametrize("kind", ERRORS + ["WRPERR", "stuck", "weak"])
def test_every_fault_is_an_error_with_its_reason_and_the_next_operation_works(op, kind):
    protected = {12 + 2} if kind == "WRPERR" else set()  # chip sector 14: region offset 32 KB
    r = rig(protected=protected)
    assert r.region(12, 12) == S.OK and r.erase(0) == S.OK
    addr = 0x8000 if kind == "WRPERR" else 0
    if kind != "WRPERR":
        r.flash.inject(1, kind)
    before = bytes(r.flash.mem)
    st = r.erase(addr) if op == "erase" else r.program(addr, b"\x5a" * 16)
    hw = r.state().hw_status
    assert st == S.FLASH
    if kind == "stuck":
        assert hw & HW_TIMEOUT and not r.flash.cr & fc.CR_LOCK  # FLASH_CR untouched while BSY (bus stall)
        r = r.reboot()  # only a reset ends a stuck operation
        assert r.region(12, 12) == S.OK and r.erase(0) == S.OK
        return
    flag = {"weak": HW_VERIFY}.get(kind) or fc.FLAGS[kind]
    assert hw & flag, (hex(hw), kind)
    assert r.flash.cr & fc.CR_LOCK and not r.flash.sr & fc.SR_ERRORS  # locked, flags cleared
    if kind != "weak":
        assert bytes(r.flash.mem) == before  # nothing written
    if kind == "WRPERR":
        assert r.erase(0x4000) == S.OK and r.program(0x4000, b"\1\2\3\4") == S.OK  # the next sector still works
    else:
        assert r.erase(0) == S.OK and r.program(0, b"\1\2\3\4") == S.OK
    assert r.flash.violations == []


def test_datasheet_maxima_do_not_time_out():
    r = rig(timing="max")
    assert r.region(12, 12) == S.OK
    for addr in (0, 0x10000, 0x20000):  # 16, 64, 128 KB
        assert r.erase(addr) == S.OK
    assert [d for _, _, d in r.flash.log] == [500_000_000, 1_100_000_000, 2_000_000_000]
    assert r.program(0, b"\x11" * 8) == S.OK and r.flash.log[-1][2] == 100_000


def test_the_art_data_cache_never_serves_a_stale_line():
    """With DCEN on, the driver's read-before-write caches the erased lines; after the program the cache
    reset makes the read-back see the programmed words (the model keeps stale lines until DCRST)."""
    r = rig()
    assert r.region(12, 12) == S.OK and r.erase(0) == S.OK
    r.flash.acr = fc.ACR_DCEN | fc.ACR_ICEN | 5
    assert r.program(0, b"\xa5" * 64) == S.OK and r.state().hw_status == 0
    assert r.flash.acr & 0x1FFF == fc.ACR_DCEN | fc.ACR_ICEN | 5  # enables and latency restored
    assert r.erase(0) == S.OK  # the blank check reads through the cache: not the old a5 lines
    assert r.flash.violations == []
    f = fc.Stm32f4Flash(fc.PARTS["stm32f42x_2m"])  # the model itself: without the reset a line is stale
    f.acr = fc.ACR_DCEN
    f._read_mem(None, 0, 4, None)
    f.mem[0:4] = b"\0\0\0\0"
    assert f._read_mem(None, 0, 4, None) == 0xFFFFFFFF


def test_a_wrong_key_locks_the_controller_until_reset():
    from forestgen.target.flashctl import BusError

    f = fc.Stm32f4Flash(fc.PARTS["stm32f40x_1m"])
    f._write_key(fc.KEY1)
    f._write_key(0x12345678)
    with pytest.raises(BusError, match="wrong FLASH_KEYR sequence"):
        f.check()
    f._write_key(fc.KEY1)
    with pytest.raises(BusError, match="locked until reset"):
        f.check()
    g = f.reboot()
    g._write_key(fc.KEY1)
    g._write_key(fc.KEY2)
    assert not g.cr & fc.CR_LOCK


# ------------------------------------------------------------------ the A/B layer on the real geometry

# F429 bank 2 (chip sectors 12-23 from 0x08100000): records in the 16 KB sectors 12 and 13, slots in the
# 128 KB sectors 17 and 18. F407: records in the 128 KB sectors 6, 7 (region from sector 6), slots 8-9 and 10-11.
MAPS = {"stm32f429": ((12, 12), (0x0, 0x4000, 0x20000, 0x40000, 0x20000)),
        "stm32f407": ((6, 6), (0x0, 0x20000, 0x40000, 0x80000, 0x40000))}


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    fp = seeds.random_forest(21, n_features=4, n_updates=2, base_trees=5, update_trees=3, weights=(2, 3))
    folder = tmp_path_factory.mktemp("rigblobs")
    abi = BaseAbi.from_forest(fp)
    images = {}
    for counter, name, n_updates in ((1, "u1", 1), (2, "u12", 2)):  # two releases: one blob, then both
        release = type(fp).from_words(fp.segments[: 1 + n_updates], fp.input_frac_bits, fp.leaf_frac_bits)
        images[name] = build_image([p.read_bytes() for p in fb.export_blobs(
            release, folder, n_selftest=6, key=KEY, security_counter=counter, prefix=f"r{counter}",
            device_id=seeds.TEST_DEVICE_ID)])
    X = np.random.default_rng(0).integers(-3000, 3000, (12, 4)).astype(np.int16)
    prefix = [type(fp).from_words(fp.segments[:k], fp.input_frac_bits, fp.leaf_frac_bits) for k in (1, 2, 3)]
    return {"fp": fp, "abi": abi, "base_id": base_identity(fp.segments[:1], abi), **images, "X": X,
            "y": {"base": prefix[0].predict_q(X), "u1": prefix[1].predict_q(X), "u12": prefix[2].predict_q(X)}}


def ab_device(model, board="stm32f429", flash=None):
    from forestgen.target.flashrig import FlashRig

    r = FlashRig(board, flash=flash)
    (first, n), ab_map = MAPS[board]
    assert r.region(first, n) == S.OK
    assert r.boot(ab_map, model["fp"].segments[0], model["abi"], KEY.public_key, model["base_id"],
                  seeds.TEST_DEVICE_ID) == S.OK
    return r


def runs(r, model, name) -> bool:
    return [r.predict(x) for x in model["X"]] == list(model["y"][name])


@pytest.mark.parametrize("board", ["stm32f429", "stm32f407"])
def test_ab_install_confirm_reboot_on_the_real_geometry(model, board):
    r = ab_device(model, board)
    if board == "stm32f407":  # one bank: the tick reads it, so erasing waits for the hold
        assert r.hold(False, tick_banks=1) == S.OK and r.install(model["u1"]) == S.BANK
        assert r.hold(True, tick_banks=1) == S.OK
    assert runs(r, model, "base")
    assert r.install(model["u1"]) == S.OK and r.state().trial == 1 and runs(r, model, "u1")
    assert r.confirm() == S.OK
    r = r.reboot()
    (first, n), ab_map = MAPS[board]
    assert r.region(first, n) == S.OK
    assert r.boot(ab_map, model["fp"].segments[0], model["abi"], KEY.public_key, model["base_id"],
                  seeds.TEST_DEVICE_ID) == S.OK
    assert r.state().boot == 1 and runs(r, model, "u1")  # FG_AB_BOOT_CONFIRMED
    # both slots share a bank (the F429's bank 2, the F407's only bank): the tick walks the active image
    # there, so the next erase waits for the hold
    assert r.install(model["u12"]) == S.BANK and runs(r, model, "u1")
    assert r.hold(True, tick_banks=1 if board == "stm32f407" else 0) == S.OK
    assert r.install(model["u12"]) == S.OK and r.confirm() == S.OK and runs(r, model, "u12")
    erased = [i for kind, i, _ in r.flash.log if kind == "erase"]
    slot_sectors = {"stm32f429": {17, 18}, "stm32f407": {8, 9, 10, 11}}[board]
    assert set(erased) <= slot_sectors | {12, 13, 6, 7}
    assert r.flash.violations == []


def test_ab_install_refuses_a_bank_the_tick_reads(model):
    """On the F429 the region is bank 2: with the tick declared reading it (its active image there), an
    erase is FG_ERR_BANK and nothing is erased."""
    r = ab_device(model)
    assert r.hold(False, tick_banks=1) == S.OK
    before = bytes(r.flash.mem)
    assert r.install(model["u1"]) == S.BANK and bytes(r.flash.mem) == before and runs(r, model, "base")


def _install_ops(model) -> list[tuple[str, int]]:
    """The flash operations of installing and confirming u12 over a confirmed u1, in order: (kind, target)
    with target the sector index of an erase, the chip offset of a program."""
    r = ab_device(model)
    assert r.install(model["u1"]) == S.OK and r.confirm() == S.OK and r.hold(True) == S.OK
    n0 = len(r.flash.log)
    assert r.install(model["u12"]) == S.OK and r.confirm() == S.OK
    return [(kind, target) for kind, target, _ in r.flash.log[n0:]]


def _phase(kind: str, target: int) -> str:
    """Which step an operation of the F429 map belongs to (records in sectors 12-13, the slot at 17-18)."""
    if kind == "erase":
        return "erase slot" if target >= 17 else "erase records"
    return "program record" if target < (1 << 20) + 0x8000 else "program image"


def test_ab_survives_a_power_cut_at_any_flash_operation(model):
    """u1 confirmed, then u12 installed and confirmed with the power cut during flash operation k (erase or
    word program, torn as the model tears it), k spread over the whole sequence and every step of it (slot
    erase, image words, the TEST record, the CONFIRMED record): after the reboot the device runs u1 - the
    torn operation never completed, so u12's CONFIRMED record never did - never a mix, never the base,
    the security floor that of u1; then an install of u12 succeeds. Without a cut the reboot runs u12."""
    r = ab_device(model)
    assert r.install(model["u1"]) == S.OK and r.confirm() == S.OK
    snapshot = bytes(r.flash.mem)
    ops = _install_ops(model)
    total = len(ops)
    records = [i + 1 for i, (kind, target) in enumerate(ops) if _phase(kind, target) == "program record"]
    cuts = sorted({1, 2, total // 3, total // 2, *records[:2], *records[-9:], *np.linspace(3, total - 10, 10).astype(int)})
    phases = set()
    for k in [*cuts, None]:
        f = fc.Stm32f4Flash(fc.PARTS["stm32f42x_2m"], mem=bytearray(snapshot), seed=int(k or 0))
        d = ab_device(model, flash=f)
        assert d.hold(True) == S.OK
        if k is None:
            assert d.install(model["u12"]) == S.OK and d.confirm() == S.OK
        else:
            phases.add(_phase(*ops[k - 1]))
            f.cut(int(k), fraction=0.3 + 0.4 * (k % 2))
            with pytest.raises(fc.PowerCut):
                if d.install(model["u12"]) == S.OK:
                    d.confirm()
        d = ab_device(model, flash=f.reboot())
        if k is None:
            assert runs(d, model, "u12") and d.state().security_floor == 2
            continue
        assert runs(d, model, "u1") and d.state().security_floor == 1, k
        assert d.hold(True) == S.OK and d.install(model["u12"]) == S.OK and d.confirm() == S.OK, k
        assert runs(d, model, "u12") and d.flash.violations == [], k
    assert phases == {"erase slot", "program image", "program record"}


# ------------------------------------------------------------------ the clinic path's standstill hold, the IWDG

PART_OF = {"stm32f407": "stm32f40x_1m", "stm32f429": "stm32f42x_2m"}
IWDG_LOOP_NS = 50 * 32 * 10**9 // 47_000  # fg_board_stm32f4.c: reload 50 at LSI/32, the fastest LSI


def _walk_then_stand(n_walk: int, n_still: int) -> np.ndarray:
    """Raw samples (3 channels, Q9.6 deg): walking (10 deg steps), then standing within ±1 deg (< still_q6 128)."""
    rng = np.random.default_rng(1)
    walk = (np.arange(n_walk)[:, None] * 640 % 6400 + np.array([0, 1000, -1000])).astype(np.int16)
    still = (np.array([300, -500, 200]) + rng.integers(-64, 64, (n_still, 3))).astype(np.int16)
    return np.vstack([walk, still])


def _hold(r, still_ticks=20, step=100, cmd=300) -> list[int]:
    """Request the hold and run the tick (fg_hold_output) through a walk and a standstill: its outputs."""
    assert r.request(True) == S.OK
    return r.tick(_walk_then_stand(30, still_ticks + 10), [cmd] * (40 + still_ticks))


@pytest.mark.parametrize("board", ["stm32f407", "stm32f429"])
def test_clinic_hold_installs_only_held_and_the_iwdg_spans_each_stalling_erase(model, board):
    """The clinic path's standstill hold (fg_hold.c in the rig) on the real geometry at the datasheet's maximum
    flash times, the IWDG started by fg_board_watchdog_start (34 ms at the fastest LSI) and the tick modelled as
    feeding it whenever it can run. The install is refused (FG_ERR_BANK, nothing erased) while the hold is only
    requested and the user walks; the tick grants it only after 20 still steps, ramping 300 -> 0 by 100 per tick,
    then commands 0; every erase of a bank the tick reads then runs with the hold acknowledged and the IWDG
    reloaded with the 4095 window (2.79 s > the 2 s of a 128 KB sector), none trips it, the 34 ms timeout is back
    after each; the release ramps the torque from 0. F407: the tick's code shares the region's one bank, every
    erase needs the hold. F429: the first install (base active, bank 2 unread by the tick) needs none; the
    second (the active image in bank 2) does. Both then boot the confirmed image after a reset."""
    (first, n), ab_map = MAPS[board]
    single = board == "stm32f407"
    f = fc.Stm32f4Flash(fc.PARTS[PART_OF[board]], "max")
    r = ab_device(model, board, flash=f)
    assert r.watchdog() == S.OK and f.iwdg.running and f.iwdg.loaded_ns == IWDG_LOOP_NS
    assert r.standstill(20, 128, 100, tick_banks=1 if single else 0) == 0
    for name, needs_hold in (("u1", single), ("u12", True)):
        if needs_hold:
            before = bytes(f.mem)
            assert r.install(model[name]) == S.BANK and bytes(f.mem) == before  # no hold asked
            assert r.request(True) == S.OK
            assert r.tick(_walk_then_stand(30, 0), [300] * 30) == [300] * 30  # walking: passed, not granted
            assert r.install(model[name]) == S.BANK and bytes(f.mem) == before
            out = _hold(r)
            assert out == [300] * 50 + [200, 100] + [0] * 8, out  # 20 still steps, the ramp, then held at 0
            assert r.tick(_walk_then_stand(5, 0), [300] * 5) == [0] * 5  # held whatever the user does now
        n0 = len(f.erases)
        f.tick_banks = frozenset({0}) if name == "u1" else frozenset({0, 1})  # F429: the tick walks bank 2 now
        assert r.install(model[name]) == S.OK and r.confirm() == S.OK and runs(r, model, name)
        erases = f.erases[n0:]
        assert erases and f.iwdg.resets == [] and f.violations == []
        stalling = [e for e in erases if e[1] in f.tick_banks]
        assert [e[2] for e in stalling] == [1] * len(stalling)  # every stalling erase: the hold acknowledged
        assert all(e[3] > fc.erase_ns(part_bytes, "max") for e in stalling
                   for part_bytes in [f.part.sectors[e[0]][0]])
        assert len(stalling) == (len(erases) if needs_hold else 0)
        assert f.iwdg.timeout_ns(f.now_ns) == IWDG_LOOP_NS  # restored after every erase
        if needs_hold:
            assert r.request(False) == S.OK
            assert r.tick(_walk_then_stand(0, 6), [300] * 6) == [100, 200, 300, 300, 300, 300]  # from 0, slewed
    r = r.reboot()
    assert r.region(first, n) == S.OK
    assert r.boot(ab_map, model["fp"].segments[0], model["abi"], KEY.public_key, model["base_id"],
                  seeds.TEST_DEVICE_ID) == S.OK and r.state().boot == 1 and runs(r, model, "u12")


def test_an_erase_of_the_ticks_bank_without_the_window_trips_the_iwdg():
    """The model's IWDG is not a formality: on the F407 an erase of the code's bank that the driver runs without
    the tick's hold (no window) stalls the modelled tick for the 2 s sector erase and the 34 ms watchdog resets
    the part; an erase of the same sector with the F429's other bank for code stalls nothing and never trips it."""
    r = rig("stm32f407", timing="max")
    assert r.region(6, 6) == S.OK and r.watchdog() == S.OK
    with pytest.raises(fc.WatchdogReset):
        r.erase(0x40000)  # chip sector 8, 128 KB, in the tick's bank 0
    assert len(r.flash.iwdg.resets) == 1
    assert r.flash.iwdg.resets[0] - r.flash.iwdg.reload_ns == IWDG_LOOP_NS
    r = rig("stm32f429", timing="max")
    assert r.region(12, 12) == S.OK and r.watchdog() == S.OK and r.erase(0x20000) == S.OK  # bank 2
    assert r.flash.iwdg.resets == [] and r.flash.erases[-1][1] == 1
