"""``jaxauv export-c``: the controller's gains and options as a C header, and golden vectors.

The golden vectors are one closed-loop run of at least 2000 control ticks,
recorded at the two places the firmware computes something: the estimator
(raw readings in; measurement, fix and filter states out) and
``controller_step`` (setpoint and measurement in; pump flows and PID states
out).  The run is built to reach every branch: setpoint steps large enough to
saturate the PIDs (anti-windup), a heading that crosses +-180 deg (yaw wrap),
sonar dropouts, spikes and NaN ranges, and NaN / inf setpoints and
measurements handed to the controller.  ``make -C hardware/firmware
test-golden GOLDEN=DIR`` replays them through the C and counts mismatches.

Bit-exact agreement needs no fused multiply-adds in XLA (:data:`XLA_EXACT_FLAGS`)
and every parameter passed at run time, not baked in as a constant (XLA turns
``x / c`` into ``x * (1/c)`` for constants): :func:`cmd_export_c` runs itself
again with the flags when they are not set.

File format (``golden.bin``): little-endian 32-bit words, a header, the
parameters, the initial states, then one record per tick; the field lists
below (:data:`HEADER`, :data:`RECORD`) are the format, and
``hardware/firmware/test/golden.h`` declares the same structs.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from .messages import MAX_COMMAND_TAU_S

AXES = ("surge", "sway", "heave", "pitch", "yaw")  # jaxauv.jets.AXES (that module imports jax)

MAGIC = 0x5647584A  # "JXGV"
VERSION = 3  # 2: the command low-pass (command_filter, command_tau) in the header; 3: the derivative from the
#: measured rate (rate_axes in the header, the estimator's and the controller's rates in each record)
MIN_TICKS = 2000
ESTIMATORS_C = {"kalman": 0, "raw": 2}
#: XLA flags under which the JAX float32 arithmetic is the C's, operation for operation: the backend at
#: optimisation level 0 (no fused multiply-adds from LLVM), and the CPU's instruction set capped at AVX,
#: which has no FMA instructions (XLA:CPU's fusion emitters still contract some a*b + c at level 0)
XLA_EXACT_FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_max_isa=AVX")

# (name, count, kind) with kind "f" (float32), "u" (uint32), "i" (int32)
CTL_PARAMS = [("P", 5, "f"), ("I", 5, "f"), ("D", 5, "f"), ("N", 5, "f"), ("table", 70, "f"),
              ("max_flow", 1, "f"), ("period", 1, "f"), ("output_limit", 5, "f"),
              ("mixer", 1, "u"), ("actuation", 1, "u"), ("form", 1, "u"), ("anti_windup", 1, "u"),
              ("derivative_on_measurement", 1, "u"), ("command_filter", 1, "u"), ("command_tau", 5, "f"),
              ("rate_axes", 5, "u")]
EST_PARAMS = [("estimator", 1, "u"), ("attitude_filter", 1, "u"), ("attitude_gain", 1, "f"),
              ("attitude_period", 1, "f"), ("hampel_n_sigma", 1, "f"), ("hampel_lower", 1, "f"),
              ("hampel_upper", 1, "f"), ("hampel_floor", 1, "f"), ("angles", 3, "f"), ("mounts", 9, "f"),
              ("pipe_radius", 1, "f"), ("min_range", 1, "f"), ("max_range", 1, "f"), ("min_quality", 1, "f"),
              ("bias_correction", 2, "f"), ("kalman_q", 2, "f"), ("kalman_r", 2, "f"), ("kalman_period", 1, "f"),
              ("sonar_every", 1, "u")]
CTL_STATE = [("integrator", 5, "f"), ("filter", 5, "f"), ("command", 5, "f"), ("faults", 1, "i")]
EST_STATE = [("hampel_values", 21, "f"), ("hampel_last", 3, "f"), ("hampel_accepted", 3, "u"),
             ("kalman_mean", 4, "f"), ("kalman_cov", 8, "f"), ("attitude", 3, "f"), ("fix", 2, "f"),
             ("estimate", 2, "f"), ("attitude0", 3, "f"), ("tick", 1, "u")]
HEADER = ([("magic", 1, "u"), ("version", 1, "u"), ("ticks", 1, "u"), ("sonars", 1, "u"), ("window", 1, "u")]
          + CTL_PARAMS + EST_PARAMS + [("ctl0_" + n, c, k) for n, c, k in CTL_STATE]
          + [("est0_" + n, c, k) for n, c, k in EST_STATE])
RECORD = [("raw_attitude", 3, "f"), ("raw_rates", 3, "f"), ("raw_accel", 3, "f"), ("raw_ranges", 3, "f"),
          ("raw_echo", 3, "u"), ("raw_surge", 1, "f"),
          ("est_measurement", 5, "f"), ("est_fix", 2, "f"), ("est_fix_valid", 1, "u"), ("est_kalman_mean", 4, "f"),
          ("est_kalman_cov", 8, "f"), ("est_attitude", 3, "f"), ("est_hampel_last", 3, "f"), ("est_rate", 5, "f"),
          ("ctl_setpoint", 5, "f"), ("ctl_measurement", 5, "f"), ("ctl_rate", 5, "f"),
          ("ctl_flows", 7, "f"), ("ctl_integrator", 5, "f"), ("ctl_filter", 5, "f"), ("ctl_command", 5, "f"),
          ("ctl_faults", 1, "i")]


def _dtype(fields):
    return np.dtype([(n, {"f": "<f4", "u": "<u4", "i": "<i4"}[k], (c,)) for n, c, k in fields])


def _words(fields):
    return sum(c for _, c, _ in fields)


def check_supported(scenario):
    """Raise ``ValueError`` naming the option the firmware does not implement."""
    if scenario.logic != "hard":
        raise ValueError("[controller] logic: the firmware runs the hard switching logic only, got "
                         f"{scenario.logic!r}")
    rate = scenario.derivative_from_rate
    if (rate[1] or rate[2]) and (scenario.sensors is None or scenario.sensors.estimator != "kalman"):
        raise ValueError("[controller] derivative_from_rate: the firmware's sway and heave rates are the Kalman "
                         "velocity; they need [sensors] estimator = \"kalman\"")
    if scenario.hold is not None:
        raise ValueError("[controller] hold_band: the firmware has no hold mode; leave the hold_* keys out")
    if scenario.command_filter is not None:
        taus = np.broadcast_to(np.asarray(scenario.command_filter, np.float64), (5,))
        if not np.all(np.isfinite(taus) & (taus >= 0) & (taus <= MAX_COMMAND_TAU_S)):
            raise ValueError(f"[controller] command_filter_s: the firmware takes finite time constants in "
                             f"[0, {MAX_COMMAND_TAU_S:g}] s, got {taus}")
    s = scenario.sensors
    if s is None:
        raise ValueError("[sensors] enabled: the firmware estimates from raw readings; a scenario with perfect "
                         "sensing has none to replay")
    if s.estimator not in ESTIMATORS_C:
        raise ValueError(f"[sensors] estimator: the firmware implements {', '.join(ESTIMATORS_C)}, "
                         f"got {s.estimator!r}")
    if s.sonars.angles.shape[0] != 3 or s.hampel.window != 7:
        raise ValueError("[sensors]: the firmware is built for 3 sonars and a 7-sample Hampel window")


def golden_schedule(scenario, ticks):
    """Setpoints (ticks, 5) and the injection masks that make one run reach every branch.

    Segments of 150 ticks cycle through the scenario's setpoint, steps large
    enough to saturate the PID outputs (and so exercise anti-windup), a surge
    run and a return to the centre, all inside the pipe.
    """
    base = np.asarray(scenario.setpoint, np.float64).reshape(-1, 5)[0]
    deg = math.radians
    shapes = [
        (base[0], base[1], base[2], base[3], base[4]),
        (0.0, -0.15, 0.15, deg(-10.0), deg(-10.0)),
        (0.3, 0.05, -0.05, deg(5.0), deg(8.0)),
        (0.0, 0.0, 0.0, 0.0, deg(-3.0)),
    ]
    sp = np.array([shapes[(k // 150) % len(shapes)] for k in range(ticks)])
    idx = np.arange(ticks)
    inj = {
        # controller inputs: a NaN on one axis of the measurement, an inf setpoint, a whole NaN measurement
        "meas_nan": np.zeros((ticks, 5), bool), "sp_inf": np.zeros((ticks, 5), bool),
        # estimator inputs: NaN ranges, spikes at max range, a burst with no echo at all
        "range_nan": np.zeros((ticks, 3), bool), "range_spike": np.zeros((ticks, 3), bool),
        "no_echo": np.zeros((ticks, 3), bool),
    }
    for k in idx[idx % 97 == 50]:
        inj["meas_nan"][k, (k // 97) % 5] = True
    for k in idx[idx % 211 == 100]:
        inj["sp_inf"][k, (k // 211) % 5] = True
    inj["meas_nan"][idx % 331 == 200] = True
    for k in idx[idx % 13 == 5]:
        inj["range_nan"][k, (k // 13) % 3] = True
    for k in idx[idx % 17 == 9]:
        inj["range_spike"][k, (k // 17) % 3] = True
    burst = (idx % 400 >= 300) & (idx % 400 < 312)
    inj["no_echo"][burst] = True
    # the BNO055 reports heading in [0, 360) deg: from tick 1000 on, a negative yaw reads 2 pi higher
    inj["yaw_0_360"] = idx >= 1000
    # controller rate inputs (read on the derivative_from_rate axes only): a NaN, then an inf, on one rate axis
    inj["rate_nan"] = np.zeros((ticks, 5), bool)
    inj["rate_inf"] = np.zeros((ticks, 5), bool)
    for k in idx[idx % 89 == 30]:
        inj["rate_nan"][k, 1 + (k // 89) % 4] = True
    for k in idx[idx % 143 == 70]:
        inj["rate_inf"][k, 1 + (k // 143) % 4] = True
    return sp, inj


def _heading_frame(x):
    """Setpoint or measurement with the heading turned by 180 deg (wrapped): what the controller sees.

    The sway and heave loops assume the vehicle heads along the pipe, so the
    vehicle cannot physically turn round to make its heading cross +-180 deg;
    the controller's heading frame is turned instead.  The controller is the
    same function of the heading error either way (to rounding), and its
    heading inputs now cross +-180 deg whenever the vehicle's cross 0.
    """
    import jax.numpy as jnp

    from .._util import wrap_angle

    x = jnp.asarray(x)
    return jnp.concatenate([x[:4], wrap_angle(x[4:5] + jnp.pi)])


def golden_run(vehicle, gains, scenario, key, setpoints, inj):
    """The closed loop with the sensor chain cut at the wire, recording both firmware stages per tick."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from ..controller import controller_init, controller_step
    from ..dynamics import PlantInput, plant_constants
    from ..plant import pipe_substeps, plant_init
    from ..sensors import draw_noise, perfect_measurement, sensors_estimate, sensors_init, sensors_measure
    from ..simulate import controller_for, scenario_wall

    ticks = setpoints.shape[0]
    plant0 = plant_init(vehicle, scenario.eta0, scenario.nu0)
    k0, k_run = jax.random.split(key)
    sensors, pipe = scenario.sensors, scenario.pipe
    sens0 = sensors_init(sensors, plant0, pipe, k0)
    noise = draw_noise(sensors, k_run, (ticks,), vehicle.mass.dtype)
    params = controller_for(vehicle, gains, scenario)
    ctrl0 = controller_init(params, _heading_frame(perfect_measurement(plant0)))

    @eqx.filter_jit
    def run(vehicle, params, sensors, pipe, current, dt, carry0, xs):
        consts = plant_constants(vehicle)
        wall = scenario_wall(vehicle, scenario)

        def tick(carry, x):
            plant, ctrl, sens = carry
            sp, noise, inj = x
            sens, raw = sensors_measure(sensors, sens, (plant, pipe), noise=noise)
            ranges = jnp.where(inj["range_nan"], jnp.nan, raw.ranges)
            ranges = jnp.where(inj["range_spike"], sensors.sonars.max_range, ranges)
            att = raw.imu.attitude
            yaw = jnp.where(inj["yaw_0_360"] & (att[2] < 0), att[2] + 2.0 * jnp.pi, att[2])
            att = jnp.stack([att[0], att[1], yaw])
            raw = eqx.tree_at(lambda r: (r.imu.attitude, r.ranges, r.echo), raw,
                              (att, ranges, raw.echo & ~inj["no_echo"]))
            sens, (meas, info) = sensors_estimate(sensors, sens, raw, pipe)
            sp_c = jnp.where(inj["sp_inf"], jnp.inf, _heading_frame(sp))
            meas_c = jnp.where(inj["meas_nan"], jnp.nan, _heading_frame(meas))
            rate_c = jnp.where(inj["rate_nan"], jnp.nan, jnp.where(inj["rate_inf"], -jnp.inf, info.rate))
            ctrl, flows = controller_step(params, ctrl, sp_c, meas_c, rate_c if params.uses_rate else None)
            nxt = pipe_substeps(consts, plant, PlantInput(flow_command=flows, current=current), dt,
                                scenario.substeps, wall)[0]  # the closed loop in the pipe, as simulate runs it
            out = dict(raw_attitude=raw.imu.attitude, raw_rates=raw.imu.rates, raw_accel=raw.imu.accel,
                       raw_ranges=raw.ranges,
                       raw_echo=raw.echo.astype(jnp.uint32), raw_surge=raw.surge.astype(jnp.float32)[None],
                       est_measurement=meas, est_fix=info.fix, est_fix_valid=info.fix_valid.astype(jnp.uint32)[None],
                       est_kalman_mean=sens.kalman.mean.reshape(4), est_kalman_cov=sens.kalman.cov.reshape(8),
                       est_attitude=sens.attitude, est_hampel_last=sens.hampel.last, est_rate=info.rate,
                       ctl_setpoint=sp_c, ctl_measurement=meas_c, ctl_rate=rate_c, ctl_flows=flows,
                       ctl_integrator=ctrl.pid.integrator, ctl_filter=ctrl.pid.filter, ctl_command=ctrl.command,
                       ctl_faults=ctrl.faults[None])
            return (nxt, ctrl, sens), out

        return jax.lax.scan(tick, carry0, xs)[1]

    dtype = vehicle.mass.dtype
    xs = (jnp.asarray(setpoints, dtype), noise, {k: jnp.asarray(v) for k, v in inj.items()})
    out = run(vehicle, params, sensors, pipe, scenario.current.astype(dtype), scenario.dt.astype(dtype),
              (plant0, ctrl0, sens0), xs)
    return params, ctrl0, sens0, {k: np.asarray(v) for k, v in out.items()}


