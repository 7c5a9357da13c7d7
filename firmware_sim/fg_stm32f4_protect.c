/* fg_stm32f4_protect.c - the option bytes of a production STM32F4 image (see fg_stm32f4_protect.h). */
#include "fg_stm32f4_protect.h"

#define FG__STM32F4_BUSY_POLLS 10000000u

uint32_t fg_stm32f4_optcr_target(uint32_t optcr, uint32_t rdp_level, uint32_t wrp_sectors)
{
    const uint32_t rdp = (rdp_level == 2u) ? FG_STM32F4_RDP_LEVEL2 : FG_STM32F4_RDP_LEVEL1;
    uint32_t v = optcr & ~(FG_STM32F4_OPTCR_RDP | FG_STM32F4_OPTCR_WDG_SW | FG_STM32F4_OPTCR_BOR_LEV |
                           FG_STM32F4_OPTCR_OPTSTRT | FG_STM32F4_OPTCR_OPTLOCK);
    v |= rdp << FG_STM32F4_OPTCR_RDP_SHIFT;                                     /* read-out protection */
    v &= ~((wrp_sectors << FG_STM32F4_OPTCR_NWRP_SHIFT) & FG_STM32F4_OPTCR_NWRP); /* nWRP = 0: protected */
    return v; /* WDG_SW = 0 (hardware watchdog), BOR_LEV = 0 (level 3) */
}

uint32_t fg_stm32f4_otp_locked(const volatile uint8_t *lock_bytes, uint32_t blocks)
{
    uint32_t b, ok = 1u;
    for (b = 0u; b < 16u; ++b) {
        if (((blocks >> b) & 1u) != 0u && lock_bytes[b] != 0u) {
            ok = 0u;
        }
    }
    return ok;
}

static fg_status_t fg__stm32f4_wait(const fg_stm32f4_flash_t *fl)
{
    uint32_t n;
    for (n = 0u; n < FG__STM32F4_BUSY_POLLS; ++n) {
        if ((fl->sr & FG_STM32F4_SR_BSY) == 0u) {
            return FG_OK;
        }
    }
    return FG_ERR_FLASH;
}

/* The read-out protection level of an OPTCR value: 0 (0xAA), 2 (0xCC) or 1 (any other byte). */
static uint32_t fg__stm32f4_rdp(uint32_t optcr)
{
    const uint32_t rdp = (optcr & FG_STM32F4_OPTCR_RDP) >> FG_STM32F4_OPTCR_RDP_SHIFT;
    if (rdp == FG_STM32F4_RDP_LEVEL0) {
        return 0u;
    }
    return (rdp == FG_STM32F4_RDP_LEVEL2) ? 2u : 1u;
}

fg_status_t fg_stm32f4_protect(fg_stm32f4_flash_t *fl, const volatile uint8_t *otp_lock, uint32_t rdp_level,
                               uint32_t wrp_sectors, uint32_t otp_blocks)
{
    const uint32_t now = fl->optcr;
    const uint32_t want = fg_stm32f4_optcr_target(now, rdp_level, wrp_sectors);
    const uint32_t wrp = (wrp_sectors << FG_STM32F4_OPTCR_NWRP_SHIFT) & FG_STM32F4_OPTCR_NWRP;
    fg_status_t st;
    if (fg_stm32f4_otp_locked(otp_lock, otp_blocks) == 0u) {
        return FG_ERR_PROVISION;
    }
    if (fg__stm32f4_rdp(now) >= rdp_level && (now & (FG_STM32F4_OPTCR_WDG_SW | FG_STM32F4_OPTCR_BOR_LEV | wrp)) == 0u) {
        return FG_OK; /* as protected as asked (a level-2 part asked for level 1 included) */
    }
    if (fg__stm32f4_rdp(now) == 2u) {
        return FG_ERR_FLASH; /* level 2 froze the option bytes with other values: the part cannot be fixed */
    }
    st = fg__stm32f4_wait(fl);
    if (st == FG_OK) {
        fl->optkeyr = FG_STM32F4_OPTKEY1; /* unlock OPTCR (RM0090 3.6.2) */
        fl->optkeyr = FG_STM32F4_OPTKEY2;
        fl->optcr = want;                                  /* OPTLOCK clear, the new values */
        fl->optcr = want | FG_STM32F4_OPTCR_OPTSTRT;       /* program the option bytes */
        st = fg__stm32f4_wait(fl);
        fl->optcr = fl->optcr | FG_STM32F4_OPTCR_OPTLOCK; /* lock again */
    }
    return (st == FG_OK) ? FG_ERR_STATE : st;
}

fg_status_t fg_stm32f4_protect_apply(void)
{
    return fg_stm32f4_protect((fg_stm32f4_flash_t *)FG_STM32F4_FLASH_REGS,
                              (const volatile uint8_t *)FG_STM32F4_OTP_LOCK_BASE, FG_STM32F4_RDP_LEVEL,
                              FG_STM32F4_WRP_SECTORS, FG_STM32F4_OTP_BLOCKS);
}
