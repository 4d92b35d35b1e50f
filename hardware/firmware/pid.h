/* Five discrete PIDs, paper Eq. (17): the C twin of jaxauv.pid.pid_step (same float32 operations, same order). */
#ifndef FW_PID_H
#define FW_PID_H

#include <stdint.h>

#define FW_AXES 5 /* surge, sway, heave, pitch, yaw */

typedef struct {
    float P[FW_AXES];            /* proportional gain [1/error unit] */
    float I[FW_AXES];            /* integral gain [1/(error unit s)] */
    float D[FW_AXES];            /* derivative gain [s/error unit] */
    float N[FW_AXES];            /* derivative filter coefficient [1/s], N Ts in (0, 2) */
    float period;                /* Ts [s] */
    float output_limit[FW_AXES]; /* output saturation [-] */
    uint8_t form;                /* 0 parallel, 1 ideal */
    uint8_t anti_windup;         /* clamping anti-windup on/off */
    uint8_t angular[FW_AXES];    /* 1 where the derivative input is an angle (yaw): differences wrapped */
    uint8_t rate[FW_AXES];       /* 1 where the derivative input is a measured rate, -y' [error unit/s]:
                                  * the filter state is the filtered rate, the D path D x_f[k+1], no wrap */
} pid_params_t;

typedef struct {
    float integrator[FW_AXES]; /* x_i [output units] */
    float filter[FW_AXES];     /* x_f [error units]; on a rate axis the filtered rate [error units/s] */
    /* derived from the parameters by pid_init / pid_refresh: D N, I Ts, N Ts (as pid_step groups them) */
    float dn[FW_AXES], its[FW_AXES], nts[FW_AXES];
} pid_state_t;

typedef struct {
    float error[FW_AXES];
    float derivative_input[FW_AXES]; /* the error, or -measurement (derivative on measurement), or -rate on a rate axis */
} pid_in_t;

typedef struct {
    float u[FW_AXES]; /* saturated output [-] */
} pid_out_t;

/* zero integrator; the filter at zero, or at derivative_input when it is not NULL (bumpless start) */
void pid_init(const pid_params_t *p, pid_state_t *s, const float *derivative_input);
void pid_refresh(const pid_params_t *p, pid_state_t *s);
void pid_step(const pid_params_t *p, pid_state_t *s, const pid_in_t *in, pid_out_t *out);

#endif
