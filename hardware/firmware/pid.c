#include "pid.h"
#include "fw_math.h"

void pid_init(const pid_params_t *p, pid_state_t *s, const float *derivative_input)
{
    for (int i = 0; i < FW_AXES; i++) {
        s->integrator[i] = 0.0f;
        s->filter[i] = derivative_input ? derivative_input[i] : 0.0f;
    }
    pid_refresh(p, s);
}

void pid_refresh(const pid_params_t *p, pid_state_t *s)
{
    for (int i = 0; i < FW_AXES; i++) {
        s->dn[i] = p->D[i] * p->N[i];
        s->its[i] = p->I[i] * p->period;
        s->nts[i] = p->N[i] * p->period;
    }
}

FW_RAMFUNC void pid_step(const pid_params_t *p, pid_state_t *s, const pid_in_t *in, pid_out_t *out)
{
    for (int i = 0; i < FW_AXES; i++) {
        float e = in->error[i];
        float diff = in->derivative_input[i] - s->filter[i];
        int wrap = p->angular[i] && !p->rate[i]; /* a rate is not an angle: nothing of a rate axis is wrapped */
        if (wrap) diff = fw_wrap_angle(diff);
        float filter = s->filter[i] + s->nts[i] * diff; /* x_f[k+1], the filtered rate on a rate axis */
        /* (D N) diff, or on a rate axis D x_f[k+1] (jaxauv.pid: D (x_f + N Ts diff), the same filter sum) */
        float d_path = p->rate[i] ? p->D[i] * filter : s->dn[i] * diff;
        float raw = p->form ? p->P[i] * ((e + s->integrator[i]) + d_path)
                            : (p->P[i] * e + s->integrator[i]) + d_path;
        float limit = p->output_limit[i];
        out->u[i] = fw_clipf(raw, -limit, limit);
        if (wrap) filter = fw_wrap_angle(filter);
        s->filter[i] = filter;
        /* I = 0: the integrand is a zero (the error is finite) and x + (+-0) = x for a finite x that
         * is not -0, whatever the anti-windup makes of that zero */
        float xi = s->integrator[i];
        if ((fw_bits(s->its[i]) << 1) == 0 && fw_isfinite(xi) && fw_bits(xi) != 0x80000000u) continue;
        float integrand = s->its[i] * e;
        if (p->anti_windup && fw_gt(fw_absf(raw), limit)) {
            /* saturated; in the ideal form the integrator feeds the output through P */
            float push = p->form ? integrand * p->P[i] : integrand;
            if (fw_eq(fw_signf(push), fw_signf(raw))) integrand = 0.0f;
        }
        s->integrator[i] = xi + integrand;
    }
}
