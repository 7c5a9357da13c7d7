/* fg_control_model.c - an exported model as the control loop's update model (fg_control_model_t),
 * for host tests and emulator images that run a second model through fg_control_set_model(); its
 * do-no-harm reference is the image's base segment (FG_MODEL_PREDICT_SPLIT).
 * Build with -DFG_UPDATE_HEADER='"upd.h"' -DFG_UPDATE_PREDICT=upd_predict. */
#include "fg_control.h"
#include FG_UPDATE_HEADER

int32_t fg_control_update_predict(const void *ctx, const int16_t *x, int32_t *base);

int32_t fg_control_update_predict(const void *ctx, const int16_t *x, int32_t *base)
{
    (void)ctx;
    (void)FG_MODEL_PREDICT_SPLIT(x, base);
    return FG_UPDATE_PREDICT(x);
}
