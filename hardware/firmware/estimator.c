#include "estimator.h"
#include "fw_math.h"
#include "fw_profile.h"

#define MAD_TO_SIGMA 0x1.7b8bacp+0f /* float32(1.4826) */
#define TWO_SQRT3 0x1.bb67aep+1f    /* float32(2 sqrt 3) */

/* R = Rz(psi) Ry(theta) Rx(phi) from (cf, sf, ct, st, cp, sp), its y and z rows formed once, as
 * jaxauv.dynamics._body_to_earth groups them: sp ct x + (cp cf + sf st sp) y + (st sp cf - cp sf) z
 * and -st x + ct sf y + ct cf z.  Each row entry is the same product either way, so this is exact. */
typedef struct { float cf, sf, ct, st, cp, sp; float y0, y1, y2, z0, z1, z2; } trig_t;

FW_RAMFUNC static trig_t trig(const float a[3])
{
    trig_t t;
    fw_sincos(a[0], &t.sf, &t.cf);
    fw_sincos(a[1], &t.st, &t.ct);
    fw_sincos(a[2], &t.sp, &t.cp);
    t.y0 = t.sp * t.ct;
    t.y1 = t.cp * t.cf + t.sf * t.st * t.sp;
    t.y2 = t.st * t.sp * t.cf - t.cp * t.sf;
    t.z0 = -t.st;
    t.z1 = t.ct * t.sf;
    t.z2 = t.ct * t.cf;
    return t;
}

FW_RAMFUNC static void body_to_earth_yz(const trig_t *c, float x, float y, float z, float *ey, float *ez)
{
    *ey = (c->y0 * x + c->y1 * y) + c->y2 * z;
    *ez = (c->z0 * x + c->z1 * y) + c->z2 * z;
}

void est_init(const est_params_t *p, est_state_t *s, const est_start_t *st)
{
    (void)p;
    for (int w = 0; w < FW_HAMPEL_WINDOW; w++)
        for (int j = 0; j < FW_SONARS; j++) s->hampel_values[w][j] = st->ranges[j];
    for (int j = 0; j < FW_SONARS; j++) {
        s->hampel_last[j] = st->ranges[j];
        s->hampel_accepted[j] = 0;
    }
    for (int a = 0; a < 2; a++) {
        s->kalman_mean[a][0] = st->position[a];
        s->kalman_mean[a][1] = st->velocity[a];
        s->kalman_cov[a][0][0] = st->position_std * st->position_std;
        s->kalman_cov[a][0][1] = 0.0f;
        s->kalman_cov[a][1][0] = 0.0f;
        s->kalman_cov[a][1][1] = st->velocity_std * st->velocity_std;
        s->fix[a] = st->position[a];
        s->estimate[a] = st->position[a];
    }
    for (int i = 0; i < 3; i++) {
        s->attitude[i] = st->attitude[i];
        s->attitude0[i] = st->attitude[i];
    }
    s->tick = 0;
    est_refresh(p, s);
}

void est_refresh(const est_params_t *p, est_state_t *s)
{
    for (int j = 0; j < FW_SONARS; j++) fw_sincos(p->angles[j], &s->beam_sin[j], &s->beam_cos[j]);
    for (int i = 0; i < 2; i++) fw_sincos(s->attitude[i], &s->att_sin[i], &s->att_cos[i]);
    float T = p->kalman_period;
    for (int i = 0; i < 2; i++) {
        float q2 = p->kalman_q[i] * p->kalman_q[i];
        s->k_r2[i] = p->kalman_r[i] * p->kalman_r[i];
        s->k_2t[i] = 2.0f * T;
        s->k_tt[i] = T * T;
        s->k_htt[i] = 0.5f * T * T;
        s->k_q3[i] = q2 * (T * (T * T)) / 3.0f;
        s->k_q2[i] = q2 * (T * T) / 2.0f;
        s->k_qt[i] = q2 * T;
    }
    s->hampel_k = p->hampel_n_sigma * MAD_TO_SIGMA;
    s->kalman_axes_alike = fw_bits(s->k_r2[0]) == fw_bits(s->k_r2[1]) && fw_bits(s->k_q3[0]) == fw_bits(s->k_q3[1])
                           && fw_bits(s->k_q2[0]) == fw_bits(s->k_q2[1]) && fw_bits(s->k_qt[0]) == fw_bits(s->k_qt[1]);
}

