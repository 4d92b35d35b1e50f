/* Float32 helpers that do the same operations, in the same order, as jaxauv/_util.py.
 *
 * Constants are hex literals: the float32 values JAX uses, with no decimal round trip.
 * Nothing here calls libm except sqrtf (correctly rounded on both x86 and newlib). */
#ifndef FW_MATH_H
#define FW_MATH_H

#include <stdint.h>
#include <string.h>

#define FW_PI_F 0x1.921fb6p+1f
#define FW_TWO_PI_F 0x1.921fb6p+2f /* 2 * float32(pi), exact */

static inline uint32_t fw_bits(float x) { uint32_t u; memcpy(&u, &x, sizeof u); return u; }

/* isfinite by the exponent bits, whatever the compiler's float options */
static inline int fw_isfinite(float x) { return (fw_bits(x) & 0x7f800000u) != 0x7f800000u; }

static inline float fw_absf(float x) { return __builtin_fabsf(x); }

/* jnp.round: round half to even.  For |x| < 2^23, |x| + 2^23 has an ulp of exactly 1. */
static inline float fw_roundevenf(float x)
{
    float a = fw_absf(x);
    if (!(a < 8388608.0f)) return x; /* already an integer, inf or nan */
    float r = (a + 8388608.0f) - 8388608.0f;
    return __builtin_copysignf(r, x);
}

/* XLA's max/min propagate NaN; jnp.clip is min(max(x, lo), hi) */
static inline float fw_maxf(float a, float b) { return (a != a || b != b) ? (a + b) : (a > b ? a : b); }
static inline float fw_minf(float a, float b) { return (a != a || b != b) ? (a + b) : (a < b ? a : b); }
static inline float fw_clipf(float x, float lo, float hi) { return fw_minf(fw_maxf(x, lo), hi); }

static inline float fw_signf(float x) { return x > 0.0f ? 1.0f : (x < 0.0f ? -1.0f : x); }

/* wrap_angle: a - 2 pi round(a / 2 pi) with the three-part Cody-Waite split of 4 * pi/2 */
static inline float fw_wrap_angle(float a)
{
    float k = fw_roundevenf(a * 0x1.45f306p-3f);
    float r = ((a - k * 0x1.92p+2f) - k * 0x1.fb4p-10f) - k * 0x1.4442d2p-22f;
    return r > FW_PI_F ? r - FW_TWO_PI_F : (r < -FW_PI_F ? r + FW_TWO_PI_F : r);
}

/* sincos: one range reduction by pi/2 and the Taylor polynomials to r^15 / r^16 (Horner) */
static inline void fw_sincos(float x, float *sin_out, float *cos_out)
{
    float k = fw_roundevenf(x * 0x1.45f306p-1f);
    float r = ((x - k * 0x1.92p+0f) - k * 0x1.fb4p-12f) - k * 0x1.4442d2p-24f;
    float r2 = r * r;
    float s = -0x1.ae7f3ep-41f;
    s = s * r2 + 0x1.612462p-33f;
    s = s * r2 + -0x1.ae6456p-26f;
    s = s * r2 + 0x1.71de3ap-19f;
    s = s * r2 + -0x1.a01a02p-13f;
    s = s * r2 + 0x1.111112p-7f;
    s = s * r2 + -0x1.555556p-3f;
    s = s * r2 + 1.0f;
    s = r * s;
    float c = 0x1.ae7f3ep-45f;
    c = c * r2 + -0x1.93974ap-37f;
    c = c * r2 + 0x1.1eed8ep-29f;
    c = c * r2 + -0x1.27e4fcp-22f;
    c = c * r2 + 0x1.a01a02p-16f;
    c = c * r2 + -0x1.6c16c2p-10f;
    c = c * r2 + 0x1.555556p-5f;
    c = c * r2 + -0.5f;
    c = c * r2 + 1.0f;
    int q = fw_isfinite(k) ? ((int)k & 3) : 0; /* mod(k, 4) for whole k of either sign */
    switch (q) {
    case 0: *sin_out = s; *cos_out = c; break;
    case 1: *sin_out = c; *cos_out = -s; break;
    case 2: *sin_out = -s; *cos_out = -c; break;
    default: *sin_out = -c; *cos_out = s; break;
    }
}

/* safe_sqrt: 0 at x <= 0 */
float fw_sqrtf(float x);
static inline float fw_safe_sqrt(float x) { return x > 0.0f ? fw_sqrtf(x) : 0.0f; }

#endif
