/* Instructions per control step on the Cortex-M3 build, under `qemu-system-arm -icount shift=0`
 * (one instruction per virtual nanosecond): SysTick counts the 25 MHz virtual clock, so one count
 * is 40 instructions.  Runs the golden vectors (read over semihosting) and prints the mean and
 * largest instructions per estimator step, per controller step, and per both. */
#include <stdint.h>
#include <string.h>

#include "cmsdk.h"
#include "controller.h"
#include "estimator.h"
#include "fw_math.h"
#include "golden.h"
#include "golden_params.h"
#include "golden_io.h"

#define INSNS_PER_COUNT 40u /* 1 ns per instruction / 25 MHz */

static golden_header_t h;
static golden_record_t r;

static char *put_u(char *p, uint32_t v)
{
    char tmp[12];
    int n = 0;
    do { tmp[n++] = (char)('0' + v % 10u); v /= 10u; } while (v);
    while (n) *p++ = tmp[--n];
    return p;
}

static char *put_s(char *p, const char *s)
{
    while (*s) *p++ = *s++;
    return p;
}

static uint32_t counts(uint32_t start) { return (start - SYST_CVR) & 0xFFFFFFu; }

int golden_main(void)
{
    char path[256];
    if (gv_args(path, sizeof path) != 0) gv_exit(2);
    int fd = gv_open(path);
    if (fd < 0 || gv_read(fd, &h, sizeof h) != (long)sizeof h || h.magic != GOLDEN_MAGIC) gv_exit(2);
    ctl_params_t cp;
    est_params_t ep;
    golden_params(&h, &cp, &ep);
    est_start_t st;
    for (int a = 0; a < 2; a++) { st.position[a] = h.est0_kalman_mean[2 * a]; st.velocity[a] = h.est0_kalman_mean[2 * a + 1]; }
    memcpy(st.attitude, h.est0_attitude0, sizeof st.attitude);
    memcpy(st.ranges, h.est0_hampel_last, sizeof st.ranges);
    st.position_std = 0.01f;
    st.velocity_std = 0.01f;
    est_state_t es;
    est_init(&ep, &es, &st);
    ctl_state_t cs;
    controller_init(&cp, &cs, 0);
    memcpy(cs.pid.filter, h.ctl0_filter, sizeof cs.pid.filter);

    SYST_RVR = 0xFFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* processor clock, no interrupt */
    uint64_t sum_e = 0, sum_c = 0;
    uint32_t max_e = 0, max_c = 0, max_t = 0;
    for (uint32_t k = 0; k < h.ticks; k++) {
        if (gv_read(fd, &r, sizeof r) != (long)sizeof r) gv_exit(2);
        est_in_t ein;
        memcpy(ein.attitude, r.raw_attitude, sizeof ein.attitude);
        memcpy(ein.rates, r.raw_rates, sizeof ein.rates);
        memcpy(ein.accel, r.raw_accel, sizeof ein.accel);
        memcpy(ein.ranges, r.raw_ranges, sizeof ein.ranges);
        for (int j = 0; j < FW_SONARS; j++) ein.echo[j] = (uint8_t)r.raw_echo[j];
        ein.surge = r.raw_surge;
        ctl_in_t cin;
        memcpy(cin.setpoint, r.ctl_setpoint, sizeof cin.setpoint);
        memcpy(cin.measurement, r.ctl_measurement, sizeof cin.measurement);
        est_out_t eo;
        ctl_out_t co;
        uint32_t t0 = SYST_CVR;
        est_step(&ep, &es, &ein, &eo);
        uint32_t e = counts(t0);
        t0 = SYST_CVR;
        controller_step(&cp, &cs, &cin, &co);
        uint32_t c = counts(t0);
        sum_e += e;
        sum_c += c;
        if (e > max_e) max_e = e;
        if (c > max_c) max_c = c;
        if (e + c > max_t) max_t = e + c;
    }
    /* what the pieces cost: mean instructions per call over 512 calls on varied arguments */
    static volatile float sink;
    uint32_t piece[5] = {0};
    for (int which = 0; which < 5; which++) {
        uint32_t t0 = SYST_CVR;
        for (int i = 0; i < 512; i++) {
            float x = 0.001f * (float)(i - 256) + 0.37f, a, b;
            switch (which) {
            case 0: fw_sincos(x, &a, &b); sink = a + b; break;
            case 1: sink = fw_wrap_angle(x * 20.0f); break;
            case 2: sink = fw_sqrtf(x + 1.0f); break;
            case 3: sink = x * 1.0001f; break;
            default: sink = x / 1.0001f; break;
            }
        }
        piece[which] = counts(t0) * INSNS_PER_COUNT / 512u;
    }
    float last = sink; /* read back: the stores are not dead */
    (void)last;
    char line[240], *p = line;
    uint32_t n = h.ticks;
    p = put_s(p, "bench: ");
    p = put_u(p, n);
    p = put_s(p, " steps; instructions per step mean/max: estimator ");
    p = put_u(p, (uint32_t)(sum_e * INSNS_PER_COUNT / n)); p = put_s(p, "/"); p = put_u(p, max_e * INSNS_PER_COUNT);
    p = put_s(p, ", controller ");
    p = put_u(p, (uint32_t)(sum_c * INSNS_PER_COUNT / n)); p = put_s(p, "/"); p = put_u(p, max_c * INSNS_PER_COUNT);
    p = put_s(p, ", both ");
    p = put_u(p, (uint32_t)((sum_e + sum_c) * INSNS_PER_COUNT / n)); p = put_s(p, "/"); p = put_u(p, max_t * INSNS_PER_COUNT);
    p = put_s(p, "\n");
    *p = 0;
    gv_print(line);
    static const char *names[5] = {"sincos ", ", wrap_angle ", ", sqrtf ", ", fmul ", ", fdiv "};
    p = line;
    p = put_s(p, "bench: instructions per call (with the loop's own mul, add and store): ");
    for (int i = 0; i < 5; i++) { p = put_s(p, names[i]); p = put_u(p, piece[i]); }
    p = put_s(p, "\n");
    *p = 0;
    gv_print(line);
    gv_exit(0);
    return 0;
}
