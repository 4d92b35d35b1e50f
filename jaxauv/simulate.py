"""Closed-loop rollout: setpoint -> controller -> pumps -> plant -> sensors, in one ``lax.scan``.

``simulate(vehicle, gains, scenario)`` is pure: it ``jit``s, ``vmap``s over any
float leaf of its arguments and differentiates with respect to gains and
coefficients.  The control tick is the outer scan; the plant substeps are an
inner scan.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._util import as_float, batch_options_key, check_field, concrete_or_none, materialise
from .controller import Controller, HoldMode, controller_init, controller_step, make_controller, rate_axes
from .dynamics import PlantInput, plant_constants
from .pid import Gains, check_filter
from .plant import near_wall, pipe_substeps, plant_init
from .sensors import (Sensors, draw_noise, inline_noise, perfect_measurement, perfect_rate, sensors_init, sensors_step,
                      sensors_step_components, split_noise, tick_noise, unpack_state)
from .sonar import Pipe, make_pipe, wall_clearance
from .vehicle import Vehicle
from .wall import check_reach, contact_angle, wall_constants


class Scenario(eqx.Module):
    """One closed-loop experiment: setpoints, environment, timing and controller options."""

    setpoint: jax.Array
    """(5,) or (ticks, 5) setpoints in AXES order [m/s, m, m, rad, rad]."""
    current: jax.Array
    """(3,) or (ticks, 3) water velocity in the earth frame [m/s], held over each control period."""
    eta0: jax.Array
    """(6,) initial position [m] and attitude [rad]."""
    nu0: jax.Array
    """(6,) initial body velocities [m/s, rad/s]."""
    dt: jax.Array
    """Plant step [s]."""
    smoothing: jax.Array
    """epsilon of the smooth logic [-]."""
    output_limit: jax.Array
    """PID output saturation, fraction of full flow [-]."""
    pipe: Pipe
    """The pipe the vehicle is in (its wall clearance is tracked)."""
    sensors: Sensors | None = None
    """The sensor chain, or None for perfect sensing."""
    pump_gain: jax.Array | None = None
    """(7,) delivered / commanded flow of each pump [-] (1 healthy, 0 stuck off); None is all healthy."""
    command_filter: jax.Array | None = None
    """(5,) time constant of the controller's low-pass on each axis's PID output [s]; None: no filter."""
    hold: HoldMode | None = None
    """The controller's hold-mode scheduling (:class:`jaxauv.controller.HoldMode`); None: none."""
    ticks: int = eqx.field(static=True, default=600)
    """Number of control periods."""
    substeps: int = eqx.field(static=True, default=10)
    """Plant steps per control period (control period = substeps * dt)."""
    logic: str = eqx.field(static=True, default="hard")
    mixer: str = eqx.field(static=True, default="desaturate")
    actuation: str = eqx.field(static=True, default="thrust")
    form: str = eqx.field(static=True, default="parallel")
    anti_windup: bool = eqx.field(static=True, default=True)
    derivative_on_measurement: bool = eqx.field(static=True, default=True)
    derivative_from_rate: tuple[bool, ...] = eqx.field(static=True, default=(False,) * 5)
    """(5,) per axis: the controller's derivative from the measured rate (:func:`jaxauv.controller.rate_axes`)."""

    def __check_init__(self):
        check_field("simulation.dt_s", self.dt, unit="s", positive=True)
        check_field("environment.current_mps", self.current, unit="m/s")
        check_field("setpoint", self.setpoint, unit="SI")
        check_field("initial", self.eta0, unit="SI")
        if self.pump_gain is not None:
            check_field("pump_gain", self.pump_gain, unit="-", nonnegative=True)
        if self.command_filter is not None:
            check_field("controller.command_filter_s", self.command_filter, unit="s", nonnegative=True)
        if self.ticks < 1 or self.substeps < 1:
            raise ValueError(f"simulation needs ticks >= 1 and substeps >= 1, got {self.ticks}, {self.substeps}")

    @property
    def control_period(self):
        return self.dt * self.substeps

    @property
    def duration(self):
        return self.control_period * self.ticks


