"""The sensor chain in the closed loop: explicit keys, finite and off the wall, batches of keys."""

import os
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxauv
from jaxauv.io import recommended_gains
from jaxauv.sensors import make_sensors

SET1 = [0.0, 0.1, -0.1, np.radians(10.0), np.radians(5.0)]


@pytest.fixture(scope="module")
def table4_runs():
    """Both Table IV command sets, sensors on, 3 sensor seeds each: one compiled batch."""
    v = jaxauv.paper_vehicle()
    sc = jaxauv.make_scenario(SET1, current=[-0.05, 0.0, 0.0], duration=40.0, pipe_diameter=0.8,
                              sensors=make_sensors())
    sps = jnp.stack([sc.setpoint] * 3 + [-sc.setpoint] * 3)
    keys = jax.random.split(jax.random.key(7), 6)
    run = jax.jit(jax.vmap(lambda sp, k: jaxauv.rollout(v, recommended_gains(), eqx.tree_at(
        lambda s: s.setpoint, sc, sp), key=k)))
    return run(sps, keys), sps


def test_sensor_loop_stays_finite_and_off_the_wall(table4_runs):
    tr, sps = table4_runs
    for leaf in (tr.eta, tr.nu, tr.flows, tr.measurement):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert float(jnp.min(tr.wall_clearance)) > 0.0
    assert np.all(np.asarray(tr.faults) == 0)
    assert float(jnp.mean(tr.fix_valid)) > 0.9  # dropouts and spikes are rare, and filtered out
    # and it goes where it is told: the true pitch ends within 1 deg of the command in every run
    np.testing.assert_allclose(np.asarray(tr.eta[:, -1, 4]), np.asarray(sps[:, 3]), atol=np.radians(1.0))


def test_sensor_noise_follows_the_key(table4_runs):
    tr, _ = table4_runs
    # same setpoint, different keys: different noise, so different measurements
    assert float(jnp.max(jnp.abs(tr.measurement[0] - tr.measurement[1]))) > 1e-4


def test_without_a_key_the_run_draws_from_the_scenario_seed(vehicle32):
    from jaxauv.simulate import trace_count

    sc = jaxauv.make_scenario(SET1, duration=2.0, pipe_diameter=0.8, sensors=make_sensors(seed=3))  # shares a compile below
    a = jaxauv.simulate(vehicle32, recommended_gains(), sc)  # the seed travels with the scenario
    b = jaxauv.simulate(vehicle32, recommended_gains(), sc, key=jax.random.key(3))
    np.testing.assert_array_equal(np.asarray(a.measurement), np.asarray(b.measurement))
    traces = trace_count()
    other = eqx.tree_at(lambda s: s.sensors.seed, sc, jnp.asarray(4, jnp.uint32))
    c = jaxauv.simulate(vehicle32, recommended_gains(), other)
    assert trace_count() == traces  # a seed is a leaf's value: no retrace
    assert float(jnp.max(jnp.abs(a.measurement - c.measurement))) > 1e-5
    d = jaxauv.simulate(vehicle32, recommended_gains(), other, key=jax.random.key(3))  # an explicit key wins
    np.testing.assert_array_equal(np.asarray(a.measurement), np.asarray(d.measurement))
    with pytest.raises(ValueError, match="sensors.seed"):
        make_sensors(seed=-1)


def test_simulate_batch_derives_one_key_per_run(vehicle32):
    sc = jaxauv.make_scenario(SET1, duration=2.0, pipe_diameter=0.8, sensors=make_sensors(seed=5))
    g = recommended_gains()
    scs = jax.tree.map(lambda x: jnp.broadcast_to(x, (2,) + x.shape), sc)
    tr = jaxauv.simulate_batch(vehicle32, g, scs, in_axes=(None, None, 0))
    assert tr.eta.shape == (2, 20, 6) and np.all(np.isfinite(np.asarray(tr.eta)))
    assert float(jnp.max(jnp.abs(tr.measurement[0] - tr.measurement[1]))) > 0  # different noise per run
    # run i draws from fold_in(key(seed), i): the documented derivation, checked against one plain run
    one = jaxauv.simulate(vehicle32, g, sc, key=jax.random.fold_in(jax.random.key(5), 1))
    np.testing.assert_allclose(np.asarray(tr.measurement[1]), np.asarray(one.measurement), atol=1e-5)
    keyed = jaxauv.simulate_batch(vehicle32, g, scs, keys=jax.random.split(jax.random.key(1), 2),
                                  in_axes=(None, None, 0))
    assert float(jnp.max(jnp.abs(keyed.measurement[1] - tr.measurement[1]))) > 0  # explicit keys win


