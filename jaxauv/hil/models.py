"""The simulator's stages as both ends of the Due link call them, and the wire form of a reading.

Both the emulated Due and the host loop are built from one scenario exactly
as :func:`jaxauv.simulate.rollout` builds its loop:

* the device side: :func:`jaxauv.plant.plant_substeps` (one control period)
  and :func:`jaxauv.sensors.sensors_measure` (IMU, ray casts, noise);
* the host side: :func:`jaxauv.sensors.sensors_estimate` (filters,
  triangulation, fusion) and :func:`jaxauv.controller.controller_step`.

Each is jitted once with its parameters as run-time arguments (not baked-in
constants, which XLA would fold differently from the rollout), and the
initial states and the noise come from the same PRNG split as the rollout,
so a lockstep run reproduces ``simulate`` of the same scenario and seed.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..controller import controller_init, controller_step
from ..dynamics import PlantInput, plant_constants
from ..imu import IMUReading
from ..io import ConfigError
from ..plant import pipe_substeps, plant_init
from ..sensors import SensorReading, draw_noise, perfect_measurement, sensors_estimate, sensors_init, sensors_measure
from ..simulate import controller_for, scenario_wall
from . import messages as M
from . import protocol as P

RANGE_UNIT_M = 0.001
"""Sonar ranges cross the wire in whole millimetres."""


@eqx.filter_jit
def _measure(sensors, state, plant, pipe, noise):
    return sensors_measure(sensors, state, (plant, pipe), noise=noise)


@eqx.filter_jit
def _estimate(sensors, state, reading, pipe):
    return sensors_estimate(sensors, state, reading, pipe)


@eqx.filter_jit
def _control(params, state, setpoint, measurement, rate):
    return controller_step(params, state, setpoint, measurement, rate if params.uses_rate else None)


@eqx.filter_jit
def _plant(consts, wall, plant, flows, current, dt, substeps):
    # the pipe wall as simulate has it (the same skip of far periods, so the same numbers)
    return pipe_substeps(consts, plant, PlantInput(flow_command=flows, current=current), dt, substeps, wall,
                         skip_far=True)[0]




class World:
    """One scenario's stages, initial states and noise, for either end of the link."""

    def __init__(self, vehicle, gains, scenario, seed: int, *, where: str = "scenario"):
        if scenario.sensors is None:
            raise ConfigError(f"{where}: [sensors] enabled: the hardware path needs the sensor chain "
                              "(the Due sends readings, not the true state); set enabled = true")
        rate = scenario.derivative_from_rate
        if (rate[1] or rate[2]) and scenario.sensors.estimator != "kalman":  # as the firmware (rate_axes)
            raise ConfigError(f"{where}: [controller] derivative_from_rate: sway and heave rates are the Kalman "
                              f"velocity; [sensors] estimator is {scenario.sensors.estimator!r}")
        if scenario.hold is not None:  # the Due's controller has no hold mode to run in lockstep with
            raise ConfigError(f"{where}: [controller] hold_band: the hardware path's controller has no hold "
                              "mode; leave the hold_* keys out")
        self.vehicle, self.gains, self.scenario, self.seed = vehicle, gains, scenario, seed
        self.sensors = scenario.sensors
        self.dtype = vehicle.mass.dtype
        self.period = float(np.asarray(scenario.control_period))
        self.controller = controller_for(vehicle, gains, scenario)
        self.consts = plant_constants(vehicle)
        self.wall = scenario_wall(vehicle, scenario)
        self.pipe = scenario.pipe
        self.current = scenario.current.astype(self.dtype)
        self.dt = scenario.dt.astype(self.dtype)
        self.setpoints = np.asarray(jnp.broadcast_to(scenario.setpoint.astype(self.dtype), (scenario.ticks, 5)))
        self.max_flow = float(np.asarray(vehicle.pumps.max_flow))
        self.max_range = float(np.asarray(self.sensors.nominal.max_range))
        self.plant0 = plant_init(vehicle, scenario.eta0, scenario.nu0)
        k0, self._k_run = jax.random.split(jax.random.key(seed))
        self.sensor_state0 = sensors_init(self.sensors, self.plant0, self.pipe, k0)
        self.controller_state0 = controller_init(self.controller, perfect_measurement(self.plant0))
        self._noise_blocks = {}

    # ------------------------------------------------------------ setpoints and noise
    def setpoint(self, tick: int):
        """The scenario's setpoint at a tick (the last one held past its end)."""
        return self.setpoints[min(tick, len(self.setpoints) - 1)]

    def noise(self, tick: int):
        """The sensor noise of a tick: the rollout's own draw for the scenario's ticks, then further
        blocks of the same length from keys folded off the run key (for longer real-time runs)."""
        n = self.scenario.ticks
        block, i = divmod(tick, n)
        if block not in self._noise_blocks:
            key = self._k_run if block == 0 else jax.random.fold_in(self._k_run, block)
            self._noise_blocks = {block: draw_noise(self.sensors, key, (n,), self.dtype)}
        return jax.tree.map(lambda x: x[i], self._noise_blocks[block])

    # ------------------------------------------------------------ the stages
    def measure(self, state, plant, tick: int):
        return _measure(self.sensors, state, plant, self.pipe, self.noise(tick))

    def estimate(self, state, reading):
        return _estimate(self.sensors, state, reading, self.pipe)

    def control(self, state, setpoint, measurement, controller=None, rate=None):
        """``controller_step``; ``rate`` (the estimator's ``SensorInfo.rate``) is read on the controller's
        derivative_from_rate axes and may be None when it has none."""
        params = self.controller if controller is None else controller
        if rate is None:
            if params.uses_rate:
                raise ValueError("World.control: the controller takes derivatives from rates; pass rate")
            rate = jnp.full((5,), jnp.nan, self.dtype)
        return _control(params, state, jnp.asarray(setpoint, self.dtype), measurement, jnp.asarray(rate, self.dtype))

    def warm_controller(self, controller):
        """Compile ``controller``'s step now: a GAINS_SET with other static options (the rate axes) is a
        new program, and compiling it inside the first armed period made the emulated Due miss its own
        command timeout (the firmware has nothing to compile).  Called while the Due is disarmed."""
        state = self.controller_state_for(controller)
        rate = jnp.zeros((5,), self.dtype) if controller.uses_rate else None
        jax.block_until_ready(self.control(state, self.setpoint(0), perfect_measurement(self.plant0),
                                           controller=controller, rate=rate))

    def controller_state_for(self, controller):
        """A controller's state at the scenario's start (a rate axis's filtered rate at 0)."""
        return controller_init(controller, perfect_measurement(self.plant0))

    def plant_period(self, plant, flows):
        return _plant(self.consts, self.wall, plant, jnp.asarray(flows, self.dtype), self.current, self.dt,
                      self.scenario.substeps)

    def warm_up(self):
        """Compile every stage once (before a port is opened, so the first period is not late)."""
        state, reading = self.measure(self.sensor_state0, self.plant0, 0)
        est, (meas, info) = self.estimate(self.sensor_state0, reading)
        _, flows = self.control(self.controller_state0, self.setpoint(0), meas, rate=info.rate)
        jax.block_until_ready(self.plant_period(self.plant0, flows))

    # ------------------------------------------------------------ pumps: flow <-> duty
    def duty_from_flows(self, flows) -> tuple[float, ...]:
        """Pump duty = flow / Q_max, in [0, 1] (the Due turns it into its PWM through its calibration)."""
        d = np.clip(np.asarray(flows, np.float64) / self.max_flow, 0.0, 1.0)
        return tuple(float(x) for x in d)

    def flows_from_duty(self, duty):
        return np.asarray(duty, np.float32).astype(self.dtype) * np.asarray(self.max_flow, self.dtype)

    # ------------------------------------------------------------ the wire
    def sensors_message(self, reading: SensorReading, *, seq: int, time_ms: int, flags: int) -> P.Sensors:
        ranges = np.asarray(reading.ranges, np.float64)
        echo = np.asarray(reading.echo, bool)
        mm = [int(min(round(r / RANGE_UNIT_M), M.NO_ECHO - 1)) if e and math.isfinite(r) else M.NO_ECHO
              for r, e in zip(ranges, echo)]
        f = lambda x: tuple(float(v) for v in np.asarray(x, np.float32))  # noqa: E731
        return P.Sensors(seq=seq & 0xFFFF, due_time_ms=time_ms & 0xFFFFFFFF, attitude_rad=f(reading.imu.attitude),
                         rates_radps=f(reading.imu.rates), accel_mps2=f(reading.imu.accel), imu_calibration=0xFF,
                         imu_age_ms=0, range_mm=tuple(mm), surge_mps=float(np.float32(reading.surge)),
                         flags=flags | M.SENSOR_FLAGS["surge_valid"])

    def reading_from_message(self, msg: P.Sensors) -> SensorReading:
        """The :class:`~jaxauv.sensors.SensorReading` a SENSORS frame carries (no echo: flagged, value unused)."""
        dt = self.dtype
        mm = np.asarray(msg.range_mm, np.int64)
        echo = mm != M.NO_ECHO
        # whole millimetres times the 1 mm LSB, in the chain's float type: the value the
        # quantised sonar model produced on the device side
        ranges = np.where(echo, mm.astype(np.float32).astype(dt) * np.asarray(RANGE_UNIT_M, dt),
                          np.asarray(self.max_range, dt))
        imu = IMUReading(attitude=jnp.asarray(msg.attitude_rad, dt), rates=jnp.asarray(msg.rates_radps, dt),
                         accel=jnp.asarray(msg.accel_mps2, dt))
        return SensorReading(imu=imu, ranges=jnp.asarray(ranges, dt), echo=jnp.asarray(echo),
                             surge=jnp.asarray(msg.surge_mps, dt))

    # ------------------------------------------------------------ gains on the wire
    def gains_message(self, gains=None, *, seq: int = 0) -> P.GainsSet:
        return gains_message(self.gains if gains is None else gains, self.scenario, seq=seq)

    def controller_from_message(self, msg) -> object:
        """The scenario's controller with the gains and options of a GAINS_SET / GAINS_ACK."""
        from ..pid import Gains

        g = Gains(P=jnp.asarray(msg.P, self.dtype), I=jnp.asarray(msg.I, self.dtype),
                  D=jnp.asarray(msg.D, self.dtype), N=jnp.asarray(msg.N, self.dtype))
        # the option bit, not the values, says whether there is a filter: tau = 0 passes u through but
        # can turn a -0 command into +0, so "no filter" is not the same arithmetic as tau = 0
        tau = (jnp.asarray(msg.command_tau_s, self.dtype) if msg.options & M.GAIN_OPTIONS["command_filter"]
               else None)
        rate = tuple(bool(msg.rate_axes & (1 << i)) for i in range(5))  # RATE_AXES: 1 << the axis's index
        return dataclasses.replace(self.controller, gains=g,
                                   output_limit=jnp.full((5,), msg.output_limit, self.dtype), command_tau=tau,
                                   derivative_from_rate=rate)


