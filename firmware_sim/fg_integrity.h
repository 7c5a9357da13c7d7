/*
 * fg_integrity.h - the device checks its model constants (IEC 60730 class B: invariable memory).
 *
 * The base model's tables (FG_MODEL_SEGMENTS of fg_features.h: nodes, roots, leaves of every segment,
 * in flash or, exported with --place ram, in RAM) must have the CRC-32 the export computed
 * (FG_MODEL_TABLES_CRC32 = NAME_TABLES_CRC32). main checks them whole at start-up (a mismatch: no
 * torque, fg_fault_halt) and then FG_INTEGRITY_SLICE bytes per control step after the motor command is
 * written (a mismatch: the fault path, fg_fault_stop: motor off, reset; a RAM copy is restored by the
 * reset's start-up copy, a flash error stops at the next start-up check). A table-walk model of
 * ~25 KB is checked about every 100 steps (100 ms at 1 kHz) at 256 B a step.
 * A model exported with the unrolled or hybrid walk keeps its constants in instructions
 * (FG_MODEL_CONSTANTS_IN_CODE): nothing to check here - the board's code-flash test covers it.
 */
#ifndef FG_INTEGRITY_H
#define FG_INTEGRITY_H

#include <stdint.h>

#include "fg_features.h"

#ifdef __cplusplus
extern "C" {
#endif

#ifndef FG_INTEGRITY_SLICE
#define FG_INTEGRITY_SLICE 256u /* bytes per control step */
#endif

#define FG_INTEGRITY_RUNNING 0u
#define FG_INTEGRITY_PASS_OK 1u
#define FG_INTEGRITY_MISMATCH 2u

/* The whole check now: FG_OK, or FG_ERR_CRC with the CRC computed in *crc. */
fg_status_t fg_integrity_check(uint32_t *crc);

/* FG_INTEGRITY_SLICE bytes more: FG_INTEGRITY_RUNNING, _PASS_OK, or _MISMATCH (the CRC in *crc). */
uint32_t fg_integrity_step(uint32_t *crc);

#ifdef __cplusplus
}
#endif

#endif /* FG_INTEGRITY_H */
