/* The onboard estimator: raw BNO055 and sonar readings -> the controller's measurement.
 * The C twin of jaxauv.sensors.sensors_estimate (estimators "kalman" and "raw"): attitude filter,
 * Hampel spike filter, triangulation in earth axes with the IMU attitude, Kalman fusion. */
#ifndef FW_ESTIMATOR_H
#define FW_ESTIMATOR_H

#include <stdint.h>

#define FW_SONARS 3
#define FW_HAMPEL_WINDOW 7

typedef struct {
    uint8_t estimator;       /* 0 kalman, 2 raw (1, the sliding average, is not built) */
    uint8_t attitude_filter; /* gyro-aided attitude filter on/off */
    float attitude_gain;     /* K in (0, 1] [-] */
    float attitude_period;   /* Ts [s] */
    float hampel_n_sigma;    /* rejection threshold [robust sigma] */
    float hampel_lower;      /* range gate [m] */
    float hampel_upper;      /* [m] */
    float hampel_floor;      /* smallest rejection distance [m] */
    float angles[FW_SONARS]; /* nominal beam angles [rad] */
    float mounts[FW_SONARS * 3]; /* nominal mounts (x, y, z) per sonar, body frame [m] */
    float pipe_radius;       /* [m] */
    float min_range;         /* triangulation's valid range [m] */
    float max_range;         /* [m] */
    float min_quality;       /* least triangle quality [-] */
    float bias_correction[2]; /* (sway, heave) subtracted from the fix [m] */
    float kalman_q[2];       /* acceleration noise density [m/s^2/sqrt(Hz)] */
    float kalman_r[2];       /* sonar position std [m] */
    float kalman_period;     /* [s] */
    uint32_t sonar_every;    /* sonar update period [ticks] */
    uint8_t euler_rates;     /* 1: est_out_t.rate carries the pitch and yaw rates (a controller axis takes its
                              * derivative from them); 0: NaN there, and their float operations are skipped */
} est_params_t;

typedef struct {
    float hampel_values[FW_HAMPEL_WINDOW][FW_SONARS]; /* shift register, newest last [m] */
    float hampel_last[FW_SONARS];                     /* last accepted range [m] */
    uint8_t hampel_accepted[FW_SONARS];
    float kalman_mean[2][2];    /* (sway, heave) x (position [m], velocity [m/s]), prior */
    float kalman_cov[2][2][2];  /* prior covariance per axis */
    float attitude[3];          /* attitude filter state [rad] */
    float fix[2];               /* last valid (sway, heave) fix [m] */
    float estimate[2];          /* last estimate [m] */
    float attitude0[3];         /* attitude at the IMU reset, declared by the operator [rad] */
    uint32_t tick;
    /* derived, recomputed by est_refresh (soft float is dear on the M3): the beam directions, and
     * sin/cos of the attitude filter's roll and pitch, which the last step computed already */
    float beam_sin[FW_SONARS], beam_cos[FW_SONARS];
    float att_sin[2], att_cos[2];
    /* the Kalman filter's parameter-only terms, per axis: r^2, 2 T, T T, (0.5 T) T, q^2 T^3 / 3,
     * q^2 T^2 / 2, q^2 T (grouped as kalman_step groups them) */
    float k_r2[2], k_2t[2], k_tt[2], k_htt[2], k_q3[2], k_q2[2], k_qt[2];
    float hampel_k; /* n_sigma 1.4826, the spike filter's threshold per unit MAD */
    uint8_t kalman_axes_alike; /* both axes' Kalman parameter terms have the same bits */
} est_state_t;

/* what est_init starts from: the declared start */
typedef struct {
    float position[2];    /* (sway, heave) [m] */
    float velocity[2];    /* earth (sway, heave) rates [m/s] */
    float attitude[3];    /* roll, pitch, yaw [rad] */
    float ranges[FW_SONARS]; /* the ranges at rest, prefilling the Hampel window [m] */
    float position_std;   /* [m] */
    float velocity_std;   /* [m/s] */
} est_start_t;

typedef struct {
    float attitude[3];      /* BNO055 Euler angles relative to its reset [rad] */
    float rates[3];         /* body rates [rad/s] */
    float accel[3];         /* body linear acceleration [m/s^2] */
    float ranges[FW_SONARS]; /* [m]; anything non-finite or outside the gate is rejected */
    uint8_t echo[FW_SONARS]; /* 1: the sonar heard an echo */
    float surge;            /* surge-speed reading [m/s] */
} est_in_t;

typedef struct {
    float measurement[5]; /* surge, sway, heave, pitch, yaw: the controller's input */
    float fix[2];         /* this tick's (or the held) fix [m] */
    uint8_t fix_valid;
    float filtered[FW_SONARS]; /* ranges after the Hampel filter [m] */
    /* the measurement's rates, as jaxauv.sensors.SensorInfo.rate: NaN for surge, the Kalman posterior velocity
     * for sway and heave [m/s] (NaN with the raw estimator), the gyro's pitch and yaw rates at the estimated
     * attitude [rad/s] (NaN unless euler_rates) */
    float rate[5];
} est_out_t;

void est_init(const est_params_t *p, est_state_t *s, const est_start_t *start);
/* recompute the derived parts of the state (est_init does; call after setting the state by hand) */
void est_refresh(const est_params_t *p, est_state_t *s);
void est_step(const est_params_t *p, est_state_t *s, const est_in_t *in, est_out_t *out);

#ifdef FW_UNIT_TESTS
/* make unit: triangulate (all beams valid) at attitude att, with or without its unpacked path; its quality; whether
 * that path answered (rather than sending the triangle to float operations) */
int est_test_triangulate(const est_params_t *p, const est_state_t *s, const float ranges[FW_SONARS],
                         const float att[3], int unpacked, float offset[2], int *unpacked_answered,
                         float *quality);
#endif

#endif