def initial_states(vehicle, gains, scenario, key):
    """What the firmware starts from in a run of ``scenario``: controller, its first measurement, sensor state."""
    from ..controller import controller_init
    from ..plant import plant_init
    from ..sensors import perfect_measurement, sensors_init
    from ..simulate import controller_for

    import jax

    plant0 = plant_init(vehicle, scenario.eta0, scenario.nu0)
    k0, _ = jax.random.split(key)
    sens0 = sensors_init(scenario.sensors, plant0, scenario.pipe, k0)
    params = controller_for(vehicle, gains, scenario)
    meas0 = perfect_measurement(plant0)
    return params, controller_init(params, meas0), meas0, sens0


def firmware_header(vehicle, gains, scenario, seed, source):
    """``jaxauv_gains.h`` for a scenario without the golden run (what ``jaxauv pil`` builds the image with)."""
    import jax

    check_supported(scenario)
    params, ctrl0, meas0, sens0 = initial_states(vehicle, gains, scenario, jax.random.key(seed))
    hv = _header_values(params, ctrl0, sens0, scenario.sensors, scenario.pipe.radius, 0, meas0)
    return gains_header(hv, source)


def _header_values(params, ctrl0, sens0, sensors, pipe_radius, ticks, measurement0=None):
    f32 = lambda x: np.asarray(x, np.float32).ravel()  # noqa: E731
    k = sensors.kalman
    att = sensors.attitude_filter
    v = dict(magic=MAGIC, version=VERSION, ticks=ticks, sonars=3, window=sensors.hampel.window,
             P=f32(params.gains.P), I=f32(params.gains.I), D=f32(params.gains.D), N=f32(params.gains.N),
             table=f32(params.switching_table), max_flow=f32(params.max_flow), period=f32(params.period),
             output_limit=f32(params.output_limit), mixer=int(params.mixer == "desaturate"),
             actuation=int(params.actuation == "thrust"), form=int(params.form == "ideal"),
             anti_windup=int(params.anti_windup), derivative_on_measurement=int(params.derivative_on_measurement),
             # None (no filter) is a flag, not tau = 0: the two differ in the sign of a zero command
             command_filter=int(params.command_tau is not None),
             command_tau=f32(np.zeros(5) if params.command_tau is None else params.command_tau),
             rate_axes=np.asarray(params.derivative_from_rate, np.uint32),
             estimator=ESTIMATORS_C[sensors.estimator], attitude_filter=int(att is not None),
             attitude_gain=f32(1.0 if att is None else att.gain), attitude_period=f32(0.1 if att is None else att.period),
             hampel_n_sigma=f32(sensors.hampel.n_sigma), hampel_lower=f32(sensors.hampel.lower),
             hampel_upper=f32(sensors.hampel.upper), hampel_floor=f32(sensors.hampel.floor),
             angles=f32(sensors.nominal.angles), mounts=f32(sensors.nominal.mounts), pipe_radius=f32(pipe_radius),
             min_range=f32(sensors.nominal.min_range), max_range=f32(sensors.nominal.max_range),
             min_quality=f32(0.02), bias_correction=f32(sensors.bias_correction),
             kalman_q=f32(np.broadcast_to(np.asarray(k.accel_noise_density), (2,))),
             kalman_r=f32(np.broadcast_to(np.asarray(k.measurement_std), (2,))), kalman_period=f32(k.period),
             sonar_every=sensors.sonar_every,
             ctl0_integrator=f32(ctrl0.pid.integrator), ctl0_filter=f32(ctrl0.pid.filter),
             ctl0_command=f32(ctrl0.command), ctl0_faults=int(ctrl0.faults),
             est0_hampel_values=f32(sens0.hampel.values), est0_hampel_last=f32(sens0.hampel.last),
             est0_hampel_accepted=np.asarray(sens0.hampel.accepted, np.uint32),
             est0_kalman_mean=f32(sens0.kalman.mean), est0_kalman_cov=f32(sens0.kalman.cov),
             est0_attitude=f32(sens0.attitude), est0_fix=f32(sens0.fix), est0_estimate=f32(sens0.estimate),
             est0_attitude0=f32(sens0.attitude0), est0_tick=int(sens0.tick),
             range_lsb=f32(sensors.range_lsb),
             measurement0=f32(np.zeros(5) if measurement0 is None else measurement0))
    return v


