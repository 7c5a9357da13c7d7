/* fg_flash_stm32f4.c - the STM32F4 flash driver (see fg_flash_stm32f4.h; RM0090 Rev 19 §3.5, §3.9). */
#include <stddef.h>
#include <stdint.h>

#include "fg_board.h"
#include "fg_flash_stm32f4.h"

#define FG_FL_REG(off) (*(volatile uint32_t *)(FG_STM32F4_FLASH_REGS + (off)))
#define FG_FL_ACR FG_FL_REG(0x00u)
#define FG_FL_KEYR FG_FL_REG(0x04u)
#define FG_FL_SR FG_FL_REG(0x0Cu)
#define FG_FL_CR FG_FL_REG(0x10u)
#define FG_FL_KEY1 0x45670123u
#define FG_FL_KEY2 0xCDEF89ABu
#define FG_FL_SR_EOP 0x1u
#define FG_FL_SR_ERRORS 0x1F2u /* OPERR, WRPERR, PGAERR, PGPERR, PGSERR, RDERR */
#define FG_FL_SR_BSY ((uint32_t)1u << 16)
#define FG_FL_CR_PG 0x1u
#define FG_FL_CR_SER 0x2u
#define FG_FL_CR_SNB_SHIFT 3u
#define FG_FL_CR_PSIZE_X32 ((uint32_t)2u << 8)
#define FG_FL_CR_STRT ((uint32_t)1u << 16)
#define FG_FL_CR_LOCK ((uint32_t)1u << 31)
#define FG_FL_ACR_ICEN ((uint32_t)1u << 9)
#define FG_FL_ACR_DCEN ((uint32_t)1u << 10)
#define FG_FL_ACR_ICRST ((uint32_t)1u << 11)
#define FG_FL_ACR_DCRST ((uint32_t)1u << 12)
#define FG_DEMCR (*(volatile uint32_t *)0xE000EDFCu)
#define FG_DEMCR_TRCENA ((uint32_t)1u << 24)
#define FG_DWT_CTRL (*(volatile uint32_t *)0xE0001000u)
#define FG_DWT_CYCCNT (*(volatile uint32_t *)0xE0001004u)

/* DS8626 Table 40 maxima at x32, microseconds, doubled for the timeouts. */
#define FG_FL_PROG_MAX_US 100u
#define FG_FL_ERASE_MAX_US_16K 500000u
#define FG_FL_ERASE_MAX_US_64K 1100000u
#define FG_FL_ERASE_MAX_US_128K 2000000u
#define FG_FL_MARGIN 2u

static uint32_t fg__fl_cycles_per_us = 168u; /* the core clock, set by fg_flash_stm32f4_region */

/* Chip sector of the byte offset off from FG_STM32F4_FLASH_BASE that starts a sector: 1 and its SNB
 * number and size, or 0. */
static uint32_t fg__fl_sector(uint32_t off, uint32_t *snb, uint32_t *bytes)
{
    uint32_t r, k, start = 0u;
    for (r = 0u; r < fg_stm32f4_part.n_runs && r < FG_STM32F4_MAX_RUNS; ++r) {
        const fg_stm32f4_sectors_t *run = &fg_stm32f4_part.runs[r];
        for (k = 0u; k < run->count; ++k) {
            if (start == off) {
                *snb = run->snb + k;
                *bytes = run->bytes;
                return 1u;
            }
            start += run->bytes;
        }
    }
    return 0u;
}

/* Wait while BSY, at most timeout_us: 1 if the controller is idle. */
static uint32_t fg__fl_wait(uint32_t timeout_us)
{
    const uint32_t start = FG_DWT_CYCCNT;
    const uint32_t limit = timeout_us * fg__fl_cycles_per_us;
    uint32_t idle = 1u;
    while ((FG_FL_SR & FG_FL_SR_BSY) != 0u && idle != 0u) {
        if (FG_DWT_CYCCNT - start > limit) { /* unsigned: right across the counter's wrap */
            idle = 0u;
        }
    }
    return idle;
}

/* Reset the ART caches (RM0090 §3.5.2: ICRST / DCRST only while the cache is disabled), then re-enable
 * what was enabled: no line of a word just erased or programmed stays in a cache. */
static void fg__fl_flush_caches(void)
{
    const uint32_t acr = FG_FL_ACR;
    const uint32_t off = acr & ~(FG_FL_ACR_ICEN | FG_FL_ACR_DCEN | FG_FL_ACR_ICRST | FG_FL_ACR_DCRST);
    FG_FL_ACR = off;
    FG_FL_ACR = off | FG_FL_ACR_ICRST | FG_FL_ACR_DCRST;
    FG_FL_ACR = off;
    FG_FL_ACR = acr & ~(FG_FL_ACR_ICRST | FG_FL_ACR_DCRST);
}

