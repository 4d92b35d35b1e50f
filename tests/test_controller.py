"""controller_step: one pure function, float32 and float64, finite outputs, traced once."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxauv
from jaxauv.controller import controller_init, controller_step, make_controller
from jaxauv.io import recommended_gains


def _ctrl(vehicle, **kw):
    return make_controller(vehicle, recommended_gains(), **kw)


def test_float32_and_float64_agree():
    sp = jnp.array([0.0, 0.1, -0.1, 0.17, 0.09])
    meas = jnp.array([0.01, 0.02, -0.01, 0.05, 0.0])
    out = {}
    for x64 in (False, True):
        with jax.enable_x64(x64):
            v = jaxauv.paper_vehicle()
            p = _ctrl(v)
            s = controller_init(p)
            for _ in range(5):
                s, q = controller_step(p, s, sp.astype(v.mass.dtype), meas.astype(v.mass.dtype))
            assert q.dtype == (jnp.float64 if x64 else jnp.float32)
            out[x64] = np.asarray(q, np.float64)
    np.testing.assert_allclose(out[False], out[True], rtol=1e-5, atol=1e-11)


def test_command_filter_is_a_first_order_lag_and_tau_zero_is_no_filter(vehicle32):
    """P-only axes on a constant error: the command follows u (1 - (1 - a)^(k+1)), a = Ts / (tau + Ts),
    the flows come from the filtered command, and tau = 0 gives the unfiltered controller to the bit."""
    z = jnp.zeros(5)
    gains = jaxauv.Gains(P=jnp.array([0.5, 2.0, -1.0, 4.0, 3.0]), I=z, D=z, N=jnp.full(5, 5.0))
    taus = jnp.array([0.0, 0.1, 0.3, 1.0, 2.5])
    sp = jnp.array([0.1, 0.05, 0.2, 0.1, -0.1])
    meas = jnp.zeros(5)
    filt = make_controller(vehicle32, gains, command_filter=taus)
    zero = make_controller(vehicle32, gains, command_filter=0.0)
    none = make_controller(vehicle32, gains)
    u = np.clip(np.asarray(gains.P) * np.asarray(sp), -1, 1)
    a = 0.1 / (np.asarray(taus, np.float64) + 0.1)
    # a P = 1 controller fed the filtered command as its error: the flows the mixer makes of that command
    probe = make_controller(vehicle32, jaxauv.Gains(P=jnp.ones(5), I=z, D=z, N=jnp.full(5, 5.0)))
    sf, s0, sn = controller_init(filt), controller_init(zero), controller_init(none)
    for k in range(30):
        sf, qf = controller_step(filt, sf, sp, meas)
        s0, q0 = controller_step(zero, s0, sp, meas)
        sn, qn = controller_step(none, sn, sp, meas)
        np.testing.assert_allclose(np.asarray(sf.command), u * (1 - (1 - a) ** (k + 1)), rtol=2e-5, atol=1e-7)
        assert np.array_equal(np.asarray(q0), np.asarray(qn))
        assert np.array_equal(np.asarray(s0.command), np.asarray(sn.command))
        _, q_probe = controller_step(probe, controller_init(probe), sf.command, meas)
        assert np.array_equal(np.asarray(qf), np.asarray(q_probe))
    # a bad sample on one axis holds that axis's filter state (its last command)
    held, _ = controller_step(filt, sf, sp, meas.at[1].set(jnp.nan))
    assert float(held.command[1]) == float(sf.command[1]) and float(held.command[2]) != float(sf.command[2])
    with pytest.raises(ValueError, match="command_filter_s"):
        make_controller(vehicle32, gains, command_filter=-0.1)


def test_nonfinite_measurement_never_reaches_the_pumps(vehicle32):
    p = _ctrl(vehicle32)
    s = controller_init(p)
    sp = jnp.array([0.0, 0.1, -0.1, 0.17, 0.09])
    s, q0 = controller_step(p, s, sp, jnp.zeros(5))
    bad = jnp.array([jnp.nan, 0.01, jnp.inf, 0.0, 0.0])
    s_before = s
    s, q = controller_step(p, s, sp, bad)
    assert np.all(np.isfinite(np.asarray(q)))
    assert np.all(np.isfinite(np.asarray(s.pid.integrator)))
    assert int(s.faults) == 1
    # the bad axes hold their states and last command; the good ones move on
    for i in (0, 2):
        assert float(s.pid.integrator[i]) == float(s_before.pid.integrator[i])
        assert float(s.pid.filter[i]) == float(s_before.pid.filter[i])
        assert float(s.command[i]) == float(s_before.command[i])
    assert float(s.pid.filter[1]) != float(s_before.pid.filter[1]) or float(s.pid.integrator[1]) != float(
        s_before.pid.integrator[1])
    s, q = controller_step(p, s, sp, jnp.zeros(5))
    assert int(s.faults) == 1


def test_flows_stay_inside_pump_limits(vehicle32):
    p = _ctrl(vehicle32, mixer="clip")
    rng = np.random.default_rng(3)
    step = jax.jit(controller_step)
    s = controller_init(p)
    for _ in range(50):
        s, q = step(p, s, jnp.asarray(rng.normal(size=5), jnp.float32), jnp.asarray(rng.normal(size=5), jnp.float32))
        q = np.asarray(q)
        assert np.all(q >= 0) and np.all(q <= float(vehicle32.pumps.max_flow) * (1 + 1e-6))


def test_yaw_error_and_derivative_wrap(vehicle32):
    p = _ctrl(vehicle32)
    meas = jnp.array([0, 0, 0, 0, -np.pi + 0.05])
    s = controller_init(p, meas)  # bumpless: the derivative filter starts at this heading
    s1, _ = controller_step(p, s, jnp.array([0, 0, 0, 0, np.pi - 0.05]), meas)
    # true error is -0.1 rad (the short way round), so the yaw command is negative
    assert float(s1.command[4]) < 0
    # crossing the +-pi seam is a 0.02 rad move, not a 2 pi one: no derivative kick
    g = jaxauv.Gains(P=jnp.ones(5), I=jnp.zeros(5), D=jnp.ones(5), N=jnp.full(5, 10.0))
    p = make_controller(vehicle32, g)
    sp = jnp.array([0, 0, 0, 0, np.pi])
    s = controller_init(p, jnp.array([0, 0, 0, 0, np.pi - 0.01]))
    s, _ = controller_step(p, s, sp, jnp.array([0, 0, 0, 0, np.pi - 0.01]))
    s, _ = controller_step(p, s, sp, jnp.array([0, 0, 0, 0, -np.pi + 0.01]))
    # |P e| + |D N diff| <= 0.01 + 10 * 0.02 = 0.21; a 2 pi kick would saturate at 1
    assert abs(float(s.command[4])) < 0.25


def test_controller_step_traces_once(vehicle32):
    traces = []

    @jax.jit
    def step(p, s, sp, m):
        traces.append(1)
        return controller_step(p, s, sp, m)

    p = _ctrl(vehicle32)
    s = controller_init(p)
    for k in range(5):
        p2 = jax.tree.map(lambda x: x * (1 + 0.1 * k) if jnp.issubdtype(x.dtype, jnp.floating) else x, p)
        s, _ = step(p2, s, jnp.full(5, 0.1 * k, jnp.float32), jnp.zeros(5, jnp.float32))
    assert len(traces) == 1


def test_derivative_from_rate_inputs_and_refusals(vehicle32):
    from jaxauv.controller import compile_controller, rate_axes

    assert rate_axes(True) == (False, True, True, True, True)
    assert rate_axes(["yaw"]) == (False, False, False, False, True)
    with pytest.raises(ValueError, match="surge"):
        _ctrl(vehicle32, derivative_from_rate=["surge"])
    with pytest.raises(ValueError, match="derivative_on_measurement"):
        _ctrl(vehicle32, derivative_from_rate=True, derivative_on_measurement=False)
    p = _ctrl(vehicle32, derivative_from_rate=["pitch", "yaw"])
    s0 = controller_init(p, jnp.array([0.0, 0.0, 0.0, 0.1, 0.2]))
    np.testing.assert_array_equal(np.asarray(s0.pid.filter), [0.0, 0.0, 0.0, 0.0, 0.0])  # bumpless: rates at 0
    sp = jnp.array([0.0, 0.1, -0.1, 0.17, 0.09])
    meas = jnp.array([0.01, 0.02, -0.01, 0.05, 0.0])
    with pytest.raises(ValueError, match="no rate"):
        controller_step(p, s0, sp, meas)
    nan = jnp.float32(jnp.nan)
    rate = jnp.array([nan, nan, nan, 0.01, -0.02])  # the unused entries may be NaN
    s1, q = controller_step(p, s0, sp, meas, rate)
    assert int(s1.faults) == 0 and np.all(np.isfinite(np.asarray(q)))
    # a bad rate on a rate axis holds that axis only, and counts a fault
    s2, q2 = controller_step(p, s0, sp, meas, rate.at[4].set(nan))
    assert int(s2.faults) == 1 and np.all(np.isfinite(np.asarray(q2)))
    np.testing.assert_array_equal(np.asarray(s2.pid.filter)[4], np.asarray(s0.pid.filter)[4])
    np.testing.assert_array_equal(np.asarray(s2.command)[:4], np.asarray(s1.command)[:4])
    # the compiled host-loop step is the same function
    step = compile_controller(p, s0)
    s3, q3 = step(s0, sp, meas, rate)
    s4, q4 = jax.jit(lambda s, r: controller_step(p, s, sp, meas, r))(s0, rate)
    np.testing.assert_array_equal(np.asarray(q3), np.asarray(q4))
    np.testing.assert_array_equal(np.asarray(s3.pid.filter), np.asarray(s4.pid.filter))
    with pytest.raises(ValueError, match="no rate"):
        step(s0, sp, meas)
