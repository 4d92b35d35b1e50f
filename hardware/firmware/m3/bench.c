/* Instructions per control step on the Cortex-M3 build, under `qemu-system-arm -icount shift=0`
 * (one instruction per virtual nanosecond): SysTick counts the 25 MHz virtual clock, so one count
 * is 40 instructions.  Runs the golden vectors (read over semihosting) and prints the mean and
 * largest instructions per estimator step, per controller step, and per both; then the mean per
 * stage (the core is built with FW_PROFILE: fw_profile.h's marks), per hot call, and per frame of
 * the link's protocol. */
#include <stdint.h>
#include <string.h>

#include "cmsdk.h"
#include "controller.h"
#include "estimator.h"
#include "fw_math.h"
#include "fw_profile.h"
#include "golden.h"
#include "golden_params.h"
#include "golden_io.h"
#include "protocol.h"

#define INSNS_PER_COUNT 40u /* 1 ns per instruction / 25 MHz */

volatile uint32_t fw_marks[FW_MARKS];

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

/* SysTick counts down, 24 bits */
static uint32_t since(uint32_t start, uint32_t now) { return (start - now) & 0xFFFFFFu; }
static uint32_t counts(uint32_t start) { return since(start, SYST_CVR); }

static void print_line(char *line, char *p)
{
    *p++ = '\n';
    *p = 0;
    gv_print(line);
}

/* one line "bench: stage NAME: MEAN instructions per step" */
static void print_stage(const char *name, uint64_t sum, uint32_t n)
{
    char line[120], *p = line;
    p = put_s(p, "bench: stage ");
    p = put_s(p, name);
    p = put_s(p, ": ");
    p = put_u(p, (uint32_t)(sum * INSNS_PER_COUNT / n));
    p = put_s(p, " instructions per step");
    print_line(line, p);
}

static volatile float sink;

/* mean instructions of one call over 512 calls on varied arguments, the loop's own work (an int to
 * float, a multiply, an add and a store) subtracted */
static uint32_t per_call(int which)
{
    uint32_t t0 = SYST_CVR;
    for (int i = 0; i < 512; i++) {
        float x = 0.001f * (float)(i - 256) + 0.37f, a, b;
        switch (which) {
        case 0: sink = x; break;
        case 1: fw_sincos(x, &a, &b); sink = a; sink = b; break;
        case 2: sink = fw_wrap_angle(x * 20.0f); break;
        case 3: sink = fw_sqrtf(x); break;
        case 4: sink = fw_sqrtf_libm(x); break;
        case 5: sink = x + 1.0001f; break;
        case 6: sink = x * 1.0001f; break;
        default: sink = x / 1.0001f; break;
        }
    }
    return counts(t0) * INSNS_PER_COUNT / 512u;
}

/* mean instructions to encode (pack + frame) and to decode (byte by byte through the receiver, then
 * unpack and check) one SENSORS and one COMMAND frame, and to encode one ACTUATORS frame (the
 * onboard tick's answer), over 64 of each */
