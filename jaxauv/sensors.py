"""The sensor stage: plant state -> what the controller sees (paper Sections IV-V).

    sensors_init(params, plant0, pipe, key) -> state
    sensors_step(params, state, (plant, pipe), key) -> (state, (measurement, info))

which is the device side and the host side of the wire in turn:

    sensors_measure(params, state, (plant, pipe), key) -> (state, reading)      what the Due measures
    sensors_estimate(params, state, reading, pipe) -> (state, (measurement, info))   what the host estimates

Chain, per control tick:

* BNO055 IMU (:mod:`jaxauv.imu`): attitude relative to the reset at start,
  rates and linear acceleration, with noise, bias, drift and 1/16 deg LSBs.
  Pitch and yaw go to the controller.
* Sonars (:mod:`jaxauv.sonar`), every ``sonar_every`` ticks: a ray cast from
  each *true* mount (with its mounting offset and angle error) to the pipe
  wall, then noise, quantisation, dropouts, out-of-range spikes and the
  speed-of-sound factor of a sensor calibrated in air.  A Hampel filter drops
  spikes; triangulation with the *nominal* geometry gives (sway, heave); the
  constant-bias calibration (Table IX) is subtracted.
* Estimator: the paper's sliding average, or a Kalman filter that fuses the
  IMU acceleration with the sonar fixes (default), or the raw fixes.
* Surge speed: the sonars and the IMU do not measure it; it is read from a
  speed sensor with white noise (a decision, see docs/model.md).

``perfect_measurement`` is the chain switched off.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._util import as_float, check_field, materialise, sincos, wrap_angle
from .dynamics import PlantState, _body_to_earth, _euler_rates, _trig
from .filters import (MAD_TO_SIGMA, AttitudeFilter, Hampel, HampelState, KalmanFusion, KalmanState, SlidingAverage,
                      SlidingState, accel_to_pipe, attitude_filter_init, attitude_filter_step, attitude_gain,
                      euler_angle_rates, guard_cos, pitch_yaw_rates,
                      hampel_init, hampel_step, kalman_init, kalman_step, median_network, sliding_init, sliding_step)
from .imu import IMU, IMUReading, IMUState, IMUTruth, imu_init, imu_step_with_noise, paper_imu
from .sonar import Pipe, SonarArray, beam_range, paper_sonars, triangulate, wall_distances

ESTIMATORS = ("kalman", "sliding", "raw")


#: The plant-state component each controlled axis (AXES order) regulates: u, y, z, theta, psi.
AXIS_STATE = (("nu", 0), ("eta", 1), ("eta", 2), ("eta", 4), ("eta", 5))


def perfect_measurement(plant: PlantState):
    """(5,) in AXES order: surge u [m/s], sway y [m], heave z [m], pitch theta, yaw psi [rad]."""
    return jnp.stack([getattr(plant, field)[i] for field, i in AXIS_STATE])


def perfect_rate(plant: PlantState):
    """(5,) true time derivative of :func:`perfect_measurement`, for ``controller_step``'s ``rate``:
    NaN (surge's acceleration is not a measured rate), y', z' [m/s] and theta', psi' [rad/s]."""
    eta, nu = plant.eta, plant.nu
    c = _trig(eta[3], eta[4], eta[5])
    _, y_dot, z_dot = _body_to_earth(c, nu[0], nu[1], nu[2])
    _, theta_dot, psi_dot = _euler_rates(c, nu[3], nu[4], nu[5])
    return jnp.stack([jnp.full_like(y_dot, jnp.nan), y_dot, z_dot, theta_dot, psi_dot])


class Sensors(eqx.Module):
    """The sensor chain's parameters."""

    sonars: SonarArray
    """The sonars as mounted (true offsets and angle errors)."""
    nominal: SonarArray
    """The geometry the triangulation assumes (the drawing)."""
    imu: IMU
    hampel: Hampel
    sliding: SlidingAverage
    kalman: KalmanFusion
    attitude_filter: AttitudeFilter | None
    """Gyro-aided filter on the IMU's angles; None passes the raw angles."""
    range_noise: jax.Array
    """White noise std on each sonar range [m]."""
    range_lsb: jax.Array
    """Sonar range resolution [m]."""
    dropout: jax.Array
    """Probability that a reading has no echo (reported invalid) [-]."""
    spike: jax.Array
    """Probability that a reading is an out-of-range spike (reads max_range) [-]."""
    sound_speed_ratio: jax.Array
    """Reported / true range: c_calibration / c_water (1 when calibrated in water; 343/1481 if in air) [-]."""
    bias_correction: jax.Array
    """(2,) constant (sway, heave) bias subtracted from the triangulation (Table IX calibration) [m]."""
    surge_noise: jax.Array
    """White noise std of the surge-speed reading [m/s]."""
    seed: jax.Array
    """() uint32 PRNG seed of the noise (``[sensors] seed``): a run without an explicit key draws from
    ``jax.random.key(seed)``.  An array leaf, not a static field, so a new seed does not retrace and a
    batch can stack one seed per run."""
    sonar_every: int = eqx.field(static=True, default=1)
    """Sonar update period in control ticks."""
    estimator: str = eqx.field(static=True, default="kalman")
    quantise: bool = eqx.field(static=True, default=True)
    """Round the sonar ranges to ``range_lsb`` (hard, zero gradient); False for gradient use."""

    def __check_init__(self):
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"sensors.estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if not isinstance(self.sonar_every, int) or self.sonar_every < 1:
            raise ValueError(f"sensors.sonar_every [ticks] must be an int >= 1, got {self.sonar_every!r}")
        check_field("sensors.range_noise (sonar_noise_m)", self.range_noise, unit="m", nonnegative=True)
        check_field("sensors.range_lsb", self.range_lsb, unit="m", positive=True)
        for name in ("dropout", "spike"):
            check_field(f"sensors.{name}", getattr(self, name), unit="-", nonnegative=True)
        check_field("sensors.sound_speed_ratio", self.sound_speed_ratio, unit="-", positive=True)
        check_field("sensors.bias_correction", self.bias_correction, unit="m")
        check_field("sensors.surge_noise", self.surge_noise, unit="m/s", nonnegative=True)
        if not jnp.issubdtype(jnp.result_type(self.seed), jnp.integer):
            raise ValueError(f"sensors.seed must be an integer array, got {jnp.result_type(self.seed)}")


def make_sensors(*, hull_radius=0.05, period=0.1, range_noise=0.002, range_lsb=0.001,
                 dropout=0.01, spike=0.005, sound_speed_ratio=1.0, mount_offsets=None, angle_errors=None,
                 bias_correction=(0.0, 0.0), surge_noise=0.002, imu: IMU | None = None, sonar_every=1,
                 estimator="kalman", sliding_window_s=15.0, kalman_accel_noise=0.02,
                 max_range=2.0, attitude_filter=True, seed=0) -> Sensors:
    """The paper's sensor set with assumed noise levels (docs/model.md lists them and why).

    ``mount_offsets`` (B, 3) [m] and ``angle_errors`` (B,) [rad] perturb the
    true sonar mounting away from the nominal one the triangulation assumes.
    ``seed`` (an integer in [0, 2**32)) is the noise seed a run uses when it is given no key.
    """
    if isinstance(seed, (bool, float)) or not 0 <= int(seed) < 2**32:
        raise ValueError(f"sensors.seed must be an integer in [0, 2**32), got {seed!r}")
    nominal = paper_sonars(hull_radius, max_range=max_range)
    mounts = nominal.mounts if mount_offsets is None else nominal.mounts + as_float(mount_offsets)
    errors = nominal.angle_errors if angle_errors is None else as_float(angle_errors)
    true = SonarArray(angles=nominal.angles, mounts=mounts, angle_errors=errors, max_range=nominal.max_range,
                      min_range=nominal.min_range)
    imu = paper_imu(period) if imu is None else imu
    att_filter = None
    if attitude_filter:
        # the filter's gain from the IMU's own noise figures (the yaw/pitch ones, the loop's angles)
        gain = attitude_gain(float(np.max(np.asarray(imu.attitude_noise))),
                             float(np.max(np.asarray(imu.rate_noise))), float(np.asarray(imu.period)))
        att_filter = AttitudeFilter(gain=gain, period=float(np.asarray(imu.period)))
    upper = max_range * 0.999  # a reading at max_range is the "no echo / spike" value, never accepted
    return Sensors(
        sonars=true, nominal=nominal,
        imu=imu, attitude_filter=att_filter,
        hampel=Hampel(lower=float(nominal.min_range), upper=upper, floor=0.01),
        sliding=SlidingAverage(window=max(1, int(round(sliding_window_s / (period * sonar_every))))),
        kalman=KalmanFusion(accel_noise_density=kalman_accel_noise, measurement_std=max(range_noise, 1e-3),
                            period=period),
        range_noise=as_float(range_noise), range_lsb=as_float(range_lsb), dropout=as_float(dropout),
        spike=as_float(spike), sound_speed_ratio=as_float(sound_speed_ratio),
        bias_correction=as_float(bias_correction), surge_noise=as_float(surge_noise),
        seed=jnp.asarray(int(seed), jnp.uint32), sonar_every=sonar_every, estimator=estimator,
    )


def without_quantisation(params: Sensors) -> Sensors:
    """The same chain with the IMU's and the sonars' rounding off (what gradient-based tuning rolls out).

    Rounding is piecewise constant: through it the closed loop is not
    differentiable in the gains.  Tuned results are verified with the
    quantised chain (:mod:`jaxauv.tune`).
    """
    return dataclasses.replace(params, quantise=False, imu=dataclasses.replace(params.imu, quantise=False))


class SensorState(eqx.Module):
    imu: IMUState
    hampel: HampelState
    sliding: SlidingState
    kalman: KalmanState
    attitude: jax.Array
    """(3,) attitude filter state (absolute, the declared start added back) [rad]."""
    fix: jax.Array
    """(2,) last valid triangulated (sway, heave) [m]."""
    estimate: jax.Array
    """(2,) last estimator output (sway, heave) [m]."""
    nu_prev: jax.Array
    """(6,) velocities at the previous tick, for the IMU's acceleration [SI]."""
    attitude0: jax.Array
    """(3,) attitude at the IMU reset, which the operator declares: readings are relative to it [rad]."""
    tick: jax.Array


class SensorInfo(eqx.Module):
    """Per-tick diagnostics."""

    ranges: jax.Array
    """(B,) reported sonar ranges after the Hampel filter [m]."""
    fix: jax.Array
    """(2,) raw triangulated (sway, heave) before the estimator [m]."""
    fix_valid: jax.Array
    """() whether this tick produced a valid sonar fix."""
    rate: jax.Array
    """(5,) the measurement's rates for ``controller_step``: NaN for surge, the Kalman velocity for sway and
    heave [m/s] (NaN with the other estimators), the gyro's pitch and yaw rates at the estimated attitude
    [rad/s]."""


def sensors_init(params: Sensors, plant0: PlantState, pipe: Pipe, key) -> SensorState:
    """Chain at rest: IMU reset at the initial attitude, filters seeded with the true start."""
    dtype = plant0.eta.dtype
    start = plant0.eta[1:3]
    b = params.sonars.angles.shape[0]
    r0 = wall_distances(pipe, params.sonars, plant0.eta)
    return SensorState(
        imu=imu_init(params.imu, plant0.eta, key),
        hampel=hampel_init(params.hampel, b, r0, dtype, prefill=True),  # readings at rest before the run
        sliding=sliding_init(params.sliding, 2, start, dtype),
        kalman=kalman_init(params.kalman, start, accel_to_pipe(plant0.eta[3:6], plant0.nu[:3]),
                           position_std=0.01, velocity_std=0.01),
        attitude=attitude_filter_init(params.attitude_filter, plant0.eta[3:6]),
        fix=start, estimate=start, nu_prev=plant0.nu, attitude0=plant0.eta[3:6], tick=jnp.zeros((), jnp.int32),
    )


class SensorNoise(eqx.Module):
    """The random numbers one tick of the chain uses (standard normal / uniform (0, 1))."""

    imu: jax.Array
    """(4, 3) IMU attitude, rate, acceleration and drift normals."""
    normals: jax.Array
    """(B + 1,) sonar range normals, then the surge-speed normal."""
    uniforms: jax.Array
    """(B,) one uniform per sonar: below ``dropout`` no echo, in the next ``spike`` a spike."""


#: Resolution of the chain's uniforms: two per 32-bit PRNG word.
UNIFORM_BITS = 16


# Threefry-2x32 with 20 rounds (Salmon et al. 2011), the hash behind jax.random's default key
_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_THREEFRY_PARITY = 0x1BD11BDA


def _threefry2x32(k0, k1, x0, x1):
    """The Threefry-2x32 hash of the counter pair (x0, x1) under the key (k0, k1), uint32 arrays.

    Written out round by round: XLA:CPU's lowering of jax's own hash keeps
    the five four-round blocks in a rolled loop, a kernel launch and a copy of
    the counters per block with the shift counts read from the loop's carry;
    unrolled with constant shifts the batch hashes in one elementwise kernel.
    """
    ks = (k0, k1, k0 ^ k1 ^ np.uint32(_THREEFRY_PARITY))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for block in range(5):
        for r in _THREEFRY_ROTATIONS[block % 2]:
            x0 = x0 + x1
            x1 = ((x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r))) ^ x0
        x0 = x0 + ks[(block + 1) % 3]
        x1 = x1 + ks[(block + 2) % 3] + np.uint32(block + 1)
    return x0, x1


