"""Gradient-based PID tuning through the closed loop, verified on the hard logic.

The data flow::

    theta (free, unconstrained) --gains()--> Gains --rollout (smooth logic, sensors
    without rounding, vmapped over the batch)--> soft step metrics --hinge--> loss

``theta`` holds the free gains only: ``log`` of P, I, D (positivity) and a
logit of ``N Ts / NTS_MAX`` (the derivative filter stays inside its stable
range 0 < N Ts < 2 whatever the optimiser does).  A batch is the outer
product of command cases, plants (e.g. the Table II coefficient sets) and
sensor-noise keys, flattened to one ``vmap`` axis; each member carries its own
targets, so nominal and robustness targets mix in one loss.  The loss
aggregates members by mean, CVaR (mean of the worst ``alpha`` fraction) or
max.

Every figure this module reports comes from :func:`verify`: the hard
switching logic, the quantised sensor chain, :func:`jaxauv.metrics.step_info`.
The surrogate loss only steers.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
import typing

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._util import as_float, batch_options_key
from .evaluate import step_finals
from .jets import AXES
from .metrics import step_info
from .pid import Gains
from .sensors import AXIS_STATE, without_quantisation
from .simulate import Scenario, rollout
from .surrogates import control_effort, soft_min, soft_step_info
from .vehicle import Vehicle

GAIN_NAMES = ("P", "I", "D", "N")
NTS_MAX = 1.9
"""Largest N Ts the parameterisation reaches (the filter is stable below 2)."""
I_FLOOR = 1e-3
"""A free integral gain that starts at 0 starts here (log-parameterised) [1/(unit s)]."""
STEP_TOL = 1e-9
DEFAULT_BAND_PCT = 2.0
"""Settling band when a target file gives none [% of the step] (MATLAB's stepinfo default)."""
LM_CHECK_EVERY = 2
"""Accepted Levenberg-Marquardt steps between hard checks in ``jaxauv tune``: every second step was
faster to target than every step in each race measured (docs/model.md §13); the last point is checked anyway."""
LM_JACOBIAN_SUBSTEPS = 1
"""Plant substeps per control period of the Jacobian's rollouts in ``jaxauv tune --method lm``
(:attr:`LossConfig.jacobian_substeps`, more where the pump lag's RK4 limit needs them,
:func:`lm_default_config`): at 20 gains on the tune_compare batch the same 10 steps and 3
Jacobians as the exact Jacobian and 2.4x sooner to target (8 gains: 1.3x; docs/model.md §13)."""
PUMP_WINDOW_S = 20.0
"""Pump activity is measured over the last this many seconds of a run [s]."""
HOLD_SCALE = (0.01, 0.005, 0.005, math.radians(0.5), math.radians(0.5))
"""Error per axis (AXES order, SI) that costs ``hold_weight`` on an axis a case does not step:
1 cm/s, 5 mm, 0.5 deg.  Without it the tuner let surge drift with the current (less Munk moment)."""


class Targets(eqx.Module):
    """Per-axis targets of one batch member, (5,) arrays in AXES order; ``inf`` means no target."""

    overshoot_pct: jax.Array
    """Largest allowed overshoot [% of the step]."""
    settling_time_s: jax.Array
    """Largest allowed 2 % settling time [s]."""
    rise_time_s: jax.Array
    """Largest allowed 10-90 % rise time [s]."""
    min_clearance_m: jax.Array
    """() smallest allowed hull-to-wall gap [m]; 0 means "no contact"."""
    settling_band_pct: jax.Array = None
    """Half-width of the settling band each settling time is measured with [% of the step]
    (default 2, MATLAB's ``stepinfo``)."""

    def __post_init__(self):
        if self.settling_band_pct is None:
            self.settling_band_pct = jnp.full(jnp.shape(self.overshoot_pct), DEFAULT_BAND_PCT,
                                              jnp.asarray(self.overshoot_pct).dtype)

    def __check_init__(self):
        band = np.asarray(self.settling_band_pct) if not isinstance(self.settling_band_pct, jax.core.Tracer) else None
        if band is not None and not np.all((band > 0) & (band < 100)):
            raise ValueError(f"targets.settling_band_pct must lie in (0, 100) %, got {band}")

    @classmethod
    def from_dict(cls, table: dict, min_clearance_m: float = 0.0, dtype=None) -> "Targets":
        """From ``{axis: {"overshoot_pct":.., "settling_time_s":.., "rise_time_s":..,
        "settling_band_pct":..}}`` (any subset; the band defaults to 2 %)."""
        cols = {k: np.full(len(AXES), np.inf) for k in ("overshoot_pct", "settling_time_s", "rise_time_s")}
        cols["settling_band_pct"] = np.full(len(AXES), DEFAULT_BAND_PCT)
        for axis, body in table.items():
            for k, v in body.items():
                cols[k][AXES.index(axis)] = float(v)
        return cls(**{k: as_float(v, dtype) for k, v in cols.items()},
                   min_clearance_m=as_float(min_clearance_m, dtype))

    def with_band(self, band_pct: float) -> "Targets":
        """The same targets with every axis's settle band set to ``band_pct`` [% of the step]."""
        return dataclasses.replace(self, settling_band_pct=jnp.full_like(self.settling_band_pct, band_pct))

    def relaxed(self, settle_factor: float, overshoot_pct: float) -> "Targets":
        """Robustness targets: settle times times ``settle_factor``, overshoot at most ``overshoot_pct``
        wherever the axis has a target at all."""
        has = jnp.isfinite(self.settling_time_s) | jnp.isfinite(self.overshoot_pct)
        return Targets(overshoot_pct=jnp.where(has, overshoot_pct, jnp.inf).astype(self.overshoot_pct.dtype),
                       settling_time_s=self.settling_time_s * settle_factor,
                       rise_time_s=self.rise_time_s * settle_factor, min_clearance_m=self.min_clearance_m,
                       settling_band_pct=self.settling_band_pct)


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Shape of the tuning loss (plain floats; see docs/model.md "Tuning")."""

    width: float = 1e-3
    """Smoothing of the metric surrogates [fraction of the step]."""
    margin: float = 0.85
    """The loss aims at ``margin * target`` so the hard verification has room [-]."""
    effort_weight: float = 0.01
    """Weight of the mean squared PID output [-]."""
    tracking_weight: float = 1.0
    """Weight of the mean squared gap between a stepped axis's normalised response and the
    second-order reference response that meets its targets with margin (:func:`reference_response`) [-]."""
    envelope_weight: float = 100.0
    """Weight of the mean squared excursion (units of the step) outside the overshoot bound and,
    after margin x the settle target, outside the settling band (both shrunk by ``margin``) [-]."""
    hinge_weight: float = 0.0
    """Weight of the squared hinges on the smooth overshoot, settling and rise times [-].  Off by
    default: the smooth settling time is nearly piecewise constant in the gains, and with it on
    Levenberg-Marquardt stalled on the hinge (perfect-sensing pitch/yaw, 8 gains: cost 0.16,
    settle 7.7 s against 6) where the envelopes alone met every target in 4 steps."""
    wall_weight: float = 10.0
    """Weight of the wall-clearance hinge [-]."""
    hold_weight: float = 0.01
    """Weight of the mean squared error / HOLD_SCALE of the axes a case does not step (they must stay put) [-]."""
    pump_weight: float = 0.0
    """Weight of the mean squared change of each pump's flow per control period (fraction of full
    flow) while holding: after the member's largest settle target, or over the last
    PUMP_WINDOW_S if it has none [-]."""
    aggregate: str = "mean"
    """How batch members combine: mean | cvar | max."""
    vectorised: bool = False
    """Plant layout of the rollouts (:func:`jaxauv.simulate.rollout`).  The batched layout pays
    at thousands of members; for tuning batches of 6-90 the per-vehicle one is faster: a gradient
    of 30 members 0.40 s against 0.77 s, a forward population of 60 0.14 s against 0.33 s."""
    compiler_options: bool = False
    """Compile the loss, its derivatives and the CMA-ES population with
    :func:`jaxauv._util.batch_compiler_options` (speed settings only, same numbers)."""
    cvar_alpha: float = 0.2
    """Fraction of worst members CVaR averages [-]."""
    skip_far: bool = True
    """Skip the wall contact in control periods where no member can reach the wall
    (:func:`jaxauv.simulate.rollout`'s ``skip_far`` over the batch): the smooth contact is below
    1e-15 N there (the hull >= 1 cm off the wall, 20 widths of its 0.5 mm sigmoid), and computing it cost most of a forward pass and of its
    derivatives."""
    flat_carry: bool = True
    """The rollout's loop state as one flat array (:func:`jaxauv.simulate.rollout`; same values):
    False is the tree of small leaves, kept to measure against."""
    checkpoint_ticks: bool = True
    """Rematerialise each tick in the reverse pass (:func:`jaxauv.simulate.rollout`; same values
    and gradients): reverse mode stores the loop state only and recomputes each tick on the way
    back, which halved the reverse pass on XLA:CPU (docs/model.md, "Derivative cost")."""
    host_devices: int = 1
    """Split the Jacobian's tangents and the CMA-ES population over this many XLA devices
    (on a CPU, ``--xla_force_host_platform_device_count``: one per core); fewer if fewer exist.
    Same values: each device runs the same per-vehicle program on its share.  On the 2-core
    machine neither split measured more than 1.15x faster: XLA:CPU ran the halves one after the
    other (docs/model.md §13), so the default is one device."""

    unroll_substeps: int = 1
    """Plant substeps per iteration of the substep loop inside a tick (``lax.scan``'s ``unroll``,
    :func:`jaxauv.simulate.rollout`; the same steps, values equal to float rounding) [-]."""
    jacobian_shared_seeds: bool = False
    """Levenberg-Marquardt only: members that differ only in their noise seed (the same case
    and plant) share one Jacobian, computed on the first seed of each, and every other member's
    rows are copies of it.  An inexact Jacobian only steers: the residuals that accept or
    reject a step and the hard check stay every member's own.  General for any batch with
    several seeds (the Jacobian's cost divides by their count) [-]."""
    jacobian_substeps: int = 0
    """Levenberg-Marquardt only: the Jacobian's rollouts take this many plant substeps per
    control period (a coarser RK4 step, the period unchanged; 0: the scenario's own).  Checked
    against the pump lag's RK4 stability limit (``integrator.RK4_STABLE``) [-]."""

    def __post_init__(self):
        for k in ("unroll_substeps", "jacobian_substeps"):
            v = getattr(self, k)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= (k == "unroll_substeps")):
                raise ValueError(f"tuning.{k} must be an integer >= {int(k == 'unroll_substeps')}, got {v!r}")
        if self.aggregate not in ("mean", "cvar", "max"):
            raise ValueError(f"tuning.aggregate must be mean, cvar or max, got {self.aggregate!r}")
        if not 0 < self.cvar_alpha <= 1:
            raise ValueError(f"tuning.cvar_alpha must lie in (0, 1], got {self.cvar_alpha}")
        if not 0 < self.margin <= 1:
            raise ValueError(f"tuning.margin must lie in (0, 1], got {self.margin}")
        if not self.width > 0:
            raise ValueError(f"tuning.width must be > 0, got {self.width}")
        if not (isinstance(self.host_devices, int) and not isinstance(self.host_devices, bool)
                and self.host_devices >= 1):
            raise ValueError(f"host_devices must be an integer >= 1, got {self.host_devices!r}")
        for k in ("effort_weight", "tracking_weight", "envelope_weight", "hinge_weight", "wall_weight",
                  "hold_weight", "pump_weight"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"tuning.{k} must be finite and >= 0, got {v}")


def axis_signals(traj) -> jax.Array:
    """(N, 5) the true plant signal each axis regulates (u, y, z, theta, psi)."""
    return jnp.stack([getattr(traj, f)[:, i] for f, i in AXIS_STATE], axis=-1)


class SoftMetrics(typing.NamedTuple):
    overshoot_pct: jax.Array
    settling_time_s: jax.Array
    rise_time_s: jax.Array
    min_clearance_m: jax.Array
    effort: jax.Array


def reference_response(t, overshoot_pct, settling_time_s, band_pct):
    """Unit step response of the second-order system with this overshoot and this settling time.

    Damping from the overshoot, ``zeta = -ln(OS) / sqrt(pi^2 + ln(OS)^2)`` (OS
    clipped to [0.1, 50] %, 1.5 % where there is no overshoot target), natural
    frequency from the envelope ``exp(-zeta wn t) / sqrt(1 - zeta^2)`` reaching
    the band at the settling time.  Element-wise in the targets (broadcasts).
    """
    os_ = jnp.clip(jnp.where(jnp.isfinite(overshoot_pct), overshoot_pct, 1.5), 0.1, 50.0) / 100.0
    lo = jnp.log(os_)
    zeta = -lo / jnp.sqrt(jnp.pi ** 2 + lo ** 2)
    root = jnp.sqrt(1.0 - zeta ** 2)
    ts = jnp.where(jnp.isfinite(settling_time_s), settling_time_s, 1.0)
    sigma = -jnp.log(band_pct / 100.0 * root) / ts
    wd = sigma * root / zeta
    tt = t - t[0]
    return 1.0 - jnp.exp(-sigma * tt) * (jnp.cos(wd * tt) + zeta / root * jnp.sin(wd * tt))


def hold_mask(t, targets: Targets):
    """(N,) the samples where the vehicle holds: after the largest settle target, else the last PUMP_WINDOW_S."""
    ts = jnp.where(jnp.isfinite(targets.settling_time_s), targets.settling_time_s, -jnp.inf)
    start = jnp.max(ts)
    start = jnp.where(jnp.isfinite(start), t[0] + start, t[-1] - PUMP_WINDOW_S)
    return t >= start - 1e-9


def case_residuals(traj, targets: Targets, cfg: LossConfig, max_flow):
    """Residual vector of one rollout against its targets (loss = sum of squares), and its soft metrics.

    Every block is scaled so that its sum of squares is its weight times a
    mean over samples: (a) tracking of the reference response on stepped axes
    that have a settle target, hold error on the axes not stepped; (b) the
    overshoot and settle envelopes; the smooth-metric hinges; (c) PID output
    and, while holding, each pump's flow change per control period
    (``max_flow`` [m^3/s] normalises it); (d) the wall hinge.  Blocks that do
    not apply are exact zeros, so the vector's length is static.
    """
    y = axis_signals(traj)
    n = y.shape[0]
    dtype = y.dtype
    # yaw against the heading the controller turns to (the short way, evaluate.step_final), as the hard check
    y0 = y[0]
    yf = step_finals(y0, traj.setpoint[-1])
    stepped = jnp.abs(yf - y0) > STEP_TOL
    band = targets.settling_band_pct.astype(dtype)
    soft = jax.vmap(lambda yk, a, b, bd: soft_step_info(traj.t, yk, a, b, width=cfg.width, settling_threshold=bd),
                    in_axes=(1, 0, 0, 0))(y, y0, yf, band / 100.0)
    m = cfg.margin
    hinges = jnp.stack([
        _hinge_residual(soft.overshoot, m * targets.overshoot_pct, jnp.maximum(targets.overshoot_pct, 1.0)),
        _hinge_residual(soft.settling_time, m * targets.settling_time_s, targets.settling_time_s),
        _hinge_residual(soft.rise_time, m * targets.rise_time_s, targets.rise_time_s)])
    hinges = jnp.where(stepped, hinges, 0.0) * math.sqrt(cfg.hinge_weight)
    step = jnp.where(stepped, yf - y0, 1.0)
    z = (y - y0) / step  # (N, 5) normalised response, 1 = the setpoint
    has_ts = jnp.isfinite(targets.settling_time_s)
    ref = jax.vmap(lambda o, ts, bd: reference_response(traj.t, m * o, m * ts, m * bd), out_axes=1)(
        targets.overshoot_pct, targets.settling_time_s, band)
    track = jnp.where(has_ts, z - ref, 0.0)
    hold = (y - step_finals(y, traj.setpoint)) / jnp.asarray(HOLD_SCALE, dtype)
    w = lambda weight, count: math.sqrt(weight / count)  # noqa: E731 - sum of squares = weight x mean
    first = jnp.where(stepped, w(cfg.tracking_weight, n) * track, w(cfg.hold_weight, n) * hold)
    os_lim = 1.0 + m * jnp.where(jnp.isfinite(targets.overshoot_pct), targets.overshoot_pct, jnp.inf) / 100.0
    env_os = jnp.where(stepped & jnp.isfinite(targets.overshoot_pct), jnp.maximum(z - os_lim, 0.0), 0.0)
    late = (traj.t - traj.t[0])[:, None] >= m * jnp.where(has_ts, targets.settling_time_s, jnp.inf)
    env_ts = jnp.where(stepped & late, jnp.maximum(jnp.abs(z - 1.0) - m * band / 100.0, 0.0), 0.0)
    env = w(cfg.envelope_weight, n) * jnp.concatenate([env_os, env_ts], axis=1)
    effort = w(cfg.effort_weight, 5 * n) * traj.command
    quiet = hold_mask(traj.t, targets)[1:, None]
    dq = jnp.diff(traj.pump_flows, axis=0) / max_flow
    n_hold = jnp.maximum(jnp.sum(quiet), 1).astype(dtype)
    pumps = jnp.where(quiet, dq, 0.0) * jnp.sqrt(cfg.pump_weight / (7.0 * n_hold))
    clearance = soft_min(traj.wall_clearance, 1e-3)
    wall = math.sqrt(cfg.wall_weight) * jnp.maximum(targets.min_clearance_m + 0.01 - clearance, 0.0) / 0.01
    r = jnp.concatenate([hinges.ravel(), first.ravel(), env.ravel(), effort.ravel(), pumps.ravel(), wall[None]])
    nan = jnp.nan
    metrics = SoftMetrics(overshoot_pct=jnp.where(stepped, soft.overshoot, nan),
                          settling_time_s=jnp.where(stepped, soft.settling_time, nan),
                          rise_time_s=jnp.where(stepped, soft.rise_time, nan),
                          min_clearance_m=clearance, effort=control_effort(traj.command))
    return r, metrics


def _hinge_residual(value, target, scale):
    # hinge relative to the target; no target (inf) gives exactly 0
    has = jnp.isfinite(target)
    return jnp.where(has, jnp.maximum(value - jnp.where(has, target, 0.0), 0.0) / scale, 0.0)


def case_loss(traj, targets: Targets, cfg: LossConfig, max_flow=None):
    """Loss of one rollout against its targets (the sum of squares of :func:`case_residuals`)."""
    if max_flow is None:
        max_flow = 3.0e-5
    r, metrics = case_residuals(traj, targets, cfg, max_flow)
    return jnp.sum(jnp.square(r)), metrics


def aggregate(losses, cfg: LossConfig):
    """Combine the (B,) member losses: mean, CVaR_alpha (mean of the worst ceil(alpha B)) or max."""
    if cfg.aggregate == "mean":
        return jnp.mean(losses)
    if cfg.aggregate == "max":
        return jnp.max(losses)
    k = max(1, int(math.ceil(cfg.cvar_alpha * losses.shape[0])))
    return jnp.mean(jax.lax.top_k(losses, k)[0])


class GainMap(eqx.Module):
    """Which gains are free, and the map ``theta -> Gains`` (positivity and N Ts range built in)."""

    base: Gains
    """Gains of the fixed entries (and the start of the free ones)."""
    period: jax.Array
    """Control period Ts [s]."""
    free: tuple = eqx.field(static=True)
    """((gain name, axis index), ...) of the free entries, in theta order."""

    @classmethod
    def for_axes(cls, base: Gains, axes, period) -> "GainMap":
        for a in axes:
            if a not in AXES:
                raise ValueError(f"tuning.tune: unknown axis {a!r} (known: {', '.join(AXES)})")
        free = tuple((g, AXES.index(a)) for a in AXES if a in axes for g in GAIN_NAMES)
        return cls(base=base, period=as_float(period, base.P.dtype), free=free)

    @property
    def size(self) -> int:
        return len(self.free)

    def names(self) -> list[str]:
        return [f"{AXES[i]}.{g}" for g, i in self.free]

    def theta0(self) -> jax.Array:
        vals = []
        for g, i in self.free:
            v = float(np.asarray(getattr(self.base, g))[i])
            if g == "N":
                frac = min(max((v * float(self.period) / NTS_MAX - 1e-4) / (1 - 1e-4), 1e-3), 1 - 1e-3)
                vals.append(math.log(frac / (1 - frac)))
            else:
                vals.append(math.log(max(v, I_FLOOR if g == "I" else 1e-6)))
        return jnp.asarray(vals, self.base.P.dtype)

    def gains(self, theta) -> Gains:
        cols = {g: getattr(self.base, g) for g in GAIN_NAMES}
        for j, (g, i) in enumerate(self.free):
            # N stays in (0, NTS_MAX / Ts]: never 0, whatever theta is
            v = (NTS_MAX / self.period * (1e-4 + (1 - 1e-4) * jax.nn.sigmoid(theta[j])) if g == "N"
                 else jnp.exp(theta[j]))
            cols[g] = cols[g].at[i].set(v.astype(cols[g].dtype))
        return Gains(**cols)


class Batch(eqx.Module):
    """The flattened batch: stacked vehicles, scenarios, noise keys and targets (leading axis B)."""

    vehicles: Vehicle
    scenarios: Scenario
    keys: jax.Array | None
    targets: Targets
    labels: tuple = eqx.field(static=True)
    """(case, plant, seed) of each member, for reports."""

    @property
    def size(self) -> int:
        return len(self.labels)


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def make_batch(cases, plants, seeds, *, relaxed=None) -> Batch:
    """Outer product of ``cases`` [(name, Scenario, Targets)], ``plants`` [(name, Vehicle)] and ``seeds``.

    ``relaxed(targets, plant_index)`` may return different targets per plant
    (e.g. :meth:`Targets.relaxed` for the off-nominal coefficient sets).
    Scenarios must share their static options and shapes.  Without sensors,
    ``seeds`` is ignored (one member per case and plant).
    """
    sensors = cases[0][1].sensors is not None
    seeds = list(seeds) if sensors else [None]
    vs, ss, ks, ts, labels = [], [], [], [], []
    for cname, scen, targ in cases:
        for p, (pname, veh) in enumerate(plants):
            for seed in seeds:
                vs.append(veh)
                ss.append(scen)
                ts.append(targ if relaxed is None else relaxed(targ, p))
                if sensors:
                    ks.append(jax.random.key(seed))
                labels.append((cname, pname, seed))
    return Batch(vehicles=_stack(vs), scenarios=_stack(ss), keys=jnp.stack(ks) if sensors else None,
                 targets=_stack(ts), labels=tuple(labels))


class Batches(eqx.Module):
    """Several batches tuned as one problem: each its own ``vmap``, their residuals concatenated.

    For batches that cannot share one ``vmap`` (sensors on and off; other
    durations or scenario options).  Part ``b`` enters with weight ``w_b`` and
    its own :class:`LossConfig` (None: the caller's), scaled so that the sum of
    squares of the concatenated residual is ``sum_b w_b mean_b(member loss)``.
    :func:`verify` checks every part and concatenates the reports.
    """

    parts: tuple
    """The :class:`Batch` es."""
    weights: tuple = eqx.field(static=True, default=None)
    """(parts,) loss weight of each part [-] (default 1 each)."""
    configs: tuple = eqx.field(static=True, default=None)
    """(parts,) :class:`LossConfig` of each part, or None for the caller's."""

    def __post_init__(self):
        n = len(self.parts)
        if self.weights is None:
            self.weights = (1.0,) * n
        if self.configs is None:
            self.configs = (None,) * n

    def __check_init__(self):
        if not self.parts or not all(isinstance(b, Batch) for b in self.parts):
            raise ValueError("Batches: parts must be a non-empty tuple of Batch")
        if len(self.weights) != len(self.parts) or len(self.configs) != len(self.parts):
            raise ValueError(f"Batches: {len(self.parts)} parts, {len(self.weights)} weights, "
                             f"{len(self.configs)} configs")
        if not all(math.isfinite(w) and w >= 0 for w in self.weights):
            raise ValueError(f"Batches: weights must be finite and >= 0, got {self.weights}")

    @property
    def size(self) -> int:
        return sum(b.size for b in self.parts)

    @property
    def labels(self) -> tuple:
        return tuple(label for b in self.parts for label in b.labels)

    def config(self, i: int, cfg: "LossConfig") -> "LossConfig":
        return cfg if self.configs[i] is None else self.configs[i]


def for_gradients(scenario: Scenario, *, horizon_ticks: int | None = None) -> Scenario:
    """The rollout the loss differentiates: smooth logic, sensor rounding off, optionally shorter."""
    sensors = None if scenario.sensors is None else without_quantisation(scenario.sensors)
    return dataclasses.replace(scenario, logic="smooth", sensors=sensors,
                               ticks=scenario.ticks if horizon_ticks is None else horizon_ticks)


_MEMBERS = "members"  # the vmap axis of a batch's members (the rollout's wall skip reduces over it)


def batch_member_residuals(gains: Gains, batch: Batch, cfg: LossConfig, gradient_window=None, outer_axes=()):
    """(B, R) residual vectors of the members and their soft metrics for one gain set (un-jitted).

    ``outer_axes``: names of enclosing ``vmap`` axes (e.g. a population of gain sets) that the
    wall skip reduces over as well, so that it stays one cond for the whole call.
    """
    def one(v, s, k, t):
        traj = rollout(v, gains, s, key=k, vectorised=cfg.vectorised, gradient_window=gradient_window,
                       skip_far=cfg.skip_far, batch_axis=(_MEMBERS, *outer_axes), flat_carry=cfg.flat_carry,
                       checkpoint_ticks=cfg.checkpoint_ticks, unroll_substeps=cfg.unroll_substeps)
        return case_residuals(traj, t, cfg, v.pumps.max_flow)
    key_axis = None if batch.keys is None else 0
    return jax.vmap(one, in_axes=(0, 0, key_axis, 0), axis_name=_MEMBERS)(batch.vehicles, batch.scenarios, batch.keys,
                                                      batch.targets)


def batch_losses(gains: Gains, batch: Batch, cfg: LossConfig, gradient_window=None, outer_axes=()):
    """(B,) member losses (sums of squares of their residuals) and their soft metrics (un-jitted)."""
    r, metrics = batch_member_residuals(gains, batch, cfg, gradient_window, outer_axes)
    return jnp.sum(jnp.square(r), axis=1), metrics


def batch_residuals(theta, gmap: "GainMap", batch: Batch, cfg: LossConfig):
    """All members' residuals as one vector, scaled so that its sum of squares is the mean aggregate
    (for :class:`Batches`, the parts' vectors times sqrt(weight), one after the other)."""
    if isinstance(batch, Batches):
        return jnp.concatenate([math.sqrt(w) * batch_residuals(theta, gmap, b, batch.config(i, cfg))
                                for i, (b, w) in enumerate(zip(batch.parts, batch.weights))])
    if cfg.aggregate != "mean":
        raise ValueError(f"tuning.aggregate = {cfg.aggregate!r} is not a sum of squares: least squares "
                         "methods (lm) need aggregate = \"mean\"")
    r, _ = batch_member_residuals(gmap.gains(theta), batch, cfg)
    return (r / math.sqrt(batch.size)).ravel()


_TRACES = {"loss": 0}


def batch_loss(theta, gmap: GainMap, batch: Batch, cfg: LossConfig, gradient_window=None, outer_axes=()):
    """The aggregated loss of ``theta`` over ``batch``, and ``(member losses, SoftMetrics)``."""
    _TRACES["loss"] += 1
    if isinstance(batch, Batches):
        # the weighted sum of the parts' aggregates; member losses and metrics concatenated
        parts = [batch_losses(gmap.gains(theta), b, batch.config(i, cfg), gradient_window, outer_axes)
                 for i, b in enumerate(batch.parts)]
        total = sum(w * aggregate(lo, batch.config(i, cfg)) for i, ((lo, _), w) in
                    enumerate(zip(parts, batch.weights)))
        cat = lambda *xs: jnp.concatenate(xs)  # noqa: E731
        return total, (cat(*[lo for lo, _ in parts]), jax.tree.map(cat, *[m for _, m in parts]))
    losses, metrics = batch_losses(gmap.gains(theta), batch, cfg, gradient_window, outer_axes)
    return aggregate(losses, cfg), (losses, metrics)


def loss_trace_count() -> int:
    """How many times the tuning loss has been traced (each distinct problem shape traces once)."""
    return _TRACES["loss"]


def _residuals_and_jacobian(theta, gmap, batch, cfg):
    # forward mode over the <= 20 free log-gains: no trajectory is stored for a reverse pass
    _TRACES["loss"] += 1
    def f(th):
        r = batch_residuals(th, gmap, batch, cfg)
        return r, r  # one rollout: the residual rides along as the aux output
    jac, r = jax.jacfwd(f, has_aux=True)(theta)
    return r, jac


def jacobian_plan(batch, cfg: LossConfig):
    """What the Jacobian of ``batch``'s residuals is computed on (host side, static): per part, None
    (the exact Jacobian of every member) or ``(representatives, owner, substeps)``: the members whose
    rollouts are differentiated, the representative each member's rows are copied from, and the
    plant substeps per period of those rollouts (:attr:`LossConfig.jacobian_shared_seeds`,
    :attr:`LossConfig.jacobian_substeps`).  Members are grouped by their (case, plant) labels and
    only where their vehicle, scenario and targets are equal, so only the noise key differs."""
    if isinstance(batch, Batches):
        return tuple(jacobian_plan(b, batch.config(i, cfg)) for i, b in enumerate(batch.parts))
    if not (cfg.jacobian_shared_seeds or cfg.jacobian_substeps):
        return None
    owner, reps = [], []
    if cfg.jacobian_shared_seeds:
        shared = [np.asarray(x) for x in jax.tree.leaves((batch.vehicles, batch.scenarios, batch.targets))]
        first = {}
        for i, (case, plant, _) in enumerate(batch.labels):
            j = first.get((case, plant))
            if j is not None and all(np.array_equal(x[i], x[j], equal_nan=True) for x in shared):
                owner.append(reps.index(j))
                continue
            first.setdefault((case, plant), i)
            owner.append(len(reps))
            reps.append(i)
    else:
        reps, owner = list(range(batch.size)), list(range(batch.size))
    substeps = cfg.jacobian_substeps or batch.scenarios.substeps
    if cfg.jacobian_substeps:
        from .integrator import RK4_STABLE
        period = np.asarray(batch.scenarios.dt) * batch.scenarios.substeps
        tau = np.asarray(batch.vehicles.pumps.time_constant)
        if np.any(period / substeps > RK4_STABLE * tau):
            raise ValueError(f"tuning.jacobian_substeps = {substeps}: a {float(np.max(period)) / substeps:g} s RK4 "
                             f"step is beyond the pump lag's stability limit ({RK4_STABLE:g} x "
                             f"{float(np.min(tau)):g} s)")
    return tuple(reps), tuple(owner), int(substeps)


def lm_default_config(cfg: LossConfig, batch) -> LossConfig:
    """``cfg`` with the Jacobian's rollouts at :data:`LM_JACOBIAN_SUBSTEPS` substeps per period, or at the
    fewest the pump lag's RK4 limit allows on every member (``cfg`` itself where that is the scenario's own)."""
    from .integrator import RK4_STABLE
    parts = batch.parts if isinstance(batch, Batches) else (batch,)
    need = LM_JACOBIAN_SUBSTEPS
    for b in parts:
        period = float(np.max(np.asarray(b.scenarios.dt))) * b.scenarios.substeps
        tau = float(np.min(np.asarray(b.vehicles.pumps.time_constant)))
        need = max(need, math.ceil(period / (RK4_STABLE * tau) - 1e-9))
    if need >= min(b.scenarios.substeps for b in parts):
        return cfg
    return dataclasses.replace(cfg, jacobian_substeps=need)


def _plan_batch(batch: Batch, plan) -> Batch:
    # the representatives' members, their scenarios at the plan's substeps (the control period kept)
    reps, _, substeps = plan
    idx = np.asarray(reps)
    take = lambda x: x[idx]  # noqa: E731
    scen = jax.tree.map(take, batch.scenarios)
    if substeps != scen.substeps:
        scen = dataclasses.replace(scen, dt=scen.dt * (scen.substeps / substeps), substeps=substeps)
    return Batch(vehicles=jax.tree.map(take, batch.vehicles), scenarios=scen,
                 keys=None if batch.keys is None else batch.keys[idx], targets=jax.tree.map(take, batch.targets),
                 labels=tuple(batch.labels[i] for i in reps))


def _planned_jacobian(theta, gmap, batch, cfg, plan):
    """The residuals of every member (exact) and the Jacobian ``plan`` (:func:`jacobian_plan`) makes."""
    if isinstance(batch, Batches):
        parts = [_planned_jacobian(theta, gmap, b, batch.config(i, cfg), p)
                 for i, (b, p) in enumerate(zip(batch.parts, plan))]
        return tuple(jnp.concatenate([math.sqrt(w) * x[k] for x, w in zip(parts, batch.weights)])
                     for k in (0, 1))
    if plan is None:
        return _residuals_and_jacobian(theta, gmap, batch, cfg)
    sub = _plan_batch(batch, plan)
    n = math.sqrt(batch.size)

    def f(th):  # the representatives' residuals, scaled as the whole batch's (batch_residuals)
        return batch_member_residuals(gmap.gains(th), sub, cfg)[0] / n
    jac = jax.jacfwd(f)(theta)  # (representatives, R, n)
    jac = jac[np.asarray(plan[1])]
    return batch_residuals(theta, gmap, batch, cfg), jac.reshape(-1, jac.shape[-1])


def _residuals_and_jvps(theta, tangents, gmap, batch, cfg):
    # the residuals and their directional derivatives along the rows of tangents (k, n): (R,), (k, R);
    # jacfwd is this with the identity, and k < n measures how the cost grows with the tangents
    def f(th):
        return batch_residuals(th, gmap, batch, cfg)
    return jax.vmap(lambda t: jax.jvp(f, (theta,), (t,)), out_axes=(None, 0))(tangents)


_SPLIT = "host_devices"


def _split_over_devices(fn, rows, args, n_devices):
    """``fn(rows_part, *args)`` on ``n_devices`` XLA devices, ``rows`` split along axis 0 (padded
    with copies of the last row), the results' axis 0 concatenated and the padding dropped.

    The devices run in parallel (on XLA:CPU one per core with
    ``--xla_force_host_platform_device_count``); ``args`` are replicated."""
    from jax.sharding import Mesh, PartitionSpec as P
    n = rows.shape[0]
    per = -(-n // n_devices)
    padded = jnp.concatenate([rows, jnp.repeat(rows[-1:], per * n_devices - n, axis=0)])
    mesh = Mesh(np.array(jax.devices()[:n_devices]), (_SPLIT,))
    dyn, static = eqx.partition(args, eqx.is_array)

    def body(part, dyn):
        out = fn(part[0], *eqx.combine(dyn, static))  # the local block: (1, per, ...)
        return jax.tree.map(lambda x: x[None], out)  # a leading device axis for every output

    out = jax.shard_map(body, mesh=mesh, in_specs=(P(_SPLIT), P()), out_specs=P(_SPLIT),
                        check_vma=False)(padded.reshape(n_devices, per, *rows.shape[1:]), dyn)
    return out


def _residuals_and_jacobian_split(theta, gmap, batch, cfg, n_devices):
    # the tangents split over the devices; each device pays the primal once more (jvp: primal and tangents)
    _TRACES["loss"] += 1
    eye = jnp.eye(theta.shape[0], dtype=theta.dtype)
    r, jt = _split_over_devices(lambda tans, th, gm, b: _residuals_and_jvps(th, tans, gm, b, cfg),
                                eye, (theta, gmap, batch), n_devices)
    return r[0], jt.reshape(-1, jt.shape[-1])[:theta.shape[0]].T


def _population_split(thetas, gmap, batch, cfg, n_devices):
    # each device decides the wall skip over its own part of the population: same values (the skipped
    # smooth contact is below 1e-15 N) and no collective between the devices
    out = _split_over_devices(lambda part, gm, b: _population(part, gm, b, cfg), thetas, (gmap, batch),
                              n_devices)
    return out.reshape(-1)[:thetas.shape[0]]


_POPULATION = "population"


def _population(thetas, gmap, batch, cfg):
    # the wall skip reduces over the population too: reduced over the members only, it would be a select
    return jax.vmap(lambda th: batch_loss(th, gmap, batch, cfg, outer_axes=(_POPULATION,))[0],
                    axis_name=_POPULATION)(thetas)


@functools.cache
def _jitted(options: tuple):
    # cached per option set (module level), so repeated tunes of the same shapes reuse one compilation
    kw = {"compiler_options": dict(options)} if options else {}
    return {"jacobian": eqx.filter_jit(_residuals_and_jacobian, **kw),
            "planned_jacobian": eqx.filter_jit(_planned_jacobian, **kw),
            "residuals": eqx.filter_jit(batch_residuals, **kw),
            "loss_and_grad": eqx.filter_jit(jax.value_and_grad(batch_loss, has_aux=True), **kw),
            "population": eqx.filter_jit(_population, **kw),
            "jvps": eqx.filter_jit(_residuals_and_jvps, **kw),
            "jacobian_split": eqx.filter_jit(_residuals_and_jacobian_split, **kw),
            "population_split": eqx.filter_jit(_population_split, **kw)}


def _options(cfg: LossConfig) -> tuple:
    # chosen at the call, not at import (they read XLA_FLAGS and the backend); the caller's cfg decides
    return batch_options_key(cfg.compiler_options)


def _n_devices(cfg: LossConfig) -> int:
    return min(cfg.host_devices, jax.device_count())


def _lm_jacobian(theta, gmap, batch, cfg):
    plan = jacobian_plan(batch, cfg)
    if plan is not None and (not isinstance(batch, Batches) or any(p is not None for p in plan)):
        if _n_devices(cfg) > 1:
            raise ValueError("tuning: the shared-seed or coarse Jacobian runs on one device (host_devices = 1)")
        return _jitted(_options(cfg))["planned_jacobian"](theta, gmap, batch, cfg, plan)
    n = _n_devices(cfg)
    if n > 1:
        return _jitted(_options(cfg))["jacobian_split"](theta, gmap, batch, cfg, n)
    return _jitted(_options(cfg))["jacobian"](theta, gmap, batch, cfg)


def _value_config(cfg: LossConfig) -> LossConfig:
    # the Jacobian's options do not touch a value or a gradient: one compiled program for all of them
    return dataclasses.replace(cfg, jacobian_shared_seeds=False, jacobian_substeps=0)


def _lm_residuals(theta, gmap, batch, cfg):
    return _jitted(_options(cfg))["residuals"](theta, gmap, batch, _value_config(cfg))


def _loss_and_grad(theta, gmap, batch, cfg, gradient_window=None):
    return _jitted(_options(cfg))["loss_and_grad"](theta, gmap, batch, _value_config(cfg), gradient_window)


def _population_loss(thetas, gmap, batch, cfg):
    cfg = _value_config(cfg)
    n = _n_devices(cfg)
    if n > 1:
        return _jitted(_options(cfg))["population_split"](thetas, gmap, batch, cfg, n)
    return _jitted(_options(cfg))["population"](thetas, gmap, batch, cfg)


# ---------------------------------------------------------------- verification (hard logic)

class HardReport(typing.NamedTuple):
    """Hard-logic metrics of every batch member, numpy (B, 5) arrays; NaN = not defined (no step, never settled)."""

    overshoot_pct: np.ndarray
    settling_time_s: np.ndarray
    """Settling time in each member's own band (``settling_band_pct``)."""
    rise_time_s: np.ndarray
    min_clearance_m: np.ndarray
    wall_contact: np.ndarray
    meets: np.ndarray
    """(B,) the member meets all its targets."""
    labels: tuple
    settling_band_pct: np.ndarray = None
    """(B, 5) the band each settling time was measured in [% of the step]."""
    pump_activity_pct: np.ndarray = None
    """(B, 7) RMS change of each pump's flow per control period over the last PUMP_WINDOW_S [% of full flow]."""
    targets: object = None
    """The members' :class:`Targets` (numpy leaves), for printing each figure beside its target."""

    @property
    def all_met(self) -> bool:
        return bool(np.all(self.meets))

    def excess(self) -> float:
        """How far the members are from their targets: sum of relative excesses (0 when all are met).

        Overshoot above target / max(target, 1 %), settling and rise time above
        target / target (never settled counts as twice the target), contact 1.
        Orders hard reports with the same number of members meeting.
        """
        t = self.targets
        tot = 0.0
        for val, targ, floor, never in ((self.overshoot_pct, t.overshoot_pct, 1.0, 0.0),
                                        (self.settling_time_s, t.settling_time_s, 0.0, 2.0),
                                        (self.rise_time_s, t.rise_time_s, 0.0, 2.0)):
            targ = np.asarray(targ, np.float64)
            has = np.isfinite(targ) & np.isfinite(self.overshoot_pct)  # stepped axes with a target
            v = np.where(np.isnan(val), never * np.where(np.isfinite(targ), targ, 0.0), val)
            over = np.where(has, np.maximum(v - np.where(has, targ, 0.0), 0.0)
                            / np.maximum(np.where(has, targ, 1.0), floor if floor else 1e-9), 0.0)
            tot += float(np.sum(over))
        return tot + float(np.sum(self.wall_contact))

    def score(self) -> tuple:
        """Larger is better: (members meeting, -excess)."""
        return (int(np.sum(self.meets)), -self.excess())


def pump_activity(t, pump_flows, max_flow, window_s: float = PUMP_WINDOW_S):
    """(7,) RMS change of each pump's flow per control period over the last ``window_s`` [% of full flow]."""
    last = t[1:] >= t[-1] - window_s + 1e-9
    dq = jnp.diff(pump_flows, axis=0) / max_flow
    n = jnp.maximum(jnp.sum(last), 1)
    return 100.0 * jnp.sqrt(jnp.sum(jnp.where(last[:, None], jnp.square(dq), 0.0), axis=0) / n)


def _hard_members(gains, vehicles, scenarios, keys, bands, vectorised=False, skip_far=False):
    def one(v, s, k, band):
        traj = rollout(v, gains, s, key=k, vectorised=vectorised, skip_far=skip_far,
                       batch_axis=_MEMBERS if skip_far else None)
        y = axis_signals(traj)
        # yaw is measured against the heading the controller turns to (the short way, evaluate.step_final)
        y0 = y[0]
        yf = step_finals(y0, traj.setpoint[-1])
        info = jax.vmap(lambda yk, a, b, bd: step_info(traj.t, yk, a, b, settling_threshold=bd),
                        in_axes=(1, 0, 0, 0))(y, y0, yf, band / 100.0)
        stepped = jnp.abs(yf - y0) > STEP_TOL
        finite = jnp.all(jnp.isfinite(traj.eta)) & jnp.all(jnp.isfinite(traj.nu))
        activity = pump_activity(traj.t, traj.pump_flows, v.pumps.max_flow)
        return info, stepped, jnp.min(traj.wall_clearance), finite, activity
    key_axis = None if keys is None else 0
    return jax.vmap(one, in_axes=(0, 0, key_axis, 0), axis_name=_MEMBERS)(vehicles, scenarios, keys, bands)


@functools.cache
def _hard_jitted(options: tuple):
    kw = {"compiler_options": dict(options)} if options else {}
    return eqx.filter_jit(_hard_members, **kw)


def _hard_batch(gains, vehicles, scenarios, keys, bands, vectorised=False, skip_far=False, options=False):
    return _hard_jitted(batch_options_key(options))(gains, vehicles, scenarios, keys, bands, vectorised, skip_far)


def verify(gains: Gains, batch: Batch, *, vectorised: bool | None = None, skip_far: bool = False,
           compiler_options: bool = False) -> HardReport:
    """Run the batch on its own (hard, quantised) scenarios and check every target with step_info.

    Settling times are measured in each member's ``settling_band_pct``.
    ``vectorised`` picks the plant layout (default: the batched one from 512 members up).
    ``skip_far`` skips the wall contact in control periods where no member can reach the wall
    (with the hard contact its force is exactly zero there); ``compiler_options`` compiles with
    :func:`jaxauv._util.batch_compiler_options`.  Both are speed settings only.
    """
    if isinstance(batch, Batches):
        reps = [verify(gains, b, vectorised=vectorised, skip_far=skip_far, compiler_options=compiler_options)
                for b in batch.parts]
        cat = lambda *xs: np.concatenate([np.asarray(x) for x in xs])  # noqa: E731
        # by field name, so that a field added to HardReport cannot be joined to the wrong one
        joined = {k: cat(*[getattr(r, k) for r in reps]) for k in HardReport._fields
                  if k not in ("labels", "targets")}
        return HardReport(**joined, labels=batch.labels, targets=jax.tree.map(cat, *[r.targets for r in reps]))
    vec = batch.size >= 512 if vectorised is None else vectorised
    info, stepped, clearance, finite, activity = jax.device_get(
        _hard_batch(gains, batch.vehicles, batch.scenarios, batch.keys, batch.targets.settling_band_pct, vec,
                    skip_far, compiler_options))
    t = jax.device_get(batch.targets)
    stepped = np.asarray(stepped)
    nan = np.nan
    os_ = np.where(stepped, info.overshoot, nan)
    ts = np.where(stepped, info.settling_time, nan)
    tr = np.where(stepped, info.rise_time, nan)
    ok_os = ~stepped | ~np.isfinite(t.overshoot_pct) | (os_ <= t.overshoot_pct)
    # never settled / never rose is NaN: it fails any finite target
    ok_ts = ~stepped | ~np.isfinite(t.settling_time_s) | (np.nan_to_num(ts, nan=np.inf) <= t.settling_time_s)
    ok_tr = ~stepped | ~np.isfinite(t.rise_time_s) | (np.nan_to_num(tr, nan=np.inf) <= t.rise_time_s)
    clearance = np.asarray(clearance, np.float64)
    contact = clearance <= 0.0
    meets = (np.all(ok_os & ok_ts & ok_tr, axis=1) & ~contact & (clearance >= np.asarray(t.min_clearance_m))
             & np.asarray(finite))
    return HardReport(overshoot_pct=os_, settling_time_s=ts, rise_time_s=tr, min_clearance_m=clearance,
                      wall_contact=contact, meets=meets, labels=batch.labels,
                      settling_band_pct=np.asarray(t.settling_band_pct, np.float64),
                      pump_activity_pct=np.asarray(activity, np.float64), targets=t)


# ---------------------------------------------------------------- the optimiser

@dataclasses.dataclass
class TuneResult:
    theta: np.ndarray
    gains: Gains
    history: list
    """One dict per step: step, loss, accepted, seconds, rollouts."""
    report: HardReport | None
    """Hard-logic verification of the returned gains."""
    reached: dict | None
    """{step, seconds, rollouts} when the hard check first met every target, else None."""
    start_report: HardReport | None = None
    """Hard-logic verification of the starting gains."""
    improved: bool = True
    """Whether the returned gains verified better than the start (False: the start is returned)."""
    method: str = "adam"


CHECK_OPTIONS = {"skip_far": True}
"""How the tuners' hard checks call :func:`verify` (speed settings only, the same report): skipping
the wall contact far from the wall cut a check of the 6-member tune_compare batch from 52 to 32 ms."""


class BestKept:
    """The best hard-verified parameters seen, starting with the start's (a tuner never returns worse).

    "Better" is :meth:`HardReport.score`: more members meeting their targets,
    then a smaller total excess over the targets.
    """

    def __init__(self, gmap: GainMap, verify_batch: Batch, theta0):
        self.gmap, self.batch = gmap, verify_batch
        self.theta0 = np.asarray(theta0)
        # the start is gmap.base itself: hand those back bit for bit, not through exp(log(.))
        self.start_is_base = bool(np.array_equal(self.theta0, np.asarray(gmap.theta0())))
        self.start = self.report = verify(gmap.gains(jnp.asarray(theta0, gmap.base.P.dtype)), verify_batch,
                                          **CHECK_OPTIONS)
        self.theta = self.theta0
        self.checks = 1

    def check(self, theta) -> HardReport:
        rep = verify(self.gmap.gains(jnp.asarray(theta, self.gmap.base.P.dtype)), self.batch, **CHECK_OPTIONS)
        self.checks += 1
        if rep.score() > self.report.score():
            self.theta, self.report = np.asarray(theta), rep
        return rep

    @property
    def improved(self) -> bool:
        return self.report is not self.start


def _finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree))


