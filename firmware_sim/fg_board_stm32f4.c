/*
 * fg_board_stm32f4.c - STM32F405/407/429 bring-up for the forestgen firmware (RM0090 register map).
 *
 * Clock: HSE crystal (FG_HSE_HZ, default 8 MHz) -> PLL (M = HSE/1 MHz, N = 336, P = 2, Q = 7) ->
 * SYSCLK = HCLK = 168 MHz, APB1 = 42 MHz, APB2 = 84 MHz, 48 MHz for USB/SDIO. If the crystal does
 * not start within FG_HSE_TIMEOUT polls, the PLL runs from the 16 MHz HSI (M = 16): still 168 MHz,
 * with the RC's accuracy (about 1 %, fg_board_clock_source() == FG_CLOCK_PLL_HSI). If the PLL does
 * not lock, the core stays on the HSI at 16 MHz (FG_CLOCK_HSI) and the caller derives SysTick from
 * the returned frequency, so the loop rate stays right.
 * Flash: 5 wait states (168 MHz at 2.7-3.6 V, RM0090 table 10), set and read back BEFORE the switch;
 * ART accelerator: prefetch, instruction and data cache (caches reset first).
 * Voltage: regulator scale 1 (needed above 144 MHz): the part's VOS bits (F405/407: bit 14 only, bit 15 is
 * reserved; F42x/43x: VOS = 11, applied once the PLL is on and awaited on PWR_CSR.VOSRDY before the switch);
 * no over-drive (F429 only needs it above 168 MHz).
 * Prefetch: on, except on STM32F40x revision A (DBGMCU_IDCODE REV_ID 0x1000), whose prefetch erratum
 * (ES0182) asks for it off. Clock security system: on once the crystal runs (RCC_CR.CSSON): an HSE failure
 * switches the core to the HSI and raises the NMI - the fault path (fg_fault.c) puts the motor in its safe
 * state; at the next boot the crystal does not start, the PLL runs from the HSI and main applies no torque
 * (fg_board_clock_source() != FG_CLOCK_PLL_HSE: the RC's -8/+4.5 % over temperature would scale the loop
 * rate and every deg/s feature). fg_board_reset_cause(): RCC_CSR's flags, then cleared (RMVF).
 * Watchdog: IWDG on the ~32 kHz LSI (frozen while a debugger halts the core: DBGMCU_APB1_FZ), prescaler
 * /32 (~1 ms per count), reload FG_IWDG_RELOAD
 * (default 50: ~50 ms, i.e. 50 missed 1 kHz steps; the LSI spreads 17-47 kHz, so 34-94 ms).
 * fg_board_watchdog_window(1) raises the reload to FG_IWDG_WINDOW_RELOAD (4095: 2.79-7.7 s) for an erase
 * of a bank the tick reads, whose stall (up to 2 s for a 128 KB sector) leaves nothing able to feed the
 * watchdog; (0) restores FG_IWDG_RELOAD. The flash driver calls it around every erase it runs while the
 * tick holds the motor (fg_flash_t.tick_hold: fg_flash_stm32f4.h), so the long timeout covers that erase
 * only; it masks interrupts for its register sequence (the tick may call it too: docs/personalise.md
 * "Single-bank parts").
 * Flash banks (RM0090 "Embedded flash memory"): F405/407 one bank of 1 MB (sectors 0-3 16 KB, 4 64 KB,
 * 5-11 128 KB); F42x/43x 2 MB two banks of 1 MB (each 4 x 16 KB, 64 KB, 7 x 128 KB; read-while-write).
 * An erase or program stalls every fetch from its bank (DS8626 Rev 12 Table 40, x32: word 16 us typ /
 * 100 us max, 128 KB sector 1 s / 2 s, 16 KB 250 / 500 ms); no erase suspend. The tick (vector table,
 * ISR, walk, tables) must not read the bank being written: docs/personalise.md "Flash stalls".
 */
#include <stdint.h>

