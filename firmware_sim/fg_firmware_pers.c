/* fg_firmware_pers.c - the personalisation task inside the control firmware (see fg_firmware_pers.h). */
#include <stddef.h>
#include <stdint.h>

#include "fg_control.h"
#include "fg_firmware_pers.h"
#include "fg_pq_data.h"

#if !defined(FG_MODEL_SEGMENTS) || !defined(FG_MODEL_N_SEGMENTS)
#error "FG_FIRMWARE_PERSONALISE needs the export's segments, base first (FG_MODEL_SEGMENTS, FG_MODEL_N_SEGMENTS: fg_features.h of a table-walk export)"
#endif
#if !defined(FG_BOARD_MPS2_AN386)
#error "FG_FIRMWARE_PERSONALISE runs on mps2_an386's RAM update region (fg_flash_sim.c); the STM32F4 boards' region (fg_board_update_flash) is wired to the clinic's path only"
#endif

static uint8_t fg_fwp_flash_mem[FG_FIRMWARE_PERS_FLASH_BYTES]; /* the update region: records, slot 0, slot 1 */
static uint8_t fg_fwp_latch_mem[2u * FG_FIRMWARE_PERS_SECTOR]; /* the persistent latch's region */
static fg_flash_t fg_fwp_flash, fg_fwp_latch_flash;
static fg_ab_t fg_fwp_ab;
static fg_latch_t fg_fwp_latch;
static fg_pers_t fg_fwp_task;
static uint32_t fg_fwp_log[FG_FIRMWARE_PERS_MAX_EVENTS];
static uint32_t fg_fwp_n_log;

fg_status_t fg_firmware_pers_init(void)
{
    fg_abi_t abi;
    fg_envelope_t env;
    fg_status_t st;
    /* RAM-backed regions (mps2_an386 has no on-chip flash; a real part keeps its records): erased at power-up;
     * RAM: erasing never stalls a read, the tick's code and base tables are outside the update region */
    fg_pq_flash_init(&fg_fwp_flash, fg_fwp_flash_mem, FG_FIRMWARE_PERS_FLASH_BYTES, FG_FIRMWARE_PERS_SECTOR);
    fg_pq_flash_init(&fg_fwp_latch_flash, fg_fwp_latch_mem, 2u * FG_FIRMWARE_PERS_SECTOR, FG_FIRMWARE_PERS_SECTOR);
    fg_fwp_flash.tick_hold = &fg_fwp_task.hold_ack;
    fg_fwp_flash.otp = NULL; /* the RAM update region has no OTP floor (a part with OTP: its descriptor) */
    fg_fwp_flash.on_op = NULL;
    fg_fwp_flash.on_op_ctx = NULL;
    fg_fwp_flash.power = NULL;
    fg_pq_abi(&abi, FG_FIRMWARE_PERS_SLOT_SECTORS * FG_FIRMWARE_PERS_SECTOR / 4u);
    fg_control_envelope(&env);
    /* the judge scores a trial as the loop runs it: the task's bound must be the loop's */
    st = (fg_pq_cfg.delta == env.delta) ? FG_OK : FG_ERR_STATE;
    if (st == FG_OK) {
        st = fg_latch_boot(&fg_fwp_latch, &fg_fwp_latch_flash);
    }
    if (st == FG_OK) {
        /* the exported model, all its segments: the tick runs exactly it until the first install */
        st = fg_ab_boot(&fg_fwp_ab, &fg_fwp_flash, FG_FIRMWARE_PERS_SLOT_SECTORS, &abi, FG_MODEL_SEGMENTS,
                        FG_MODEL_N_SEGMENTS);
    }
    if (st == FG_OK) {
        st = fg_pers_init(&fg_fwp_task, &fg_pq_cfg, &fg_fwp_ab, fg_pq_normative);
    }
    if (st == FG_OK) {
        if (fg_fwp_latch.latched != 0u) {
            fg_control_latch(fg_fwp_latch.cause); /* latched before this boot: the safe model from the first tick */
        }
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
    if (st.fallback != 0u && (fg_fwp_latch.latched == 0u || (st.fallback_cause & ~fg_fwp_latch.cause) != 0u)) {
        (void)fg_latch_set(&fg_fwp_latch, st.fallback_cause); /* persist it: it survives installs and reboots */
    }
    ev = fg_pers_step(&fg_fwp_task, st.fallback);
    if (ev == (uint32_t)FG_PERS_EV_INSTALLED) {
        /* a new trial: the envelope's watchdog judges it from a clear window; a few stores with the tick masked */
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

fg_status_t fg_firmware_pers_clinic_reset(const uint8_t sig[FG_CLINIC_SIG_SIZE])
{
    const fg_status_t st = fg_latch_clear(&fg_fwp_latch, &fg_fwp_ab.abi, sig);
    if (st == FG_OK) {
        __asm volatile("cpsid i" ::: "memory");
        fg_control_clear_latch();
        __asm volatile("cpsie i" ::: "memory");
    }
    return st;
}

fg_status_t fg_firmware_pers_clinic_confirm(const uint8_t sig[FG_CLINIC_SIG_SIZE])
{
    return fg_pers_clinic_confirm(&fg_fwp_task, &fg_fwp_latch, sig);
}

const fg_latch_t *fg_firmware_pers_latch(void)
{
    return &fg_fwp_latch;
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