def adam_with_clipping(learning_rate: float, clip_norm: float = 1.0):
    """Adam after global-norm clipping, learning rate scalable at run time (the NaN guard halves it)."""
    return optax.inject_hyperparams(
        lambda learning_rate: optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(learning_rate))
    )(learning_rate=learning_rate)


def optimise(value_and_grad, theta0, *, steps: int, learning_rate: float = 0.05, clip_norm: float = 1.0,
             check=None, check_every: int = 10, stop_at_target: bool = False, rollouts_per_step: int = 1,
             rollouts_per_check: int = 0, checkpoint: str | None = None, checkpoint_every: int = 10,
             resume: bool = False, progress=None, max_seconds: float | None = None):
    """The optimiser loop: clipped Adam on ``value_and_grad(theta) -> ((loss, aux), grad)``.

    NaN guard: a step whose loss or gradient is not finite is rejected (the
    previous parameters and optimiser state are restored) and the learning
    rate halved; nothing non-finite is kept or written.  Every ``check_every``
    steps ``check(theta) -> bool`` (the hard-logic verification) runs on the
    last good parameters; the first success is recorded (and ends the run if
    ``stop_at_target``).  ``checkpoint`` is written atomically every
    ``checkpoint_every`` steps; ``resume`` continues from it.
    ``progress(step, loss, aux, lr)`` runs after every step; ``max_seconds``
    ends the run after that much wall time.

    Returns ``(theta, history, reached)``: ``theta`` is the first parameters
    that passed ``check`` if any did, else the lowest-loss ones.
    """
    opt = adam_with_clipping(learning_rate, clip_norm)
    theta = jnp.asarray(theta0)
    state = opt.init(theta)
    start, history, reached, clock0 = 0, [], None, 0.0
    if resume and checkpoint is not None:
        loaded = load_checkpoint(checkpoint, theta, state)
        if loaded is not None:
            theta, state, start, history, reached, clock0 = loaded
    best = (np.inf, np.asarray(theta))
    for h in history:
        if h["accepted"] and h["loss"] < best[0]:
            best = (h["loss"], np.asarray(h["theta"]))
    good = (theta, state)
    rollouts = history[-1]["rollouts"] if history else 0
    t0 = time.perf_counter() - clock0
    for step in range(start, steps):
        if (reached is not None and stop_at_target) or (max_seconds is not None
                                                         and time.perf_counter() - t0 > max_seconds):
            break
        # what a checkpoint taken after an accepted step holds: the state before it (resuming redoes it)
        resume_point = (theta, state, reached)
        (loss, aux), grad = value_and_grad(theta)
        rollouts += rollouts_per_step
        accepted = _finite(loss) and _finite(grad)
        if not accepted:
            theta, state = good
            state.hyperparams["learning_rate"] = state.hyperparams["learning_rate"] * 0.5
        else:
            loss = float(loss)
            if loss < best[0]:
                best = (loss, np.asarray(theta))
            good = (theta, state)
            updates, state = opt.update(grad, state, theta)
            theta = optax.apply_updates(theta, updates)
        entry = {"step": step, "loss": loss if accepted else None, "accepted": accepted,
                 "theta": np.asarray(good[0]).tolist(), "seconds": time.perf_counter() - t0,
                 "rollouts": rollouts, "learning_rate": float(state.hyperparams["learning_rate"])}
        if check is not None and reached is None and (step + 1) % check_every == 0:
            ok = check(good[0])
            rollouts += rollouts_per_check
            entry["rollouts"] = rollouts
            if ok:
                reached = {"step": step, "seconds": time.perf_counter() - t0, "rollouts": rollouts,
                           "theta": np.asarray(good[0]).tolist()}
        history.append(entry)
        if progress is not None:
            progress(step, entry["loss"], aux, entry["learning_rate"])
        if checkpoint is not None and ((step + 1) % checkpoint_every == 0 or step + 1 == steps):
            # only parameters whose loss was seen finite are written: after an accepted step, the
            # start of this step (resuming redoes it); after a rejected one, the restored state
            if accepted:
                th, st, rch = resume_point
                save_checkpoint(checkpoint, th, st, step, history[:-1], rch, time.perf_counter() - t0)
            else:
                save_checkpoint(checkpoint, theta, state, step + 1, history, reached, time.perf_counter() - t0)
    final = np.asarray(reached["theta"]) if reached is not None else best[1]
    return final, history, reached


