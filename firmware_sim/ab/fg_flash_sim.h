/*
 * fg_flash_sim.h - a simulated NOR flash with power cuts (host tests of the A/B update logic, the RAM
 * update region of mps2_an386): the operations of fg_flash.h over plain memory.
 *
 * Semantics of a typical MCU flash: erase sets a whole sector (fg_flash_t.sectors, or sector_size) to
 * 0xFF; program writes one program unit (prog_unit bytes, e.g. 8) that must be erased before, and can
 * only clear bits. Every erase and every unit programmed is one "operation". With cut_at = k (1-based)
 * power is lost during operation k: only its first tear_bytes bytes take effect (a torn erase/program),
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

#include "fg_flash.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifdef FG_FLASH_SIM_STALL
/* The board's stall window of one operation at addr (erase = 1: a sector, 0: a program unit). */
void fg_flash_sim_stall(const fg_flash_t *fl, uint32_t addr, uint32_t erase);
#endif

#ifdef __cplusplus
}
#endif

#endif /* FG_FLASH_SIM_H */
