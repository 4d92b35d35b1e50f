/* Host unit tests of the failsafe, the gains store and the framing (make unit).
 * Prints "unit: N checks, F failed" and, for the Python side to decode, one ACTUATORS frame as hex. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "controller.h"
#include "estimator.h"
#include "fw_math.h"
#include "failsafe.h"
#include "gains_store.h"
#include "protocol.h"

static int checks, failed;
#define CHECK(cond)                                                              \
    do {                                                                         \
        checks++;                                                                \
        if (!(cond)) { failed++; printf("FAILED %s:%d: %s\n", __FILE__, __LINE__, #cond); } \
    } while (0)

static fs_out_t fs(const fs_params_t *p, fs_state_t *s, uint32_t now, uint8_t ev, uint16_t seq)
{
    fs_in_t in = {now, ev, JAXAUV_MODE_ONBOARD, seq};
    fs_out_t out;
    fs_step(p, s, &in, &out);
    return out;
}

static void test_failsafe(void)
{
    fs_params_t p = {300u};
    fs_state_t s;
    fs_init(&p, &s);
    CHECK(s.state == JAXAUV_STATE_DISARMED && s.cause == JAXAUV_CAUSE_BOOT);
    CHECK(!fs(&p, &s, 10, FS_EVENT_STREAM, 1).pumps_enabled); /* a stream without ARM does nothing */
    CHECK(!fs(&p, &s, 20, FS_EVENT_ARM, 0).pumps_enabled);    /* armed, but no stream yet */
    fs_out_t o = fs(&p, &s, 30, FS_EVENT_STREAM, 7);
    CHECK(o.pumps_enabled && o.fresh);
    CHECK(!fs(&p, &s, 40, FS_EVENT_STREAM, 7).fresh);        /* repeated seq: ignored */
    CHECK(!fs(&p, &s, 50, FS_EVENT_STREAM, 6).fresh);        /* older seq: ignored */
    CHECK(fs(&p, &s, 60, FS_EVENT_STREAM, 8).fresh);
    CHECK(fs(&p, &s, 359, FS_EVENT_NONE, 0).pumps_enabled);  /* 299 ms after the last fresh one */
    o = fs(&p, &s, 360, FS_EVENT_NONE, 0);                    /* 300 ms: off */
    CHECK(!o.pumps_enabled && o.changed && s.state == JAXAUV_STATE_FAILSAFE
          && s.cause == JAXAUV_CAUSE_COMMAND_TIMEOUT);
    CHECK(!fs(&p, &s, 370, FS_EVENT_STREAM, 9).pumps_enabled); /* latched: the stream alone does not re-enable */
    CHECK(!fs(&p, &s, 380, FS_EVENT_ARM, 0).pumps_enabled);
    CHECK(fs(&p, &s, 390, FS_EVENT_STREAM, 3).pumps_enabled);  /* ARM then a fresh stream (any first seq) */
    CHECK(fs(&p, &s, 400, FS_EVENT_STREAM, 2).pumps_enabled && !fs(&p, &s, 401, FS_EVENT_STREAM, 2).fresh);
    CHECK(fs(&p, &s, 402, FS_EVENT_STREAM, (uint16_t)(3 + 40000)).fresh == 0); /* more than half a turn ahead */
    CHECK(!fs(&p, &s, 410, FS_EVENT_DISARM, 0).pumps_enabled && s.cause == JAXAUV_CAUSE_DISARM);
    /* seq wraps round 65535 -> 0 */
    fs(&p, &s, 500, FS_EVENT_ARM, 0);
    CHECK(fs(&p, &s, 510, FS_EVENT_STREAM, 65535).fresh && fs(&p, &s, 520, FS_EVENT_STREAM, 0).fresh);
    /* ARM without a stream times out too */
    fs(&p, &s, 1000, FS_EVENT_ARM, 0);
    CHECK(fs(&p, &s, 1300, FS_EVENT_NONE, 0).changed && s.state == JAXAUV_STATE_FAILSAFE);
}

