/* Measurement image: main() keeps the model's predict function (and its tables) alive; the
 * emulator calls FG_MODEL_PREDICT directly on fg_bench_input. Build with
 *   -DFG_MODEL_HEADER='"name.h"' -DFG_MODEL_PREDICT=name_predict -DFG_MODEL_N_FEATURES=name_N_FEATURES */
#include <stdint.h>
#include FG_MODEL_HEADER

int16_t fg_bench_input[FG_MODEL_N_FEATURES];
volatile int32_t fg_bench_output;

int main(void)
{
    for (;;) {
        fg_bench_output = FG_MODEL_PREDICT(fg_bench_input);
    }
}