/* Idle controller, stale flags cleared, FLASH_CR unlocked: FG_OK, else the reason in hw_status. */
static fg_status_t fg__fl_open(fg_flash_t *fl)
{
    fl->hw_status = 0u;
    if (fg__fl_wait(FG_FL_PROG_MAX_US * FG_FL_MARGIN) == 0u) {
        fl->hw_status = FG_FLASH_HW_TIMEOUT;
        return FG_ERR_FLASH;
    }
    FG_FL_SR = FG_FL_SR_ERRORS | FG_FL_SR_EOP; /* write 1 to clear */
    if ((FG_FL_CR & FG_FL_CR_LOCK) != 0u) {
        FG_FL_KEYR = FG_FL_KEY1;
        FG_FL_KEYR = FG_FL_KEY2;
    }
    if ((FG_FL_CR & FG_FL_CR_LOCK) != 0u) {
        fl->hw_status = FG_FLASH_HW_LOCKED;
        return FG_ERR_FLASH;
    }
    return FG_OK;
}

/* The end of one operation: wait for BSY (timeout_us), collect the error flags; FG_OK if none. */
static fg_status_t fg__fl_done(fg_flash_t *fl, uint32_t timeout_us)
{
    uint32_t err;
    if (fg__fl_wait(timeout_us) == 0u) {
        fl->hw_status |= FG_FLASH_HW_TIMEOUT; /* still BSY: FLASH_CR is not written (the bus would stall) */
        return FG_ERR_FLASH;
    }
    err = FG_FL_SR & FG_FL_SR_ERRORS;
    FG_FL_SR = err | FG_FL_SR_EOP;
    fl->hw_status |= err;
    return (err != 0u) ? FG_ERR_FLASH : FG_OK;
}

static void fg__fl_close(fg_status_t st, const fg_flash_t *fl)
{
    if (st == FG_OK || (fl->hw_status & FG_FLASH_HW_TIMEOUT) == 0u) {
        FG_FL_CR = FG_FL_CR_LOCK; /* PG, SER, SNB cleared and the register locked again */
    }
    fg__fl_flush_caches();
}

static uint32_t fg__fl_erase_us(uint32_t bytes)
{
    uint32_t us = FG_FL_ERASE_MAX_US_128K;
    if (bytes <= 16u * 1024u) {
        us = FG_FL_ERASE_MAX_US_16K;
    } else if (bytes <= 64u * 1024u) {
        us = FG_FL_ERASE_MAX_US_64K;
    } else {
        /* 128 KB */
    }
    return us * FG_FL_MARGIN;
}

static uint32_t fg__fl_offset(const fg_flash_t *fl, uint32_t addr)
{
    return (uint32_t)((uintptr_t)fl->mem - (uintptr_t)FG_STM32F4_FLASH_BASE) + addr;
}

fg_status_t fg_flash_erase(fg_flash_t *fl, uint32_t addr)
{
    uint32_t snb = 0u, bytes = 0u, i, held;
    fg_status_t st;
    if (fl == NULL) {
        return FG_ERR_FLASH;
    }
    if (fg_flash_sector_bytes(fl, addr) == 0u || fg__fl_sector(fg__fl_offset(fl, addr), &snb, &bytes) == 0u ||
        bytes != fg_flash_sector_bytes(fl, addr)) {
        fl->hw_status = FG_FLASH_HW_ARGS;
        return FG_ERR_FLASH;
    }
    held = (fl->tick_hold != NULL && *fl->tick_hold != 0u) ? (uint32_t)1u : (uint32_t)0u;
    if (held != 0u) {
        fg_board_watchdog_window(1u); /* the tick is held and may stall for the whole erase: the long timeout */
    }
    st = fg__fl_open(fl);
    if (st == FG_OK) {
        FG_FL_CR = FG_FL_CR_PSIZE_X32 | FG_FL_CR_SER | (snb << FG_FL_CR_SNB_SHIFT);
        FG_FL_CR = FG_FL_CR_PSIZE_X32 | FG_FL_CR_SER | (snb << FG_FL_CR_SNB_SHIFT) | FG_FL_CR_STRT;
        st = fg__fl_done(fl, fg__fl_erase_us(bytes));
        fg__fl_close(st, fl);
    }
    for (i = 0u; st == FG_OK && i < bytes; i += 4u) { /* blank check after the cache reset */
        if (*(const volatile uint32_t *)(const void *)(fl->mem + addr + i) != 0xFFFFFFFFu) {
            fl->hw_status |= FG_FLASH_HW_VERIFY;
            st = FG_ERR_FLASH;
        }
    }
    if (held != 0u) {
        fg_board_watchdog_window(0u); /* the loop's timeout again (the tick feeds it once it runs) */
    }
    return st;
}

