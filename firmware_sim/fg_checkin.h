/*
 * fg_checkin.h - the background loop's check-in with the tick, the watchdog's view of a background task
 * (fg_firmware_main.c built with -DFG_FIRMWARE_PERSONALISE or -DFG_FIRMWARE_CLINIC_UPDATE).
 *
 *   fg_checkin_beat()    background side (thread mode): once per pass of the background loop
 *   fg_checkin_alive()   tick side (SysTick ISR): once per step; the tick feeds the watchdog only while it is 1
 *
 * The tick keeps running the control loop in its interrupt whatever the background does, so a watchdog fed
 * from the tick alone never sees a hung background task (a fit, an install, the tables' CRC): with the
 * check-in, a background loop that stops passing stops the feeds and the watchdog resets the part.
 */
#ifndef FG_CHECKIN_H
#define FG_CHECKIN_H

#include <stdint.h>

#ifndef FG_FIRMWARE_CHECKIN_TICKS
/* The ticks the background loop may go without checking in: longer than its longest step. On an STM32F4 at
 * the datasheet's maximum flash times that is the personalising install of the study's update (~4.5 s,
 * docs/personalise.md) and, on the clinic's path, one fg_update_poll (at most one 128 KiB sector erase,
 * 2 s at x32, the ring's 1 KiB programmed, or the validation from flash and a 16 KiB record sector's erase,
 * 0.5 s): 8 s at 1 kHz leaves a margin of ~1.8x over the longest, and a hung loop is still caught. */
#define FG_FIRMWARE_CHECKIN_TICKS 8000u
#endif

#ifdef __cplusplus
extern "C" {
#endif

/* Background side: the loop made one more pass. */
void fg_checkin_beat(void);

/* Tick side: 1 while the background loop checked in within FG_FIRMWARE_CHECKIN_TICKS ticks, 0 once it has not
 * (it stays 0 until the next check-in). */
uint32_t fg_checkin_alive(void);

#ifdef __cplusplus
}
#endif

#endif /* FG_CHECKIN_H */
