"""Levenberg-Marquardt for small least-squares problems whose residuals come from a compiled call.

The problem: minimise ``0.5 |r(x)|^2`` over a handful of parameters (the free
log-gains, <= 20) where ``r`` has thousands of entries (every sample of every
batch member).  The parameter space is tiny, so the linear algebra runs on
the host in float64; what costs is the residual and its Jacobian, which the
caller supplies as two functions (each one compiled call):

* ``residual_and_jacobian(x) -> (r, J)``, ``J`` of shape ``(len(r), len(x))``
  (forward mode: ``jax.jacfwd``, which stores no trajectory);
* ``residual(x) -> r`` for trial points (a forward rollout only).

The step solves ``(J^T J + lam D) dx = -J^T r`` with Marquardt's scaling
``D = diag(J^T J)`` (floored so a parameter with next to no influence cannot get a
huge step) and solved in float64; each entry is clipped to ``max_step``.  A trial is accepted
when it lowers the sum of squares; the damping then shrinks by ``shrink``, else
it grows by ``grow`` and the step is recomputed from the same Jacobian.  A
trial whose residual is not finite counts as a rejection, so nothing
non-finite is ever kept.

Broyden updates (``LMOptions.broyden``, on by default): the Jacobian costs
many residual evaluations (one per parameter in forward mode), a trial one.
After an accepted step the Jacobian is not recomputed but corrected by
Broyden's rank-1 secant update ``J += (r_new - r - J dx) dx^T / |dx|^2``,
which makes the model exact along the step just taken.  The true Jacobian
is recomputed at the current point when the updated model has misled: a
trial rejected on a Broyden Jacobian (the damping is then left alone: the
fault was the model's, not the step length's), an accepted step whose
actual drop was less than ``refresh_ratio`` of the drop the model predicted
(a trust-region ratio), or ``max_broyden`` updates in a row.  A rejection
on a fresh Jacobian grows the damping as without Broyden.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

__all__ = ["LMOptions", "LMResult", "lm_step", "levenberg_marquardt"]


@dataclasses.dataclass(frozen=True)
class LMOptions:
    """Damping schedule and stopping rules (plain floats)."""

    damping0: float = 1e-2
    """Initial lam, relative to Marquardt's diagonal [-]."""
    shrink: float = 3.0
    """lam /= shrink after an accepted step [-]."""
    grow: float = 4.0
    """lam *= grow after a rejected one [-]."""
    damping_max: float = 1e8
    """Give up when lam exceeds this (no descent found along the scaled gradient) [-]."""
    max_step: float = 1.0
    """Largest step in any parameter (the log-gains: a factor e per iteration) [-]."""
    gtol: float = 1e-10
    """Stop when the scaled gradient's largest entry falls below this [-]."""
    diag_floor: float = 1e-4
    """Marquardt's diagonal is floored at this fraction of its largest entry [-]."""
    ftol: float = 1e-9
    """Stop when an accepted step lowers the sum of squares by less than this fraction [-]
    (on a Broyden Jacobian the true one is computed first and the stop decided on it)."""
    broyden: bool = True
    """Correct the Jacobian by Broyden's rank-1 update after an accepted step instead of
    recomputing it (module docstring) [-]."""
    refresh_ratio: float = 0.25
    """Recompute the Jacobian after an accepted Broyden step whose actual drop in the sum of
    squares was below this fraction of the predicted drop [-]."""
    max_broyden: int = 4
    """Most Broyden updates in a row before the Jacobian is recomputed [-]."""
    ratio_damping: bool = False
    """After an accepted step, scale lam by ``max(1 / shrink, 1 - (2 rho - 1)^3)`` with rho the
    actual over the predicted drop (Nielsen's rule: a step the model predicted badly does not
    lower the damping) instead of always dividing it by ``shrink`` [-]."""

    def __post_init__(self):
        if not (self.damping0 > 0 and self.shrink > 1 and self.grow > 1 and self.max_step > 0):
            raise ValueError("LMOptions: damping0 and max_step must be > 0, shrink and grow > 1")
        if not (self.max_broyden >= 0 and self.refresh_ratio < 1):
            raise ValueError("LMOptions: max_broyden must be >= 0 and refresh_ratio < 1")


@dataclasses.dataclass
class LMResult:
    x: np.ndarray
    cost: float
    """Sum of squares at ``x``."""
    iterations: int
    """Jacobian evaluations (the start's included; Broyden updates are not counted)."""
    residual_evaluations: int
    """Trial residual evaluations (accepted and rejected)."""
    history: list
    """One dict per trial: iteration, cost, accepted, damping, seconds."""
    stopped: str
    """Why the loop ended: gtol | ftol | damping | iterations | callback | time."""
    steps: int = 0
    """Accepted steps."""
    broyden_updates: int = 0
    """Accepted steps after which the Jacobian was updated rather than recomputed."""