static void test_gains_store(void)
{
    gs_params_t p;
    memset(&p, 0, sizeof p);
    for (int i = 0; i < 5; i++) { p.defaults.P[i] = 1.0f; p.defaults.N[i] = 10.0f; }
    p.defaults.period_s = 0.1f;
    p.defaults.output_limit = 1.0f;
    p.defaults.options = 31;
    gs_state_t s;
    gs_init(&p, &s, NULL);
    CHECK(!s.saved && s.gains.P[0] == 1.0f && s.crc == gs_crc(&p.defaults));
    s.gains.P[2] = 3.5f;
    s.crc = gs_crc(&s.gains);
    uint8_t block[GS_BLOCK_SIZE];
    gs_encode(&s, block);
    gs_state_t t;
    gs_init(&p, &t, block);
    CHECK(t.saved && t.gains.P[2] == 3.5f && t.crc == s.crc);
    block[10] ^= 0x01; /* one flipped bit: the compiled-in defaults */
    gs_init(&p, &t, block);
    CHECK(!t.saved && t.gains.P[2] == 1.0f);
    jaxauv_gains_set_t g = p.defaults;
    CHECK(gs_valid(&p, &g));
    g.N[4] = 25.0f; /* N Ts = 2.5: unstable derivative filter */
    CHECK(!gs_valid(&p, &g));
    g = p.defaults;
    g.period_s = 0.0f;
    CHECK(!gs_valid(&p, &g));
    ctl_params_t c;
    memset(&c, 0, sizeof c);
    gs_apply(&p.defaults, &c);
    jaxauv_gains_set_t back;
    gs_from_params(&c, &back);
    CHECK(gs_crc(&back) == gs_crc(&p.defaults) && !c.command_filter);
    /* the command low-pass: time constants without the option bit are refused (one "no filter" encoding) */
    g = p.defaults;
    g.command_tau_s[1] = 0.2f;
    CHECK(!gs_valid(&p, &g));
    g.options |= JAXAUV_OPTION_COMMAND_FILTER;
    CHECK(gs_valid(&p, &g));
    g.command_tau_s[3] = 61.0f; /* beyond the link's 60 s */
    CHECK(!gs_valid(&p, &g));
    g.command_tau_s[3] = -1.0f;
    CHECK(!gs_valid(&p, &g));
    g.command_tau_s[3] = 0.0f; /* 0: pass-through, valid */
    CHECK(gs_valid(&p, &g));
    memset(&c, 0, sizeof c);
    gs_apply(&g, &c);
    CHECK(c.command_filter == 1 && c.command_tau[1] == 0.2f && c.command_tau[0] == 0.0f);
    gs_from_params(&c, &back);
    CHECK(gs_crc(&back) == gs_crc(&g) && gs_crc(&g) != gs_crc(&p.defaults));
    /* and survive the flash block */
    s.gains = g;
    s.crc = gs_crc(&g);
    gs_encode(&s, block);
    gs_init(&p, &t, block);
    CHECK(t.saved && t.crc == s.crc && t.gains.command_tau_s[1] == 0.2f
          && (t.gains.options & JAXAUV_OPTION_COMMAND_FILTER));
    /* the rate axes: allowed ones with derivative on measurement, into pid.rate and back, through the block */
    p.rate_axes_allowed = JAXAUV_RATE_AXIS_PITCH | JAXAUV_RATE_AXIS_YAW; /* as with the raw estimator */
    g = p.defaults;
    g.rate_axes = JAXAUV_RATE_AXIS_YAW;
    CHECK(gs_valid(&p, &g));
    g.rate_axes = JAXAUV_RATE_AXIS_SWAY; /* no Kalman velocity */
    CHECK(!gs_valid(&p, &g));
    p.rate_axes_allowed = JAXAUV_RATE_AXIS_SWAY | JAXAUV_RATE_AXIS_HEAVE | JAXAUV_RATE_AXIS_PITCH | JAXAUV_RATE_AXIS_YAW;
    g.rate_axes = 1u; /* surge has no measured rate: never allowed */
    CHECK(!gs_valid(&p, &g));
    g.rate_axes = JAXAUV_RATE_AXIS_SWAY | JAXAUV_RATE_AXIS_YAW;
    CHECK(gs_valid(&p, &g));
    g.options &= (uint8_t)~JAXAUV_OPTION_DERIVATIVE_ON_MEASUREMENT; /* a rate is the measurement's derivative */
    CHECK(!gs_valid(&p, &g));
    g.options |= JAXAUV_OPTION_DERIVATIVE_ON_MEASUREMENT;
    memset(&c, 0, sizeof c);
    gs_apply(&g, &c);
    CHECK(!c.pid.rate[0] && c.pid.rate[1] && !c.pid.rate[2] && !c.pid.rate[3] && c.pid.rate[4]);
    gs_from_params(&c, &back);
    CHECK(back.rate_axes == g.rate_axes && gs_crc(&back) == gs_crc(&g));
    s.gains = g;
    s.crc = gs_crc(&g);
    gs_encode(&s, block);
    gs_init(&p, &t, block);
    CHECK(t.saved && t.gains.rate_axes == g.rate_axes);
    p.rate_axes_allowed = JAXAUV_RATE_AXIS_PITCH | JAXAUV_RATE_AXIS_YAW; /* a raw-estimator build: the defaults */
    gs_init(&p, &t, block);
    CHECK(!t.saved && t.gains.rate_axes == 0);
    /* a block of the previous layout (version 2, no rate axes) is refused, not migrated: the defaults */
    jaxauv_put_u16(block + 4, 2u);
    jaxauv_put_u16(block + GS_BLOCK_SIZE - 2u, jaxauv_crc16(0xFFFFu, block, GS_BLOCK_SIZE - 2u));
    gs_init(&p, &t, block);
    CHECK(!t.saved && t.crc == gs_crc(&p.defaults));
}

