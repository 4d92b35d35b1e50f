"""Tests for jaxauv.metrics.step_info against MATLAB's documented stepinfo
example and against closed-form first- and second-order responses."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from scipy.optimize import brentq

from jaxauv.metrics import StepInfo, step_info


@pytest.fixture(autouse=True)
def _float64():
    # Scoped rather than global so other test modules keep their own dtype.
    with jax.enable_x64(True):
        yield


def _f(x):
    return float(np.asarray(x))


# --- MATLAB documented example --------------------------------------------
# sys = tf([1 5 5],[1 1.65 5 6.5 2]); S = stepinfo(sys)   (DC gain 5/2)
MATLAB_SYS = ([1.0, 5.0, 5.0], [1.0, 1.65, 5.0, 6.5, 2.0])
MATLAB_S = dict(
    rise_time=3.8456,
    settling_time=27.9762,
    settling_min=2.0689,
    settling_max=2.6873,
    overshoot=7.4915,
    undershoot=0.0,
    peak=2.6873,
    peak_time=8.0530,
)


def _matlab_response(t):
    _, y = scipy.signal.step(scipy.signal.lti(*MATLAB_SYS), T=t)
    return y


def test_matlab_example_dense():
    # 20001 samples (dt = 2.5 ms): same length as T below, so the compiled
    # step_info is reused; interpolation error is O(dt^2), far below 1e-3.
    t = np.linspace(0.0, 50.0, 20001)
    s = step_info(t, _matlab_response(t), 0.0, 2.5)
    assert isinstance(s, StepInfo)
    # MATLAB prints 4 decimals and evaluates its own, coarser time grid
    # (about 0.09 s here), so 1e-3 relative covers rounding plus MATLAB's
    # grid error for the interpolated times and the levels.
    for name in ("rise_time", "settling_time", "settling_min", "settling_max", "peak"):
        assert _f(getattr(s, name)) == pytest.approx(MATLAB_S[name], rel=1e-3), name
    assert _f(s.undershoot) == 0.0
    # MATLAB's Peak/PeakTime/Overshoot are the largest *sample* of its grid
    # (y(8.053) = 2.68729 gives exactly 7.4915 %), while the dense grid finds
    # the continuous peak at ~8.084 s: the time may differ by up to one
    # MATLAB sample and the overshoot can only be a little larger.
    assert abs(_f(s.peak_time) - MATLAB_S["peak_time"]) < 0.09
    assert 0.0 <= _f(s.overshoot) - MATLAB_S["overshoot"] < 0.05
    assert _f(s.overshoot) == pytest.approx(100 * (_f(s.peak) - 2.5) / 2.5, rel=1e-12)


def test_matlab_example_on_matlab_grid():
    # Uniform grid with the peak sample at 8.0530 s and 92 samples before it
    # (dt ~ 0.0875 s), i.e. MATLAB's own grid reconstructed from its output.
    # On it every documented value is reproduced to MATLAB's printed 4
    # decimals, which confirms the definitions and the linear interpolation.
    # The grid is run on to 20001 samples (1750 s) only to reuse the compiled
    # step_info of the other tests; the long settled tail changes nothing.
    t = np.arange(20001) * (8.0530 / 92)
    s = step_info(t, _matlab_response(t), 0.0, 2.5)
    for name, ref in MATLAB_S.items():
        assert _f(getattr(s, name)) == pytest.approx(ref, abs=1e-4), name


# --- closed-form responses -----------------------------------------------
T = np.linspace(0.0, 20.0, 20001)  # dt = 1e-3 s, shared to reuse compilations


def _second_order(t, zeta, wn):
    wd = wn * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * t) * (
        np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t))


def test_first_order():
    tau = 2.0
    y = 1 - np.exp(-T / tau)
    s = step_info(T, y, 0.0, 1.0)
    # Linear interpolation of a smooth curve errs by ~dt^2/(8 tau) ~ 1e-7 s.
    assert _f(s.rise_time) == pytest.approx(tau * math.log(9), rel=1e-6)
    assert _f(s.settling_time) == pytest.approx(tau * math.log(50), rel=1e-6)
    assert _f(s.overshoot) == 0.0
    assert _f(s.undershoot) == 0.0
    assert _f(s.peak) == pytest.approx(y[-1])
    assert _f(s.settling_min) == pytest.approx(0.9, abs=1e-3)  # first sample >= 90 %
    assert _f(s.settling_max) == pytest.approx(y[-1])


def test_second_order_underdamped():
    zeta, wn = 0.3, 2.0
    y = _second_order(T, zeta, wn)
    s = step_info(T, y, 0.0, 1.0)
    os_ref = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    tp_ref = math.pi / (wn * math.sqrt(1 - zeta**2))
    assert _f(s.overshoot) == pytest.approx(os_ref, rel=1e-5)
    assert _f(s.peak) == pytest.approx(1 + os_ref / 100, rel=1e-6)
    assert _f(s.peak_time) == pytest.approx(tp_ref, abs=1e-3)  # one sample
    assert _f(s.settling_max) == _f(s.peak)
    assert _f(s.undershoot) == 0.0
    # Rise crossings against a root finder on the exact curve.
    f = lambda x, lvl: _second_order(np.asarray(x), zeta, wn) - lvl  # noqa: E731
    tr_ref = brentq(f, 0, tp_ref, args=(0.9,)) - brentq(f, 0, tp_ref, args=(0.1,))
    assert _f(s.rise_time) == pytest.approx(tr_ref, rel=1e-6)
    # Settled: envelope exp(-zeta wn t)/sqrt(1-zeta^2) bounds the settling time.
    env = -math.log(0.02 * math.sqrt(1 - zeta**2)) / (zeta * wn)
    assert 0 < _f(s.settling_time) <= env


def test_undershoot_nonminimum_phase():
    # G = (1 - s)/(s + 1)^2: y = 1 - (1 + 2t) e^-t dips to 1 - 2 e^-0.5 at t = 0.5.
    y = 1 - (1 + 2 * T) * np.exp(-T)
    s = step_info(T, y, 0.0, 1.0)
    assert _f(s.undershoot) == pytest.approx(100 * (2 * math.exp(-0.5) - 1), rel=1e-6)
    assert _f(s.overshoot) == 0.0
    assert np.isfinite(_f(s.rise_time)) and np.isfinite(_f(s.settling_time))


def test_negative_step_mirrors_positive():
    z = _second_order(T, 0.3, 2.0)
    y_i, y_f = 1.0, 0.2
    pos = step_info(T, z, 0.0, 1.0)
    neg = step_info(T, y_i + (y_f - y_i) * z, y_i, y_f)
    for name in ("rise_time", "settling_time", "overshoot", "undershoot", "peak_time"):
        assert _f(getattr(neg, name)) == pytest.approx(_f(getattr(pos, name)), rel=1e-9), name
    assert _f(neg.overshoot) > 30
    assert _f(neg.peak) == pytest.approx(y_i + (y_f - y_i) * _f(pos.peak), rel=1e-12)
    assert _f(neg.peak) < y_f  # went past the target, downwards
    assert _f(neg.settling_min) == pytest.approx(y_i + (y_f - y_i) * _f(pos.settling_max))
    assert _f(neg.settling_max) == pytest.approx(y_i + (y_f - y_i) * _f(pos.settling_min))


# --- undefined quantities are NaN ------------------------------------------
def test_ramp_still_moving_is_not_settled():
    y = 0.95 * T / T[-1]  # ends 5 % short of the target
    s = step_info(T, y, 0.0, 1.0)
    assert np.isnan(_f(s.settling_time))
    assert _f(s.rise_time) == pytest.approx(0.8 / 0.95 * T[-1], rel=1e-9)


def test_sustained_oscillation_is_not_settled():
    t = np.linspace(0.0, 11 * math.pi, 20001)  # ends on a crest, y = 2
    s = step_info(t, 1 - np.cos(t), 0.0, 1.0)
    assert np.isnan(_f(s.settling_time))
    assert _f(s.overshoot) == pytest.approx(100.0)


def test_never_risen():
    y = 0.5 * (1 - np.exp(-T))
    s = step_info(T, y, 0.0, 1.0)
    for name in ("rise_time", "settling_time", "settling_min", "settling_max"):
        assert np.isnan(_f(getattr(s, name))), name
    assert _f(s.overshoot) == 0.0
    assert _f(s.peak) == pytest.approx(y[-1])


def test_zero_step_is_nan():
    y = 1.0 + 0.1 * np.sin(T)
    s = step_info(T, y, 1.0, 1.0)
    for name in StepInfo._fields:
        if name != "steady_state_error":
            assert np.isnan(_f(getattr(s, name))), name
    assert _f(s.steady_state_error) == pytest.approx(-0.1 * math.sin(T[-1]))


def test_already_settled_at_start():
    s = step_info(T, np.full_like(T, 1.0), 0.0, 1.0)
    assert _f(s.settling_time) == 0.0
    assert _f(s.rise_time) == 0.0


# --- transformations, dtypes, steady-state error ---------------------------
def test_jit_vmap_matches_single_calls():
    ys = np.stack([_second_order(T, 0.2, 2.0), _second_order(T, 0.5, 1.0),
                   1 - np.exp(-T), 0.5 * _second_order(T, 0.7, 3.0)])
    y_finals = np.array([1.0, 0.98, 1.01, 0.0])  # the last is a zero step
    batched = jax.jit(jax.vmap(step_info, in_axes=(None, 0, None, 0)))(T, ys, 0.0, y_finals)
    assert batched.rise_time.shape == (4,)
    batched = jax.tree.map(np.asarray, batched)
    for b in range(len(ys)):
        single = jax.tree.map(np.asarray, step_info(T, ys[b], 0.0, float(y_finals[b])))
        for name in StepInfo._fields:
            np.testing.assert_allclose(getattr(batched, name)[b], getattr(single, name),
                                       rtol=1e-12, equal_nan=True, err_msg=name)
    assert np.isnan(_f(batched.rise_time[3])) and np.isfinite(_f(batched.rise_time[0]))


def test_steady_state_error():
    y = 1 - np.exp(-T / 5.0)
    s = step_info(T, y, 0.0, 1.0)
    assert _f(s.steady_state_error) == pytest.approx(1.0 - y[-1], rel=1e-12)
    assert _f(s.steady_state_error) > 0


def test_float32_and_direct_batch():
    # y of shape (B, N) without vmap: leading axes are batch axes, and
    # y_initial / y_final broadcast against them.
    tau = np.array([[2.0], [0.5]])
    y = (1 - np.exp(-T / tau)).astype(np.float32)
    s = step_info(T.astype(np.float32), y, 0.0, np.array([1.0, 1.0]))
    assert all(getattr(s, n).dtype == jnp.float32 for n in StepInfo._fields)
    assert s.rise_time.shape == (2,)
    np.testing.assert_allclose(s.rise_time, tau[:, 0] * math.log(9), rtol=1e-4)
    np.testing.assert_allclose(s.settling_time, tau[:, 0] * math.log(50), rtol=1e-4)


def test_gradients_finite_and_masked():
    y = _second_order(T, 0.3, 2.0)
    overshoot = lambda yi, yf: step_info(T, y, yi, yf).overshoot  # noqa: E731
    # Second pair is a zero step: its NaN must not leak into the gradient.
    # Outer jit: one compilation instead of eager linearize + transpose.
    g = jax.jit(jax.vmap(jax.grad(overshoot, argnums=1)))(
        jnp.array([0.0, 1.0]), jnp.array([1.0, 1.0]))
    # d/dyf of 100 (max y - yf)/yf = -100 max y / yf^2.
    assert _f(g[0]) == pytest.approx(-100 * y.max(), rel=1e-9)
    assert np.isfinite(_f(g[1]))


def test_error_split_recovers_planted_offsets():
    """error_split: controller offset + estimator error = true error, each recovered exactly."""
    from types import SimpleNamespace

    from jaxauv.evaluate import error_split
    n = 200
    t = 0.1 * np.arange(n)
    sp = np.array([0.05, 0.1, -0.1, np.radians(5.0), np.radians(-5.0)])
    rng = np.random.default_rng(0)
    est_bias = np.array([0.0, 0.001, -0.0005, np.radians(0.03), np.radians(-0.02)])
    ctrl_off = np.array([0.002, -0.0015, 0.0008, np.radians(0.05), np.radians(0.01)])
    noise = rng.normal(size=(n, 5)) * np.array([0.0, 0.001, 0.001, np.radians(0.03), np.radians(0.03)])
    noise -= noise[100:].mean(0)  # zero mean over the window, so the means are exact
    meas = sp + ctrl_off + 0 * t[:, None]
    truth = meas - est_bias - noise
    eta, nu = np.zeros((n, 6)), np.zeros((n, 6))
    nu[:, 0], eta[:, 1], eta[:, 2], eta[:, 4], eta[:, 5] = truth.T
    traj = SimpleNamespace(t=t, eta=eta, nu=nu, setpoint=np.tile(sp, (n, 1)), measurement=meas)
    split = error_split(traj, window_s=10.0)  # the last 100 samples
    deg = np.degrees(1.0)
    for k, (axis, unit, scale) in enumerate([("surge", "mps", 1.0), ("sway", "m", 1.0), ("heave", "m", 1.0),
                                             ("pitch", "deg", deg), ("yaw", "deg", deg)]):
        e = split[axis]
        np.testing.assert_allclose(e[f"controller_offset_{unit}"], scale * ctrl_off[k], atol=1e-12)
        np.testing.assert_allclose(e[f"estimator_bias_{unit}"], scale * est_bias[k], atol=1e-12)
        np.testing.assert_allclose(e[f"estimator_std_{unit}"], scale * noise[100:, k].std(), atol=1e-12)
