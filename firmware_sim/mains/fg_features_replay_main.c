/* fg_features_replay_main.c - host driver of a rendered fg_features.c for the sanitizer builds
 * (tests/device/test_device_features.py): raw int16 samples (FG_FEATURES_N_CHANNELS per tick, host
 * byte order) on stdin, the int16 feature vectors (FG_FEATURES_N_FEATURES per tick) on stdout, in
 * order; exit code 0 when every tick was read and written. */
#include <stdint.h>
#include <stdio.h>

#include "fg_features.h"

int main(void)
{
    static fg_features_t st;
    int16_t raw[FG_FEATURES_N_CHANNELS];
    int16_t out[FG_FEATURES_N_FEATURES];
    fg_features_init(&st);
    while (fread(raw, sizeof(raw[0]), FG_FEATURES_N_CHANNELS, stdin) == FG_FEATURES_N_CHANNELS) {
        fg_features_step(&st, raw, out);
        if (fwrite(out, sizeof(out[0]), FG_FEATURES_N_FEATURES, stdout) != FG_FEATURES_N_FEATURES) {
            return 1;
        }
    }
    return (feof(stdin) != 0) ? 0 : 2;
}