def make_scenario(setpoint=(0.0, 0.0, 0.0, 0.0, 0.0), *, current=(0.0, 0.0, 0.0), eta0=None, nu0=None,
                  duration=60.0, dt=0.01, control_period=0.1, logic="hard", mixer="desaturate", actuation="thrust",
                  smoothing=0.05, output_limit=1.0, form="parallel", anti_windup=True,
                  derivative_on_measurement=True, pipe_diameter=0.8, sensors: Sensors | None = None,
                  command_filter=None, derivative_from_rate=None, dtype=None,
                  vehicle: Vehicle | None = None, hold: HoldMode | None = None) -> Scenario:
    """Build a :class:`Scenario` from SI values; the control period must be a multiple of dt.

    The default 0.8 m pipe is the built-in Table IV scenarios': the Table IV
    poses (0.1 m offsets, 10 deg pitch, 5 deg yaw) put the 1.15 m hull's nose
    0.25 m off the axis and its surface 0.30 m, so a 0.6 m pipe is the least
    they fit, and 0.8 m leaves room for overshoot (docs/model.md, "Pipe wall
    contact").  Setpoints (every row of a schedule) and the initial pose are
    refused with ``ValueError`` naming the keys if the hull of ``vehicle``
    (default: the paper's, 1.15 m long, 0.05 m radius) would reach beyond the
    wall there.  ``command_filter`` is the controller's low-pass time
    constant [s] (one, or five in AXES order; None: no filter).
    ``derivative_from_rate``: the axes whose derivative comes from the
    measured rate (:func:`jaxauv.controller.rate_axes`; None: none).
    ``hold``: the controller's hold mode (:func:`jaxauv.controller.make_hold`; None: none).
    """
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"simulation.duration_s must be finite and > 0, got {duration}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"simulation.dt_s must be finite and > 0, got {dt}")
    ratio = control_period / dt
    if not (np.isfinite(ratio) and ratio >= 1 and abs(ratio - round(ratio)) < 1e-6):
        raise ValueError(f"simulation.control_period_s ({control_period}) must be a whole multiple of dt_s ({dt})")
    substeps = int(round(ratio))
    ticks = int(round(duration / control_period))
    if ticks < 1:
        raise ValueError(f"simulation.duration_s ({duration}) is shorter than one control period")
    f = lambda x: as_float(x, dtype)  # noqa: E731
    check_poses(setpoint, eta0, pipe_diameter, vehicle)
    return Scenario(
        setpoint=f(setpoint), current=f(current), eta0=f(np.zeros(6) if eta0 is None else eta0),
        nu0=f(np.zeros(6) if nu0 is None else nu0), dt=f(dt), smoothing=f(smoothing),
        output_limit=f(output_limit), pipe=make_pipe(pipe_diameter), sensors=sensors, ticks=ticks, substeps=substeps, logic=logic, mixer=mixer, actuation=actuation,
        form=form, anti_windup=anti_windup, derivative_on_measurement=derivative_on_measurement,
        command_filter=None if command_filter is None else jnp.broadcast_to(f(command_filter), (5,)),
        derivative_from_rate=rate_axes(derivative_from_rate),
        hold=None if hold is None else jax.tree.map(f, hold),
    )


_POSE_KEYS = {"setpoint": ("sway_m", "heave_m", "pitch_deg", "yaw_deg"),
              "initial": ("y_m", "z_m", "pitch_deg", "yaw_deg")}