def lm_step(J: np.ndarray, r: np.ndarray, damping: float, max_step: float = np.inf,
            diag_floor: float = 0.0) -> np.ndarray:
    """The damped Gauss-Newton step ``-(J^T J + damping D)^{-1} J^T r``, D = diag(J^T J).

    D's entries are floored at ``diag_floor`` times its largest (and 1e-300).
    Solved in float64 on the host; each entry is clipped to ``max_step``.
    """
    J = np.asarray(J, np.float64)
    r = np.asarray(r, np.float64)
    A = J.T @ J
    g = J.T @ r
    d = np.diag(A).copy()
    # floor: a parameter with next to no influence would otherwise get Marquardt's step |r|/|J_i|, huge
    d = np.maximum(d, diag_floor * max(float(np.max(d)), 1e-300))
    M = A + damping * np.diag(d)
    try:
        step = -np.linalg.solve(M, g)
    except np.linalg.LinAlgError:
        step = -g / (damping * d)
    # clipped per parameter, so one far-off coordinate cannot shrink the useful ones (accept/reject judges)
    return np.clip(step, -max_step, max_step)


def levenberg_marquardt(residual_and_jacobian, residual, x0, *, max_iterations: int = 50,
                        options: LMOptions = LMOptions(), callback=None, max_seconds: float | None = None,
                        ) -> LMResult:
    """Minimise ``|r(x)|^2`` from ``x0`` (module docstring for the two functions).

    ``callback(steps, x, cost) -> bool`` runs after each accepted step (and
    once at the start, steps 0); returning True ends the run (e.g. when the
    hard-logic check is met).  ``max_iterations`` counts accepted steps.
    ``x0`` must give a finite residual and Jacobian.
    """
    x = np.asarray(x0, np.float64).copy()
    t0 = time.perf_counter()

    def exact(x):
        r, J = residual_and_jacobian(x)
        return np.asarray(r, np.float64), np.asarray(J, np.float64)

    r, J = exact(x)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
        raise ValueError("levenberg_marquardt: the residual or Jacobian at the start is not finite")
    cost = float(r @ r)
    lam = options.damping0
    history, iterations, evaluations, steps, updates = [], 1, 0, 0, 0
    stale = 0  # Broyden updates applied to J since it was last computed
    stopped = "iterations"
    if callback is not None and callback(0, x, cost):
        return LMResult(x, cost, iterations, evaluations, history, "callback", 0)

    def refresh():
        # the true residual and Jacobian at x in place of the updated ones; when they are not
        # finite, False and r, cost left as they were (the caller's, at x)
        nonlocal r, J, cost, iterations, stale
        r_true, J_true = exact(x)
        iterations, stale = iterations + 1, 0
        if history:  # the entry that led here paid for this Jacobian
            history[-1]["seconds"] = time.perf_counter() - t0
        if not (np.all(np.isfinite(r_true)) and np.all(np.isfinite(J_true))):
            return False
        r, J, cost = r_true, J_true, float(r_true @ r_true)
        return True

    while True:
        g = J.T @ r
        scale = np.sqrt(np.maximum(np.sum(J * J, axis=0), 1e-300))
        if float(np.max(np.abs(g) / scale)) <= options.gtol * max(np.sqrt(cost), 1e-300):
            if stale:  # judged on an updated Jacobian: look again with the true one
                if not refresh():
                    stopped = "damping"
                    break
                continue
            stopped = "gtol"
            break
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            stopped = "time"
            break
        step = lm_step(J, r, lam, options.max_step, options.diag_floor)
        trial = x + step
        r_new = np.asarray(residual(trial), np.float64)
        evaluations += 1
        cost_new = float(r_new @ r_new) if np.all(np.isfinite(r_new)) else np.inf
        accepted = cost_new < cost
        history.append({"iteration": iterations, "cost": cost_new if np.isfinite(cost_new) else None,
                        "accepted": bool(accepted), "damping": lam, "seconds": time.perf_counter() - t0,
                        "broyden": stale > 0})
        if not accepted:
            if stale:
                # the updated model misled: recompute it here, keep the damping (the step length was not at fault)
                if not refresh():
                    stopped = "damping"
                    break
                continue
            lam *= options.grow
            if lam > options.damping_max:
                stopped = "damping"
                break
            continue
        model = r + J @ step
        predicted = cost - float(model @ model)
        ratio = (cost - cost_new) / predicted if predicted > 0 else 0.0
        factor = (max(1.0 / options.shrink, 1.0 - (2.0 * min(ratio, 1.0) - 1.0) ** 3) if options.ratio_damping
                  else 1.0 / options.shrink)
        lam = max(lam * factor, 1e-12)
        history[-1]["ratio"] = ratio
        relative_drop = (cost - cost_new) / max(cost, 1e-300)
        x, steps, was_stale = trial, steps + 1, stale > 0
        if callback is not None and callback(steps, x, cost_new):
            r, cost, stopped = r_new, cost_new, "callback"
            break
        if steps >= max_iterations:
            r, cost, stopped = r_new, cost_new, "iterations"
            break
        if relative_drop < options.ftol and not was_stale:
            r, cost, stopped = r_new, cost_new, "ftol"
            break
        if (options.broyden and stale < options.max_broyden and ratio >= options.refresh_ratio
                and relative_drop >= options.ftol):
            # secant condition J_new step = r_new - r: exact along the step just taken, J unchanged across it
            J = J + np.outer(r_new - model, step) / float(step @ step)
            r, cost, stale, updates = r_new, cost_new, stale + 1, updates + 1
            continue
        r, cost = r_new, cost_new  # at x now: what is kept if the Jacobian there is not finite
        if not refresh():
            stopped = "damping"  # a finite residual with a non-finite Jacobian: stop at this point
            break
    return LMResult(x, cost, iterations, evaluations, history, stopped, steps, updates)
