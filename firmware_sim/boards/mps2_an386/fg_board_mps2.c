/*
 * fg_board_mps2.c - bring-up of the Arm MPS2 AN386 (Cortex-M4 FPGA image; qemu -M mps2-an386) for
 * the forestgen firmware: one fixed 25 MHz clock (nothing to configure, FG_CLOCK_FIXED) and the
 * CMSDK APB watchdog at 0x40008000 (its interrupt is the NMI at the first time-out - the fault path -, the
 * reset at the second; one count per clock cycle).
 */
#include <stdint.h>

#include "fg_board.h"
#include "fg_fault.h"
#if defined(FG_FIRMWARE_CLINIC_UPDATE)
#include "fg_firmware_clinic.h"
#endif

#ifndef FG_MPS2_CLOCK_HZ
#define FG_MPS2_CLOCK_HZ 25000000u
#endif
#ifndef FG_MPS2_WATCHDOG_CYCLES
#define FG_MPS2_WATCHDOG_CYCLES (FG_MPS2_CLOCK_HZ / 20u) /* 50 ms to the interrupt, 100 ms to the reset */
#endif

#define FG_REG(addr) (*(volatile uint32_t *)(addr))
#define FG_WDOG_LOAD FG_REG(0x40008000u)
#define FG_WDOG_CTRL FG_REG(0x40008008u)
#define FG_WDOG_INTCLR FG_REG(0x4000800Cu)
#define FG_WDOG_RIS FG_REG(0x40008010u)
#define FG_WDOG_LOCK FG_REG(0x40008C00u)
#define FG_WDOG_UNLOCK_KEY 0x1ACCE551u

uint32_t fg_board_clock_init(void)
{
    return FG_MPS2_CLOCK_HZ;
}

uint32_t fg_board_clock_source(void)
{
    return FG_CLOCK_FIXED;
}

uint32_t fg_board_flash_bank_bytes(void)
{
    return 0u; /* no on-chip flash: code and data in SSRAM */
}

uint32_t fg_board_reset_cause(void)
{
    return FG_RESET_POWER_ON; /* no reset-cause register: a fault or the watchdog's NMI is in fg_fault_record */
}

uint32_t fg_board_nmi_cause(void)
{
    return ((FG_WDOG_RIS & 1u) != 0u) ? FG_NMI_WATCHDOG : FG_NMI_OTHER; /* the watchdog interrupt is the NMI */
}

void fg_board_watchdog_start(void)
{
    FG_WDOG_LOCK = FG_WDOG_UNLOCK_KEY;
    FG_WDOG_LOAD = FG_MPS2_WATCHDOG_CYCLES;
    FG_WDOG_CTRL = 3u; /* INTEN | RESEN */
    FG_WDOG_LOCK = 0u;
}

void fg_board_watchdog_feed(void)
{
    FG_WDOG_LOCK = FG_WDOG_UNLOCK_KEY;
    FG_WDOG_INTCLR = 1u; /* clears the interrupt and reloads the counter */
    FG_WDOG_LOCK = 0u;
}

void fg_board_watchdog_window(uint32_t on)
{
    (void)on; /* no on-chip flash: nothing stalls the CPU, the loop's timeout stays */
}

#if defined(FG_FIRMWARE_CLINIC_UPDATE)
#ifndef FG_MPS2_UPDATE_SECTOR
#define FG_MPS2_UPDATE_SECTOR 4096u
#endif
#ifndef FG_MPS2_UPDATE_SLOT_SECTORS
#define FG_MPS2_UPDATE_SLOT_SECTORS 16u /* 64 KiB slots */
#endif
#define FG_MPS2_UPDATE_BYTES ((2u + 2u * FG_MPS2_UPDATE_SLOT_SECTORS) * FG_MPS2_UPDATE_SECTOR)
#define FG_MPS2_UPDATE_MAGIC 0x48534C46u /* "FLSH": the region was erased once, at the first power-up */
/* Not zeroed, not loaded: the RAM "flash" keeps its records and slots across a reset, as a part keeps its flash. */
__attribute__((section(".noinit"), aligned(4))) static uint8_t fg_mps2_update_mem[FG_MPS2_UPDATE_BYTES];
__attribute__((section(".noinit"))) static uint32_t fg_mps2_update_erased;

fg_status_t fg_board_update_flash(fg_flash_t *flash, fg_ab_map_t *map)
{
    uint32_t i;
    if (fg_mps2_update_erased != FG_MPS2_UPDATE_MAGIC) { /* the emulator's first power-up (its RAM starts zeroed) */
        for (i = 0u; i < FG_MPS2_UPDATE_BYTES; ++i) {
            fg_mps2_update_mem[i] = 0xFFu;
        }
        fg_mps2_update_erased = FG_MPS2_UPDATE_MAGIC;
    }
    flash->mem = fg_mps2_update_mem;
    flash->size = FG_MPS2_UPDATE_BYTES;
    flash->sector_size = FG_MPS2_UPDATE_SECTOR;
    flash->prog_unit = 8u;
#ifdef FG_MPS2_UPDATE_IN_TICK_BANK
    flash->bank_size = FG_MPS2_UPDATE_BYTES; /* a test build: one bank with the tick's code, as on an STM32F407: */
    flash->tick_banks = 1u;                  /* every erase waits for the standstill hold (fg_hold.h) */
#else
    flash->bank_size = 0u; /* RAM: an erase stalls nothing */
    flash->tick_banks = 0u;
#endif
    map->record[0] = 0u;
    map->record[1] = FG_MPS2_UPDATE_SECTOR;
    map->slot[0] = 2u * FG_MPS2_UPDATE_SECTOR;
    map->slot[1] = (2u + FG_MPS2_UPDATE_SLOT_SECTORS) * FG_MPS2_UPDATE_SECTOR;
    map->slot_bytes = FG_MPS2_UPDATE_SLOT_SECTORS * FG_MPS2_UPDATE_SECTOR;
    return FG_OK;
}
#endif
