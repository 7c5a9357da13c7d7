/* STM32f405xG (RM0090 table 5, DS8626): 1 MB single-bank flash, sectors 0-3 16 KB, 4 64 KB, 5-11 128 KB;
 * regulator scale 1 is PWR_CR bit 14 (bit 15 reserved), no VOSRDY; FLASH_SR without RDERR. */
#include "fg_board_stm32f4.h"

const fg_stm32f4_part_t fg_stm32f4_part = {
    FG_STM32F4_DEV_F40X, (uint32_t)1u << 14, 0u, 1024u * 1024u, 1024u * 1024u, 0u,
    3u, {{4u, 16u * 1024u, 0u}, {1u, 64u * 1024u, 4u}, {7u, 128u * 1024u, 5u}, {0u, 0u, 0u}, {0u, 0u, 0u}, {0u, 0u, 0u}},
    /* update region: sectors 6-11; records in the 128 KB sectors 6, 7, slots in 8-9 and 10-11 (256 KB each); the
     * image (code, tables) in sectors 0-5 (256 KB: fg_board_update_flash refuses a larger one) shares the one
     * bank: every erase waits for the tick's standstill hold (fg_ab.h "Flash banks", fg_hold.h) */
    6u, 6u, {0x0u, 0x20000u, 0x40000u, 0x80000u, 0x40000u}, 1u};
