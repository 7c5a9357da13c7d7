/*
 * fg_pers_bench.c - measurement image of one background step of the personalisation task on the
 * Cortex-M4 (forestgen.firmware.personalise_m4, `forestgen personalise ... --m4-cost`). The data (recorded
 * ticks, base model, board key, configuration, normative table) is linked in from the generated
 * fg_pq_data.c of forestgen.firmware.personalise_qemu. The emulator calls fg_pers_bench_run(in) on the same
 * machine twice:
 *   in[0] = 0: boot the A/B device (flash simulated in RAM, FG_PB_SECTOR x FG_PB_SLOT_SECTORS per
 *              slot), fg_pers_init, then ticks 0 .. k-1 (k = in[1] | in[2] << 16) with
 *              fg_pers_sample + fg_pers_step each (as forestgen.device.personalise.run_stream; fg_pers_sample_rig
 *              with the recorded torque when the rig's channel is linked in), and tick k's sample;
 *              returns the status;
 *   in[0] = 1: tick k's fg_pers_step - the measured background step (gates, resampling, the fit in
 *              chunks streamed to the slot, self-tests, MAC and CRC, validation from flash, commit);
 *              returns its event (FG_PERS_EV_*). fg_pb_flash.ops counts its erase / program operations.
 * The installed image stays in the slot, where the host reads it back (fg_ab_active_image).
 */
#include <stddef.h>
#include <stdint.h>

#include "fg_pq_data.h"

#ifndef FG_PB_SECTOR
#define FG_PB_SECTOR 16384u
#endif
#ifndef FG_PB_SLOT_SECTORS
#define FG_PB_SLOT_SECTORS 8u
#endif
#define FG_PB_FLASH_BYTES ((2u + 2u * FG_PB_SLOT_SECTORS) * FG_PB_SECTOR)

int16_t fg_bench_input[4];
uint8_t fg_pb_flash_mem[FG_PB_FLASH_BYTES]; /* stands in for the MCU's flash (not counted as RAM) */
fg_flash_t fg_pb_flash;
fg_ab_t fg_pb_ab;
fg_pers_t fg_pb_pers;
fg_segment_t fg_pb_base;
volatile int32_t fg_bench_output;

static fg_status_t fg_pb_setup(uint32_t k)
{
    uint32_t i;
    fg_status_t st = fg_pq_boot(&fg_pb_flash, fg_pb_flash_mem, FG_PB_FLASH_BYTES, FG_PB_SECTOR, FG_PB_SLOT_SECTORS,
                                &fg_pb_base, &fg_pb_ab, &fg_pb_pers);
    if (st == FG_OK && k >= fg_pq_n_ticks) {
        st = FG_ERR_LENGTH;
    }
    for (i = 0u; st == FG_OK && i <= k; ++i) {
        fg_pq_sample(&fg_pb_pers, &fg_pq_X[(size_t)i * fg_pq_cfg.n_features], i);
        if (i < k) {
            (void)fg_pers_step(&fg_pb_pers, 0u);
        }
    }
    fg_pb_flash.ops = 0u;
    return st;
}

__attribute__((noinline, used)) int32_t fg_pers_bench_run(const int16_t *in)
{
    const uint32_t k = (uint32_t)(uint16_t)in[1] | ((uint32_t)(uint16_t)in[2] << 16);
    if (in[0] == 0) {
        return (int32_t)fg_pb_setup(k);
    }
    return (int32_t)fg_pers_step(&fg_pb_pers, 0u);
}

int main(void)
{
    for (;;) {
        fg_bench_output = fg_pers_bench_run(fg_bench_input);
    }
}
