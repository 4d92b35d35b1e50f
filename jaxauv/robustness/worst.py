"""Worst case by gradients: projected ascent on the uncertain parameters, verified on the hard logic.

What is searched for is the hardest wall strike, scored by the *wall
severity* [m]

    severity = F_peak / k - min_t clearance(t)

with F_peak the peak contact force over the run [N] and k the wall's
stiffness [N/m].  Without contact F_peak = 0 and the severity is minus the
smallest clearance (negative: how far the hull stayed from the wall); in
contact the clearance is minus the penetration and F_peak / k its
spring-equivalent compression, so the score keeps climbing with the strike's
depth and speed (the damping term of the force) after the clearance has
bottomed out at a few millimetres -- the gradient of the clearance alone
vanishes there, which is why a clearance-only margin stopped finding
anything once the hull could no longer pass through the wall.  Both terms are
0 at first touch, so the score is continuous across it.

The search runs on the smooth surrogate of the closed loop (smooth switching
logic, smooth wall, sensor rounding off; the same noise realisation as the
run it starts from) and maximises the same score with both extremes smoothed,
``T logsumexp(F_t / (k T)) + T logsumexp(-clearance_t / T)`` (width
``temperature`` T).  The continuous parameters are scaled to [0, 1] over
their support (log scale for ``log_uniform``; a normal's support is its cut
at mean +- NORMAL_CUT std); each optax Adam step is followed by the box
projection (a clip).  Discrete quantities (``choice``, stuck-off pumps) stay
at the starting run's values.  Starts: the most severe Monte Carlo runs of
the pool and the box corner the rank correlations point to.  Every end point
(and the best point of each path) is then run on the hard logic with the
quantised sensors, and only that figure is reported.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..sensors import without_quantisation
from ..simulate import rollout
from .perturb import Base, perturb
from .stats import spearman
from .study import Merged, Study


def _continuous(study: Study):
    """Columns with a bounded continuous support: (index, low, high, log) arrays."""
    idx, lo, hi, log = [], [], [], []
    for q, s in study.spread.slices():
        b = q.bounds()
        if b is None:
            continue
        idx += list(range(s.start, s.stop))
        lo += list(np.asarray(b[0], float))
        hi += list(np.asarray(b[1], float))
        log += [q.distribution == "log_uniform"] * q.size
    return np.array(idx, int), np.array(lo), np.array(hi), np.array(log, bool)


def _si_scale(study: Study) -> np.ndarray:
    scale = np.ones(study.spread.dims)
    for q, s in study.spread.slices():
        if q.name.endswith("_deg") or q.name.endswith("_dps"):
            scale[s] = math.pi / 180.0
    return scale


def wall_stiffness(study: Study) -> float:
    """k of the scenario's pipe wall [N/m] (1 in open water, where the contact force is always 0)."""
    wall = study.base.scenario.pipe.wall
    return 1.0 if wall is None else float(np.asarray(wall.stiffness))


def severity(study: Study, metrics: np.ndarray) -> np.ndarray:
    """(n,) wall severity [m] of runs from their metrics: F_peak / k - min clearance (non-finite runs: NaN)."""
    names = study.metric_names
    f = metrics[:, names.index("peak_contact_force_n")]
    c = metrics[:, names.index("min_wall_clearance_m")]
    return np.where(metrics[:, names.index("nonfinite")] > 0, np.nan, f / wall_stiffness(study) - c)


def smooth_base(base: Base) -> Base:
    sc = base.scenario
    sensors = None if sc.sensors is None else without_quantisation(sc.sensors)
    return base._replace(scenario=dataclasses.replace(sc, logic="smooth", sensors=sensors))


