/* Host driver of fg_fit.h for the sanitizer tests (forestgen.codegen.fit_harness): reads one job from
 * stdin and writes the fitted segment to stdout, all little-endian:
 *
 *   in : the job header of fg_fit_job.h (nodes_cap: the node buffer's words); int16 X[n * n_features];
 *        int16 y[n]
 *   out: int32 status; uint32 n_nodes; uint32 nodes[n_nodes]; uint32 roots[n_trees]
 *
 * Built with -std=c99 -Wall -Wextra -Wconversion -Wsign-conversion -Wshadow -Werror and
 * -fsanitize=address,undefined; the node buffer is exactly nodes_cap words, so ASan catches
 * any write past the capacity the fitter was given. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#include "fg_fit_job.h"

static int read_all(void *dst, size_t size, size_t count)
{
    return fread(dst, size, count, stdin) == count ? 0 : 1;
}

int main(void)
{
    uint32_t p[FG_FIT_JOB_WORDS];
    int16_t *X, *y;
    uint32_t *nodes, *roots;
    fg_fit_config_t cfg = {0};
    fg_fit_stats_t stats = {0};
    fg_status_t st;
    int32_t code;
    if (read_all(p, sizeof p[0], FG_FIT_JOB_WORDS) || !fg_fit_job_fits(p, 0xFFFFu)) {
        return 2;
    }
    X = (int16_t *)malloc(sizeof(int16_t) * (p[0] * p[1] + 1u));
    y = (int16_t *)malloc(sizeof(int16_t) * (p[0] + 1u));
    nodes = (uint32_t *)malloc(sizeof(uint32_t) * (p[8] > 0u ? p[8] : 1u));
    roots = (uint32_t *)malloc(sizeof(uint32_t) * (p[2] + 1u));
    if (X == NULL || y == NULL || nodes == NULL || roots == NULL || read_all(X, sizeof X[0], p[0] * p[1]) ||
        read_all(y, sizeof y[0], p[0])) {
        return 2;
    }
    fg_fit_job_config(p, &cfg);
    st = fg_fit_segment(X, y, (uint16_t)p[0], &cfg, p[6], nodes, p[8], roots, &stats);
    code = (int32_t)st;
    fwrite(&code, sizeof code, 1, stdout);
    if (st != FG_OK) {
        stats.n_nodes = 0;
    }
    fwrite(&stats.n_nodes, sizeof stats.n_nodes, 1, stdout);
    fwrite(nodes, sizeof nodes[0], stats.n_nodes, stdout);
    if (st == FG_OK) {
        fwrite(roots, sizeof roots[0], p[2], stdout);
    }
    free(X);
    free(y);
    free(nodes);
    free(roots);
    return 0;
}
