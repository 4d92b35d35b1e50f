#include "fw_math.h"
#include <math.h>

/* round(sqrt((i + 16.5) 2^26)): a 6-bit first guess of the 16-bit root of A in [2^30, 2^32) */
static const uint16_t sqrt_seed[48] = {
    33276u, 34270u, 35235u, 36175u, 37091u, 37985u, 38858u, 39712u, 40548u, 41368u, 42171u, 42959u,
    43733u, 44494u, 45242u, 45977u, 46702u, 47415u, 48117u, 48809u, 49492u, 50166u, 50830u, 51486u,
    52134u, 52773u, 53405u, 54030u, 54647u, 55258u, 55862u, 56459u, 57051u, 57636u, 58215u, 58789u,
    59357u, 59919u, 60477u, 61029u, 61576u, 62119u, 62657u, 63190u, 63719u, 64243u, 64763u, 65279u};

/* Correctly rounded sqrtf of a positive normal float on integers: the M3 has a hardware divide and a
 * 32 x 32 -> 64 multiply, so this costs a fifth of newlib's bit-by-bit soft sqrtf (the bench prints
 * both).  The root's 24 bits q = floor(sqrt(R)) come from a table guess, two Newton steps at 16 bits
 * and one at 24, then exact +-1 corrections; the result rounds up when R - q^2 > q (sqrt(R) >= q + 1/2;
 * a root is never halfway).  Zero, subnormals, negatives, inf and NaN go to the library.  make unit
 * checks every float in [1, 4), which is every mantissa with both exponent parities. */
FW_RAMFUNC float fw_sqrtf(float x)
{
    uint32_t u = fw_bits(x), e = u >> 23;
    if (e - 1u >= 254u) return sqrtf(x);
    uint32_t m = (u & 0x7fffffu) | 0x800000u;
    uint64_t R = (uint64_t)m << (24u - (e & 1u)); /* [2^46, 2^48): the exponent made even */
    uint32_t A = (uint32_t)(R >> 16);
    uint32_t y = sqrt_seed[(A >> 26) - 16u];
    y = (y + A / y) >> 1;
    y = (y + A / y) >> 1;        /* floor(sqrt(A)) or a little above */
    uint32_t q = (y + 1u) << 8;  /* above sqrt(R) */
    uint64_t d = (uint64_t)q * q - R;
    q -= (uint32_t)(d >> 10) / (q >> 9); /* Newton at full width: within one of the root */
    while ((uint64_t)q * q > R) q--;
    while ((uint64_t)(q + 1u) * (q + 1u) <= R) q++;
    q += (uint32_t)(R - (uint64_t)q * q) > q;
    /* q carries the implicit bit (and a carry of the rounding) into the exponent field */
    return fw_from_bits((((e + 124u + (e & 1u)) >> 1) << 23) + q);
}

/* the library's sqrtf (sqrtss on x86, newlib's bit-by-bit soft sqrtf on the M3), for the bench */
float fw_sqrtf_libm(float x) { return sqrtf(x); }

/* The sincos polynomials on unpacked floats.  Each multiply and add is rounded to nearest even like
 * the soft-float library's, so the results have the same bits; but the seventeen multiply-adds of a
 * polynomial keep their operands unpacked (r^2 is unpacked once) and cost about a third of as many
 * library calls.  Only normal operands and results take this path: a zero, a subnormal, an infinity
 * or a NaN anywhere (an underflow, say) and the polynomials are evaluated by float operations instead.
 * make unit compares both with the hardware's float32 arithmetic. */

/* One Horner stage s = s r2 + k on scalars (s's sign, exponent and mantissa; r2 > 0 as exponent and
 * mantissa; k a constant's bits), for the polynomials' case of a normal product smaller than k in
 * magnitude: k is then the larger addend (no swap) and the sum cannot be a zero.  0 otherwise. */
FW_INLINE int horner_stage(uint32_t *ss, int32_t *es, uint32_t *ms, int32_t er, uint32_t mr, uint32_t k)
{
    int32_t e = *es + er - 127;
    uint32_t m = fw_mant_product(*ms, mr, &e);
    uint32_t sk = k >> 31, mk = (k & 0x7fffffu) | 0x800000u;
    int32_t ek = (int32_t)((k >> 23) & 0xffu);
    if (e < 1 || e > ek || (e == ek && m >= mk)) return 0;
    uint32_t d = (uint32_t)(ek - e), A = mk << 3, B;
    if (d >= 27u) {
        B = 1u;
    } else {
        uint32_t bb = m << 3;
        B = bb >> d;
        if (bb & ((1u << d) - 1u)) B |= 1u;
    }
    uint32_t M;
    int32_t eo = ek;
    if (*ss == sk) {
        M = A + B;
        if (M >> 27) { M = (M >> 1) | (M & 1u); eo++; }
    } else {
        M = A - B; /* > 0: |t| < |k| */
        int lz = __builtin_clz(M) - 5;
        M <<= lz;
        eo -= lz;
    }
    uint32_t mo = M >> 3;
    fw_round_even(&mo, &eo, M & 7u, 4u);
    *ss = sk;
    *es = eo;
    *ms = mo;
    return eo >= 1 && eo <= 254;
}

FW_RAMFUNC void fw_sincos_poly(float r, float r2, float *s_out, float *c_out)
{
    static const float sc[8] = FW_SIN_COEFFS, cc[9] = FW_COS_COEFFS;
    fw_unpacked_t ur, ur2, s, c;
    if (!(fw_unpack(r, &ur) & fw_unpack(r2, &ur2))) goto floats;
    uint32_t ss = fw_bits(sc[0]) >> 31, ms = (fw_bits(sc[0]) & 0x7fffffu) | 0x800000u;
    int32_t es = (int32_t)((fw_bits(sc[0]) >> 23) & 0xffu);
#pragma GCC unroll 8
    for (int i = 1; i < 8; i++)
        if (!horner_stage(&ss, &es, &ms, ur2.exp, ur2.mant, fw_bits(sc[i]))) goto floats;
    fw_unpacked_t t = {ss, es, ms};
    if (!fw_mul_u(&ur, &t, &s)) goto floats;
    uint32_t cs = fw_bits(cc[0]) >> 31, mc = (fw_bits(cc[0]) & 0x7fffffu) | 0x800000u;
    int32_t ec = (int32_t)((fw_bits(cc[0]) >> 23) & 0xffu);
#pragma GCC unroll 9
    for (int i = 1; i < 9; i++)
        if (!horner_stage(&cs, &ec, &mc, ur2.exp, ur2.mant, fw_bits(cc[i]))) goto floats;
    c.sign = cs;
    c.exp = ec;
    c.mant = mc;
    *s_out = fw_pack(&s);
    *c_out = fw_pack(&c);
    return;
floats:
    fw_sincos_poly_float(r, r2, s_out, c_out);
}

/* for make unit: the unpacked multiply and add on two floats, or NaN where they would fall back */
float fw_test_mul(float a, float b)
{
    fw_unpacked_t ua, ub, o;
    if (!fw_unpack(a, &ua) || !fw_unpack(b, &ub) || !fw_mul_u(&ua, &ub, &o)) return fw_from_bits(0x7fc00000u);
    return fw_pack(&o);
}

float fw_test_add(float a, float b)
{
    fw_unpacked_t ua, ub, o;
    if (!fw_unpack(a, &ua) || !fw_unpack(b, &ub) || !fw_add_u(&ua, &ub, &o)) return fw_from_bits(0x7fc00000u);
    return fw_pack(&o);
}
