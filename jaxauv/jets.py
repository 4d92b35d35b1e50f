"""Water jets: geometry, the 6x7 allocation matrix, the switching table and the mixer.

Body frame (Fossen): x forward, y starboard, z down, origin at the centre of
gravity.  Jet i pushes the hull with thrust ``T_i = rho Q_i^2 / A_i`` along the
unit vector ``d_i`` applied at ``r_i``; the wrench is ``tau = B T`` with column
``B_i = [d_i; r_i x d_i]`` (paper Eqs. 1-5).  J1-J3 sit at the fore station
``x = +L_J``, J4-J6 at the aft station ``x = -L_J``, J7 (surge) on the axis.
All lines of action pass through the x axis, so no jet makes a roll moment
(Eq. 6 has no jet term).

The switching table (paper Table III) is *derived* here, for any layout, as a
pair of small linear programmes per row: the largest pure single-axis wrench
in that direction with every pump inside ``[0, Q_max]``, then, among the flow
sets reaching it, the least total normalised thrust.  Row entries are flow
ratios ``Q_i / Q_max``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._util import as_float, check_field, max_smooth, min_smooth, safe_sqrt, softplus_eps

#: Controlled axes, in the order used by gains, setpoints and measurements.
AXES = ("surge", "sway", "heave", "pitch", "yaw")
#: The wrench component (index into tau = [X, Y, Z, K, M, N]) each controlled axis drives.
AXIS_WRENCH_INDEX = (0, 1, 2, 4, 5)
#: Rows of the switching table, in storage order (the controlled axes only).
ROWS = ("+X", "-X", "+Y", "-Y", "+Z", "-Z", "+M", "-M", "+N", "-N")
#: Rows of the paper's Table III, in its order: the stored rows plus roll (+K, -K), which is not
#: controlled; no jet of the paper's layout makes a roll moment, so those rows come out zero.
TABLE_III_ROWS = ("+X", "-X", "+Y", "-Y", "+Z", "-Z", "+K", "-K", "+M", "-M", "+N", "-N")

_S = 1.0 / np.sqrt(2.0)
#: Paper jet directions (unit vectors, body frame), Eqs. (1)-(5).
PAPER_DIRECTIONS = np.array(
    [
        [0.0, 0.0, 1.0],  # J1 fore, +Z
        [0.0, -_S, -_S],  # J2 fore, -Y and -Z at 45 deg
        [0.0, _S, -_S],  # J3 fore, +Y and -Z at 45 deg
        [0.0, 0.0, 1.0],  # J4 aft, +Z
        [0.0, -_S, -_S],  # J5 aft
        [0.0, _S, -_S],  # J6 aft
        [1.0, 0.0, 0.0],  # J7 surge
    ]
)
#: Station of each jet along x, in units of the lever L_J (+1 fore, -1 aft).
PAPER_STATIONS = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])


class Jets(eqx.Module):
    """Jet geometry.  Leaves are float arrays, so `vmap`/`grad` sweep them."""

    directions: jax.Array
    """(7, 3) unit thrust directions in the body frame [-]."""
    stations: jax.Array
    """(7,) x position of each jet in units of ``lever`` [-]; the jets lie on the x axis."""
    lever: jax.Array
    """L_J, distance from the centre of gravity to the fore and aft jet stations [m]."""
    area: jax.Array
    """(7,) orifice areas [m^2]: A_1 for J1-J6, A_7 for J7."""

    def __check_init__(self):
        check_field("jets.lever (L_J_m)", self.lever, unit="m", positive=True)
        check_field("jets.area (A_1_m2 / A_7_m2)", self.area, unit="m^2", positive=True)
        check_field("jets.directions", self.directions, unit="-")
        check_field("jets.stations", self.stations, unit="-")


def paper_jets(area_side=1.935e-5, area_surge=1.368e-5, lever=0.3105) -> Jets:
    """The paper's seven-jet layout with orifice areas and lever (identified, see docs/model.md)."""
    area = np.full(7, area_side)
    area[6] = area_surge
    return Jets(
        directions=as_float(PAPER_DIRECTIONS),
        stations=as_float(PAPER_STATIONS),
        lever=as_float(lever),
        area=as_float(area),
    )


def allocation_matrix(jets: Jets) -> jax.Array:
    """The 6x7 matrix B with tau = B @ T, columns [d_i; r_i x d_i] (thrust T in N)."""
    r = jnp.zeros_like(jets.directions).at[:, 0].set(jets.stations * jets.lever)
    moment = jnp.cross(r, jets.directions)
    return jnp.concatenate([jets.directions, moment], axis=1).T


def thrust(jets: Jets, flows, rho):
    """Momentum-flux thrust rho Q^2 / A of each jet [N] (flows in m^3/s)."""
    return rho * flows**2 / jets.area