/* the controller's command low-pass on one axis, against the recurrence written out (host float32) */
static void test_command_filter(void)
{
    ctl_params_t p;
    memset(&p, 0, sizeof p);
    for (int i = 0; i < FW_AXES; i++) {
        p.pid.P[i] = 1.0f; p.pid.N[i] = 10.0f; p.pid.output_limit[i] = 1.0f; p.pid.angular[i] = i == 4;
        p.command_tau[i] = 0.1f * (float)(i + 1);
    }
    p.pid.period = 0.1f;
    p.max_flow = 1.0f;
    for (int r = 0; r < FW_ROWS; r++) p.table[r][r % FW_PUMPS] = 1.0f;
    p.command_filter = 1;
    p.command_tau[2] = 0.0f; /* pass-through */
    ctl_state_t s, raw;
    controller_init(&p, &s, NULL);
    ctl_params_t q = p;
    q.command_filter = 0;
    controller_init(&q, &raw, NULL);
    p.pid.P[4] = q.pid.P[4] = 4.0f; /* yaw saturates: u = +-1, the a limit shortcut */
    ctl_in_t in = {{0.5f, -0.25f, 0.125f, 0.0f, 0.75f}, {0}, {0}};
    ctl_out_t out;
    float c[FW_AXES] = {0};
    int exact = 1, unchanged = 0, saturated = 0, lagged = 0;
    for (int k = 0; k < 400; k++) {
        if (k == 200) { in.setpoint[0] = -0.3f; in.setpoint[4] = -0.75f; }
        float before_step[FW_AXES];
        memcpy(before_step, s.command, sizeof before_step);
        controller_step(&p, &s, &in, &out);
        controller_step(&q, &raw, &in, &out);
        for (int i = 0; i < FW_AXES; i++) {
            volatile float a = 0.1f / (p.command_tau[i] + 0.1f), b = 1.0f - a;
            volatile float now = a * raw.command[i], before = b * c[i];
            c[i] = now + before;
            exact &= memcmp(&c[i], &s.command[i], sizeof c[i]) == 0;
            unchanged += memcmp(&before_step[i], &s.command[i], sizeof c[i]) == 0; /* the memo's hits */
            saturated += i == 4 && (raw.command[i] == 1.0f || raw.command[i] == -1.0f);
            /* the first step moves a filtered axis a fraction a of the way: below u in magnitude */
            if (k == 0 && i != 2) lagged += fabsf(s.command[i]) < fabsf(raw.command[i]);
        }
    }
    CHECK(exact);
    CHECK(unchanged > 500 && saturated > 300);
    CHECK(s.command[2] == raw.command[2]); /* tau = 0 passes u through */
    CHECK(lagged == 3); /* surge, sway and yaw: pitch's u is 0 */
    /* a NaN measurement holds the filtered command */
    float held = s.command[1];
    in.measurement[1] = NAN;
    controller_step(&p, &s, &in, &out);
    CHECK(s.command[1] == held && s.faults == 1);
}