def gradient_worst_case(study: Study, merged: Merged, *, pool: int | None = 32, starts: int = 4,
                        steps: int = 20, learning_rate: float = 0.1, temperature: float = 1e-3) -> dict:
    """Search for the most severe wall strike; returns the report's ``worst_case`` entry.

    ``pool``: how many Monte Carlo runs (the first ones, in design order) the
    starts are taken from (default 32, None for all).  They count as its
    rollouts, so a pool of every run could never find the worst at a tenth of
    the study's cost.  Rollout counts: the Monte Carlo worst needs the runs up
    to the one that found it; the gradient search needs its pool, ``starts *
    steps`` gradient evaluations (one forward and one backward pass each) and
    its hard-logic checks.
    """
    import optax

    from .sampling import design

    idx, lo, hi, log = _continuous(study)
    if idx.size == 0:
        return {"skipped": "no continuous uncertain quantity to search over"}
    n_have = int(merged.have.sum())
    pool = n_have if pool is None else min(pool, n_have)
    rows = np.flatnonzero(merged.have)[:pool]
    sev_all = severity(study, merged.metrics)
    sev = np.where(np.isfinite(sev_all[rows]), sev_all[rows], -np.inf)
    order = rows[np.argsort(-sev, kind="stable")]
    picks = [int(i) for i in order[:max(1, starts - 1)]]
    values = merged.values[picks]
    noise = np.array([int(design(study.spread, study.spec.n_base, i, i + 1)[3][0]) for i in picks])
    # the corner the rank correlations point to (higher severity), from the worst run's discrete values and noise
    rho = spearman(merged.values[rows][:, idx], np.where(np.isfinite(sev), sev, np.nan))
    rho = np.nan_to_num(rho)
    corner = values[0].copy()
    corner[idx] = np.where(rho > 0, hi, np.where(rho < 0, lo, 0.5 * (lo + hi)))
    values = np.concatenate([values, corner[None]])
    noise = np.concatenate([noise, noise[:1]])

    # log-scaled columns work on log(value); the others keep a dummy 1 there, so no log of a value <= 0
    # is ever formed (a NaN in the unused branch of a where would poison its gradient)
    llo, lhi = np.log(np.where(log, lo, 1.0)), np.log(np.where(log, hi, 2.0))

    def to_unit(v):
        v = np.clip(v[:, idx], lo, hi)
        return np.where(log, (np.log(np.where(log, v, 1.0)) - llo) / (lhi - llo), (v - lo) / (hi - lo))

    def from_unit_np(u):
        return np.where(log, np.exp(llo + u * (lhi - llo)), lo + u * (hi - lo))

    jlo, jhi, jllo, jlhi, jlog = (jnp.asarray(a, study.spec.dtype) for a in (lo, hi, llo, lhi, log.astype(float)))
    scale = jnp.asarray(_si_scale(study), study.spec.dtype)
    jidx = jnp.asarray(idx)
    base = smooth_base(study.base)
    inv_k = 1.0 / wall_stiffness(study)

    def from_unit(s):
        return jnp.where(jlog > 0, jnp.exp(jllo + s * (jlhi - jllo)), jlo + s * (jhi - jlo))

    def margin(s, fixed, z):
        x = fixed.at[jidx].set(from_unit(s)) * scale
        key = jax.random.fold_in(study.root_key, z)
        k_sensors, k_turbulence = jax.random.split(key)
        vehicle, scenario = perturb(base, study.layout, x, k_turbulence)
        # the array layout: its gradient compiles faster than the batched one's
        traj = rollout(vehicle, base.gains, scenario, key=k_sensors if scenario.sensors is not None else None)
        t = temperature
        # smooth severity: smooth max of the force's compression plus smooth max of -clearance
        return (t * jax.nn.logsumexp(traj.contact_force * (inv_k / t))
                + t * jax.nn.logsumexp(-traj.wall_clearance / t))

    t0 = time.perf_counter()
    grad_fn = jax.jit(jax.vmap(jax.value_and_grad(margin)))
    opt = optax.adam(learning_rate)
    s = jnp.asarray(to_unit(values), study.spec.dtype)
    fixed = jnp.asarray(values, study.spec.dtype)
    z = jnp.asarray(noise, jnp.int32)
    state = opt.init(s)
    best_s, best_m = s, jnp.full(s.shape[0], -jnp.inf, s.dtype)
    history = []
    for _ in range(steps):
        m, g = grad_fn(s, fixed, z)
        better = m > best_m
        best_m = jnp.where(better, m, best_m)
        best_s = jnp.where(better[:, None], s, best_s)
        history.append(np.asarray(m).tolist())
        upd, state = opt.update(-g, state, s)  # ascent
        s = jnp.clip(optax.apply_updates(s, upd), 0.0, 1.0)  # projection onto the box
    candidates_s = np.concatenate([np.asarray(best_s), np.asarray(s)])
    cand = np.concatenate([values, values])
    cand[:, idx] = from_unit_np(candidates_s)
    cnoise = np.concatenate([noise, noise])
    metrics, _ = study.evaluate(cand, cnoise)  # the hard logic, quantised sensors
    hard = severity(study, metrics)
    search_s = time.perf_counter() - t0
    j = int(np.nanargmax(hard))
    mc_rows = np.flatnonzero(merged.have)
    mc_sev = np.where(np.isfinite(sev_all[mc_rows]), sev_all[mc_rows], -np.inf)
    mc_worst = int(mc_rows[np.argmax(mc_sev)])
    cols = study.spread.columns()
    names = study.metric_names

    g_rollouts = int(pool + len(values) * steps + len(cand))
    comparison = _compare(study, idx, lo, hi, cols, float(hard[j]), g_rollouts, cand[j], mc_sev,
                          merged.values[mc_worst], int(len(mc_rows)))

    def figures(m):
        return {"wall_severity_m": float(severity(study, m[None])[0]),
                "peak_contact_force_n": float(m[names.index("peak_contact_force_n")]),
                "min_wall_clearance_m": float(m[names.index("min_wall_clearance_m")])}

    return {
        "method": (f"optax Adam (lr {learning_rate}) with box projection on {idx.size} continuous parameters, "
                   f"{len(values)} starts x {steps} steps on the smooth surrogate; margin = wall severity "
                   f"F_peak/k - min clearance with both extremes smoothed (log-sum-exp, width {temperature} m); "
                   f"end and best points verified on the hard logic"),
        "gradient": {**figures(metrics[j]), "inputs": dict(zip(cols, cand[j].tolist())),
                     "noise_index": int(cnoise[j]), "rollouts": g_rollouts,
                     "pool": int(pool), "gradient_evaluations": int(len(values) * steps),
                     "hard_checks": int(len(cand)), "search_s_with_compile": round(search_s, 2),
                     "smooth_margin_history_m": history,
                     "hard_severity_of_candidates_m": hard.tolist()},
        "monte_carlo": {**figures(merged.metrics[mc_worst]), "run": mc_worst,
                        "rollouts": int(np.searchsorted(mc_rows, mc_worst) + 1), "runs_total": int(len(mc_rows)),
                        "inputs": dict(zip(cols, merged.values[mc_worst].tolist()))},
        "comparison": comparison,
    }