def check_poses(setpoint, eta0, pipe_diameter, vehicle: Vehicle | None = None, *, where=None) -> None:
    """Refuse (``ValueError`` naming the keys) setpoints or an initial pose the hull cannot take in the pipe.

    ``setpoint`` (5,) or (ticks, 5) in AXES order, ``eta0`` (6,) or None,
    SI; concrete values only (tracers pass).  ``where`` overrides the names
    ``[setpoint]`` / ``[initial]`` in the message (a tuning file's case).
    """
    diameter = concrete_or_none(pipe_diameter)
    sp = concrete_or_none(setpoint)
    if diameter is None or sp is None:
        return
    length = 1.15 if vehicle is None else concrete_or_none(vehicle.length)
    radius = 0.05 if vehicle is None else concrete_or_none(vehicle.radius)
    if length is None or radius is None:
        return
    geom = dict(pipe_radius=0.5 * float(diameter), half_length=0.5 * float(length), hull_radius=float(radius))
    sp = np.atleast_2d(np.asarray(sp, np.float64))
    if sp.shape[-1] == 5:
        check_reach(where or "[setpoint]", _POSE_KEYS["setpoint"], sp[:, 1], sp[:, 2], sp[:, 3], sp[:, 4], **geom)
    e = concrete_or_none(eta0) if eta0 is not None else None
    if e is not None and np.shape(e) == (6,):
        e = np.asarray(e, np.float64)
        check_reach("[initial]", _POSE_KEYS["initial"], e[1], e[2], e[4], e[5], **geom)


class Trajectory(eqx.Module):
    """A rollout sampled at every control tick, time on axis 0 (state at the start of the tick)."""

    t: jax.Array
    """(N,) time [s]."""
    eta: jax.Array
    """(N, 6) position [m] and attitude [rad]."""
    nu: jax.Array
    """(N, 6) body velocities [m/s] and rates [rad/s]."""
    setpoint: jax.Array
    """(N, 5) setpoints in AXES order (SI)."""
    measurement: jax.Array
    """(N, 5) what the controller saw, AXES order (SI)."""
    command: jax.Array
    """(N, 5) PID outputs, signed fraction of full flow."""
    flows: jax.Array
    """(N, 7) pump flows commanded at the tick [m^3/s]."""
    pump_flows: jax.Array
    """(N, 7) pump flows delivered at the start of the tick [m^3/s]."""
    wall_clearance: jax.Array
    """(N,) smallest hull-to-wall gap [m] at the tick's start; negative is penetration (contact)."""
    contact_force: jax.Array
    """(N,) peak wall contact force over the tick's substeps, the stronger end circle [N]; 0 = no contact."""
    contact_station: jax.Array
    """(N,) body x of that contact [m]: +l/2 the nose, -l/2 the tail; 0 when no contact."""
    contact_angle: jax.Array
    """(N,) its angle around the pipe looking forward [rad]: 0 right (+y), pi/2 top (-z); 0 when no contact."""
    fix_valid: jax.Array
    """(N,) whether the sonars gave a valid fix at the tick (all true with perfect sensing)."""
    faults: jax.Array
    """() controller samples with non-finite values (replaced by safe ones)."""


def controller_for(vehicle: Vehicle, gains: Gains, scenario: Scenario) -> Controller:
    """The controller a scenario runs with."""
    period = concrete_or_none(scenario.control_period)
    return make_controller(
        vehicle, gains, period=scenario.control_period if period is None else period,
        logic=scenario.logic, mixer=scenario.mixer, actuation=scenario.actuation, smoothing=scenario.smoothing,
        output_limit=scenario.output_limit, form=scenario.form, anti_windup=scenario.anti_windup,
        derivative_on_measurement=scenario.derivative_on_measurement, command_filter=scenario.command_filter,
        derivative_from_rate=scenario.derivative_from_rate, hold=scenario.hold,
    )


def scenario_wall(vehicle: Vehicle, scenario: Scenario):
    """The pipe wall's contact constants for this hull (None in open water), the scenario's logic deciding
    hard or smooth contact: what every plant of the closed loop steps with (simulation, emulated Due, PIL)."""
    pipe = scenario.pipe
    return None if pipe.wall is None else wall_constants(pipe.wall, pipe.radius, vehicle,
                                                         smooth=scenario.logic == "smooth")


_TRACES = {"rollout": 0}


def trace_count() -> int:
    """How many times :func:`rollout` has been traced (its Python body runs only when tracing)."""
    return _TRACES["rollout"]