#include "fg_board.h"
#include "fg_board_stm32f4.h"
#include "fg_fault.h"
#ifdef FG_STM32F4_PROTECT
#include "fg_stm32f4_protect.h"
#endif
#if defined(FG_FIRMWARE_CLINIC_UPDATE)
#include "fg_firmware_clinic.h"
#include "fg_flash_stm32f4.h"
#endif

#ifndef FG_HSE_HZ
#define FG_HSE_HZ 8000000u
#endif
#ifndef FG_HSE_TIMEOUT
#define FG_HSE_TIMEOUT 100000u
#endif
#ifndef FG_IWDG_RELOAD
#define FG_IWDG_RELOAD 50u
#endif
#ifndef FG_IWDG_WINDOW_RELOAD
#define FG_IWDG_WINDOW_RELOAD 4095u /* LSI / 32 at 47 kHz: 2.79 s > the 2 s maximum 128 KB sector erase */
#endif
typedef char fg_iwdg_window_fits[(FG_IWDG_WINDOW_RELOAD <= 4095u && FG_IWDG_WINDOW_RELOAD >= FG_IWDG_RELOAD) ? 1 : -1];

typedef char fg_hse_whole_mhz[(FG_HSE_HZ % 1000000u == 0u && FG_HSE_HZ >= 4000000u && FG_HSE_HZ <= 26000000u) ? 1
                                                                                                           : -1];

#define FG_REG(addr) (*(volatile uint32_t *)(addr))
#define FG_RCC_CR FG_REG(0x40023800u)
#define FG_RCC_PLLCFGR FG_REG(0x40023804u)
#define FG_RCC_CFGR FG_REG(0x40023808u)
#define FG_RCC_APB1ENR FG_REG(0x40023840u)
#define FG_FLASH_ACR FG_REG(FG_STM32F4_FLASH_REGS)
#define FG_PWR_CR FG_REG(0x40007000u)
#define FG_PWR_CSR FG_REG(0x40007004u)
#define FG_RCC_CIR FG_REG(0x4002380Cu)
#define FG_RCC_CSR FG_REG(0x40023874u)
#define FG_DBGMCU_IDCODE FG_REG(0xE0042000u)
#define FG_DBGMCU_APB1_FZ FG_REG(0xE0042008u)
#define FG_IWDG_KR FG_REG(0x40003000u)
#define FG_IWDG_PR FG_REG(0x40003004u)
#define FG_IWDG_RLR FG_REG(0x40003008u)
#define FG_IWDG_SR FG_REG(0x4000300Cu)

#define FG_RCC_CR_HSEON ((uint32_t)1u << 16)
#define FG_RCC_CR_HSERDY ((uint32_t)1u << 17)
#define FG_RCC_CR_CSSON ((uint32_t)1u << 19)
#define FG_RCC_CR_PLLON ((uint32_t)1u << 24)
#define FG_RCC_CIR_CSSF ((uint32_t)1u << 7)
#define FG_RCC_CIR_CSSC ((uint32_t)1u << 23)
#define FG_RCC_CSR_RMVF ((uint32_t)1u << 24)
#define FG_RCC_CSR_BORRSTF ((uint32_t)1u << 25)
#define FG_RCC_CSR_PINRSTF ((uint32_t)1u << 26)
#define FG_RCC_CSR_PORRSTF ((uint32_t)1u << 27)
#define FG_RCC_CSR_SFTRSTF ((uint32_t)1u << 28)
#define FG_RCC_CSR_IWDGRSTF ((uint32_t)1u << 29)
#define FG_RCC_CSR_WWDGRSTF ((uint32_t)1u << 30)
#define FG_RCC_CSR_LPWRRSTF ((uint32_t)1u << 31)
#define FG_PWR_CSR_VOSRDY ((uint32_t)1u << 14)
#define FG_DBG_IWDG_WWDG_STOP (((uint32_t)1u << 12) | ((uint32_t)1u << 11))
#define FG_REV_A 0x1000u
#define FG_RCC_CR_PLLRDY ((uint32_t)1u << 25)
#define FG_RCC_PLLCFGR_SRC_HSE ((uint32_t)1u << 22)
#define FG_RCC_PLLCFGR_RESERVED 0xF0BC8000u /* bits 31:28, 23, 21:18, 15: keep at their reset value */
#define FG_RCC_CFGR_SW_PLL 2u
#define FG_RCC_CFGR_SWS_MASK (3u << 2)
#define FG_RCC_CFGR_SWS_PLL (2u << 2)
#define FG_RCC_CFGR_PPRE1_DIV4 (5u << 10)
#define FG_RCC_CFGR_PPRE2_DIV2 (4u << 13)
#define FG_RCC_APB1ENR_PWREN ((uint32_t)1u << 28)
#define FG_FLASH_ACR_LATENCY_5WS 5u
#define FG_FLASH_ACR_LATENCY_MASK 0xFu
#define FG_FLASH_ACR_PRFTEN ((uint32_t)1u << 8)
#define FG_FLASH_ACR_ICEN ((uint32_t)1u << 9)
#define FG_FLASH_ACR_DCEN ((uint32_t)1u << 10)
#define FG_FLASH_ACR_ICRST ((uint32_t)1u << 11)
#define FG_FLASH_ACR_DCRST ((uint32_t)1u << 12)
#define FG_PLL_N 336u
#define FG_PLL_Q 7u
#define FG_HSI_HZ 16000000u
#define FG_CORE_HZ 168000000u

