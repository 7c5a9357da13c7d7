"""The STM32F4 bring-up (firmware_sim/fg_board_stm32f4.c) run in unicorn against a small register model
of RCC, PWR, FLASH_ACR, DBGMCU and IWDG (RM0090): the clock tree, the wait states before the switch, the
part's regulator bits (F405/407 bit 14 only, F42x VOS = 11 awaited on VOSRDY), prefetch off on an
F40x revision A (ES0182), the clock security system on, the HSI fallback reported, the watchdog frozen
in debug, the reset cause decoded from RCC_CSR and the CSS's NMI acknowledged; and the product image (the example firmware
for the STM32F407) booted from its vector table with the crystal failing while its control loop runs."""

from __future__ import annotations

import pytest

from forestgen.target.boards import build_board_image

from helpers import tool_or_skip

pytestmark = pytest.mark.target

HARNESS = r"""
#include <stdint.h>
#include "fg_board.h"
int16_t fg_t_in[4];
int32_t fg_t_run(const int16_t *in);
int32_t fg_t_run(const int16_t *in)
{
    switch (in[0]) {
    case 0: return (int32_t)fg_board_clock_init();
    case 1: return (int32_t)fg_board_clock_source();
    case 2: return (int32_t)fg_board_reset_cause();
    case 3: return (int32_t)fg_board_nmi_cause();
    case 4: fg_board_watchdog_start(); return 0;
    default: return -1;
    }
}
int main(void)
{
    for (;;) {
        (void)fg_t_run(fg_t_in);
    }
}
"""

RCC, PWR, FLASH, DBGMCU, IWDG = 0x40023800, 0x40007000, 0x40023C00, 0xE0042000, 0x40003000


class Rcc:
    """RCC_CR (HSEON/HSERDY, PLLON/PLLRDY, CSSON), PLLCFGR, CFGR (SW -> SWS), CIR (CSSF/CSSC), APB1ENR, CSR
    (flags, RMVF); PWR_CR / PWR_CSR.VOSRDY; FLASH_ACR; DBGMCU_IDCODE / APB1_FZ; IWDG."""

    def __init__(self, hse_ok=True, idcode=0x10070413, csr=0, cssf=False, vosrdy=True):
        self.idcode, self.vosrdy = idcode, vosrdy
        self.reset(hse_ok, csr)
        self.cir = (1 << 7) if cssf else 0

    def reset(self, hse_ok=True, csr=0):
        """A system reset: every register at its reset value, the reset flags ``csr`` (RCC_CSR) set."""
        self.hse_ok, self.csr, self.sws_hsi = hse_ok, csr, False
        self.cr, self.pllcfgr, self.cfgr, self.cir, self.apb1enr = 0x83, 0x24003010, 0, 0, 0
        self.pwr_cr, self.acr, self.apb1_fz, self.iwdg = 0, 0, 0, {}
        self.csr_writes = []

    def fail_hse(self):
        """The crystal stops with the clock security system on (RM0090 6.2.7): HSE and the PLL it feeds off,
        HSERDY clear, SYSCLK switched to the HSI (SWS = 00), CSSF set (the NMI)."""
        assert self.cr & (1 << 19), "CSSON is off: the hardware would not notice"
        self.hse_ok, self.sws_hsi = False, True
        self.cr &= ~((1 << 16) | (1 << 24))
        self.cir |= 1 << 7

    def attach(self, uc):
        uc.mmio_map(RCC, 0x400, self._rd_rcc, None, self._wr_rcc, None)
        uc.mmio_map(PWR, 0x400, self._rd_pwr, None, self._wr_pwr, None)
        uc.mmio_map(FLASH, 0x400, lambda *a: self.acr, None, self._wr_acr, None)
        uc.mmio_map(DBGMCU, 0x1000, self._rd_dbg, None, self._wr_dbg, None)
        uc.mmio_map(IWDG, 0x400, lambda uc, off, s, u: 0, None, self._wr_iwdg, None)

    def check(self):
        pass

    def _rd_rcc(self, uc, off, size, _u):
        if off == 0x00:
            hse = (1 << 17) if self.hse_ok and self.cr & (1 << 16) else 0
            pll = (1 << 25) if self.cr & (1 << 24) else 0
            return self.cr | hse | pll
        if off == 0x04:
            return self.pllcfgr
        if off == 0x08:
            return self.cfgr & ~0xC | (0 if self.sws_hsi else (self.cfgr & 3) << 2)
        return {0x0C: self.cir, 0x40: self.apb1enr, 0x74: self.csr}.get(off, 0)

    def _wr_rcc(self, uc, off, size, value, _u):
        if off == 0x00:
            self.cr = value & ~((1 << 17) | (1 << 25))
        elif off == 0x04:
            self.pllcfgr = value
        elif off == 0x08:
            self.cfgr = value
        elif off == 0x0C:
            if value & (1 << 23):
                self.cir &= ~(1 << 7)
        elif off == 0x40:
            self.apb1enr = value
        elif off == 0x74:
            self.csr_writes.append(value)
            if value & (1 << 24):
                self.csr = 0

    def _rd_pwr(self, uc, off, size, _u):
        if off == 0:
            return self.pwr_cr
        return (1 << 14) if self.vosrdy and self.cr & (1 << 24) else 0

    def _wr_pwr(self, uc, off, size, value, _u):
        if off == 0:
            self.pwr_cr = value

    def _wr_acr(self, uc, off, size, value, _u):
        if off == 0:
            self.acr = value & ~((1 << 11) | (1 << 12))

    def _rd_dbg(self, uc, off, size, _u):
        return {0: self.idcode, 8: self.apb1_fz}.get(off, 0)

    def _wr_dbg(self, uc, off, size, value, _u):
        if off == 8:
            self.apb1_fz = value

    def _wr_iwdg(self, uc, off, size, value, _u):
        self.iwdg.setdefault(off, []).append(value)


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    tool_or_skip("arm-none-eabi-gcc", "the bring-up is built for the Cortex-M4")
    pytest.importorskip("unicorn")
    d = tmp_path_factory.mktemp("bringup")
    (d / "fg_t.c").write_text(HARNESS)
    return {b: build_board_image(b, [d / "fg_t.c"], d / b, name=f"bringup_{b}") for b in ("stm32f407", "stm32f429")}