def rollout(vehicle: Vehicle, gains: Gains, scenario: Scenario, *, key=None,
            vectorised: bool = False, gradient_window: int | None = None, skip_far: bool = False,
            batch_axis: str | tuple | None = None, flat_carry: bool = False,
            checkpoint_ticks: bool = False, unroll_substeps: int | bool = 1,
            _sensor_arrays: bool = False) -> Trajectory:
    """Un-jitted closed loop (compose it inside your own jit / vmap / grad).

    ``vectorised=True`` selects the plant layout made for ``jax.vmap`` over many
    scenarios (several times faster batched, slower alone; same numbers, see
    :mod:`jaxauv.plant`).  :func:`simulate_batch` sets it.

    ``key`` seeds the sensor noise; without it a scenario with sensors uses
    ``jax.random.key(scenario.sensors.seed)`` (:func:`run_key`), so a file's
    ``[sensors] seed`` gives the same run through the API as through the CLI.

    ``gradient_window`` (ticks) truncates backpropagation through time: the
    loop state is passed through ``stop_gradient`` every that many ticks, so a
    gradient sees the sensitivity of each window to its own parameters but not
    through earlier windows.  The forward values are unchanged.

    ``skip_far`` skips the wall contact's arithmetic in control periods when
    the hull is far from the wall (:func:`jaxauv.plant.pipe_substeps`): worth it
    for one vehicle (what :func:`simulate` sets).  Under a ``vmap`` whose
    ``axis_name`` is ``batch_axis`` (or several nested ones, a tuple) it pays too: the whole batch skips the
    contact in a period when no member is near the wall (one ``psum`` per
    tick), where a per-member cond would become a select that computes both.
    With the hard contact the values are the same as without skipping; with
    the smooth one the skipped force is below 1e-15 N (a 0.5 mm sigmoid times
    a softplus, both at least 20 widths off with the hull >= 1 cm from the wall).

    ``flat_carry`` carries the loop state as one flat float array and stacks
    the per-tick outputs as one (ticks, 40) array (:class:`_FlatLayout`):
    cheaper to differentiate on XLA:CPU, what the tuner's loss uses.  One
    vehicle gives the same values to the bit as the default tree of small
    leaves (tested); under ``vmap`` with sensors XLA fuses the chain
    differently and the last bit can move, so the forward entry points
    (:func:`simulate`, :func:`simulate_batch`, the verification) keep the tree.

    ``checkpoint_ticks`` wraps the tick in ``jax.checkpoint``: a reverse pass
    stores only the loop state of each tick and recomputes the tick's
    intermediates (its plant substeps included) on the way back.  The same
    arithmetic (values and derivatives agree to float rounding: XLA fuses the
    rematerialised program differently); only reverse mode's cost moves.

    ``unroll_substeps`` unrolls the plant's substep loop inside a tick
    (``lax.scan``'s ``unroll``: that many substeps per loop iteration, True
    for all of them): the same RK4 steps in the same order, values equal to
    float rounding; only the compiled loop's shape moves (the tuning loss's
    option, :class:`jaxauv.tune.LossConfig`).

    With ``vectorised`` the sensor chain runs on its batched layout too
    (:func:`jaxauv.sensors.sensors_step_components`, the same numbers);
    ``_sensor_arrays`` keeps it on the per-vehicle arrays (for the benchmark's side-by-side figure).
    """
    _TRACES["rollout"] += 1
    sensors = scenario.sensors
    sensor_components = vectorised and not _sensor_arrays
    if sensors is not None and key is None:
        key = run_key(scenario)  # the scenario's own seed; an explicit key wins
    params = controller_for(vehicle, gains, scenario)
    consts = plant_constants(vehicle)  # hoisted out of the time loop
    dtype = vehicle.mass.dtype
    setpoints = jnp.broadcast_to(scenario.setpoint.astype(dtype), (scenario.ticks, 5))
    currents = jnp.broadcast_to(scenario.current.astype(dtype), (scenario.ticks, 3))
    dt = scenario.dt.astype(dtype)

    pipe = scenario.pipe
    wall = scenario_wall(vehicle, scenario)
    hull_radius = vehicle.radius
    length = vehicle.length

    def tick(flat, xs):
        floats, others = flat
        if gradient_window:
            cut = xs[2] % gradient_window == 0
            floats = jax.tree.map(lambda x: jnp.where(cut, jax.lax.stop_gradient(x), x)
                                  if jnp.issubdtype(x.dtype, jnp.inexact) else x, floats)
        plant, ctrl, sens = carry_layout.unpack(floats, others)
        sp, noise, _, current = xs
        rate = None
        if sensors is None:
            meas, fix_valid = perfect_measurement(plant), jnp.ones((), bool)
            rate = perfect_rate(plant) if params.uses_rate else None
        elif sensor_components:
            if inline:  # this tick's noise hashed here (the same numbers as the whole draw)
                noise = tick_noise(sensors, k_run, xs[2], dtype, lambda t: materialise(t, plant.eta[1]))
            sens, (meas, fix_valid, *rates) = sensors_step_components(sensors, sens, (plant, pipe), noise,
                                                                      rate=params.uses_rate)
            rate = rates[0] if params.uses_rate else None
        else:
            sens, (meas, info) = sensors_step(sensors, sens, (plant, pipe), noise=noise)
            fix_valid = info.fix_valid
            rate = info.rate if params.uses_rate else None
        ctrl, flows = controller_step(params, ctrl, sp, meas, rate)
        delivered = flows if scenario.pump_gain is None else flows * scenario.pump_gain.astype(dtype)
        inputs = PlantInput(flow_command=delivered, current=current)
        if skip_far and wall is not None and batch_axis is not None:
            near = jax.lax.psum(near_wall(wall, plant, scenario.substeps * dt).astype(jnp.int32), batch_axis) > 0
            nxt, touch = jax.lax.cond(
                near, lambda: pipe_substeps(consts, plant, inputs, dt, scenario.substeps, wall, vectorised=vectorised,
                                            unroll=unroll_substeps),
                lambda: pipe_substeps(consts, plant, inputs, dt, scenario.substeps, None, vectorised=vectorised,
                                      unroll=unroll_substeps))
        else:
            nxt, touch = pipe_substeps(consts, plant, inputs, dt, scenario.substeps, wall, vectorised=vectorised,
                                       skip_far=skip_far, unroll=unroll_substeps)
        clearance = wall_clearance(pipe, hull_radius, plant.eta, length)
        hit = touch.force > 0  # (the angle's inputs are guarded too: atan2(0, 0) has a NaN gradient)
        angle = jnp.where(hit, contact_angle(touch.ny, jnp.where(hit, touch.nz, -1.0)), 0.0)
        out = (plant.eta, plant.nu, meas, ctrl.command, flows, plant.flows, clearance, touch.force, touch.station,
               angle)
        return carry_layout.pack((nxt, ctrl, sens)), (out_layout.pack(out), fix_valid)

    plant0 = plant_init(vehicle, scenario.eta0, scenario.nu0)
    if sensors is None:
        sens0, keys = None, jnp.zeros((scenario.ticks,), jnp.int32)
        meas0 = perfect_measurement(plant0)
    else:
        k0, k_run = jax.random.split(key)
        sens0 = sensors_init(sensors, plant0, pipe, k0)
        inline = sensor_components and inline_noise(sensors, k_run, scenario.ticks)
        if inline:
            keys = jnp.zeros((scenario.ticks,), jnp.int32)
        else:
            keys = draw_noise(sensors, k_run, (scenario.ticks,), dtype)  # one draw for the whole run
        if sensor_components:  # state and noise as per-component scalars (the batched layout)
            sens0 = unpack_state(sens0)
            keys = keys if inline else split_noise(keys)
        meas0 = perfect_measurement(plant0)  # the first estimate is the declared start
    ctrl0 = controller_init(params, meas0)
    carry0 = (plant0, ctrl0, sens0)
    carry_layout = _FlatLayout(carry0) if flat_carry else _TreeLayout()
    out_layout = _OUT if flat_carry else _TreeOutputs()
    (floats, others), (outs, fix_valid) = jax.lax.scan(
        jax.checkpoint(tick) if checkpoint_ticks else tick, carry_layout.pack(carry0),
        (setpoints, keys, jnp.arange(scenario.ticks), currents))
    _, ctrl, _ = carry_layout.unpack(floats, others)
    eta, nu, meas, cmd, flows, pump, clearance, force, station, angle = out_layout.unpack_stacked(outs)
    t = jnp.arange(scenario.ticks, dtype=dtype) * scenario.control_period.astype(dtype)
    return Trajectory(t=t, eta=eta, nu=nu, setpoint=setpoints, measurement=meas, command=cmd,
                      flows=flows, pump_flows=pump, wall_clearance=clearance, contact_force=force,
                      contact_station=station, contact_angle=angle, fix_valid=fix_valid, faults=ctrl.faults)