static uint32_t fg_clock_source = FG_CLOCK_HSI;

/* Poll until (reg & mask) == want, at most FG_HSE_TIMEOUT times; 1 when it happened. */
static uint32_t fg_wait(const volatile uint32_t *reg, uint32_t mask, uint32_t want)
{
    uint32_t n;
    for (n = 0u; n < FG_HSE_TIMEOUT; ++n) {
        if ((*reg & mask) == want) {
            return 1u;
        }
    }
    return 0u;
}

/* FLASH_ACR.PRFTEN, unless the part is an STM32F40x revision A (ES0182: prefetch must stay off). */
static uint32_t fg_prefetch(void)
{
    const uint32_t id = FG_DBGMCU_IDCODE;
    return ((id & 0xFFFu) == FG_STM32F4_DEV_F40X && (id >> 16) == FG_REV_A) ? 0u : FG_FLASH_ACR_PRFTEN;
}

uint32_t fg_board_clock_init(void)
{
    uint32_t pll_m;
    uint32_t src;
#ifdef FG_STM32F4_PROTECT
    /* a production image: read-out and write protection, hardware watchdog, brown-out level, the OTP
     * provisioning record locked (fg_stm32f4_protect.h, docs/trust.md) */
    {
        const fg_status_t prot = fg_stm32f4_protect_apply();
        if (prot == FG_ERR_STATE) {
            FG_REG(0xE000ED0Cu) = 0x05FA0004u; /* SCB AIRCR SYSRESETREQ: the new option bytes load at reset */
            for (;;) {
            }
        }
        if (prot != FG_OK) {
            return 0u; /* not provisioned, or not protectable: the caller stops in the safe state */
        }
    }
#endif
    FG_RCC_APB1ENR |= FG_RCC_APB1ENR_PWREN;
    FG_PWR_CR |= fg_stm32f4_part.vos_bits; /* scale 1: the part's VOS bits (fg_board_stm32f4.h) */
    FG_RCC_CR |= FG_RCC_CR_HSEON;
    if (fg_wait(&FG_RCC_CR, FG_RCC_CR_HSERDY, FG_RCC_CR_HSERDY) != 0u) {
        pll_m = FG_HSE_HZ / 1000000u;
        src = FG_RCC_PLLCFGR_SRC_HSE;
        fg_clock_source = FG_CLOCK_PLL_HSE;
        FG_RCC_CR |= FG_RCC_CR_CSSON; /* from now an HSE failure is an NMI (the fault path) */
    } else {
        FG_RCC_CR &= ~FG_RCC_CR_HSEON; /* PLL from the 16 MHz RC: reported, main applies no torque on it */
        pll_m = FG_HSI_HZ / 1000000u;
        src = 0u;
        fg_clock_source = FG_CLOCK_PLL_HSI;
    }
    /* VCO in = 1 MHz, VCO = 336 MHz, SYSCLK = VCO / 2 = 168 MHz, 48 MHz = VCO / 7 */
    /* PLLP (bits 17:16) = 00: P = 2 */
    FG_RCC_PLLCFGR = (FG_RCC_PLLCFGR & FG_RCC_PLLCFGR_RESERVED) | pll_m | (FG_PLL_N << 6) | src | (FG_PLL_Q << 24);
    FG_RCC_CR |= FG_RCC_CR_PLLON;
    if (fg_wait(&FG_RCC_CR, FG_RCC_CR_PLLRDY, FG_RCC_CR_PLLRDY) == 0u) {
        FG_RCC_CR &= ~FG_RCC_CR_PLLON;
        fg_clock_source = FG_CLOCK_HSI;
        return FG_HSI_HZ; /* reset state: HSI, 0 wait states are enough at 16 MHz */
    }
    if (fg_stm32f4_part.vos_ready != 0u && fg_wait(&FG_PWR_CSR, FG_PWR_CSR_VOSRDY, FG_PWR_CSR_VOSRDY) == 0u) {
        FG_RCC_CR &= ~FG_RCC_CR_PLLON; /* scale 1 not reached: 168 MHz is out of the regulator's range */
        fg_clock_source = FG_CLOCK_HSI;
        return FG_HSI_HZ;
    }
    /* wait states before the clock goes up; reset then enable the ART caches (prefetch: not on F40x rev A) */
    FG_FLASH_ACR = FG_FLASH_ACR_LATENCY_5WS | FG_FLASH_ACR_ICRST | FG_FLASH_ACR_DCRST;
    FG_FLASH_ACR = FG_FLASH_ACR_LATENCY_5WS | fg_prefetch() | FG_FLASH_ACR_ICEN | FG_FLASH_ACR_DCEN;
    if ((FG_FLASH_ACR & FG_FLASH_ACR_LATENCY_MASK) != FG_FLASH_ACR_LATENCY_5WS) {
        fg_clock_source = FG_CLOCK_HSI;
        return FG_HSI_HZ; /* never run 168 MHz on too few wait states */
    }
    FG_RCC_CFGR = (FG_RCC_CFGR & ~0xFFF3u) | FG_RCC_CFGR_PPRE1_DIV4 | FG_RCC_CFGR_PPRE2_DIV2; /* HPRE = 1 */
    FG_RCC_CFGR = (FG_RCC_CFGR & ~3u) | FG_RCC_CFGR_SW_PLL;
    if (fg_wait(&FG_RCC_CFGR, FG_RCC_CFGR_SWS_MASK, FG_RCC_CFGR_SWS_PLL) == 0u) {
        FG_RCC_CFGR &= ~3u;
        fg_clock_source = FG_CLOCK_HSI;
        return FG_HSI_HZ;
    }
    return FG_CORE_HZ;
}