def pid_outputs(header, commands):
    """The saturated PID outputs (ticks, 5) behind recorded commands, float64: the commands themselves
    without the command low-pass, else u[k] = (c[k] - (1 - a) c[k-1]) / a, a = Ts / (tau + Ts), from the
    header's ``ctl0_command`` on (good to a few float32 roundings over a; wrong on the ticks an axis
    held its command, a handful).  For the coverage checks: whether the PIDs saturated."""
    c = np.asarray(commands, np.float64)
    if not int(np.asarray(header["command_filter"]).ravel()[0]):
        return c
    period = float(np.asarray(header["period"]).ravel()[0])
    a = period / (np.asarray(header["command_tau"], np.float64).ravel() + period)
    before = np.concatenate([np.asarray(header["ctl0_command"], np.float64).reshape(1, 5), c[:-1]])
    return (c - (1 - a) * before) / a


def golden_bytes(header: dict, records: dict) -> bytes:
    """The golden file: header fields then the records, in :data:`HEADER` / :data:`RECORD` order."""
    h = np.zeros(1, _dtype(HEADER))
    for name, count, _ in HEADER:
        h[name][0] = np.broadcast_to(np.asarray(header[name]), (count,))
    ticks = int(header["ticks"])
    r = np.zeros(ticks, _dtype(RECORD))
    for name, count, _ in RECORD:
        r[name] = np.asarray(records[name]).reshape(ticks, count)
    return h.tobytes() + r.tobytes()