class _FlatLayout:
    """The scan carry as one flat float array plus its other leaves (ints, bools, keys).

    XLA:CPU handles a scan (and its derivatives) over a few large arrays much
    better than over dozens of small leaves; packing and unpacking is exact
    (concatenate and slice), so the values are those of the tree carry.
    The float leaves must share one dtype (the vehicle's).
    """

    def __init__(self, tree):
        leaves, self.treedef = jax.tree.flatten(tree)
        self.is_float = [jnp.issubdtype(x.dtype, jnp.inexact) for x in leaves]
        self.shapes = [x.shape for x, f in zip(leaves, self.is_float) if f]
        dtypes = {x.dtype for x, f in zip(leaves, self.is_float) if f}
        if len(dtypes) > 1:
            raise ValueError(f"rollout: the loop state mixes float dtypes {sorted(map(str, dtypes))}")
        self.sizes = [int(np.prod(sh)) for sh in self.shapes]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)

    def pack(self, tree):
        leaves = self.treedef.flatten_up_to(tree)
        floats = [jnp.ravel(x) for x, f in zip(leaves, self.is_float) if f]
        return jnp.concatenate(floats), tuple(x for x, f in zip(leaves, self.is_float) if not f)

    def unpack(self, floats, others):
        it_o = iter(others)
        out, k = [], 0
        for f in self.is_float:
            if f:
                a, b = self.offsets[k], self.offsets[k + 1]
                out.append(floats[a:b].reshape(self.shapes[k]))
                k += 1
            else:
                out.append(next(it_o))
        return jax.tree.unflatten(self.treedef, out)


