/*
 * fg_flash_sim.h - a simulated NOR flash with power cuts (host tests of the A/B update logic).
 *
 * Semantics of a typical MCU flash: erase sets a whole sector to 0xFF; program writes one
 * program unit (prog_unit bytes, e.g. 8) that must be erased before, and can only clear bits.
 * Every erase and every unit programmed is one "operation". With cut_at = k (1-based) power is
 * lost during operation k: only its first tear_bytes bytes take effect (a torn erase/program),
 * it and every later operation fail with FG_ERR_FLASH, until the host "reboots" (clears dead).
 *
 * Banks (the board descriptor, docs/personalise.md "Flash stalls"): on a real part an erase or program
 * stalls every read of its bank (instruction fetch and data) until it completes - a sector erase of
 * an STM32F4 for up to 2 s. bank_size splits the region into banks from its start (0: the board
 * declared none, nothing is checked: a host simulation); tick_banks names the banks the 1 kHz tick
 * reads outside the A/B slots (vector table, ISR, control law, model walk, base tables). The A/B
 * layer (fg_ab.c) refuses to erase a sector of such a bank, or of the active image's bank, with
 * FG_ERR_BANK - unless tick_hold is set and reads nonzero: the tick has acknowledged that it holds the
 * motor command at zero in the device's safe window (fg_pers_output, docs/personalise.md "Single-bank
 * parts: a deferred install"), so the stall is expected and no torque is commanded through it.
 * Built with -DFG_FLASH_SIM_STALL, every erase / program unit first calls the board's
 * fg_flash_sim_stall (the qemu proof image: the operation's stall window, a busy wait).
 *
 * OTP: a descriptor's otp names a second region that is programmed once and never erased (an
 * STM32F4's 512-byte OTP area); the A/B layer keeps an anti-rollback floor there (fg_ab.h).
 */
#ifndef FG_FLASH_SIM_H
#define FG_FLASH_SIM_H

#include <stdint.h>

#include "fg_runtime.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct fg_flash_s {
    uint8_t *mem;         /* memory-mapped flash contents (reads are plain loads) */
    uint32_t size;        /* bytes, a multiple of sector_size */
    uint32_t sector_size; /* erase granularity */
    uint32_t prog_unit;   /* program granularity (4, 8, 16 or 32) */
    uint32_t ops;         /* operations attempted so far */
    uint32_t cut_at;      /* 0 = never; else power is cut during operation number cut_at */
    uint32_t tear_bytes;  /* bytes of the interrupted operation that still take effect */
    uint8_t dead;         /* 1 after the cut: all operations fail */
    uint32_t bank_size;   /* bytes of one bank, banks counted from the region's start (0: not declared) */
    uint32_t tick_banks;  /* bit b: the tick reads bank b (code, vector table, tables); banks 0..31 */
    const volatile uint32_t *tick_hold; /* NULL, or the tick's word "motor command held at 0 in a safe
                                         * window" (fg_pers_t.hold_ack): nonzero lets such an erase run */
    struct fg_flash_s *otp; /* NULL, or the part's one-time-programmable area for the anti-rollback floor
                             * (programmed, never erased: the A/B layer's OTP floor entries) */
    void (*on_op)(void *ctx, uint32_t addr, uint32_t erase); /* NULL, or called before every operation
                                                               * (host tests: a DMA still writing a buffer) */
    void *on_op_ctx;
    struct fg_flash_s *power; /* simulation: the region whose operation count and power cut this one shares
                               * (the OTP area shares the main flash's supply; NULL: its own) */
} fg_flash_t;

#ifdef FG_FLASH_SIM_STALL
/* The board's stall window of one operation at addr (erase = 1: a sector, 0: a program unit). */
void fg_flash_sim_stall(const fg_flash_t *fl, uint32_t addr, uint32_t erase);
#endif

/* Erase the sector starting at addr (sector aligned) to 0xFF. */
fg_status_t fg_flash_erase(fg_flash_t *fl, uint32_t addr);

/* Program n bytes (n and addr multiples of prog_unit) into erased units; one operation per unit. */
fg_status_t fg_flash_program(fg_flash_t *fl, uint32_t addr, const uint8_t *src, uint32_t n);

#ifdef __cplusplus
}
#endif

#endif /* FG_FLASH_SIM_H */