def _own_hash(key, n_words: int) -> bool:
    """Whether :func:`_hash_words` gives ``jax.random.bits``' words for ``key``: under jax's default key
    (threefry2x32) with ``jax_threefry_partitionable`` on (the default), for fewer than 2^32 words."""
    return (bool(jax.config.jax_threefry_partitionable) and n_words < 2**32
            and str(jax.random.key_impl(key)) == "threefry2x32")


def _hash_words(k, count):
    """Word ``count`` (uint32) of the stream of key data ``k``: hash(k, (0, count)) folded as hi ^ lo."""
    hi, lo = _threefry2x32(k[0], k[1], jnp.zeros_like(count), count)
    return hi ^ lo


def _random_bits(key, shape):
    """``jax.random.bits(key, shape, uint32)``, the same bits, through :func:`_threefry2x32`.

    The same numbers only where :func:`_own_hash`: there word i of the
    row-major array is :func:`_hash_words` of i.  Any other setting goes
    through jax.random itself.
    """
    n = int(np.prod(shape))
    if not _own_hash(key, n):
        return jax.random.bits(key, shape, jnp.uint32)
    return _hash_words(jax.random.key_data(key), jax.lax.iota(jnp.uint32, n).reshape(shape))


def _to_uniform(halves, dtype):
    """Uniforms on the open interval (0, 1) from 16-bit integers (half words)."""
    return (halves.astype(dtype) + 0.5) * (1.0 / (1 << UNIFORM_BITS))


