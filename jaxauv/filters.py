"""Signal filters for the sonar chain and its fusion with the IMU (paper Sections IV, VI.E).

* :class:`SlidingAverage` - the paper's smoothing of the triangulated sway and
  heave: a 15 s sliding average at 0.1 s (150 samples).  On a ramp it lags by
  (N - 1)/2 samples (7.45 s): the "sluggish" sonar the paper reports.
* :class:`Hampel` - a causal Hampel filter against the out-of-range spikes the
  paper saw at start-up: a sample far from the running median (in MAD units)
  or outside a physical range is replaced by the last good value.
* :class:`KalmanFusion` - per-axis (sway, heave) position/velocity Kalman
  filter driven by the IMU's linear acceleration and corrected by sonar
  positions when they are valid; a cheap alternative to the long average.
* :func:`filter_delay` - delay of a filter output behind its input, for reports.

Every stage is ``x_init(params, ...) -> state`` and
``x_step(params, state, inputs...) -> (state, output)``; signals are (n,)
channel vectors per sample, time is the scan axis.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._util import as_float, check_field, concrete_or_none, sincos, wrap_angle
from .dynamics import _body_to_earth, _trig

MAD_TO_SIGMA = 1.4826
"""sigma / MAD for Gaussian data (1 / Phi^-1(3/4))."""


def _signal(x, n_channels=None):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = as_float(x)
    return x if n_channels is None else jnp.broadcast_to(x, (n_channels,))


def _validity(valid, shape):
    return jnp.ones(shape, bool) if valid is None else jnp.broadcast_to(jnp.asarray(valid, bool), shape)


# ---------------------------------------------------------------------------------------- sliding average

class SlidingAverage(eqx.Module):
    """Sliding (boxcar) average over the last ``window`` sample times."""

    window: int = eqx.field(static=True, default=150)
    """Window length [samples]; the paper's 15 s at 0.1 s is 150."""

    def __check_init__(self):
        if not isinstance(self.window, int) or self.window < 1:
            raise ValueError(f"sliding.window [samples] must be an int >= 1, got {self.window!r}")


class SlidingState(eqx.Module):
    values: jax.Array
    """(window, n) ring buffer of samples (0 where invalid) [signal units]."""
    valid: jax.Array
    """(window, n) which buffer entries hold a valid sample."""
    index: jax.Array
    """() slot the next sample goes to."""
    mean: jax.Array
    """(n,) last output, held while the window has no valid sample [signal units]."""


def sliding_init(params: SlidingAverage, n_channels: int, initial=0.0, dtype=None) -> SlidingState:
    """Empty window; ``initial`` is output until the first valid sample."""
    dtype = _signal(initial).dtype if dtype is None else dtype
    shape = (params.window, n_channels)
    return SlidingState(values=jnp.zeros(shape, dtype), valid=jnp.zeros(shape, bool),
                        index=jnp.zeros((), jnp.int32),
                        mean=jnp.broadcast_to(jnp.asarray(initial, dtype), (n_channels,)))


def sliding_step(params: SlidingAverage, state: SlidingState, x, valid=None) -> tuple[SlidingState, jax.Array]:
    """Enter one (n,) sample and return the mean of the valid samples in the window.

    The window is the last ``window`` sample *times* (15 s), so an invalid
    sample still takes its slot but is not averaged; until the window fills
    the mean is over what is there.
    """
    x = _signal(x).astype(state.values.dtype)
    ok = _validity(valid, x.shape)
    values = state.values.at[state.index].set(jnp.where(ok, x, 0.0))
    mask = state.valid.at[state.index].set(ok)
    count = jnp.sum(mask, axis=0)
    # the sum is recomputed each step (150 adds) so no running-sum rounding accumulates
    mean = jnp.where(count > 0, jnp.sum(values, axis=0) / jnp.maximum(count, 1).astype(x.dtype), state.mean)
    new = SlidingState(values=values, valid=mask, index=(state.index + 1) % params.window, mean=mean)
    return new, mean


# ---------------------------------------------------------------------------------------- Hampel filter