def _c_float(x) -> str:
    """A float32 as a C hex literal: exact, no decimal round trip."""
    x = float(np.float32(x))
    if math.isinf(x):
        return "(1.0f/0.0f)" if x > 0 else "(-1.0f/0.0f)"
    return f"{x.hex()}f" if x != 0 else "0.0f"


def _c_list(values) -> str:
    return "{" + ", ".join(_c_float(v) for v in np.asarray(values, np.float32).ravel()) + "}"


def gains_header(header: dict, source: str) -> str:
    """``jaxauv_gains.h``: the controller and estimator parameters as initialisers of the firmware's structs."""
    h = header
    table = np.asarray(h["table"], np.float32).reshape(10, 7)
    rows = ",\n        ".join(_c_list(r) for r in table)
    lines = [
        f"/* Generated by `jaxauv export-c` from {source}; do not edit. */",
        "#ifndef JAXAUV_GAINS_H", "#define JAXAUV_GAINS_H", "",
        "/* ctl_params_t initialiser (controller.h) */",
        "#define JAXAUV_CTL_PARAMS { \\",
        f"    .pid = {{ .P = {_c_list(h['P'])}, .I = {_c_list(h['I'])}, \\",
        f"             .D = {_c_list(h['D'])}, .N = {_c_list(h['N'])}, \\",
        f"             .period = {_c_float(h['period'][0])}, .output_limit = {_c_list(h['output_limit'])}, \\",
        f"             .form = {h['form']}u, .anti_windup = {h['anti_windup']}u, .angular = {{0, 0, 0, 0, 1}}, \\",
        f"             .rate = {{{', '.join(f'{int(x)}u' for x in h['rate_axes'])}}} }}, \\",
        f"    .table = {{ {rows} }}, \\".replace("\n", " \\\n"),
        f"    .max_flow = {_c_float(h['max_flow'][0])}, .mixer = {h['mixer']}u, .actuation = {h['actuation']}u, \\",
        f"    .derivative_on_measurement = {h['derivative_on_measurement']}u, \\",
        f"    .command_filter = {h['command_filter']}u, .command_tau = {_c_list(h['command_tau'])} }}",
        "",
        "/* est_params_t initialiser (estimator.h) */",
        "#define JAXAUV_EST_PARAMS { \\",
        f"    .estimator = {h['estimator']}u, .attitude_filter = {h['attitude_filter']}u, \\",
        f"    .attitude_gain = {_c_float(h['attitude_gain'][0])}, .attitude_period = {_c_float(h['attitude_period'][0])}, \\",
        f"    .hampel_n_sigma = {_c_float(h['hampel_n_sigma'][0])}, .hampel_lower = {_c_float(h['hampel_lower'][0])}, \\",
        f"    .hampel_upper = {_c_float(h['hampel_upper'][0])}, .hampel_floor = {_c_float(h['hampel_floor'][0])}, \\",
        f"    .angles = {_c_list(h['angles'])}, \\",
        f"    .mounts = {_c_list(h['mounts'])}, \\",
        f"    .pipe_radius = {_c_float(h['pipe_radius'][0])}, .min_range = {_c_float(h['min_range'][0])}, \\",
        f"    .max_range = {_c_float(h['max_range'][0])}, .min_quality = {_c_float(h['min_quality'][0])}, \\",
        f"    .bias_correction = {_c_list(h['bias_correction'])}, .kalman_q = {_c_list(h['kalman_q'])}, \\",
        f"    .kalman_r = {_c_list(h['kalman_r'])}, .kalman_period = {_c_float(h['kalman_period'][0])}, \\",
        f"    .sonar_every = {h['sonar_every']}u, .euler_rates = {int(h['rate_axes'][3] or h['rate_axes'][4])}u }}",
        "",
        "/* est_start_t initialiser: the declared start of the run (estimator.h) */",
        "#define JAXAUV_EST_START { \\",
        f"    .position = {_c_list(np.asarray(h['est0_kalman_mean']).reshape(2, 2)[:, 0])}, \\",
        f"    .velocity = {_c_list(np.asarray(h['est0_kalman_mean']).reshape(2, 2)[:, 1])}, \\",
        f"    .attitude = {_c_list(h['est0_attitude0'])}, .ranges = {_c_list(h['est0_hampel_last'])}, \\",
        f"    .position_std = {_c_float(0.01)}, .velocity_std = {_c_float(0.01)} }}",
        "",
        "/* the first measurement: the controller's derivative filter starts at its negative */",
        f"#define JAXAUV_MEASUREMENT0 {_c_list(h['measurement0'])}",
        "",
        "/* sonar range resolution [m]: SENSORS carries whole LSBs (millimetres) */",
        f"#define JAXAUV_RANGE_LSB {_c_float(h['range_lsb'][0])}",
        "", "#endif", ""]
    return "\n".join(lines)


