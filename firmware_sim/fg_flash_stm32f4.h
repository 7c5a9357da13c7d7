/*
 * fg_flash_stm32f4.h - the STM32F4 flash driver (RM0090 §3): fg_flash.h's erase and program on the
 * part's real sectors (fg_stm32f4_part of the board folder: F405/407 one 1 MB bank of 4 x 16 KB,
 * 64 KB, 7 x 128 KB; F42x/43x 2 MB in two such banks, the second numbered from SNB 16).
 *
 * Every operation: wait until FLASH_SR.BSY is clear, clear stale error flags, unlock FLASH_CR
 * (KEY1, KEY2), x32 parallelism (PSIZE = 10: needs VDD 2.7-3.6 V, DS8626 Table 40), the operation,
 * wait for BSY with a timeout on the DWT cycle counter (twice the datasheet maximum), lock FLASH_CR
 * again, reset the ART instruction and data caches (stale lines of the erased/programmed words), then
 * read back: an erased sector must read all 0xFF, a programmed word its value. Any error flag
 * (OPERR, WRPERR, PGAERR, PGPERR, PGSERR, RDERR), a timeout or a read-back mismatch is FG_ERR_FLASH
 * with the reason in fg_flash_t.hw_status (FLASH_SR's flags, FG_FLASH_HW_*). A timeout leaves
 * FLASH_CR unlocked: writing it while BSY would stall the bus; the caller puts the device in its safe
 * state. The driver runs in thread mode; no interrupt handler may touch the flash controller.
 * Erase and program stall every read of their bank (RM0090: no read-while-write within a bank): the
 * tick must not read that bank (fg_ab.h "Flash banks"; fg_flash_t.bank_size from the part) unless it holds
 * the motor (fg_flash_t.tick_hold, fg_hold.h). The watchdog across such a stall: an erase that starts with
 * *tick_hold nonzero runs inside fg_board_watchdog_window(1) ... (0) (fg_board_stm32f4.c: the IWDG reload
 * 4095 at LSI/32, 2.79 s at the fastest LSI, 47 kHz, above the 2 s maximum of a 128 KB sector; the 34-94 ms
 * timeout again right after the blank check), so the IWDG does not fire during a legitimate erase and
 * guards everything else at the loop's timeout. An erase still busy after 2.79 s (a part beyond the
 * datasheet) ends in a watchdog reset with the motor held, before the driver's own 4 s timeout.
 */
#ifndef FG_FLASH_STM32F4_H
#define FG_FLASH_STM32F4_H

#include <stdint.h>

#include "fg_board_stm32f4.h"
#include "fg_flash.h"

#ifdef __cplusplus
extern "C" {
#endif

/* fg_flash_t.hw_status: FLASH_SR's error flags (bits 1-8) and the driver's own reasons. */
#define FG_FLASH_HW_TIMEOUT ((uint32_t)1u << 16)    /* BSY did not clear in time */
#define FG_FLASH_HW_VERIFY ((uint32_t)1u << 20)     /* read back differs (erase: not all 0xFF; program: not the data) */
#define FG_FLASH_HW_NOT_ERASED ((uint32_t)1u << 21) /* program of a word that is not erased: refused, nothing written */
#define FG_FLASH_HW_LOCKED ((uint32_t)1u << 22)     /* FLASH_CR stayed locked after the key sequence */
#define FG_FLASH_HW_ARGS ((uint32_t)1u << 23)       /* not a sector start, unaligned, outside the region */

/* fg_flash_t for the chip's sectors [first, first + n) (indices in address order, 0..n_sectors-1 of
 * the part): mem, size, the sector table (sizes: n entries the caller keeps), prog_unit 4, bank_size
 * (the part's bank; the region must start on a bank boundary or lie in one bank), tick_banks 0 and no
 * hold (the caller sets them), and the core clock for the timeouts. FG_ERR_BUDGET on a bad range. */
fg_status_t fg_flash_stm32f4_region(fg_flash_t *fl, uint32_t first, uint32_t n, uint32_t *sizes, uint32_t core_hz);

#ifdef __cplusplus
}
#endif

#endif /* FG_FLASH_STM32F4_H */