static void test_framing(void)
{
    /* the table CRC is the generated header's recurrence, on the check string and on random data */
    CHECK(proto_crc16(0xFFFFu, (const uint8_t *)"123456789", 9) == 0x6F91u);
    uint8_t bytes[300];
    srand(7);
    for (size_t i = 0; i < sizeof bytes; i++) bytes[i] = (uint8_t)rand();
    int bad_crc = 0;
    for (size_t n = 0; n <= sizeof bytes; n += 13)
        bad_crc += proto_crc16((uint16_t)n, bytes, n) != jaxauv_crc16((uint16_t)n, bytes, (uint32_t)n);
    CHECK(bad_crc == 0);
    proto_params_t pp = {JAXAUV_PROTOCOL_VERSION};
    proto_state_t rx;
    proto_init(&pp, &rx);
    jaxauv_setpoint_t sp = {0, {0.1f, 0.0f, -0.2f, 0.3f, 0.0f}};
    uint8_t payload[JAXAUV_MSG_SETPOINT_LEN], out[JAXAUV_MAX_ENCODED];
    jaxauv_setpoint_pack(&sp, payload);
    size_t n = proto_encode(JAXAUV_MSG_SETPOINT_ID, 513, payload, sizeof payload, out);
    CHECK(n > sizeof payload && out[n - 1] == 0);
    for (size_t i = 0; i + 1 < n; i++) CHECK(out[i] != 0);
    proto_frame_t f;
    int got = 0;
    for (size_t i = 0; i < n; i++) got += proto_step(&pp, &rx, &out[i], &f);
    CHECK(got == 1 && f.msg_id == JAXAUV_MSG_SETPOINT_ID && f.seq == 513 && rx.accepted == 1);
    jaxauv_setpoint_t back;
    jaxauv_setpoint_unpack(f.payload, f.seq, &back);
    CHECK(back.setpoint[2] == -0.2f);
    out[3] ^= 0x40; /* a corrupted byte: the CRC refuses it */
    got = 0;
    for (size_t i = 0; i < n; i++) got += proto_step(&pp, &rx, &out[i], &f);
    CHECK(got == 0 && rx.rejected == 1);
    uint8_t junk[300];
    memset(junk, 0x55, sizeof junk); /* longer than any frame, then a delimiter */
    for (size_t i = 0; i < sizeof junk; i++) CHECK(proto_step(&pp, &rx, &junk[i], &f) == 0);
    uint8_t zero = 0;
    CHECK(proto_step(&pp, &rx, &zero, &f) == 0 && rx.rejected == 2);
}

static int same_bits(float a, float b) { return fw_bits(a) == fw_bits(b); }

/* wrap_angle and sincos's reduction without the small-argument shortcuts of fw_math.h */
static float wrap_ref(float a)
{
    float k = fw_roundevenf(a * 0x1.45f306p-3f);
    float r = fw_reduce(a, k, 0x1.92p+2f, 0x1.fb4p-10f, 0x1.4442d2p-22f);
    return fw_gt(r, FW_PI_F) ? r - FW_TWO_PI_F : (fw_lt(r, -FW_PI_F) ? r + FW_TWO_PI_F : r);
}

