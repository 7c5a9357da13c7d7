/* fg_firmware_pers.c - the personalisation task inside the control firmware (see fg_firmware_pers.h). */
#include <stddef.h>
#include <stdint.h>

#include "fg_control.h"
#include "fg_firmware_pers.h"
#include "fg_pq_data.h"

#ifndef FG_MODEL_SEGMENTS
#error "FG_FIRMWARE_PERSONALISE needs the export's segments (FG_MODEL_SEGMENTS: fg_features.h of a table-walk export)"
#endif
#if !defined(FG_BOARD_MPS2_AN386)
#error "FG_FIRMWARE_PERSONALISE runs on mps2_an386's RAM update region (fg_flash_sim.c); the STM32F4 boards' region (fg_board_update_flash) is wired to the clinic's path only"
#endif

static uint8_t fg_fwp_flash_mem[FG_FIRMWARE_PERS_FLASH_BYTES]; /* the update region: records, slot 0, slot 1 */
static fg_flash_t fg_fwp_flash;
static fg_ab_t fg_fwp_ab;
static fg_pers_t fg_fwp_task;
static uint32_t fg_fwp_log[FG_FIRMWARE_PERS_MAX_EVENTS];
static uint32_t fg_fwp_n_log;

fg_status_t fg_firmware_pers_init(void)
{
    fg_abi_t abi;
    uint32_t i;
    fg_status_t st;
    for (i = 0u; i < FG_FIRMWARE_PERS_FLASH_BYTES; ++i) {
        fg_fwp_flash_mem[i] = 0xFFu; /* RAM flash: erased at power-up (a real part keeps its records) */
    }
    fg_fwp_flash.mem = fg_fwp_flash_mem;
    fg_fwp_flash.size = FG_FIRMWARE_PERS_FLASH_BYTES;
    fg_fwp_flash.sector_size = FG_FIRMWARE_PERS_SECTOR;
    fg_fwp_flash.prog_unit = 8u;
    fg_fwp_flash.ops = 0u;
    fg_fwp_flash.cut_at = 0u;
    fg_fwp_flash.tear_bytes = 0u;
    fg_fwp_flash.dead = 0u;
    fg_fwp_flash.bank_size = 0u;  /* RAM: erasing never stalls a read (a dual-bank part: its bank size) */
    fg_fwp_flash.tick_banks = 0u; /* the tick's code and base tables are outside the update region */
    fg_fwp_flash.tick_hold = &fg_fwp_task.hold_ack;
    fg_fwp_flash.otp = NULL; /* the RAM update region has no OTP floor (a part with OTP: its descriptor) */
    fg_fwp_flash.on_op = NULL;
    fg_fwp_flash.on_op_ctx = NULL;
    fg_fwp_flash.power = NULL;
    fg_pq_abi(&abi, FG_FIRMWARE_PERS_SLOT_SECTORS * FG_FIRMWARE_PERS_SECTOR / 4u);
    st = fg_ab_boot(&fg_fwp_ab, &fg_fwp_flash, FG_FIRMWARE_PERS_SLOT_SECTORS, &abi, &FG_MODEL_SEGMENTS[0], 1u);
    if (st == FG_OK) {
        st = fg_pers_init(&fg_fwp_task, &fg_pq_cfg, &fg_fwp_ab, fg_pq_normative);
    }
    if (st == FG_OK) {
        fg_control_set_model(fg_pers_predict, (const void *)&fg_fwp_task); /* the tick walks the task's view */
    }
    return st;
}

int32_t fg_firmware_pers_tick(int32_t cmd)
{
    int16_t x[FG_FEATURES_N_FEATURES];
    fg_control_features(x); /* the features the step just computed */
#ifdef FG_FIRMWARE_PERS_RIG
    fg_pers_sample_rig(&fg_fwp_task, x, fg_board_rig_torque());
#else
    fg_pers_sample(&fg_fwp_task, x);
#endif
    return fg_pers_output(&fg_fwp_task, cmd);
}

uint32_t fg_firmware_pers_idle(void)
{
    fg_envelope_stats_t st;
    uint32_t ev;
    fg_control_stats(&st);
    ev = fg_pers_step(&fg_fwp_task, st.fallback);
    if (ev == (uint32_t)FG_PERS_EV_INSTALLED) {
        /* a new trial: the envelope's watchdog judges it from a clear window (and lifts a latched
         * fallback of the previous model); a few stores with the tick masked */
        __asm volatile("cpsid i" ::: "memory");
        fg_control_set_model(fg_pers_predict, (const void *)&fg_fwp_task);
        __asm volatile("cpsie i" ::: "memory");
    }
    if (ev != (uint32_t)FG_PERS_EV_NONE && fg_fwp_n_log < FG_FIRMWARE_PERS_MAX_EVENTS) {
        fg_control_stats(&st);
        fg_fwp_log[fg_fwp_n_log] = (st.steps << 8) | ev;
        fg_fwp_n_log += 1u;
    }
    return ev;
}

const fg_pers_t *fg_firmware_pers_task(void)
{
    return &fg_fwp_task;
}

const fg_ab_t *fg_firmware_pers_ab(void)
{
    return &fg_fwp_ab;
}

uint32_t fg_firmware_pers_events(const uint32_t **log)
{
    *log = fg_fwp_log;
    return fg_fwp_n_log;
}
