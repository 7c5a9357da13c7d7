/* Measurement image: main() keeps the model's predict function (and its tables) alive; the
 * emulator calls FG_MODEL_PREDICT directly on fg_bench_input. Build with
 *   -DFG_MODEL_HEADER='"name.h"' -DFG_MODEL_PREDICT=name_predict -DFG_MODEL_N_FEATURES=name_N_FEATURES
 * LTO-safe: even when the compiler sees the whole program (-flto), it cannot fold the model away or
 * drop the out-of-line NAME_predict: main calls it through a volatile function pointer, on an
 * input it re-reads through a volatile view (the emulator or a debugger writes it at any time). */
#include <stdint.h>
#include FG_MODEL_HEADER

typedef int32_t (*fg_bench_predict_t)(const int16_t *features);

int16_t fg_bench_input[FG_MODEL_N_FEATURES];
volatile int32_t fg_bench_output;
fg_bench_predict_t const volatile fg_bench_predict = FG_MODEL_PREDICT;

int main(void)
{
    const volatile int16_t *in = fg_bench_input;
    uint32_t j;
    for (;;) {
        for (j = 0u; j < FG_MODEL_N_FEATURES; ++j) {
            fg_bench_input[j] = in[j];
        }
        fg_bench_output = fg_bench_predict(fg_bench_input);
    }
}
