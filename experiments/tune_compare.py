"""Gradient (clipped Adam through the closed loop) vs CMA-ES on the same batch, rollout and targets.

    python experiments/tune_compare.py [--json] [--budget-s 300] [--check-every 5]

One process, one scenario batch (experiments/scenarios/table10.toml on the
nominal paper vehicle: 5 deg pitch, 5 deg yaw and both, sensors on, noise
seeds 0 and 1: 6 members), one loss and one
hard-logic check; only the search differs.  Two problems: the 8 pitch and yaw
gains free, then all 20 (the 12 others only act through the coupling, which
is what makes the dimension grow without making the task easier).  Both
methods start from the hand-tuned gains of the core issue; each JIT
compilation is done before its clock starts (its time is printed
separately).  "To target" means the hard check (hard logic, quantised
sensors, step_info on the true state) meets every target of the batch; the
check's rollouts are counted for both.  A method that does not reach the
target within the budget reports null.

--json prints a list of two objects (8 and 20 free parameters):
{"n_params", "grad_seconds_to_target", "baseline_seconds_to_target",
 "grad_rollouts", "baseline_rollouts", "baseline", "grad_final", "baseline_final"}
"""

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxauv import io
from jaxauv.jets import AXES
from jaxauv.tune import (_loss_and_grad, _population_loss, cma_tune, problem_from_spec, tune, verify)

HERE = os.path.dirname(os.path.abspath(__file__))
SCENARIO = os.path.join(HERE, "scenarios", "table10.toml")
HAND = os.path.join(HERE, "gains", "hand_tuned.json")


def final_metrics(report):
    """Hard metrics of the returned gains: per case and stepped axis, worst over seeds."""
    out = {"all_targets_met": report.all_met, "members_meeting": int(np.sum(report.meets)),
           "members": len(report.meets)}
    for i, (case, _, seed) in enumerate(report.labels):
        for k, axis in enumerate(AXES):
            if np.isfinite(report.overshoot_pct[i, k]):
                key = f"{case}/{axis}"
                ts = report.settling_time_s[i, k]
                ts = float(ts) if np.isfinite(ts) else None
                prev = out.get(key)
                worst_ts = None if (ts is None or (prev and prev["settling_time_s"] is None)) else max(
                    ts, prev["settling_time_s"] if prev else 0.0)
                out[key] = {"overshoot_pct": max(float(report.overshoot_pct[i, k]),
                                                 prev["overshoot_pct"] if prev else 0.0),
                            "settling_time_s": worst_ts}
    return out


def run(axes, spec, hand, budget, check_every, popsize):
    gmap, train, verify_batch = problem_from_spec(spec._replace(axes=tuple(axes)), hand)
    theta0 = gmap.theta0()
    cfg = spec.loss

    t = time.perf_counter()
    jax.block_until_ready(_loss_and_grad(theta0, gmap, train, cfg, None))
    verify(gmap.gains(theta0), verify_batch)
    compile_grad = time.perf_counter() - t
    g = tune(gmap, train, cfg, steps=100000, learning_rate=spec.learning_rate, verify_batch=verify_batch,
             check_every=check_every, stop_at_target=True, max_seconds=budget)

    lam = popsize or 4 + int(3 * np.log(gmap.size))
    t = time.perf_counter()
    jax.block_until_ready(_population_loss(jnp.tile(theta0, (lam, 1)), gmap, train, cfg))
    compile_cma = time.perf_counter() - t
    c = cma_tune(gmap, train, cfg, max_evaluations=10**9, sigma0=0.3, popsize=lam, verify_batch=verify_batch,
                 check_every=max(1, check_every // 4), stop_at_target=True, max_seconds=budget)

    def reached(r, field):
        return None if r.reached is None else r.reached[field]

    return {
        "n_params": gmap.size,
        "grad_seconds_to_target": reached(g, "seconds"),
        "baseline_seconds_to_target": reached(c, "seconds"),
        "grad_rollouts": reached(g, "rollouts"),
        "baseline_rollouts": reached(c, "rollouts"),
        "baseline": f"CMA-ES (cma {__import__('cma').__version__}), population {lam}, sigma0 0.3 in log-gains",
        "grad_final": final_metrics(g.report),
        "baseline_final": final_metrics(c.report),
        "grad_steps": len(g.history), "baseline_generations": len(c.history),
        "grad_seconds_total": g.history[-1]["seconds"] if g.history else 0.0,
        "baseline_seconds_total": c.history[-1]["seconds"] if c.history else 0.0,
        "grad_rollouts_total": g.history[-1]["rollouts"] if g.history else 0,
        "baseline_rollouts_total": c.history[-1]["rollouts"] if c.history else 0,
        "compile_seconds": {"grad": compile_grad, "baseline": compile_cma},
        "budget_s": budget, "batch_members": train.size,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--budget-s", type=float, default=240.0, help="wall-time budget per method and problem")
    ap.add_argument("--check-every", type=int, default=5, help="gradient steps between hard checks "
                    "(CMA checks every check_every/4 generations: a generation costs ~4 gradient steps)")
    ap.add_argument("--popsize", type=int, help="CMA-ES population (default 4 + 3 ln n)")
    args = ap.parse_args()
    # the nominal problem: the paper vehicle only (the file's robustness sets are tune_gains.py's),
    # noise seeds 0 and 1: 3 commands x 2 seeds = 6 members
    full = io.load_tuning(SCENARIO)
    spec = full._replace(plants=full.plants[:1], seeds=(0, 1))
    hand = io.load_gains(HAND)
    out = [run(("pitch", "yaw"), spec, hand, args.budget_s, args.check_every, args.popsize),
           run(AXES, spec, hand, args.budget_s, args.check_every, args.popsize)]
    if args.json:
        print(json.dumps(out, allow_nan=False))
        return
    for r in out:
        f = lambda x: "not reached" if x is None else f"{x:.1f}"  # noqa: E731
        print(f"{r['n_params']} free gains, batch of {r['batch_members']} rollouts, budget {r['budget_s']:.0f} s:")
        print(f"  gradient: to target {f(r['grad_seconds_to_target'])} s, {r['grad_rollouts']} rollouts "
              f"({r['grad_steps']} steps; compile {r['compile_seconds']['grad']:.0f} s)")
        print(f"  CMA-ES:   to target {f(r['baseline_seconds_to_target'])} s, {r['baseline_rollouts']} rollouts "
              f"({r['baseline_generations']} generations; compile {r['compile_seconds']['baseline']:.0f} s)")
        if r["grad_seconds_to_target"] and r["baseline_seconds_to_target"]:
            print(f"  speed-up {r['baseline_seconds_to_target'] / r['grad_seconds_to_target']:.1f}x wall, "
                  f"{r['baseline_rollouts'] / r['grad_rollouts']:.1f}x rollouts")
        for name in ("grad_final", "baseline_final"):
            fin = r[name]
            print(f"  {name}: {fin['members_meeting']}/{fin['members']} members meet the targets")


if __name__ == "__main__":
    main()