def export(vehicle, gains, scenario, seed, ticks, source):
    """Run the golden loop; returns ``(header_text, golden_bytes, summary dict)``."""
    import jax

    check_supported(scenario)
    setpoints, inj = golden_schedule(scenario, ticks)
    params, ctrl0, sens0, rec = golden_run(vehicle, gains, scenario, jax.random.key(seed), setpoints, inj)
    meas0 = initial_states(vehicle, gains, scenario, jax.random.key(seed))[2]
    hv = _header_values(params, ctrl0, sens0, scenario.sensors, scenario.pipe.radius, ticks, meas0)
    flows = rec["ctl_flows"]
    rate_axes = np.asarray(params.derivative_from_rate, bool)
    if not np.all(np.isfinite(flows)):
        raise ValueError("golden run produced non-finite pump flows; nothing written")
    summary = {
        "ticks": ticks, "seed": seed, "source": source, "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "command_tau_s": None if params.command_tau is None else [float(x) for x in np.asarray(params.command_tau)],
        "faults": int(rec["ctl_faults"][-1, 0]),
        # the PID outputs at their limit (behind the command low-pass, if any: its output only nears it)
        "saturated_ticks": int(np.sum(np.any(np.abs(pid_outputs(hv, rec["ctl_command"]))
                                             >= np.asarray(params.output_limit) * (1 - 1e-4), axis=1))),
        "fix_invalid_ticks": int(np.sum(rec["est_fix_valid"] == 0)),
        "yaw_wrap_crossings": int(np.sum(np.abs(np.diff(rec["ctl_measurement"][:, 4])) > math.pi)),
        "nonfinite_controller_inputs": int(np.sum(~np.isfinite(rec["ctl_setpoint"]).all(1)
                                                | ~np.isfinite(rec["ctl_measurement"]).all(1)
                                                | ~np.isfinite(rec["ctl_rate"][:, rate_axes]).all(1))),
        "derivative_from_rate": [a for a, on in zip(AXES, params.derivative_from_rate) if on],
        # ticks a rate axis held on a non-finite rate alone (its error finite)
        "nonfinite_rate_ticks": int(np.sum((~np.isfinite(rec["ctl_rate"][:, rate_axes])).any(1)
                                         & np.isfinite(rec["ctl_setpoint"] - rec["ctl_measurement"]).all(1))),
        "record_words": _words(RECORD), "header_words": _words(HEADER),
    }
    return gains_header(hv, source), golden_bytes(hv, rec), summary


