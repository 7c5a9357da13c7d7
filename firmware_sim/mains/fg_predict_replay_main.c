/* fg_predict_replay_main.c - emulator image that only runs the model: FG_MODEL_PREDICT over the
 * fg_replay_n rows of fg_replay_rows (linked in, written by forestgen.firmware.qemu), outputs to the
 * host file "fg_predict.bin" by semihosting, exit code 0. Build with
 *   -DFG_MODEL_HEADER='"name.h"' -DFG_MODEL_PREDICT=name_predict -DFG_MODEL_N_FEATURES=name_N_FEATURES */
#include <stdint.h>

#include "fg_semihost.h"
#include FG_MODEL_HEADER

extern const uint32_t fg_replay_n;
extern const int16_t fg_replay_rows[];
extern int32_t fg_replay_out[];

int main(void)
{
    static const char path[] = "fg_predict.bin";
    uint32_t i;
    for (i = 0u; i < fg_replay_n; ++i) {
        fg_replay_out[i] = FG_MODEL_PREDICT(&fg_replay_rows[i * FG_MODEL_N_FEATURES]);
    }
    fg_semihost_exit(fg_semihost_write_file(path, (uint32_t)(sizeof(path) - 1u), fg_replay_out, fg_replay_n * 4u));
}
