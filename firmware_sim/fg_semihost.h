/* fg_semihost.h - the two Arm semihosting calls the emulator test images need (C99): write a
 * buffer to a host file and exit with a code (qemu -semihosting-config enable=on,target=native).
 * Never link into a device firmware: without a debugger attached, BKPT 0xAB faults. */
#ifndef FG_SEMIHOST_H
#define FG_SEMIHOST_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* Create/overwrite the host file path and write len bytes; 0 on success. */
uint32_t fg_semihost_write_file(const char *path, uint32_t path_len, const void *buf, uint32_t len);


/* SYS_EXIT_EXTENDED: the emulator exits with code. */
void fg_semihost_exit(uint32_t code) __attribute__((noreturn));

#ifdef __cplusplus
}
#endif

#endif /* FG_SEMIHOST_H */