/* median of 7 values >= +0 (window ranges pass the gate, deviations are absolute values).
 * min/max are exact, so any network gives JAX's value: this is the filter's own merge network for 7,
 * less the comparators the middle output does not depend on (14 of 16; checked on all 5040 orders
 * of seven distinct values when written).  Non-negative floats order as their bit patterns, which
 * the M3 compares without soft-float calls. */
#define CSWAP(i, j) do { uint32_t lo_ = a[i] < a[j] ? a[i] : a[j]; a[j] ^= a[i] ^ lo_; a[i] = lo_; } while (0)
FW_RAMFUNC static float median7(const float v[FW_HAMPEL_WINDOW])
{
    uint32_t a[FW_HAMPEL_WINDOW];
    for (int i = 0; i < FW_HAMPEL_WINDOW; i++) a[i] = fw_bits(v[i]);
    CSWAP(0, 1); CSWAP(2, 3); CSWAP(4, 5); CSWAP(0, 2); CSWAP(1, 3); CSWAP(4, 6); CSWAP(1, 2);
    CSWAP(5, 6); CSWAP(0, 4); CSWAP(1, 5); CSWAP(2, 6); CSWAP(2, 4); CSWAP(3, 5); CSWAP(3, 4);
    return fw_from_bits(a[3]);
}
#undef CSWAP

FW_RAMFUNC static void attitude_step(const est_params_t *p, est_state_t *s, float att[3], const float rates[3])
{
    float s_phi = s->att_sin[0], c_phi = s->att_cos[0], s_th = s->att_sin[1], c_th = s->att_cos[1];
    float pr = rates[0], q = rates[1], r = rates[2];
    float lateral = q * s_phi + r * c_phi;
    if (fw_lt(fw_absf(c_th), 0x1.0624dep-10f)) c_th = fw_lt(c_th, 0.0f) ? -0x1.0624dep-10f : 0x1.0624dep-10f;
    float ts = p->attitude_period, k = p->attitude_gain;
    float pred[3] = {s->attitude[0] + ts * (pr + lateral * s_th / c_th),
                     s->attitude[1] + ts * (q * c_phi - r * s_phi),
                     s->attitude[2] + ts * lateral / c_th};
    for (int i = 0; i < 3; i++) att[i] = pred[i] + k * fw_wrap_angle(att[i] - pred[i]);
    att[2] = fw_wrap_angle(att[2]);
    for (int i = 0; i < 3; i++) s->attitude[i] = att[i];
}

#ifdef FW_UNIT_TESTS
static int no_unpacked;     /* make unit: the float path alone, to compare with */
static float last_quality; /* and the quality either path formed */
#define TEST_QUALITY(q) (last_quality = (q))
#else
#define no_unpacked 0
#define TEST_QUALITY(q) ((void)0)
#endif

/* The triangle of triangulate below on unpacked floats, for beams mounted at x = 0 (its shortcut): the
 * same operations on the same operands in the same order, each rounded as IEEE does (fw_mul_u,
 * fw_add_u; a - b is a + (-b), exact negation), the two divisions in floats.  -1 sends the caller to
 * the float operations: some operand or result is not a normal float (a zero, a subnormal, an
 * overflow), which that path handles; 0 and 1 are triangulate's answer. */