def _uniforms(key, shape, n, dtype):
    """(shape + (n,)) uniforms on the open interval (0, 1), at 2^-16 resolution, two per PRNG word.

    The counter-based PRNG (threefry) is the chain's largest single cost in a
    large batch; the sensor model needs no more than 16 bits per number (a
    normal from such a uniform reaches 4.42 sigma, the float32 one of
    ``jax.random.normal`` 5.3 sigma; the mass beyond 4.42 sigma is 1e-5).
    """
    words = _random_bits(key, shape + ((n + 1) // 2,))
    halves = jnp.concatenate([words >> UNIFORM_BITS, words & ((1 << UNIFORM_BITS) - 1)], axis=-1)[..., :n]
    return _to_uniform(halves, dtype)


def _normals(u):
    """Standard normals from (0, 1) uniforms by the inverse CDF (what jax.random.normal does)."""
    return np.sqrt(2.0).astype(u.dtype) * jax.lax.erf_inv(2.0 * u - 1.0)


def _noise_sizes(params: Sensors) -> tuple[int, int]:
    """How many numbers a tick draws: (normals, all).  12 IMU normals (attitude, rate, acceleration,
    drift), one per sonar range and the surge speed's; then one uniform per sonar."""
    b = params.sonars.angles.shape[0]
    n_normal = 12 + b + 1
    return n_normal, n_normal + b


def draw_noise(params: Sensors, key, shape=(), dtype=None) -> SensorNoise:
    """The noise of ``shape`` ticks (e.g. ``(ticks,)``) from one PRNG call.

    Drawing a whole rollout's noise at once, rather than per tick inside the
    scan, and 16 bits per number (:func:`_uniforms`), is what keeps the chain
    cheap in large batches: the PRNG was most of its cost.
    """
    dtype = params.range_noise.dtype if dtype is None else dtype
    n_normal, n = _noise_sizes(params)
    u = _uniforms(key, shape, n, dtype)
    z = _normals(u[..., :n_normal])
    return SensorNoise(imu=z[..., :12].reshape(shape + (4, 3)), normals=z[..., 12:], uniforms=u[..., n_normal:])


def _sonar_readings(params: Sensors, pipe: Pipe, eta, noise: SensorNoise):
    """Reported ranges and echo flags of one tick."""
    true = wall_distances(pipe, params.sonars, eta)
    b = true.shape[0]
    noisy = (true + params.range_noise * noise.normals[:b]) * params.sound_speed_ratio
    if params.quantise:
        noisy = jnp.round(noisy / params.range_lsb) * params.range_lsb
    # one uniform per reading: the two events are exclusive (a dropped echo cannot also spike)
    dropped = noise.uniforms < params.dropout
    spiked = ~dropped & (noise.uniforms < params.dropout + params.spike)
    reading = jnp.where(spiked, params.sonars.max_range, noisy)
    return reading, ~dropped


def _stage(*values):
    """End of a stage of the chain (IMU, sonar readings, Hampel, triangulation): no fusion across it.

    Without the barriers XLA:CPU fuses consecutive stages into the loops of
    their multi-element outputs (the (3,) ranges, the (3, 2) wall points) and
    recomputes the shared terms (trig, rotations) once per output element.
    Measured in a 2048-run batched rollout with calls alternating: the chain
    added 44 % to the rollout without them and 26 % with them (the plant's
    RK4 stages use the same device, see :mod:`jaxauv.plant`).  Values and
    gradients are unchanged.
    """
    return jax.lax.optimization_barrier(values)


class SensorReading(eqx.Module):
    """One tick's raw readings: what the device measures and sends over the wire (SENSORS).

    The chain splits here: :func:`sensors_measure` is the device side (the
    IMU, the sonars' ray casts with their noise, quantisation, dropouts and
    spikes, the surge-speed sensor), :func:`sensors_estimate` the host or
    firmware side (attitude filter, Hampel filter, triangulation, fusion).
    The simulation runs both in one tick; the emulated Due runs the first and
    the hardware host loop the second on readings from the wire.
    """

    imu: IMUReading
    """The BNO055's attitude (relative to its reset), rates and acceleration."""
    ranges: jax.Array
    """(B,) reported sonar ranges [m] (a spike reads max_range; a dropped echo's value is unused)."""
    echo: jax.Array
    """(B,) whether each sonar heard an echo."""
    surge: jax.Array
    """() surge-speed reading [m/s]."""


def sensors_measure(params: Sensors, state: SensorState, inputs: tuple[PlantState, Pipe], key=None, *,
                    noise: SensorNoise | None = None):
    """Device side of one tick: plant truth -> raw readings.  Returns ``(state, reading)``.

    Updates only the IMU's state and the previous velocities (``state.imu``,
    ``state.nu_prev``); everything else belongs to :func:`sensors_estimate`.
    """
    plant, pipe = inputs
    if noise is None:
        noise = draw_noise(params, key, dtype=plant.nu.dtype)
    period = params.imu.period
    nu = plant.nu
    accel_body = (nu[:3] - state.nu_prev[:3]) / period + jnp.cross(nu[3:], nu[:3])
    truth = IMUTruth(attitude=plant.eta[3:6], rates=nu[3:], accel=accel_body)
    imu_state, imu = imu_step_with_noise(params.imu, state.imu, truth, noise.imu)
    imu_state, imu = _stage(imu_state, imu)
    ranges, echo = _stage(*_sonar_readings(params, pipe, plant.eta, noise))
    surge = nu[0] + params.surge_noise * noise.normals[-1]
    reading = SensorReading(imu=imu, ranges=ranges, echo=echo, surge=surge)
    return dataclasses.replace(state, imu=imu_state, nu_prev=nu), reading


def sensors_estimate(params: Sensors, state: SensorState, reading: SensorReading, pipe: Pipe):
    """Host (or firmware) side of one tick: raw readings -> the controller's measurement.

    Returns ``(state, (measurement (5,), info))``; the sonars count as due
    every ``sonar_every`` ticks of ``state.tick``.
    """
    imu = reading.imu
    # the IMU reads relative to its reset; the setpoints are absolute, so add the declared start back
    attitude = imu.attitude + state.attitude0
    attitude = jnp.stack([attitude[0], attitude[1], wrap_angle(attitude[2])])  # a stack, not a scatter
    if params.attitude_filter is None:
        att_state = state.attitude
    else:
        att_state, attitude = attitude_filter_step(params.attitude_filter, state.attitude, (attitude, imu.rates))
    attitude, att_state = _stage(attitude, att_state)

    ranges, echo = reading.ranges, reading.echo
    # every tick when sonar_every == 1: a Python True, so the holds below cost nothing
    due = True if params.sonar_every == 1 else (state.tick % params.sonar_every) == 0
    hampel, filtered = _stage(*hampel_step(params.hampel, state.hampel, ranges, echo & due))
    if params.sonar_every > 1:
        hampel = jax.tree.map(lambda new, old: jnp.where(due, new, old), hampel, state.hampel)
    ok = hampel.accepted & due
    fix, valid = triangulate(filtered, params.nominal.angles, params.nominal.mounts,
                             pipe_radius=pipe.radius, previous=state.fix, valid_mask=ok,
                             min_range=params.nominal.min_range, max_range=params.nominal.max_range,
                             attitude=attitude)
    valid = valid & due
    fix, valid = _stage(jnp.where(valid, fix - params.bias_correction, state.fix), valid)

    sliding, kalman = state.sliding, state.kalman
    dtype = state.nu_prev.dtype
    nan = jnp.full((), jnp.nan, dtype)
    velocity = (nan, nan)
    if params.estimator == "sliding":
        sliding, estimate = sliding_step(params.sliding, state.sliding, fix, valid)
        if params.sonar_every > 1:
            sliding = jax.tree.map(lambda new, old: jnp.where(due, new, old), sliding, state.sliding)
            estimate = jnp.where(due, estimate, state.estimate)
    elif params.estimator == "kalman":
        accel = accel_to_pipe(attitude, imu.accel)
        kalman, est = kalman_step(params.kalman, state.kalman, fix, accel, valid)
        estimate = est.position
        velocity = (est.velocity[0], est.velocity[1])
    else:
        estimate = fix
    measurement = jnp.stack([reading.surge.astype(dtype), estimate[0], estimate[1], attitude[1], attitude[2]])
    rate = jnp.stack([nan, *velocity, *euler_angle_rates(attitude, imu.rates)]).astype(dtype)
    new = dataclasses.replace(state, hampel=hampel, sliding=sliding, kalman=kalman, attitude=att_state, fix=fix,
                              estimate=estimate, tick=state.tick + 1)
    return new, (measurement.astype(dtype), SensorInfo(ranges=filtered, fix=fix, fix_valid=valid, rate=rate))


def sensors_step(params: Sensors, state: SensorState, inputs: tuple[PlantState, Pipe], key=None, *,
                 noise: SensorNoise | None = None):
    """One control tick of the chain: :func:`sensors_measure` then :func:`sensors_estimate`.

    Returns ``(state, (measurement (5,), info))``.  The randomness comes from
    ``key``, or from ``noise`` drawn beforehand with :func:`draw_noise` (what
    the rollout does, for speed; same distribution).
    """
    state, reading = sensors_measure(params, state, inputs, key, noise=noise)
    return sensors_estimate(params, state, reading, inputs[1])


# ---------------------------------------------------------------------------------------- batched layout
#
# The same chain written on per-component scalars (what the batched rollout carries): under ``vmap``
# every value is then a (batch,) array, so no kernel loops over a minor axis of 2 or 3 (the beams, the
# Hampel window's channels, the Kalman blocks) and the loop state needs no layout changes between
# batch-major and batch-minor arrays.  Every float expression is the array code's, in the same order,
# so one vehicle gets the same numbers to the bit (tested against sensors_step); the arrays stay the
# reference and what the device side, the host loop and the firmware replay use.  The state is a dict
# of tuples of scalars: unpack_state / pack_state convert from and to SensorState.

def _at(x, i):
    """Component ``i`` of a parameter given as a scalar (shared by every component) or a vector."""
    x = jnp.asarray(x)
    return x if x.ndim == 0 else x.reshape(-1)[i if x.size > 1 else 0]


def _div(x, d, i):
    """x / component i of ``d`` as the array code computes it: XLA rewrites an array divided by a broadcast
    scalar as a multiplication by its reciprocal (not the same bits as the division), so a scalar ``d`` is
    applied that way here and a vector one is divided by."""
    d = jnp.asarray(d)
    return x * (1.0 / d.reshape(())) if d.size == 1 else x / d.reshape(-1)[i]


def _round_c(x, lsb, i, on: bool):
    """:func:`jaxauv.imu._round` of component i (the division as :func:`_div`)."""
    return jnp.round(_div(x, lsb, i)) * _at(lsb, i) if on else x


def _col(a):
    return tuple(a[i] for i in range(a.shape[0]))


def unpack_state(state: SensorState) -> dict:
    """A :class:`SensorState` as per-component scalars (the prefilled Hampel window only).

    Keys: ``drift``, ``reference`` (IMU, 3 each); ``window`` (7 x B, oldest first), ``last``, ``accepted``
    (Hampel, B each); ``sliding`` (the sliding average's arrays, as they are); ``mean`` (axis x (p, v)),
    ``cov`` (axis x row x column) of the Kalman prior; ``attitude``, ``fix``, ``estimate``, ``nu_prev``,
    ``attitude0``, ``tick``.
    """
    h = state.hampel
    if h.valid is not None:
        raise ValueError("sensors: the batched layout needs the prefilled Hampel window (sensors_init's)")
    return dict(drift=_col(state.imu.drift), reference=_col(state.imu.reference),
                window=tuple(_col(h.values[k]) for k in range(h.values.shape[0])),
                last=_col(h.last), accepted=_col(h.accepted), sliding=state.sliding,
                mean=tuple(_col(state.kalman.mean[i]) for i in range(2)),
                cov=tuple(tuple(_col(state.kalman.cov[i, j]) for j in range(2)) for i in range(2)),
                attitude=_col(state.attitude), fix=_col(state.fix), estimate=_col(state.estimate),
                nu_prev=_col(state.nu_prev), attitude0=_col(state.attitude0), tick=state.tick)


def pack_state(c: dict) -> SensorState:
    """The inverse of :func:`unpack_state`."""
    st = jnp.stack
    return SensorState(
        imu=IMUState(drift=st(c["drift"]), reference=st(c["reference"])),
        hampel=HampelState(values=st([st(r) for r in c["window"]]), valid=None, last=st(c["last"]),
                           accepted=st(c["accepted"])),
        sliding=c["sliding"],
        kalman=KalmanState(mean=st([st(m) for m in c["mean"]]), cov=st([st([st(r) for r in a]) for a in c["cov"]])),
        attitude=st(c["attitude"]), fix=st(c["fix"]), estimate=st(c["estimate"]), nu_prev=st(c["nu_prev"]),
        attitude0=st(c["attitude0"]), tick=c["tick"])


def split_noise(noise: SensorNoise) -> dict:
    """A :class:`SensorNoise` (any leading shape, e.g. (ticks,)) as per-component arrays of that shape."""
    b = noise.uniforms.shape[-1]
    return dict(imu=tuple(tuple(noise.imu[..., r, i] for i in range(3)) for r in range(4)),
                normals=tuple(noise.normals[..., i] for i in range(b + 1)),
                uniforms=tuple(noise.uniforms[..., i] for i in range(b)))


def inline_noise(params: Sensors, key, ticks: int) -> bool:
    """Whether :func:`tick_noise` gives the rollout's noise: under jax's default key and hash settings
    (those :func:`_random_bits` reproduces), else the rollout draws it whole with :func:`draw_noise`."""
    return _own_hash(key, ticks * ((_noise_sizes(params)[1] + 1) // 2))


def tick_noise(params: Sensors, key, tick, dtype, store=lambda t: t) -> dict:
    """Tick ``tick``'s noise as per-component scalars: ``split_noise(draw_noise(params, key, (ticks,)))``
    at that tick, to the bit, for any ``ticks`` (where :func:`inline_noise`).

    The hash is counter-based: word j of tick t is the hash of t * words + j, so each tick hashes
    its own words where they are used, and a batched rollout neither stores a (ticks, batch, 19)
    array of noise nor transposes it into per-component sequences; that storing and transposing cost
    more than the rest of the chain.  ``store`` keeps the uniforms, read by several kernels, computed once.
    """
    n_normal, n = _noise_sizes(params)
    n_words = (n + 1) // 2
    k = jax.random.key_data(key)
    count0 = jnp.asarray(tick).astype(jnp.uint32) * np.uint32(n_words)
    words = [_hash_words(k, count0 + np.uint32(j)) for j in range(n_words)]
    halves = [w >> UNIFORM_BITS for w in words] + [w & ((1 << UNIFORM_BITS) - 1) for w in words]
    u = [_to_uniform(h, dtype) for h in halves[:n]]
    z = [_normals(x) for x in u[:n_normal]]
    return dict(imu=tuple(tuple(z[3 * r + i] for i in range(3)) for r in range(4)), normals=tuple(z[12:]),
                uniforms=tuple(store(u[n_normal:])))


def _imu_components(p: IMU, c: dict, attitude, rates, accel, n):
    """:func:`jaxauv.imu.imu_step_with_noise` on components: (drift, (attitude, rates, accel))."""
    dt = jnp.result_type(attitude[0], p.attitude_noise)
    n_att, n_rate, n_acc, n_drift = n
    sqrt_t = jnp.sqrt(p.period)
    att, rat, acc, drift = [], [], [], []
    for i in range(3):
        a = attitude[i] - c["reference"][i] + _at(p.attitude_bias, i) + c["drift"][i] + _at(p.attitude_noise, i) * n_att[i]
        att.append(_round_c(wrap_angle(a), p.attitude_lsb, i, p.quantise).astype(dt))
        rat.append(_round_c(rates[i] + _at(p.rate_bias, i) + _at(p.rate_noise, i) * n_rate[i], p.rate_lsb, i,
                            p.quantise).astype(dt))
        acc.append(_round_c(accel[i] + _at(p.accel_noise, i) * n_acc[i], p.accel_lsb, i, p.quantise).astype(dt))
        d = c["drift"][i] + _at(p.attitude_drift, i) * _at(sqrt_t, i) * n_drift[i]
        drift.append(d.astype(c["drift"][i].dtype))
    return tuple(drift), (tuple(att), tuple(rat), tuple(acc))


def _ranges_components(params: Sensors, pipe: Pipe, eta, trig, noise: dict):
    """:func:`_sonar_readings` (with :func:`jaxauv.sonar.wall_distances`) one beam at a time; ``trig`` is
    :func:`jaxauv.dynamics._trig` of the attitude ``eta[3:6]``."""
    son = params.sonars
    s_dir, c_dir = sincos(son.angles + son.angle_errors)  # beam (y, z) = (cos, -sin), as beam_directions
    m = son.mounts
    radius2 = pipe.radius ** 2
    ranges, echo = [], []
    for b in range(son.angles.shape[-1]):
        _, py, pz = _body_to_earth(trig, m[b, 0], m[b, 1], m[b, 2])
        py, pz = py + eta[1], pz + eta[2]
        _, dy, dz = _body_to_earth(trig, 0.0, c_dir[b], -s_dir[b])
        true = beam_range(py, pz, dy, dz, radius2, son.max_range)
        noisy = (true + _at(params.range_noise, b) * noise["normals"][b]) * _at(params.sound_speed_ratio, b)
        noisy = _round_c(noisy, params.range_lsb, b, params.quantise)
        u = noise["uniforms"][b]
        dropped = u < _at(params.dropout, b)
        spiked = ~dropped & (u < _at(params.dropout, b) + _at(params.spike, b))
        ranges.append(jnp.where(spiked, son.max_range, noisy))
        echo.append(~dropped)
    return tuple(ranges), tuple(echo)


def _attitude_components(p, x, attitude, rates):
    """:func:`jaxauv.filters.attitude_filter_step` on components."""
    s_phi, c_phi = sincos(x[0])
    s_th, c_th = sincos(x[1])
    rp, rq, rr = rates
    lateral = rq * s_phi + rr * c_phi
    c_th = guard_cos(c_th)
    ts = p.period.astype(x[0].dtype)
    k = p.gain.astype(x[0].dtype)
    pred = (x[0] + ts * (rp + lateral * s_th / c_th), x[1] + ts * (rq * c_phi - rr * s_phi),
            x[2] + ts * lateral / c_th)
    est = [xi + k * wrap_angle(m - xi) for xi, m in zip(pred, attitude)]
    return (est[0], est[1], wrap_angle(est[2]))


def _hampel_components(p: Hampel, c: dict, ranges, valid, store=lambda t: t):
    """:func:`jaxauv.filters.hampel_step` on the prefilled window, one channel at a time, the median by
    :func:`jaxauv.filters.median_network` (compare-exchanges on scalars: the same selections)."""
    window, tests, xs, oks = [[] for _ in c["window"]], [], [], []
    for ch, x in enumerate(ranges):
        old = [row[ch] for row in c["window"]]
        x = x.astype(old[0].dtype)
        ok = valid[ch] & (x >= _at(p.lower, ch)) & (x <= _at(p.upper, ch))
        values = [jnp.where(ok, new, v) for new, v in zip(old[1:] + [x], old)]
        med = median_network(values)
        mad = median_network([jnp.abs(v - med) for v in values])
        threshold = jnp.maximum(_at(p.n_sigma, ch) * MAD_TO_SIGMA * mad, _at(p.floor, ch))
        tests.append((med, threshold))
        xs.append(x)
        oks.append(ok)
        for k, v in enumerate(values):
            window[k].append(v)
    # the medians stored before the decisions that read them: in a batch each output is its own kernel,
    # and the last value and the flag would each recompute both medians
    tests = store(tests)
    accepted = tuple(ok & (jnp.abs(x - med) <= thr) for ok, x, (med, thr) in zip(oks, xs, tests))
    last = tuple(jnp.where(a, x, old) for a, x, old in zip(accepted, xs, c["last"]))
    return tuple(tuple(r) for r in window), last, tuple(accepted)


def _triangulate3(ranges, ok, nominal: SonarArray, pipe_radius, previous, trig, min_quality=0.02,
                  store=lambda t: t):
    """:func:`jaxauv.sonar.triangulate` for three beams with (3, 3) mounts and an attitude (``trig``, its
    :func:`jaxauv.dynamics._trig`), on components."""
    dtype = ranges[0].dtype
    angles = jnp.broadcast_to(jnp.asarray(nominal.angles, dtype), (3,))
    mounts = jnp.asarray(nominal.mounts, dtype)
    s_dir, c_dir = sincos(angles)
    beam_ok, points = [], []
    for b in range(3):
        r = ranges[b]
        good = jnp.isfinite(r) & (r >= nominal.min_range) & (r <= nominal.max_range) & ok[b]
        r = jnp.where(good, r, 1.0)
        _, ey, ez = _body_to_earth(trig, mounts[b, 0], mounts[b, 1] + r * c_dir[b], mounts[b, 2] + r * -s_dir[b])
        beam_ok.append(good)
        points.append((ey, ez))
    p0, p1, p2 = points
    b_ = (p1[0] - p0[0], p1[1] - p0[1])
    c_ = (p2[0] - p0[0], p2[1] - p0[1])
    d_ = (c_[0] - b_[0], c_[1] - b_[1])
    sides2 = (b_[0] ** 2 + b_[1] ** 2) + (c_[0] ** 2 + c_[1] ** 2) + (d_[0] ** 2 + d_[1] ** 2)
    cross = b_[0] * c_[1] - b_[1] * c_[0]
    points, quality = store((points, 2.0 * np.sqrt(3.0) * jnp.abs(cross) / jnp.where(sides2 > 0, sides2, 1.0)))
    valid = beam_ok[0] & beam_ok[1] & beam_ok[2] & (quality >= min_quality)
    # an invalid reading is swapped for points on a centred circle before any division (as triangulate)
    rs, rc = sincos(jnp.asarray(2.0 * np.pi * np.arange(3) / 3, dtype))
    safe = [(jnp.where(valid, p[0], pipe_radius * rc[b]), jnp.where(valid, p[1], pipe_radius * -rs[b]))
            for b, p in enumerate(points)]
    p0, p1, p2 = safe
    b_ = (p1[0] - p0[0], p1[1] - p0[1])
    c_ = (p2[0] - p0[0], p2[1] - p0[1])
    n = (-b_[1], b_[0])
    l1 = (c_[0] * (c_[0] - b_[0]) + c_[1] * (c_[1] - b_[1])) / (2.0 * (b_[0] * c_[1] - b_[1] * c_[0]))
    centre = (p0[0] + 0.5 * b_[0] + l1 * n[0], p0[1] + 0.5 * b_[1] + l1 * n[1])
    prev = tuple(jnp.asarray(x, dtype) for x in previous)
    return (jnp.where(valid, -centre[0], prev[0]), jnp.where(valid, -centre[1], prev[1])), valid


def _kalman_components(p: KalmanFusion, mean, cov, z, accel, ok):
    """:func:`jaxauv.filters.kalman_step` one axis at a time: (mean, cov, filtered position, filtered velocity)."""
    dtype = mean[0][0].dtype
    r2 = jnp.broadcast_to(p.measurement_std, (2,)).astype(dtype) ** 2
    q2 = jnp.broadcast_to(p.accel_noise_density, (2,)).astype(dtype) ** 2
    T = p.period.astype(dtype)
    new_mean, new_cov, position, velocity = [], [], [], []
    for i in range(2):
        x0, x1 = mean[i]
        (p00, p01), (p10, p11) = cov[i]
        inv = 1.0 / (p00 + r2[i])  # the gain's (2,) / broadcast (2, 1) is a reciprocal times in XLA (see _div)
        k0 = jnp.where(ok, p00 * inv, 0.0)
        k1 = jnp.where(ok, p10 * inv, 0.0)
        innovation = z[i].astype(dtype) - x0
        x0, x1 = x0 + k0 * innovation, x1 + k1 * innovation
        u00, u01, u10, u11 = p00 - k0 * p00, p01 - k0 * p01, p10 - k1 * p00, p11 - k1 * p01
        p00, p01, p11 = 0.5 * (u00 + u00), 0.5 * (u01 + u10), 0.5 * (u11 + u11)
        position.append(x0)
        velocity.append(x1)
        a = accel[i].astype(dtype)
        new_mean.append((x0 + T * x1 + 0.5 * T * T * a, x1 + T * a))
        n00 = p00 + 2.0 * T * p01 + T * T * p11 + q2[i] * T ** 3 / 3.0
        n01 = p01 + T * p11 + q2[i] * T ** 2 / 2.0
        n11 = p11 + q2[i] * T
        new_cov.append(((n00, n01), (n01, n11)))
    return tuple(new_mean), tuple(new_cov), tuple(position), tuple(velocity)


def sensors_step_components(params: Sensors, c: dict, inputs: tuple[PlantState, Pipe], noise: dict, *,
                            rate: bool = False):
    """:func:`sensors_step` on the batched layout: ``c`` from :func:`unpack_state`, ``noise`` one tick of
    :func:`split_noise`.  Returns ``(c, (measurement (5,), fix_valid))``, the numbers of sensors_step; with
    ``rate`` ``(c, (measurement, fix_valid, rate (5,)))``, the rate that of ``SensorInfo.rate`` (only then
    is it computed, so the default program is the one without it)."""
    plant, pipe = inputs
    eta = tuple(plant.eta[i] for i in range(6))
    nu = tuple(plant.nu[i] for i in range(6))
    # device side: IMU (truth from the velocities' difference, as sensors_measure) and sonars
    w, v = nu[3:], nu[:3]
    cross = (w[1] * v[2] - w[2] * v[1], w[2] * v[0] - w[0] * v[2], w[0] * v[1] - w[1] * v[0])
    accel_body = tuple(_div(nu[i] - c["nu_prev"][i], params.imu.period, i) + cross[i] for i in range(3))
    drift, (imu_att, imu_rates, imu_acc) = _imu_components(params.imu, c, eta[3:6], nu[3:6], accel_body,
                                                           noise["imu"])
    # Shared values are stored before their readers (materialise, as the batched plant does): in a batch
    # each output is its own kernel, and each would recompute what it reads (the attitude's trigonometry
    # in every beam, wall point and Kalman entry).  Optimisation barriers do not stop that in this XLA.
    store = lambda tree: materialise(tree, eta[1])  # noqa: E731
    ranges, echo = _ranges_components(params, pipe, eta, store(_trig(eta[3], eta[4], eta[5])), noise)
    ranges = store(ranges)
    surge = nu[0] + params.surge_noise * noise["normals"][-1]

    # host side
    att = [imu_att[i] + c["attitude0"][i] for i in range(3)]
    attitude = (att[0], att[1], wrap_angle(att[2]))
    if params.attitude_filter is not None:
        attitude = _attitude_components(params.attitude_filter, c["attitude"], attitude, imu_rates)
    attitude = store(attitude)
    att_state = c["attitude"] if params.attitude_filter is None else attitude
    trig = store(_trig(*attitude))

    due = True if params.sonar_every == 1 else (c["tick"] % params.sonar_every) == 0
    window, last, accepted = _hampel_components(params.hampel, c, ranges, tuple(e & due for e in echo), store)
    if params.sonar_every > 1:
        window, last, accepted = jax.tree.map(lambda new, old: jnp.where(due, new, old), (window, last, accepted),
                                              (c["window"], c["last"], c["accepted"]))
    ok = tuple(a & due for a in accepted)
    nominal = params.nominal
    if nominal.angles.shape[-1] == 3:
        fix, valid = _triangulate3(last, ok, nominal, pipe.radius, c["fix"], trig, store=store)
    else:  # the circle fit of more beams stays on arrays
        fix, valid = triangulate(jnp.stack(last), nominal.angles, nominal.mounts, pipe_radius=pipe.radius,
                                 previous=jnp.stack(c["fix"]), valid_mask=jnp.stack(ok),
                                 min_range=nominal.min_range, max_range=nominal.max_range,
                                 attitude=jnp.stack(attitude))
        fix = _col(fix)
    # the flag stored too (as a float: materialise stores floats), or each of the filter's entries
    # recomputes the beams' and the triangle's tests
    valid = store(jnp.where(valid & due, 1.0, 0.0).astype(last[0].dtype)) > 0
    fix = tuple(jnp.where(valid, fix[k] - _at(params.bias_correction, k), c["fix"][k]) for k in range(2))
    fix = store(fix)

    sliding, mean, cov = c["sliding"], c["mean"], c["cov"]
    dtype = c["nu_prev"][0].dtype
    nan = jnp.full((), jnp.nan, dtype)
    velocity = (nan, nan)
    if params.estimator == "sliding":
        sliding, est = sliding_step(params.sliding, sliding, jnp.stack(fix), valid)
        if params.sonar_every > 1:
            sliding = jax.tree.map(lambda new, old: jnp.where(due, new, old), sliding, c["sliding"])
            est = jnp.where(due, est, jnp.stack(c["estimate"]))
        estimate = _col(est)
    elif params.estimator == "kalman":
        accel = store(_body_to_earth(trig, *imu_acc)[1:3])
        mean, cov, estimate, velocity = _kalman_components(params.kalman, mean, cov, fix, accel, valid)
    else:
        estimate = fix
    measurement = jnp.stack([surge.astype(dtype), estimate[0], estimate[1], attitude[1], attitude[2]])
    new = dict(c, drift=drift, window=window, last=last, accepted=accepted, sliding=sliding, mean=mean, cov=cov,
               attitude=att_state, fix=fix, estimate=estimate, nu_prev=nu, tick=c["tick"] + 1)
    if not rate:
        return new, (measurement.astype(dtype), valid)
    # filters.euler_angle_rates from the attitude's stored trigonometry (the same sincos)
    cf, sf, ct, _, _, _ = trig
    rates = jnp.stack([nan, *velocity, *pitch_yaw_rates(cf, sf, ct, imu_rates[1], imu_rates[2])]).astype(dtype)
    return new, (measurement.astype(dtype), valid, rates)