class _TreeLayout:
    """The loop state and outputs as they are (the reference layout of :class:`_FlatLayout`)."""

    @staticmethod
    def pack(tree):
        return tree, ()

    @staticmethod
    def unpack(tree, others):
        return tree



class _TreeOutputs:
    """The per-tick outputs as they are (the reference layout of :class:`_OutLayout`)."""

    @staticmethod
    def pack(outs):
        return outs

    @staticmethod
    def unpack_stacked(outs):
        return outs


class _OutLayout:
    """The per-tick float outputs packed into one row, unpacked from the stacked (ticks, width) array."""

    def __init__(self, sizes):
        self.sizes = sizes
        self.offsets = np.concatenate([[0], np.cumsum([max(n, 1) for n in sizes])]).astype(int)

    def pack(self, outs):
        return jnp.concatenate([jnp.reshape(x, (-1,)) for x in outs])

    def unpack_stacked(self, rows):
        return tuple(rows[:, a] if n == 0 else rows[:, a:a + n]
                     for a, n in zip(self.offsets[:-1], self.sizes))


# eta, nu, measurement, command, flows, delivered flows (vectors); clearance, contact force, station, angle
# (scalars, size 0 here meaning "one column, squeezed")
_OUT = _OutLayout([6, 6, 5, 5, 7, 7, 0, 0, 0, 0])


_rollout_jit = eqx.filter_jit(rollout)