static float sincos_reduce_ref(float x, int *q)
{
    float k = fw_roundevenf(x * 0x1.45f306p-1f);
    *q = fw_isfinite(k) ? ((int)k & 3) : 0;
    return fw_reduce(x, k, 0x1.92p+0f, 0x1.fb4p-12f, 0x1.4442d2p-24f);
}

/* the shortcuts leave every bit: around their bounds, on both signs, zeros */
/* the unpacked multiply and add against the hardware's float32 (round to nearest even), and the
 * unpacked sincos polynomials against the float ones */
static uint64_t rng_state = 88172645463325252ull;
static uint32_t rng(void)
{
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (uint32_t)rng_state;
}

static void test_unpacked_arithmetic(void)
{
    long bad = 0, fast = 0;
    for (long i = 0; i < 4000000; i++) {
        uint32_t ua = rng(), ub = rng();
        /* exponents close together half of the time, near cancellations an eighth */
        if (i & 1) ub = (ub & 0x807fffffu) | (((((ua >> 23) & 0xffu) + (rng() % 60u) - 30u) & 0xffu) << 23);
        if ((i & 7) == 3) ub = (ua & 0xfffff000u) | (rng() & 0xfffu) | ((rng() & 1u) << 31);
        float a = fw_from_bits(ua), b = fw_from_bits(ub);
        float m = fw_test_mul(a, b), s = fw_test_add(a, b);
        if (!fw_isnan(m)) { fast++; bad += !same_bits(m, a * b); }
        if (!fw_isnan(s)) { fast++; bad += !same_bits(s, a + b); }
    }
    CHECK(bad == 0 && fast > 5000000);
    long bad_poly = 0;
    for (uint32_t u = 0x30800000u; u <= 0x3f490fdbu; u += 251u) /* 2^-30 .. pi/4 */
        for (uint32_t sign = 0; sign < 2u; sign++) {
            float r = fw_from_bits(u | (sign << 31)), s0, c0, s1, c1;
            fw_sincos_poly(r, r * r, &s0, &c0);
            fw_sincos_poly_float(r, r * r, &s1, &c1);
            bad_poly += !same_bits(s0, s1) + !same_bits(c0, c1);
        }
    float s0, c0, s1, c1;
    const float odd[] = {0.0f, -0.0f, 1e-30f, 1e-45f, NAN, INFINITY};
    for (size_t i = 0; i < sizeof odd / sizeof odd[0]; i++) {
        fw_sincos_poly(odd[i], odd[i] * odd[i], &s0, &c0);
        fw_sincos_poly_float(odd[i], odd[i] * odd[i], &s1, &c1);
        bad_poly += !same_bits(s0, s1) + !same_bits(c0, c1);
    }
    CHECK(bad_poly == 0);
}

/* the triangle on unpacked floats against the float path: random ranges and attitudes, the default
 * scenario's beams (x = 0 mounts), a beam a hair off the others' line and equal ranges among them */
