"""Small numerical helpers shared by the stages.

Every helper here keeps values *and* gradients finite at the points where the
textbook formula is singular (norms and square roots at zero), and every
non-smooth helper has a smooth twin of width ``eps`` that tends to it as
``eps -> 0``.  Hard versions are used for evaluation, smooth ones only for
tuning.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np


def backend_started() -> bool:
    """Whether XLA's backends exist already (after that, XLA_FLAGS is not read again)."""
    from jax._src import xla_bridge  # no public spelling of this question in jax 0.10
    return bool(xla_bridge.backends_are_initialized())


def request_host_devices(n: int) -> bool:
    """Ask XLA:CPU for ``n`` host devices (one per core) through XLA_FLAGS.

    Only acts before the backend starts (importing :mod:`jaxauv` does not start it; the first
    array does).  A device count the user set in XLA_FLAGS wins.  Returns whether the flag is in
    force for this process; False means the process keeps the devices it has.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return True
    if n <= 1 or backend_started():
        return False
    os.environ["XLA_FLAGS"] = (flags + f" --xla_force_host_platform_device_count={int(n)}").strip()
    return True


def host_devices_arg(argv, default: int = 1) -> int:
    """The largest count given to ``--host-devices N`` or ``--host-devices N,M`` in ``argv`` (read before
    argparse, so that a script can ask for the devices before anything starts the backend)."""
    for i, a in enumerate(argv):
        if a.startswith("--host-devices") and (a.startswith("--host-devices=") or i + 1 < len(argv)):
            text = a.split("=", 1)[1] if "=" in a else argv[i + 1]
            try:
                return max(int(x) for x in text.split(","))
            except ValueError:
                return default  # argparse reports the bad value
    return default


def float_dtype():
    """The default float dtype: float64 when ``jax_enable_x64`` is on, else float32."""
    return jnp.result_type(float)


def as_float(x, dtype=None) -> jax.Array:
    """Array with an explicit (not weak) float dtype, so leaves never force a retrace."""
    return jnp.asarray(x, dtype=float_dtype() if dtype is None else dtype)


@functools.cache
def _cpu_has_avx512() -> bool:
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and " avx512f" in line for line in f)
    except OSError:  # not Linux: keep XLA's default
        return False


def batch_compiler_options(backend: str | None = None) -> dict:
    """XLA options for the compiles of the batched rollout (``jax.jit(..., compiler_options=...)``).

    On a CPU: copy insertion by region analysis (it drops most of the buffer
    copies of the substep loop's carry), and with AVX-512, 512-bit vectors
    (XLA:CPU prefers 256 by default; the batched plant is elementwise over the
    batch).  docs/model.md, section 11 has the figures.  The results are the
    same to the bit with and without them (tested), so they are speed settings
    only.  They are passed per compile, never through the process's
    ``XLA_FLAGS``; an option that ``XLA_FLAGS`` already sets is left out (the
    user's choice stands: a compile option would override it), and so is the
    width when ``XLA_FLAGS`` sets ``xla_cpu_max_isa``.  Nothing off a CPU.
    ``backend`` defaults to ``jax.default_backend()``.
    """
    if (backend or jax.default_backend()) != "cpu":
        return {}
    flags = os.environ.get("XLA_FLAGS", "")
    options = {}
    if "xla_cpu_copy_insertion_use_region_analysis" not in flags:
        options["xla_cpu_copy_insertion_use_region_analysis"] = True
    if "xla_cpu_prefer_vector_width" not in flags and "xla_cpu_max_isa" not in flags and _cpu_has_avx512():
        options["xla_cpu_prefer_vector_width"] = 512
    return options


def batch_options_key(enabled: bool = True) -> tuple:
    """:func:`batch_compiler_options` as a sorted tuple (empty when not ``enabled``), to cache one jit per set."""
    return tuple(sorted(batch_compiler_options().items())) if enabled else ()


def materialise(tree, like):
    """``tree``'s float arrays unchanged (to the bit; subnormals, flushed by any XLA:CPU arithmetic, aside),
    each computed once and stored.

    XLA:CPU fuses a cheap elementwise value into every fusion that reads it, so
    a value shared by many outputs (the attitude's trigonometry, an RK4
    stage's derivative) is recomputed in each: a batched plant step compiled
    to 36,000 operations per vehicle, 8,600 with those two stored.  XLA keeps
    an expensive value (a division)
    with several readers in memory instead.  So each array is divided by a one
    that XLA cannot see is one, built from the bits of ``like`` (an array of
    the batch's shape): ``(bits | 1) != 0``.  After fusion LLVM sees the one and
    drops the division; x / 1 is exact, so no number changes.
    """
    like = jax.lax.stop_gradient(like)
    ints = jnp.int64 if like.dtype == jnp.float64 else jnp.int32
    one = (jax.lax.bitcast_convert_type(like, ints) | 1) != 0
    return jax.tree.map(lambda a: a / one.astype(a.dtype), tree)


def concrete_or_none(x):
    """NumPy value of ``x`` if it is concrete, ``None`` if it is a tracer."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def check_field(name: str, value, *, unit: str, positive=False, nonnegative=False,
                nonpositive=False) -> None:
    """Validate a concrete parameter value; tracers pass unchecked.

    Raises ``ValueError`` naming the field and its unit.
    """
    v = concrete_or_none(value)
    if v is None:
        return
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} [{unit}] must be finite, got {v}")
    if positive and not np.all(v > 0):
        raise ValueError(f"{name} [{unit}] must be > 0, got {v}")
    if nonnegative and not np.all(v >= 0):
        raise ValueError(f"{name} [{unit}] must be >= 0, got {v}")
    if nonpositive and not np.all(v <= 0):
        raise ValueError(f"{name} [{unit}] must be <= 0 (SNAME sign), got {v}")


def safe_sqrt(x):
    """sqrt with value 0 and gradient 0 at x <= 0 (plain sqrt has an infinite gradient there)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_norm(x, axis=-1):
    """Euclidean norm with a finite (zero) gradient at the origin."""
    return safe_sqrt(jnp.sum(x * x, axis=axis))


def softplus_eps(x, eps):
    """eps * log(1 + exp(x / eps)): a smooth max(x, 0) within eps*log(2)."""
    return eps * jax.nn.softplus(x / eps)


def clip_smooth(x, lo, hi, eps):
    """Smooth ``clip(x, lo, hi)``: error at most eps*log(2), exact as eps -> 0."""
    return lo + softplus_eps(x - lo, eps) - softplus_eps(x - hi, eps)


def min_smooth(a, b, eps):
    """Smooth ``minimum(a, b)``."""
    return a - softplus_eps(a - b, eps)


def max_smooth(x, eps, axis=-1):
    """Smooth maximum over an axis (log-sum-exp), an upper bound within eps*log(n)."""
    return eps * jax.nn.logsumexp(x / eps, axis=axis)


# pi/2 split in two parts (Cody-Waite) so that x - k*pi/2 stays exact for the
# angles a vehicle meets (|x| up to ~1e5 rad in float64, ~1e3 in float32)
_PIO2_HI = 1.5707963267341256      # 33 significant bits of pi/2
_PIO2_LO = 6.077100506506192e-11   # pi/2 - _PIO2_HI
# the float32 three-part split of pi/2: the first parts have few enough bits that k * part is exact
_PIO2_F32 = (1.5703125, 4.8375129699707031e-4, 7.5497899548918821e-8)


def _reduce(x, k, scale=1.0):
    """x - k * scale * pi/2 with the Cody-Waite split (scale a power of two, so still exact)."""
    if x.dtype == jnp.float32:
        hi, mid, lo = (scale * p for p in _PIO2_F32)
        return ((x - k * hi) - k * mid) - k * lo
    return (x - k * (scale * _PIO2_HI)) - k * (scale * _PIO2_LO)


def wrap_angle(a):
    """Angle wrapped to [-pi, pi]: a - 2 pi round(a / 2 pi), gradient 1.

    One rounding and three multiply-adds: it vectorises on XLA:CPU, where
    ``atan2(sin a, cos a)`` is three scalar library calls per element (it was
    a tenth of the sensor chain's time), and a microcontroller has
    ``roundf`` too.  It agrees with the atan2 form to rounding, except that
    an angle at -pi may stay there instead of becoming +pi.
    """
    a = jnp.asarray(a)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    r = _reduce(a, jnp.round(a * (0.5 / jnp.pi)), 4.0)
    pi = jnp.asarray(jnp.pi, a.dtype)
    # a / 2 pi may round onto the .5 boundary: one correction keeps the result inside [-pi, pi]
    return jnp.where(r > pi, r - 2 * pi, jnp.where(r < -pi, r + 2 * pi, r))


_SIN_C = [(-1.0) ** n / __import__("math").factorial(2 * n + 1) for n in range(8)]  # up to r^15
_COS_C = [(-1.0) ** n / __import__("math").factorial(2 * n) for n in range(9)]      # up to r^16


def _horner(coeffs, r2):
    acc = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        acc = acc * r2 + c
    return acc


def sincos(x):
    """(sin x, cos x) from one range reduction and two polynomials (x a float array).

    XLA:CPU lowers ``jnp.sin``/``jnp.cos`` to scalar library calls, which cost
    several times the rest of a plant step; this uses only multiplies, adds and
    a rounding, so it vectorises.  x is reduced to r in [-pi/4, pi/4] with
    x = r + k pi/2; the Taylor series to r^15 / r^16 there are accurate to
    5e-17, so the result matches libm to float64 rounding (tested) and
    gradients are those of the true functions to the same order.
    """
    k = jnp.round(x * (2.0 / jnp.pi))
    r = _reduce(x, k)
    r2 = r * r
    s = r * _horner(_SIN_C, r2)
    c = _horner(_COS_C, r2)
    q = jnp.mod(k, 4.0)  # quadrant: sin(r + q pi/2), cos(r + q pi/2)
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin, cos


def decimal_period(period, dtype=np.float32) -> str:
    """The shortest decimal text within a few ulps of ``period`` in ``dtype``: ``'0.1'`` for a float32
    0.099999994 (0.01 * 10 in float32).  Sample times ``k * Ts`` are computed from it, exactly, at the edges."""
    p = float(period)
    tol = 8.0 * float(np.finfo(dtype).eps) * abs(p)
    for digits in range(1, 18):
        text = f"{p:.{digits}g}"
        if abs(float(text) - p) <= tol:
            return text
    return repr(p)


def tick_times(ticks: int, period, dtype=np.float32) -> np.ndarray:
    """(ticks,) float64 sample times k * Ts, Ts the :func:`decimal_period` (no float32 accumulation)."""
    return np.arange(ticks) * float(decimal_period(period, dtype))
