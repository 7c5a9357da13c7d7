/* fg_checkin.c - the background loop's check-in with the tick (see fg_checkin.h). */
#include <stdint.h>

#include "fg_checkin.h"

static volatile uint32_t fg_ci_beat; /* the background loop's heartbeat (written by it only) */
static uint32_t fg_ci_seen, fg_ci_quiet; /* tick side: the last heartbeat seen, ticks since it changed */

void fg_checkin_beat(void)
{
    fg_ci_beat = fg_ci_beat + 1u;
}

uint32_t fg_checkin_alive(void)
{
    const uint32_t beat = fg_ci_beat;
    if (beat != fg_ci_seen) {
        fg_ci_seen = beat;
        fg_ci_quiet = 0u;
    } else if (fg_ci_quiet < FG_FIRMWARE_CHECKIN_TICKS) {
        fg_ci_quiet += 1u;
    } else {
        /* no check-in for FG_FIRMWARE_CHECKIN_TICKS ticks: stays quiet */
    }
    return (fg_ci_quiet < FG_FIRMWARE_CHECKIN_TICKS) ? 1u : 0u;
}
