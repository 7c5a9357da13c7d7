/*
 * fg_sha512.h - SHA-512 (FIPS 180-4), the hash of Ed25519 (RFC 8032). C99, no malloc, streaming.
 *
 * The one primitive of the update-blob signature check that forestgen writes itself: the curve
 * arithmetic is Monocypher's (fg_segment.h). Tested against hashlib on every length 0..300 and
 * random ones, and through RFC 8032 test vectors (tests/update/test_signing.py). Byte-wise big-endian
 * loads: no alignment or aliasing assumption on the input.
 */
#ifndef FG_SHA512_H
#define FG_SHA512_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
    uint64_t state[8];
    uint64_t total; /* message length in bytes (< 2^61 bytes: the 128-bit bit count's high word is 0) */
    uint8_t buf[128];
    uint32_t used;
} fg_sha512_t;

static inline uint64_t fg__ror64(uint64_t x, uint32_t n)
{
    const uint32_t left = 64u - n; /* n in 1..63 */
    return (x >> n) | (x << left);
}

static inline uint64_t fg__be64_read(const uint8_t *p)
{
    uint64_t v = 0u;
    uint32_t i;
    for (i = 0u; i < 8u; ++i) {
        v = (v << 8) | (uint64_t)p[i];
    }
    return v;
}

static inline void fg__sha512_block(uint64_t st[8], const uint8_t *blk)
{
    static const uint64_t k[80] = {
        0x428a2f98d728ae22u, 0x7137449123ef65cdu, 0xb5c0fbcfec4d3b2fu, 0xe9b5dba58189dbbcu, 0x3956c25bf348b538u,
        0x59f111f1b605d019u, 0x923f82a4af194f9bu, 0xab1c5ed5da6d8118u, 0xd807aa98a3030242u, 0x12835b0145706fbeu,
        0x243185be4ee4b28cu, 0x550c7dc3d5ffb4e2u, 0x72be5d74f27b896fu, 0x80deb1fe3b1696b1u, 0x9bdc06a725c71235u,
        0xc19bf174cf692694u, 0xe49b69c19ef14ad2u, 0xefbe4786384f25e3u, 0x0fc19dc68b8cd5b5u, 0x240ca1cc77ac9c65u,
        0x2de92c6f592b0275u, 0x4a7484aa6ea6e483u, 0x5cb0a9dcbd41fbd4u, 0x76f988da831153b5u, 0x983e5152ee66dfabu,
        0xa831c66d2db43210u, 0xb00327c898fb213fu, 0xbf597fc7beef0ee4u, 0xc6e00bf33da88fc2u, 0xd5a79147930aa725u,
        0x06ca6351e003826fu, 0x142929670a0e6e70u, 0x27b70a8546d22ffcu, 0x2e1b21385c26c926u, 0x4d2c6dfc5ac42aedu,
        0x53380d139d95b3dfu, 0x650a73548baf63deu, 0x766a0abb3c77b2a8u, 0x81c2c92e47edaee6u, 0x92722c851482353bu,
        0xa2bfe8a14cf10364u, 0xa81a664bbc423001u, 0xc24b8b70d0f89791u, 0xc76c51a30654be30u, 0xd192e819d6ef5218u,
        0xd69906245565a910u, 0xf40e35855771202au, 0x106aa07032bbd1b8u, 0x19a4c116b8d2d0c8u, 0x1e376c085141ab53u,
        0x2748774cdf8eeb99u, 0x34b0bcb5e19b48a8u, 0x391c0cb3c5c95a63u, 0x4ed8aa4ae3418acbu, 0x5b9cca4f7763e373u,
        0x682e6ff3d6b2b8a3u, 0x748f82ee5defb2fcu, 0x78a5636f43172f60u, 0x84c87814a1f0ab72u, 0x8cc702081a6439ecu,
        0x90befffa23631e28u, 0xa4506cebde82bde9u, 0xbef9a3f7b2c67915u, 0xc67178f2e372532bu, 0xca273eceea26619cu,
        0xd186b8c721c0c207u, 0xeada7dd6cde0eb1eu, 0xf57d4f7fee6ed178u, 0x06f067aa72176fbau, 0x0a637dc5a2c898a6u,
        0x113f9804bef90daeu, 0x1b710b35131c471bu, 0x28db77f523047d84u, 0x32caab7b40c72493u, 0x3c9ebe0a15c9bebcu,
        0x431d67c49c100d4cu, 0x4cc5d4becb3e42b6u, 0x597f299cfc657e2au, 0x5fcb6fab3ad6faecu, 0x6c44198c4a475817u};
    uint64_t w[16], v[8], t1, t2, s0, s1;
    uint32_t i;
    for (i = 0u; i < 16u; ++i) {
        w[i] = fg__be64_read(blk + 8u * i);
    }
    for (i = 0u; i < 8u; ++i) {
        v[i] = st[i];
    }
    for (i = 0u; i < 80u; ++i) {
        if (i >= 16u) { /* message schedule in a 16-word ring (128 bytes of stack instead of 640) */
            const uint64_t a = w[(i + 1u) & 15u];
            const uint64_t b = w[(i + 14u) & 15u];
            s0 = fg__ror64(a, 1u) ^ fg__ror64(a, 8u) ^ (a >> 7);
            s1 = fg__ror64(b, 19u) ^ fg__ror64(b, 61u) ^ (b >> 6);
            w[i & 15u] += s0 + w[(i + 9u) & 15u] + s1;
        }
        t1 = v[7] + (fg__ror64(v[4], 14u) ^ fg__ror64(v[4], 18u) ^ fg__ror64(v[4], 41u)) +
             ((v[4] & v[5]) ^ (~v[4] & v[6])) + k[i] + w[i & 15u];
        t2 = (fg__ror64(v[0], 28u) ^ fg__ror64(v[0], 34u) ^ fg__ror64(v[0], 39u)) +
             ((v[0] & v[1]) ^ (v[0] & v[2]) ^ (v[1] & v[2]));
        v[7] = v[6];
        v[6] = v[5];
        v[5] = v[4];
        v[4] = v[3] + t1;
        v[3] = v[2];
        v[2] = v[1];
        v[1] = v[0];
        v[0] = t1 + t2;
    }
    for (i = 0u; i < 8u; ++i) {
        st[i] += v[i];
    }
}

