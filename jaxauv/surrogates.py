"""Differentiable surrogates of the step metrics, for the tuning loss only.

Each surrogate has a ``width`` (in units of the step: 0.005 is half a percent
of it) and converges to the exact :func:`jaxauv.metrics.step_info` value as
``width -> 0`` wherever that value is defined.  Reported figures never come
from here (DESIGN.md section 7): :mod:`jaxauv.tune` verifies on the hard logic
with :func:`step_info`.

How the times stay exact in the limit and keep a useful gradient: the hard
metrics read crossing times off the linear interpolant between samples.  Here
every indicator "is the interpolant below level L" is replaced by a logistic
of width ``width`` and *integrated analytically over each segment*::

    F_L(a, b) = int_0^1 sigmoid((L - a - s (b - a)) / w) ds
              = w (softplus((L - a)/w) - softplus((L - b)/w)) / (b - a)

which tends to the fraction of the segment below L, i.e. exactly the linear
crossing fraction the hard metric uses, and whose derivative with respect to
the samples stays finite and non-zero as ``w -> 0``.  The "first" / "last"
selections (first sample past 90 %, last sample outside the band) become soft
products of per-sample indicators.  Where the hard metric is NaN (never rose,
never settled) the surrogate gives the end of the record, a finite penalty.
"""

from __future__ import annotations

import typing

import jax
import jax.numpy as jnp

__all__ = ["SoftStepInfo", "soft_step_info", "soft_max", "soft_min", "segment_fraction_below",
           "control_effort"]


class SoftStepInfo(typing.NamedTuple):
    """Smooth counterparts of :class:`jaxauv.metrics.StepInfo` fields (same units)."""

    rise_time: jax.Array
    settling_time: jax.Array
    overshoot: jax.Array
    steady_state_error: jax.Array


def soft_max(x, width, axis=-1):
    """``width * logsumexp(x / width)``: above ``max x`` by at most ``width * log(n)``."""
    return width * jax.nn.logsumexp(x / width, axis=axis)


def soft_min(x, width, axis=-1):
    """``-soft_max(-x)``: below ``min x`` by at most ``width * log(n)``."""
    return -soft_max(-x, width, axis=axis)


def _softplus_w(x, width):
    return width * jax.nn.softplus(x / width)


def segment_fraction_below(a, b, level, width):
    """Fraction of the linear segment from ``a`` to ``b`` below ``level``, smoothed by ``width``.

    The exact integral of a logistic of the interpolant (module docstring).  For
    ``|b - a|`` much smaller than ``width`` the midpoint value is used (error
    O((b - a)^2 / width^2)), which keeps the division and its gradient finite.
    """
    d = b - a
    tiny = jnp.abs(d) < 1e-3 * width
    d_safe = jnp.where(tiny, 1.0, d)
    exact = width * (jax.nn.softplus((level - a) / width) - jax.nn.softplus((level - b) / width)) / d_safe
    mid = jax.nn.sigmoid((level - 0.5 * (a + b)) / width)
    return jnp.clip(jnp.where(tiny, mid, exact), 0.0, 1.0)


def _later_any(p):
    """``1 - prod_{j > i} (1 - p_j)``: soft "some later sample has the property"."""
    keep = jnp.concatenate([1.0 - p[1:], jnp.ones((1,), p.dtype)])
    none_later = jax.lax.cumprod(keep, reverse=True)
    return 1.0 - none_later


def _soft_step_info_1d(t, y, y_initial, y_final, width, settling_threshold, rise_limits):
    lo, hi = rise_limits
    dy = y_final - y_initial
    dy_safe = jnp.where(dy == 0, 1.0, dy)
    z = (y - y_initial) / dy_safe
    dt = jnp.diff(t)
    za, zb = z[:-1], z[1:]

    # Rise: t_hi = first time z reaches hi; before it every sample is below hi.
    reached = jax.nn.sigmoid((z - hi) / width)
    not_yet = jnp.cumprod(1.0 - reached)  # through sample i
    t_hi = jnp.sum(dt * not_yet[:-1] * segment_fraction_below(za, zb, hi, width))
    # t_lo = last time before t_hi that z rises through lo.
    below_lo = jax.nn.sigmoid((lo - z) / width) * not_yet
    later = _later_any(below_lo)[:-1]
    t_lo = jnp.sum(dt * (later + (1 - later) * below_lo[:-1] * segment_fraction_below(za, zb, lo, width)))
    rise_time = t_hi - t_lo

    # Settling: last time the interpolant is outside |z - 1| <= ST.
    up, down = 1 + settling_threshold, 1 - settling_threshold
    outside = jax.nn.sigmoid((z - up) / width) + jax.nn.sigmoid((down - z) / width)
    seg_out = (1 - segment_fraction_below(za, zb, up, width)) + segment_fraction_below(za, zb, down, width)
    later = _later_any(outside)[:-1]
    settling_time = jnp.sum(dt * (later + (1 - later) * seg_out))

    overshoot = 100 * _softplus_w(soft_max(z, width) - 1, width)
    return SoftStepInfo(rise_time=rise_time, settling_time=settling_time, overshoot=overshoot,
                        steady_state_error=y_final - y[-1])


# jitted for eager callers (one compile per shape); inside a caller's jit it inlines
@jax.jit
def soft_step_info(t, y, y_initial, y_final, *, width=0.005, settling_threshold=0.02,
                   rise_limits=(0.1, 0.9)) -> SoftStepInfo:
    """Smooth rise time, settling time, overshoot and steady-state error of one response ``y(t)``.

    Same conventions as :func:`jaxauv.metrics.step_info` (times from ``t[0]``,
    everything relative to the step ``y_final - y_initial``); ``width`` is the
    smoothing in units of the step.  Write for one response and ``vmap`` for
    many.  A zero step gives meaningless (but finite) values: callers mask it.
    """
    t = jnp.asarray(t)
    y = jnp.asarray(y)
    dtype = y.dtype
    return _soft_step_info_1d(t.astype(dtype), y, jnp.asarray(y_initial, dtype), jnp.asarray(y_final, dtype),
                              jnp.asarray(width, dtype), settling_threshold, rise_limits)


def control_effort(command):
    """Mean squared PID output over the record (fraction of full flow squared) [-]."""
    return jnp.mean(jnp.square(command))