def tune(gmap: GainMap, train: Batch, cfg: LossConfig, *, steps: int, learning_rate: float = 0.05,
         clip_norm: float = 1.0, verify_batch: Batch | None = None, check_every: int = 10,
         stop_at_target: bool = False, gradient_window: int | None = None, checkpoint: str | None = None,
         checkpoint_every: int = 10, resume: bool = False, progress=None, theta0=None,
         max_seconds: float | None = None) -> TuneResult:
    """Minimise the surrogate loss over ``train``; verify on ``verify_batch`` (see :func:`optimise`).

    ``progress`` receives the batch's :class:`SoftMetrics` as its ``aux``.
    With ``verify_batch``, returns the best hard-verified gains seen
    (:class:`BestKept`: the start's if nothing beat them), with their hard
    report; without, the first that met the check or the lowest-loss ones.
    """
    dtype = gmap.base.P.dtype

    def value_and_grad(theta):
        (loss, (_, metrics)), grad = _loss_and_grad(theta, gmap, train, cfg, gradient_window)
        return (loss, metrics), grad

    start = gmap.theta0() if theta0 is None else jnp.asarray(theta0, dtype)
    kept = None if verify_batch is None else BestKept(gmap, verify_batch, start)

    def check(theta):
        return kept.check(theta).all_met

    final, history, reached = optimise(
        value_and_grad, start, steps=steps,
        learning_rate=learning_rate, clip_norm=clip_norm, check=None if verify_batch is None else check,
        check_every=check_every, stop_at_target=stop_at_target, rollouts_per_step=train.size,
        rollouts_per_check=0 if verify_batch is None else verify_batch.size, checkpoint=checkpoint,
        checkpoint_every=checkpoint_every, resume=resume, progress=progress, max_seconds=max_seconds)
    return _result(gmap, final, history, reached, kept, "adam")