uint32_t fg_board_clock_source(void)
{
    return fg_clock_source;
}

uint32_t fg_board_flash_bank_bytes(void)
{
    return fg_stm32f4_part.bank_bytes; /* the board's part (F405/407: 1 MB, one bank; F429: 2 x 1 MB) */
}

uint32_t fg_board_reset_cause(void)
{
    const uint32_t csr = FG_RCC_CSR;
    uint32_t cause = FG_RESET_SOFTWARE; /* no flag: not a reset this firmware knows */
    FG_RCC_CSR = csr | FG_RCC_CSR_RMVF; /* clear the flags for the next reset */
    if ((csr & (FG_RCC_CSR_IWDGRSTF | FG_RCC_CSR_WWDGRSTF)) != 0u) {
        cause = FG_RESET_WATCHDOG;
    } else if ((csr & FG_RCC_CSR_LPWRRSTF) != 0u) {
        cause = FG_RESET_LOW_POWER;
    } else if ((csr & FG_RCC_CSR_PORRSTF) != 0u) {
        cause = FG_RESET_POWER_ON;
    } else if ((csr & FG_RCC_CSR_BORRSTF) != 0u) {
        cause = FG_RESET_BROWNOUT;
    } else if ((csr & FG_RCC_CSR_SFTRSTF) != 0u) {
        cause = FG_RESET_SOFTWARE;
    } else if ((csr & FG_RCC_CSR_PINRSTF) != 0u) {
        cause = FG_RESET_PIN;
    } else {
        /* none set */
    }
    return cause;
}

