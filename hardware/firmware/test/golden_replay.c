/* Replays golden vectors (jaxauv export-c) through the C estimator and controller.
 *
 * Both stages run continuously from the recorded initial states on the recorded inputs; every
 * output and state of every tick is compared bit for bit.  Prints one line
 *     golden: N ticks, M mismatches, max ULP K
 * and a second one per stage.  Exit status 0 only with no mismatch. */
#include <stdint.h>
#include <string.h>

#include "controller.h"
#include "estimator.h"
#include "golden.h"
#include "golden_params.h"
#include "golden_io.h"

static uint32_t ulp_distance(float a, float b)
{
    uint32_t ua, ub;
    memcpy(&ua, &a, 4);
    memcpy(&ub, &b, 4);
    if (ua == ub) return 0;
    if (a != a || b != b) return 0xffffffffu;
    /* map sign-magnitude to a monotone unsigned scale */
    ua = (ua & 0x80000000u) ? ~ua + 1u + 0x80000000u : ua + 0x80000000u;
    ub = (ub & 0x80000000u) ? ~ub + 1u + 0x80000000u : ub + 0x80000000u;
    return ua > ub ? ua - ub : ub - ua;
}

typedef struct { uint32_t mismatches, max_ulp; int bad_tick; } tally_t;

static float max_abs_est, max_abs_ctl, *max_abs_now = &max_abs_est;

static uint32_t tick_now;

static int cmp_(const char *name, const float *got, const float *want, int n, uint32_t *max_ulp)
{
    int bad = 0;
    for (int i = 0; i < n; i++) {
        uint32_t d = ulp_distance(got[i], want[i]);
        if (d) {
            bad = 1;
            gv_report(name, tick_now, i, got[i], want[i], d);
            float e = got[i] - want[i];
            e = e < 0.0f ? -e : e;
            if (e > *max_abs_now) *max_abs_now = e;
        }
        if (d > *max_ulp) *max_ulp = d;
    }
    return bad;
}

#define cmp(got, want, n, max_ulp) cmp_(#want, got, want, n, max_ulp)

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

static golden_header_t h;
static golden_record_t r;

