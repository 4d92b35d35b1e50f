#include "controller.h"
#include "fw_math.h"
#include "fw_profile.h"

#define YAW 4

void controller_init(const ctl_params_t *p, ctl_state_t *s, const float *measurement)
{
    float d0[FW_AXES];
    int use = p->derivative_on_measurement && measurement;
    /* a rate axis's filter holds the filtered rate: 0 at rest */
    for (int i = 0; i < FW_AXES; i++)
        d0[i] = use && !p->pid.rate[i] && fw_isfinite(measurement[i]) ? -measurement[i] : 0.0f;
    pid_init(&p->pid, &s->pid, use ? d0 : 0);
    for (int i = 0; i < FW_AXES; i++) s->command[i] = 0.0f;
    s->faults = 0;
    controller_refresh(p, s);
}

void controller_refresh(const ctl_params_t *p, ctl_state_t *s)
{
    pid_refresh(&p->pid, &s->pid);
    for (int r = 0; r < FW_ROWS; r++)
        for (int j = 0; j < FW_PUMPS; j++) s->table_sq[r][j] = p->table[r][j] * p->table[r][j];
    s->q2 = p->max_flow * p->max_flow;
    s->inv_q2 = 1.0f / s->q2;
    s->finite_q2 = fw_isfinite(s->q2) && fw_isfinite(s->inv_q2);
    /* as the JAX forms them: Ts / (tau + Ts), then 1 - a (a true division: the divisor is not a constant) */
    for (int i = 0; i < FW_AXES; i++) {
        s->command_a[i] = p->pid.period / (p->command_tau[i] + p->pid.period);
        s->command_b[i] = 1.0f - s->command_a[i];
        s->command_al[i] = s->command_a[i] * p->pid.output_limit[i];
        s->memo_valid[i] = 0;
    }
}

FW_RAMFUNC void controller_step(const ctl_params_t *p, ctl_state_t *s, const ctl_in_t *in, ctl_out_t *out)
{
    pid_in_t pin;
    int finite[FW_AXES];
    int bad = 0;
    for (int i = 0; i < FW_AXES; i++) {
        float e = in->setpoint[i] - in->measurement[i];
        if (i == YAW) e = fw_wrap_angle(e);
        /* a rate axis holds on a non-finite rate too (its other entries are never read: surge's is NaN) */
        finite[i] = fw_isfinite(e) && (!p->pid.rate[i] || fw_isfinite(in->rate[i]));
        bad |= !finite[i];
        pin.error[i] = finite[i] ? e : 0.0f;
        float y = p->pid.rate[i] ? in->rate[i] : in->measurement[i];
        pin.derivative_input[i] = p->derivative_on_measurement || p->pid.rate[i] ? (finite[i] ? -y : 0.0f)
                                                                                 : pin.error[i];
    }
    float old_integrator[FW_AXES], old_filter[FW_AXES]; /* (a whole pid_state_t copy is a byte-wise memcpy) */
    for (int i = 0; i < FW_AXES; i++) {
        old_integrator[i] = s->pid.integrator[i];
        old_filter[i] = s->pid.filter[i];
    }
    pid_out_t pout;
    pid_step(&p->pid, &s->pid, &pin, &pout);
    /* the command low-pass, then hold the axes that saw a bad sample (command included) */
    for (int i = 0; i < FW_AXES; i++) {
        if (!finite[i]) {
            s->pid.integrator[i] = old_integrator[i];
            s->pid.filter[i] = old_filter[i];
        } else if (p->command_filter) {
            uint32_t ub = fw_bits(pout.u[i]), cb = fw_bits(s->command[i]);
            if (s->memo_valid[i] && ub == s->memo_u[i] && cb == s->memo_c[i]) {
                s->command[i] = fw_from_bits(s->memo_out[i]); /* the same inputs: the same result */
            } else {
                /* two products, then their sum (no fused multiply-add: -ffp-contract=off, XLA's flags);
                 * a saturated u is +-limit, and a (-limit) = -(a limit) exactly: the product is known */
                float now = (ub & 0x7fffffffu) == fw_bits(p->pid.output_limit[i])
                                ? fw_from_bits(fw_bits(s->command_al[i]) ^ (ub & 0x80000000u))
                                : s->command_a[i] * pout.u[i];
                float before = s->command_b[i] * s->command[i];
                s->command[i] = now + before;
                s->memo_u[i] = ub;
                s->memo_c[i] = cb;
                s->memo_out[i] = fw_bits(s->command[i]);
                s->memo_valid[i] = 1;
            }
        } else {
            s->command[i] = pout.u[i];
        }
    }
    FW_MARK(FW_MARK_CTL_PID);
    /* axis_flows_squared: rows picked by the command's sign, summed in Q^2 over the axes in order.
     * JAX forms h plus^2 + (1 - h) minus^2 with h in {0, 1}, which is exactly the picked row, and
     * adding a zero product to the non-negative sum changes nothing: so only the row's non-zero
     * entries are added, in the same axis order (bit-exact, a fraction of the soft-float work). */
    float acc[FW_PUMPS] = {0};
    for (int i = 0; i < FW_AXES; i++) {
        float c = s->command[i];
        const float *row = s->table_sq[fw_gt(c, 0.0f) ? 2 * i : 2 * i + 1];
        float weight = p->actuation ? fw_absf(c) : c * c;
        int exact = !fw_isnan(weight);
        for (int j = 0; j < FW_PUMPS; j++) {
            if (!(fw_bits(row[j]) << 1)) continue;
            /* w 1 = w, and +0 + v = v for the v >= +0 this adds (a NaN weight takes the long way) */
            float v = exact && fw_bits(row[j]) == 0x3f800000u ? weight : weight * row[j];
            acc[j] = exact && fw_bits(acc[j]) == 0 ? v : acc[j] + v;
        }
    }
    /* a pump no row drives has acc = +0, and +0 times a finite positive constant is +0: skipped */
    int zero[FW_PUMPS];
    float flows_sq[FW_PUMPS];
    for (int j = 0; j < FW_PUMPS; j++) {
        zero[j] = fw_bits(acc[j]) == 0 && s->finite_q2;
        flows_sq[j] = zero[j] ? 0.0f : s->q2 * acc[j];
    }
    FW_MARK(FW_MARK_CTL_TABLE);
    /* mix */
    if (p->mixer) {
        /* XLA divides by a broadcast scalar as a multiply by its reciprocal: so does this */
        float load_max = zero[0] ? 0.0f : flows_sq[0] * s->inv_q2;
        for (int j = 1; j < FW_PUMPS; j++) load_max = fw_maxf(load_max, zero[j] ? 0.0f : flows_sq[j] * s->inv_q2);
        /* within the limit the peak is 1, its reciprocal 1, and x 1 = x for every non-NaN x (a NaN
         * flow ends as 0 either way): only an overload costs the division and the seven products */
        if (!fw_le(load_max, 1.0f)) {
            float inv_peak = 1.0f / fw_maxf(load_max, 1.0f);
            for (int j = 0; j < FW_PUMPS; j++) flows_sq[j] = flows_sq[j] * inv_peak;
        }
    }
    FW_MARK(FW_MARK_CTL_MIX);
    for (int j = 0; j < FW_PUMPS; j++) {
        float f = fw_clipf(fw_safe_sqrt(flows_sq[j]), 0.0f, p->max_flow);
        int ok = fw_isfinite(f);
        bad |= !ok;
        out->flows[j] = ok ? f : 0.0f;
    }
    s->faults += bad;
}
