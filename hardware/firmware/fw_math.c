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
float fw_sqrtf(float x)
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
