"""Fixed-step integrators on PyTrees.

The plant is stiff only through the pump lag (tau = 0.2 s against dt = 0.01 s),
so classical fixed-step RK4 is accurate and, unlike adaptive solvers, gives the
same work for every scenario in a batch.
"""

from __future__ import annotations

import jax

#: RK4 is stable on a first-order lag for dt up to 2.785 time constants (its real-axis limit); a pump lag
#: shorter than dt / RK4_STABLE makes the run non-finite (measured: 0.004 s runs at dt 0.01 s, 0.0035 s does not).
RK4_STABLE = 2.78


def _axpy(a, x, y):
    return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(f, x, dt):
    """One classical Runge-Kutta step of x' = f(x)."""
    k1 = f(x)
    k2 = f(_axpy(0.5 * dt, k1, x))
    k3 = f(_axpy(0.5 * dt, k2, x))
    k4 = f(_axpy(dt, k3, x))
    return jax.tree.map(lambda xi, a, b, c, d: xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d),
                        x, k1, k2, k3, k4)


def euler_step(f, x, dt):
    """Forward Euler, kept as a first-order reference for convergence tests."""
    return _axpy(dt, f(x), x)


_RK4_NODES = ((0.0, 1.0 / 6.0), (0.5, 1.0 / 3.0), (0.5, 1.0 / 3.0), (1.0, 1.0 / 6.0))


def rk4_step_rolled(f, x, dt):
    """The classical RK4 step of :func:`rk4_step` with its four stages in a ``lax.scan``.

    Same tableau, same result to rounding; the compiled graph holds one
    evaluation of ``f`` instead of four.  That halves the compile time of a
    forward-mode Jacobian through many steps (what :mod:`jaxauv.identify`
    compiles) and doubles its run time, so use it where compilation dominates.
    """
    nodes = jax.numpy.asarray(_RK4_NODES, dtype=jax.tree.leaves(x)[0].dtype)

    def stage(carry, node):
        acc, k = carry
        k = f(_axpy(node[0] * dt, k, x))
        return (_axpy(node[1] * dt, k, acc), k), None

    zero = jax.tree.map(jax.numpy.zeros_like, x)
    (acc, _), _ = jax.lax.scan(stage, (x, zero), nodes)
    return acc