def _compare(study, idx, lo, hi, cols, g_sev, g_rollouts, g_values, mc_sev, mc_values, n_runs) -> dict:
    """Is the gradient's worst at least as severe as the Monte Carlo's with at most a tenth of its runs?
    If not, the Monte Carlo's best within the same number of runs, and the continuous inputs on which the
    two worst points lie farthest apart (as fractions of each input's range): where the search did not go."""
    mc_worst = float(np.max(mc_sev))
    out = {"target": "gradient severity >= Monte Carlo worst with <= 1/10 of the Monte Carlo runs",
           "met": bool(g_sev >= mc_worst and 10 * g_rollouts <= n_runs),
           "severity_ratio": g_sev / mc_worst if mc_worst > 0 else None,
           "rollout_ratio": g_rollouts / n_runs,
           "monte_carlo_worst_at_equal_rollouts_m": float(np.max(mc_sev[:g_rollouts]))}
    if not out["met"]:
        width = np.where(hi > lo, hi - lo, 1.0)
        gap = np.abs(g_values[idx] - mc_values[idx]) / width
        far = np.argsort(-gap, kind="stable")[:3]
        out["farthest_apart"] = [{"input": cols[idx[k]], "gradient": float(g_values[idx[k]]),
                                  "monte_carlo": float(mc_values[idx[k]]), "fraction_of_range": float(gap[k])}
                                 for k in far]
    return out
