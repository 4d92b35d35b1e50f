"""Per-axis discrete PID, paper Eq. (17), as Simulink's Discrete PID Controller block.

Parallel form with forward-Euler integrator and derivative filter::

    u = P e + I Ts/(z-1) e + D N / (1 + N Ts/(z-1)) e

realised with two states per axis, the integrator ``x_i`` and the filter
state ``x_f``::

    u[k]     = P e[k] + x_i[k] + D N (e_d[k] - x_f[k])
    x_i[k+1] = x_i[k] + I Ts e[k]
    x_f[k+1] = x_f[k] + N Ts (e_d[k] - x_f[k])

where ``e_d = e`` (or ``-y`` with derivative on measurement).  The filter is
stable for 0 < N Ts < 2.

An axis may take its derivative from a measured rate instead (``rate_mask``):
its input is then rho = -y' (the measurement's own time derivative, e.g. the
gyro's), the filter state is the filtered rate, and the same pole is kept::

    x_f[k+1] = x_f[k] + N Ts (rho[k] - x_f[k]),   D path = D x_f[k+1]

which for a noise-free signal is the differenced form's steady answer (a ramp
of slope v gives -D v in both) without differencing the measurement's noise.  The ideal form multiplies all three paths by P
(``P (1 + I Ts/(z-1) + D N/(...))``).  Output saturation clips u to
``[-limit, limit]``; clamping anti-windup freezes the integrator while the
output is saturated and the error would push it further (Simulink's
"clamping").  Both initial states are zero, as in Simulink's default.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._util import as_float, check_field, clip_smooth, concrete_or_none, wrap_angle
from .jets import AXES


class Gains(eqx.Module):
    """PID gains per controlled axis, each a (5,) array in :data:`jaxauv.jets.AXES` order.

    Errors are SI (m/s for surge, m for sway and heave, rad for pitch and yaw);
    the output is a signed fraction of full pump flow.
    """

    P: jax.Array
    """Proportional gain [1/error unit]."""
    I: jax.Array  # noqa: E741 - the block's own name
    """Integral gain [1/(error unit s)]."""
    D: jax.Array
    """Derivative gain [s/error unit]."""
    N: jax.Array
    """Derivative filter coefficient [1/s]; N Ts must lie in (0, 2)."""

    def __check_init__(self):
        for name in ("P", "I", "D", "N"):
            v = concrete_or_none(getattr(self, name))
            if v is not None and v.shape[-1:] != (len(AXES),):
                raise ValueError(f"gains.{name} must have {len(AXES)} entries ({', '.join(AXES)}), got shape {v.shape}")
            check_field(f"gains.{name}", getattr(self, name), unit="SI")
        check_field("gains.N", self.N, unit="1/s", positive=True)

    @classmethod
    def from_dict(cls, table: dict) -> "Gains":
        """From ``{"surge": {"P":.., "I":.., "D":.., "N":..}, ...}`` (all five axes)."""
        cols = {k: [] for k in "PIDN"}
        for axis in AXES:
            for k in "PIDN":
                cols[k].append(float(table[axis][k]))
        return cls(**{k: as_float(v) for k, v in cols.items()})

    def to_dict(self) -> dict:
        out = {}
        for i, axis in enumerate(AXES):
            out[axis] = {k: float(np.asarray(getattr(self, k))[i]) for k in "PIDN"}
        return out


class PIDState(eqx.Module):
    integrator: jax.Array
    """(5,) x_i, integrator state [output units]."""
    filter: jax.Array
    """(5,) x_f, derivative filter state [error units]."""


def pid_init(gains: Gains, derivative_input=None) -> PIDState:
    """Zero integrator; the filter at zero (Simulink's default) or at ``derivative_input``.

    Starting the filter at the first derivative input makes the first
    derivative output zero: a bumpless start when the derivative acts on the
    measurement and the vehicle does not start at zero.
    """
    z = jnp.zeros_like(gains.P)
    f = z if derivative_input is None else jnp.asarray(derivative_input, z.dtype)
    return PIDState(integrator=z, filter=f)


def pid_step(gains: Gains, state: PIDState, error, derivative_input, period, limit, *,
             form: str = "parallel", anti_windup: bool = True, smooth_eps=None, angular=None, rate_mask=None,
             scale=None, p_error=None):
    """One sample of the five PIDs.  Returns ``(state, u)``.

    ``derivative_input`` is ``error`` normally, or ``-measurement`` for
    derivative on measurement.  ``smooth_eps`` (None = hard) smooths the output
    saturation for gradient-based tuning.  ``angular`` (a (5,) bool mask)
    marks axes whose derivative input is an angle: their filter difference is
    wrapped to (-pi, pi], so heading crossing +-pi gives no derivative kick.
    ``rate_mask`` (a (5,) bool mask, None = no axis) marks axes whose
    ``derivative_input`` is a rate, -y' [error unit/s]: their D path is D times
    the filtered rate (module docstring), and nothing of theirs is wrapped.

    ``scale`` (5,) multiplies the derivative path and ``p_error`` (5,) is
    the error the proportional path reads (the hold mode's schedule,
    :class:`jaxauv.controller.HoldMode`); the integrator always integrates
    ``error``.  None (the default) is the unscheduled PID, the same arithmetic.
    """
    if rate_mask is not None and angular is not None:
        angular = angular & ~rate_mask
    diff = derivative_input - state.filter
    if angular is not None:
        diff = jnp.where(angular, wrap_angle(diff), diff)
    d_path = gains.D * gains.N * diff
    if rate_mask is not None:
        # the same filter update as below, in the same order, so the two agree to the bit
        d_path = jnp.where(rate_mask, gains.D * (state.filter + gains.N * period * diff), d_path)
    if form not in ("parallel", "ideal"):
        raise ValueError(f"controller.form must be 'parallel' or 'ideal', got {form!r}")
    p_in = error if p_error is None else p_error
    if scale is not None:
        d_path = scale * d_path
    if form == "parallel":
        raw = gains.P * p_in + state.integrator + d_path
    else:
        raw = gains.P * (p_in + state.integrator + d_path)
    if smooth_eps is None:
        u = jnp.clip(raw, -limit, limit)
    else:
        u = clip_smooth(raw, -limit, limit, smooth_eps * limit)
    integrand = gains.I * period * error
    if anti_windup:
        saturated = jnp.abs(raw) > limit
        # in the ideal form the integrator feeds the output through P
        push = integrand * (gains.P if form == "ideal" else 1.0)
        winding = saturated & (jnp.sign(push) == jnp.sign(raw))
        integrand = jnp.where(winding, 0.0, integrand)
    new_filter = state.filter + gains.N * period * diff
    if angular is not None:
        new_filter = jnp.where(angular, wrap_angle(new_filter), new_filter)
    new = PIDState(integrator=state.integrator + integrand, filter=new_filter)
    return new, u


def check_filter(gains: Gains, period: float) -> None:
    """Raise if some N Ts is outside the forward-Euler filter's stable range (0, 2)."""
    n = concrete_or_none(gains.N)
    if n is None:
        return
    nts = n * period
    if np.any(nts >= 2.0) or np.any(nts <= 0.0):
        bad = sorted({AXES[i % len(AXES)] for i in np.flatnonzero((nts >= 2.0) | (nts <= 0.0))})  # batched too
        raise ValueError(f"gains N * Ts must be in (0, 2) for a stable derivative filter; "
                         f"axes {bad} have N*Ts = {nts[(nts >= 2.0) | (nts <= 0.0)]}")


def as_gains(x) -> Gains:
    return x if isinstance(x, Gains) else Gains.from_dict(x)
