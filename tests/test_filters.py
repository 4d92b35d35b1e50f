"""Filters against analytic values: boxcar lag, Hampel spike removal, Kalman convergence, delay fit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import itertools

from jaxauv.filters import (FusionEstimate, Hampel, KalmanFusion, SlidingAverage, _median_rows, _merge_network,
                            accel_to_pipe, filter_delay, hampel_init, hampel_step, kalman_init, kalman_step,
                            sliding_init, sliding_step)

DT = 0.1
N = 150  # the paper's 15 s at 0.1 s


def _run_sliding(params, x, valid=None, initial=0.0):
    x = jnp.asarray(x)
    valid = jnp.ones(x.shape, bool) if valid is None else jnp.asarray(valid)
    return np.asarray(_sliding_jit(params, x, valid, jnp.asarray(initial, x.dtype)))


@jax.jit
def _sliding_jit(params, x, valid, initial):
    def body(s, xv):
        return sliding_step(params, s, xv[0], xv[1])

    _, y = jax.lax.scan(body, sliding_init(params, x.shape[1], initial, x.dtype), (x, valid))
    return y


def _run_hampel(params, x, valid=None):
    x = jnp.asarray(x)
    valid = jnp.ones(x.shape, bool) if valid is None else jnp.asarray(valid)
    return tuple(np.asarray(v) for v in _hampel_jit(params, x, valid))


@jax.jit
def _hampel_jit(params, x, valid, prefill=None):
    def body(s, xv):
        s, y = hampel_step(params, s, xv[0], xv[1])
        return s, (y, s.accepted)

    if prefill is None:
        init = hampel_init(params, x.shape[1], dtype=x.dtype)
    else:
        init = hampel_init(params, x.shape[1], prefill, dtype=x.dtype, prefill=True)
    _, (y, acc) = jax.lax.scan(body, init, (x, valid))
    return y, acc


def _run_kalman(params, z, a, valid=None):
    z, a = jnp.asarray(z), jnp.asarray(a)
    valid = jnp.ones(z.shape, bool) if valid is None else jnp.asarray(valid)
    return _kalman_jit(params, z, a, valid)


@jax.jit
def _kalman_jit(params, z, a, valid):
    def body(s, inp):
        return kalman_step(params, s, *inp)

    _, est = jax.lax.scan(body, kalman_init(params, jnp.zeros((), z.dtype)), (z, a, valid))
    return est


# ---------------------------------------------------------------------------------------- sliding average

def test_sliding_ramp_lags_half_window(x64):
    a = 0.03  # m/s
    t = DT * np.arange(600)
    y = _run_sliding(SlidingAverage(N), (a * t)[:, None])[:, 0]
    k = np.arange(600)
    # partial window: mean of samples 0..k; full: lag of exactly (N-1)/2 samples
    np.testing.assert_allclose(y[:N], a * DT * k[:N] / 2, atol=1e-12)
    np.testing.assert_allclose(y[N - 1:], a * DT * (k[N - 1:] - (N - 1) / 2), atol=1e-12)
    d = float(filter_delay(t, a * t, y, max_lag=N + 10))
    assert d == pytest.approx((N - 1) / 2 * DT, abs=1e-9)  # 7.45 s


@pytest.mark.parametrize("dtype", [jnp.float32, "float64"])
def test_sliding_constant(dtype, request):
    if dtype == "float64":
        request.getfixturevalue("x64")
        dtype = jnp.float64
    x = jnp.full((400, 2), 0.37, dtype)
    y = _run_sliding(SlidingAverage(N), x)
    assert y.dtype == dtype
    np.testing.assert_allclose(y, 0.37, rtol=1e-6 if dtype == jnp.float32 else 1e-14)


def test_sliding_ignores_invalid(x64):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 3))
    valid = rng.random((500, 3)) > 0.3
    x_bad = np.where(valid, x, 1e6)  # garbage where invalid must not leak
    w = 40
    y = _run_sliding(SlidingAverage(w), x_bad, valid)
    for k in (5, 39, 40, 250, 499):
        lo = max(0, k - w + 1)
        m, v = x[lo:k + 1], valid[lo:k + 1]
        np.testing.assert_allclose(y[k], (m * v).sum(0) / v.sum(0), atol=1e-12)


def test_sliding_holds_when_window_empty(x64):
    x = np.ones((10, 1))
    valid = np.zeros((10, 1), bool)
    valid[3] = True
    y = _run_sliding(SlidingAverage(4), 2.0 * x, valid, initial=0.5)[:, 0]
    # 0.5 until the first valid sample, then 2.0, held after it leaves the window
    np.testing.assert_array_equal(y, [0.5, 0.5, 0.5, 2, 2, 2, 2, 2, 2, 2])


def test_sliding_window_validation():
    with pytest.raises(ValueError, match="window"):
        SlidingAverage(0)


# ---------------------------------------------------------------------------------------- Hampel

SPIKES = [20, 33, 47, 60, 81, 95, 130]


def _spiky(base):
    x = np.array(base, float)
    for j, i in enumerate(SPIKES):
        x[i] += 1.0 if j % 2 == 0 else -1.0
    return x


def test_hampel_constant_with_spikes_exact(x64):
    x = _spiky(np.full(200, 1.5))
    y, acc = _run_hampel(Hampel(window=7), x[:, None])
    assert np.max(np.abs(y[:, 0] - 1.5)) < 1e-12
    assert set(np.flatnonzero(~acc[:, 0])) == set(SPIKES)


def test_hampel_sine_with_spikes(x64):
    t = DT * np.arange(400)
    clean = 0.1 * np.sin(2 * np.pi * t / 10.0)  # 0.1 m, 10 s period: 6 mm per sample at most
    y, acc = _run_hampel(Hampel(window=7), _spiky(clean)[:, None])
    err = np.abs(y[:, 0] - clean)
    assert err.max() < 0.01  # < 1 % of the 1 m spike (a held sample is one step stale)
    assert not acc[SPIKES, 0].any()
    # a causal window sees a turning point as an outlier (small MAD): a few clean samples are
    # held one step; a floor of 1 cm (about the sonar noise) stops that
    others = np.setdiff1d(np.arange(400), SPIKES)
    assert 0 < np.sum(~acc[others, 0]) < 0.05 * others.size
    y, acc = _run_hampel(Hampel(window=7, floor=0.01), _spiky(clean)[:, None])
    assert acc[others, 0].all() and not acc[SPIKES, 0].any()
    np.testing.assert_allclose(y[others, 0], clean[others], atol=1e-15)


def test_hampel_passes_step_after_half_window(x64):
    k = 7
    x = np.where(np.arange(100) >= 50, 1.0, 0.0)
    y, _ = _run_hampel(Hampel(window=k), x[:, None])
    # (k-1)/2 samples held, then the median has moved to the new level
    np.testing.assert_array_equal(y[:50 + (k - 1) // 2, 0], 0.0)
    np.testing.assert_array_equal(y[50 + (k - 1) // 2:, 0], 1.0)


def test_hampel_range_gate_and_dropouts(x64):
    x = np.full((60, 2), 0.8)
    x[10:25, 0] = 9.0  # a burst of out-of-range spikes longer than the window
    x[30, 1] = np.nan  # a dropout
    valid = np.ones((60, 2), bool)
    valid[40:43, 1] = False
    x[40:43, 1] = -5.0
    y, acc = _run_hampel(Hampel(window=5, lower=0.02, upper=4.0), x, valid)
    np.testing.assert_array_equal(y, 0.8)
    assert not acc[10:25, 0].any() and not acc[30, 1] and not acc[40:43, 1].any()
    assert acc[25:, 0].all()


def test_hampel_floor_keeps_quantised_noise():
    # LSB-level dither around a flat signal: MAD is 0, the floor keeps it from being held
    x = np.tile([1.0, 1.0, 1.0, 1.01], 20)[:, None]
    _, acc_nofloor = _run_hampel(Hampel(window=7), x)
    _, acc = _run_hampel(Hampel(window=7, floor=0.02), x)
    assert not acc_nofloor.all() and acc.all()


def test_sorting_network_sorts_and_gives_the_median():
    for n in range(1, 10):
        net = _merge_network(n)
        assert all(0 <= a < b < n for a, b in net)
        for bits in itertools.product([0, 1], repeat=n):  # zero-one principle: sorts every input
            r = list(bits)
            for a, b in net:
                r[a], r[b] = min(r[a], r[b]), max(r[a], r[b])
            assert r == sorted(bits)
        v = np.random.default_rng(n).normal(size=(n, 4))
        np.testing.assert_allclose(np.asarray(_median_rows(jnp.asarray(v))), np.median(v, axis=0), rtol=1e-6)
    assert len(_merge_network(7)) == 16  # Batcher's count, against 21 for the bubble network


def test_hampel_prefilled_window_matches_the_masked_one(x64):
    # once the window holds `window` in-range samples the two starts filter identically
    rng = np.random.default_rng(3)
    x = 0.2 + 0.002 * rng.normal(size=(300, 3))
    x[rng.integers(0, 300, 30), rng.integers(0, 3, 30)] = 2.0  # out-of-range spikes
    x[rng.integers(0, 300, 20), rng.integers(0, 3, 20)] += 0.05  # in-range outliers
    valid = rng.random((300, 3)) > 0.02
    params = Hampel(window=7, lower=0.01, upper=1.9, floor=0.005)
    y, acc = _hampel_jit(params, jnp.asarray(x), jnp.asarray(valid))
    yp, accp = _hampel_jit(params, jnp.asarray(x), jnp.asarray(valid), jnp.full(3, 0.2))
    ok = valid & (x >= 0.01) & (x <= 1.9)
    for ch in range(3):
        filled = np.flatnonzero(np.cumsum(ok[:, ch]) >= 7)[0]
        np.testing.assert_array_equal(np.asarray(accp)[filled:, ch], np.asarray(acc)[filled:, ch])
        first_accept = filled + np.flatnonzero(np.asarray(acc)[filled:, ch])[0]
        np.testing.assert_array_equal(np.asarray(yp)[first_accept:, ch], np.asarray(y)[first_accept:, ch])
    # and the prefilled one rejects the spikes from the very first sample (the masked one cannot)
    assert not np.asarray(accp)[~ok].any()
    assert np.max(np.abs(np.asarray(yp) - 0.2)) < 0.06


def test_hampel_validation():
    with pytest.raises(ValueError, match="lower"):
        Hampel(lower=1.0, upper=0.0)
    with pytest.raises(ValueError, match="n_sigma"):
        Hampel(n_sigma=0.0)


# ---------------------------------------------------------------------------------------- Kalman

def _parabola(n, p0, v0, acc):
    t = DT * np.arange(n)[:, None]
    return p0 + v0 * t + 0.5 * acc * t ** 2, np.broadcast_to(acc, (n, 2))


def test_kalman_converges_on_noiseless_parabola(x64):
    p, a = _parabola(400, np.array([0.1, -0.05]), np.array([0.02, 0.0]), np.array([0.0, 0.004]))
    est = _run_kalman(KalmanFusion(), p, a)  # starts at 0 m, 0 m/s: wrong on both
    assert isinstance(est, FusionEstimate) and est.position.shape == (400, 2)
    err = np.abs(np.asarray(est.position) - p)
    v = np.array([0.02, 0.0]) + np.array([0.0, 0.004]) * DT * np.arange(400)[:, None]
    verr = np.abs(np.asarray(est.velocity) - v)
    assert verr[0, 0] == pytest.approx(0.02)  # the first sample fixes position, not velocity
    assert err[200:].max() < 1e-6
    assert verr[200:].max() < 1e-6


def test_kalman_predicts_through_missing_measurements(x64):
    p, a = _parabola(400, np.array([0.1, -0.05]), np.array([0.02, -0.01]), np.array([-0.002, 0.004]))
    valid = np.ones((400, 2), bool)
    valid[250:350] = False
    z = np.where(valid, p, 1e3)  # what arrives while invalid must not matter
    est = _run_kalman(KalmanFusion(), z, a, valid)
    err = np.abs(np.asarray(est.position) - p)
    assert err[200:].max() < 1e-6  # exact input: prediction alone stays on the truth
    sd = np.asarray(est.position_std)[:, 0]
    assert np.all(np.diff(sd[250:350]) > 0)  # uncertainty grows while predicting
    assert sd[360] < 0.5 * sd[349]  # and collapses when the sonar is back


def test_kalman_noise_and_delay_vs_sliding_average(x64):
    n, r, sa = 2000, 0.005, 0.015  # sonar std [m], IMU accel noise [m/s^2]
    t = DT * np.arange(n)
    truth = np.stack([0.02 * t, -0.01 * t], -1)  # ramps in sway and heave [m]
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    z = truth + r * np.asarray(jax.random.normal(k1, (n, 2)))
    a = sa * np.asarray(jax.random.normal(k2, (n, 2)))  # true accel is 0
    params = KalmanFusion(accel_noise_density=sa * np.sqrt(DT), measurement_std=r)
    pos = np.asarray(_run_kalman(params, z, a).position)
    err = pos[200:] - truth[200:]
    raw = z[200:] - truth[200:]
    assert err.std(0).max() < 0.5 * raw.std(0).min()
    box = _run_sliding(SlidingAverage(N), z)
    d_kf = float(filter_delay(t, truth[:, 0], pos[:, 0], max_lag=200))
    d_box = float(filter_delay(t, truth[:, 0], box[:, 0], max_lag=200))
    assert d_box == pytest.approx(7.45, abs=0.05)
    assert abs(d_kf) < 0.2 * d_box


def test_kalman_jit_vmap_over_noise_keys():
    params = KalmanFusion()
    p, a = _parabola(300, np.array([0.1, -0.05]), np.array([0.02, 0.0]), np.array([0.0, 0.004]))
    p, a = jnp.asarray(p, jnp.float32), jnp.asarray(a, jnp.float32)

    @jax.jit
    def run(key):
        z = p + 0.005 * jax.random.normal(key, p.shape)
        est = _run_kalman(params, z, a)
        return jnp.sqrt(jnp.mean((est.position[100:] - p[100:]) ** 2, axis=0))

    rms = jax.vmap(run)(jax.random.split(jax.random.PRNGKey(1), 8))
    assert rms.shape == (8, 2) and rms.dtype == jnp.float32
    assert np.all(np.asarray(rms) < 0.005)


def test_kalman_validation():
    with pytest.raises(ValueError, match="measurement_std"):
        KalmanFusion(measurement_std=0.0)


def test_accel_to_pipe(x64):
    a = jnp.array([0.0, 1.0, 0.0])  # body sway acceleration
    np.testing.assert_allclose(accel_to_pipe(jnp.zeros(3), a), [1.0, 0.0], atol=1e-15)
    # rolled 90 deg (phi): body y points along earth z
    np.testing.assert_allclose(accel_to_pipe(jnp.array([np.pi / 2, 0.0, 0.0]), a), [0.0, 1.0], atol=1e-15)


def test_gradients_finite_float32():
    # float32 throughout; gradients through the boxcar, the Hampel output and the Kalman gains
    t = jnp.arange(80, dtype=jnp.float32) * DT
    x = (0.1 * jnp.sin(t) + jnp.where(jnp.arange(80) == 40, 1.0, 0.0))[:, None]
    valid = jnp.ones(x.shape, bool)

    def loss(scale, r):
        box = _sliding_jit(SlidingAverage(10), scale * x, valid, jnp.zeros((), jnp.float32))
        hy, _ = _hampel_jit(Hampel(window=5), scale * x, valid)
        est = _kalman_jit(KalmanFusion(measurement_std=r), jnp.tile(scale * x, (1, 2)), jnp.zeros((80, 2)),
                          jnp.ones((80, 2), bool))
        return jnp.sum(box ** 2) + jnp.sum(hy ** 2) + jnp.sum(est.position ** 2)

    g = jax.jit(jax.grad(loss, argnums=(0, 1)))(jnp.float32(1.0), jnp.float32(0.005))
    assert all(np.isfinite(np.asarray(v)) and v.dtype == jnp.float32 and v != 0 for v in g)


# ---------------------------------------------------------------------------------------- delay

def test_filter_delay_subsample(x64):
    t = DT * np.arange(1000)
    x = np.sin(2 * np.pi * t / 20.0)
    y = np.sin(2 * np.pi * (t - 0.73) / 20.0)
    # lags within half a period (200 samples) so the fit is unambiguous
    assert float(filter_delay(t, x, y, max_lag=50)) == pytest.approx(0.73, abs=0.005)
    assert float(filter_delay(t, y, x, max_lag=50)) == pytest.approx(-0.73, abs=0.005)
    assert float(jax.jit(filter_delay)(t, 3.0 * t, 3.0 * (t - 1.234))) == pytest.approx(1.234, abs=1e-9)


def test_attitude_gain_solves_the_riccati_equation():
    from jaxauv.filters import attitude_gain

    sa, sg, ts = np.radians(0.1), np.radians(0.1), 0.1
    k = attitude_gain(sa, sg, ts)
    q, r = (sg * ts) ** 2, sa**2
    p = k * r / (1 - k)  # prior variance from K = P / (P + R)
    assert p * r / (p + r) + q == pytest.approx(p, rel=1e-9)  # P = posterior + Q
    assert k == pytest.approx(0.095, abs=0.002)
    assert attitude_gain(0.0, sg, ts) == 1.0  # noiseless angles: pass them through


def test_attitude_filter_noise_and_no_lag_on_a_ramp(x64):
    from jaxauv.filters import AttitudeFilter, attitude_filter_step, attitude_gain

    sa, sg, ts, n = np.radians(0.1), np.radians(0.1), 0.1, 4000
    k = attitude_gain(sa, sg, ts)
    params = AttitudeFilter(gain=k, period=ts)
    rate = np.radians(2.0)  # yaw ramps at 2 deg/s (and wraps), pitch swings +-10 deg
    rng = np.random.default_rng(0)
    t = np.arange(n) * ts
    theta, theta_dot = np.radians(10) * np.sin(0.2 * t), np.radians(10) * 0.2 * np.cos(0.2 * t)
    truth = np.stack([0 * t, theta, rate * t], axis=1)
    # body rates (p, q, r) that give these Euler rates at roll 0 (the inverse of the filter's map)
    body = np.stack([-rate * np.sin(theta), theta_dot, rate * np.cos(theta)], axis=1)
    meas = truth + sa * rng.standard_normal(truth.shape)
    gyro = body + sg * rng.standard_normal(body.shape)

    def body_fn(x, inp):
        return attitude_filter_step(params, x, inp)

    # as in the sensor chain, each tick brings the angles and rates read at that tick
    _, est = jax.lax.scan(body_fn, jnp.asarray(truth[0]), (jnp.asarray(meas), jnp.asarray(gyro)))
    err = np.asarray(est)[200:, 1:] - truth[200:, 1:]
    err[:, 1] = (err[:, 1] + np.pi) % (2 * np.pi) - np.pi
    # steady-state posterior std sqrt(K R) (the Euler step's error is O(Ts^2) and negligible here)
    assert np.std(err) == pytest.approx(np.sqrt(k) * sa, rel=0.1)
    assert np.std(err) < 0.35 * sa  # about 3x less noise than the raw angles
    assert abs(np.mean(err)) < 4 * np.std(err) / np.sqrt(err.size / 30)  # no lag: unbiased on a ramp