def run(image, model, *cmds):
    from forestgen.target.emulator import Emulator

    emu = Emulator(image, "fg_t_run", input_symbol="fg_t_in", count=False, devices=[model])
    return [emu.call([c, 0, 0, 0])[0] & 0xFFFFFFFF for c in cmds]


@pytest.mark.parametrize("board", ["stm32f407", "stm32f429"])
def test_clock_tree_wait_states_regulator_and_css(images, board):
    m = Rcc(idcode=0x10070413 if board == "stm32f407" else 0x10030419)
    hz, src = run(images[board], m, 0, 1)
    assert (hz, src) == (168_000_000, 0)  # FG_CLOCK_PLL_HSE
    p = m.pllcfgr
    assert (p & 0x3F, (p >> 6) & 0x1FF, (p >> 16) & 3, (p >> 24) & 0xF, (p >> 22) & 1) == (8, 336, 0, 7, 1)
    assert m.acr & 0xF == 5 and m.acr & (1 << 8) and m.acr & (1 << 9) and m.acr & (1 << 10)
    assert m.cfgr & 3 == 2 and (m.cfgr >> 10) & 7 == 5 and (m.cfgr >> 13) & 7 == 4  # PLL, APB1 /4, APB2 /2
    assert m.cr & (1 << 19)  # CSSON
    vos = (m.pwr_cr >> 14) & 3
    assert vos == (1 if board == "stm32f407" else 3)  # F405/407: bit 15 reserved, never written


def test_f40x_revision_a_runs_without_prefetch(images):
    m = Rcc(idcode=0x10000413)  # REV_ID 0x1000: revision A
    assert run(images["stm32f407"], m, 0)[0] == 168_000_000
    assert not m.acr & (1 << 8) and m.acr & (1 << 9)


def test_f42x_waits_for_the_regulator(images):
    m = Rcc(idcode=0x10030419, vosrdy=False)
    hz, src = run(images["stm32f429"], m, 0, 1)
    assert (hz, src) == (16_000_000, 2) and not m.cr & (1 << 24)  # HSI only, PLL off: never 168 MHz on scale 3


def test_crystal_failure_is_reported_not_hidden(images):
    m = Rcc(hse_ok=False)
    hz, src = run(images["stm32f407"], m, 0, 1)
    assert (hz, src) == (168_000_000, 1) and not m.cr & (1 << 19)  # FG_CLOCK_PLL_HSI: main applies no torque


@pytest.mark.parametrize("csr,cause", [(1 << 29 | 1 << 26, 2), (1 << 30, 2), (1 << 27 | 1 << 25 | 1 << 26, 0),
                                       (1 << 26, 1), (1 << 28 | 1 << 26, 4), (1 << 25 | 1 << 26, 5), (1 << 31, 6),
                                       (0, 4)])
