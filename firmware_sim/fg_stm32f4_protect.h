/*
 * fg_stm32f4_protect.h - the read-out protection and option bytes a production STM32F4 image sets
 * (RM0090 "Option bytes", "Read protection", "One-time programmable bytes"; docs/trust.md).
 *
 * A unit holds a secret (its board MAC key, in the OTP provisioning record) and a firmware whose flash
 * must not be rewritten from outside. fg_stm32f4_protect_apply() runs first at boot of an image built
 * with -DFG_STM32F4_PROTECT (fg_board_stm32f4.c) and brings the option bytes to
 *   RDP      level FG_STM32F4_RDP_LEVEL: 1 (default: no flash access with a debugger connected or a boot
 *            from RAM / the system bootloader; a regression to level 0 mass-erases the user flash but not
 *            the OTP area, so the board key survives it) or 2 (the debug port is disabled for good and the
 *            option bytes can never change again: irreversible, so it also needs -DFG_STM32F4_ALLOW_RDP2;
 *            what keeps the board key: docs/trust.md);
 *   nWRP     the sectors of FG_STM32F4_WRP_SECTORS write-protected (bit s = sector s: the boot code, the
 *            firmware and the base tables; the A/B record sectors and slots must stay writable);
 *   WDG_SW   0: the independent watchdog is started by hardware at reset and cannot be left off;
 *   BOR_LEV  0 (level 3, 2.70-3.60 V): no flash programming below the brown-out threshold;
 * and checks that the OTP blocks holding the provisioning record (FG_STM32F4_OTP_BLOCKS: bit b = block b
 * of 32 bytes at 0x1FFF7800) are locked (their lock byte at 0x1FFF7A00 + b programmed to 0x00 by the
 * provisioning step). It returns FG_OK when nothing had to change, FG_ERR_STATE when it reprogrammed the
 * option bytes (the caller resets: the new values load at the next reset) and FG_ERR_PROVISION when the
 * OTP blocks are not locked (the caller stays in the safe state: the unit was not provisioned). The
 * register block is a parameter so the host tests run the sequence on a register model.
 */
#ifndef FG_STM32F4_PROTECT_H
#define FG_STM32F4_PROTECT_H

#include <stdint.h>

#include "fg_board_stm32f4.h"
#include "fg_runtime.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifndef FG_STM32F4_RDP_LEVEL
#define FG_STM32F4_RDP_LEVEL 1u
#endif
#ifndef FG_STM32F4_WRP_SECTORS
#define FG_STM32F4_WRP_SECTORS 0x001Fu /* sectors 0-4 (16 KB x 4 + 64 KB): boot code, firmware, base tables */
#endif
#ifndef FG_STM32F4_OTP_BLOCKS
#define FG_STM32F4_OTP_BLOCKS 0x0007u /* OTP blocks 0-2: the 96-byte provisioning record */
#endif
#if FG_STM32F4_RDP_LEVEL == 2u && !defined(FG_STM32F4_ALLOW_RDP2)
#error "RDP level 2 is irreversible (no debug, no option byte change ever): also define FG_STM32F4_ALLOW_RDP2"
#endif
#if FG_STM32F4_RDP_LEVEL != 1u && FG_STM32F4_RDP_LEVEL != 2u
#error "FG_STM32F4_RDP_LEVEL must be 1 or 2"
#endif

#define FG_STM32F4_OTP_BASE 0x1FFF7800u
#define FG_STM32F4_OTP_LOCK_BASE 0x1FFF7A00u
#define FG_STM32F4_OPTKEY1 0x08192A3Bu
#define FG_STM32F4_OPTKEY2 0x4C5D6E7Fu
#define FG_STM32F4_OPTCR_OPTLOCK 0x00000001u
#define FG_STM32F4_OPTCR_OPTSTRT 0x00000002u
#define FG_STM32F4_OPTCR_BOR_LEV 0x0000000Cu
#define FG_STM32F4_OPTCR_WDG_SW 0x00000020u
#define FG_STM32F4_OPTCR_RDP_SHIFT 8u
#define FG_STM32F4_OPTCR_RDP 0x0000FF00u
#define FG_STM32F4_OPTCR_NWRP_SHIFT 16u
#define FG_STM32F4_OPTCR_NWRP 0x0FFF0000u
#define FG_STM32F4_SR_BSY 0x00010000u
#define FG_STM32F4_RDP_LEVEL0 0xAAu
#define FG_STM32F4_RDP_LEVEL1 0x55u /* any value but 0xAA and 0xCC is level 1 */
#define FG_STM32F4_RDP_LEVEL2 0xCCu

/* The flash interface registers (RM0090 section 3.9), from FLASH_ACR on. */
typedef struct {
    volatile uint32_t acr, keyr, optkeyr, sr, cr, optcr;
} fg_stm32f4_flash_t;

/* The OPTCR value the production image wants, from the current one (the fields it does not set kept). */
uint32_t fg_stm32f4_optcr_target(uint32_t optcr, uint32_t rdp_level, uint32_t wrp_sectors);

/* 1 if every OTP block of the mask has its lock byte programmed (0x00). */
uint32_t fg_stm32f4_otp_locked(const volatile uint8_t *lock_bytes, uint32_t blocks);

/* Check and, if needed, program the option bytes (see above): FG_OK, FG_ERR_STATE (reprogrammed: reset),
 * FG_ERR_PROVISION (OTP blocks not locked), FG_ERR_FLASH (the flash interface stayed busy). */
fg_status_t fg_stm32f4_protect(fg_stm32f4_flash_t *fl, const volatile uint8_t *otp_lock, uint32_t rdp_level,
                               uint32_t wrp_sectors, uint32_t otp_blocks);

/* fg_stm32f4_protect on the part itself with the build's FG_STM32F4_* settings. */
fg_status_t fg_stm32f4_protect_apply(void);

#ifdef __cplusplus
}
#endif

#endif /* FG_STM32F4_PROTECT_H */