static void bench_protocol(uint32_t out[5])
{
    static const proto_params_t pp = {JAXAUV_PROTOCOL_VERSION};
    proto_state_t rx;
    proto_init(&pp, &rx);
    uint8_t payload[JAXAUV_MAX_PAYLOAD], frame[JAXAUV_MAX_ENCODED];
    proto_frame_t f;
    size_t n = 0;
    uint32_t enc_s = 0, dec_s = 0, enc_c = 0, dec_c = 0, enc_a = 0;
    for (int k = 0; k < 64; k++) {
        jaxauv_sensors_t s;
        memset(&s, 0, sizeof s);
        s.due_time_ms = 100u * (uint32_t)k;
        for (int i = 0; i < 3; i++) {
            s.attitude_rad[i] = 0.01f * (float)(k + i);
            s.rates_radps[i] = -0.002f * (float)(k - i);
            s.accel_mps2[i] = 0.03f * (float)(i - k);
            s.range_mm[i] = (uint16_t)(140 + k + 7 * i);
        }
        s.surge_mps = 0.5f;
        uint32_t t0 = SYST_CVR;
        jaxauv_sensors_pack(&s, payload);
        n = proto_encode(JAXAUV_MSG_SENSORS_ID, (uint16_t)k, payload, JAXAUV_MSG_SENSORS_LEN, frame);
        enc_s += counts(t0);
        t0 = SYST_CVR;
        int got = 0;
        for (size_t i = 0; i < n; i++) got |= proto_step(&pp, &rx, &frame[i], &f);
        jaxauv_sensors_unpack(f.payload, f.seq, &s);
        got &= jaxauv_sensors_valid(&s);
        dec_s += counts(t0);
        if (!got) gv_exit(3);

        jaxauv_command_t c;
        c.armed = 1;
        for (int j = 0; j < 7; j++) c.duty[j] = 0.1f * (float)j + 0.001f * (float)k;
        t0 = SYST_CVR;
        jaxauv_command_pack(&c, payload);
        n = proto_encode(JAXAUV_MSG_COMMAND_ID, (uint16_t)k, payload, JAXAUV_MSG_COMMAND_LEN, frame);
        enc_c += counts(t0);
        t0 = SYST_CVR;
        got = 0;
        for (size_t i = 0; i < n; i++) got |= proto_step(&pp, &rx, &frame[i], &f);
        jaxauv_command_unpack(f.payload, f.seq, &c);
        got &= jaxauv_command_valid(&c);
        dec_c += counts(t0);
        if (!got) gv_exit(3);

        jaxauv_actuators_t a;
        memset(&a, 0, sizeof a);
        a.armed = 1;
        for (int j = 0; j < 7; j++) a.duty[j] = c.duty[j];
        for (int i = 0; i < 5; i++) a.measurement[i] = s.attitude_rad[i % 3];
        t0 = SYST_CVR;
        jaxauv_actuators_pack(&a, payload);
        n = proto_encode(JAXAUV_MSG_ACTUATORS_ID, (uint16_t)k, payload, JAXAUV_MSG_ACTUATORS_LEN, frame);
        enc_a += counts(t0);
    }
    out[0] = enc_s * INSNS_PER_COUNT / 64u;
    out[1] = dec_s * INSNS_PER_COUNT / 64u;
    out[2] = enc_c * INSNS_PER_COUNT / 64u;
    out[3] = dec_c * INSNS_PER_COUNT / 64u;
    out[4] = enc_a * INSNS_PER_COUNT / 64u;
}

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
    uint64_t sum_e = 0, sum_c = 0, stage[FW_MARKS + 2] = {0};
    uint32_t max_e = 0, max_c = 0, max_t = 0, max_k = 0, now[FW_MARKS + 2], worst[FW_MARKS + 2] = {0};
    for (uint32_t k = 0; k < h.ticks; k++) {
        if (gv_read(fd, &r, sizeof r) != (long)sizeof r) gv_exit(2);
        est_in_t ein;
        ctl_in_t cin;
        golden_inputs(&r, &ein, &cin);
        est_out_t eo;
        ctl_out_t co;
        uint32_t t0 = SYST_CVR;
        est_step(&ep, &es, &ein, &eo);
        uint32_t t1 = SYST_CVR;
        controller_step(&cp, &cs, &cin, &co);
        uint32_t t2 = SYST_CVR;
        uint32_t e = since(t0, t1), c = since(t1, t2);
        /* stage i runs from the mark before it (or the call) to its own mark; the two extra stages are
         * each step's tail after its last mark */
        uint32_t prev = t0;
        for (int i = 0; i < FW_MARKS; i++) {
            if (i == FW_MARK_CTL_PID) { now[FW_MARKS] = since(prev, t1); prev = t1; }
            now[i] = since(prev, fw_marks[i]);
            prev = fw_marks[i];
        }
        now[FW_MARKS + 1] = since(prev, t2);
        for (int i = 0; i < FW_MARKS + 2; i++) stage[i] += now[i];
        sum_e += e;
        sum_c += c;
        if (e > max_e) max_e = e;
        if (c > max_c) max_c = c;
        if (e + c > max_t) { max_t = e + c; max_k = k; memcpy(worst, now, sizeof worst); }
    }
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
    print_line(line, p);
    static const char *stage_names[FW_MARKS + 2] = {
        "estimator imu+attitude filter", "estimator spike filter", "estimator attitude trig",
        "estimator triangulation", "estimator fusion", "controller errors+pid", "controller switching table",
        "controller mixer", "estimator outputs", "controller sqrt+clip"};
    static const int order[FW_MARKS + 2] = {0, 1, 2, 3, 4, 8, 5, 6, 7, 9};
    for (int i = 0; i < FW_MARKS + 2; i++) print_stage(stage_names[order[i]], stage[order[i]], n);
    /* where the worst step spends its instructions (one SysTick count is 40 of them) */
    p = line;
    p = put_s(p, "bench: worst step, tick ");
    p = put_u(p, max_k);
    p = put_s(p, ":");
    for (int i = 0; i < FW_MARKS + 2; i++) { p = put_s(p, " "); p = put_u(p, worst[order[i]] * INSNS_PER_COUNT); }
    print_line(line, p);

    uint32_t loop = per_call(0), piece[7];
    for (int i = 1; i < 8; i++) { uint32_t c = per_call(i); piece[i - 1] = c > loop ? c - loop : 0; }
    static const char *names[7] = {"sincos ", ", wrap_angle ", ", fw_sqrtf ", ", newlib sqrtf ", ", fadd ", ", fmul ",
                                   ", fdiv "};
    p = line;
    p = put_s(p, "bench: instructions per call (the loop's ");
    p = put_u(p, loop);
    p = put_s(p, " subtracted): ");
    for (int i = 0; i < 7; i++) { p = put_s(p, names[i]); p = put_u(p, piece[i]); }
    print_line(line, p);

    uint32_t pr[5];
    bench_protocol(pr);
    p = line;
    p = put_s(p, "bench: protocol instructions per frame: SENSORS encode "); p = put_u(p, pr[0]);
    p = put_s(p, ", decode "); p = put_u(p, pr[1]);
    p = put_s(p, "; COMMAND encode "); p = put_u(p, pr[2]);
    p = put_s(p, ", decode "); p = put_u(p, pr[3]);
    p = put_s(p, "; ACTUATORS encode "); p = put_u(p, pr[4]);
    print_line(line, p);
    /* the Due's period on its own sensors: SENSORS out (the log), estimator, controller, ACTUATORS out */
    p = line;
    p = put_s(p, "bench: full onboard tick mean: ");
    p = put_u(p, pr[0] + (uint32_t)((sum_e + sum_c) * INSNS_PER_COUNT / n) + pr[4]);
    p = put_s(p, " instructions (SENSORS encode + estimator + controller + ACTUATORS encode)");
    print_line(line, p);
    gv_exit(0);
    return 0;
}
