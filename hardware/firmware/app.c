/* The firmware's loop.
 *
 * Tethered mode: COMMAND frames carry the duties (the host runs the controller).
 * Onboard mode: SETPOINT frames carry the setpoints; the Due estimates and controls itself
 * every period from its own sensors, or, processor in the loop, from each SENSORS frame the
 * host sends (one control step per frame, answered by ACTUATORS).  Either way the stream
 * (COMMAND or SETPOINT) feeds the failsafe. */
#include "app.h"

#include "controller.h"
#include "estimator.h"
#include "failsafe.h"
#include "fw_math.h"
#include "gains_store.h"
#include "hal.h"
#include "jaxauv_gains.h"
#include "protocol.h"

static const proto_params_t proto_params = {JAXAUV_PROTOCOL_VERSION};
static const fs_params_t fs_params = {300u};
/* not const: est_params.euler_rates follows the rate axes of the gains in use (est_follow_rates) */
static est_params_t est_params = JAXAUV_EST_PARAMS;
static const est_start_t est_start = JAXAUV_EST_START;
static const float measurement0[5] = JAXAUV_MEASUREMENT0;
static const ctl_params_t ctl_defaults = JAXAUV_CTL_PARAMS;

/* the firmware's one state block */
typedef struct {
    ctl_params_t ctl_params; /* compiled-in, then the gains in use applied */
    gs_params_t gs_params;
    proto_state_t rx;
    fs_state_t fs;
    gs_state_t gs;
    est_state_t est;
    ctl_state_t ctl;
    float setpoint[5];
    float duty[FW_PUMPS];
    float measurement[5];
    uint8_t host_sensors; /* SENSORS come from the host (processor in the loop) */
    uint8_t controller_ran;
    uint16_t tx_seq;
    uint32_t last_period_ms, last_heartbeat_ms, last_status_ms;
    uint32_t overruns;
} app_t;

static app_t app;

static void send(uint8_t id, const uint8_t *payload, uint8_t len)
{
    uint8_t out[JAXAUV_MAX_ENCODED];
    size_t n = proto_encode(id, app.tx_seq++, payload, len, out);
    hal_serial_write(out, (int)n);
}

static void send_heartbeat(void)
{
    jaxauv_heartbeat_t m = {0, hal_millis(), app.fs.state};
    uint8_t p[JAXAUV_MSG_HEARTBEAT_LEN];
    jaxauv_heartbeat_pack(&m, p);
    send(JAXAUV_MSG_HEARTBEAT_ID, p, sizeof p);
}

static void send_status(void)
{
    jaxauv_status_t m = {0, app.fs.state, app.fs.cause, app.fs.mode, app.rx.accepted, app.rx.rejected, app.overruns,
                         FW_FIRMWARE_VERSION, JAXAUV_PROTOCOL_VERSION, app.gs.crc};
    uint8_t p[JAXAUV_MSG_STATUS_LEN];
    jaxauv_status_pack(&m, p);
    send(JAXAUV_MSG_STATUS_ID, p, sizeof p);
}

static void send_nak(const proto_frame_t *f, uint8_t reason)
{
    jaxauv_nak_t m = {0, f->msg_id, f->seq, reason};
    uint8_t p[JAXAUV_MSG_NAK_LEN];
    jaxauv_nak_pack(&m, p);
    send(JAXAUV_MSG_NAK_ID, p, sizeof p);
}

static void send_gains_ack(void)
{
    jaxauv_gains_ack_t m;
    memset(&m, 0, sizeof m);
    memcpy(m.P, app.gs.gains.P, sizeof m.P);
    memcpy(m.I, app.gs.gains.I, sizeof m.I);
    memcpy(m.D, app.gs.gains.D, sizeof m.D);
    memcpy(m.N, app.gs.gains.N, sizeof m.N);
    m.period_s = app.gs.gains.period_s;
    m.output_limit = app.gs.gains.output_limit;
    m.options = app.gs.gains.options;
    memcpy(m.command_tau_s, app.gs.gains.command_tau_s, sizeof m.command_tau_s);
    m.rate_axes = app.gs.gains.rate_axes;
    m.crc = app.gs.crc;
    m.saved = app.gs.saved;
    uint8_t p[JAXAUV_MSG_GAINS_ACK_LEN];
    jaxauv_gains_ack_pack(&m, p);
    send(JAXAUV_MSG_GAINS_ACK_ID, p, sizeof p);
}

