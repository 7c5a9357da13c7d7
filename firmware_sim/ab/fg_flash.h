/*
 * fg_flash.h - the flash region the A/B update layer (fg_ab.c) writes, and the two operations every
 * flash backend implements: fg_flash_sim.c (a simulated NOR flash with power cuts, host tests and the
 * RAM "flash" of mps2_an386) and fg_flash_stm32f4.c (the STM32F4 flash controller, RM0090).
 *
 * The region is memory-mapped (reads are plain loads from mem); addresses are offsets from mem.
 * Sectors: `sectors` lists the region's sector sizes in address order (n_sectors of them; e.g. an
 * STM32F4's 16/64/128 KB sectors), or NULL for uniform sectors of sector_size bytes. Erase works on one
 * whole sector (to 0xFF); program writes whole program units (prog_unit bytes) that must be erased and
 * can only clear bits. bank_size / tick_banks / tick_hold: the board's bank descriptor (fg_ab.h).
 */
#ifndef FG_FLASH_H
#define FG_FLASH_H

#include <stddef.h>
#include <stdint.h>

#include "fg_runtime.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct fg_flash_s {
    uint8_t *mem;         /* memory-mapped flash contents (reads are plain loads) */
    uint32_t size;        /* bytes: the sum of the sectors */
    uint32_t sector_size; /* uniform sector (erase) size when sectors == NULL */
    uint32_t prog_unit;   /* program granularity (4, 8, 16 or 32) */
    uint32_t ops;         /* fg_flash_sim.c: operations attempted so far */
    uint32_t cut_at;      /* fg_flash_sim.c: 0 = never; else power is cut during operation number cut_at */
    uint32_t tear_bytes;  /* fg_flash_sim.c: bytes of the interrupted operation that still take effect */
    uint8_t dead;         /* fg_flash_sim.c: 1 after the cut: all operations fail */
    uint32_t bank_size;   /* bytes of one bank, banks counted from the region's start (0: not declared) */
    uint32_t tick_banks;  /* bit b: the tick reads bank b (code, vector table, tables); banks 0..31 */
    const volatile uint32_t *tick_hold; /* NULL, or the tick's word "motor command held at 0 in a safe
                                         * window" (fg_pers_t.hold_ack, fg_hold_t.ack): nonzero lets such
                                         * an erase run */
    struct fg_flash_s *otp; /* NULL, or the part's one-time-programmable area for the anti-rollback floor
                             * (programmed, never erased: the A/B layer's OTP floor entries) */
    void (*on_op)(void *ctx, uint32_t addr, uint32_t erase); /* fg_flash_sim.c: NULL, or called before every
                                                               * operation (host tests: a DMA still writing) */
    void *on_op_ctx;
    struct fg_flash_s *power; /* fg_flash_sim.c: the region whose operation count and power cut this one
                               * shares (the OTP area shares the main flash's supply; NULL: its own) */
    const uint32_t *sectors; /* sector sizes in address order, or NULL: uniform sector_size */
    uint32_t n_sectors;      /* entries of sectors */
    uint32_t hw_status;      /* the controller's error flags of the last failed operation (0: none) */
} fg_flash_t;

/* Bytes of the sector that starts at addr, or 0 if no sector of the region starts there. */
static inline uint32_t fg_flash_sector_bytes(const fg_flash_t *fl, uint32_t addr)
{
    uint32_t i, start = 0u, bytes = 0u;
    if (fl->sectors == NULL) {
        if (fl->sector_size != 0u && addr % fl->sector_size == 0u && addr < fl->size) {
            bytes = fl->sector_size;
        }
    } else {
        for (i = 0u; i < fl->n_sectors && start <= addr && bytes == 0u; ++i) {
            if (start == addr) {
                bytes = fl->sectors[i];
            }
            start += fl->sectors[i];
        }
    }
    return bytes;
}

/* Whole sectors from addr covering exactly n bytes: 1 if [addr, addr + n) starts and ends on sector
 * boundaries of the region (n > 0). */
static inline uint32_t fg_flash_whole_sectors(const fg_flash_t *fl, uint32_t addr, uint32_t n)
{
    uint32_t done = 0u, s = 1u;
    while (done < n && s != 0u) {
        s = fg_flash_sector_bytes(fl, addr + done);
        done += s;
    }
    return (n > 0u && s != 0u && done == n) ? 1u : 0u;
}

/* Erase the sector starting at addr to 0xFF (FG_ERR_FLASH: no sector starts there, or it failed). */
fg_status_t fg_flash_erase(fg_flash_t *fl, uint32_t addr);

/* Program n bytes (n and addr multiples of prog_unit) into erased units (FG_ERR_FLASH otherwise). */
fg_status_t fg_flash_program(fg_flash_t *fl, uint32_t addr, const uint8_t *src, uint32_t n);

#ifdef __cplusplus
}
#endif

#endif /* FG_FLASH_H */
