"""simulate(): jit, vmap over parameter leaves, grad, trace counts."""

import dataclasses
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxauv
from jaxauv.io import paper_gains, recommended_gains
from jaxauv.simulate import trace_count

SET1 = [0.0, 0.1, -0.1, np.radians(10.0), np.radians(5.0)]


@pytest.fixture(scope="module")
def short():
    return jaxauv.make_scenario(SET1, current=[-0.05, 0.0, 0.0], duration=8.0)


def test_trajectory_shapes_and_time_axis(vehicle32, short):
    tr = jaxauv.simulate(vehicle32, recommended_gains(), short)
    assert tr.eta.shape == (80, 6) and tr.nu.shape == (80, 6) and tr.flows.shape == (80, 7)
    assert tr.setpoint.shape == (80, 5)
    np.testing.assert_allclose(np.asarray(tr.t[:3]), [0.0, 0.1, 0.2], atol=1e-6)
    assert np.all(np.isfinite(np.asarray(tr.eta)))


def test_vmap_over_vehicles_equals_single_runs(short):
    base = jaxauv.paper_vehicle()
    scales = np.linspace(0.8, 1.2, 8)

    def perturbed(s):
        return eqx.tree_at(lambda v: (v.mass, v.hydro.Y_vv, v.jets.lever), base,
                           (base.mass * s, base.hydro.Y_vv * s**2, base.jets.lever / s))

    gains = recommended_gains()
    singles = [jaxauv.simulate(perturbed(s), gains, short) for s in scales]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *[perturbed(s) for s in scales])
    batched = jax.jit(jax.vmap(lambda v: jaxauv.rollout(v, gains, short)))(batch)
    for i, single in enumerate(singles):
        np.testing.assert_allclose(np.asarray(batched.eta[i]), np.asarray(single.eta), rtol=1e-5, atol=1e-6)
    # the perturbation is real: the runs differ
    assert float(jnp.max(jnp.abs(batched.eta[0] - batched.eta[-1]))) > 1e-3


def test_vmap_over_gains_and_setpoints(vehicle32, short):
    g = recommended_gains()
    gains = jax.tree.map(lambda x, y: jnp.stack([x, y]), g, eqx.tree_at(lambda g: g.P, g, 0.5 * g.P))
    sps = jnp.stack([short.setpoint, -short.setpoint])
    f = jax.jit(jax.vmap(lambda gg, sp: jaxauv.rollout(vehicle32, gg, eqx.tree_at(lambda s: s.setpoint, short, sp))))
    tr = f(gains, sps)
    one = jaxauv.simulate(vehicle32, eqx.tree_at(lambda g: g.P, g, 0.5 * g.P),
                          eqx.tree_at(lambda s: s.setpoint, short, -short.setpoint))
    np.testing.assert_allclose(np.asarray(tr.eta[1]), np.asarray(one.eta), rtol=1e-5, atol=1e-6)


def test_simulate_traces_once_per_shape(vehicle32, short):
    before = trace_count()
    g = recommended_gains()
    for k in range(3):
        v = eqx.tree_at(lambda v: v.mass, vehicle32, vehicle32.mass * (1 + 0.05 * k))
        sc = eqx.tree_at(lambda s: s.current, short, short.current * (1 + k))
        gk = eqx.tree_at(lambda g: (g.P, g.D), g, (g.P * (1 + 0.1 * k), g.D * (1 - 0.1 * k)))
        jaxauv.simulate(v, gk, sc)
    assert trace_count() - before <= 1  # 0 if an earlier test already compiled this shape


def test_grad_wrt_gains_and_coefficients(x64):
    """One compiled gradient, used from a 5 deg pitch step and from rest (zero setpoint)."""
    v = jaxauv.paper_vehicle()
    sc = jaxauv.make_scenario([0.0] * 5, duration=3.0, logic="smooth")

    @jax.jit
    @jax.grad
    def grad(params, setpoint):
        gains, hydro = params
        vv = eqx.tree_at(lambda v: v.hydro, v, hydro)
        tr = jaxauv.rollout(vv, gains, eqx.tree_at(lambda s: s.setpoint, sc, setpoint))
        return jnp.mean((tr.eta[:, 4] - setpoint[3]) ** 2) + jnp.mean(tr.eta[:, :3] ** 2)

    step = jnp.array([0.0, 0.0, 0.0, np.radians(5.0), 0.0])
    for setpoint in (step, jnp.zeros(5)):
        gg, gh = grad((recommended_gains(), v.hydro), setpoint)
        for leaf in jax.tree.leaves((gg, gh)):
            assert np.all(np.isfinite(np.asarray(leaf)))
    gg, gh = grad((recommended_gains(), v.hydro), step)
    assert abs(float(gh.M_qq)) > 0
    # a larger pitch P speeds the step up: the loss gradient says so
    assert float(gg.P[3]) < 0