static void pumps_apply(int enabled)
{
    float off[FW_PUMPS] = {0};
    hal_pumps(enabled ? app.duty : off);
}

static void failsafe_event(uint8_t event, uint8_t mode, uint16_t seq, fs_out_t *out)
{
    fs_in_t in = {hal_millis(), event, mode, seq};
    fs_step(&fs_params, &app.fs, &in, out);
    if (out->changed) {
        /* the moment of the change, stamped with the Due clock */
        send_heartbeat();
        send_status();
    }
    if (!out->pumps_enabled) {
        for (int j = 0; j < FW_PUMPS; j++) app.duty[j] = 0.0f;
        pumps_apply(0);
    }
}

/* the estimator forms the Euler rates only while a controller axis reads them (their soft float is dear) */
static void est_follow_rates(void)
{
    est_params.euler_rates = (uint8_t)(app.ctl_params.pid.rate[3] || app.ctl_params.pid.rate[4]);
}

/* one control period on raw readings: estimator, then (when the pumps may run) the controller */
static void control_step(const est_in_t *in)
{
    est_out_t eo;
    est_step(&est_params, &app.est, in, &eo);
    for (int i = 0; i < 5; i++) app.measurement[i] = eo.measurement[i];
    fs_out_t fo;
    failsafe_event(FS_EVENT_NONE, 0, 0, &fo);
    if (fo.pumps_enabled && app.fs.mode == JAXAUV_MODE_ONBOARD) {
        ctl_in_t ci;
        ctl_out_t co;
        for (int i = 0; i < 5; i++) {
            ci.setpoint[i] = app.setpoint[i];
            ci.measurement[i] = app.measurement[i];
            ci.rate[i] = eo.rate[i];
        }
        controller_step(&app.ctl_params, &app.ctl, &ci, &co);
        app.controller_ran = 1;
        for (int j = 0; j < FW_PUMPS; j++) app.duty[j] = fw_clipf(co.flows[j] / app.ctl_params.max_flow, 0.0f, 1.0f);
        pumps_apply(1);
    }
    jaxauv_actuators_t a;
    memset(&a, 0, sizeof a);
    a.armed = fo.pumps_enabled;
    a.state = app.fs.state;
    for (int j = 0; j < FW_PUMPS; j++) a.duty[j] = fo.pumps_enabled ? app.duty[j] : 0.0f;
    for (int i = 0; i < 5; i++) a.measurement[i] = fw_isfinite(app.measurement[i]) ? app.measurement[i] : 0.0f;
    a.faults = (uint16_t)(app.ctl.faults > 0xFFFF ? 0xFFFF : app.ctl.faults);
    uint8_t p[JAXAUV_MSG_ACTUATORS_LEN];
    jaxauv_actuators_pack(&a, p);
    send(JAXAUV_MSG_ACTUATORS_ID, p, sizeof p);
}

static void est_input_from_sensors(const jaxauv_sensors_t *m, est_in_t *in)
{
    for (int i = 0; i < 3; i++) {
        in->attitude[i] = m->attitude_rad[i];
        in->rates[i] = m->rates_radps[i];
        in->accel[i] = m->accel_mps2[i];
    }
    for (int j = 0; j < FW_SONARS; j++) {
        in->echo[j] = m->range_mm[j] != JAXAUV_NO_ECHO;
        /* whole millimetres times the float32 LSB: the value the simulated sonar reports */
        in->ranges[j] = in->echo[j] ? (float)m->range_mm[j] * JAXAUV_RANGE_LSB : est_params.max_range;
    }
    in->surge = m->surge_mps;
}