static uint32_t fg__fl_le32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

fg_status_t fg_flash_program(fg_flash_t *fl, uint32_t addr, const uint8_t *src, uint32_t n)
{
    uint32_t i;
    fg_status_t st = FG_OK;
    if (fl == NULL) {
        return FG_ERR_FLASH;
    }
    fl->hw_status = 0u;
    if (src == NULL || addr % 4u != 0u || n % 4u != 0u || addr > fl->size || n > fl->size - addr) {
        fl->hw_status = FG_FLASH_HW_ARGS;
        return FG_ERR_FLASH;
    }
    for (i = 0u; i < n; i += 4u) { /* only erased words are programmed (no 0 -> 1 on NOR flash) */
        if (*(const volatile uint32_t *)(const void *)(fl->mem + addr + i) != 0xFFFFFFFFu) {
            fl->hw_status = FG_FLASH_HW_NOT_ERASED;
            return FG_ERR_FLASH;
        }
    }
    if (n > 0u) {
        st = fg__fl_open(fl);
    }
    if (st == FG_OK && n > 0u) {
        FG_FL_CR = FG_FL_CR_PSIZE_X32 | FG_FL_CR_PG;
        for (i = 0u; st == FG_OK && i < n; i += 4u) {
            *(volatile uint32_t *)(void *)(fl->mem + addr + i) = fg__fl_le32(&src[i]); /* one x32 access */
            st = fg__fl_done(fl, FG_FL_PROG_MAX_US * FG_FL_MARGIN);
        }
        fg__fl_close(st, fl);
    }
    for (i = 0u; st == FG_OK && i < n; i += 4u) {
        if (*(const volatile uint32_t *)(const void *)(fl->mem + addr + i) != fg__fl_le32(&src[i])) {
            fl->hw_status |= FG_FLASH_HW_VERIFY;
            st = FG_ERR_FLASH;
        }
    }
    return st;
}

fg_status_t fg_flash_stm32f4_region(fg_flash_t *fl, uint32_t first, uint32_t n, uint32_t *sizes, uint32_t core_hz)
{
    uint32_t r, k, idx = 0u, start = 0u, off = 0u, size = 0u, m = 0u;
    if (fl == NULL || sizes == NULL || n == 0u || core_hz < 1000000u) {
        return FG_ERR_NULL;
    }
    for (r = 0u; r < fg_stm32f4_part.n_runs && r < FG_STM32F4_MAX_RUNS; ++r) {
        for (k = 0u; k < fg_stm32f4_part.runs[r].count; ++k) {
            if (idx == first) {
                off = start;
            }
            if (idx >= first && m < n) {
                sizes[m] = fg_stm32f4_part.runs[r].bytes;
                size += sizes[m];
                m += 1u;
            }
            start += fg_stm32f4_part.runs[r].bytes;
            idx += 1u;
        }
    }
    if (m != n || fg_stm32f4_part.bank_bytes == 0u ||
        (off % fg_stm32f4_part.bank_bytes != 0u &&
         off / fg_stm32f4_part.bank_bytes != (off + size - 1u) / fg_stm32f4_part.bank_bytes)) {
        return FG_ERR_BUDGET; /* outside the part, or a region starting inside one bank and ending in the next */
    }
    off += FG_STM32F4_FLASH_BASE; /* the region's address */
    fl->mem = (uint8_t *)(uintptr_t)off;
    fl->size = size;
    fl->sector_size = 0u;
    fl->sectors = sizes;
    fl->n_sectors = n;
    fl->prog_unit = 4u;
    fl->ops = 0u;
    fl->cut_at = 0u;
    fl->tear_bytes = 0u;
    fl->dead = 0u;
    fl->bank_size = fg_stm32f4_part.bank_bytes;
    fl->tick_banks = 0u;
    fl->tick_hold = NULL;
    fl->otp = NULL; /* no OTP floor (docs/trust.md "OTP floor") */
    fl->on_op = NULL;
    fl->on_op_ctx = NULL;
    fl->power = NULL;
    fl->hw_status = 0u;
    fg__fl_cycles_per_us = core_hz / 1000000u;
    FG_DEMCR |= FG_DEMCR_TRCENA; /* the DWT cycle counter times the waits */
    FG_DWT_CTRL |= 1u;
    return FG_OK;
}
