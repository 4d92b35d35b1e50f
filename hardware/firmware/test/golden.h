/* Golden-vector file layout: the C side of jaxauv/firmware_export.py's HEADER and RECORD lists
 * (little-endian 32-bit words; tests/test_firmware.py checks the two agree). */
#ifndef FW_GOLDEN_H
#define FW_GOLDEN_H

#include <stdint.h>

typedef struct {
    uint32_t magic;
    uint32_t version;
    uint32_t ticks;
    uint32_t sonars;
    uint32_t window;
    float P[5];
    float I[5];
    float D[5];
    float N[5];
    float table[70];
    float max_flow;
    float period;
    float output_limit[5];
    uint32_t mixer;
    uint32_t actuation;
    uint32_t form;
    uint32_t anti_windup;
    uint32_t derivative_on_measurement;
    uint32_t command_filter;
    float command_tau[5];
    uint32_t rate_axes[5];
    uint32_t estimator;
    uint32_t attitude_filter;
    float attitude_gain;
    float attitude_period;
    float hampel_n_sigma;
    float hampel_lower;
    float hampel_upper;
    float hampel_floor;
    float angles[3];
    float mounts[9];
    float pipe_radius;
    float min_range;
    float max_range;
    float min_quality;
    float bias_correction[2];
    float kalman_q[2];
    float kalman_r[2];
    float kalman_period;
    uint32_t sonar_every;
    float ctl0_integrator[5];
    float ctl0_filter[5];
    float ctl0_command[5];
    int32_t ctl0_faults;
    float est0_hampel_values[21];
    float est0_hampel_last[3];
    uint32_t est0_hampel_accepted[3];
    float est0_kalman_mean[4];
    float est0_kalman_cov[8];
    float est0_attitude[3];
    float est0_fix[2];
    float est0_estimate[2];
    float est0_attitude0[3];
    uint32_t est0_tick;
} golden_header_t;
_Static_assert(sizeof(golden_header_t) == 216 * 4, "golden_header_t layout");

typedef struct {
    float raw_attitude[3];
    float raw_rates[3];
    float raw_accel[3];
    float raw_ranges[3];
    uint32_t raw_echo[3];
    float raw_surge;
    float est_measurement[5];
    float est_fix[2];
    uint32_t est_fix_valid;
    float est_kalman_mean[4];
    float est_kalman_cov[8];
    float est_attitude[3];
    float est_hampel_last[3];
    float est_rate[5];
    float ctl_setpoint[5];
    float ctl_measurement[5];
    float ctl_rate[5];
    float ctl_flows[7];
    float ctl_integrator[5];
    float ctl_filter[5];
    float ctl_command[5];
    int32_t ctl_faults;
} golden_record_t;
_Static_assert(sizeof(golden_record_t) == 85 * 4, "golden_record_t layout");

#define GOLDEN_MAGIC 0x5647584Au
#define GOLDEN_VERSION 3u /* 2: the command low-pass in the header; 3: the derivative from the rate */

#endif