def test_paper_gains_loaded_as_printed():
    g = paper_gains()
    np.testing.assert_allclose(np.asarray(g.I), [0.001, 0.00045, 0.001, 0.0005, 0.0002])
    np.testing.assert_allclose(np.asarray(g.P), [0.1, 0, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(g.D), [5, 20, 10, 0.5, 1])
    np.testing.assert_allclose(np.asarray(g.N), [5, 5, 10, 5, 10])


def test_other_entry_points_trace_once():
    """openloop_velocities and step_info compile once per shape, whatever the values."""
    from jaxauv.metrics import step_info
    from jaxauv.openloop import openloop_velocities

    t = jnp.linspace(0.0, 10.0, 101)
    before = step_info._cache_size()
    for k in range(3):
        step_info(t, 1.0 - jnp.exp(-t / (1.0 + k)), 0.0, 1.0 + 0.1 * k)
    assert step_info._cache_size() - before <= 1
    base = jaxauv.paper_vehicle()
    before = openloop_velocities._cache_size()
    for k in range(2):
        openloop_velocities(eqx.tree_at(lambda v: v.jets.lever, base, base.jets.lever * (1 + 0.1 * k)),
                            duration=2.0)
    assert openloop_velocities._cache_size() - before == 1


def test_batched_layout_equals_single_runs(x64):
    """simulate_batch (the vectorised plant layout) gives the same numbers as single rollouts."""
    v = jaxauv.paper_vehicle()
    g = recommended_gains()
    sc = jaxauv.make_scenario(SET1, current=[-0.05, 0.0, 0.0], duration=3.0)
    sps = jnp.stack([sc.setpoint, -sc.setpoint, 0.5 * sc.setpoint, sc.setpoint])
    # the last run starts beside the wall, heading into it: it hits, bounces and slides (contact in both layouts)
    eta0 = jnp.zeros((4, 6)).at[3].set(jnp.asarray([0.0, 0.33, 0.0, 0.0, 0.0, 0.05]))
    nu0 = jnp.zeros((4, 6)).at[3].set(jnp.asarray([0.1, 0.1, 0.0, 0.2, 0.0, 0.1]))
    scs = jax.tree.map(lambda x: jnp.broadcast_to(x, (4,) + x.shape), sc)
    scs = eqx.tree_at(lambda s: (s.setpoint, s.eta0, s.nu0), scs, (sps, eta0, nu0))
    batch = jaxauv.simulate_batch(v, g, scs, in_axes=(None, None, 0))
    assert float(jnp.max(batch.contact_force[3])) > 0.5 and float(jnp.max(batch.contact_force[0])) == 0.0
    for i in range(4):
        one = jaxauv.simulate(v, g, eqx.tree_at(lambda s: (s.setpoint, s.eta0, s.nu0), sc, (sps[i], eta0[i], nu0[i])))
        np.testing.assert_allclose(np.asarray(batch.eta[i]), np.asarray(one.eta), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(batch.flows[i]), np.asarray(one.flows), rtol=0, atol=1e-16)
        for name in ("contact_force", "contact_station", "contact_angle"):
            np.testing.assert_allclose(np.asarray(getattr(batch, name)[i]), np.asarray(getattr(one, name)),
                                       rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def flat_vs_tree(short):
    """The flat loop state against simulate's tree one (the perfect run's compile is shared with the tests
    above), sensors off and on, hard logic, 8 s."""
    flat_run = eqx.filter_jit(lambda v, g, s: jaxauv.rollout(v, g, s, flat_carry=True, skip_far=True))
    v, g = jaxauv.paper_vehicle(), recommended_gains()
    return {name: (flat_run(v, g, s), jaxauv.simulate(v, g, s))
            for name, s in (("perfect", short), ("sensors", dataclasses.replace(short, sensors=jaxauv.make_sensors())))}


@pytest.mark.parametrize("case", ["perfect", "sensors"])
def test_flat_carry_is_bit_identical_to_the_tree(flat_vs_tree, case):
    flat, tree = flat_vs_tree[case]
    for f in ("t", "eta", "nu", "setpoint", "measurement", "command", "flows", "pump_flows", "wall_clearance",
              "contact_force", "contact_station", "contact_angle", "fix_valid", "faults"):
        a, b = np.asarray(getattr(flat, f)), np.asarray(getattr(tree, f))
        assert a.dtype == b.dtype and a.shape == b.shape, f
        assert a.tobytes() == b.tobytes(), f"{case}: {f} differs"
    # the run is not trivial: the vehicle moved and the sensors saw something other than the truth
    assert float(np.max(np.abs(np.asarray(flat.eta[-1, 1:3])))) > 0.003
    if case == "sensors":
        assert not np.array_equal(np.asarray(flat.measurement[:, 1]), np.asarray(flat.eta[:, 1]))


def test_perfect_rate_is_the_measurement_derivative(vehicle32, short):
    # an independent oracle: central differences of the perfect measurement along a moving run
    from jaxauv.dynamics import PlantState
    from jaxauv.sensors import perfect_measurement, perfect_rate

    tr = jaxauv.simulate(vehicle32, recommended_gains(), short)
    states = PlantState(eta=tr.eta, nu=tr.nu, flows=tr.pump_flows)
    meas = np.asarray(jax.vmap(perfect_measurement)(states), np.float64)
    rate = np.asarray(jax.vmap(perfect_rate)(states), np.float64)
    central = (meas[2:] - meas[:-2]) / (2 * float(short.control_period))
    assert np.all(np.isnan(rate[:, 0]))
    scale = np.max(np.abs(rate[1:-1, 1:]), axis=0)
    assert np.all(scale > 1e-3)  # every rate axis moves in this run
    err = np.max(np.abs(central[:, 1:] - rate[1:-1, 1:]), axis=0)
    assert np.all(err < 0.05 * scale), (err, scale)


def test_rate_form_batched_sensor_layout_equals_single_runs(vehicle32):
    """derivative_from_rate with the sensors on: simulate_batch (the batched sensor layout, its rate from
    sensors_step_components) against simulate (the array chain, SensorInfo.rate), same keys (float32: the
    layouts' fusions differ in the last bit, measured 4e-9 m, 4e-7 command)."""
    v, g = vehicle32, recommended_gains()
    sc = jaxauv.make_scenario(SET1, current=[-0.05, 0.0, 0.0], duration=4.0, sensors=jaxauv.make_sensors(),
                              derivative_from_rate=True)
    keys = jax.random.split(jax.random.key(5), 2)
    batch = jaxauv.simulate_batch(v, g, sc, keys=keys, in_axes=(None, None, None))
    for i in range(2):
        one = jaxauv.simulate(v, g, sc, key=keys[i])
        assert int(one.faults) == 0
        np.testing.assert_allclose(np.asarray(batch.eta[i]), np.asarray(one.eta), rtol=0, atol=1e-6)
        np.testing.assert_allclose(np.asarray(batch.command[i]), np.asarray(one.command), rtol=0, atol=2e-5)
    # the two keys' noise reaches the derivative path: their commands differ
    assert float(np.max(np.abs(np.asarray(batch.command[0] - batch.command[1])))) > 1e-4


def _scan_unrolls(jaxpr, length):
    # the unroll parameter of every scan of that length in a (closed) jaxpr, nested ones included
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] == length:
            found.append(eqn.params["unroll"])
        for p in eqn.params.values():
            for sub in (p if isinstance(p, (tuple, list)) else (p,)):
                inner = getattr(sub, "jaxpr", None)
                if inner is not None:
                    found += _scan_unrolls(getattr(inner, "jaxpr", inner), length)
    return found


def test_unrolled_substeps_keep_the_values(short):
    """``rollout(unroll_substeps=k)`` unrolls the plant's 10-substep loop (the scan's unroll parameter,
    seen in the traced program, a k that does not divide 10 included) and the fully unrolled loop gives
    the rolled loop's values to float rounding; the pipe wall and the -0.05 m/s current are on."""
    v, g = jaxauv.paper_vehicle(), recommended_gains()
    ref = jaxauv.simulate(v, g, short)  # compiled by the first test of this module already
    for k in (10, 3):
        fn = lambda v, g, s, k=k: jaxauv.rollout(v, g, s, skip_far=True, unroll_substeps=k)  # noqa: E731
        assert set(_scan_unrolls(jax.make_jaxpr(fn)(v, g, short).jaxpr, short.substeps)) == {k}
    got = eqx.filter_jit(lambda v, g, s: jaxauv.rollout(v, g, s, skip_far=True, unroll_substeps=10))(v, g, short)
    for f in ("eta", "nu", "flows", "pump_flows", "wall_clearance"):
        np.testing.assert_allclose(np.asarray(getattr(got, f)), np.asarray(getattr(ref, f)), rtol=1e-5,
                                   atol=1e-6, err_msg=f"unrolled: {f}")
    assert set(_scan_unrolls(jax.make_jaxpr(lambda v, g, s: jaxauv.rollout(v, g, s))(v, g, short).jaxpr,
                             short.substeps)) == {1}
    assert float(np.max(np.abs(np.asarray(ref.eta[-1, 1:3])))) > 0.003  # the vehicle really moved
