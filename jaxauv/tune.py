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
import math
import time
import typing

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._util import as_float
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

    @classmethod
    def from_dict(cls, table: dict, min_clearance_m: float = 0.0, dtype=None) -> "Targets":
        """From ``{axis: {"overshoot_pct":.., "settling_time_s":.., "rise_time_s":..}}`` (any subset)."""
        cols = {k: np.full(len(AXES), np.inf) for k in ("overshoot_pct", "settling_time_s", "rise_time_s")}
        for axis, body in table.items():
            for k, v in body.items():
                cols[k][AXES.index(axis)] = float(v)
        return cls(**{k: as_float(v, dtype) for k, v in cols.items()},
                   min_clearance_m=as_float(min_clearance_m, dtype))

    def relaxed(self, settle_factor: float, overshoot_pct: float) -> "Targets":
        """Robustness targets: settle times times ``settle_factor``, overshoot at most ``overshoot_pct``
        wherever the axis has a target at all."""
        has = jnp.isfinite(self.settling_time_s) | jnp.isfinite(self.overshoot_pct)
        return Targets(overshoot_pct=jnp.where(has, overshoot_pct, jnp.inf).astype(self.overshoot_pct.dtype),
                       settling_time_s=self.settling_time_s * settle_factor,
                       rise_time_s=self.rise_time_s * settle_factor, min_clearance_m=self.min_clearance_m)


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Shape of the tuning loss (plain floats; see docs/model.md "Tuning")."""

    width: float = 1e-3
    """Smoothing of the metric surrogates [fraction of the step]."""
    margin: float = 0.85
    """The loss aims at ``margin * target`` so the hard verification has room [-]."""
    effort_weight: float = 0.01
    """Weight of the mean squared PID output [-]."""
    tracking_weight: float = 0.05
    """Weight of the mean |error| / |step| of stepped axes (dense gradient where hinges are flat) [-]."""
    wall_weight: float = 10.0
    """Weight of the wall-clearance hinge [-]."""
    hold_weight: float = 0.01
    """Weight of the mean |error| / HOLD_SCALE of the axes a case does not step (they must stay put) [-]."""
    aggregate: str = "mean"
    """How batch members combine: mean | cvar | max."""
    vectorised: bool = False
    """Plant layout of the rollouts (:func:`jaxauv.simulate.rollout`).  The batched layout pays
    at thousands of members; for tuning batches of 6-90 the per-vehicle one is faster: a gradient
    of 30 members 0.40 s against 0.77 s, a forward population of 60 0.14 s against 0.33 s."""
    cvar_alpha: float = 0.2
    """Fraction of worst members CVaR averages [-]."""

    def __post_init__(self):
        if self.aggregate not in ("mean", "cvar", "max"):
            raise ValueError(f"tuning.aggregate must be mean, cvar or max, got {self.aggregate!r}")
        if not 0 < self.cvar_alpha <= 1:
            raise ValueError(f"tuning.cvar_alpha must lie in (0, 1], got {self.cvar_alpha}")
        if not 0 < self.margin <= 1:
            raise ValueError(f"tuning.margin must lie in (0, 1], got {self.margin}")
        if not self.width > 0:
            raise ValueError(f"tuning.width must be > 0, got {self.width}")


def axis_signals(traj) -> jax.Array:
    """(N, 5) the true plant signal each axis regulates (u, y, z, theta, psi)."""
    return jnp.stack([getattr(traj, f)[:, i] for f, i in AXIS_STATE], axis=-1)


class SoftMetrics(typing.NamedTuple):
    overshoot_pct: jax.Array
    settling_time_s: jax.Array
    rise_time_s: jax.Array
    min_clearance_m: jax.Array
    effort: jax.Array


def _hinge(value, target, scale):
    # squared hinge, relative to the target; no target (inf) gives exactly 0
    has = jnp.isfinite(target)
    excess = jnp.maximum(value - jnp.where(has, target, 0.0), 0.0) / scale
    return jnp.where(has, jnp.square(excess), 0.0)


def case_loss(traj, targets: Targets, cfg: LossConfig):
    """Loss of one rollout against its targets, and the soft metrics it saw."""
    y = axis_signals(traj)
    y0, yf = y[0], traj.setpoint[-1]
    stepped = jnp.abs(yf - y0) > STEP_TOL
    soft = jax.vmap(lambda yk, a, b: soft_step_info(traj.t, yk, a, b, width=cfg.width),
                    in_axes=(1, 0, 0))(y, y0, yf)
    m = cfg.margin
    pen = (_hinge(soft.overshoot, m * targets.overshoot_pct, jnp.maximum(targets.overshoot_pct, 1.0))
           + _hinge(soft.settling_time, m * targets.settling_time_s, targets.settling_time_s)
           + _hinge(soft.rise_time, m * targets.rise_time_s, targets.rise_time_s))
    step = jnp.where(stepped, yf - y0, 1.0)
    tracking = jnp.mean(jnp.abs((y - traj.setpoint) / step), axis=0)
    hold = jnp.mean(jnp.abs(y - traj.setpoint), axis=0) / jnp.asarray(HOLD_SCALE, y.dtype)
    per_axis = jnp.where(stepped, pen + cfg.tracking_weight * tracking, cfg.hold_weight * hold)
    clearance = soft_min(traj.wall_clearance, 1e-3)
    wall = jnp.square(jnp.maximum(targets.min_clearance_m + 0.01 - clearance, 0.0) / 0.01)
    effort = control_effort(traj.command)
    loss = jnp.sum(per_axis) + cfg.effort_weight * effort + cfg.wall_weight * wall
    nan = jnp.nan
    metrics = SoftMetrics(overshoot_pct=jnp.where(stepped, soft.overshoot, nan),
                          settling_time_s=jnp.where(stepped, soft.settling_time, nan),
                          rise_time_s=jnp.where(stepped, soft.rise_time, nan),
                          min_clearance_m=clearance, effort=effort)
    return loss, metrics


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


def for_gradients(scenario: Scenario, *, horizon_ticks: int | None = None) -> Scenario:
    """The rollout the loss differentiates: smooth logic, sensor rounding off, optionally shorter."""
    sensors = None if scenario.sensors is None else without_quantisation(scenario.sensors)
    return dataclasses.replace(scenario, logic="smooth", sensors=sensors,
                               ticks=scenario.ticks if horizon_ticks is None else horizon_ticks)


def batch_losses(gains: Gains, batch: Batch, cfg: LossConfig, gradient_window=None):
    """(B,) member losses and their soft metrics for one gain set (un-jitted)."""
    def one(v, s, k, t):
        traj = rollout(v, gains, s, key=k, vectorised=cfg.vectorised, gradient_window=gradient_window)
        return case_loss(traj, t, cfg)
    key_axis = None if batch.keys is None else 0
    return jax.vmap(one, in_axes=(0, 0, key_axis, 0))(batch.vehicles, batch.scenarios, batch.keys,
                                                      batch.targets)


_TRACES = {"loss": 0}


def batch_loss(theta, gmap: GainMap, batch: Batch, cfg: LossConfig, gradient_window=None):
    """The aggregated loss of ``theta`` over ``batch``, and ``(member losses, SoftMetrics)``."""
    _TRACES["loss"] += 1
    losses, metrics = batch_losses(gmap.gains(theta), batch, cfg, gradient_window)
    return aggregate(losses, cfg), (losses, metrics)


def loss_trace_count() -> int:
    """How many times the tuning loss has been traced (each distinct problem shape traces once)."""
    return _TRACES["loss"]


# module level, so repeated tunes of the same shapes reuse one compilation
_loss_and_grad = eqx.filter_jit(jax.value_and_grad(batch_loss, has_aux=True))
_population_loss = eqx.filter_jit(
    lambda thetas, gmap, batch, cfg: jax.vmap(lambda th: batch_loss(th, gmap, batch, cfg)[0])(thetas))


# ---------------------------------------------------------------- verification (hard logic)

class HardReport(typing.NamedTuple):
    """Hard-logic metrics of every batch member, numpy (B, 5) arrays; NaN = not defined (no step, never settled)."""

    overshoot_pct: np.ndarray
    settling_time_s: np.ndarray
    rise_time_s: np.ndarray
    min_clearance_m: np.ndarray
    wall_contact: np.ndarray
    meets: np.ndarray
    """(B,) the member meets all its targets."""
    labels: tuple

    @property
    def all_met(self) -> bool:
        return bool(np.all(self.meets))


@eqx.filter_jit
def _hard_batch(gains, vehicles, scenarios, keys, vectorised=False):
    def one(v, s, k):
        traj = rollout(v, gains, s, key=k, vectorised=vectorised)
        y = axis_signals(traj)
        y0, yf = y[0], traj.setpoint[-1]
        info = jax.vmap(lambda yk, a, b: step_info(traj.t, yk, a, b), in_axes=(1, 0, 0))(y, y0, yf)
        stepped = jnp.abs(yf - y0) > STEP_TOL
        finite = jnp.all(jnp.isfinite(traj.eta)) & jnp.all(jnp.isfinite(traj.nu))
        return info, stepped, jnp.min(traj.wall_clearance), finite
    key_axis = None if keys is None else 0
    return jax.vmap(one, in_axes=(0, 0, key_axis))(vehicles, scenarios, keys)


def verify(gains: Gains, batch: Batch, *, vectorised: bool | None = None) -> HardReport:
    """Run the batch on its own (hard, quantised) scenarios and check every target with step_info.

    ``vectorised`` picks the plant layout (default: the batched one from 512 members up).
    """
    vec = batch.size >= 512 if vectorised is None else vectorised
    info, stepped, clearance, finite = jax.device_get(_hard_batch(gains, batch.vehicles, batch.scenarios,
                                                                  batch.keys, vec))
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
                      wall_contact=contact, meets=meets, labels=batch.labels)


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
    Returns the first gains that met every hard target if any did, else the
    lowest-loss gains, with their hard report.
    """
    dtype = gmap.base.P.dtype

    def value_and_grad(theta):
        (loss, (_, metrics)), grad = _loss_and_grad(theta, gmap, train, cfg, gradient_window)
        return (loss, metrics), grad

    def check(theta):
        return verify(gmap.gains(theta), verify_batch).all_met

    final, history, reached = optimise(
        value_and_grad, gmap.theta0() if theta0 is None else jnp.asarray(theta0, dtype), steps=steps,
        learning_rate=learning_rate, clip_norm=clip_norm, check=None if verify_batch is None else check,
        check_every=check_every, stop_at_target=stop_at_target, rollouts_per_step=train.size,
        rollouts_per_check=0 if verify_batch is None else verify_batch.size, checkpoint=checkpoint,
        checkpoint_every=checkpoint_every, resume=resume, progress=progress, max_seconds=max_seconds)
    return _result(gmap, final, history, reached, verify_batch)


def _result(gmap: GainMap, theta, history, reached, verify_batch) -> TuneResult:
    gains = gmap.gains(jnp.asarray(theta, gmap.base.P.dtype))
    report = None if verify_batch is None else verify(gains, verify_batch)
    return TuneResult(theta=theta, gains=gains, history=history, report=report, reached=reached)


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
            rep = verify(gmap.gains(jnp.asarray(best[1], dtype)), verify_batch)
            rollouts += verify_batch.size
            entry["rollouts"] = rollouts
            if rep.all_met:
                reached = {"step": gen, "seconds": time.perf_counter() - t0, "rollouts": rollouts,
                           "theta": best[1].tolist()}
        history.append(entry)
        if reached is not None and stop_at_target:
            break
    final = np.asarray(reached["theta"]) if reached is not None else best[1]
    return _result(gmap, final, history, reached, verify_batch)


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
