"""The sensor chain split at the wire, for the firmware: raw readings in, the controller's measurement out.

``sensors_step`` draws the readings and filters them in one function.  On the
Due the readings come from the BNO055 and the sonars and only the filtering
runs onboard, so this module cuts the chain where the wire is:

    raw_readings(sensors, state, plant, pipe, noise) -> (state, RawReadings)
    estimator_step(sensors, pipe_radius, state, raw) -> (state, (measurement, info))

and the two together are ``sensors_step`` (tested equal).  The C firmware
(``hardware/firmware/estimator.c``) is the same estimator and the golden
vectors of :mod:`jaxauv.firmware_export` prove it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._util import wrap_angle
from .dynamics import PlantState
from .filters import accel_to_pipe, attitude_filter_step, hampel_step, kalman_step, sliding_step
from .imu import IMUTruth, imu_step_with_noise
from .sensors import SensorInfo, SensorNoise, Sensors, SensorState, _sonar_readings, _stage
from .sonar import Pipe, triangulate


class RawReadings(eqx.Module):
    """One tick of what the sensors report, before any filtering (what a SENSORS frame carries)."""

    attitude: jax.Array
    """(3,) BNO055 Euler angles relative to its reset (roll, pitch, yaw) [rad]."""
    rates: jax.Array
    """(3,) body rates (p, q, r) [rad/s]."""
    accel: jax.Array
    """(3,) body-frame linear acceleration [m/s^2]."""
    ranges: jax.Array
    """(B,) sonar ranges as reported (max_range for a spike) [m]."""
    echo: jax.Array
    """(B,) bool: the sonar heard an echo."""
    surge: jax.Array
    """() surge-speed reading [m/s]."""


def raw_readings(params: Sensors, state: SensorState, plant: PlantState, pipe: Pipe, noise: SensorNoise):
    """The readings of one tick (the first half of ``sensors_step``).  Returns ``(state, raw)``.

    Only the IMU's drift and the previous velocities (for the acceleration)
    change in ``state``; the estimator's parts are left for :func:`estimator_step`.
    """
    nu = plant.nu
    accel_body = (nu[:3] - state.nu_prev[:3]) / params.imu.period + jnp.cross(nu[3:], nu[:3])
    truth = IMUTruth(attitude=plant.eta[3:6], rates=nu[3:], accel=accel_body)
    imu_state, reading = _stage(*imu_step_with_noise(params.imu, state.imu, truth, noise.imu))
    ranges, echo = _stage(*_sonar_readings(params, pipe, plant.eta, noise))
    surge = nu[0] + params.surge_noise * noise.normals[-1]
    raw = RawReadings(attitude=reading.attitude, rates=reading.rates, accel=reading.accel, ranges=ranges,
                      echo=echo, surge=surge.astype(nu.dtype))
    return eqx.tree_at(lambda s: (s.imu, s.nu_prev), state, (imu_state, nu)), raw


def estimator_step(params: Sensors, pipe_radius, state: SensorState, raw: RawReadings):
    """The onboard estimator: raw readings -> the controller's (5,) measurement (second half of ``sensors_step``).

    Returns ``(state, (measurement, info))``; the same operations in the same
    order as ``sensors_step``, and the same fusion barriers between its stages
    (XLA's rounding can depend on what it fuses), so the two agree to the bit.
    """
    attitude = raw.attitude + state.attitude0
    attitude = jnp.stack([attitude[0], attitude[1], wrap_angle(attitude[2])])
    if params.attitude_filter is None:
        att_state = state.attitude
    else:
        att_state, attitude = attitude_filter_step(params.attitude_filter, state.attitude, (attitude, raw.rates))
    attitude, att_state = _stage(attitude, att_state)
    due = True if params.sonar_every == 1 else (state.tick % params.sonar_every) == 0
    hampel, filtered = _stage(*hampel_step(params.hampel, state.hampel, raw.ranges, raw.echo & due))
    if params.sonar_every > 1:
        hampel = jax.tree.map(lambda new, old: jnp.where(due, new, old), hampel, state.hampel)
    ok = hampel.accepted & due
    fix, valid = triangulate(filtered, params.nominal.angles, params.nominal.mounts, pipe_radius=pipe_radius,
                             previous=state.fix, valid_mask=ok, min_range=params.nominal.min_range,
                             max_range=params.nominal.max_range, attitude=attitude)
    valid = valid & due
    fix, valid = _stage(jnp.where(valid, fix - params.bias_correction, state.fix), valid)
    sliding, kalman = state.sliding, state.kalman
    if params.estimator == "sliding":
        sliding, estimate = sliding_step(params.sliding, state.sliding, fix, valid)
        if params.sonar_every > 1:
            sliding = jax.tree.map(lambda new, old: jnp.where(due, new, old), sliding, state.sliding)
            estimate = jnp.where(due, estimate, state.estimate)
    elif params.estimator == "kalman":
        accel = accel_to_pipe(attitude, raw.accel)
        kalman, est = kalman_step(params.kalman, state.kalman, fix, accel, valid)
        estimate = est.position
    else:
        estimate = fix
    measurement = jnp.stack([raw.surge, estimate[0], estimate[1], attitude[1], attitude[2]])
    new = SensorState(imu=state.imu, hampel=hampel, sliding=sliding, kalman=kalman, attitude=att_state, fix=fix,
                      estimate=estimate, nu_prev=state.nu_prev, attitude0=state.attitude0, tick=state.tick + 1)
    return new, (measurement.astype(raw.surge.dtype), SensorInfo(ranges=filtered, fix=fix, fix_valid=valid))