def _result(gmap: GainMap, theta, history, reached, kept: BestKept | None, method: str) -> TuneResult:
    """The result: with a hard check, the best hard-verified parameters (the last ones checked too)."""
    if kept is None:
        gains = gmap.gains(jnp.asarray(theta, gmap.base.P.dtype))
        return TuneResult(theta=np.asarray(theta), gains=gains, history=history, report=None, reached=reached,
                          method=method)
    kept.check(theta)
    gains = (gmap.base if not kept.improved and kept.start_is_base
             else gmap.gains(jnp.asarray(kept.theta, gmap.base.P.dtype)))
    return TuneResult(theta=kept.theta, gains=gains, history=history, report=kept.report, reached=reached,
                      start_report=kept.start, improved=kept.improved, method=method)


# ---------------------------------------------------------------- checkpoints

def save_checkpoint(path, theta, opt_state, step, history, reached, seconds) -> None:
    """Parameters, optimiser state and history in one ``.npz``, written atomically."""
    import io as _io
    import json

    from ._atomic import atomic_write

    leaves = jax.tree.leaves(opt_state)
    buf = _io.BytesIO()
    meta = json.dumps({"step": step, "history": history, "reached": reached, "seconds": seconds})
    np.savez(buf, theta=np.asarray(theta), meta=np.frombuffer(meta.encode(), np.uint8),
             **{f"opt_{i}": np.asarray(x) for i, x in enumerate(leaves)})
    atomic_write(path, buf.getvalue())


