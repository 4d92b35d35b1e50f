/* Float32 helpers that do the same operations, in the same order, as jaxauv/_util.py.
 *
 * Constants are hex literals: the float32 values JAX uses, with no decimal round trip.
 * Nothing here calls libm except sqrtf (correctly rounded on both x86 and newlib), and fw_sqrtf
 * only for zero, subnormal and non-finite arguments. */
#ifndef FW_MATH_H
#define FW_MATH_H

#include <stdint.h>
#include <string.h>

#define FW_PI_F 0x1.921fb6p+1f
#define FW_TWO_PI_F 0x1.921fb6p+2f /* 2 * float32(pi), exact */

/* the small helpers are always inlined: -Os would otherwise call them, at a call's cost each */
#define FW_INLINE static inline __attribute__((always_inline))

/* The control step's code in SRAM on the Due: the SAM3X fetches flash with wait states (the SAM core's
 * start-up sets 4 at 84 MHz), its SRAM has none.  The SAM core's linker script puts input sections
 * .ramfunc* in its .relocate output section (in SRAM, loaded from flash) and its reset handler copies
 * that section before main.  FW_RAMFUNC_SECTION does the same for the QEMU board image (make
 * M3_RAMFUNC=1), so the golden vectors and the bench can run the relocated code. */
#if defined(ARDUINO_ARCH_SAM) || defined(FW_RAMFUNC_SECTION)
#define FW_RAMFUNC __attribute__((section(".ramfunc")))
#else
#define FW_RAMFUNC
#endif

/* type punning through a union (defined behaviour in C11) */
FW_INLINE uint32_t fw_bits(float x) { union { float f; uint32_t u; } v = {x}; return v.u; }

/* isfinite by the exponent bits, whatever the compiler's float options */
FW_INLINE int fw_isfinite(float x) { return (fw_bits(x) & 0x7f800000u) != 0x7f800000u; }

FW_INLINE float fw_from_bits(uint32_t u) { union { uint32_t u; float f; } v = {u}; return v.f; }

FW_INLINE float fw_absf(float x) { return fw_from_bits(fw_bits(x) & 0x7fffffffu); }

/* IEEE comparisons on the bit patterns: exactly the float comparisons (NaN compares false,
 * -0 == +0), without the soft-float library calls a Cortex-M3 would make for each one */
FW_INLINE int fw_isnan(float x) { return (fw_bits(x) & 0x7fffffffu) > 0x7f800000u; }
FW_INLINE int32_t fw_key(float x)
{
    uint32_t u = fw_bits(x);
    return (u & 0x80000000u) ? -(int32_t)(u & 0x7fffffffu) : (int32_t)u;
}
FW_INLINE int fw_lt(float a, float b) { return !fw_isnan(a) && !fw_isnan(b) && fw_key(a) < fw_key(b); }
FW_INLINE int fw_le(float a, float b) { return !fw_isnan(a) && !fw_isnan(b) && fw_key(a) <= fw_key(b); }
FW_INLINE int fw_gt(float a, float b) { return fw_lt(b, a); }
FW_INLINE int fw_ge(float a, float b) { return fw_le(b, a); }
FW_INLINE int fw_eq(float a, float b) { return !fw_isnan(a) && !fw_isnan(b) && fw_key(a) == fw_key(b); }

/* jnp.round: round half to even, on the bits (the sign of a zero result kept, as XLA keeps it) */
FW_RAMFUNC static inline float fw_roundevenf(float x)
{
    uint32_t u = fw_bits(x), a = u & 0x7fffffffu, sign = u & 0x80000000u;
    if (a >= 0x4b000000u) return x;                          /* |x| >= 2^23: whole already; inf, nan */
    if (a <= 0x3f000000u) return fw_from_bits(sign);         /* |x| <= 0.5: 0 (0.5 rounds to even 0) */
    if (a < 0x3f800000u) return fw_from_bits(sign | 0x3f800000u); /* 0.5 < |x| < 1: 1 */
    uint32_t fb = 150u - (a >> 23);                          /* fraction bits: 1 .. 23 */
    uint32_t mask = (1u << fb) - 1u, half = 1u << (fb - 1u), frac = a & mask, whole = a & ~mask;
    if (frac > half || (frac == half && (whole & (1u << fb)))) whole += 1u << fb; /* carries into the exponent */
    return fw_from_bits(sign | whole);
}

/* XLA's max/min propagate NaN; jnp.clip is min(max(x, lo), hi) */
FW_INLINE float fw_maxf(float a, float b) { return (fw_isnan(a) || fw_isnan(b)) ? (a + b) : (fw_gt(a, b) ? a : b); }
FW_INLINE float fw_minf(float a, float b) { return (fw_isnan(a) || fw_isnan(b)) ? (a + b) : (fw_lt(a, b) ? a : b); }
FW_INLINE float fw_clipf(float x, float lo, float hi) { return fw_minf(fw_maxf(x, lo), hi); }