def options_bits(scenario) -> int:
    bits = 0
    o = M.GAIN_OPTIONS
    bits |= o["anti_windup"] if scenario.anti_windup else 0
    bits |= o["derivative_on_measurement"] if scenario.derivative_on_measurement else 0
    bits |= o["mixer_desaturate"] if scenario.mixer == "desaturate" else 0
    bits |= o["actuation_thrust"] if scenario.actuation == "thrust" else 0
    bits |= o["form_parallel"] if scenario.form == "parallel" else 0
    bits |= o["command_filter"] if scenario.command_filter is not None else 0
    return bits


def rate_bits(scenario) -> int:
    """GAINS_SET.rate_axes of a scenario's ``[controller] derivative_from_rate``."""
    return sum(1 << i for i, on in enumerate(scenario.derivative_from_rate) if on)


def gains_message(gains, scenario, *, seq: int = 0) -> P.GainsSet:
    """GAINS_SET for gains and a scenario's controller options (with its command low-pass, if any)."""
    f = lambda x: tuple(float(v) for v in np.asarray(x, np.float64))  # noqa: E731
    limit = np.asarray(scenario.output_limit, np.float64).ravel()
    tau = np.zeros(5) if scenario.command_filter is None else np.broadcast_to(scenario.command_filter, (5,))
    return P.GainsSet(seq=seq, P=f(gains.P), I=f(gains.I), D=f(gains.D), N=f(gains.N),
                      period_s=float(np.asarray(scenario.control_period)), output_limit=float(limit[0]),
                      options=options_bits(scenario), command_tau_s=f(tau), rate_axes=rate_bits(scenario))