def run_key(scenario: Scenario, index=None):
    """The PRNG key a run draws its sensor noise from when it is given none.

    ``jax.random.key(seed)`` with the scenario's ``sensors.seed``; for run
    ``index`` of a batch, ``jax.random.fold_in(jax.random.key(seed), index)``,
    so the runs of one batch see different noise even when they share a seed.
    Works on traced seeds and indices (no retrace per seed).
    """
    key = jax.random.key(scenario.sensors.seed)
    return key if index is None else jax.random.fold_in(key, index)


def simulate(vehicle: Vehicle, gains: Gains, scenario: Scenario, *, key=None) -> Trajectory:
    """Run the closed loop (jitted; traces once per shapes and static options).

    Checks what can only be checked on concrete values (the derivative filter's
    N Ts range) and then calls the compiled rollout.  Inside your own
    ``jit``/``vmap``/``grad``, call it the same way: the checks skip tracers.
    """
    period = concrete_or_none(scenario.control_period)
    if period is not None:
        check_filter(gains, float(period))
    if key is None and scenario.sensors is not None:
        key = run_key(scenario)  # made outside the compiled rollout: keyed and unkeyed calls share one compile
    return _rollout_jit(vehicle, gains, scenario, key=key, skip_far=True)


def _batch(vehicle, gains, scenario, keys, in_axes):
    def one(v, g, s, k):
        return rollout(v, g, s, key=k, vectorised=True)
    return jax.vmap(one, in_axes=in_axes)(vehicle, gains, scenario, keys)


@functools.cache
def _batch_jitted(options: tuple):
    return jax.jit(_batch, static_argnames=("in_axes",), compiler_options=dict(options) or None)


def _batch_jit(vehicle, gains, scenario, keys, in_axes):
    # the batched rollout's XLA options (wider CPU vectors; same bits) chosen at the call, not at import
    return _batch_jitted(batch_options_key())(vehicle, gains, scenario, keys, in_axes=in_axes)


def _batch_size(args, in_axes):
    sizes = {int(leaf.shape[0]) for arg, ax in zip(args, in_axes) if ax is not None
             for leaf in jax.tree.leaves(arg) if hasattr(leaf, "shape") and leaf.ndim > 0}
    if len(sizes) != 1:
        raise ValueError(f"simulate_batch: the batched arguments need one common leading size, got {sorted(sizes)}")
    return sizes.pop()


def simulate_batch(vehicle: Vehicle, gains: Gains, scenario: Scenario, *, keys=None,
                   in_axes=(0, 0, 0)) -> Trajectory:
    """Many closed loops in one jitted ``vmap`` (the batched layout of the plant).

    ``in_axes`` is ``jax.vmap``'s, one entry per argument: 0 where that argument
    is a stacked batch (leading axis on every leaf), None where it is shared,
    e.g. ``simulate_batch(vehicles, gains, scenario, in_axes=(0, None, None))``.
    ``keys`` (batch,) PRNG keys, one per run, seed the sensor noise; without
    them run ``i`` draws from ``jax.random.fold_in(jax.random.key(seed), i)``
    with its scenario's ``sensors.seed`` (:func:`run_key`), so the runs see
    different noise and the same call gives the same batch.  Returns a
    :class:`Trajectory` with a leading batch axis.
    """
    period = concrete_or_none(scenario.control_period)
    if period is not None:
        check_filter(gains, float(np.max(period)))
    if keys is None:
        if scenario.sensors is None:
            return _batch_jit(vehicle, gains, scenario, None, tuple(in_axes) + (None,))
        index = jnp.arange(_batch_size((vehicle, gains, scenario), in_axes), dtype=jnp.uint32)
        # the keys are made here, not inside the compiled batch, so both ways of calling share one compile
        keys = jax.vmap(lambda seed, i: jax.random.fold_in(jax.random.key(seed), i),
                        in_axes=(in_axes[2], 0))(scenario.sensors.seed, index)
    return _batch_jit(vehicle, gains, scenario, keys, tuple(in_axes) + (0,))