static void dispatch(const proto_frame_t *f)
{
    fs_out_t fo;
    switch (f->msg_id) {
    case JAXAUV_MSG_ARM_ID: {
        jaxauv_arm_t m;
        jaxauv_arm_unpack(f->payload, f->seq, &m);
        if (m.mode > JAXAUV_MODE_ONBOARD) { send_nak(f, JAXAUV_NAK_INVALID_VALUE); break; }
        /* re-arming after a run starts the controller afresh, bumpless on the last measurement */
        if (app.controller_ran) controller_init(&app.ctl_params, &app.ctl, app.measurement);
        failsafe_event(FS_EVENT_ARM, m.mode, f->seq, &fo);
        break;
    }
    case JAXAUV_MSG_DISARM_ID:
        failsafe_event(FS_EVENT_DISARM, 0, f->seq, &fo);
        break;
    case JAXAUV_MSG_COMMAND_ID: {
        jaxauv_command_t m;
        jaxauv_command_unpack(f->payload, f->seq, &m);
        if (!jaxauv_command_valid(&m)) { send_nak(f, JAXAUV_NAK_INVALID_VALUE); break; }
        if (app.fs.mode != JAXAUV_MODE_TETHERED) { send_nak(f, JAXAUV_NAK_WRONG_STATE); break; }
        failsafe_event(FS_EVENT_STREAM, 0, f->seq, &fo);
        if (fo.fresh && fo.pumps_enabled) {
            for (int j = 0; j < FW_PUMPS; j++) app.duty[j] = m.armed ? m.duty[j] : 0.0f;
            pumps_apply(1);
        }
        break;
    }
    case JAXAUV_MSG_SETPOINT_ID: {
        jaxauv_setpoint_t m;
        jaxauv_setpoint_unpack(f->payload, f->seq, &m);
        if (!jaxauv_setpoint_valid(&m)) { send_nak(f, JAXAUV_NAK_INVALID_VALUE); break; }
        if (app.fs.mode != JAXAUV_MODE_ONBOARD) { send_nak(f, JAXAUV_NAK_WRONG_STATE); break; }
        failsafe_event(FS_EVENT_STREAM, 0, f->seq, &fo);
        if (fo.fresh) {
            for (int i = 0; i < 5; i++) app.setpoint[i] = m.setpoint[i];
            /* processor in the loop: the period is the host's, and the heartbeat marks each accepted
             * setpoint on the Due clock (the failsafe's reference) */
            if (app.host_sensors) send_heartbeat();
        }
        break;
    }
    case JAXAUV_MSG_SENSORS_ID: {
        jaxauv_sensors_t m;
        jaxauv_sensors_unpack(f->payload, f->seq, &m);
        if (!jaxauv_sensors_valid(&m)) { send_nak(f, JAXAUV_NAK_INVALID_VALUE); break; }
        app.host_sensors = 1;
        est_in_t in;
        est_input_from_sensors(&m, &in);
        control_step(&in);
        break;
    }
    case JAXAUV_MSG_GAINS_SET_ID: {
        jaxauv_gains_set_t m;
        jaxauv_gains_set_unpack(f->payload, f->seq, &m);
        if (app.fs.state == JAXAUV_STATE_ARMED) { send_nak(f, JAXAUV_NAK_WRONG_STATE); break; }
        if (!gs_valid(&app.gs_params, &m)) { send_nak(f, JAXAUV_NAK_INVALID_VALUE); break; }
        app.gs.gains = m;
        app.gs.crc = gs_crc(&m);
        app.gs.saved = 0;
        gs_apply(&m, &app.ctl_params);
        est_follow_rates();
        controller_init(&app.ctl_params, &app.ctl, app.controller_ran ? app.measurement : measurement0);
        send_gains_ack();
        break;
    }
    case JAXAUV_MSG_GAINS_GET_ID:
        send_gains_ack();
        send_status();
        break;
    case JAXAUV_MSG_GAINS_SAVE_ID: {
        jaxauv_gains_save_t m;
        jaxauv_gains_save_unpack(f->payload, f->seq, &m);
        if (m.crc != app.gs.crc) { send_nak(f, JAXAUV_NAK_CRC_MISMATCH); break; }
        uint8_t block[GS_BLOCK_SIZE];
        gs_encode(&app.gs, block);
        if (!hal_flash_write(block, sizeof block)) { send_nak(f, JAXAUV_NAK_STORE_FAILED); break; }
        app.gs.saved = 1;
        send_gains_ack();
        break;
    }
    case JAXAUV_MSG_HEARTBEAT_ID:
        break; /* the host's proof of life; only the stream feeds the failsafe */
    default:
        send_nak(f, JAXAUV_NAK_UNSUPPORTED);
        break;
    }
}