static void test_unpacked_triangle(void)
{
    est_params_t p;
    memset(&p, 0, sizeof p);
    const float angles[FW_SONARS] = {0x1.921fb6p+0f, 0x1.f6a7a2p+1f, 0x1.5fdbbep+2f};
    const float mounts[3 * FW_SONARS] = {0.0f, 0x1.c3d09ep-59f, -0x1.99999ap-5f, 0.0f, -0x1.21a186p-5f,
                                         0x1.21a186p-5f, -0.0f, 0x1.21a186p-5f, 0x1.21a186p-5f};
    memcpy(p.angles, angles, sizeof angles);
    memcpy(p.mounts, mounts, sizeof mounts);
    p.min_range = 0.02f;
    p.max_range = 2.0f;
    p.min_quality = 0.05f;
    p.kalman_period = 0.1f;
    est_state_t s;
    memset(&s, 0, sizeof s);
    est_refresh(&p, &s);
    long bad = 0, answered = 0, fixes = 0, n = 200000;
    for (long i = 0; i < n; i++) {
        float r[FW_SONARS], att[3], o0[2] = {0}, o1[2] = {0};
        for (int j = 0; j < FW_SONARS; j++) r[j] = 0.02f + 0.6f * (float)(rng() & 0xffffffu) / 16777216.0f;
        if ((i & 15) == 1) r[1] = r[0];
        if ((i & 15) == 2) r[2] = r[1] = r[0];
        for (int k = 0; k < 3; k++) att[k] = ((float)(rng() & 0xffffffu) / 16777216.0f - 0.5f) * (k == 2 ? 6.0f : 1.0f);
        if ((i & 7) == 3) att[0] = att[1] = att[2] = 0.0f; /* zero rotation entries */
        float q0, q1;
        int took, k0 = est_test_triangulate(&p, &s, r, att, 1, o0, &took, &q0);
        int k1 = est_test_triangulate(&p, &s, r, att, 0, o1, &took, &q1);
        answered += took;
        fixes += k0;
        bad += k0 != k1 || !same_bits(q0, q1) || (k0 && (!same_bits(o0[0], o1[0]) || !same_bits(o0[1], o1[1])));
    }
    printf("unit: unpacked triangle: %ld of %ld answered unpacked, %ld fixes, %ld differences\n", answered, n, fixes, bad);
    CHECK(bad == 0 && answered > n / 2 && fixes > n / 4 && answered < n);
}

static void test_angle_shortcuts(void)
{
    int bad = 0;
    for (int i = -40000; i <= 40000; i++) {
        float a = (float)i * 1e-4f;                                          /* [-4, 4] */
        float b = fw_from_bits(0x40400000u + (uint32_t)(i % 64)) * (i < 0 ? -1.0f : 1.0f); /* about 3 */
        float c = fw_from_bits(0x3f47ae14u + (uint32_t)(i % 64) - 32u) * (i < 0 ? -1.0f : 1.0f); /* about 0.78 */
        const float xs[3] = {a, b, c};
        for (int k = 0; k < 3; k++) {
            bad += !same_bits(fw_wrap_angle(xs[k]), wrap_ref(xs[k]));
            int q;
            float r = sincos_reduce_ref(xs[k], &q), s0, c0, s1, c1;
            fw_sincos(xs[k], &s0, &c0);
            /* the polynomial at r, in quadrant q: sincos of r itself (|r| <= pi/4 takes q = 0) */
            fw_sincos(r, &s1, &c1);
            float s = q == 0 ? s1 : q == 1 ? c1 : q == 2 ? -s1 : -c1, co = q == 0 ? c1 : q == 1 ? -s1 : q == 2 ? -c1 : s1;
            bad += !same_bits(s0, s) + !same_bits(c0, co);
        }
    }
    CHECK(bad == 0);
    float s, c;
    fw_sincos(-0.0f, &s, &c);
    CHECK(same_bits(s, 0.0f) && same_bits(c, 1.0f) && same_bits(fw_wrap_angle(-0.0f), 0.0f));
}