uint32_t fg_board_nmi_cause(void)
{
    uint32_t cause = FG_NMI_OTHER;
    if ((FG_RCC_CIR & FG_RCC_CIR_CSSF) != 0u) {
        FG_RCC_CIR |= FG_RCC_CIR_CSSC; /* acknowledge, or the NMI fires again */
        cause = FG_NMI_CLOCK;
    }
    return cause;
}

void fg_board_watchdog_start(void)
{
    FG_DBGMCU_APB1_FZ |= FG_DBG_IWDG_WWDG_STOP; /* a debugger halting the core does not reset it */
    FG_IWDG_KR = 0xCCCCu; /* start (cannot be stopped again until reset) */
    FG_IWDG_KR = 0x5555u; /* unlock PR/RLR */
    FG_IWDG_PR = 3u;      /* LSI / 32 */
    FG_IWDG_RLR = FG_IWDG_RELOAD;
    (void)fg_wait(&FG_IWDG_SR, 3u, 0u); /* PVU/RVU: the new values reached the watchdog domain */
    FG_IWDG_KR = 0xAAAAu;
}

void fg_board_watchdog_feed(void)
{
    FG_IWDG_KR = 0xAAAAu;
}

static uint32_t fg_iwdg_window = 0u;

void fg_board_watchdog_window(uint32_t on)
{
    uint32_t want = 0u;
    if (on != 0u) {
        want = 1u;
    }
    uint32_t primask;
    __asm volatile("mrs %0, primask" : "=r"(primask));
    __asm volatile("cpsid i" ::: "memory"); /* the tick and the flash driver both call it: one sequence at a time */
    if (want != fg_iwdg_window) { /* only on a change: the update waits for the watchdog domain */
        (void)fg_wait(&FG_IWDG_SR, 2u, 0u); /* RVU: an earlier reload update has reached the domain */
        FG_IWDG_KR = 0x5555u;     /* unlock PR/RLR */
        if (want != 0u) {
            FG_IWDG_RLR = FG_IWDG_WINDOW_RELOAD;
        } else {
            FG_IWDG_RLR = FG_IWDG_RELOAD;
        }
        (void)fg_wait(&FG_IWDG_SR, 2u, 0u); /* RVU: the reload reached the watchdog domain */
        FG_IWDG_KR = 0xAAAAu;               /* reload the counter with it */
        fg_iwdg_window = want;
    }
    __asm volatile("msr primask, %0" ::"r"(primask) : "memory");
}

#if defined(FG_FIRMWARE_CLINIC_UPDATE)
static uint32_t fg_update_sectors[24];
extern uint32_t _sidata[], _sdata[], _edata[]; /* fg_m4.ld (as fg_startup.c): the load image ends with .data's initial values */

fg_status_t fg_board_update_flash(fg_flash_t *flash, fg_ab_map_t *map)
{
    const fg_stm32f4_part_t *p = &fg_stm32f4_part;
    const uintptr_t image_end = (uintptr_t)_sidata + ((uintptr_t)_edata - (uintptr_t)_sdata);
    fg_status_t st = FG_ERR_BUDGET;
    if (p->update_n <= 24u) {
        st = fg_flash_stm32f4_region(flash, p->update_first, p->update_n, fg_update_sectors, FG_CORE_HZ);
    }
    if (st == FG_OK && image_end > (uintptr_t)flash->mem) {
        st = FG_ERR_BUDGET; /* the image reaches into the update region: an erase there would erase the firmware */
    }
    flash->tick_banks = p->update_tick_banks;
    map->record[0] = p->update_map[0];
    map->record[1] = p->update_map[1];
    map->slot[0] = p->update_map[2];
    map->slot[1] = p->update_map[3];
    map->slot_bytes = p->update_map[4];
    return st;
}
#endif
