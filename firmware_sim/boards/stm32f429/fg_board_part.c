/* STM32F429xI (RM0090 table 6, DS9405): 2 MB flash in two 1 MB banks (read-while-write), each 4 x 16 KB,
 * 64 KB, 7 x 128 KB, the second bank's sectors numbered 16..27 in FLASH_CR.SNB (RM0090 3.9.8); regulator
 * scale 1 is PWR_CR VOS = 11, ready when PWR_CSR.VOSRDY; FLASH_SR has RDERR. (The 1 MB STM32F42xxG with
 * the DB1M option bit: two 512 KB banks, sectors 0-7 and 12-19: another board C.) */
#include "fg_board_stm32f4.h"

const fg_stm32f4_part_t fg_stm32f4_part = {
    FG_STM32F4_DEV_F42X, (uint32_t)3u << 14, 1u, 2048u * 1024u, 1024u * 1024u, 1u,
    6u, {{4u, 16u * 1024u, 0u}, {1u, 64u * 1024u, 4u}, {7u, 128u * 1024u, 5u},
         {4u, 16u * 1024u, 16u}, {1u, 64u * 1024u, 20u}, {7u, 128u * 1024u, 21u}},
    /* update region: bank 2 (sectors 12-23); records in the 16 KB sectors 12, 13, slots in the 128 KB sectors 17, 18;
     * the code in bank 1: the tick reads bank 2 only through the active image (fg_ab.h "Flash banks") */
    12u, 12u, {0x0u, 0x4000u, 0x20000u, 0x40000u, 0x20000u}, 0u};
