/* fg_semihost.c - see fg_semihost.h. */
#include "fg_semihost.h"

#define FG_SYS_OPEN 0x01u
#define FG_SYS_CLOSE 0x02u
#define FG_SYS_WRITE 0x05u
#define FG_SYS_EXIT_EXTENDED 0x20u
#define FG_ADP_STOPPED_APPLICATION_EXIT 0x20026u
#define FG_OPEN_MODE_WB 5u

static uint32_t fg_semihost(uint32_t op, const void *arg)
{
    register uint32_t r0 __asm("r0") = op;
    register const void *r1 __asm("r1") = arg;
    __asm volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

uint32_t fg_semihost_write_file(const char *path, uint32_t path_len, const void *buf, uint32_t len)
{
    const uint8_t *bytes = (const uint8_t *)buf;
    uint32_t args[3];
    uint32_t handle;
    uint32_t left;
    args[0] = (uint32_t)(uintptr_t)path;
    args[1] = FG_OPEN_MODE_WB;
    args[2] = path_len;
    handle = fg_semihost(FG_SYS_OPEN, args);
    if (handle == UINT32_MAX) {
        return 1u;
    }
    args[0] = handle;
    args[1] = (uint32_t)(uintptr_t)bytes;
    args[2] = len;
    left = fg_semihost(FG_SYS_WRITE, args); /* bytes NOT written */
    (void)fg_semihost(FG_SYS_CLOSE, &handle);
    return (left == 0u) ? 0u : 2u;
}

void fg_semihost_exit(uint32_t code)
{
    uint32_t args[2];
    args[0] = FG_ADP_STOPPED_APPLICATION_EXIT;
    args[1] = code;
    (void)fg_semihost(FG_SYS_EXIT_EXTENDED, args);
    for (;;) {
    }
}
