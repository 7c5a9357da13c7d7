/* STM32f407xG (RM0090 table 5, DS8626): 1 MB single-bank flash, sectors 0-3 16 KB, 4 64 KB, 5-11 128 KB;
 * regulator scale 1 is PWR_CR bit 14 (bit 15 reserved), no VOSRDY; FLASH_SR without RDERR. */
#include "fg_board_stm32f4.h"

const fg_stm32f4_part_t fg_stm32f4_part = {
    FG_STM32F4_DEV_F40X, (uint32_t)1u << 14, 0u, 1024u * 1024u, 1024u * 1024u, 0u,
    3u, {{4u, 16u * 1024u, 0u}, {1u, 64u * 1024u, 4u}, {7u, 128u * 1024u, 5u}, {0u, 0u, 0u}, {0u, 0u, 0u}, {0u, 0u, 0u}},
    /* update region: sectors 1-11; records in the 16 KB sectors 1, 2, slots in 8-9 and 10-11 (256 KB each); the
     * code in sectors 0 and 3-7 shares the one bank: every erase waits for the tick's hold (fg_ab.h) */
    1u, 11u, {0x0u, 0x4000u, 0x7C000u, 0xBC000u, 0x40000u}, 1u};
