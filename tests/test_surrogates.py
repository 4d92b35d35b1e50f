"""The tuning surrogates converge to the exact step_info metrics as their width goes to 0,
and keep finite, non-zero gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from jaxauv.metrics import step_info
from jaxauv.surrogates import control_effort, segment_fraction_below, soft_max, soft_min, soft_step_info


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield


def _second_order(zeta, wn=1.0, t_end=20.0, n=201, y0=0.0, y1=1.0):
    t = np.linspace(0.0, t_end, n)
    _, y = scipy.signal.step(([wn**2], [1.0, 2 * zeta * wn, wn**2]), T=t)
    return t, y0 + (y1 - y0) * y


def _undershoot_start():
    # non-minimum-phase: dips below the start, crosses 10 % twice on the way up
    t = np.linspace(0.0, 25.0, 251)
    _, y = scipy.signal.step(([-1.5, 1.0], [1.0, 1.2, 1.0]), T=t)
    return t, y


CASES = {
    "underdamped": (*_second_order(0.3), 0.0, 1.0),
    "negative step": (*_second_order(0.5, y0=3.0, y1=1.0), 3.0, 1.0),
    "overdamped": (*_second_order(1.5, t_end=30.0), 0.0, 1.0),
    "undershoot": (*_undershoot_start(), 0.0, 1.0),
}


@pytest.mark.parametrize("name", list(CASES))
def test_surrogates_converge_to_step_info(name):
    t, y, y0, y1 = CASES[name]
    hard = step_info(t, y, y0, y1)
    assert np.isfinite(hard.settling_time) and np.isfinite(hard.rise_time)
    errors = []
    for width in (3e-3, 1e-3, 1e-4, 1e-5, 1e-6):
        s = soft_step_info(t, y, y0, y1, width=width)
        errors.append([abs(float(s.rise_time - hard.rise_time)), abs(float(s.settling_time - hard.settling_time)),
                       abs(float(s.overshoot - hard.overshoot))])
    errors = np.asarray(errors)
    # exact in the limit: far below one sample step (0.1 s) and 1e-3 percentage points
    assert errors[-1, 0] < 1e-6 and errors[-1, 1] < 1e-6 and errors[-1, 2] < 1e-3, errors[-1]
    # and the error shrinks with the width (not merely small at one setting)
    assert np.all(errors[-1] <= errors[0] + 1e-12)
    assert float(soft_step_info(t, y, y0, y1).steady_state_error) == pytest.approx(float(hard.steady_state_error),
                                                                                  abs=1e-15)


def test_never_settled_is_a_finite_end_of_record_penalty():
    t, y = _second_order(0.05, t_end=10.0)  # barely damped: still ringing at the end
    assert np.isnan(step_info(t, y, 0.0, 1.0).settling_time)
    s = soft_step_info(t, y, 0.0, 1.0, width=1e-4)
    assert float(s.settling_time) == pytest.approx(t[-1] - t[0], abs=0.05)


def test_segment_fraction_is_the_linear_crossing_and_its_limit():
    # a segment from 0 to 1 spends (L - 0) / 1 of its length below L
    for level in (0.1, 0.5, 0.9):
        assert float(segment_fraction_below(0.0, 1.0, level, 1e-6)) == pytest.approx(level, abs=1e-6)
    # a flat segment: the midpoint branch, no division by zero, finite gradient
    f, g = jax.value_and_grad(lambda a: segment_fraction_below(a, 0.4, 0.5, 1e-2))(0.4)
    assert float(f) == pytest.approx(1 / (1 + np.exp(-10.0)), rel=1e-6) and np.isfinite(g)


def test_gradients_finite_and_nonzero_at_small_width():
    t, y, y0, y1 = CASES["underdamped"]
    for field in ("rise_time", "settling_time", "overshoot"):
        g = jax.grad(lambda yy: getattr(soft_step_info(t, yy, y0, y1, width=1e-5), field))(jnp.asarray(y))
        assert np.all(np.isfinite(g)), field
        assert np.max(np.abs(g)) > 1e-3, field  # the crossing segment keeps a gradient as width -> 0


def test_soft_extrema_bounds_and_effort():
    x = jnp.asarray([0.1, -0.3, 0.25, 0.2])
    for w in (1e-1, 1e-2, 1e-3):
        assert 0.25 <= float(soft_max(x, w)) <= 0.25 + w * np.log(4) + 1e-15
        assert -0.3 - w * np.log(4) - 1e-15 <= float(soft_min(x, w)) <= -0.3
    assert float(control_effort(jnp.asarray([[0.5, -0.5], [1.0, 0.0]]))) == pytest.approx(0.375)
