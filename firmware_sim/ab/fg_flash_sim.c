/* fg_flash_sim.c - simulated NOR flash with power cuts (see fg_flash_sim.h). */
#include <stddef.h>

#include "fg_flash_sim.h"

#ifdef FG_FLASH_SIM_STALL
#define FG__FLASH_STALL(fl, addr, erase) fg_flash_sim_stall((fl), (addr), (erase))
#else
#define FG__FLASH_STALL(fl, addr, erase) ((void)0)
#endif

/* Count one operation on the region's supply; returns the number of bytes of it that take effect (n, or
 * tear_bytes). */
static uint32_t fg__flash_begin(fg_flash_t *fl, uint32_t n)
{
    fg_flash_t *pw = (fl->power != NULL) ? fl->power : fl;
    if (pw->dead != 0u) {
        return 0u;
    }
    pw->ops += 1u;
    if (pw->cut_at != 0u && pw->ops == pw->cut_at) {
        pw->dead = 1u;
        return (pw->tear_bytes < n) ? pw->tear_bytes : n;
    }
    return n;
}

static uint32_t fg__flash_dead(const fg_flash_t *fl)
{
    return ((fl->power != NULL) ? fl->power : fl)->dead;
}

fg_status_t fg_flash_erase(fg_flash_t *fl, uint32_t addr)
{
    uint32_t i, done, bytes;
    if (fl == NULL) {
        return FG_ERR_FLASH;
    }
    bytes = fg_flash_sector_bytes(fl, addr);
    if (bytes == 0u || bytes > fl->size - addr) {
        return FG_ERR_FLASH;
    }
    FG__FLASH_STALL(fl, addr, 1u);
    if (fl->on_op != NULL) {
        fl->on_op(fl->on_op_ctx, addr, 1u);
    }
    done = fg__flash_begin(fl, bytes);
    for (i = 0u; i < done; ++i) {
        fl->mem[addr + i] = 0xFFu;
    }
    return (fg__flash_dead(fl) != 0u) ? FG_ERR_FLASH : FG_OK;
}

fg_status_t fg_flash_program(fg_flash_t *fl, uint32_t addr, const uint8_t *src, uint32_t n)
{
    uint32_t u, i, done;
    if (fl == NULL || src == NULL || addr % fl->prog_unit != 0u || n % fl->prog_unit != 0u || addr > fl->size ||
        n > fl->size - addr) {
        return FG_ERR_FLASH;
    }
    for (u = 0u; u < n; u += fl->prog_unit) {
        for (i = 0u; i < fl->prog_unit; ++i) {
            if (fl->mem[addr + u + i] != 0xFFu) {
                return FG_ERR_FLASH; /* programming a unit that is not erased */
            }
        }
        FG__FLASH_STALL(fl, addr + u, 0u);
        if (fl->on_op != NULL) {
            fl->on_op(fl->on_op_ctx, addr + u, 0u);
        }
        done = fg__flash_begin(fl, fl->prog_unit);
        for (i = 0u; i < done; ++i) {
            fl->mem[addr + u + i] = (uint8_t)(fl->mem[addr + u + i] & src[u + i]);
        }
        if (fg__flash_dead(fl) != 0u) {
            return FG_ERR_FLASH;
        }
    }
    return FG_OK;
}
