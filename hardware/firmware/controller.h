/* The controller: PID per axis -> switching table -> mixer -> pump flows.
 * The C twin of jaxauv.controller.controller_step with logic = "hard". */
#ifndef FW_CONTROLLER_H
#define FW_CONTROLLER_H

#include "pid.h"

#define FW_PUMPS 7
#define FW_ROWS 10 /* +X -X +Y -Y +Z -Z +M -M +N -N */

typedef struct {
    pid_params_t pid;
    float table[FW_ROWS][FW_PUMPS]; /* flow ratios Q_i / Q_max [-] */
    float max_flow;                 /* Q_max of one pump [m^3/s] */
    uint8_t mixer;                  /* 0 clip, 1 desaturate */
    uint8_t actuation;              /* 0 flow, 1 thrust */
    uint8_t derivative_on_measurement;
    /* command low-pass c = a u + (1 - a) c, a = Ts / (tau + Ts), on each axis's saturated PID output;
     * command_filter 0: none (the paper's controller; not the same as tau = 0, which turns -0 into +0) */
    uint8_t command_filter;
    float command_tau[FW_AXES]; /* time constants tau >= 0 [s] */
} ctl_params_t;

typedef struct {
    pid_state_t pid;
    float command[FW_AXES]; /* last per-axis command [-] */
    int32_t faults;         /* samples with a non-finite error or flow (replaced) */
    /* derived from the parameters by controller_init (soft float is dear on the M3) */
    float table_sq[FW_ROWS][FW_PUMPS]; /* squared flow ratios */
    float q2, inv_q2;                  /* Q_max^2 and its reciprocal */
    uint8_t finite_q2;                 /* both finite: then they turn +0 into +0 */
    float command_a[FW_AXES], command_b[FW_AXES]; /* the low-pass's a and 1 - a */
    float command_al[FW_AXES];                    /* a times the output limit: a u for a saturated u */
    /* the low-pass's last inputs and output per axis (bits; memo_valid 0 after a refresh): the same
     * u and c give the same a u + (1 - a) c, as on a saturated axis at the filter's fixed point */
    uint32_t memo_u[FW_AXES], memo_c[FW_AXES], memo_out[FW_AXES];
    uint8_t memo_valid[FW_AXES];
} ctl_state_t;

typedef struct {
    float setpoint[FW_AXES];    /* surge [m/s], sway [m], heave [m], pitch [rad], yaw [rad] */
    float measurement[FW_AXES];
    float rate[FW_AXES];        /* the measurement's rates (est_out_t.rate) [unit/s]: read on pid.rate axes only */
} ctl_in_t;

typedef struct {
    float flows[FW_PUMPS]; /* pump flows [m^3/s], finite, in [0, max_flow] */
} ctl_out_t;

/* at rest; with derivative on measurement and measurement != NULL the filter starts at -measurement */
void controller_init(const ctl_params_t *p, ctl_state_t *s, const float *measurement);
/* recompute the derived parts of the state (controller_init does; call after changing p) */
void controller_refresh(const ctl_params_t *p, ctl_state_t *s);
void controller_step(const ctl_params_t *p, ctl_state_t *s, const ctl_in_t *in, ctl_out_t *out);

#endif