def load_checkpoint(path, theta_like, state_like):
    """``(theta, opt_state, step, history, reached, seconds)`` or None if ``path`` does not exist.

    Raises ValueError if the checkpoint belongs to a different problem (other
    number of free gains or optimiser state).
    """
    import json
    import os

    if not os.path.exists(path):
        return None
    with np.load(path) as f:
        theta = f["theta"]
        meta = json.loads(bytes(f["meta"]).decode())
        leaves_like, treedef = jax.tree.flatten(state_like)
        if theta.shape != np.shape(theta_like) or len([k for k in f.files if k.startswith("opt_")]) != len(leaves_like):
            raise ValueError(f"{path}: checkpoint is for a different tuning problem "
                             f"({theta.shape[0]} free gains, this one has {np.shape(theta_like)[0]})")
        leaves = [jnp.asarray(f[f"opt_{i}"], jnp.asarray(x).dtype) for i, x in enumerate(leaves_like)]
    state = jax.tree.unflatten(treedef, leaves)
    return (jnp.asarray(theta, jnp.asarray(theta_like).dtype), state, meta["step"], meta["history"],
            meta["reached"], meta["seconds"])


# ---------------------------------------------------------------- Levenberg-Marquardt

def lm_tune_options(**overrides):
    """:func:`lm_tune`'s Levenberg-Marquardt options (:class:`jaxauv.lm.LMOptions`), with ``overrides``:
    damping 0.1 at the start and Nielsen's rule after an accepted step (docs/model.md §13), ftol 1e-3."""
    from .lm import LMOptions

    return dataclasses.replace(LMOptions(ftol=1e-3, damping0=0.1, ratio_damping=True), **overrides)


