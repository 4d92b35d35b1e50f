"""Identification of parameters the paper does not print, by gradients through the simulator.

:func:`fit_jet_geometry` fits the orifice areas A_1 (J1-J6), A_7 (J7) and the
lever L_J to the open-loop steady velocities of Table V.  It solves the
least-squares problem on relative errors in log-parameters with
Levenberg-Marquardt, the Jacobian coming from ``jax.jacfwd`` through the
open-loop rollouts (three tangents, one forward pass each).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .openloop import TABLE_V, openloop_velocities
from .vehicle import Vehicle

#: Names of the jet-geometry parameters, as the scenario's [vehicle] keys take them.
GEOMETRY_KEYS = ("A_1_m2", "A_7_m2", "L_J_m")


def levenberg_marquardt(residual, x0, *, iterations=12, damping=1e-3, linearise=None, solve=None, rtol=0.0):
    """Minimise ``|residual(x)|^2`` by Levenberg-Marquardt with the Jacobian from ``jax.jacfwd``.

    Few parameters and a residual that is a whole simulation: forward mode (one
    tangent per parameter) is the cheap Jacobian here.  Marquardt's diagonal
    scaling (plus 1e-12, so a parameter the data do not touch stays put) makes
    the step unit-free.  Returns ``(x, cost_history)``.

    A problem with structure may pass ``linearise(x) -> (r, jac)`` (then
    ``residual`` is unused) and ``solve(jac, r, lam) -> step``, the damped
    Gauss-Newton step with the same Marquardt scaling (:func:`fit_coefficients`
    does, for its block-sparse Jacobian).  ``rtol`` > 0 stops once a step
    changes the cost by less than that fraction (up or down): converged.
    """
    if linearise is None:
        linearise = jax.jit(lambda x: (residual(x), jax.jacfwd(residual)(x)))
    solve = _dense_step if solve is None else solve
    x = x0
    r, J = linearise(x)
    cost, lam = float(r @ r), damping
    history = [cost]
    for _ in range(iterations):
        step = solve(J, r, lam)
        r_new, J_new = linearise(x + step)
        cost_new = float(r_new @ r_new)
        converged = abs(cost - cost_new) < rtol * cost  # no progress left either way
        if np.isfinite(cost_new) and cost_new < cost:
            x, r, J, cost, lam = x + step, r_new, J_new, cost_new, lam * 0.3
        else:
            lam *= 10.0
        history.append(cost)
        if converged:
            break
    return x, history


@jax.jit
def _dense_step(J, r, lam):
    A = J.T @ J
    return -jnp.linalg.solve(A + lam * jnp.diag(jnp.diag(A) + 1e-12), J.T @ r)


def with_geometry(vehicle: Vehicle, area_side, area_surge, lever) -> Vehicle:
    """The vehicle with new A_1 (J1-J6), A_7 and L_J (the switching table is scale-free: kept)."""
    area = jnp.concatenate([jnp.full(6, area_side), jnp.reshape(area_surge, (1,))]).astype(vehicle.jets.area.dtype)
    return eqx.tree_at(lambda v: (v.jets.area, v.jets.lever), vehicle,
                       (area, jnp.asarray(lever, vehicle.jets.lever.dtype)))


def fit_jet_geometry(vehicle: Vehicle, targets=TABLE_V, *, initial=(2.0e-5, 1.4e-5, 0.3), iterations=12,
                     duration=40.0, dt=0.01):
    """Fit (A_1, A_7, L_J) so that the open-loop velocities match ``targets`` (SI, Table V order).

    Returns ``(params, history)``: params a dict keyed by :data:`GEOMETRY_KEYS`,
    history a list of (iteration, cost) with cost = sum of squared relative errors.
    """
    targets = jnp.asarray(targets, vehicle.mass.dtype)

    def residual(logp):
        p = jnp.exp(logp)
        vel = openloop_velocities(with_geometry(vehicle, p[0], p[1], p[2]), duration=duration, dt=dt)
        return vel / targets - 1.0

    logp, costs = levenberg_marquardt(residual, jnp.log(jnp.asarray(initial, vehicle.mass.dtype)),
                                      iterations=iterations)
    history = list(enumerate(costs))
    p = np.exp(np.asarray(logp, np.float64))
    return dict(zip(GEOMETRY_KEYS, (float(x) for x in p))), history
