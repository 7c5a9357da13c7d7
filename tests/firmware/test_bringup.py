"""The STM32F4 bring-up (firmware_sim/fg_board_stm32f4.c) run in unicorn against a small register model
of RCC, PWR, FLASH_ACR, DBGMCU and IWDG (RM0090): the clock tree, the wait states before the switch, the
part's regulator bits (F405/407 bit 14 only, F42x VOS = 11 awaited on VOSRDY), prefetch off on an
F40x revision A (ES0182), the clock security system on, the HSI fallback reported, the watchdog frozen
in debug, the reset cause decoded from RCC_CSR and the CSS's NMI acknowledged."""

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
        self.hse_ok, self.idcode, self.csr, self.vosrdy = hse_ok, idcode, csr, vosrdy
        self.cr, self.pllcfgr, self.cfgr, self.cir, self.apb1enr = 0x83, 0x24003010, 0, (1 << 7) if cssf else 0, 0
        self.pwr_cr, self.acr, self.apb1_fz, self.iwdg = 0, 0, 0, {}
        self.csr_writes = []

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
            return self.cfgr & ~0xC | ((self.cfgr & 3) << 2)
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
