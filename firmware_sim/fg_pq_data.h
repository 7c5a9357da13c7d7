/*
 * fg_pq_data.h - the data the personalisation proof and bench images link in (fg_pq_data.c, generated
 * by forestgen.firmware.personalise_qemu.write_data: recorded ticks, the rig's torque channel if any, base model,
 * the unit's provisioning record, the clinic key, configuration, normative table) and the device bring-up and tick side both images share.
 */
#ifndef FG_PQ_DATA_H
#define FG_PQ_DATA_H

#include <stddef.h>
#include <stdint.h>

#include "fg_personalise.h"

extern const uint32_t fg_pq_n_ticks, fg_pq_reload, fg_pq_base_n_nodes, fg_pq_base_n_trees, fg_pq_base_weight;
extern const uint32_t fg_pq_abi_id;
extern const int16_t fg_pq_X[];
extern const uint32_t fg_pq_n_tau;  /* 0: no torque channel linked in, else fg_pq_n_ticks */
extern const int32_t fg_pq_tau[];   /* the rig's torque per tick (leaf Q, int32, before saturation) */
extern const uint32_t fg_pq_base_nodes[], fg_pq_base_roots[];
extern const uint8_t fg_pq_base_id[32];
extern const uint32_t fg_pq_has_clinic_key; /* 1: fg_pq_clinic_key is the clinic's root key (NAME_trust.h) */
extern const uint8_t fg_pq_clinic_key[32];
extern const int16_t *const fg_pq_normative; /* fg_normative_torque of the generated fg_normative.h */
extern const fg_pers_config_t fg_pq_cfg;

/* The unit's provisioning area (docs/trust.md): device id, class and board key, written once at
 * manufacturing, never part of an image. An STM32F4 production build names its OTP block with
 * -DFG_PROVISION_AREA=0x1FFF7800u; the emulated targets (qemu mps2-an386, the Cortex-M4 emulator) have
 * no OTP: their generated data place the record alone in the section .fg_provision, which stands for
 * that area. */
#ifdef FG_PROVISION_AREA
#define FG_PQ_PROVISION ((const uint8_t *)(FG_PROVISION_AREA))
#else
extern const uint8_t fg_pq_provision[];
#define FG_PQ_PROVISION fg_pq_provision
#endif

/* The device's loader limits and trust for the linked-in base: the unit's provisioning record (device id,
 * board key for local blobs; without a valid one the task refuses to start), the clinic's root key when
 * the data has one, slots of max_nodes node words. */
static inline void fg_pq_abi(fg_abi_t *abi, uint32_t max_nodes)
{
    abi->abi_id = fg_pq_abi_id;
    abi->n_features = fg_pq_cfg.n_features;
    abi->max_depth = 12u;
    abi->max_nodes = max_nodes;
    abi->max_total_trees = 4096u;
    abi->public_key = (fg_pq_has_clinic_key != 0u) ? fg_pq_clinic_key : NULL;
    abi->base_id = fg_pq_base_id;
    abi->min_security_counter = 0u;
    abi->keyset = NULL;
    (void)fg_provision_read(FG_PQ_PROVISION, FG_PROV_SIZE, abi); /* NULL device id / key on failure */
}

/* A flash region of `size` bytes at mem (RAM standing for flash: erased at power-up), 8-byte program unit,
 * no banks declared (the caller sets its board descriptor), no hold word. */
static inline void fg_pq_flash_init(fg_flash_t *fl, uint8_t *mem, uint32_t size, uint32_t sector)
{
    uint32_t i;
    for (i = 0u; i < size; ++i) {
        mem[i] = 0xFFu;
    }
    fl->mem = mem;
    fl->size = size;
    fl->sector_size = sector;
    fl->prog_unit = 8u;
    fl->ops = 0u;
    fl->cut_at = 0u;
    fl->tear_bytes = 0u;
    fl->dead = 0u;
    fl->bank_size = 0u;
    fl->tick_banks = 0u;
    fl->tick_hold = NULL;
    fl->otp = NULL;
    fl->on_op = NULL;
    fl->on_op_ctx = NULL;
    fl->power = NULL;
    fl->sectors = NULL; /* uniform sectors */
    fl->n_sectors = 0u;
    fl->hw_status = 0u;
}

/* Erased flash of `size` bytes at mem (fg_pq_flash_init), the linked-in base model in *base, the A/B boot (the
 * board key, slots of slot_sectors sectors) and fg_pers_init: FG_OK or the first status. */
static inline fg_status_t fg_pq_boot(fg_flash_t *fl, uint8_t *mem, uint32_t size, uint32_t sector,
                                     uint32_t slot_sectors, fg_segment_t *base, fg_ab_t *ab, fg_pers_t *p)
{
    fg_abi_t abi;
    fg_status_t st;
    fg_pq_flash_init(fl, mem, size, sector);
    base->nodes = fg_pq_base_nodes;
    base->roots = fg_pq_base_roots;
    base->n_nodes = fg_pq_base_n_nodes;
    base->n_trees = (uint16_t)fg_pq_base_n_trees;
    base->weight = (uint16_t)fg_pq_base_weight;
    base->layout = (uint8_t)FG_LAYOUT_PREORDER;
    base->n_features = (uint8_t)fg_pq_cfg.n_features;
    base->n_heap = 0u;
    base->leaves = NULL;
    base->heap_depth = 0u;
    fg_pq_abi(&abi, slot_sectors * sector / 4u);
    st = fg_ab_boot(ab, fl, slot_sectors, &abi, base, 1u);
    return (st == FG_OK) ? fg_pers_init(p, &fg_pq_cfg, ab, fg_pq_normative) : st;
}

/* The tick side of recorded tick k (x = its feature vector): fg_pers_sample_rig with the linked-in torque
 * channel when there is one (a rig), else fg_pers_sample. */
static inline void fg_pq_sample(fg_pers_t *p, const int16_t *x, uint32_t k)
{
    if (fg_pq_n_tau != 0u) {
        fg_pers_sample_rig(p, x, fg_pq_tau[k]);
    } else {
        fg_pers_sample(p, x);
    }
}

#endif /* FG_PQ_DATA_H */
