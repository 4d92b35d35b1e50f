#include "gains_store.h"
#include "fw_math.h"

uint16_t gs_crc(const jaxauv_gains_set_t *g)
{
    uint8_t payload[JAXAUV_MSG_GAINS_SET_LEN];
    jaxauv_gains_set_pack(g, payload);
    return jaxauv_crc16(0xFFFFu, payload, JAXAUV_MSG_GAINS_SET_LEN);
}

int gs_valid(const gs_params_t *p, const jaxauv_gains_set_t *g)
{
    if (!jaxauv_gains_set_valid(g) || !(g->period_s > 0.0f) || !(g->output_limit > 0.0f)) return 0;
    /* a rate is the measurement's derivative: as jaxauv.controller, only with derivative on measurement */
    if (g->rate_axes & ~p->rate_axes_allowed) return 0;
    if (g->rate_axes && !(g->options & JAXAUV_OPTION_DERIVATIVE_ON_MEASUREMENT)) return 0;
    for (int i = 0; i < FW_AXES; i++) {
        float nts = g->N[i] * g->period_s;
        if (!(nts > 0.0f && nts < 2.0f)) return 0;
        /* one encoding of "no filter": all time constants 0 without the option bit (the range is checked above) */
        if (!(g->options & JAXAUV_OPTION_COMMAND_FILTER) && g->command_tau_s[i] != 0.0f) return 0;
    }
    return 1;
}

void gs_init(const gs_params_t *p, gs_state_t *s, const uint8_t *block)
{
    s->gains = p->defaults;
    s->saved = 0;
    if (block && jaxauv_get_u32(block) == GS_MAGIC && jaxauv_get_u16(block + 4) == GS_VERSION
        && jaxauv_crc16(0xFFFFu, block, GS_BLOCK_SIZE - 2u) == jaxauv_get_u16(block + GS_BLOCK_SIZE - 2u)) {
        jaxauv_gains_set_t g;
        jaxauv_gains_set_unpack(block + 6, 0, &g);
        if (gs_valid(p, &g)) {
            s->gains = g;
            s->saved = 1;
        }
    }
    s->crc = gs_crc(&s->gains);
}

void gs_encode(const gs_state_t *s, uint8_t block[GS_BLOCK_SIZE])
{
    jaxauv_put_u32(block, GS_MAGIC);
    jaxauv_put_u16(block + 4, (uint16_t)GS_VERSION);
    jaxauv_gains_set_pack(&s->gains, block + 6);
    jaxauv_put_u16(block + GS_BLOCK_SIZE - 2u, jaxauv_crc16(0xFFFFu, block, GS_BLOCK_SIZE - 2u));
}

void gs_apply(const jaxauv_gains_set_t *g, ctl_params_t *c)
{
    for (int i = 0; i < FW_AXES; i++) {
        c->pid.P[i] = g->P[i];
        c->pid.I[i] = g->I[i];
        c->pid.D[i] = g->D[i];
        c->pid.N[i] = g->N[i];
        c->pid.output_limit[i] = g->output_limit;
    }
    c->pid.period = g->period_s;
    c->pid.anti_windup = (g->options & JAXAUV_OPTION_ANTI_WINDUP) != 0;
    c->derivative_on_measurement = (g->options & JAXAUV_OPTION_DERIVATIVE_ON_MEASUREMENT) != 0;
    c->mixer = (g->options & JAXAUV_OPTION_MIXER_DESATURATE) != 0;
    c->actuation = (g->options & JAXAUV_OPTION_ACTUATION_THRUST) != 0;
    c->pid.form = (g->options & JAXAUV_OPTION_FORM_PARALLEL) == 0;
    c->command_filter = (g->options & JAXAUV_OPTION_COMMAND_FILTER) != 0;
    for (int i = 0; i < FW_AXES; i++) {
        c->command_tau[i] = g->command_tau_s[i];
        c->pid.rate[i] = (g->rate_axes >> i) & 1u; /* RATE_AXIS bits are 1 << the axis's index */
    }
}

void gs_from_params(const ctl_params_t *c, jaxauv_gains_set_t *g)
{
    g->seq = 0;
    for (int i = 0; i < FW_AXES; i++) {
        g->P[i] = c->pid.P[i];
        g->I[i] = c->pid.I[i];
        g->D[i] = c->pid.D[i];
        g->N[i] = c->pid.N[i];
        g->command_tau_s[i] = c->command_filter ? c->command_tau[i] : 0.0f;
    }
    g->period_s = c->pid.period;
    g->output_limit = c->pid.output_limit[0];
    g->options = (uint8_t)((c->pid.anti_windup ? JAXAUV_OPTION_ANTI_WINDUP : 0u)
                           | (c->derivative_on_measurement ? JAXAUV_OPTION_DERIVATIVE_ON_MEASUREMENT : 0u)
                           | (c->mixer ? JAXAUV_OPTION_MIXER_DESATURATE : 0u)
                           | (c->actuation ? JAXAUV_OPTION_ACTUATION_THRUST : 0u)
                           | (c->pid.form ? 0u : JAXAUV_OPTION_FORM_PARALLEL)
                           | (c->command_filter ? JAXAUV_OPTION_COMMAND_FILTER : 0u));
    g->rate_axes = 0;
    for (int i = 0; i < FW_AXES; i++) g->rate_axes = (uint8_t)(g->rate_axes | (c->pid.rate[i] ? 1u << i : 0u));
}
