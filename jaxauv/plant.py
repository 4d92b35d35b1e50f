"""The plant stage: ``plant_step(vehicle, state, inputs) -> state``.

One RK4 step of the 6-DOF dynamics together with the pump lag; the caller runs
it ``substeps`` times per control period inside ``lax.scan``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ._util import as_float, materialise
from .dynamics import PlantConstants, PlantInput, PlantState, _split, _trig, contact_derivatives, plant_constants
from .integrator import rk4_step
from .vehicle import Vehicle
from .wall import ContactRecord, WallConstants, finish_record, no_contact, record_peak


def plant_init(vehicle: Vehicle, eta0=None, nu0=None) -> PlantState:
    """Plant at rest (or at eta0 / nu0) with the pumps off."""
    eta0 = jnp.zeros(6, vehicle.mass.dtype) if eta0 is None else as_float(eta0, vehicle.mass.dtype)
    nu0 = jnp.zeros(6, vehicle.mass.dtype) if nu0 is None else as_float(nu0, vehicle.mass.dtype)
    return PlantState(eta=eta0, nu=nu0, flows=jnp.zeros(7, vehicle.mass.dtype))


def _constants(params) -> PlantConstants:
    return params if isinstance(params, PlantConstants) else plant_constants(params)


# Two layouts of the same arithmetic (tested equal), chosen statically for speed:
#
# * arrays (default): the state as (6,), (6,), (7,) arrays.  Best for one
#   vehicle: XLA fuses a stage into a handful of kernels.
# * components (``vectorised=True``): the state carried as a tuple of 19 scalars,
#   which under ``vmap`` become 19 arrays of shape (batch,).  Every operation is
#   then elementwise and vectorises over the batch.  XLA:CPU would still
#   recompute every cheap shared value (the trigonometry, each RK4 stage's
#   derivative, the wall's normal forces) inside each loop that reads it, so
#   those are stored once (``materialise``): a fifth of the operations, 3.2x the
#   batched closed loop's speed.
#   Alone it is slow (many tiny kernels), batched it is several times faster.
#   Measured in experiments/bench_rollout.py.

def _unpack(state: PlantState):
    return (tuple(state.eta[i] for i in range(6)), tuple(state.nu[i] for i in range(6)),
            tuple(state.flows[i] for i in range(7)))


def _pack(comps) -> PlantState:
    eta, nu, flows = comps
    return PlantState(eta=jnp.stack(eta), nu=jnp.stack(nu), flows=jnp.stack(flows))


def _rk4_components(k: PlantConstants, comps, command, current, dt, wall):
    first = []  # the first stage's (friction, records): those of the step's start state

    def f(c):
        eta, nu, flows = c
        held = first[0][0] if first and first[0] is not None else None
        d_eta, d_nu, ends = contact_derivatives(k, eta, nu, flows, current, wall, held, store=True)
        first.append(ends)
        # each stage's derivative computed once and stored: left to itself XLA:CPU recomputes it inside the
        # loops of every later stage that reads it (see materialise); the pump lag's is too cheap to matter
        d_eta, d_nu = materialise((d_eta, d_nu), nu[0])
        return d_eta, d_nu, tuple((command[i] - flows[i]) * k.inv_tau for i in range(7))
    return rk4_step(f, comps, dt), (None if wall is None else first[0][1])


def _rk4_arrays(k: PlantConstants, state: PlantState, inputs: PlantInput, dt, wall):
    first = []

    def f(x):
        held = first[0][0] if first and first[0] is not None else None
        d_eta, d_nu, ends = contact_derivatives(k, _split(x.eta, 6), _split(x.nu, 6), _split(x.flows, 7),
                                                inputs.current, wall, held)
        first.append(ends)
        flows_dot = (inputs.flow_command - x.flows) * k.inv_tau
        return PlantState(eta=jnp.stack(d_eta), nu=jnp.stack(d_nu), flows=flows_dot)
    return rk4_step(f, state, dt), (None if wall is None else first[0][1])


def plant_step(params: Vehicle | PlantConstants, state: PlantState, inputs: PlantInput, dt,
               wall: WallConstants | None = None) -> PlantState:
    """Advance the plant by ``dt`` seconds with inputs held (zero-order hold).

    ``params`` is a :class:`Vehicle`, or its :func:`plant_constants` computed
    once outside a time loop (what the rollout does).  ``wall`` adds the pipe
    wall's contact force (:mod:`jaxauv.wall`); None is open water.
    """
    return _rk4_arrays(_constants(params), state, inputs, dt, wall)[0]


def plant_substeps(params: Vehicle | PlantConstants, state: PlantState, inputs: PlantInput, dt,
                   n: int, *, vectorised: bool = False) -> PlantState:
    """``n`` RK4 plant steps of ``dt`` in a ``lax.scan`` (one control period), inputs held, open water.

    ``vectorised`` picks the layout (see above); the result is the same.
    """
    return pipe_substeps(params, state, inputs, dt, n, None, vectorised=vectorised)[0]


def near_wall(wall: WallConstants, state: PlantState, horizon):
    """Whether the hull could reach the wall within ``horizon`` seconds (conservative; True near it).

    Each end circle moves at most |v| + |w| (l/2 + r); twice that over the
    horizon, plus 1 cm, bounds its travel while the jets, a few tenths of a
    newton on a vehicle of several kilograms, barely change the speed.
    """
    eta, nu = state.eta, state.nu
    c = _trig(eta[3], eta[4], eta[5])
    cf, sf, ct, st, cp, sp = c
    h = wall.half_length
    ay, az = h * sp * ct, -h * st
    reach = jnp.sqrt(jnp.maximum((eta[1] + ay) ** 2 + (eta[2] + az) ** 2, (eta[1] - ay) ** 2 + (eta[2] - az) ** 2))
    speed = jnp.sqrt(jnp.sum(nu[:3] ** 2)) + jnp.sqrt(jnp.sum(nu[3:] ** 2)) * (h + wall.hull_radius)
    return reach + wall.hull_radius + 2.0 * horizon * speed + 0.01 >= wall.pipe_radius


def pipe_substeps(params: Vehicle | PlantConstants, state: PlantState, inputs: PlantInput, dt, n: int,
                  wall: WallConstants | None, *, vectorised: bool = False,
                  skip_far: bool = False, unroll: int | bool = 1) -> tuple[PlantState, ContactRecord]:
    """:func:`plant_substeps` inside the pipe: the state after ``n`` steps and the tick's strongest contact.

    The contact record is the peak over the substeps' start states (each RK4
    step's first stage) of the contact force at either end circle; with
    ``wall=None`` (open water) it is all zeros.

    ``skip_far`` runs the open-water steps when :func:`near_wall` says the
    hull cannot reach the wall this period (a ``lax.cond``; the same numbers
    with the hard contact, whose force is exactly zero there).  It pays off
    for one vehicle only: under ``vmap`` a cond computes both branches.

    ``unroll`` is ``lax.scan``'s: how many substeps one loop iteration holds
    (True: all ``n``, no loop).  The same steps in the same order; XLA may fuse
    an unrolled body differently, so values agree to float rounding.
    """
    if skip_far and wall is not None:
        return jax.lax.cond(near_wall(wall, state, n * dt),
                            lambda: pipe_substeps(params, state, inputs, dt, n, wall, vectorised=vectorised,
                                                  unroll=unroll),
                            lambda: pipe_substeps(params, state, inputs, dt, n, None, vectorised=vectorised,
                                                  unroll=unroll))
    k = _constants(params)
    dtype = state.eta.dtype
    fold = (lambda rec, ends: rec) if wall is None else (lambda rec, ends: record_peak(wall, rec, ends))
    if not vectorised:
        def body_arrays(carry, _):
            x, rec = carry
            x, ends = _rk4_arrays(k, x, inputs, dt, wall)
            return (x, fold(rec, ends)), None
        (state, rec), _ = jax.lax.scan(body_arrays, (state, no_contact(dtype)), None, length=n, unroll=unroll)
        return state, finish_record(rec)
    command = tuple(inputs.flow_command[i] for i in range(7))
    current = tuple(inputs.current[i] for i in range(3))

    def body(carry, _):
        c, rec = carry
        c, ends = _rk4_components(k, c, command, current, dt, wall)
        return (c, fold(rec, ends)), None
    (comps, rec), _ = jax.lax.scan(body, (_unpack(state), no_contact(dtype)), None, length=n, unroll=unroll)
    return _pack(comps), finish_record(rec)