def lm_tune(gmap: GainMap, train: Batch, cfg: LossConfig, *, steps: int, verify_batch: Batch | None = None,
            check_every: int = 1, stop_at_target: bool = False, theta0=None, max_seconds: float | None = None,
            options=None, progress=None) -> TuneResult:
    """Levenberg-Marquardt (:mod:`jaxauv.lm`) on the members' residuals, Jacobian by ``jax.jacfwd``.

    A Jacobian is one compiled call for the residuals and their Jacobian
    with respect to the free log-gains (forward mode, stores no trajectory),
    a trial step one forward call; between Jacobians, Broyden updates
    (:class:`jaxauv.lm.LMOptions`) stand in for them.  ``steps`` counts accepted steps;
    every ``check_every`` of them the current gains are verified on the hard
    logic and the best kept (:class:`BestKept`).  Needs ``aggregate = "mean"``.
    ``progress(step, cost, None, damping)`` runs after every accepted step.
    """
    from .lm import LMOptions, levenberg_marquardt

    dtype = gmap.base.P.dtype
    x0 = np.asarray(gmap.theta0() if theta0 is None else theta0, np.float64)
    kept = None if verify_batch is None else BestKept(gmap, verify_batch, x0)
    counts = {"rollouts": 0, "jacobians": 0}
    # forward-rollout equivalents are measured by the caller; here a Jacobian counts its members once per
    # tangent plus the primal, a trial once per member
    per_jac = train.size * (gmap.size + 1)

    def rj(x):
        counts["rollouts"] += per_jac
        counts["jacobians"] += 1
        r, jac = _lm_jacobian(jnp.asarray(x, dtype), gmap, train, cfg)
        return jax.device_get((r, jac))

    def res(x):
        counts["rollouts"] += train.size
        return jax.device_get(_lm_residuals(jnp.asarray(x, dtype), gmap, train, cfg))

    history, state = [], {"reached": None}
    t0 = time.perf_counter()

    def callback(step, x, cost):
        entry = {"step": step, "loss": cost, "accepted": True, "theta": np.asarray(x).tolist(),
                 "seconds": time.perf_counter() - t0, "rollouts": counts["rollouts"],
                 "jacobians": counts["jacobians"]}
        if kept is not None and state["reached"] is None and step > 0 and step % check_every == 0:
            rep = kept.check(x)
            counts["rollouts"] += verify_batch.size
            entry["rollouts"] = counts["rollouts"]
            if rep.all_met:
                state["reached"] = {"step": step, "seconds": time.perf_counter() - t0,
                                    "rollouts": counts["rollouts"], "theta": np.asarray(x).tolist()}
        history.append(entry)
        if progress is not None and step > 0:
            progress(step - 1, cost, None, float("nan"))
        return bool(stop_at_target and state["reached"] is not None)

    # stop once an accepted step gains less than 0.1 %: past that LM only polishes the smooth surrogate;
    # damping 0.1 and Nielsen's ratio rule: the fewest Jacobians to target measured (docs/model.md, "LM, measured")
    options = options or lm_tune_options()
    out = levenberg_marquardt(rj, res, x0, max_iterations=steps, options=options,
                              callback=callback, max_seconds=max_seconds)
    for h in history:
        h["stopped"] = None
    if history:
        history[-1]["stopped"] = out.stopped
    return _result(gmap, out.x, history, state["reached"], kept, "lm")


