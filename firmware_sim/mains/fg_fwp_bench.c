/*
 * fg_fwp_bench.c - measurement image of the stage the personalising control firmware adds to its tick
 * (fg_firmware_pers_tick: fg_pers_sample on the step's features, then fg_pers_output on the envelope's
 * command; benchmarks/bench_fwpers.py, docs/personalise.md "In the control firmware"). The data is the
 * generated fg_pq_data.c of forestgen.firmware.personalise_qemu. The emulator calls fg_fwp_bench_run(in):
 *   in[0] = 0: boot the A/B device (flash simulated in RAM) and fg_pers_init; returns the status;
 *   in[0] = 1: the measured stage on x = in[1..4], cmd = in[5] | in[6] << 16; returns fg_pers_output;
 *   in[0] = 2: one fg_pers_step (the background side between two ticks); returns its event.
 */
#include <stddef.h>
#include <stdint.h>

#include "fg_pq_data.h"

#define FG_FB_SECTOR 4096u
#define FG_FB_SLOT_SECTORS 4u
#define FG_FB_FLASH_BYTES ((2u + 2u * FG_FB_SLOT_SECTORS) * FG_FB_SECTOR)

int16_t fg_bench_input[7];
uint8_t fg_fb_flash_mem[FG_FB_FLASH_BYTES];
fg_flash_t fg_fb_flash;
fg_ab_t fg_fb_ab;
fg_pers_t fg_fb_pers;
fg_segment_t fg_fb_base;
volatile int32_t fg_bench_output;

__attribute__((noinline, used)) int32_t fg_fwp_bench_run(const int16_t *in);
__attribute__((noinline, used)) int32_t fg_fwp_bench_run(const int16_t *in)
{
    if (in[0] == 0) {
        return (int32_t)fg_pq_boot(&fg_fb_flash, fg_fb_flash_mem, FG_FB_FLASH_BYTES, FG_FB_SECTOR, FG_FB_SLOT_SECTORS,
                                   &fg_fb_base, &fg_fb_ab, &fg_fb_pers);
    }
    if (in[0] == 1) {
        const int32_t cmd = (int32_t)((uint32_t)(uint16_t)in[5] | ((uint32_t)(uint16_t)in[6] << 16));
        fg_pers_sample(&fg_fb_pers, &in[1]);
        return fg_pers_output(&fg_fb_pers, cmd);
    }
    return (int32_t)fg_pers_step(&fg_fb_pers, 0u);
}

int main(void)
{
    for (;;) {
        fg_bench_output = fg_fwp_bench_run(fg_bench_input);
    }
}