void app_init(void)
{
    app.ctl_params = ctl_defaults;
    proto_init(&proto_params, &app.rx);
    fs_init(&fs_params, &app.fs);
    gs_from_params(&app.ctl_params, &app.gs_params.defaults);
    /* the Kalman estimator's posterior velocity is the sway and heave rate; the raw fix has none */
    app.gs_params.rate_axes_allowed = (uint8_t)(JAXAUV_RATE_AXIS_PITCH | JAXAUV_RATE_AXIS_YAW
                                                | (est_params.estimator == 0 ? JAXAUV_RATE_AXIS_SWAY
                                                                               | JAXAUV_RATE_AXIS_HEAVE : 0u));
    uint8_t block[GS_BLOCK_SIZE];
    gs_init(&app.gs_params, &app.gs, hal_flash_read(block, sizeof block) ? block : 0);
    gs_apply(&app.gs.gains, &app.ctl_params);
    est_follow_rates();
    est_init(&est_params, &app.est, &est_start);
    controller_init(&app.ctl_params, &app.ctl, measurement0);
    for (int i = 0; i < 5; i++) app.measurement[i] = measurement0[i];
    pumps_apply(0);
    app.last_period_ms = app.last_heartbeat_ms = app.last_status_ms = hal_millis();
    send_status();
}

void app_poll(void)
{
    uint8_t buf[64];
    proto_frame_t f;
    int n = hal_serial_read(buf, sizeof buf);
    for (int i = 0; i < n; i++)
        if (proto_step(&proto_params, &app.rx, &buf[i], &f)) dispatch(&f);
    fs_out_t fo;
    failsafe_event(FS_EVENT_NONE, 0, 0, &fo);
    uint32_t now = hal_millis();
    if (!app.host_sensors && (uint32_t)(now - app.last_period_ms) >= FW_PERIOD_MS) {
        /* the Due on its own sensors: one period */
        if ((uint32_t)(now - app.last_period_ms) >= 2u * FW_PERIOD_MS) app.overruns++;
        app.last_period_ms = now;
        jaxauv_sensors_t m;
        memset(&m, 0, sizeof m);
        int imu_fresh = hal_imu_read(m.attitude_rad, m.rates_radps, m.accel_mps2, &m.imu_calibration);
        if (hal_sonar_read(m.range_mm)) {
            m.due_time_ms = now;
            m.flags = (uint8_t)((imu_fresh ? 0u : JAXAUV_SENSOR_FLAG_IMU_STALE)
                                | (app.fs.state == JAXAUV_STATE_ARMED ? JAXAUV_SENSOR_FLAG_ARMED : 0u)
                                | (app.fs.state == JAXAUV_STATE_FAILSAFE ? JAXAUV_SENSOR_FLAG_FAILSAFE : 0u));
            uint8_t p[JAXAUV_MSG_SENSORS_LEN];
            jaxauv_sensors_pack(&m, p);
            send(JAXAUV_MSG_SENSORS_ID, p, sizeof p);
            if (app.fs.mode == JAXAUV_MODE_ONBOARD) {
                est_in_t in;
                est_input_from_sensors(&m, &in);
                control_step(&in);
            }
        }
    }
    if (!app.host_sensors && (uint32_t)(now - app.last_heartbeat_ms) >= FW_PERIOD_MS) {
        app.last_heartbeat_ms = now;
        send_heartbeat();
    }
    if ((uint32_t)(now - app.last_status_ms) >= 1000u) {
        app.last_status_ms = now;
        send_status();
    }
    hal_watchdog_kick();
}