def cmd_export_c(args):
    """CLI handler: ``jaxauv export-c --gains G.json [--scenario S.toml] [--ticks N] --out DIR``."""
    flags = os.environ.get("XLA_FLAGS", "")
    missing = [f for f in XLA_EXACT_FLAGS if f not in flags.split()]
    if missing:
        # XLA reads its flags when the backend starts, which importing jaxauv already did: run again
        # in a fresh interpreter with the flag set
        import subprocess
        import sys

        argv = ["export-c", "--out", args.out] + [x for k in ("gains", "scenario", "ticks")
                                                  if getattr(args, k) is not None
                                                  for x in (f"--{k}", str(getattr(args, k)))]
        env = dict(os.environ, XLA_FLAGS=" ".join([flags, *missing]).strip())
        code = subprocess.run([sys.executable, "-m", "jaxauv.cli", *argv], env=env).returncode
        if code:
            raise SystemExit(code)
        return
    from .. import io
    from ..cli import _gains

    path = args.scenario or str(io.resources.files("jaxauv") / "data" / "table4_set1.toml")
    vehicle, scenario, seed = io.load_scenario_with_seed(path)
    gains = _gains(args.gains, float(np.asarray(scenario.control_period)))
    ticks = MIN_TICKS if args.ticks is None else int(args.ticks)
    if ticks < MIN_TICKS:
        raise io.ConfigError(f"--ticks: the golden run needs at least {MIN_TICKS} ticks, got {args.ticks}")
    try:
        header, blob, summary = export(vehicle, gains, scenario, seed, ticks, os.path.basename(path))
    except ValueError as exc:
        raise io.ConfigError(f"{path}: {exc}") from None
    os.makedirs(args.out, exist_ok=True)
    io.atomic_write(os.path.join(args.out, "jaxauv_gains.h"), header)
    io.atomic_write(os.path.join(args.out, "golden.bin"), blob)
    io.atomic_write(os.path.join(args.out, "golden.json"), json.dumps(summary, indent=2) + "\n")
    print(f"wrote {args.out}/jaxauv_gains.h, golden.bin ({ticks} ticks), golden.json")


