#include "failsafe.h"
#include "jaxauv_protocol.h"

void fs_init(const fs_params_t *p, fs_state_t *s)
{
    (void)p;
    s->state = JAXAUV_STATE_DISARMED;
    s->cause = JAXAUV_CAUSE_BOOT;
    s->mode = JAXAUV_MODE_TETHERED;
    s->streaming = 0;
    s->have_seq = 0;
    s->last_seq = 0;
    s->last_ms = 0;
}

void fs_step(const fs_params_t *p, fs_state_t *s, const fs_in_t *in, fs_out_t *out)
{
    uint8_t state0 = s->state, cause0 = s->cause;
    out->fresh = 0;
    switch (in->event) {
    case FS_EVENT_ARM:
        s->state = JAXAUV_STATE_ARMED;
        s->cause = JAXAUV_CAUSE_NONE;
        s->mode = in->mode;
        s->streaming = 0;
        s->have_seq = 0;
        s->last_ms = in->now_ms;
        break;
    case FS_EVENT_DISARM:
        s->state = JAXAUV_STATE_DISARMED;
        s->cause = JAXAUV_CAUSE_DISARM;
        s->streaming = 0;
        break;
    case FS_EVENT_STREAM: {
        /* newer: (seq - last) mod 2^16 in [1, 32767]; the first after ARM is taken as it comes */
        uint16_t ahead = (uint16_t)(in->seq - s->last_seq);
        if (s->state == JAXAUV_STATE_ARMED && (!s->have_seq || (ahead >= 1u && ahead <= 32767u))) {
            s->have_seq = 1;
            s->last_seq = in->seq;
            s->streaming = 1;
            s->last_ms = in->now_ms;
            out->fresh = 1;
        }
        break;
    }
    default:
        break;
    }
    if (s->state == JAXAUV_STATE_ARMED && (uint32_t)(in->now_ms - s->last_ms) >= p->timeout_ms) {
        s->state = JAXAUV_STATE_FAILSAFE;
        s->cause = JAXAUV_CAUSE_COMMAND_TIMEOUT;
        s->streaming = 0;
    }
    out->pumps_enabled = s->state == JAXAUV_STATE_ARMED && s->streaming;
    out->changed = s->state != state0 || s->cause != cause0;
}
