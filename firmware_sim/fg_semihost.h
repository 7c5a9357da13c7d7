/* fg_semihost.h - what the emulator test images need of qemu mps2-an386 (C99): two Arm semihosting calls -
 * write a buffer to a host file, exit with a code (qemu -semihosting-config enable=on,target=native) - and the
 * board's CMSDK timer as a clock of qemu's virtual time.
 * Never link into a device firmware: without a debugger attached, BKPT 0xAB faults. */
#ifndef FG_SEMIHOST_H
#define FG_SEMIHOST_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Create/overwrite the host file path and write len bytes; 0 on success. */
uint32_t fg_semihost_write_file(const char *path, uint32_t path_len, const void *buf, uint32_t len);

/* CMSDK APB TIMER1 of mps2: a 32-bit down counter at 25 MHz in qemu's virtual time (instruction-counted under
 * -icount, deterministic; semihosting's SYS_ELAPSED reads the host's clock instead). */
#define FG_EMU_T1_CTRL (*(volatile uint32_t *)0x40001000u)
#define FG_EMU_T1_VALUE (*(volatile uint32_t *)0x40001004u)
#define FG_EMU_T1_RELOAD (*(volatile uint32_t *)0x40001008u)
#define FG_EMU_T1_NS 40u /* ns per count */

/* SYS_EXIT_EXTENDED: the emulator exits with code. */
void fg_semihost_exit(uint32_t code) __attribute__((noreturn));

#ifdef __cplusplus
}
#endif

#endif /* FG_SEMIHOST_H */
