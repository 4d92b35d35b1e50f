"""Open-loop full-flow responses (paper Table V).

Each of the rows +X, +Y, +Z, +M, +N of the switching table is applied at full
pump flow, through the pump lag, until the velocity settles.  As in the paper's
Table V, the velocity subsystem is integrated on its own, with the attitude
held level (eta frozen at zero): otherwise the hydrostatic pitch moment would
stop a pitch rotation at a finite angle and the Euler angles would meet their
singularity at 90 deg, and neither is what Table V measures.  The other five
velocity components are held at zero too (a captive, single-axis test): pure
surge is unstable through the Munk moment, so round-off in the cross-axis
velocities otherwise grows until the hull turns broadside (after ~35 s in
float32), which is physics but not the steady state Table V reports.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import PlantInput, PlantState, vector_field
from .integrator import rk4_step
from .jets import ROWS
from .vehicle import Vehicle

#: The rows Table V reports, and the velocity component each one drives (index into nu).
OPENLOOP_ROWS = ("+X", "+Y", "+Z", "+M", "+N")
OPENLOOP_NU_INDEX = (0, 1, 2, 4, 5)
#: Table V of the paper, SI units (m/s and rad/s).
#: NumPy float32 (a module-level jnp array would start the XLA backend at import); the degrees are
#: converted in float32 as jnp.deg2rad does, so the values are the same to the bit.
TABLE_V = np.array([0.2, 0.0375, 0.0406, np.float32(6.25) * np.float32(np.pi / 180),
                    np.float32(5.26) * np.float32(np.pi / 180)], np.float32)


def openloop_response(vehicle: Vehicle, row: str, *, duration=40.0, dt=0.01):
    """Time history of nu (N, 6) for one switching-table row at full flow, single-axis captive test."""
    k = OPENLOOP_ROWS.index(row)
    return _response(vehicle, ROWS.index(row), OPENLOOP_NU_INDEX[k], duration, dt)


def _response(vehicle, table_row, nu_index, duration, dt):
    free = jax.nn.one_hot(nu_index, 6, dtype=vehicle.mass.dtype)
    flows = vehicle.pumps.max_flow * vehicle.switching_table[table_row]
    dtype = vehicle.mass.dtype
    inputs = PlantInput(flow_command=flows.astype(dtype), current=jnp.zeros(3, dtype))
    x0 = PlantState(eta=jnp.zeros(6, dtype), nu=jnp.zeros(6, dtype), flows=jnp.zeros(7, dtype))

    def f(x):
        d = vector_field(vehicle, x, inputs)
        return PlantState(eta=jnp.zeros_like(d.eta), nu=d.nu * free, flows=d.flows)

    def body(x, _):
        x = rk4_step(f, x, dt)
        return x, x.nu

    _, nu = jax.lax.scan(body, x0, None, length=int(round(duration / dt)))
    return nu


@functools.partial(jax.jit, static_argnames=("duration", "dt"))
def openloop_velocities(vehicle: Vehicle, *, duration=40.0, dt=0.01):
    """(5,) final velocities u, v, w [m/s], q, r [rad/s] of rows +X, +Y, +Z, +M, +N."""
    rows = jnp.array([ROWS.index(r) for r in OPENLOOP_ROWS])
    idx = jnp.array(OPENLOOP_NU_INDEX)
    nu = jax.vmap(lambda r, i: _response(vehicle, r, i, duration, dt)[-1])(rows, idx)
    return nu[jnp.arange(5), idx]
