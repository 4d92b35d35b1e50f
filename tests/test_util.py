"""The vectorisable elementary functions against NumPy's libm: sincos and wrap_angle."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxauv._util import sincos, wrap_angle

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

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


def test_materialise_keeps_every_bit_and_stops_recomputation():
    """materialise changes no number (nor a gradient) and has XLA compute a shared value once, not per reader."""
    from jaxauv._util import materialise

    x = jnp.asarray([1.5, -2.25e-3, 0.0, -0.0, np.inf, -np.inf, np.nan, 3.4e38, 1.2e-38], jnp.float32)
    y = materialise(x, x)
    assert y.dtype == x.dtype and np.asarray(y).tobytes() == np.asarray(x).tobytes()

    def outputs(x, store):
        s = x
        for c in np.linspace(0.1, 0.9, 24):  # 48 cheap ops shared by 8 outputs
            s = s * c + x
        if store:
            s = materialise(s, x)
        return tuple(s * (i + 2.0) + x for i in range(8))

    xs = jnp.linspace(-1.0, 1.0, 256)
    compiled = {store: jax.jit(jax.vmap(lambda v: outputs(v, store))).lower(xs).compile() for store in (False, True)}
    mults = {store: c.as_text().count(" multiply(") for store, c in compiled.items()}
    assert mults[False] >= 8 * 24 and mults[True] <= 24 + 8 + 4  # recomputed in all 8 outputs' loops, or once
    for a, b in zip(compiled[False](xs), compiled[True](xs)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    grad = [jax.grad(lambda v: sum(jnp.sum(o) for o in outputs(v, store)))(xs) for store in (False, True)]
    np.testing.assert_allclose(np.asarray(grad[0]), np.asarray(grad[1]), rtol=1e-6)


_IMPORT_ALL = r"""
import importlib, os, pkgutil, sys
import jaxauv
for m in pkgutil.walk_packages(jaxauv.__path__, "jaxauv."):
    importlib.import_module(m.name)
from jaxauv._util import backend_started, request_host_devices
started = backend_started()
asked = request_host_devices(2)
import jax
print(started, asked, jax.device_count())
"""


def test_importing_jaxauv_starts_no_backend_so_host_devices_can_still_be_asked_for():
    # The robustness study asks for one XLA device per core after importing the package; a module-level
    # jnp array anywhere in jaxauv started the backend at import and left it one device.
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [_ROOT, env.get("PYTHONPATH", "")]))
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", _IMPORT_ALL], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False", "True", "2"]


def test_request_host_devices_after_the_backend_started_changes_nothing(monkeypatch):
    from jaxauv._util import backend_started, host_devices_arg, request_host_devices

    jnp.zeros(1).block_until_ready()
    assert backend_started()
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert request_host_devices(2) is False and "XLA_FLAGS" not in os.environ
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
    assert request_host_devices(2) is True  # the user's own count wins
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=3"
    assert host_devices_arg(["--json", "--host-devices", "1,2"]) == 2
    assert host_devices_arg(["--host-devices=4"], default=1) == 4
    assert host_devices_arg(["--json"], default=2) == 2
    assert host_devices_arg(["--host-devices"], default=1) == 1  # argparse reports the missing value