def test_sensors_report_absolute_attitude_from_a_tilted_start(vehicle32):
    """The IMU resets to zero at the start; the chain adds the declared start back (setpoints are absolute)."""
    eta0 = [0.0, 0.0, 0.0, 0.0, np.radians(5.0), np.radians(20.0)]
    sc = jaxauv.make_scenario([0.0, 0.0, 0.0, 0.0, np.radians(20.0)], eta0=eta0, duration=30.0, pipe_diameter=0.8,
                              sensors=make_sensors())
    tr = jaxauv.simulate(vehicle32, recommended_gains(), sc, key=jax.random.key(2))
    assert abs(float(tr.measurement[0, 3]) - np.radians(5.0)) < np.radians(0.5)
    assert abs(float(tr.eta[-1, 4])) < np.radians(1.0)  # pitched back to the absolute 0 deg
    assert abs(float(tr.eta[-1, 5]) - np.radians(20.0)) < np.radians(1.0)


def test_filter_range_named_for_batched_gains(vehicle32):
    g = recommended_gains()
    bad = eqx.tree_at(lambda g: g.N, g, g.N.at[4].set(25.0))
    gains = jax.tree.map(lambda a, b: jnp.stack([a, b]), g, bad)
    sc = jaxauv.make_scenario(SET1, duration=1.0)
    with pytest.raises(ValueError, match="yaw"):
        jaxauv.simulate_batch(vehicle32, gains, sc, in_axes=(None, 0, None))


def test_noise_draw_statistics():
    """draw_noise: standard normals (16-bit inverse CDF), open-interval uniforms, exclusive dropout/spike."""
    from jaxauv.sensors import UNIFORM_BITS, _sonar_readings, draw_noise
    from jaxauv.sonar import make_pipe
    params = make_sensors(dropout=0.05, spike=0.02)
    noise = jax.jit(lambda k: draw_noise(params, k, (20000,)))(jax.random.key(3))
    z = np.concatenate([np.asarray(noise.imu).reshape(20000, -1), np.asarray(noise.normals)], axis=1)
    n = z.size  # 320 000 normals: the mean's std is 1.8e-3, the std's 1.3e-3
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01
    assert abs(np.mean(np.abs(z) > 1.959964) - 0.05) < 0.002  # the two-sided 5 % tail
    assert np.abs(z).max() < 4.43 and n > 3e5  # the 16-bit inverse CDF ends at 4.42 sigma
    u = np.asarray(noise.uniforms)
    assert u.min() > 0.0 and u.max() < 1.0
    np.testing.assert_allclose(u * (1 << UNIFORM_BITS) % 1.0, 0.5)  # cell centres of 2^-16 cells
    # the channels are independent: no correlation between neighbouring numbers of a tick
    assert np.max(np.abs(np.corrcoef(z[:, :6].T) - np.eye(6))) < 0.02
    eta = jnp.zeros(6)
    ranges, echo = jax.vmap(lambda nz: _sonar_readings(params, make_pipe(0.4), eta, nz))(noise)
    dropped, spiked = ~np.asarray(echo), np.asarray(ranges) >= float(params.sonars.max_range)
    assert abs(dropped.mean() - 0.05) < 0.004 and abs(spiked.mean() - 0.02) < 0.003
    assert not (dropped & spiked).any()


def test_unrolled_threefry_gives_jax_random_bits():
    """The chain's own Threefry (one kernel on XLA:CPU) draws exactly jax.random.bits' words, so a run's
    noise stays a function of its key alone; under jit and vmap, odd and even sizes, several keys."""
    from jaxauv.sensors import _random_bits

    ours = jax.jit(_random_bits, static_argnums=1)
    for seed, shape in ((0, (7,)), (2**31 + 5, (3, 5, 4))):
        key = jax.random.key(seed)
        np.testing.assert_array_equal(np.asarray(ours(key, shape)), np.asarray(jax.random.bits(key, shape, jnp.uint32)))
    keys = jax.random.split(jax.random.key(11), 16)
    ours = jax.jit(jax.vmap(lambda k: _random_bits(k, (60, 10))))(keys)
    ref = jax.jit(jax.vmap(lambda k: jax.random.bits(k, (60, 10), jnp.uint32)))(keys)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(ref))
    assert len(np.unique(np.asarray(ours))) > 9000  # not a constant: distinct words across keys and counters



def _chain_runs(params, ticks, batch, components):
    """The chain alone over a synthetic trajectory (weaving, rolling, yawing), one compiled vmapped scan."""
    from jaxauv.dynamics import PlantState
    from jaxauv.sensors import (draw_noise, pack_state, sensors_init, sensors_step, sensors_step_components,
                                split_noise, unpack_state)
    from jaxauv.sonar import make_pipe
    pipe = make_pipe(0.8)

    def plant_at(i, phase):
        t = i.astype(jnp.float32) * 0.1
        eta = jnp.stack([0.05 * t, 0.1 * jnp.sin(0.3 * t + phase), 0.08 * jnp.cos(0.2 * t), 0.05 * jnp.sin(t),
                         0.1 * jnp.sin(0.1 * t), 3.0 * jnp.sin(0.05 * t + phase)])
        nu = jnp.stack([0.05 + 0 * t, 0.03 * jnp.cos(0.3 * t + phase), -0.016 * jnp.sin(0.2 * t),
                        0.05 * jnp.cos(t), 0.01 * jnp.cos(0.1 * t), 0.15 * jnp.cos(0.05 * t + phase)])
        return PlantState(eta=eta, nu=nu, flows=jnp.zeros(7))

    def one(key, phase):
        s0 = sensors_init(params, plant_at(jnp.zeros((), jnp.int32), phase), pipe, key)
        noise = draw_noise(params, key, (ticks,))
        if components:
            def body(c, x):
                return sensors_step_components(params, c, (plant_at(x[0], phase), pipe), x[1], rate=True)
            c, out = jax.lax.scan(body, unpack_state(s0), (jnp.arange(ticks), split_noise(noise)))
            return pack_state(c), out

        def body(s, x):
            s, (m, info) = sensors_step(params, s, (plant_at(x[0], phase), pipe), noise=x[1])
            return s, (m, info.fix_valid, info.rate)
        return jax.lax.scan(body, s0, (jnp.arange(ticks), noise))

    keys = jax.random.split(jax.random.key(11), batch)
    return jax.jit(jax.vmap(one))(keys, jnp.linspace(0.0, 3.0, batch))