# ---------------------------------------------------------------- gradient-free baseline

def cma_tune(gmap: GainMap, train: Batch, cfg: LossConfig, *, max_evaluations: int, sigma0: float = 0.5,
             popsize: int | None = None, verify_batch: Batch | None = None, check_every: int = 1,
             stop_at_target: bool = False, seed: int = 0, theta0=None,
             max_seconds: float | None = None) -> TuneResult:
    """CMA-ES (the ``cma`` package) on the same loss, each generation one vmapped call over its population.

    Same parameterisation, batch and hard check as :func:`tune`: only the
    search differs.  ``check_every`` counts generations.
    """
    import cma

    def pop_loss(thetas):
        return _population_loss(thetas, gmap, train, cfg)
    x0 = np.asarray(gmap.theta0() if theta0 is None else theta0, np.float64)
    opts = {"seed": seed + 1, "verbose": -9, "maxfevals": max_evaluations}
    if popsize is not None:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(x0, sigma0, opts)
    history, reached, rollouts, gen = [], None, 0, 0
    best = (np.inf, x0)
    dtype = gmap.base.P.dtype
    kept = None if verify_batch is None else BestKept(gmap, verify_batch, x0)
    t0 = time.perf_counter()
    while not es.stop() and (max_seconds is None or time.perf_counter() - t0 < max_seconds):
        xs = es.ask()
        vals = np.asarray(pop_loss(jnp.asarray(np.stack(xs), dtype)), np.float64)
        rollouts += len(xs) * train.size
        vals = np.where(np.isfinite(vals), vals, 1e30)  # a diverged candidate is simply bad
        es.tell(xs, vals.tolist())
        i = int(np.argmin(vals))
        if vals[i] < best[0]:
            best = (float(vals[i]), np.asarray(xs[i]))
        gen += 1
        entry = {"step": gen, "loss": float(vals[i]), "accepted": True, "theta": best[1].tolist(),
                 "seconds": time.perf_counter() - t0, "rollouts": rollouts}
        if verify_batch is not None and reached is None and gen % check_every == 0:
            rep = kept.check(best[1])
            rollouts += verify_batch.size
            entry["rollouts"] = rollouts
            if rep.all_met:
                reached = {"step": gen, "seconds": time.perf_counter() - t0, "rollouts": rollouts,
                           "theta": best[1].tolist()}
        history.append(entry)
        if reached is not None and stop_at_target:
            break
    return _result(gmap, best[1], history, reached, kept, "cma")


def problem_from_spec(spec, gains: Gains):
    """``(gain map, training batch, verification batch)`` for a parsed tuning file (:func:`jaxauv.io.load_tuning`).

    The verification batch is the file's scenarios as they are (hard logic,
    quantised sensors, full duration); the training batch is the same members
    through :func:`for_gradients` over ``[tuning] horizon_s``.  Off-nominal
    plants get :meth:`Targets.relaxed` targets.
    """
    period = float(np.asarray(spec.scenario.control_period))
    gmap = GainMap.for_axes(gains, spec.axes, period)

    def relaxed(targ, p):
        return targ if p == 0 else targ.relaxed(spec.robust_settle_factor, spec.robust_overshoot_pct)

    verify_batch = make_batch(spec.cases, spec.plants, spec.seeds, relaxed=relaxed)
    train = make_batch([(n, for_gradients(s, horizon_ticks=spec.horizon_ticks), t) for n, s, t in spec.cases],
                       spec.plants, spec.seeds, relaxed=relaxed)
    return gmap, train, verify_batch
