/* The flash rig (forestgen.target.flashrig): the STM32F4 flash driver (fg_flash_stm32f4.c) and the A/B
 * layer (fg_ab.c) on a board's part, run in unicorn against the register-level model of the flash
 * controller (forestgen.target.flashctl). The emulator calls fg_fr_run() on the word buffer fg_fr_in:
 *
 *   word 0  command     word 1..7 arguments     from word 8: data (bytes)
 *
 *   0 region   first, n, core_hz                      fg_flash_stm32f4_region over chip sectors [first, first+n)
 *   1 erase    addr                                   fg_flash_erase
 *   2 program  addr, n                   data          fg_flash_program
 *   3 boot     rec0, rec1, slot0, slot1, slot_bytes, n_base_nodes, n_base_trees
 *              data: abi (abi_id, n_features, max_depth, max_nodes, max_total_trees, weight), public key
 *              (32 B), base id (32 B), the unit's device id (16 B), then the base's pre-order node words and roots
 *   4 install  len                       data: image   fg_ab_install
 *   5 confirm                                          fg_ab_confirm
 *   6 predict                            data: int16 x fg_ab_predict (the return value)
 *   7 state    (fg_fr_out: boot, active slot, seq, trial, security floor, n_segs, last_error)
 *   8 hold     on, tick_banks                         fg_flash_t.tick_hold -> a word holding `on`, tick_banks
 *   9 standstill  still_ticks, still_q6, step, tick_banks   the clinic's standstill hold (fg_hold_init):
 *                                                     fg_flash_t.tick_hold -> its ack, tick_banks
 *  10 request  on                                     fg_hold_request (the background's side)
 *  11 tick     n, n_channels   data: n x n_channels int16 raw, then n int32 commands
 *                                                     fg_hold_output per step, the outputs in fg_fr_ticks
 *  12 watchdog                                        fg_board_watchdog_start (the IWDG at its 34-94 ms)
 * Every command returns its status (predict: the output) and leaves fg_flash_t.hw_status in fg_fr_out[7].
 * Built for a board (its fg_board_part.c) with Monocypher; memset/memcpy from fg_mem.c. */
#include <stddef.h>
#include <stdint.h>

#include "fg_ab.h"
#include "fg_board.h"
#include "fg_flash_stm32f4.h"
#include "fg_hold.h"

#ifndef FG_FR_IN_WORDS
#define FG_FR_IN_WORDS 16384u
#endif
#define FG_FR_MAX_BASE 4096u

union fg_fr_buffer {
    int16_t h[2u * FG_FR_IN_WORDS];
    uint32_t w[FG_FR_IN_WORDS];
};

union fg_fr_buffer fg_fr_in;
uint32_t fg_fr_out[16];

static fg_flash_t fg_fr_flash;
static uint32_t fg_fr_sizes[32];
static fg_ab_t fg_fr_ab;
static fg_segment_t fg_fr_base;
static uint32_t fg_fr_base_words[FG_FR_MAX_BASE];
static uint8_t fg_fr_key[32], fg_fr_id[32], fg_fr_device[16];
static uint32_t fg_fr_image[FG_FR_IN_WORDS];
static volatile uint32_t fg_fr_hold; /* the tick's "motor held at zero" word (fg_ab.h "Flash banks") */
static fg_hold_t fg_fr_standstill;    /* the clinic's standstill hold (command 9) */
const volatile uint32_t *volatile fg_fr_hold_word; /* what tick_hold points at (the flash model reads it) */
int32_t fg_fr_ticks[4096];            /* fg_hold_output of the last tick command */

static const uint8_t *fg_fr_data(void) { return (const uint8_t *)(const void *)&fg_fr_in.w[8]; }

