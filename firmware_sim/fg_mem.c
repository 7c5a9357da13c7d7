/* fg_mem.c - memset/memcpy for emulator images that link no C library (-nostdlib): gcc turns
 * Monocypher's zeroing / copy loops into these calls. Volatile stores keep gcc from compiling the
 * loops back into memset/memcpy calls. Not for a device firmware (its C library has faster ones). */
#include <stddef.h>
#include <stdint.h>

void *memset(void *dst, int c, size_t n);
void *memcpy(void *dst, const void *src, size_t n);

void *memset(void *dst, int c, size_t n)
{
    volatile uint8_t *d = (volatile uint8_t *)dst;
    size_t i;
    for (i = 0u; i < n; ++i) {
        d[i] = (uint8_t)c;
    }
    return dst;
}

void *memcpy(void *dst, const void *src, size_t n)
{
    volatile uint8_t *d = (volatile uint8_t *)dst;
    const uint8_t *s = (const uint8_t *)src;
    size_t i;
    for (i = 0u; i < n; ++i) {
        d[i] = s[i];
    }
    return dst;
}

/* clang (--target=thumbv7em) calls the ARM run-time ABI's aligned variants instead (note the
 * argument order of memclr: no fill value). */
void __aeabi_memclr4(void *dst, size_t n);
void __aeabi_memcpy4(void *dst, const void *src, size_t n);

void __aeabi_memclr4(void *dst, size_t n)
{
    (void)memset(dst, 0, n);
}

void __aeabi_memcpy4(void *dst, const void *src, size_t n)
{
    (void)memcpy(dst, src, n);
}
