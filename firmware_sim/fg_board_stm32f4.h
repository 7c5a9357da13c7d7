/*
 * fg_board_stm32f4.h - what the STM32F4 family code (fg_board_stm32f4.c, fg_flash_stm32f4.c) needs to
 * know of the part on a board: one constant fg_stm32f4_part, defined by the board folder's board C
 * (firmware_sim/boards/stm32f4xx/fg_board_part.c). Values from RM0090 Rev 19 and the datasheets
 * DS8626 (STM32F405/407) and DS9405 (STM32F427/429).
 */
#ifndef FG_BOARD_STM32F4_H
#define FG_BOARD_STM32F4_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define FG_STM32F4_DEV_F40X 0x413u /* DBGMCU_IDCODE DEV_ID: STM32F405/407/415/417 */
#define FG_STM32F4_DEV_F42X 0x419u /* STM32F427/429/437/439 */
#define FG_STM32F4_MAX_RUNS 6u
#define FG_STM32F4_FLASH_BASE 0x08000000u /* main flash memory */
#define FG_STM32F4_FLASH_REGS 0x40023C00u /* the flash interface registers, FLASH_ACR on (RM0090 3.9) */

/* `count` equal sectors of `bytes` each; the first is numbered `snb` in FLASH_CR.SNB (a dual-bank part
 * numbers its second bank's sectors from 16: RM0090 3.5, "Sector number"). */
typedef struct {
    uint32_t count;
    uint32_t bytes;
    uint32_t snb;
} fg_stm32f4_sectors_t;

typedef struct {
    uint32_t dev_id;      /* DBGMCU_IDCODE[11:0] of the part (FG_STM32F4_DEV_*) */
    uint32_t vos_bits;    /* PWR_CR VOS for regulator scale 1: F405/407 bit 14 only (bit 15 reserved),
                             F42x/43x bits 15:14 = 11 */
    uint32_t vos_ready;   /* 1: wait for PWR_CSR.VOSRDY before the switch to the PLL (F42x/43x) */
    uint32_t flash_bytes; /* main flash from FG_STM32F4_FLASH_BASE */
    uint32_t bank_bytes;  /* one bank: an erase or program stalls every read of its bank only */
    uint32_t sr_rderr;    /* FLASH_SR has RDERR (bit 8, PCROP read error: F42x/43x) */
    uint32_t n_runs;      /* sector runs from FG_STM32F4_FLASH_BASE, in address order */
    fg_stm32f4_sectors_t runs[FG_STM32F4_MAX_RUNS];
    uint32_t update_first;   /* the update region: chip sectors [update_first, update_first + update_n) */
    uint32_t update_n;
    uint32_t update_map[5];  /* the A/B map in it (fg_ab_map_t: record 0, record 1, slot 0, slot 1, slot bytes) */
    uint32_t update_tick_banks; /* the region's banks the tick reads (code, tables): fg_flash_t.tick_banks */
} fg_stm32f4_part_t;

extern const fg_stm32f4_part_t fg_stm32f4_part;

#ifdef __cplusplus
}
#endif

#endif /* FG_BOARD_STM32F4_H */
