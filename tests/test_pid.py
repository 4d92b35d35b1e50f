"""The discrete PID against hand-computed sequences (Simulink parallel form, forward Euler)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxauv.pid import Gains, check_filter, pid_init, pid_step


def _gains(P, I, D, N):
    return Gains(P=jnp.full(5, P), I=jnp.full(5, I), D=jnp.full(5, D), N=jnp.full(5, N))


def _run(gains, errors, *, limit=1e9, **kw):
    state = pid_init(gains)
    out = []
    for e in errors:
        e = jnp.full(5, e)
        state, u = pid_step(gains, state, e, e, 0.1, jnp.full(5, limit), **kw)
        out.append(float(u[0]))
    return np.array(out), state


def test_difference_equation_by_hand(x64):
    # P=2, I=0.5, D=0.3, N=4, Ts=0.1; worked by hand:
    # k0: u = 2*1 + 0 + 1.2*(1 - 0)        = 3.2    xi=0.05  xf=0.4
    # k1: u = 2*1 + 0.05 + 1.2*(1 - 0.4)   = 2.77   xi=0.10  xf=0.64
    # k2: u = 1 + 0.10 + 1.2*(0.5 - 0.64)  = 0.932  xi=0.125 xf=0.584
    # k3: u = 0 + 0.125 + 1.2*(0 - 0.584)  = -0.5758
    u, _ = _run(_gains(2.0, 0.5, 0.3, 4.0), [1.0, 1.0, 0.5, 0.0])
    np.testing.assert_allclose(u, [3.2, 2.77, 0.932, -0.5758], atol=1e-12)


def test_derivative_filter_step_response(x64):
    # D N / (1 + N Ts/(z-1)) on a unit step gives D N (1 - N Ts)^k
    u, _ = _run(_gains(0.0, 0.0, 1.0, 5.0), [1.0] * 6)
    np.testing.assert_allclose(u, 5.0 * 0.5 ** np.arange(6), atol=1e-12)


def test_integrator_is_forward_euler(x64):
    u, _ = _run(_gains(0.0, 2.0, 0.0, 5.0), [1.0] * 4)
    np.testing.assert_allclose(u, [0.0, 0.2, 0.4, 0.6], atol=1e-12)  # y[k] = y[k-1] + I Ts e[k-1]


def test_ideal_form_multiplies_every_path(x64):
    u, _ = _run(_gains(2.0, 0.5, 0.3, 4.0), [1.0, 1.0], form="ideal")
    # k0: 2*(1 + 0 + 1.2) = 4.4 ; k1: xi = 0.05 -> 2*(1 + 0.05 + 1.2*0.6) = 3.54
    np.testing.assert_allclose(u, [4.4, 3.54], atol=1e-12)


def test_clamping_anti_windup(x64):
    g = _gains(1.0, 1.0, 0.0, 5.0)
    u, state = _run(g, [5.0] * 20, limit=1.0)
    np.testing.assert_allclose(u, 1.0)
    np.testing.assert_allclose(np.asarray(state.integrator), 0.0)  # never wound while saturated
    u_free, state_free = _run(g, [5.0] * 20, limit=1.0, anti_windup=False)
    assert float(state_free.integrator[0]) == pytest.approx(20 * 0.1 * 5.0)
    # once the error reverses the output leaves saturation and the integrator runs again
    _, s = _run(g, [5.0] * 3 + [-0.5], limit=1.0)
    assert float(s.integrator[0]) == pytest.approx(-0.05)


def test_filter_range_is_checked():
    with pytest.raises(ValueError, match="N \\* Ts"):
        check_filter(_gains(1.0, 0.0, 1.0, 25.0), 0.1)
    check_filter(_gains(1.0, 0.0, 1.0, 10.0), 0.1)


def test_gains_reject_bad_values():
    with pytest.raises(ValueError, match="gains.P"):
        Gains(P=jnp.array([1.0, np.nan, 0, 0, 0]), I=jnp.zeros(5), D=jnp.zeros(5), N=jnp.ones(5))
    with pytest.raises(ValueError, match="gains.N"):
        Gains(P=jnp.zeros(5), I=jnp.zeros(5), D=jnp.zeros(5), N=jnp.zeros(5))
    with pytest.raises(ValueError, match="5 entries"):
        Gains(P=jnp.zeros(4), I=jnp.zeros(4), D=jnp.zeros(4), N=jnp.ones(4))


def test_rate_derivative_is_the_filtered_rate_and_matches_the_difference_on_a_ramp(x64):
    # rate form: x_f[k+1] = x_f[k] + N Ts (rho - x_f[k]) from 0, D path D x_f[k+1] = D rho (1 - (1 - N Ts)^(k+1))
    g = _gains(0.0, 0.0, 2.0, 5.0)
    mask = jnp.array([False, True, True, True, True])
    v, ts, n = 0.3, 0.1, 12
    rate_state, diff_state = pid_init(g), pid_init(g, jnp.zeros(5))
    rate_u, diff_u = [], []
    for k in range(n):
        y = jnp.full(5, v * k * ts)
        rate_state, u_r = pid_step(g, rate_state, -y, jnp.where(mask, -v, -y), ts, jnp.full(5, 1e9), rate_mask=mask)
        diff_state, u_d = pid_step(g, diff_state, -y, -y, ts, jnp.full(5, 1e9))
        rate_u.append(np.asarray(u_r))
        diff_u.append(np.asarray(u_d))
    rate_u, diff_u = np.array(rate_u), np.array(diff_u)
    k = np.arange(n)
    np.testing.assert_allclose(rate_u[:, 1], -2.0 * v * (1 - 0.5 ** (k + 1)), atol=1e-12)
    # surge is not a rate axis: its D path is the differenced one, to the bit
    np.testing.assert_array_equal(rate_u[:, 0], diff_u[:, 0])
    # on a ramp both forms settle to -D v (the difference form one sample later)
    np.testing.assert_allclose(rate_u[-1, 1:], -2.0 * v, rtol=1e-3)
    np.testing.assert_allclose(diff_u[-1, 1:], -2.0 * v, rtol=1e-3)


def test_rate_axes_are_never_wrapped(x64):
    # a yaw rate of 4 rad/s is a rate, not an angle: no wrap to (-pi, pi]
    g = _gains(0.0, 0.0, 1.0, 9.0)  # N Ts = 0.9
    angular = jnp.array([False, False, False, False, True])
    mask = jnp.array([False, True, True, True, True])
    _, u = pid_step(g, pid_init(g), jnp.zeros(5), jnp.full(5, 4.0), 0.1, jnp.full(5, 1e9), angular=angular,
                    rate_mask=mask)
    np.testing.assert_allclose(np.asarray(u)[1:], 0.9 * 4.0, rtol=1e-12)
