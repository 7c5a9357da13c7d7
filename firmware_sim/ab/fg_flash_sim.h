/*
 * fg_flash_sim.h - a simulated NOR flash with power cuts (host tests of the A/B update logic).
 *
 * Semantics of a typical MCU flash: erase sets a whole sector to 0xFF; program writes one
 * program unit (prog_unit bytes, e.g. 8) that must be erased before, and can only clear bits.
 * Every erase and every unit programmed is one "operation". With cut_at = k (1-based) power is
 * lost during operation k: only its first tear_bytes bytes take effect (a torn erase/program),
 * it and every later operation fail with FG_ERR_FLASH, until the host "reboots" (clears dead).
 */
#ifndef FG_FLASH_SIM_H
#define FG_FLASH_SIM_H

#include <stdint.h>

#include "fg_runtime.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
    uint8_t *mem;         /* memory-mapped flash contents (reads are plain loads) */
    uint32_t size;        /* bytes, a multiple of sector_size */
    uint32_t sector_size; /* erase granularity */
    uint32_t prog_unit;   /* program granularity (4, 8, 16 or 32) */
    uint32_t ops;         /* operations attempted so far */
    uint32_t cut_at;      /* 0 = never; else power is cut during operation number cut_at */
    uint32_t tear_bytes;  /* bytes of the interrupted operation that still take effect */
    uint8_t dead;         /* 1 after the cut: all operations fail */
} fg_flash_t;

/* Erase the sector starting at addr (sector aligned) to 0xFF. */
fg_status_t fg_flash_erase(fg_flash_t *fl, uint32_t addr);

/* Program n bytes (n and addr multiples of prog_unit) into erased units; one operation per unit. */
fg_status_t fg_flash_program(fg_flash_t *fl, uint32_t addr, const uint8_t *src, uint32_t n);

#ifdef __cplusplus
}
#endif

#endif /* FG_FLASH_SIM_H */