def derive_switching_table(jets: Jets, max_flow: float, rho: float, *, tol=1e-9, rows=ROWS) -> np.ndarray:
    """Derive the switching table (one row per entry of ``rows``, default :data:`ROWS`) from the geometry.

    Runs on concrete values, once, when a vehicle is built.  For each signed axis
    it maximises that wrench component subject to every other component being
    zero and every normalised thrust ``t_i = T_i / T_max,i`` in [0, 1]; then it
    minimises ``sum(t)`` at that optimum (least pump effort).  Flow ratios are
    ``sqrt(t_i)``.  A direction no jet can push (-X, say) gives a zero row.
    ``rows=TABLE_III_ROWS`` gives the paper's full 12-row Table III (roll rows included).
    """
    from scipy.optimize import linprog

    B = np.asarray(allocation_matrix(jets), dtype=np.float64)
    tmax = rho * max_flow**2 / np.asarray(jets.area, dtype=np.float64)
    Bn = B * tmax[None, :]  # wrench per unit normalised thrust
    Bn = Bn / np.max(np.abs(Bn))  # scale-free LP, tolerances mean the same for any size
    targets = {"X": 0, "Y": 1, "Z": 2, "K": 3, "M": 4, "N": 5}
    table = np.zeros((len(rows), 7))
    for k, row in enumerate(rows):
        sign = 1.0 if row[0] == "+" else -1.0
        axis = targets[row[1]]
        others = [i for i in range(6) if i != axis]
        bounds = [(0.0, 1.0)] * 7
        first = linprog(-sign * Bn[axis], A_eq=Bn[others], b_eq=np.zeros(5), bounds=bounds,
                        method="highs")
        if not first.success:
            raise RuntimeError(f"switching table row {row}: {first.message}")
        best = -first.fun
        if best <= tol:
            continue  # nothing pushes this way: all jets off
        a_eq = np.vstack([Bn[others], sign * Bn[axis][None, :]])
        second = linprog(np.ones(7), A_eq=a_eq, b_eq=np.r_[np.zeros(5), best], bounds=bounds,
                         method="highs")
        t = second.x if second.success else first.x
        table[k] = np.sqrt(np.clip(t, 0.0, 1.0))
    table[np.abs(table) < 1e-7] = 0.0
    return table


def axis_flows_squared(table, command, max_flow, *, logic="hard", eps=0.05, actuation="thrust"):
    """Squared flows demanded by the per-axis commands, summed in thrust space.

    ``command`` (5,) is the signed per-axis demand as a fraction of full flow,
    in :data:`AXES` order.  Its sign picks the + or - row, its magnitude scales
    the row's flows; axes add in Q^2 (that is, in thrust).  Smooth logic
    replaces sign() by tanh(c/eps).

    ``actuation="flow"`` (the paper): the command is a fraction of full *flow*,
    so thrust grows as its square and the small-signal loop gain vanishes at
    zero command.  ``actuation="thrust"``: the command is a fraction of full
    *thrust* (flows scale with sqrt|c|), which inverts the square law and makes
    each axis linear in its command.
    """
    plus, minus = table[0::2], table[1::2]  # (5, 7) each
    if logic == "hard":
        h = (command > 0).astype(command.dtype)
    elif logic == "smooth":
        h = 0.5 * (1.0 + jnp.tanh(command / eps))
    else:
        raise ValueError(f"controller.logic must be 'hard' or 'smooth', got {logic!r}")
    rows_sq = h[:, None] * plus**2 + (1.0 - h)[:, None] * minus**2
    if actuation == "flow":
        weight = command**2
    elif actuation == "thrust":
        weight = jnp.abs(command) if logic == "hard" else jnp.sqrt(command**2 + eps**2) - eps
    else:
        raise ValueError(f"controller.actuation must be 'flow' or 'thrust', got {actuation!r}")
    return (max_flow**2) * jnp.sum(weight[:, None] * rows_sq, axis=0)


def mix(flows_sq, max_flow, *, mixer="clip", logic="hard", eps=0.05):
    """Turn summed squared flows into pump flows inside [0, max_flow].

    ``clip``: each pump saturates on its own (the wrench direction can turn).
    ``desaturate``: all demands scale down together so the busiest pump sits at
    its maximum, which keeps the wrench direction (thrust is linear in Q^2).
    """
    if mixer == "desaturate":
        load = flows_sq / max_flow**2
        if logic == "hard":
            peak = jnp.maximum(jnp.max(load), 1.0)
        else:
            peak = 1.0 + softplus_eps(max_smooth(load, eps) - 1.0, eps)
        flows_sq = flows_sq / peak
    elif mixer != "clip":
        raise ValueError(f"controller.mixer must be 'clip' or 'desaturate', got {mixer!r}")
    flows = safe_sqrt(flows_sq)
    if logic == "hard":
        return jnp.clip(flows, 0.0, max_flow)
    # flows are >= 0 already; only the upper saturation needs smoothing
    return min_smooth(flows / max_flow, 1.0, eps) * max_flow