# one chain (two compiles per chain): the Kalman filter, the attitude filter, sonars every second tick
LAYOUT_OPTIONS = [dict(spike=0.05, dropout=0.05, sonar_every=2)]


def _compare_layouts():
    """Both layouts of each LAYOUT_OPTIONS chain; per option: fix rate, whether the Hampel filter rejected,
    the state leaves and outputs that differ, and whether pack_state(unpack_state(s)) is s."""
    from jaxauv.sensors import pack_state, unpack_state
    report = []
    for options in LAYOUT_OPTIONS:
        params = make_sensors(**options)
        (s_ref, out_ref), (s_new, out_new) = (_chain_runs(params, 80, 8, c) for c in (False, True))
        leaves = [(np.asarray(a), np.asarray(b)) for a, b in
                  zip(jax.tree.leaves((s_ref, out_ref)), jax.tree.leaves((s_new, out_new)))]
        one = jax.tree.map(lambda x: x[0], s_ref)
        back = pack_state(unpack_state(one))
        report.append(dict(
            fix_rate=float(jnp.mean(out_ref[1])), rejected=not bool(jnp.all(s_ref.hampel.accepted)),
            rate_nan=[bool(np.all(np.isnan(np.asarray(out_ref[2][..., i])))) for i in range(5)],
            differ=[i for i, (a, b) in enumerate(leaves) if not np.array_equal(a, b, equal_nan=True)],
            max_diff=max(float(np.nanmax(np.abs(a.astype(float) - b.astype(float)))) for a, b in leaves),
            round_trip=jax.tree.structure(back) == jax.tree.structure(one) and all(
                np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(back)))))
    return report


def test_batched_chain_layout_equals_the_arrays_to_the_bit():
    """sensors_step_components (per-component scalars: what the batched rollout runs) against sensors_step,
    vmapped: every state leaf and output (the rate for derivative_from_rate included) equal to the bit, over
    spikes, dropouts and lost fixes.  Run without
    fused multiply-adds (AVX has none, and XLA reads the flag at start, so in a fresh interpreter): XLA
    forms them where a fusion's boundaries allow, and those differ between the layouts; the arithmetic
    itself is the same.  In this process, with them, the outputs agree to float32 rounding."""
    import json
    import subprocess
    import sys
    from pathlib import Path
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_max_isa=AVX", PYTHONPATH=str(Path(__file__).parents[1]))
    r = subprocess.run([sys.executable, __file__, "--compare-layouts"], env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    for options, rep in zip(LAYOUT_OPTIONS, json.loads(r.stdout.splitlines()[-1])):
        assert 0.2 < rep["fix_rate"] < 0.95 and rep["rejected"], (options, rep)  # every path ran
        assert rep["differ"] == [] and rep["max_diff"] == 0.0, (options, rep)
        assert rep["rate_nan"] == [True, False, False, False, False], (options, rep)  # only surge has none
        assert rep["round_trip"], options


def test_tick_noise_is_the_whole_draw_at_that_tick():
    """What the batched rollout hashes inside its time loop equals the whole rollout's draw, to the bit."""
    from jaxauv.sensors import draw_noise, inline_noise, split_noise, tick_noise
    params, ticks = make_sensors(), 37
    keys = jax.random.split(jax.random.key(3), 4)
    assert inline_noise(params, keys[0], ticks)
    whole = jax.jit(jax.vmap(lambda k: split_noise(draw_noise(params, k, (ticks,), jnp.float32))))(keys)
    per_tick = jax.jit(jax.vmap(lambda k: jax.vmap(lambda t: tick_noise(params, k, t, jnp.float32))(
        jnp.arange(ticks))))(keys)
    assert jax.tree.structure(whole) == jax.tree.structure(per_tick)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(per_tick)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert len(jax.tree.leaves(whole)) == 12 + 4 + 3 and float(jnp.std(whole["imu"][0][0])) > 0.5


if __name__ == "__main__" and sys.argv[1:] == ["--compare-layouts"]:
    import json
    print(json.dumps(_compare_layouts()))
