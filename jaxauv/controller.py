"""The controller: PID per axis -> jet switching logic -> pump flows.

``controller_step`` is *the* controller.  The simulation calls it every
control period, and the hardware runner calls the same function at 10 Hz.  It
is pure, has no Python branching on values, and needs only what a
microcontroller has (adds, multiplies, a square root, tanh/atan2 only in the
smooth and yaw-wrap paths), in float32 or float64.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._util import as_float, check_field, concrete_or_none, wrap_angle
from .jets import AXES, axis_flows_squared, mix
from .pid import Gains, PIDState, check_filter, pid_init, pid_step
from .vehicle import Vehicle

_YAW = AXES.index("yaw")

RATE_AXES = ("sway", "heave", "pitch", "yaw")
"""Axes whose measurement has a measured rate (the Kalman velocity, the gyro's Euler rates); surge has none."""


def rate_axes(spec) -> tuple[bool, ...]:
    """The (5,) static mask of ``derivative_from_rate``: None or False (no axis), True (every axis in
    :data:`RATE_AXES`), a list of axis names, or five bools in AXES order."""
    if spec is None or spec is False:
        return (False,) * len(AXES)
    if spec is True:
        return tuple(axis in RATE_AXES for axis in AXES)
    spec = tuple(spec)
    if len(spec) == len(AXES) and all(isinstance(v, (bool, np.bool_)) for v in spec):
        mask = tuple(bool(v) for v in spec)
    elif all(isinstance(v, str) for v in spec):
        unknown = [v for v in spec if v not in AXES]
        if unknown:
            raise ValueError(f"controller.derivative_from_rate: unknown axes {unknown}; axes are {', '.join(AXES)}")
        mask = tuple(axis in spec for axis in AXES)
    else:
        raise ValueError("controller.derivative_from_rate must be true, false, a list of axis names or "
                         f"{len(AXES)} booleans, got {spec!r}")
    return mask


class HoldMode(eqx.Module):
    """Hold-mode scheduling per axis (opt-in, ``[controller] hold_*``): quiet while holding, fast while stepping.

    The mode reads a low-passed error, e_f[k] = e_f[k-1] + b (e[k] - e_f[k-1]),
    b = Ts / (``error_tau`` + Ts), so the estimator's noise does not decide it.
    An axis enters hold once |e_f| has stayed below ``band`` for ``dwell_s``
    (that many consecutive control samples, this one included) and leaves it on
    the first sample with |e_f| above ``release`` (>= band: the hysteresis keeps
    it from chattering between modes); a step moves e_f by b times the step at
    once, so a new command past the release band leaves hold on its first sample.
    While holding, with s = ``gain_scale``: the P path reads s e + (1 - s) e_f,
    so the full P acts on the slow part of the error (the stiffness that holds
    the vehicle against the current) and s P on the fast part (the noise); the
    D path is multiplied by s; the integrator is untouched; and the command
    passes a first-order low-pass of time constant ``tau`` whose state is the
    last command, so it moves by Ts / (tau + Ts) of any change in the PID
    output, at the switch too (no jump).  The mode is logic on data
    (``jnp.where``); the smooth logic keeps it hard, so a tuner sees it as data,
    not as something to differentiate.
    """

    band: jax.Array
    """(5,) enter band on the filtered |error| [m/s, m, m, rad, rad]; 0 never enters."""
    release: jax.Array
    """(5,) leave band on the filtered |error| [m/s, m, m, rad, rad], >= band."""
    dwell_s: jax.Array
    """(5,) time the filtered error must stay inside ``band`` before hold [s], at least one control period."""
    tau: jax.Array
    """(5,) command low-pass time constant while holding [s] (0 passes the PID output through)."""
    gain_scale: jax.Array
    """(5,) while holding: the fast part of the P path and the D path are multiplied by it [-], in (0, 1]."""
    error_tau: jax.Array
    """(5,) time constant of the low-pass on the error that the mode reads [s] (0: the raw error)."""

    def __check_init__(self):
        check_field("controller.hold_band", self.band, unit="SI", nonnegative=True)
        check_field("controller.hold_release_band", self.release, unit="SI", nonnegative=True)
        check_field("controller.hold_dwell_s", self.dwell_s, unit="s", positive=True)
        check_field("controller.hold_command_filter_s", self.tau, unit="s", nonnegative=True)
        check_field("controller.hold_gain_scale", self.gain_scale, unit="-", positive=True)
        check_field("controller.hold_error_filter_s", self.error_tau, unit="s", nonnegative=True)
        for name in ("band", "release", "dwell_s", "tau", "gain_scale", "error_tau"):
            v = concrete_or_none(getattr(self, name))
            if v is not None and v.shape[-1:] != (len(AXES),):
                raise ValueError(f"controller.hold {name} must have {len(AXES)} entries, got shape {v.shape}")
        band, release = concrete_or_none(self.band), concrete_or_none(self.release)
        if band is not None and release is not None and np.any(release < band):
            raise ValueError("controller.hold_release_band must be >= hold_band on every axis (hysteresis)")
        scale = concrete_or_none(self.gain_scale)
        if scale is not None and np.any(scale > 1.0):
            raise ValueError("controller.hold_gain_scale must be in (0, 1] (hold lowers the gains)")


def make_hold(band, release=None, dwell_s=2.0, command_filter=0.0, gain_scale=1.0, error_filter=0.0,
              dtype=None) -> HoldMode:
    """A :class:`HoldMode` from SI values, each one for all axes or five in AXES order;
    ``release`` defaults to twice ``band``."""
    f = lambda x: jnp.broadcast_to(as_float(x, dtype), (len(AXES),))  # noqa: E731
    band = f(band)
    return HoldMode(band=band, release=2.0 * band if release is None else f(release), dwell_s=f(dwell_s),
                    tau=f(command_filter), gain_scale=f(gain_scale), error_tau=f(error_filter))


class HoldState(eqx.Module):
    error: jax.Array
    """(5,) the low-passed error the mode reads [m/s, m, m, rad, rad]."""
    count: jax.Array
    """(5,) consecutive samples with the filtered |error| inside the hold band, capped at the dwell [samples]."""
    mode: jax.Array
    """(5,) bool, the axis is in hold mode."""


def hold_step(hold: HoldMode, state: HoldState, error, period):
    """The mode logic of one sample: ``(state, mode)`` from this sample's ``error`` (5,).

    Enters when the count of consecutive samples with the filtered |error| inside ``band`` (this one
    included) reaches ``round(dwell_s / period)``; leaves when the filtered |error| exceeds ``release``."""
    b = period / (hold.error_tau + period)
    ef = state.error + b * (error - state.error)
    dwell = jnp.maximum(jnp.round(hold.dwell_s / period), 1.0)
    inside = jnp.abs(ef) < hold.band
    count = jnp.where(inside, jnp.minimum(state.count + 1.0, dwell), 0.0)
    mode = jnp.where(state.mode, jnp.abs(ef) <= hold.release, count >= dwell)
    return HoldState(error=ef, count=count, mode=mode), mode


class Controller(eqx.Module):
    """Everything ``controller_step`` needs: gains, the switching table, limits, options."""

    gains: Gains
    switching_table: jax.Array
    """(10, 7) flow ratios, rows +X -X +Y -Y +Z -Z +M -M +N -N."""
    max_flow: jax.Array
    """Q_max of one pump [m^3/s]."""
    period: jax.Array
    """Ts, controller sample time [s]."""
    output_limit: jax.Array
    """(5,) PID output saturation, fraction of full flow [-]."""
    smoothing: jax.Array
    """epsilon of the smooth logic [-] (fraction of full command)."""
    command_tau: jax.Array | None = None
    """(5,) time constant of a first-order low-pass on each axis's PID output, before the
    switching logic [s]; 0 passes the output through, None has no filter (the paper's controller)."""
    logic: str = eqx.field(static=True, default="hard")
    mixer: str = eqx.field(static=True, default="desaturate")
    actuation: str = eqx.field(static=True, default="thrust")
    form: str = eqx.field(static=True, default="parallel")
    anti_windup: bool = eqx.field(static=True, default=True)
    derivative_on_measurement: bool = eqx.field(static=True, default=True)
    derivative_from_rate: tuple[bool, ...] = eqx.field(static=True, default=(False,) * len(AXES))
    """(5,) per axis: take the derivative path from the measured rate passed to ``controller_step``
    (see :mod:`jaxauv.pid`) instead of differencing the measurement."""
    hold: HoldMode | None = None
    """Hold-mode scheduling (:class:`HoldMode`); None: none (the paper's controller)."""

    def __check_init__(self):
        if self.logic not in ("hard", "smooth"):
            raise ValueError(f"controller.logic must be 'hard' or 'smooth', got {self.logic!r}")
        if self.mixer not in ("clip", "desaturate"):
            raise ValueError(f"controller.mixer must be 'clip' or 'desaturate', got {self.mixer!r}")
        if self.actuation not in ("flow", "thrust"):
            raise ValueError(f"controller.actuation must be 'flow' or 'thrust', got {self.actuation!r}")
        if self.form not in ("parallel", "ideal"):
            raise ValueError(f"controller.form must be 'parallel' or 'ideal', got {self.form!r}")
        check_field("controller.period (control_period_s)", self.period, unit="s", positive=True)
        check_field("controller.smoothing", self.smoothing, unit="-", positive=True)
        check_field("controller.output_limit", self.output_limit, unit="-", positive=True)
        check_field("controller.max_flow", self.max_flow, unit="m^3/s", positive=True)
        if self.command_tau is not None:
            check_field("controller.command_filter_s", self.command_tau, unit="s", nonnegative=True)
        if len(self.derivative_from_rate) != len(AXES):
            raise ValueError(f"controller.derivative_from_rate must have {len(AXES)} entries, "
                             f"got {len(self.derivative_from_rate)}")
        bad = [a for a, on in zip(AXES, self.derivative_from_rate) if on and a not in RATE_AXES]
        if bad:
            raise ValueError(f"controller.derivative_from_rate: {bad} has no measured rate; only {', '.join(RATE_AXES)}")
        if any(self.derivative_from_rate) and not self.derivative_on_measurement:
            raise ValueError("controller.derivative_from_rate needs derivative_on_measurement = true "
                             "(a rate is the measurement's derivative, not the error's)")

    @property
    def uses_rate(self) -> bool:
        """Whether ``controller_step`` needs the ``rate`` input."""
        return any(self.derivative_from_rate)


class ControllerState(eqx.Module):
    pid: PIDState
    command: jax.Array
    """(5,) last per-axis command, signed fraction of full flow: logged, held on a bad sample, and the
    state of the command low-pass."""
    faults: jax.Array
    """Count of samples whose error or output was non-finite and was replaced."""
    hold: HoldState | None = None
    """The hold mode's state when the controller has one (None otherwise: the same pytree as without)."""


def make_controller(vehicle: Vehicle, gains: Gains, *, period=0.1, logic="hard", mixer="desaturate", actuation="thrust",
                    smoothing=0.05, output_limit=1.0, form="parallel", anti_windup=True,
                    derivative_on_measurement=True, command_filter=None, derivative_from_rate=None,
                    hold: HoldMode | None = None) -> Controller:
    """Assemble a :class:`Controller` for a vehicle (checks N Ts when values are concrete).

    ``command_filter`` is the low-pass time constant [s], one for all axes or
    five in AXES order, or None for no filter.  ``derivative_from_rate``: see
    :func:`rate_axes`.  ``hold``: a :class:`HoldMode` (:func:`make_hold`) or None.
    """
    p = concrete_or_none(period)
    if p is not None:
        check_filter(gains, float(p))
        dwell = None if hold is None else concrete_or_none(hold.dwell_s)
        if dwell is not None and np.any(dwell < float(p) * (1 - 1e-9)):
            raise ValueError(f"controller.hold_dwell_s must be at least one control period ({float(p):g} s)")
    dtype = vehicle.mass.dtype
    return Controller(
        gains=gains, switching_table=vehicle.switching_table, max_flow=vehicle.pumps.max_flow,
        period=as_float(period, dtype), output_limit=jnp.broadcast_to(as_float(output_limit, dtype), (5,)),
        smoothing=as_float(smoothing, dtype),
        command_tau=None if command_filter is None else jnp.broadcast_to(as_float(command_filter, dtype), (5,)),
        logic=logic, mixer=mixer, actuation=actuation, form=form,
        anti_windup=anti_windup, derivative_on_measurement=derivative_on_measurement,
        derivative_from_rate=rate_axes(derivative_from_rate),
        hold=None if hold is None else jax.tree.map(lambda x: jnp.asarray(x, dtype), hold),
    )


# NumPy, not jnp: a module-level jnp array would start the XLA backend at import, before a caller
# can ask for more host devices (the robustness study does)
_ANGULAR = np.array([axis == "yaw" for axis in AXES])


def _rate_mask(params: Controller):
    return jnp.array(params.derivative_from_rate) if params.uses_rate else None


def controller_init(params: Controller, measurement=None) -> ControllerState:
    """Controller state at rest.  With derivative on measurement and a first
    ``measurement``, the derivative filter starts there (bumpless start); an axis that takes its
    derivative from the rate starts its filtered rate at 0 (at rest)."""
    z = jnp.zeros(len(AXES), params.max_flow.dtype)
    d0 = None
    if params.derivative_on_measurement and measurement is not None:
        m = jnp.asarray(measurement, z.dtype)
        d0 = jnp.where(jnp.isfinite(m), -m, 0.0)
        if params.uses_rate:
            d0 = jnp.where(_rate_mask(params), 0.0, d0)
    # the mode starts out of hold, its error filter at 0 and no dwell counted
    hold = None if params.hold is None else HoldState(error=z, count=z, mode=jnp.zeros(len(AXES), bool))
    return ControllerState(pid=pid_init(params.gains, d0), command=z, faults=jnp.zeros((), jnp.int32), hold=hold)


def controller_step(params: Controller, state: ControllerState, setpoint, measurement, rate=None):
    """One control sample.  Returns ``(state, pump_flows)``.

    ``setpoint`` and ``measurement`` are (5,) in AXES order: surge [m/s], sway
    [m], heave [m], pitch [rad], yaw [rad].  ``rate`` (5,), the measurement's
    time derivative [unit/s], is read only on the axes of
    ``params.derivative_from_rate`` (required when there are any; the other
    entries may be NaN).  The yaw error is wrapped to (-pi, pi].  An axis
    whose error (or used rate) is non-finite holds: its PID states and its
    last command are kept.  A non-finite flow becomes zero (pump off).  Each
    such sample is counted in ``faults``; nothing non-finite reaches a pump
    or the controller state.
    """
    error = setpoint - measurement
    error = jnp.concatenate([error[:_YAW], wrap_angle(error[_YAW:_YAW + 1]), error[_YAW + 1:]])
    finite = jnp.isfinite(error)
    mask = _rate_mask(params)
    if mask is not None:
        if rate is None:
            raise ValueError("controller_step: derivative_from_rate is set but no rate was passed")
        rate = jnp.asarray(rate, error.dtype)
        finite = finite & (jnp.isfinite(rate) | ~mask)
    safe_error = jnp.where(finite, error, 0.0)
    d_in = jnp.where(finite, -measurement, 0.0) if params.derivative_on_measurement else safe_error
    if mask is not None:
        d_in = jnp.where(mask, jnp.where(finite, -rate, 0.0), d_in)
    eps = params.smoothing if params.logic == "smooth" else None
    scale = p_error = hold = None
    if params.hold is not None:
        hold, mode = hold_step(params.hold, state.hold, safe_error, params.period)
        s = params.hold.gain_scale
        scale = jnp.where(mode, s, 1.0)
        # holding, the P path reads s e + (1 - s) e_f: the full P on the slow part of the error (the stiffness
        # that holds against the current), s P on its fast part (the noise)
        p_error = jnp.where(mode, s * safe_error + (1.0 - s) * hold.error, safe_error)
    pid, command = pid_step(params.gains, state.pid, safe_error, d_in, params.period, params.output_limit,
                            form=params.form, anti_windup=params.anti_windup, smooth_eps=eps,
                            angular=_ANGULAR, rate_mask=mask, scale=scale, p_error=p_error)
    tau = params.command_tau
    if params.hold is not None:
        # the hold low-pass is the same filter with another tau: its state is the last command, so no jump
        tau = jnp.where(mode, params.hold.tau, 0.0 if tau is None else tau)
    if tau is not None:
        # the low-pass's state is the last command; a = 1 at tau = 0 gives 1 * u + 0 * c = u exactly
        a = params.period / (tau + params.period)
        command = a * command + (1 - a) * state.command
    # hold the axes that saw a bad sample
    pid = jax.tree.map(lambda new, old: jnp.where(finite, new, old), pid, state.pid)
    if hold is not None:
        hold = jax.tree.map(lambda new, old: jnp.where(finite, new, old), hold, state.hold)
    command = jnp.where(finite, command, state.command)
    flows_sq = axis_flows_squared(params.switching_table, command, params.max_flow,
                                  logic=params.logic, eps=params.smoothing, actuation=params.actuation)
    flows = mix(flows_sq, params.max_flow, mixer=params.mixer, logic=params.logic, eps=params.smoothing)
    ok = jnp.isfinite(flows)
    flows = jnp.where(ok, flows, 0.0)
    bad = jnp.any(~finite) | jnp.any(~ok)
    new = ControllerState(pid=pid, command=command, faults=state.faults + bad.astype(jnp.int32), hold=hold)
    return new, flows


def compile_controller(params: Controller, state: ControllerState | None = None):
    """``controller_step`` with ``params`` baked in, compiled ahead of time for low-latency calls.

    Returns ``step(state, setpoint, measurement, rate=None) -> (state, pump_flows)``,
    the same function as :func:`controller_step` (tested equal), for a host loop
    such as the hardware runner, where JAX's per-call dispatch would otherwise
    dominate: the compiled executable takes and returns flat arrays only.
    """
    state = controller_init(params) if state is None else state
    leaves, treedef = jax.tree.flatten(state)

    def flat(setpoint, measurement, rate, *state_leaves):
        new, flows = controller_step(params, jax.tree.unflatten(treedef, state_leaves), setpoint, measurement,
                                     rate if params.uses_rate else None)
        return (flows, *jax.tree.leaves(new))

    dtype = params.max_flow.dtype
    example = jnp.zeros(len(AXES), dtype)
    compiled = jax.jit(flat).lower(example, example, example, *leaves).compile()
    unused = np.full(len(AXES), np.nan, dtype)

    def step(state: ControllerState, setpoint, measurement, rate=None):
        if rate is None and params.uses_rate:
            raise ValueError("controller step: derivative_from_rate is set but no rate was passed")
        flows, *new = compiled(setpoint, measurement, unused if rate is None else rate,
                               *treedef.flatten_up_to(state))
        return jax.tree.unflatten(treedef, new), flows

    return step