class Hampel(eqx.Module):
    """Causal Hampel filter with a physical range gate.

    A sample is rejected when it is outside ``[lower, upper]``, flagged
    invalid, or further than ``max(n_sigma * 1.4826 * MAD, floor)`` from the
    median of the last ``window`` in-range samples (itself included); a
    rejected sample is replaced by the last accepted one.  Rejected in-range
    samples still enter the window, so a genuine step passes after
    (window - 1)/2 held samples; out-of-range ones never do (they are
    impossible readings and would drag the median along in a burst).  With
    one or two samples in the window the median follows the data, so only
    the range gate guards the very first samples.  The accept decision is
    hard: gradients flow through the output values, not the decision.
    """

    n_sigma: jax.Array = eqx.field(converter=as_float, default=3.0)
    """Rejection threshold in robust standard deviations [-]."""
    lower: jax.Array = eqx.field(converter=as_float, default=-jnp.inf)
    """Smallest physically possible value [signal units]."""
    upper: jax.Array = eqx.field(converter=as_float, default=jnp.inf)
    """Largest physically possible value [signal units]."""
    floor: jax.Array = eqx.field(converter=as_float, default=0.0)
    """Smallest rejection distance [signal units]: keeps quantised or noiseless data from being rejected."""
    window: int = eqx.field(static=True, default=7)
    """Median window [samples]; odd keeps the median a sample."""

    def __check_init__(self):
        if not isinstance(self.window, int) or self.window < 1:
            raise ValueError(f"hampel.window [samples] must be an int >= 1, got {self.window!r}")
        check_field("hampel.n_sigma", self.n_sigma, unit="-", positive=True)
        check_field("hampel.floor", self.floor, unit="signal units", nonnegative=True)
        lo, hi = concrete_or_none(self.lower), concrete_or_none(self.upper)
        if lo is not None and hi is not None and not (lo < hi).all():
            raise ValueError(f"hampel.lower < hampel.upper [signal units] required, got {lo} and {hi}")


class HampelState(eqx.Module):
    values: jax.Array
    """(window, n) shift register of each channel's last in-range samples, newest last [signal units]."""
    valid: jax.Array | None
    """(window, n) which buffer entries are filled; None for a window filled at start (always full)."""
    last: jax.Array
    """(n,) last accepted value (the output while rejecting) [signal units]."""
    accepted: jax.Array
    """(n,) whether the latest sample was accepted."""


def hampel_init(params: Hampel, n_channels: int, initial=0.0, dtype=None, *, prefill: bool = False
                ) -> HampelState:
    """Empty window; ``initial`` is held until the first accepted sample.

    ``prefill=True`` starts with the window full of ``initial`` (a history of
    readings at rest before the run, as the sensor chain has): the window is
    then always full, the state carries no mask (``valid=None``) and each step
    is a plain median of ``window`` values, about half the work of the masked
    one.  From the first ``window`` accepted samples on the two agree.
    """
    dtype = _signal(initial).dtype if dtype is None else dtype
    shape = (params.window, n_channels)
    if prefill:
        full = jnp.broadcast_to(jnp.asarray(initial, dtype), (n_channels,))
        return HampelState(values=jnp.broadcast_to(full, shape), valid=None, last=full,
                           accepted=jnp.zeros((n_channels,), bool))
    return HampelState(values=jnp.zeros(shape, dtype), valid=jnp.zeros(shape, bool),
                       last=jnp.broadcast_to(jnp.asarray(initial, dtype), (n_channels,)),
                       accepted=jnp.zeros((n_channels,), bool))