typedef fw_unpacked_t u_t;
FW_INLINE u_t u_neg(u_t a) { a.sign ^= 1u; return a; }
#define U_LOAD(dst, x) do { if (!fw_unpack((x), &(dst))) return -1; } while (0)
#define U_MUL(o, a, b) do { if (!fw_mul_u(&(a), &(b), &(o))) return -1; } while (0)
#define U_ADD(o, a, b) do { if (!fw_add_u(&(a), &(b), &(o))) return -1; } while (0)
#define U_SUB(o, a, b) do { u_t nb_ = u_neg(b); U_ADD(o, a, nb_); } while (0)
FW_RAMFUNC static int triangle_u(const est_params_t *p, const est_state_t *s, const float ranges[FW_SONARS],
                                 const trig_t *c, float offset[2])
{
    u_t y1, y2, z1, z2, py[FW_SONARS], pz[FW_SONARS];
    U_LOAD(y1, c->y1); U_LOAD(y2, c->y2); U_LOAD(z1, c->z1); U_LOAD(z2, c->z2);
    for (int j = 0; j < FW_SONARS; j++) {
        u_t r, bc, bs, my, mz, t, by, bz, vy, vz;
        U_LOAD(r, ranges[j]); U_LOAD(bc, s->beam_cos[j]); U_LOAD(bs, s->beam_sin[j]);
        U_LOAD(my, p->mounts[3 * j + 1]); U_LOAD(mz, p->mounts[3 * j + 2]);
        U_MUL(t, r, bc); U_ADD(by, my, t);          /* by = my + r cos */
        bs = u_neg(bs);
        U_MUL(t, r, bs); U_ADD(bz, mz, t);          /* bz = mz + r (-sin) */
        U_MUL(vy, y1, by); U_MUL(vz, z1, by);       /* normal, so not zeros: +-0 (0 mx) + v = v */
        U_MUL(t, y2, bz); U_ADD(py[j], vy, t);
        U_MUL(t, z2, bz); U_ADD(pz[j], vz, t);
    }
    u_t b0, b1, c0, c1, d0, d1, t0, t1, t2, t3, sides2, cross;
    U_SUB(b0, py[1], py[0]); U_SUB(b1, pz[1], pz[0]);
    U_SUB(c0, py[2], py[0]); U_SUB(c1, pz[2], pz[0]);
    U_SUB(d0, c0, b0); U_SUB(d1, c1, b1);
    U_MUL(t0, b0, b0); U_MUL(t1, b1, b1); U_ADD(t2, t0, t1);
    U_MUL(t0, c0, c0); U_MUL(t1, c1, c1); U_ADD(t3, t0, t1);
    U_ADD(sides2, t2, t3);
    U_MUL(t0, d0, d0); U_MUL(t1, d1, d1); U_ADD(t2, t0, t1);
    U_ADD(sides2, sides2, t2);                      /* > 0: a normal square sum */
    U_MUL(t0, b0, c1); U_MUL(t1, b1, c0); U_SUB(cross, t0, t1);
    u_t k, two, num, den;
    U_LOAD(k, TWO_SQRT3);
    u_t across = cross;
    across.sign = 0u;
    U_MUL(t0, k, across);
    float quality = fw_pack(&t0) / fw_pack(&sides2);
    TEST_QUALITY(quality);
    if (!fw_ge(quality, p->min_quality)) return 0;
    U_MUL(t0, c0, d0); U_MUL(t1, c1, d1); U_ADD(num, t0, t1);   /* c0 (c0 - b0) + c1 (c1 - b1) */
    U_LOAD(two, 2.0f);
    U_MUL(den, two, cross);
    float l1f = fw_pack(&num) / fw_pack(&den);
    /* the fix's last four operations: unpacked when l1 is normal, else in floats on the same values */
    u_t l1, half, hb0, hb1, ey, ez, cy, cz;
    if (fw_unpack(l1f, &l1)) {
        U_LOAD(half, 0.5f);
        U_MUL(hb0, half, b0); U_ADD(ey, py[0], hb0);
        U_MUL(hb1, half, b1); U_ADD(ez, pz[0], hb1);
        u_t nb1 = u_neg(b1);
        U_MUL(t0, l1, nb1); U_ADD(cy, ey, t0);
        U_MUL(t1, l1, b0); U_ADD(cz, ez, t1);
        offset[0] = -fw_pack(&cy);
        offset[1] = -fw_pack(&cz);
    } else {
        float fb0 = fw_pack(&b0), fb1 = fw_pack(&b1);
        offset[0] = -((fw_pack(&py[0]) + 0.5f * fb0) + l1f * (-fb1));
        offset[1] = -((fw_pack(&pz[0]) + 0.5f * fb1) + l1f * fb0);
    }
    return 1;
}
#undef U_LOAD
#undef U_MUL
#undef U_ADD
#undef U_SUB