FW_INLINE float fw_signf(float x) { return fw_gt(x, 0.0f) ? 1.0f : (fw_lt(x, 0.0f) ? -1.0f : x); }

/* x - k * (hi + mid + lo) as the Cody-Waite split computes it.  With k = +-0 each product is a zero
 * and the result is x itself, except that -0 - (-0) is +0: the M3 skips six soft-float operations
 * for the angles a vehicle mostly meets, with the same bits. */
FW_INLINE float fw_reduce(float x, float k, float hi, float mid, float lo)
{
    if ((fw_bits(k) << 1) == 0) return fw_from_bits(fw_bits(x) == 0x80000000u ? 0u : fw_bits(x));
    return ((x - k * hi) - k * mid) - k * lo;
}

/* wrap_angle: a - 2 pi round(a / 2 pi) with the three-part Cody-Waite split of 4 * pi/2 */
FW_RAMFUNC static inline float fw_wrap_angle(float a)
{
    /* |a| <= 3: a / 2 pi rounds to k = +-0 (|a * 0x1.45f306p-3| <= 0.478), so the result is a (+0 for -0),
     * without the multiply */
    if ((fw_bits(a) & 0x7fffffffu) <= 0x40400000u) return fw_bits(a) == 0x80000000u ? 0.0f : a;
    float k = fw_roundevenf(a * 0x1.45f306p-3f);
    float r = fw_reduce(a, k, 0x1.92p+2f, 0x1.fb4p-10f, 0x1.4442d2p-22f);
    return fw_gt(r, FW_PI_F) ? r - FW_TWO_PI_F : (fw_lt(r, -FW_PI_F) ? r + FW_TWO_PI_F : r);
}

/* The sincos polynomials, operation for operation: Taylor to r^15 / r^16 in Horner form. */
#define FW_SIN_COEFFS {-0x1.ae7f3ep-41f, 0x1.612462p-33f, -0x1.ae6456p-26f, 0x1.71de3ap-19f, -0x1.a01a02p-13f, \
                       0x1.111112p-7f, -0x1.555556p-3f, 1.0f}
#define FW_COS_COEFFS {0x1.ae7f3ep-45f, -0x1.93974ap-37f, 0x1.1eed8ep-29f, -0x1.27e4fcp-22f, 0x1.a01a02p-16f, \
                       -0x1.6c16c2p-10f, 0x1.555556p-5f, -0.5f, 1.0f}

/* the same polynomials in float32 operations, one library call each (the reference, and the
 * fallback of fw_sincos_poly) */
FW_RAMFUNC static inline void fw_sincos_poly_float(float r, float r2, float *s_out, float *c_out)
{
    static const float sc[8] = FW_SIN_COEFFS, cc[9] = FW_COS_COEFFS;
    float s = sc[0];
    for (int i = 1; i < 8; i++) s = s * r2 + sc[i];
    *s_out = r * s;
    float c = cc[0];
    for (int i = 1; i < 9; i++) c = c * r2 + cc[i];
    *c_out = c;
}

/* fw_math.c: the same on unpacked floats (IEEE round to nearest even for each multiply and add),
 * falling back to fw_sincos_poly_float wherever an operand or result is not a normal number */
/* Unpacked float arithmetic (the sincos polynomials and the triangle use it): each multiply and add
 * rounded to nearest even as IEEE does, on normal operands; make unit checks it against the hardware. */
/* a normal float: sign, biased exponent 1..254, mantissa with its implicit bit in [2^23, 2^24) */
typedef struct { uint32_t sign; int32_t exp; uint32_t mant; } fw_unpacked_t;

FW_INLINE int fw_unpack(float x, fw_unpacked_t *u)
{
    uint32_t b = fw_bits(x);
    u->sign = b >> 31;
    u->exp = (int32_t)((b >> 23) & 0xffu);
    u->mant = (b & 0x7fffffu) | 0x800000u;
    return u->exp >= 1 && u->exp <= 254;
}

FW_INLINE float fw_pack(const fw_unpacked_t *u)
{
    return fw_from_bits((u->sign << 31) | ((uint32_t)u->exp << 23) | (u->mant & 0x7fffffu));
}

/* m (24 bits) plus the dropped part rest, out of a weight whose half is half: round to nearest, ties to
 * even; a carry to 2^24 renormalises */
FW_INLINE void fw_round_even(uint32_t *m, int32_t *e, uint32_t rest, uint32_t half)
{
    if (rest > half || (rest == half && (*m & 1u))) {
        if (++*m == 0x1000000u) { *m = 0x800000u; ++*e; }
    }
}

