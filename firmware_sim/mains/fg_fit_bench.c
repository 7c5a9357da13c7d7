/* Measurement image of the integer update fitter (forestgen.study.fitcost): the emulator calls
 * fg_fit_bench_run() on the RAM buffer fg_bench_input, which holds
 *
 *   the job header of templates/runtime/fg_fit_job.h (nodes_cap ignored: the segment goes to
 *   fg_fit_bench_nodes), then int16 X[n * n_features] (row-major), int16 y[n]
 *
 * and returns fg_fit_segment()'s status; the segment is left in fg_fit_bench_nodes /
 * fg_fit_bench_roots and its size in fg_fit_bench_stats, where the host reads it back to compare
 * with forestgen.fit_segment_q. Build with -DFG_FIT_BENCH_INPUT_BYTES=<bytes>,
 * -DFG_FIT_BENCH_NODES=<words> (the segment buffer) and the FG_FIT_MAX_* macros of fg_fit.h. */
#include <stdint.h>

#include "fg_fit_job.h"

#ifndef FG_FIT_BENCH_INPUT_BYTES
#error "define FG_FIT_BENCH_INPUT_BYTES (size of the input buffer in bytes)"
#endif
#ifndef FG_FIT_BENCH_NODES
#error "define FG_FIT_BENCH_NODES (node words of the segment buffer)"
#endif
#ifndef FG_FIT_BENCH_TREES
#define FG_FIT_BENCH_TREES 256u
#endif

union fg_fit_bench_buffer {
    int16_t h[FG_FIT_BENCH_INPUT_BYTES / 2];
    uint32_t w[FG_FIT_BENCH_INPUT_BYTES / 4];
};

FG_FIT_WORK union fg_fit_bench_buffer fg_bench_input; /* -DFG_FIT_IN_RAM: in the CCM with the work buffers */
uint32_t fg_fit_bench_nodes[FG_FIT_BENCH_NODES];
uint32_t fg_fit_bench_roots[FG_FIT_BENCH_TREES];
fg_fit_stats_t fg_fit_bench_stats;

__attribute__((noinline, used)) int32_t fg_fit_bench_run(const int16_t *in)
{
    const uint32_t *p = (const uint32_t *)(const void *)in;
    const int16_t *X = in + 2u * FG_FIT_JOB_WORDS;
    fg_fit_config_t cfg;
    if (!fg_fit_job_fits(p, FG_FIT_BENCH_TREES) ||
        2u * FG_FIT_JOB_WORDS + p[0] * (p[1] + 1u) > FG_FIT_BENCH_INPUT_BYTES / 2u) {
        return -1;
    }
    fg_fit_job_config(p, &cfg);
    return (int32_t)fg_fit_segment(X, X + p[0] * p[1], (uint16_t)p[0], &cfg, p[6], fg_fit_bench_nodes,
                                   FG_FIT_BENCH_NODES, fg_fit_bench_roots, &fg_fit_bench_stats);
}

volatile int32_t fg_bench_output;

int main(void)
{
    for (;;) {
        fg_bench_output = fg_fit_bench_run(fg_bench_input.h);
    }
}
