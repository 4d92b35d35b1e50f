/* The controller's and the estimator's parameters from a golden-vector file's header, and the inputs of
 * each recorded tick: one reader for the replay (host and Cortex-M3) and the instruction bench, so both
 * run what export-c wrote. */
#include <string.h>

#include "golden_params.h"

void golden_params(const golden_header_t *h, ctl_params_t *cp, est_params_t *ep)
{
    memset(cp, 0, sizeof *cp);
    for (int i = 0; i < FW_AXES; i++) {
        cp->pid.P[i] = h->P[i]; cp->pid.I[i] = h->I[i]; cp->pid.D[i] = h->D[i]; cp->pid.N[i] = h->N[i];
        cp->pid.output_limit[i] = h->output_limit[i];
        cp->command_tau[i] = h->command_tau[i];
        cp->pid.angular[i] = i == 4;
        cp->pid.rate[i] = (uint8_t)h->rate_axes[i];
    }
    cp->pid.period = h->period;
    cp->pid.form = (uint8_t)h->form;
    cp->pid.anti_windup = (uint8_t)h->anti_windup;
    memcpy(cp->table, h->table, sizeof cp->table);
    cp->max_flow = h->max_flow;
    cp->mixer = (uint8_t)h->mixer;
    cp->actuation = (uint8_t)h->actuation;
    cp->derivative_on_measurement = (uint8_t)h->derivative_on_measurement;
    cp->command_filter = (uint8_t)h->command_filter;

    memset(ep, 0, sizeof *ep);
    ep->estimator = (uint8_t)h->estimator;
    ep->attitude_filter = (uint8_t)h->attitude_filter;
    ep->attitude_gain = h->attitude_gain;
    ep->attitude_period = h->attitude_period;
    ep->hampel_n_sigma = h->hampel_n_sigma;
    ep->hampel_lower = h->hampel_lower;
    ep->hampel_upper = h->hampel_upper;
    ep->hampel_floor = h->hampel_floor;
    memcpy(ep->angles, h->angles, sizeof ep->angles);
    memcpy(ep->mounts, h->mounts, sizeof ep->mounts);
    ep->pipe_radius = h->pipe_radius;
    ep->min_range = h->min_range;
    ep->max_range = h->max_range;
    ep->min_quality = h->min_quality;
    memcpy(ep->bias_correction, h->bias_correction, sizeof ep->bias_correction);
    memcpy(ep->kalman_q, h->kalman_q, sizeof ep->kalman_q);
    memcpy(ep->kalman_r, h->kalman_r, sizeof ep->kalman_r);
    ep->kalman_period = h->kalman_period;
    ep->sonar_every = h->sonar_every;
    ep->euler_rates = (uint8_t)(h->rate_axes[3] || h->rate_axes[4]);
}

void golden_inputs(const golden_record_t *r, est_in_t *ein, ctl_in_t *cin)
{
    memcpy(ein->attitude, r->raw_attitude, sizeof ein->attitude);
    memcpy(ein->rates, r->raw_rates, sizeof ein->rates);
    memcpy(ein->accel, r->raw_accel, sizeof ein->accel);
    memcpy(ein->ranges, r->raw_ranges, sizeof ein->ranges);
    for (int j = 0; j < FW_SONARS; j++) ein->echo[j] = (uint8_t)r->raw_echo[j];
    ein->surge = r->raw_surge;
    memcpy(cin->setpoint, r->ctl_setpoint, sizeof cin->setpoint);
    memcpy(cin->measurement, r->ctl_measurement, sizeof cin->measurement);
    memcpy(cin->rate, r->ctl_rate, sizeof cin->rate);
}