/* triangulate, three beams: circumcentre of the wall points rotated into earth axes */
FW_RAMFUNC static int triangulate(const est_params_t *p, const est_state_t *s, const float ranges[FW_SONARS],
                       const uint8_t ok[FW_SONARS], const trig_t *c, float offset[2])
{
    /* a fix needs all three beams: without one the caller keeps the previous fix, and nothing else
     * reads the triangle (JAX forms it with a stand-in range of 1 m, and discards it) */
    for (int j = 0; j < FW_SONARS; j++) {
        float x = ranges[j];
        if (!(fw_isfinite(x) && fw_ge(x, p->min_range) && fw_le(x, p->max_range) && ok[j])) return 0;
    }
    if (!no_unpacked && fw_isfinite(c->y0) && fw_isfinite(c->z0) && ((fw_bits(p->mounts[0]) | fw_bits(p->mounts[3])
                                                      | fw_bits(p->mounts[6])) << 1) == 0) {
        int k = triangle_u(p, s, ranges, c, offset);
        if (k >= 0) return k;
    }
    float py[FW_SONARS], pz[FW_SONARS];
    for (int j = 0; j < FW_SONARS; j++) {
        float r = ranges[j];
        float by = p->mounts[3 * j + 1] + r * s->beam_cos[j];
        float bz = p->mounts[3 * j + 2] + r * (-s->beam_sin[j]);
        float mx = p->mounts[3 * j];
        if ((fw_bits(mx) << 1) == 0 && fw_isfinite(c->y0) && fw_isfinite(c->z0)) {
            /* a beam at x = 0: r0 0 is a zero, and +-0 + v = v for v != 0 */
            float vy = c->y1 * by, vz = c->z1 * by;
            py[j] = (fw_bits(vy) << 1) ? vy + c->y2 * bz : (c->y0 * mx + vy) + c->y2 * bz;
            pz[j] = (fw_bits(vz) << 1) ? vz + c->z2 * bz : (c->z0 * mx + vz) + c->z2 * bz;
        } else {
            body_to_earth_yz(c, mx, by, bz, &py[j], &pz[j]);
        }
    }
    float b0 = py[1] - py[0], b1 = pz[1] - pz[0];
    float c0 = py[2] - py[0], c1 = pz[2] - pz[0];
    float d0 = c0 - b0, d1 = c1 - b1;
    float sides2 = ((b0 * b0 + b1 * b1) + (c0 * c0 + c1 * c1)) + (d0 * d0 + d1 * d1);
    float cross = b0 * c1 - b1 * c0;
    float quality = TWO_SQRT3 * fw_absf(cross) / (fw_gt(sides2, 0.0f) ? sides2 : 1.0f);
    TEST_QUALITY(quality);
    if (!fw_ge(quality, p->min_quality)) return 0;
    float l1 = (c0 * (c0 - b0) + c1 * (c1 - b1)) / (2.0f * cross);
    float cy = (py[0] + 0.5f * b0) + l1 * (-b1);
    float cz = (pz[0] + 0.5f * b1) + l1 * b0;
    offset[0] = -cy;
    offset[1] = -cz;
    return 1;
}

#ifdef FW_UNIT_TESTS
int est_test_triangulate(const est_params_t *p, const est_state_t *s, const float ranges[FW_SONARS],
                         const float att[3], int unpacked, float offset[2], int *unpacked_answered,
                         float *quality)
{
    static const uint8_t ok[FW_SONARS] = {1, 1, 1};
    trig_t c = trig(att);
    float scratch[2];
    *unpacked_answered = triangle_u(p, s, ranges, &c, scratch) >= 0;
    no_unpacked = !unpacked;
    int k = triangulate(p, s, ranges, ok, &c, offset);
    no_unpacked = 0;
    *quality = last_quality;
    return k;
}
#endif

/* |x| < 2^127: x + x is exact and finite, and 0.5 (x + x) is x (zeros and subnormals too) */
FW_RAMFUNC static inline int fw_doubles_exactly(float x) { return (fw_bits(x) & 0x7f800000u) < 0x7f000000u; }

/* Without a fix JAX still computes x + 0 (z - x0) and P - 0 P, and v - (+-0) = v for a finite v that
 * is not a zero (for v = -0 it could be +0): the hold is exact for such entries.  |z|, |x0| < 2^126
 * keeps z - x0 finite, so the +0 gain times it is a zero. */
FW_RAMFUNC static inline int fw_nonzero_finite(float v) { return (fw_bits(v) << 1) != 0 && fw_isfinite(v); }
FW_RAMFUNC static inline int fw_below_2_126(float v) { return (fw_bits(v) & 0x7f800000u) < 0x7e800000u; }

/* one axis's gain and next prior covariance: a function of its covariance, the fix's validity and the
 * parameters only, so an axis with the same bits as the other takes the other's result */
typedef struct { float g0, g1, P[2][2]; } kalman_cov_t;