def _merge_network(n):
    """Comparator pairs (i < j) of Batcher's odd-even merge sort for n inputs.

    Built for the next power of two and cut to n: padding entries would be
    +inf, which no comparator moves below index n, so the dropped comparators
    are no-ops.  16 comparators for n = 7 against 21 for the bubble network.
    """
    size = 1 << max(n - 1, 0).bit_length()
    pairs = []
    p = 1
    while p < size:
        k = p
        while k >= 1:
            for j in range(k % p, size - k, 2 * k):
                for i in range(min(k, size - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return [(a, b) for a, b in pairs if b < n]


def _sorted_rows(v):
    """Rows of a small (n, ch) array sorted along axis 0 by :func:`_merge_network`.

    For the short Hampel windows this is elementwise min/max, which XLA:CPU
    vectorises across a batch; ``jnp.sort`` there costs as much as the rest of
    the sensor chain together.
    """
    return sort_network([v[i] for i in range(v.shape[0])])


def sort_network(values):
    """A list of same-shape arrays (scalars per vehicle in a batch) sorted elementwise by
    :func:`_merge_network`'s compare-exchanges: min/max only, so exact whatever the layout."""
    rows = list(values)
    for a, b in _merge_network(len(rows)):
        rows[a], rows[b] = jnp.minimum(rows[a], rows[b]), jnp.maximum(rows[a], rows[b])
    return rows


def median_network(values):
    """Elementwise median of a list of same-shape arrays; XLA drops the comparators the middle does not need."""
    rows = sort_network(values)
    n = len(rows)
    return rows[n // 2] if n % 2 else 0.5 * (rows[n // 2 - 1] + rows[n // 2])


def _median_rows(v):
    """Median along axis 0 of a small (n, ch) array."""
    return median_network([v[i] for i in range(v.shape[0])])


def _masked_median(v, mask):
    """Median along axis 0 of the entries where ``mask``; inf where none."""
    count = jnp.sum(mask, axis=0)
    s = _sorted_rows(jnp.where(mask, v, jnp.inf))
    last = v.shape[0] - 1
    lo = jnp.clip((count - 1) // 2, 0, last)
    hi = jnp.clip(count // 2, 0, last)
    a = sum(jnp.where(lo == i, row, 0.0) for i, row in enumerate(s))
    b = sum(jnp.where(hi == i, row, 0.0) for i, row in enumerate(s))
    return 0.5 * (a + b), count


def hampel_step(params: Hampel, state: HampelState, x, valid=None) -> tuple[HampelState, jax.Array]:
    """Filter one (n,) sample; returns ``(state, y)`` and sets ``state.accepted``."""
    x = _signal(x).astype(state.values.dtype)
    ok = _validity(valid, x.shape) & (x >= params.lower) & (x <= params.upper)
    # out-of-range or invalid samples take no slot: each channel's window is its last good history.
    # The window is a shift register (newest last), not an indexed ring: under vmap a per-sample
    # index becomes a scatter, which cost as much as the whole rest of the sensor chain.
    shifted = jnp.concatenate([state.values[1:], x[None]], axis=0)
    values = jnp.where(ok[None], shifted, state.values)
    if state.valid is None:  # prefilled: the window is always full (static), a plain median
        med = _median_rows(values)
        mad = _median_rows(jnp.abs(values - med))
        threshold = jnp.maximum(params.n_sigma * MAD_TO_SIGMA * mad, params.floor)
        accept = ok & (jnp.abs(x - med) <= threshold)
        y = jnp.where(accept, x, state.last)
        return HampelState(values=values, valid=None, last=y, accepted=accept), y
    shifted_mask = jnp.concatenate([state.valid[1:], jnp.ones_like(ok)[None]], axis=0)
    mask = jnp.where(ok[None], shifted_mask, state.valid)
    med, count = _masked_median(values, mask)
    some = count > 0
    med = jnp.where(some, med, 0.0)  # finite stand-in; unused when the window is empty
    dev = jnp.where(mask, jnp.abs(values - med), jnp.inf)
    mad, _ = _masked_median(dev, mask)
    threshold = jnp.maximum(params.n_sigma * MAD_TO_SIGMA * jnp.where(some, mad, 0.0), params.floor)
    accept = ok & (jnp.abs(x - med) <= threshold)
    y = jnp.where(accept, x, state.last)
    return HampelState(values=values, valid=mask, last=y, accepted=accept), y


# ---------------------------------------------------------------------------------------- Kalman fusion

class KalmanFusion(eqx.Module):
    """Sway/heave position-velocity Kalman filter with the IMU acceleration as input.

    Per axis, with zero-order-hold acceleration a_k over one period T::

        p[k+1] = p[k] + T v[k] + T^2/2 a[k]      v[k+1] = v[k] + T a[k]

    The acceleration error is white with density ``q`` (continuous model), so
    Q = q^2 [[T^3/3, T^2/2], [T^2/2, T]]; the sonar measures p with std ``r``.
    Fields are scalars or (2,) arrays in (sway, heave) order.
    """

    accel_noise_density: jax.Array = eqx.field(converter=as_float, default=0.02)
    """q, density of the acceleration-input error [m/s^2/sqrt(Hz)]."""
    measurement_std: jax.Array = eqx.field(converter=as_float, default=0.005)
    """r, std of a triangulated sonar position [m]."""
    period: jax.Array = eqx.field(converter=as_float, default=0.1)
    """Sample period [s]."""

    def __check_init__(self):
        check_field("kalman.accel_noise_density", self.accel_noise_density, unit="m/s^2/sqrt(Hz)",
                    nonnegative=True)
        check_field("kalman.measurement_std", self.measurement_std, unit="m", positive=True)
        check_field("kalman.period", self.period, unit="s", positive=True)
        v = concrete_or_none(self.period)
        if v is not None and v.shape != ():
            raise ValueError(f"kalman.period [s] must be a scalar, got shape {v.shape}")


class KalmanState(eqx.Module):
    mean: jax.Array
    """(2, 2) prior for the coming sample: rows (sway, heave), columns (position [m], velocity [m/s])."""
    cov: jax.Array
    """(2, 2, 2) prior covariance per axis [SI]."""


class FusionEstimate(eqx.Module):
    position: jax.Array
    """(2,) filtered (sway, heave) [m]."""
    velocity: jax.Array
    """(2,) filtered (sway, heave) rates [m/s]."""
    position_std: jax.Array
    """(2,) posterior std of the position [m]."""


def kalman_init(params: KalmanFusion, position=0.0, velocity=0.0, *, position_std=1.0,
                velocity_std=0.1) -> KalmanState:
    """Prior at the first sample: ``position`` [m], ``velocity`` [m/s] and their stds."""
    dtype = jnp.result_type(_signal(position), params.period)
    p = jnp.broadcast_to(jnp.asarray(position, dtype), (2,))
    v = jnp.broadcast_to(jnp.asarray(velocity, dtype), (2,))
    sp = jnp.broadcast_to(jnp.asarray(position_std, dtype), (2,))
    sv = jnp.broadcast_to(jnp.asarray(velocity_std, dtype), (2,))
    zero = jnp.zeros((2,), dtype)
    cov = jnp.stack([jnp.stack([sp * sp, zero], -1), jnp.stack([zero, sv * sv], -1)], -2)
    return KalmanState(mean=jnp.stack([p, v], -1), cov=cov)


def kalman_step(params: KalmanFusion, state: KalmanState, position, accel, valid=None
                ) -> tuple[KalmanState, FusionEstimate]:
    """Correct with a (2,) sonar ``position`` [m] (skipped where not ``valid``), then predict.

    ``accel`` (2,) [m/s^2] is the acceleration along the sway and heave axes
    over the coming period (see :func:`accel_to_pipe`).  Returns the filtered
    estimate at this sample; the state is the prior for the next one, so a
    missing measurement is a pure prediction.
    """
    dtype = state.mean.dtype
    z = jnp.broadcast_to(_signal(position).astype(dtype), (2,))
    a = jnp.broadcast_to(_signal(accel).astype(dtype), (2,))
    ok = _validity(valid, (2,))
    x, P = state.mean, state.cov
    r2 = jnp.broadcast_to(params.measurement_std, (2,)).astype(dtype) ** 2
    # update with H = [1, 0]: K = P[:, 0] / (P00 + r^2)
    gain = P[:, :, 0] / (P[:, 0, 0] + r2)[:, None]
    gain = jnp.where(ok[:, None], gain, 0.0)
    x = x + gain * (z - x[:, 0])[:, None]
    P = P - gain[:, :, None] * P[:, 0, None, :]
    P = 0.5 * (P + jnp.swapaxes(P, -1, -2))
    est = FusionEstimate(position=x[:, 0], velocity=x[:, 1], position_std=jnp.sqrt(jnp.maximum(P[:, 0, 0], 0.0)))
    T = params.period.astype(dtype)
    q2 = jnp.broadcast_to(params.accel_noise_density, (2,)).astype(dtype) ** 2
    # predict, written out for F = [[1, T], [0, 1]]: elementwise, so a vmapped batch needs no
    # batched 2x2 matmuls (XLA:CPU runs those as a loop of tiny GEMMs)
    p, v = x[:, 0], x[:, 1]
    x = jnp.stack([p + T * v + 0.5 * T * T * a, v + T * a], axis=-1)
    p00, p01, p11 = P[:, 0, 0], P[:, 0, 1], P[:, 1, 1]
    n00 = p00 + 2.0 * T * p01 + T * T * p11 + q2 * T ** 3 / 3.0
    n01 = p01 + T * p11 + q2 * T ** 2 / 2.0
    n11 = p11 + q2 * T
    P = jnp.stack([jnp.stack([n00, n01], -1), jnp.stack([n01, n11], -1)], -2)
    return KalmanState(mean=x, cov=P), est


class AttitudeFilter(eqx.Module):
    """Gyro-aided attitude filter: integrate the body rates, pull towards the IMU's angles.

    ``x+ = x + Ts T(phi, theta) omega`` (Fossen's Euler-rate map), then
    ``x = x+ + K wrap(attitude - x+)``.  It is the steady-state Kalman filter
    of a random walk driven by the gyro noise and observed through the
    angle noise (:func:`attitude_gain`), so its error follows the gyro over
    a tick and the angle over ~Ts/K: it removes most of the white angle noise
    without the delay of a low-pass.  Bias and drift of the angles pass
    through (they are slow); ``gain = 1`` is the raw IMU.
    """

    gain: jax.Array = eqx.field(converter=as_float, default=1.0)
    """K in (0, 1]: weight of the angle reading per tick [-]."""
    period: jax.Array = eqx.field(converter=as_float, default=0.1)
    """Ts [s]."""

    def __check_init__(self):
        v = concrete_or_none(self.gain)
        if v is not None and not (np.all(v > 0) and np.all(v <= 1)):
            raise ValueError(f"attitude_filter.gain must lie in (0, 1], got {v}")
        check_field("attitude_filter.period", self.period, unit="s", positive=True)


def attitude_gain(angle_noise, rate_noise, period):
    """Steady-state Kalman gain of the random-walk attitude model (1 when the angles are noiseless).

    Q = (rate_noise Ts)^2 per tick, R = angle_noise^2; the prior variance
    solves P^2 - Q P - Q R = 0 and K = P / (P + R).
    """
    q = (rate_noise * period) ** 2
    r = angle_noise ** 2
    if r == 0:
        return 1.0
    p = 0.5 * (q + math.sqrt(q * q + 4 * q * r))
    return max(p / (p + r), 1e-3)


def attitude_filter_init(params: AttitudeFilter | None, attitude) -> jax.Array:
    """State: the (3,) attitude estimate, starting at the first reading [rad]."""
    return jnp.asarray(attitude)


def attitude_filter_step(params: AttitudeFilter, state, inputs) -> tuple[jax.Array, jax.Array]:
    """``inputs = (attitude (3,), body rates (3,))``; returns ``(state, estimate)`` (yaw wrapped)."""
    attitude, rates = inputs
    (s_phi, s_th), (c_phi, c_th) = sincos(state[:2])
    p, q, r = rates[0], rates[1], rates[2]
    lateral = q * s_phi + r * c_phi
    c_th = guard_cos(c_th)
    ts = params.period.astype(state.dtype)
    k = params.gain.astype(state.dtype)
    # component by component and one stack at the end: no scatter (slow in large batches on XLA:CPU)
    pred = (state[0] + ts * (p + lateral * s_th / c_th), state[1] + ts * (q * c_phi - r * s_phi),
            state[2] + ts * lateral / c_th)
    est = [x + k * wrap_angle(m - x) for x, m in zip(pred, (attitude[0], attitude[1], attitude[2]))]
    est = jnp.stack([est[0], est[1], wrap_angle(est[2])])
    return est, est


def guard_cos(c_th):
    """cos(theta) kept at least 1e-3 from zero: the Euler rates divide by it (never near +-90 deg here)."""
    return jnp.where(jnp.abs(c_th) < 1e-3, jnp.where(c_th < 0, -1e-3, 1e-3), c_th)


def pitch_yaw_rates(c_phi, s_phi, c_th, q, r):
    """(pitch', yaw') [rad/s] from the body rates q, r at roll phi and pitch theta (their cos and sin): the
    attitude filter's own prediction rates, theta' = q cos(phi) - r sin(phi),
    psi' = (q sin(phi) + r cos(phi)) / cos(theta)."""
    return q * c_phi - r * s_phi, (q * s_phi + r * c_phi) / guard_cos(c_th)


def euler_angle_rates(attitude, rates):
    """:func:`pitch_yaw_rates` at an attitude (roll, pitch, ...) from body rates (3,)."""
    (s_phi, _), (c_phi, c_th) = sincos(jnp.stack([attitude[0], attitude[1]]))
    return pitch_yaw_rates(c_phi, s_phi, c_th, rates[1], rates[2])


def accel_to_pipe(attitude, accel_body):
    """(sway, heave) components [m/s^2] of a body-frame acceleration, earth axes (pipe along x)."""
    attitude, a = jnp.asarray(attitude), jnp.asarray(accel_body)
    c = _trig(attitude[0], attitude[1], attitude[2])
    return jnp.stack(_body_to_earth(c, a[0], a[1], a[2])[1:3])


# ---------------------------------------------------------------------------------------- delay

def filter_delay(t, x, y, *, max_lag: int | None = None):
    """Delay [s] of ``y`` behind ``x`` (positive: y lags), from a least-squares time shift.

    For each whole-sample lag d in [-max_lag, max_lag] the mean of
    (y[n] - x[n - d])^2 is taken over the same samples n (the middle of the
    record), and a parabola through the best three refines d below a sample;
    for a ramp the cost is exactly parabolic, so the delay is exact.  On a
    ramp an offset and a delay are the same thing, which is the sense of
    "lag" in the paper.  ``t`` must be uniformly sampled; ``max_lag``
    (samples, static) defaults to a quarter of the record.
    """
    t, x, y = jnp.asarray(t), jnp.asarray(x), jnp.asarray(y)
    n_t = x.shape[0]
    lag_max = n_t // 4 if max_lag is None else int(max_lag)
    if not 1 <= lag_max < n_t // 2:
        raise ValueError(f"filter_delay: max_lag must be in [1, {n_t // 2}) samples, got {lag_max}")
    return _delay(t, x, y, lag_max)


@functools.partial(jax.jit, static_argnums=3)
def _delay(t, x, y, lag_max):
    # jitted: run eagerly, the gathers below dispatch one compiled op each
    n_t = x.shape[0]
    lags = jnp.arange(-lag_max, lag_max + 1)
    n = jnp.arange(lag_max, n_t - lag_max)
    cost = jnp.mean((y[n][None, :] - x[n[None, :] - lags[:, None]]) ** 2, axis=1)
    i = jnp.clip(jnp.argmin(cost), 1, 2 * lag_max - 1)
    c0, c1, c2 = cost[i - 1], cost[i], cost[i + 1]
    curv = c0 - 2.0 * c1 + c2
    frac = jnp.where(curv > 0, 0.5 * (c0 - c2) / jnp.where(curv > 0, curv, 1.0), 0.0)
    return (lags[i] + jnp.clip(frac, -1.0, 1.0)) * (t[1] - t[0])
