/* make sincos-sweep: the unpacked sincos polynomials against the float ones on every third float from
 * the smallest subnormal to pi/4, both signs (7.1e8 arguments; a few minutes on one core).
 * Prints "sincos sweep: N arguments, M differences"; exit status 0 only with none. */
#include <stdio.h>

#include "fw_math.h"

int main(void)
{
    long n = 0, bad = 0;
    for (uint32_t u = 1u; u <= 0x3f490fdbu; u += 3u)
        for (uint32_t sign = 0; sign < 2u; sign++) {
            float r = fw_from_bits(u | (sign << 31)), s0, c0, s1, c1;
            fw_sincos_poly(r, r * r, &s0, &c0);
            fw_sincos_poly_float(r, r * r, &s1, &c1);
            n++;
            if (fw_bits(s0) != fw_bits(s1) || fw_bits(c0) != fw_bits(c1)) {
                if (bad++ < 5) printf("r = %a: %a %a, floats %a %a\n", (double)r, (double)s0, (double)c0, (double)s1, (double)c1);
            }
        }
    printf("sincos sweep: %ld arguments, %ld differences\n", n, bad);
    return bad != 0;
}
