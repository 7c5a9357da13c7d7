/*
 * fg_firmware_clinic.h - the clinic's update path inside the control firmware (fg_firmware_main.c built with
 * -DFG_FIRMWARE_CLINIC_UPDATE; fg_update.h). The board gives its update region and map
 * (fg_board_update_flash: mps2_an386 a RAM region, STM32F4 the flash driver over its part's sectors); the
 * trust is the export's (NAME_trust.h: the clinic's Ed25519 key and the base identity; fg_features.h names it)
 * and the unit's provisioning record (docs/trust.md: the device id every blob must name), read where the board
 * keeps it: -DFG_PROVISION_AREA=address (the STM32F4 boards: OTP block 0, 0x1FFF7800), else the board data's
 * fg_fwc_provision[] (the emulated board: its own section .fg_provision). Without a valid record the tick runs
 * the base and every update is refused (FG_ERR_DEVICE).
 *
 *   fg_firmware_clinic_init()   after fg_control_init, before the tick starts: the tick runs the base at once
 *   fg_firmware_clinic_idle()   the background loop (thread mode, preempted by the tick): fg_update_poll, then
 *                               FG_FIRMWARE_CLINIC_IMAGE_SLICE bytes (256) of the running update image's CRC-32
 *                               against its commit record's image_crc (fg_ab_active_image, pass after pass; a new
 *                               active image - the A/B boot's, an install's - restarts it): a mismatch takes the
 *                               fault path (fg_fault_stop(FG_FAULT_SW_IMAGE): motor off, record, reset; the next
 *                               boot's validation refuses the image and falls back)
 *   fg_firmware_clinic_output() the tick's last stage: the standstill hold (fg_hold.h) for an erase of a bank
 *                               the tick reads (the flash descriptor's tick_hold is the hold's ack)
 * The events are logged as (control steps << 8 | event), the first FG_FIRMWARE_CLINIC_MAX_EVENTS.
 */
#ifndef FG_FIRMWARE_CLINIC_H
#define FG_FIRMWARE_CLINIC_H

#include <stdint.h>

#include "fg_integrity.h"
#include "fg_update.h"

#ifdef __cplusplus
extern "C" {
#endif

#define FG_FIRMWARE_CLINIC_MAX_EVENTS 32u

/* The board's update region and where the A/B records and slots are in it: FG_OK or FG_ERR_BUDGET. */
fg_status_t fg_board_update_flash(fg_flash_t *flash, fg_ab_map_t *map);

fg_status_t fg_firmware_clinic_init(void);
uint32_t fg_firmware_clinic_idle(void);
uint32_t fg_firmware_clinic_events(const uint32_t **log);
/* The background check of the running update image (its passes: fg_integrity_image_t). */
const fg_integrity_image_t *fg_firmware_clinic_image_check(void);

/* The longest fg_firmware_clinic_idle call so far, in control steps (ticks that ran during it). */
uint32_t fg_firmware_clinic_longest(void);

/* The tick's last stage before the motor (SysTick ISR): the standstill hold (fg_hold.h) on this step's raw
 * sample and the envelope's command in N*m: the command to write. */
int32_t fg_firmware_clinic_output(const int16_t *raw, int32_t torque_nm);
const fg_hold_t *fg_firmware_clinic_hold(void);

/* The tick's report (defined in fg_firmware_main.c): ticks that ended after the next one was due, the
 * longest tick (SysTick counts from its firing to its end), ticks that did not feed the watchdog (the
 * background loop had not checked in, fg_checkin.h). */
extern volatile uint32_t fg_firmware_late;
extern volatile uint32_t fg_firmware_tick_max;
extern volatile uint32_t fg_firmware_unfed;

#ifdef __cplusplus
}
#endif

#endif /* FG_FIRMWARE_CLINIC_H */
