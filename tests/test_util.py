"""The vectorisable elementary functions against NumPy's libm: sincos and wrap_angle."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxauv._util import sincos, wrap_angle

# dense over a few turns, every multiple of pi/2 and the floats either side of +-pi
_X = np.concatenate([np.linspace(-40.0, 40.0, 40001), 0.5 * np.pi * np.arange(-24, 25),
                     np.nextafter(np.pi, 0.0) * np.arange(-5, 6), np.nextafter(np.pi, 4.0) * np.arange(-5, 6)])


def _angle_diff(a, b):
    return np.abs(np.angle(np.exp(1j * (np.asarray(a, np.float64) - np.asarray(b, np.float64)))))


@pytest.mark.parametrize("dtype, tol", [(np.float64, 4e-16), (np.float32, 2.5e-7)])
def test_sincos_matches_libm(dtype, tol):
    with jax.enable_x64(dtype == np.float64):
        x = _X.astype(dtype)
        s, c = sincos(jnp.asarray(x))
        assert s.dtype == dtype
        ref = x.astype(np.float64)  # the float input, exactly
        np.testing.assert_allclose(np.asarray(s, np.float64), np.sin(ref), rtol=0, atol=tol)
        np.testing.assert_allclose(np.asarray(c, np.float64), np.cos(ref), rtol=0, atol=tol)


@pytest.mark.parametrize("dtype, tol", [(np.float64, 1e-15), (np.float32, 5e-7)])
def test_wrap_angle_matches_atan2_and_stays_in_range(dtype, tol):
    with jax.enable_x64(dtype == np.float64):
        x = _X.astype(dtype)
        w = np.asarray(wrap_angle(jnp.asarray(x)))
        assert w.dtype == dtype
        ref = x.astype(np.float64)
        assert _angle_diff(w, np.arctan2(np.sin(ref), np.cos(ref))).max() < tol  # same angle
        assert np.all(np.abs(w) <= dtype(np.pi))  # and inside [-pi, pi]
        inside = np.abs(ref) < 3.0
        np.testing.assert_array_equal(w[inside], x[inside])  # no change where nothing wraps
        grad = jax.vmap(jax.grad(wrap_angle))(jnp.asarray(x[::997]))
        np.testing.assert_array_equal(np.asarray(grad), 1.0)


def test_wrap_angle_integer_input():
    np.testing.assert_allclose(np.asarray(wrap_angle(jnp.arange(-7, 8))), np.arctan2(np.sin(np.arange(-7, 8)),
                                                                                      np.cos(np.arange(-7, 8))),
                               atol=5e-7)