def test_reset_cause_from_rcc_csr(images, csr, cause):
    m = Rcc(csr=csr)
    assert run(images["stm32f407"], m, 2) == [cause] and m.csr_writes[-1] & (1 << 24)  # flags cleared (RMVF)


def test_css_nmi_is_acknowledged_and_the_watchdog_frozen_in_debug(images):
    m = Rcc(cssf=True)
    assert run(images["stm32f407"], m, 3, 3, 4) == [1, 0, 0]  # FG_NMI_CLOCK once, then acknowledged
    assert m.apb1_fz & (1 << 12) and m.iwdg[0][0] == 0xCCCC


# ------------------------------------------------ the crystal fails while the control loop runs

SCS, SENTINEL, EXC_RETURN_MSP = 0xE000E000, 0x30000000, 0xFFFFFFF9
RCC_CSR_PINRSTF, RCC_CSR_PORRSTF, RCC_CSR_SFTRSTF = 1 << 26, 1 << 27, 1 << 28
NMI_TO_MOTOR_OFF = 16  # instructions from the NMI vector to the motor hook's store, inclusive (gcc -Os: 14)


class Scs:
    """The Cortex-M4 system control space the firmware touches: SysTick, SCB (SHCSR, CCR, SHPR3, fault status,
    AIRCR), CPACR and an 8-region MPU; AIRCR = 0x05FA0004 (SYSRESETREQ) stops the core."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.regs, self.reset_requested = {0xD90: 8 << 8}, False  # MPU_TYPE: 8 regions

    def attach(self, uc):
        uc.mmio_map(SCS, 0x1000, lambda uc, off, s, u: self.regs.get(off, 0), None, self._wr, None)

    def _wr(self, uc, off, size, value, _u):
        self.regs[off] = value
        if off == 0xD0C and value == 0x05FA0004:
            self.reset_requested = True
            uc.emu_stop()


class Stm32f407:
    """The example firmware's ELF (examples/m4_firmware, BOARD=stm32f407, its board_hooks_stm32f4.c) on a
    Cortex-M4 in unicorn with the Rcc and Scs models: booted from its vector table, its SysTick taken at the
    main loop's wfi (the handler called below the interrupted stack and the caller-saved registers restored
    after it: what the core's exception entry and return preserve), an exception entered as the core does (a
    basic or FPU frame stacked on the
    interrupted stack, EXC_RETURN in LR, IPSR, PC from the vector table), and every store to the motor hook's
    enable line and set-point and to fg_fault_record logged with the instruction count since the NMI."""

    def __init__(self, elf, rcc):
        import capstone
        import unicorn
        from elftools.elf.elffile import ELFFile
        from unicorn import arm_const

        self.u, self.a, self.rcc, self.scs = unicorn, arm_const, rcc, Scs()
        uc = self.uc = unicorn.Uc(unicorn.UC_ARCH_ARM, unicorn.UC_MODE_THUMB | unicorn.UC_MODE_MCLASS)
        uc.ctl_set_cpu_model(arm_const.UC_CPU_ARM_CORTEX_M4)
        for origin, size in ((0x08000000, 1 << 20), (0x20000000, 128 << 10), (0x10000000, 64 << 10), (SENTINEL, 0x1000)):
            uc.mem_map(origin, size)
        with open(elf, "rb") as fh:
            f = ELFFile(fh)
            for seg in f.iter_segments():
                if seg["p_type"] == "PT_LOAD" and seg["p_filesz"]:
                    uc.mem_write(seg["p_paddr"], seg.data())
            self.sym = {s.name: (s["st_value"] & ~1, s["st_size"]) for s in f.get_section_by_name(".symtab").iter_symbols()}
        rcc.attach(uc)
        self.scs.attach(uc)
        main, size = self.sym["main"]
        cs = capstone.Cs(capstone.CS_ARCH_ARM, capstone.CS_MODE_THUMB | capstone.CS_MODE_MCLASS)
        self.wfi = next(i.address for i in cs.disasm(bytes(uc.mem_read(main, size)), main) if i.mnemonic == "wfi")
        self.log, self.insns, self.in_halt, self.raw, self.button = [], None, 0, None, 0
        for name in ("fg_app_motor_enabled", "fg_app_motor_setpoint_nm", "fg_fault_record"):
            addr, size = self.sym[name]
            uc.hook_add(unicorn.UC_HOOK_MEM_WRITE, lambda uc, acc, a, s, v, name: self.log.append((self.insns, name, v)),
                        name, begin=addr, end=addr + size - 1)
        uc.hook_add(unicorn.UC_HOOK_CODE, lambda uc, addr, s, _u: uc.emu_stop(), begin=self.wfi, end=self.wfi)
        halt, halt_size = self.sym["fg_fault_halt"]
        uc.hook_add(unicorn.UC_HOOK_CODE, self._on_halt, begin=halt, end=halt + halt_size - 1)

    def _on_halt(self, uc, addr, size, _u):
        self.in_halt += 1
        if self.in_halt > 200:  # spinning in fg_fault_halt: nothing more happens
            uc.emu_stop()

    def reg(self, name, value=None):
        r = getattr(self.a, f"UC_ARM_REG_{name}")
        if value is not None:
            self.uc.reg_write(r, value)
        return self.uc.reg_read(r)

    def word(self, addr):
        return int.from_bytes(self.uc.mem_read(addr, 4), "little")

    def record(self):
        raw = self.uc.mem_read(self.sym["fg_fault_record"][0], 48)
        return dict(zip(("magic", "count", "kind", "cfsr", "hfsr", "mmfar", "bfar", "pc", "lr", "nmi", "detail",
                         "check"), (int.from_bytes(raw[i:i + 4], "little") for i in range(0, 48, 4))))

    def writes(self, name, since=0):
        """(instructions since the NMI or None, value) of every store to ``name`` from log entry ``since``."""
        return [(n, v) for n, what, v in self.log[since:] if what == name]

    def _go(self, pc, count=0):
        self.uc.emu_start(pc | 1, SENTINEL, count=count)
        return self.reg("PC")

    def boot(self):
        """Power-on or system reset: SP and PC from the vector table, thread mode, PRIMASK clear."""
        for r, v in (("IPSR", 0), ("PRIMASK", 0), ("CONTROL", 0), ("LR", 0xFFFFFFFF), ("SP", self.word(0x08000000))):
            self.reg(r, v)
        self.in_halt = 0
        return self._go(self.word(0x08000004), count=20_000_000)

    def tick(self, step, count=2_000_000):
        """At the main loop's wfi: the sensors' DMA writes sample ``step``, SysTick fires, the loop resumes and
        runs the step up to the next wfi (or ``count`` instructions, or to where it stops)."""
        ctx = {r: self.reg(r) for r in ("R0", "R1", "R2", "R3", "R12", "SP", "LR", "XPSR")}
        self.uc.mem_write(self.sym["fg_app_sensor_dma"][0], self.raw[step].astype("<i2").tobytes())
        self.uc.mem_write(self.sym["fg_app_resume_button"][0], self.button.to_bytes(4, "little"))
        self.reg("SP", (ctx["SP"] - 32) & ~7)
        self.reg("LR", SENTINEL | 1)
        self._go(self.sym["SysTick_Handler"][0], count=100_000)
        for r, v in ctx.items():
            self.reg(r, v)
        return self._go(self.wfi + 2, count=count)

    def run(self, steps, first=0):
        """Up to ``steps`` control steps from the wfi; the steps run (stops early where the loop stops)."""
        n = 0
        while n < steps and self.reg("PC") == self.wfi and not self.scs.reset_requested:
            self.tick(first + n)
            n += 1
        return n

    def exception(self, number):
        """Enter exception ``number`` here, as the core does (ARMv7-M B1.5.6)."""
        sp, fpca = self.reg("SP"), self.reg("CONTROL") & 4
        size = 0x68 if fpca else 0x20
        frame = (sp - size) & ~7
        xpsr = self.reg("XPSR") | ((1 << 9) if (sp - size) & 4 else 0)
        words = [self.reg(r) for r in ("R0", "R1", "R2", "R3", "R12", "LR")] + [self.reg("PC"), xpsr]
        self.uc.mem_write(frame, b"".join(w.to_bytes(4, "little") for w in words))
        self.reg("SP", frame)
        self.reg("LR", 0xFFFFFFE9 if fpca else EXC_RETURN_MSP)
        self.reg("IPSR", number)
        self.insns, self.frame_pc = 0, words[6]
        hook = self.uc.hook_add(self.u.UC_HOOK_CODE, self._count)
        try:
            return self._go(self.word(0x08000000 + 4 * number), count=100_000)
        finally:
            self.uc.hook_del(hook)
            self.insns = None

    def _count(self, uc, addr, size, _u):
        self.insns += 1


@pytest.fixture(scope="module")
def product(tmp_path_factory):
    """The example firmware for the STM32F407 (gcc, its STM32F4 hooks) around an 8-tree export, and 2014001's
    C4 recording quantised as its sensors deliver it."""
    tool_or_skip("arm-none-eabi-gcc", "the STM32F407 image")
    tool_or_skip("make", "the example's build")
    pytest.importorskip("unicorn")
    from forestgen.codegen.export import read_manifest
    from forestgen.device.features import DeviceFeatureConfig, quantize_sensors
    from forestgen.firmware.host import trial_signals
    from forestgen.firmware.qemu import build_example, stage_model

    from helpers import base_and_bad_update

    d = tmp_path_factory.mktemp("hse")
    export = base_and_bad_update(d / "base", d / "upd", "qm", "qupd", n_trees=8)[0]
    elf = build_example(stage_model(export, "qm", d / "model"), "qm", d / "build", "stm32f407", "gcc")
    cfg = DeviceFeatureConfig.from_manifest(read_manifest(export, "qm"), 1000, 6.0)
    return elf, quantize_sensors(trial_signals("2014001", "C4", cfg.channels, 1000).angles_deg)


def test_the_crystal_failing_in_the_loop_stops_the_motor_resets_and_the_next_boot_applies_no_torque(product):
    """The product image boots on a power-on with the crystal running (PLL from the HSE, CSSON) and drives the
    motor for 400 steps; the crystal then dies in the middle of a step: CSSF, the core on the HSI, the NMI entered
    as the core does. The NMI's path writes the motor hook's enable line off within NMI_TO_MOTOR_OFF instructions,
    before anything else it stores (the fault record, the reset request); the record names the clock (NMI, the
    board's cause FG_NMI_CLOCK, the interrupted PC), CSSF is acknowledged, AIRCR.SYSRESETREQ is written. The next
    boot (a software reset, the crystal still dead: HSERDY never sets) runs the PLL from the HSI, never enables the
    motor and writes no torque - even with the resume button held - and stops in fg_fault_halt on
    FG_FAULT_SW_CLOCK."""
    elf, raw = product
    m = Rcc(csr=RCC_CSR_PORRSTF | RCC_CSR_PINRSTF)
    core = Stm32f407(elf, m)
    core.raw = raw
    assert core.boot() == core.wfi and m.cr & (1 << 19) and m.pllcfgr & (1 << 22)  # the loop, on the crystal, CSSON
    assert core.run(400) == 400 and core.writes("fg_app_motor_enabled")[-1] == (None, 1)  # on at the power-on
    assert sum(v != 0 for _, v in core.writes("fg_app_motor_setpoint_nm")) > 100  # torque flowed
    assert core.tick(400, count=300) != core.wfi  # 300 instructions into step 401 (features, walk)
    m.fail_hse()
    mark = len(core.log)
    core.exception(2)
    assert core.scs.reset_requested  # AIRCR.SYSRESETREQ
    motor = core.writes("fg_app_motor_enabled", mark)
    assert motor and motor[0][1] == 0 and motor[0][0] <= NMI_TO_MOTOR_OFF
    record_stores = [n for n, _ in core.writes("fg_fault_record", mark)]
    setpoint = core.writes("fg_app_motor_setpoint_nm", mark)
    assert record_stores and min(record_stores) > max(motor[0][0], setpoint[0][0])  # the motor off first
    assert [v for _, v in setpoint] == [0]  # the set-point zeroed with it, nothing written after
    rec = core.record()
    assert (rec["kind"], rec["nmi"], rec["pc"], rec["count"]) == (2, 1, core.frame_pc, 1)  # NMI, FG_NMI_CLOCK
    assert not m.cir & (1 << 7)  # CSSF acknowledged (CSSC)
    # the reset: the crystal stays dead, SRAM (the fault record in .noinit) survives
    m.reset(hse_ok=False, csr=RCC_CSR_SFTRSTF | RCC_CSR_PINRSTF)
    core.scs.reset()
    mark = len(core.log)
    core.button = 1  # the user asks to resume torque
    core.boot()
    assert core.run(200) == 0  # the loop never starts
    assert core.writes("fg_app_motor_enabled", mark) == [(None, 0)] * len(core.writes("fg_app_motor_enabled", mark))
    assert all(v == 0 for _, v in core.writes("fg_app_motor_setpoint_nm", mark))
    assert not m.pllcfgr & (1 << 22) and m.pllcfgr & 0x3F == 16 and not m.cr & (1 << 19)  # PLL from the HSI
    halt, size = core.sym["fg_fault_halt"]
    assert halt <= core.reg("PC") < halt + size and core.record()["kind"] == 0x101  # FG_FAULT_SW_CLOCK