FW_RAMFUNC static void kalman_cov(const est_params_t *p, const est_state_t *s, int i, int ok, kalman_cov_t *o)
{
    const float (*P)[2] = s->kalman_cov[i];
    float n00, n01, n10, n11;
    o->g0 = o->g1 = 0.0f;
    if (!ok && fw_nonzero_finite(P[0][0]) && fw_nonzero_finite(P[0][1]) && fw_nonzero_finite(P[1][0])
        && fw_nonzero_finite(P[1][1])) {
        n00 = P[0][0]; n01 = P[0][1]; n10 = P[1][0]; n11 = P[1][1];
    } else {
        /* XLA divides by a broadcast denominator as a multiply by its reciprocal: so does this
         * (without a fix the gain is +0 and the reciprocal unused) */
        if (ok) {
            float inv = 1.0f / (P[0][0] + s->k_r2[i]);
            o->g0 = P[0][0] * inv;
            o->g1 = P[1][0] * inv;
        }
        n00 = P[0][0] - o->g0 * P[0][0]; n01 = P[0][1] - o->g0 * P[0][1];
        n10 = P[1][0] - o->g1 * P[0][0]; n11 = P[1][1] - o->g1 * P[0][1];
    }
    /* the symmetrising 0.5 (n + n) of a diagonal entry is n itself below 2^127 (no overflow) */
    float p00 = fw_doubles_exactly(n00) ? n00 : 0.5f * (n00 + n00), p01 = 0.5f * (n01 + n10);
    float p11 = fw_doubles_exactly(n11) ? n11 : 0.5f * (n11 + n11);
    float T = p->kalman_period;
    o->P[0][0] = ((p00 + s->k_2t[i] * p01) + s->k_tt[i] * p11) + s->k_q3[i];
    o->P[0][1] = (p01 + T * p11) + s->k_q2[i];
    o->P[1][0] = o->P[0][1];
    o->P[1][1] = p11 + s->k_qt[i];
}

FW_RAMFUNC static void kalman_step(const est_params_t *p, est_state_t *s, const float z[2], const float a[2], int ok,
                        float position[2], float velocity[2])
{
    kalman_cov_t cov[2];
    kalman_cov(p, s, 0, ok, &cov[0]);
    /* sway and heave usually share their noise parameters and start, so their covariances stay equal */
    if (s->kalman_axes_alike && memcmp(s->kalman_cov[0], s->kalman_cov[1], sizeof s->kalman_cov[0]) == 0)
        cov[1] = cov[0];
    else
        kalman_cov(p, s, 1, ok, &cov[1]);
    for (int i = 0; i < 2; i++) {
        float *x = s->kalman_mean[i];
        float xp, xv;
        if (!ok && fw_below_2_126(z[i]) && fw_below_2_126(x[0]) && fw_nonzero_finite(x[0])
            && fw_nonzero_finite(x[1])) {
            xp = x[0]; xv = x[1];
        } else {
            float innov = z[i] - x[0];
            xp = x[0] + cov[i].g0 * innov; xv = x[1] + cov[i].g1 * innov;
        }
        position[i] = xp;
        velocity[i] = xv; /* the posterior velocity, before the prediction */
        float T = p->kalman_period;
        x[0] = (xp + T * xv) + s->k_htt[i] * a[i];
        x[1] = xv + T * a[i];
        for (int r = 0; r < 2; r++) {
            s->kalman_cov[i][r][0] = cov[i].P[r][0];
            s->kalman_cov[i][r][1] = cov[i].P[r][1];
        }
    }
}