int golden_main(void)
{
    char path[256];
    if (gv_args(path, sizeof path) != 0) { gv_print("golden: usage: golden_replay FILE\n"); gv_exit(2); }
    int fd = gv_open(path);
    if (fd < 0) { gv_print("golden: cannot open the vectors file\n"); gv_exit(2); }
    if (gv_read(fd, &h, sizeof h) != (long)sizeof h || h.magic != GOLDEN_MAGIC || h.version != GOLDEN_VERSION
        || h.sonars != FW_SONARS || h.window != FW_HAMPEL_WINDOW) {
        gv_print("golden: not a golden-vector file of this format version\n");
        gv_exit(2);
    }
    ctl_params_t cp;
    est_params_t ep;
    golden_params(&h, &cp, &ep);

    ctl_state_t cs;
    memcpy(cs.pid.integrator, h.ctl0_integrator, sizeof cs.pid.integrator);
    memcpy(cs.pid.filter, h.ctl0_filter, sizeof cs.pid.filter);
    memcpy(cs.command, h.ctl0_command, sizeof cs.command);
    cs.faults = h.ctl0_faults;
    controller_refresh(&cp, &cs);

    est_state_t es;
    memcpy(es.hampel_values, h.est0_hampel_values, sizeof es.hampel_values);
    memcpy(es.hampel_last, h.est0_hampel_last, sizeof es.hampel_last);
    for (int j = 0; j < FW_SONARS; j++) es.hampel_accepted[j] = (uint8_t)h.est0_hampel_accepted[j];
    memcpy(es.kalman_mean, h.est0_kalman_mean, sizeof es.kalman_mean);
    memcpy(es.kalman_cov, h.est0_kalman_cov, sizeof es.kalman_cov);
    memcpy(es.attitude, h.est0_attitude, sizeof es.attitude);
    memcpy(es.fix, h.est0_fix, sizeof es.fix);
    memcpy(es.estimate, h.est0_estimate, sizeof es.estimate);
    memcpy(es.attitude0, h.est0_attitude0, sizeof es.attitude0);
    es.tick = h.est0_tick;
    est_refresh(&ep, &es);

    tally_t est = {0, 0, -1}, ctl = {0, 0, -1};
    uint32_t all_bad = 0;
    for (uint32_t k = 0; k < h.ticks; k++) {
        if (gv_read(fd, &r, sizeof r) != (long)sizeof r) { gv_print("golden: file truncated\n"); gv_exit(2); }
        tick_now = k;
        max_abs_now = &max_abs_est;
        est_in_t ein;
        ctl_in_t cin;
        golden_inputs(&r, &ein, &cin);
        est_out_t eout;
        est_step(&ep, &es, &ein, &eout);
        int eb = cmp(eout.measurement, r.est_measurement, 5, &est.max_ulp);
        eb |= cmp(eout.fix, r.est_fix, 2, &est.max_ulp);
        eb |= eout.fix_valid != r.est_fix_valid;
        eb |= cmp(&es.kalman_mean[0][0], r.est_kalman_mean, 4, &est.max_ulp);
        eb |= cmp(&es.kalman_cov[0][0][0], r.est_kalman_cov, 8, &est.max_ulp);
        eb |= cmp(es.attitude, r.est_attitude, 3, &est.max_ulp);
        eb |= cmp(es.hampel_last, r.est_hampel_last, 3, &est.max_ulp);
        /* the rates the C forms: the Kalman velocity (sway, heave), the Euler rates when a controller axis
         * reads them (else NaN, not compared: JAX forms them always) */
        for (int i = 1; i < 5; i++)
            if (i < 3 ? ep.estimator == 0 : ep.euler_rates) eb |= cmp(&eout.rate[i], &r.est_rate[i], 1, &est.max_ulp);

        max_abs_now = &max_abs_ctl;
        ctl_out_t cout;
        controller_step(&cp, &cs, &cin, &cout);
        int cb = cmp(cout.flows, r.ctl_flows, FW_PUMPS, &ctl.max_ulp);
        cb |= cmp(cs.pid.integrator, r.ctl_integrator, 5, &ctl.max_ulp);
        cb |= cmp(cs.pid.filter, r.ctl_filter, 5, &ctl.max_ulp);
        cb |= cmp(cs.command, r.ctl_command, 5, &ctl.max_ulp);
        cb |= cs.faults != r.ctl_faults;
        if (eb) { est.mismatches++; if (est.bad_tick < 0) est.bad_tick = (int)k; }
        if (cb) { ctl.mismatches++; if (ctl.bad_tick < 0) ctl.bad_tick = (int)k; }
        all_bad += (eb || cb);
    }
    char line[200], *p = line;
    uint32_t max_ulp = est.max_ulp > ctl.max_ulp ? est.max_ulp : ctl.max_ulp;
    p = put_s(p, "golden: "); p = put_u(p, h.ticks); p = put_s(p, " ticks, "); p = put_u(p, all_bad);
    p = put_s(p, " mismatches, max ULP "); p = put_u(p, max_ulp); p = put_s(p, "\n");
    *p = 0;
    gv_print(line);
    p = line;
    p = put_s(p, "golden: estimator "); p = put_u(p, est.mismatches); p = put_s(p, " mismatches (max ULP ");
    p = put_u(p, est.max_ulp); p = put_s(p, ", first at tick "); p = put_u(p, (uint32_t)(est.bad_tick < 0 ? 0 : est.bad_tick));
    p = put_s(p, "), controller "); p = put_u(p, ctl.mismatches); p = put_s(p, " (max ULP ");
    p = put_u(p, ctl.max_ulp); p = put_s(p, ", first at tick "); p = put_u(p, (uint32_t)(ctl.bad_tick < 0 ? 0 : ctl.bad_tick));
    p = put_s(p, ")\n");
    *p = 0;
    gv_print(line);
    /* the largest absolute differences, in units of 1e-9 (m, rad, m^3/s, ...) */
    p = line;
    p = put_s(p, "golden: max abs difference x 1e-9: estimator ");
    p = put_u(p, (uint32_t)(max_abs_est * 1e9f + 0.5f));
    p = put_s(p, ", controller ");
    p = put_u(p, (uint32_t)(max_abs_ctl * 1e9f + 0.5f));
    p = put_s(p, "\n");
    *p = 0;
    gv_print(line);
    gv_exit(all_bad ? 1 : 0);
    return 0;
}