/* The product of two 24-bit mantissas rounded to 24 bits (to nearest, ties to even); *e holds the
 * sum of the biased exponents less the bias and is advanced when the product carries. */
FW_INLINE uint32_t fw_mant_product(uint32_t ma, uint32_t mb, int32_t *e)
{
    uint64_t p = (uint64_t)ma * mb; /* [2^46, 2^48) */
    uint32_t hi = (uint32_t)(p >> 32), lo = (uint32_t)p, m;
    if (hi & 0x8000u) {
        m = (hi << 8) | (lo >> 24);
        ++*e;
        fw_round_even(&m, e, lo & 0xffffffu, 0x800000u);
    } else {
        m = (hi << 9) | (lo >> 23);
        fw_round_even(&m, e, lo & 0x7fffffu, 0x400000u);
    }
    return m;
}

/* o = a b; 0 when the result is not a normal float */
FW_INLINE int fw_mul_u(const fw_unpacked_t *a, const fw_unpacked_t *b, fw_unpacked_t *o)
{
    int32_t e = a->exp + b->exp - 127;
    uint32_t m = fw_mant_product(a->mant, b->mant, &e);
    o->sign = a->sign ^ b->sign;
    o->exp = e;
    o->mant = m;
    return e >= 1 && e <= 254;
}

/* o = a + b; 0 when the result is not a normal float (an exact zero included) */
FW_INLINE int fw_add_u(const fw_unpacked_t *x, const fw_unpacked_t *y, fw_unpacked_t *o)
{
    const fw_unpacked_t *a = x, *b = y;
    if (a->exp < b->exp || (a->exp == b->exp && a->mant < b->mant)) { a = y; b = x; } /* |a| >= |b| */
    uint32_t d = (uint32_t)(a->exp - b->exp);
    /* three more bits: guard, round and sticky (whatever b loses in the alignment, folded into bit 0) */
    uint32_t A = a->mant << 3, B;
    if (d >= 27u) {
        B = 1u;
    } else {
        uint32_t bb = b->mant << 3;
        B = bb >> d;
        if (bb & ((1u << d) - 1u)) B |= 1u;
    }
    int32_t e = a->exp;
    uint32_t M;
    if (a->sign == b->sign) {
        M = A + B; /* < 2^28 */
        if (M >> 27) { M = (M >> 1) | (M & 1u); e++; }
    } else {
        M = A - B; /* >= 0; a sticky bit only when d >= 4, and then at most one bit of normalisation */
        if (M == 0u) return 0;
        int lz = __builtin_clz(M) - 5; /* bring the leading one to bit 26 */
        M <<= lz;
        e -= lz;
    }
    uint32_t m = M >> 3;
    fw_round_even(&m, &e, M & 7u, 4u);
    o->sign = a->sign;
    o->exp = e;
    o->mant = m;
    return e >= 1 && e <= 254;
}

void fw_sincos_poly(float r, float r2, float *s_out, float *c_out);
float fw_test_mul(float a, float b); /* make unit only */
float fw_test_add(float a, float b);

/* sincos: one range reduction by pi/2 and the Taylor polynomials to r^15 / r^16 (Horner) */
FW_RAMFUNC static inline void fw_sincos(float x, float *sin_out, float *cos_out)
{
    /* |x| <= 0.78 (< pi/4): k rounds to +-0 (|x * 0x1.45f306p-1| <= 0.4966) and r is x (+0 for -0) */
    int small = (fw_bits(x) & 0x7fffffffu) <= 0x3f47ae14u;
    float k = small ? 0.0f : fw_roundevenf(x * 0x1.45f306p-1f);
    float r = small ? (fw_bits(x) == 0x80000000u ? 0.0f : x) : fw_reduce(x, k, 0x1.92p+0f, 0x1.fb4p-12f, 0x1.4442d2p-24f);
    float s, c;
    fw_sincos_poly(r, r * r, &s, &c);
    int q = fw_isfinite(k) ? ((int)k & 3) : 0; /* mod(k, 4) for whole k of either sign */
    switch (q) {
    case 0: *sin_out = s; *cos_out = c; break;
    case 1: *sin_out = c; *cos_out = -s; break;
    case 2: *sin_out = -s; *cos_out = -c; break;
    default: *sin_out = -c; *cos_out = s; break;
    }
}

/* correctly rounded sqrtf (fw_math.c); safe_sqrt: 0 at x <= 0 */
float fw_sqrtf(float x);
float fw_sqrtf_libm(float x);
FW_INLINE float fw_safe_sqrt(float x) { return fw_gt(x, 0.0f) ? fw_sqrtf(x) : 0.0f; }

#endif