FW_RAMFUNC void est_step(const est_params_t *p, est_state_t *s, const est_in_t *in, est_out_t *out)
{
    /* the IMU reads relative to its reset: add the declared start back */
    float att[3] = {in->attitude[0] + s->attitude0[0], in->attitude[1] + s->attitude0[1],
                    fw_wrap_angle(in->attitude[2] + s->attitude0[2])};
    if (p->attitude_filter) attitude_step(p, s, att, in->rates);
    FW_MARK(FW_MARK_EST_ATTITUDE);

    int due = p->sonar_every <= 1 || (s->tick % p->sonar_every) == 0;
    /* Hampel: in-range, echoed samples enter the window; a spike far from the median is replaced */
    float values[FW_HAMPEL_WINDOW][FW_SONARS];
    uint8_t accepted[FW_SONARS];
    float last[FW_SONARS];
    for (int j = 0; j < FW_SONARS; j++) {
        float x = in->ranges[j];
        int ok = in->echo[j] && due && fw_ge(x, p->hampel_lower) && fw_le(x, p->hampel_upper);
        float col[FW_HAMPEL_WINDOW], dev[FW_HAMPEL_WINDOW];
        for (int w = 0; w < FW_HAMPEL_WINDOW; w++) {
            float shifted = w + 1 < FW_HAMPEL_WINDOW ? s->hampel_values[w + 1][j] : x;
            col[w] = ok ? shifted : s->hampel_values[w][j];
            values[w][j] = col[w];
        }
        /* a sample that is not ok is not accepted whatever the window says: its medians are not needed */
        accepted[j] = 0;
        if (ok) {
            float med = median7(col);
            /* x - x is +0 for a finite x: the window's repeats of the median (whole millimetres repeat) */
            int finite = fw_isfinite(med);
            for (int w = 0; w < FW_HAMPEL_WINDOW; w++)
                dev[w] = finite && fw_bits(col[w]) == fw_bits(med) ? 0.0f : fw_absf(col[w] - med);
            float mad = median7(dev);
            float threshold = fw_maxf(s->hampel_k * mad, p->hampel_floor); /* (n_sigma 1.4826) mad */
            accepted[j] = (uint8_t)fw_le(fw_absf(x - med), threshold);
        }
        last[j] = accepted[j] ? x : s->hampel_last[j];
    }
    if (due) {
        for (int j = 0; j < FW_SONARS; j++) {
            for (int w = 0; w < FW_HAMPEL_WINDOW; w++) s->hampel_values[w][j] = values[w][j];
            s->hampel_accepted[j] = accepted[j];
            s->hampel_last[j] = last[j];
        }
    }
    uint8_t ok[FW_SONARS];
    for (int j = 0; j < FW_SONARS; j++) ok[j] = s->hampel_accepted[j] && due;
    FW_MARK(FW_MARK_EST_HAMPEL);

    /* one rotation for the triangulation and the acceleration; its roll and pitch are next step's filter input */
    trig_t c = trig(att);
    s->att_sin[0] = c.sf; s->att_cos[0] = c.cf;
    s->att_sin[1] = c.st; s->att_cos[1] = c.ct;
    FW_MARK(FW_MARK_EST_TRIG);
    float offset[2];
    int valid = due && triangulate(p, s, s->hampel_last, ok, &c, offset);
    if (valid) {
        s->fix[0] = offset[0] - p->bias_correction[0];
        s->fix[1] = offset[1] - p->bias_correction[1];
    }
    FW_MARK(FW_MARK_EST_TRIANGULATE);
    float estimate[2];
    const float nan = fw_from_bits(0x7fc00000u); /* JAX's NaN */
    out->rate[0] = nan;
    if (p->estimator == 0) {
        float accel[2];
        body_to_earth_yz(&c, in->accel[0], in->accel[1], in->accel[2], &accel[0], &accel[1]);
        kalman_step(p, s, s->fix, accel, valid, estimate, &out->rate[1]);
    } else {
        estimate[0] = s->fix[0];
        estimate[1] = s->fix[1];
        out->rate[1] = out->rate[2] = nan;
    }
    if (p->euler_rates) {
        /* jaxauv.filters.pitch_yaw_rates at the estimated attitude (its roll and pitch sincos, formed above):
         * q cos(phi) - r sin(phi), (q sin(phi) + r cos(phi)) / guard_cos(cos(theta)), in that order */
        float q = in->rates[1], r = in->rates[2], ct = c.ct;
        if (fw_lt(fw_absf(ct), 0x1.0624dep-10f)) ct = fw_lt(ct, 0.0f) ? -0x1.0624dep-10f : 0x1.0624dep-10f;
        out->rate[3] = q * c.cf - r * c.sf;
        out->rate[4] = (q * c.sf + r * c.cf) / ct;
    } else {
        out->rate[3] = out->rate[4] = nan;
    }
    FW_MARK(FW_MARK_EST_FUSION);
    s->estimate[0] = estimate[0];
    s->estimate[1] = estimate[1];
    out->measurement[0] = in->surge;
    out->measurement[1] = estimate[0];
    out->measurement[2] = estimate[1];
    out->measurement[3] = att[1];
    out->measurement[4] = att[2];
    out->fix[0] = s->fix[0];
    out->fix[1] = s->fix[1];
    out->fix_valid = (uint8_t)valid;
    for (int j = 0; j < FW_SONARS; j++) out->filtered[j] = s->hampel_last[j];
    s->tick++;
}