static fg_status_t fg_fr_boot(const uint32_t *a)
{
    const uint32_t *d = &fg_fr_in.w[8];
    const uint32_t n_nodes = a[5], n_trees = a[6];
    fg_ab_map_t map;
    fg_abi_t abi;
    uint32_t i;
    if (n_nodes + n_trees > FG_FR_MAX_BASE) {
        return FG_ERR_BUDGET;
    }
    for (i = 0u; i < 32u; ++i) {
        fg_fr_key[i] = fg_fr_data()[24u + i];
        fg_fr_id[i] = fg_fr_data()[56u + i];
    }
    for (i = 0u; i < 16u; ++i) {
        fg_fr_device[i] = fg_fr_data()[88u + i];
    }
    for (i = 0u; i < n_nodes + n_trees; ++i) {
        fg_fr_base_words[i] = d[26u + i];
    }
    fg_fr_base.nodes = fg_fr_base_words;
    fg_fr_base.roots = &fg_fr_base_words[n_nodes];
    fg_fr_base.n_nodes = n_nodes;
    fg_fr_base.n_trees = (uint16_t)n_trees;
    fg_fr_base.weight = (uint16_t)d[5];
    fg_fr_base.layout = (uint8_t)FG_LAYOUT_PREORDER;
    fg_fr_base.n_features = (uint8_t)d[1];
    fg_fr_base.n_heap = 0u;
    fg_fr_base.leaves = NULL;
    fg_fr_base.heap_depth = 0u;
    abi.abi_id = d[0];
    abi.n_features = d[1];
    abi.max_depth = d[2];
    abi.max_nodes = d[3];
    abi.max_total_trees = d[4];
    abi.public_key = fg_fr_key;
    abi.base_id = fg_fr_id;
    abi.min_security_counter = 0u;
    abi.local_key = NULL;
    abi.keyset = NULL; /* the A/B boot points it at the stored key set */
    abi.device_id = fg_fr_device;
    abi.device_class = 0u;
    map.record[0] = a[0];
    map.record[1] = a[1];
    map.slot[0] = a[2];
    map.slot[1] = a[3];
    map.slot_bytes = a[4];
    return fg_ab_boot_map(&fg_fr_ab, &fg_fr_flash, &map, &abi, &fg_fr_base, 1u);
}

int32_t fg_fr_run(const int16_t *in);
int32_t fg_fr_run(const int16_t *in)
{
    const uint32_t *w = (const uint32_t *)(const void *)in;
    const uint32_t *a = &w[1];
    int32_t r = (int32_t)FG_ERR_STATE;
    uint32_t i;
    switch (w[0]) {
    case 0u:
        r = (int32_t)fg_flash_stm32f4_region(&fg_fr_flash, a[0], a[1], fg_fr_sizes, a[2]);
        break;
    case 1u:
        r = (int32_t)fg_flash_erase(&fg_fr_flash, a[0]);
        break;
    case 2u:
        r = (int32_t)fg_flash_program(&fg_fr_flash, a[0], fg_fr_data(), a[1]);
        break;
    case 3u:
        r = (int32_t)fg_fr_boot(a);
        break;
    case 4u:
        for (i = 0u; i < (a[0] + 3u) / 4u && i < FG_FR_IN_WORDS - 8u; ++i) {
            fg_fr_image[i] = w[8u + i];
        }
        r = (int32_t)fg_ab_install(&fg_fr_ab, (const uint8_t *)(const void *)fg_fr_image, a[0]);
        break;
    case 5u:
        r = (int32_t)fg_ab_confirm(&fg_fr_ab);
        break;
    case 6u:
        r = fg_ab_predict(&fg_fr_ab, (const int16_t *)(const void *)&w[8]);
        break;
    case 8u:
        fg_fr_hold = a[0];
        fg_fr_flash.tick_hold = &fg_fr_hold;
        fg_fr_flash.tick_banks = a[1];
        r = (int32_t)FG_OK;
        break;
    case 9u:
        r = fg_hold_init(&fg_fr_standstill, a[0], (int32_t)a[1], (int32_t)a[2]);
        fg_fr_flash.tick_hold = &fg_fr_standstill.ack;
        fg_fr_flash.tick_banks = a[3];
        break;
    case 10u:
        fg_hold_request(&fg_fr_standstill, a[0]);
        r = (int32_t)FG_OK;
        break;
    case 11u:
        for (i = 0u; i < a[0] && i < 4096u && a[1] <= FG_HOLD_MAX_CHANNELS; ++i) {
            const int32_t *cmd = (const int32_t *)(const void *)&fg_fr_in.h[16u + ((a[0] * a[1] + 1u) & ~1u)];
            fg_fr_ticks[i] = fg_hold_output(&fg_fr_standstill, &fg_fr_in.h[16u + i * a[1]], a[1], cmd[i]);
        }
        r = (int32_t)fg_fr_standstill.ack;
        break;
    case 12u:
        fg_board_watchdog_start();
        r = (int32_t)FG_OK;
        break;
    default:
        r = (int32_t)FG_OK;
        break;
    }
    fg_fr_hold_word = fg_fr_flash.tick_hold;
    fg_fr_out[0] = (uint32_t)fg_fr_ab.boot;
    fg_fr_out[1] = fg_fr_ab.active.slot;
    fg_fr_out[2] = fg_fr_ab.active.seq;
    fg_fr_out[3] = fg_fr_ab.trial;
    fg_fr_out[4] = fg_fr_ab.security_floor;
    fg_fr_out[5] = fg_fr_ab.n_segs;
    fg_fr_out[6] = (uint32_t)fg_fr_ab.last_error;
    fg_fr_out[7] = fg_fr_flash.hw_status;
    return r;
}

int main(void)
{
    for (;;) {
        (void)fg_fr_run(fg_fr_in.h);
    }
}