static inline void fg_sha512_init(fg_sha512_t *c)
{
    static const uint64_t iv[8] = {0x6a09e667f3bcc908u, 0xbb67ae8584caa73bu, 0x3c6ef372fe94f82bu,
                                   0xa54ff53a5f1d36f1u, 0x510e527fade682d1u, 0x9b05688c2b3e6c1fu,
                                   0x1f83d9abfb41bd6bu, 0x5be0cd19137e2179u};
    uint32_t i;
    for (i = 0u; i < 8u; ++i) {
        c->state[i] = iv[i];
    }
    c->total = 0u;
    c->used = 0u;
}

static inline void fg_sha512_update(fg_sha512_t *c, const uint8_t *p, uint32_t n)
{
    uint32_t i = 0u;
    c->total += n;
    while (i < n) {
        if (c->used == 0u && n - i >= 128u) { /* whole blocks straight from the input */
            fg__sha512_block(c->state, p + i);
            i += 128u;
            continue;
        }
        c->buf[c->used++] = p[i++];
        if (c->used == 128u) {
            fg__sha512_block(c->state, c->buf);
            c->used = 0u;
        }
    }
}

static inline void fg_sha512_final(fg_sha512_t *c, uint8_t digest[64])
{
    const uint64_t bits = c->total << 3;
    uint32_t i;
    c->buf[c->used++] = 0x80u;
    if (c->used > 112u) {
        while (c->used < 128u) {
            c->buf[c->used++] = 0u;
        }
        fg__sha512_block(c->state, c->buf);
        c->used = 0u;
    }
    while (c->used < 120u) {
        c->buf[c->used++] = 0u; /* bytes 112..119: high 64 bits of the 128-bit length, 0 */
    }
    for (i = 0u; i < 8u; ++i) {
        const uint32_t shift = 56u - (8u * i);
        c->buf[120u + i] = (uint8_t)(bits >> shift);
    }
    fg__sha512_block(c->state, c->buf);
    for (i = 0u; i < 64u; ++i) {
        digest[i] = (uint8_t)(c->state[i / 8u] >> (56u - 8u * (i % 8u)));
    }
}

#ifdef __cplusplus
}
#endif

#endif /* FG_SHA512_H */