/* the bit-level helpers against the C library (round-to-nearest-even is the default mode) */
static void test_math(void)
{
    const float edge[] = {0.0f, -0.0f, 0.5f, -0.5f, 1.5f, -1.5f, 2.5f, 0.49999997f, 0.50000006f, 8388607.5f,
                          4194303.5f, 8388608.0f, -8388609.0f, 1e30f, -3.5f, 1.0f / 0.0f};
    for (size_t i = 0; i < sizeof edge / sizeof edge[0]; i++) CHECK(same_bits(fw_roundevenf(edge[i]), nearbyintf(edge[i])));
    srand(1);
    int bad_round = 0, bad_cmp = 0;
    for (int i = 0; i < 200000; i++) {
        uint32_t u = ((uint32_t)rand() << 17) ^ (uint32_t)rand();
        float x = fw_from_bits(u), y = fw_from_bits(u ^ (uint32_t)rand());
        if (!fw_isnan(x) && !same_bits(fw_roundevenf(x), nearbyintf(x))) bad_round++;
        if (fw_lt(x, y) != (x < y) || fw_le(x, y) != (x <= y) || fw_eq(x, y) != (x == y)) bad_cmp++;
        float a = (float)rand() / (float)RAND_MAX * 8.0f - 4.0f;
        if (!same_bits(fw_roundevenf(a), nearbyintf(a))) bad_round++;
    }
    CHECK(bad_round == 0);
    CHECK(bad_cmp == 0);
    CHECK(fw_eq(0.0f, -0.0f) && !fw_lt(-0.0f, 0.0f) && !fw_eq(NAN, NAN) && !fw_lt(NAN, 1.0f));
    CHECK(same_bits(fw_wrap_angle(-0.0f), 0.0f));  /* (-0 - (-0) k 2 pi) is +0, as in JAX */
    CHECK(fw_wrap_angle(7.0f) > 0.71f && fw_wrap_angle(7.0f) < 0.72f && fw_wrap_angle(-3.2f) > 3.0f);
    /* fw_sqrtf: every float in [1, 4) (each mantissa, both exponent parities), each exponent on a
     * spread of mantissas, and the library's cases */
    uint32_t bad_sqrt = 0;
    for (uint32_t u = 0x3f800000u; u < 0x40800000u; u++)
        bad_sqrt += !same_bits(fw_sqrtf(fw_from_bits(u)), sqrtf(fw_from_bits(u)));
    for (uint32_t e = 0; e < 256u; e++)
        for (uint32_t k = 0; k < 4096u; k++) {
            uint32_t u = (e << 23) | ((k * 2053u) & 0x7fffffu) | (k == 4095u ? 0x7fffffu : 0u);
            float y = fw_from_bits(u), z = fw_from_bits(u | 0x80000000u);
            bad_sqrt += !same_bits(fw_sqrtf(y), sqrtf(y)) + !same_bits(fw_sqrtf(z), sqrtf(z));
        }
    CHECK(bad_sqrt == 0);
    CHECK(same_bits(fw_sqrtf(-0.0f), -0.0f) && same_bits(fw_sqrtf(0.0f), 0.0f) && fw_sqrtf(1.0f / 0.0f) > 1e38f);
    CHECK(same_bits(fw_sqrtf(0x1.fffffep+127f), sqrtf(0x1.fffffep+127f)) && same_bits(fw_sqrtf(0x1p-126f), 0x1p-63f));
    float s, c;
    fw_sincos(2.0f, &s, &c);
    CHECK(fabsf(s - sinf(2.0f)) < 2e-7f && fabsf(c - cosf(2.0f)) < 2e-7f);
}

int main(void)
{
    test_math();
    test_angle_shortcuts();
    test_unpacked_arithmetic();
    test_unpacked_triangle();
    test_failsafe();
    test_gains_store();
    test_command_filter();
    test_framing();
    printf("unit: %d checks, %d failed\n", checks, failed);
    /* a frame for the Python decoder: ACTUATORS seq 77 */
    jaxauv_actuators_t a = {0, 1, JAXAUV_STATE_ARMED, {0.0f, 0.25f, 0.5f, 1.0f, 0.0f, 0.125f, 0.75f},
                            {0.5f, -0.25f, 0.125f, 0.0625f, -3.0f}, 3};
    uint8_t p[JAXAUV_MSG_ACTUATORS_LEN], out[JAXAUV_MAX_ENCODED];
    jaxauv_actuators_pack(&a, p);
    size_t n = proto_encode(JAXAUV_MSG_ACTUATORS_ID, 77, p, sizeof p, out);
    printf("frame:");
    for (size_t i = 0; i < n; i++) printf("%02x", out[i]);
    printf("\n");
    return failed != 0;
}
