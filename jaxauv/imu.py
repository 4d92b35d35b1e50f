"""BNO055 IMU model: fused attitude, body rates and linear acceleration (paper Sections IV, V).

The BNO055 runs its own sensor fusion and reports Euler angles, calibrated
gyro rates and gravity-free ("linear") acceleration as 16-bit integers:
1 deg = 16 LSB, 1 deg/s = 16 LSB, 1 m/s^2 = 100 LSB.  Each reading here is::

    attitude = Q(wrap(truth - reference + bias + drift + n_a), 1/16 deg)
    rates    = Q(omega + rate_bias + n_w, 1/16 deg/s)
    accel    = Q(a_body + n_l, 0.01 m/s^2)

with white Gaussian noises n, a random-walk ``drift`` on the attitude (the
fusion's slow heading/tilt drift) and ``Q`` hard rounding to the LSB.

``reference`` is the paper's reset (Fig. 7 block D): the Simulink model zeroes
the IMU on a rising edge at the start, so every angle is reported relative to
the attitude at reset, as a plain Euler-angle difference (what subtracting the
reading at reset gives).  The reset samples one noisy reading, so it leaves a
constant random offset of std ``attitude_noise``.  ``attitude_bias`` is the
error the reset does *not* remove (the ~1 deg pitch bias of Fig. 20).

Rounding has zero gradient almost everywhere: set ``quantise=False`` (static)
for gradient-based work.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from ._util import as_float, check_field, concrete_or_none, wrap_angle

DEG = math.pi / 180.0
EULER_LSB = DEG / 16.0
"""BNO055 Euler-angle resolution [rad] (1 deg = 16 LSB)."""
GYRO_LSB = DEG / 16.0
"""BNO055 angular-rate resolution [rad/s] (1 deg/s = 16 LSB)."""
ACCEL_LSB = 0.01
"""BNO055 linear-acceleration resolution [m/s^2] (1 m/s^2 = 100 LSB)."""


class IMU(eqx.Module):
    """BNO055 parameters.  The defaults are a noiseless, unbiased sensor with the BNO055's LSBs.

    Per-axis fields are a scalar or a (3,) array in (roll, pitch, yaw) /
    (p, q, r) / body (x, y, z) order.
    """

    attitude_noise: jax.Array = eqx.field(converter=as_float, default=0.0)
    """White noise std on each Euler angle [rad]."""
    rate_noise: jax.Array = eqx.field(converter=as_float, default=0.0)
    """White noise std on each body rate [rad/s]."""
    accel_noise: jax.Array = eqx.field(converter=as_float, default=0.0)
    """White noise std on each body-frame linear acceleration [m/s^2]."""
    attitude_bias: jax.Array = eqx.field(converter=as_float, default=(0.0, 0.0, 0.0))
    """(3,) constant offset on (roll, pitch, yaw) after the reset [rad]."""
    rate_bias: jax.Array = eqx.field(converter=as_float, default=(0.0, 0.0, 0.0))
    """(3,) constant offset on (p, q, r) [rad/s]."""
    attitude_drift: jax.Array = eqx.field(converter=as_float, default=0.0)
    """Random-walk std of the attitude drift [rad/sqrt(s)]."""
    attitude_lsb: jax.Array = eqx.field(converter=as_float, default=EULER_LSB)
    """Euler-angle resolution [rad]."""
    rate_lsb: jax.Array = eqx.field(converter=as_float, default=GYRO_LSB)
    """Rate resolution [rad/s]."""
    accel_lsb: jax.Array = eqx.field(converter=as_float, default=ACCEL_LSB)
    """Linear-acceleration resolution [m/s^2]."""
    period: jax.Array = eqx.field(converter=as_float, default=0.1)
    """Sample period [s] (the paper's 0.1 s loop)."""
    quantise: bool = eqx.field(static=True, default=True)
    """Round to the LSBs (hard, zero gradient); False for gradient use."""
    reset_samples: int = eqx.field(static=True, default=1)
    """Readings averaged at the reset (1 = the paper's single sample; n divides its error by sqrt(n))."""

    def __check_init__(self):
        units = {"attitude_noise": "rad", "rate_noise": "rad/s", "accel_noise": "m/s^2",
                 "attitude_bias": "rad", "rate_bias": "rad/s", "attitude_drift": "rad/sqrt(s)",
                 "attitude_lsb": "rad", "rate_lsb": "rad/s", "accel_lsb": "m/s^2", "period": "s"}
        for name, unit in units.items():
            v = concrete_or_none(getattr(self, name))
            if v is not None and v.shape not in ((), (1,), (3,)):
                raise ValueError(f"imu.{name} [{unit}] must be a scalar or (3,), got shape {v.shape}")
        for name in ("attitude_noise", "rate_noise", "accel_noise", "attitude_drift"):
            check_field(f"imu.{name}", getattr(self, name), unit=units[name], nonnegative=True)
        for name in ("attitude_bias", "rate_bias"):
            check_field(f"imu.{name}", getattr(self, name), unit=units[name])
        if not isinstance(self.reset_samples, int) or self.reset_samples < 1:
            raise ValueError(f"imu.reset_samples must be an int >= 1, got {self.reset_samples!r}")
        for name in ("attitude_lsb", "rate_lsb", "accel_lsb", "period"):
            check_field(f"imu.{name}", getattr(self, name), unit=units[name], positive=True)


def paper_imu(period: float = 0.1, quantise: bool = True) -> IMU:
    """A plausible BNO055 in the paper's 0.1 s loop.

    Datasheet-like: gyro noise density 0.014 deg/s/sqrt(Hz) over its ~32 Hz
    bandwidth gives ~0.08 deg/s, rounded up to 0.1 deg/s; accelerometer
    150 ug/sqrt(Hz) over ~62 Hz gives ~0.012 m/s^2, rounded up to 0.015 m/s^2
    for the fusion's gravity removal.  Assumptions (not in the datasheet or
    the paper): 0.1 deg attitude noise (fused output, ~1.6 LSB), attitude
    drift of 0.002 deg/sqrt(s) on roll/pitch (held by gravity) and
    0.02 deg/sqrt(s) on yaw (magnetometer unreliable in a steel pipe:
    ~0.4 deg std after the paper's 450 s run).  Biases are zero: they depend
    on the unit and its calibration; set them from measurements.
    """
    return IMU(attitude_noise=0.1 * DEG, rate_noise=0.1 * DEG, accel_noise=0.015,
               attitude_drift=jnp.array([0.002, 0.002, 0.02]) * DEG, period=period,
               quantise=quantise)


class IMUTruth(eqx.Module):
    """What the sensor senses (the plant's truth)."""

    attitude: jax.Array
    """(3,) Euler angles (phi, theta, psi) [rad]."""
    rates: jax.Array
    """(3,) body rates (p, q, r) [rad/s]."""
    accel: jax.Array
    """(3,) linear acceleration of the body origin, body frame, gravity excluded [m/s^2]."""


class IMUReading(eqx.Module):
    """What the BNO055 reports."""

    attitude: jax.Array
    """(3,) (roll, pitch, yaw) relative to the reset attitude, wrapped to [-pi, pi] [rad]."""
    rates: jax.Array
    """(3,) body rates (p, q, r) [rad/s]."""
    accel: jax.Array
    """(3,) body-frame linear acceleration [m/s^2]."""


class IMUState(eqx.Module):
    drift: jax.Array
    """(3,) current attitude drift [rad]."""
    reference: jax.Array
    """(3,) attitude captured at the reset [rad]."""


def imu_truth(eta, nu, nu_dot) -> IMUTruth:
    """Truth from the plant: attitude eta[3:6], rates nu[3:6], accel v' + omega x v (body frame)."""
    eta, nu, nu_dot = jnp.asarray(eta), jnp.asarray(nu), jnp.asarray(nu_dot)
    # body-frame velocity derivative misses the transport term omega x v
    accel = nu_dot[:3] + jnp.cross(nu[3:6], nu[:3])
    return IMUTruth(attitude=eta[3:6], rates=nu[3:6], accel=accel)


def _dtype(x, params: IMU):
    return jnp.result_type(x, params.attitude_noise)


def imu_init(params: IMU, eta0, key) -> IMUState:
    """Reset to zero at the start: the reference is one noisy reading of the initial attitude
    (or the mean of ``params.reset_samples`` readings taken at rest).

    ``eta0`` is the pose (6,) (x, y, z, phi, theta, psi) or the attitude (3,).
    """
    eta0 = jnp.asarray(eta0)
    if not jnp.issubdtype(eta0.dtype, jnp.floating):
        eta0 = as_float(eta0)
    if eta0.shape[-1] not in (3, 6):
        raise ValueError(f"imu_init: eta0 must be (6,) pose or (3,) attitude, got shape {eta0.shape}")
    att0 = eta0[..., 3:6] if eta0.shape[-1] == 6 else eta0
    dt = _dtype(att0, params)
    # the mean of n white readings at rest: the reset error shrinks as 1/sqrt(n)
    noise = params.attitude_noise / math.sqrt(params.reset_samples) * jax.random.normal(key, att0.shape, dt)
    ref = (att0 + noise).astype(dt)
    return IMUState(drift=jnp.zeros_like(ref), reference=ref)


def _round(x, lsb, on: bool):
    return jnp.round(x / lsb) * lsb if on else x


def imu_step(params: IMU, state: IMUState, truth: IMUTruth, *, key) -> tuple[IMUState, IMUReading]:
    """One BNO055 sample.  Returns ``(state, reading)``; the drift used is the one before the step."""
    dt = _dtype(truth.attitude, params)
    # one draw for all four noises: a single threefry + erfinv, cheaper to compile and run
    return imu_step_with_noise(params, state, truth, jax.random.normal(key, (4, 3), dt))


def imu_step_with_noise(params: IMU, state: IMUState, truth: IMUTruth, normals) -> tuple[IMUState, IMUReading]:
    """:func:`imu_step` with its (4, 3) standard normals given (attitude, rate, accel, drift rows).

    A rollout draws the noise of every tick in one call, which is much cheaper
    in a large batch than a PRNG call per tick.
    """
    dt = _dtype(truth.attitude, params)
    n_att, n_rate, n_acc, n_drift = normals[0], normals[1], normals[2], normals[3]
    att = truth.attitude - state.reference + params.attitude_bias + state.drift + params.attitude_noise * n_att
    # wrap before rounding so the output is an exact multiple of the LSB (it may land on -pi)
    att = _round(wrap_angle(att), params.attitude_lsb, params.quantise)
    rates = _round(truth.rates + params.rate_bias + params.rate_noise * n_rate, params.rate_lsb, params.quantise)
    accel = _round(truth.accel + params.accel_noise * n_acc, params.accel_lsb, params.quantise)
    drift = state.drift + params.attitude_drift * jnp.sqrt(params.period) * n_drift
    new = IMUState(drift=drift.astype(state.drift.dtype), reference=state.reference)
    return new, IMUReading(attitude=att.astype(dt), rates=rates.astype(dt), accel=accel.astype(dt))
