/*
 * fg_fit_job.h - the job header of the fitter's test and measurement drivers (fg_fit_main.c on the
 * host, firmware_sim/mains/fg_fit_bench.c in the emulator): FG_FIT_JOB_WORDS little-endian uint32 words
 *
 *   n, n_features, n_trees, max_depth, min_samples_split, min_samples_leaf, seed, threshold_rule,
 *   nodes_cap (0 in the bench: its static segment buffer), max_features
 *
 * followed by int16 X[n * n_features] (row-major) and int16 y[n].
 */
#ifndef FG_FIT_JOB_H
#define FG_FIT_JOB_H

#include <stdint.h>

#include "fg_fit.h"

#define FG_FIT_JOB_WORDS 10u

/* 1 if the header's sizes fit the build (rows, features, at most max_trees trees), else 0. */
static inline int fg_fit_job_fits(const uint32_t *p, uint32_t max_trees)
{
    return p[0] <= FG_FIT_MAX_ROWS && p[1] <= FG_FIT_MAX_FEATURES && p[2] <= max_trees;
}

/* The fitter configuration of a job header (every field set: no memset, no libc needed). */
static inline void fg_fit_job_config(const uint32_t *p, fg_fit_config_t *cfg)
{
    cfg->n_trees = (uint16_t)p[2];
    cfg->max_depth = (uint16_t)p[3];
    cfg->n_features = (uint16_t)p[1];
    cfg->min_samples_split = (uint16_t)p[4];
    cfg->min_samples_leaf = (uint16_t)p[5];
    cfg->threshold_rule = (uint16_t)p[7];
    cfg->max_features = (uint16_t)p[9];
    cfg->first_tree = 0u;
    cfg->keep_sort = 0u;
}

#endif /* FG_FIT_JOB_H */