def register(sub):
    """Add ``export-c`` to the CLI's subparsers; returns {name: handler}."""
    s = sub.add_parser("export-c", help="gains as a C header and golden vectors for the firmware")
    s.add_argument("--gains", help="gains JSON, 'paper' or 'recommended' (default)")
    s.add_argument("--scenario", help="scenario TOML (default: built-in Table IV set 1)")
    s.add_argument("--ticks", type=int, help=f"control ticks in the golden run (default and minimum {MIN_TICKS})")
    s.add_argument("--out", required=True, help="output directory")
    s = sub.add_parser("pil", help="processor in the loop: the firmware under QEMU against the simulated plant")
    s.add_argument("--scenario", help="scenario TOML (default: built-in Table IV set 1)")
    s.add_argument("--gains", help="gains JSON, 'paper' or 'recommended' (default)")
    s.add_argument("--duration", type=float, help="seconds to run (default: the scenario's)")
    s.add_argument("--failsafe", action="store_true", help="then stop the setpoint stream and time the failsafe")
    s.add_argument("--out", required=True, help="output directory")
    return {"export-c": cmd_export_c, "pil": _cmd_pil}


def _cmd_pil(args):
    # imported here: the link code (and its cobs dependency) only when pil runs
    from .pil import cmd_pil

    return cmd_pil(args)
