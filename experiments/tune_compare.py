"""Levenberg-Marquardt, Adam and CMA-ES on the same batch, residual loss, rollout and hard check.

    python experiments/tune_compare.py [--json] [--budget-s 240] [--check-every 5]
        [--methods lm,lm_check2,lm_exact,adam,cma] [--lm-options damping0=1.0,max_broyden=2]
        [--layout tree|vec|vec_opts] [--host-devices 1,2] [--loss-options unroll_substeps=10] [--sizes 8,20]

One process, one scenario batch (experiments/scenarios/table10.toml on the
nominal paper vehicle: 5 deg pitch, 5 deg yaw and both, sensors on, 5 % band,
noise seeds 0 and 1: 6 members), one loss and one hard-logic check; only the
search differs.  The loss is the sum of squares of the residual vector
(jaxauv.tune.case_residuals): Levenberg-Marquardt works on the residuals
themselves (Jacobian by forward mode, Broyden-updated between true ones;
``lm_exact`` recomputes it after every accepted step, the solver before
the updates; ``lm_check2`` is ``lm`` with its hard check after every second step; ``lm_shared``,
``lm_coarse`` and ``lm_shared_coarse`` are ``lm_check2`` steered by an inexact Jacobian: members that
differ only in their noise seed share one (``LossConfig.jacobian_shared_seeds``) and / or the
Jacobian's rollouts take 5 plant substeps per period instead of 10 (``jacobian_substeps = 5``;
``lm_coarse2``, ``lm_coarse1``: 2 and 1, RK4 steps of 0.05 and 0.1 s, within the pump lag's limit); the
trials that accept or reject a step and the hard check are the exact ones), Adam on the gradient of their sum of
squares (reverse mode), CMA-ES on the same sum of squares, so "CMA-ES on the
scalarised residual loss" is the ``cma`` entry.  Two problems: the 8 pitch and
yaw gains free, then all 20 (the 12 others only act through the coupling).
Every method starts from the hand-tuned gains of the core issue; each JIT
compilation is done before its clock starts (printed separately).  "To
target" means the hard check (hard logic, quantised sensors, step_info on the
true state) meets every target of the batch; the check's rollouts are counted.
A method that does not reach the target within the budget reports null.
``--loss-options KEY=VALUE,...`` sets LossConfig fields for every method alike (e.g.
``unroll_substeps=10``: the plant's substep loop unrolled in every rollout of the loss).

``--host-devices 1,2`` runs every method once per device count: with 2, the
Jacobian's tangents (LM) and the population (CMA-ES) are split over two XLA
CPU devices, one per core (``LossConfig.host_devices``); the trials, Adam's
reverse pass and the hard check stay on one.  Runs on more than one device
are named ``method/Ndev``; the best gradient and the best gradient-free entry
are picked over all of them, so both kinds get the same cores.

Cost is also given in forward-rollout equivalents: seconds divided by the
measured time of one batched forward rollout of the training batch, times the
batch size.  ``derivative_cost`` measures, at this batch size, one reverse
pass (value and gradient of the summed loss) and one ``jacfwd`` of the
residuals against one forward evaluation (medians of repeated calls).

--json prints a list of two objects (8 and 20 free parameters):
{"n_params", "grad_seconds_to_target" (the best gradient method's: lm or adam),
 "baseline_seconds_to_target" (CMA-ES's), "grad_rollouts", "baseline_rollouts", "baseline",
 "grad_method", "grad_final", "baseline_final", "methods": {name: {...}}, "derivative_cost": {...}, ...}
"""

import argparse
import dataclasses
import json
import os
import sys
import time

from jaxauv._util import host_devices_arg, request_host_devices  # noqa: E402  (starts no backend)

_N_HOST = host_devices_arg(sys.argv[1:], default=1)
request_host_devices(_N_HOST)  # --host-devices must act before the backend starts (XLA reads XLA_FLAGS once)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxauv import io  # noqa: E402
from jaxauv.jets import AXES  # noqa: E402
from jaxauv.lm import LMOptions  # noqa: E402
from jaxauv.tune import (_lm_jacobian, _lm_residuals, _loss_and_grad, _population_loss, cma_tune, lm_tune,  # noqa: E402
                         problem_from_spec, tune, verify)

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


def _median_seconds(fn, repeats=5):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def derivative_cost(gmap, train, cfg, theta0, reverse=True):
    """Median seconds of one forward evaluation, one reverse pass and one jacfwd, and their ratios
    (the jacfwd split over ``cfg.host_devices``; ``reverse=False`` leaves the reverse pass out)."""
    fwd = _median_seconds(lambda: _lm_residuals(theta0, gmap, train, cfg))
    jac = _median_seconds(lambda: _lm_jacobian(theta0, gmap, train, cfg))
    out = {"forward_s": fwd, "jacfwd_s": jac, "jacfwd_over_forward": jac / fwd, "tangents": gmap.size,
           "members": train.size, "host_devices": cfg.host_devices}
    if reverse:
        rev = _median_seconds(lambda: _loss_and_grad(theta0, gmap, train, cfg, None))
        out.update(reverse_s=rev, reverse_over_forward=rev / fwd)
    return out


def _summary(r, forward_s, members):
    def reached(field):
        return None if r.reached is None else r.reached[field]
    secs = reached("seconds")
    total = r.history[-1]["seconds"] if r.history else 0.0
    jac = [h["jacobians"] for h in r.history if "jacobians" in h]
    at_target = [h["jacobians"] for h in r.history if "jacobians" in h and r.reached is not None
                 and h["step"] <= r.reached["step"]]
    return {"seconds_to_target": secs, "rollouts_to_target": reached("rollouts"),
            "jacobians_to_target": at_target[-1] if at_target else None,
            "jacobians_total": jac[-1] if jac else None,
            "forward_equivalents_to_target": None if secs is None else secs / forward_s * members,
            "iterations_to_target": reached("step"), "iterations": len(r.history), "seconds_total": total,
            "rollouts_total": r.history[-1]["rollouts"] if r.history else 0,
            "improved_on_start": r.improved, "final": final_metrics(r.report)}


INEXACT = {"lm_shared": dict(jacobian_shared_seeds=True), "lm_coarse": dict(jacobian_substeps=5),
           "lm_shared_coarse": dict(jacobian_shared_seeds=True, jacobian_substeps=5),
           "lm_coarse2": dict(jacobian_substeps=2), "lm_coarse1": dict(jacobian_substeps=1)}
"""The inexact-Jacobian LM entries: LossConfig fields over the race's loss (only the Jacobian moves)."""

LM_OPTIONS = None
"""The LMOptions of the lm and lm_check2 entries (None: lm_tune's own); set by --lm-options."""


def parse_lm_options(text: str):
    """``"damping0=1.0,max_broyden=2"`` -> :func:`jaxauv.tune.lm_tune_options` with those fields replaced."""
    from jaxauv.lm import LMOptions
    from jaxauv.tune import lm_tune_options

    fields = {f.name: f.type for f in dataclasses.fields(LMOptions)}
    overrides = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        key, _, value = item.partition("=")
        if key not in fields or not value:
            raise ValueError(f"--lm-options: {item!r}: expected KEY=VALUE with KEY one of {', '.join(fields)}")
        overrides[key] = value.lower() == "true" if value.lower() in ("true", "false") else (
            int(value) if key == "max_broyden" else float(value))
    return lm_tune_options(**overrides)


def parse_loss_options(text: str) -> dict:
    """``"unroll_substeps=10,skip_far=true"`` -> LossConfig field overrides (ints, floats, booleans)."""
    from jaxauv.tune import LossConfig

    fields = {f.name for f in dataclasses.fields(LossConfig)}
    out = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        key, _, value = item.partition("=")
        if key not in fields or not value:
            raise ValueError(f"{item!r}: expected KEY=VALUE with KEY a LossConfig field")
        low = value.lower()
        out[key] = (low == "true" if low in ("true", "false") else
                    int(value) if value.lstrip("-").isdigit() else float(value) if low[:1].isdigit() else value)
    return out


def run(axes, spec, hand, budget, check_every, popsize, methods, devices=(1,)):
    gmap, train, verify_batch = problem_from_spec(spec._replace(axes=tuple(axes)), hand)
    theta0 = gmap.theta0()
    compile_s, results, costs = {}, {}, {}
    for n_dev in devices:
        cfg = dataclasses.replace(spec.loss, host_devices=n_dev)
        tag = "" if n_dev == 1 else f"/{n_dev}dev"
        c, res, cost, forward_s, lam = _race(gmap, train, verify_batch, theta0, cfg, budget, check_every,
                                             popsize, methods, tag, spec.learning_rate)
        compile_s.update(c)
        results.update(res)
        costs[n_dev] = cost
        if n_dev == devices[0]:
            forward_one = forward_s
    return _report(gmap, train, results, compile_s, costs[devices[0]], forward_one, lam, budget, spec.loss,
                   {n: costs[n] for n in devices[1:] if costs[n]})


def _race(gmap, train, verify_batch, theta0, cfg, budget, check_every, popsize, methods, tag, learning_rate):
    lam = popsize or 4 + int(3 * np.log(gmap.size))
    compile_s, results = {}, {}

    t = time.perf_counter()
    verify(gmap.gains(theta0), verify_batch)
    jax.block_until_ready(_lm_residuals(theta0, gmap, train, cfg))
    compile_s["verify_and_forward" + tag] = time.perf_counter() - t
    if {"lm", "lm_exact", "lm_check2"} & set(methods):
        t = time.perf_counter()
        jax.block_until_ready(_lm_jacobian(theta0, gmap, train, cfg))
        compile_s["lm" + tag] = time.perf_counter() - t
    for name in INEXACT:
        if name in methods and not tag:  # the inexact Jacobians run on one device
            t = time.perf_counter()
            jax.block_until_ready(_lm_jacobian(theta0, gmap, train, dataclasses.replace(cfg, **INEXACT[name])))
            compile_s[name] = time.perf_counter() - t
    if "adam" in methods and not tag:  # the reverse pass is not split: one run of Adam is enough
        t = time.perf_counter()
        jax.block_until_ready(_loss_and_grad(theta0, gmap, train, cfg, None))
        compile_s["adam"] = time.perf_counter() - t
    if "cma" in methods:
        t = time.perf_counter()
        jax.block_until_ready(_population_loss(jnp.tile(theta0, (lam, 1)), gmap, train, cfg))
        compile_s["cma" + tag] = time.perf_counter() - t
    # on several devices only the Jacobian is split: its cost is measured, the reverse pass is not again
    cost = (derivative_cost(gmap, train, cfg, theta0, reverse=not tag)
            if ({"lm", "adam"} <= set(methods) or (tag and "lm" in methods)) else None)
    forward_s = cost["forward_s"] if cost else _median_seconds(lambda: _lm_residuals(theta0, gmap, train, cfg))

    if "lm" in methods:
        results["lm" + tag] = lm_tune(gmap, train, cfg, steps=1000, verify_batch=verify_batch, check_every=1,
                                stop_at_target=True, max_seconds=budget, options=LM_OPTIONS)
    if "lm_check2" in methods:  # the same LM, its hard check after every second accepted step only
        results["lm_check2" + tag] = lm_tune(gmap, train, cfg, steps=1000, verify_batch=verify_batch, check_every=2,
                                       stop_at_target=True, max_seconds=budget, options=LM_OPTIONS)
    for name, fields in INEXACT.items():  # lm_check2 steered by an inexact Jacobian; exact trials and checks
        if name in methods and not tag:
            results[name] = lm_tune(gmap, train, dataclasses.replace(cfg, **fields), steps=1000,
                                    verify_batch=verify_batch, check_every=2, stop_at_target=True,
                                    max_seconds=budget, options=LM_OPTIONS)
    if "lm_exact" in methods:  # the solver before Broyden updates: a true Jacobian after every accepted step
        results["lm_exact" + tag] = lm_tune(gmap, train, cfg, steps=1000, verify_batch=verify_batch, check_every=1,
                                      stop_at_target=True, max_seconds=budget,
                                      options=LMOptions(ftol=1e-3, broyden=False))
    if "adam" in methods and not tag:
        results["adam"] = tune(gmap, train, cfg, steps=100000, learning_rate=learning_rate,
                               verify_batch=verify_batch, check_every=check_every, stop_at_target=True,
                               max_seconds=budget)
    if "cma" in methods:
        results["cma" + tag] = cma_tune(gmap, train, cfg, max_evaluations=10**9, sigma0=0.3, popsize=lam,
                                  verify_batch=verify_batch, check_every=max(1, check_every // 4),
                                  stop_at_target=True, max_seconds=budget)
    # forward-rollout equivalents are in units of one single-device forward evaluation of the batch
    summ = {k: _summary(v, forward_s, train.size) for k, v in results.items()}
    return compile_s, summ, cost, forward_s, lam


def _report(gmap, train, summ, compile_s, cost, forward_s, lam, budget, cfg, split_costs):
    def best(names):
        got = [(summ[n]["seconds_to_target"], n) for n in names if n in summ
               and summ[n]["seconds_to_target"] is not None]
        return min(got)[1] if got else next((n for n in names if n in summ), None)

    grads = [n for n in summ if n.split("/")[0] in ("lm", "lm_check2", "lm_exact", "adam", *INEXACT)]
    g, c = best(grads), best([n for n in summ if n.split("/")[0] == "cma"])
    pick = lambda name, key: None if name is None else summ[name][key]  # noqa: E731
    return {
        "n_params": gmap.size,
        "grad_method": g, "baseline_method": c,
        "grad_seconds_to_target": pick(g, "seconds_to_target"),
        "baseline_seconds_to_target": pick(c, "seconds_to_target"),
        "grad_rollouts": pick(g, "rollouts_to_target"),
        "baseline_rollouts": pick(c, "rollouts_to_target"),
        "baseline": f"CMA-ES (cma {__import__('cma').__version__}), population {lam}, sigma0 0.3 in log-gains, "
                    "on the sum of squares of the residuals",
        "grad_final": pick(g, "final"),
        "baseline_final": pick(c, "final"),
        "grad_steps": pick(g, "iterations"), "baseline_generations": pick(c, "iterations"),
        "grad_seconds_total": pick(g, "seconds_total"), "baseline_seconds_total": pick(c, "seconds_total"),
        "grad_rollouts_total": pick(g, "rollouts_total"), "baseline_rollouts_total": pick(c, "rollouts_total"),
        "compile_seconds": compile_s, "budget_s": budget, "load_1min": os.getloadavg()[0],
        "layout": {"vectorised": cfg.vectorised, "compiler_options": cfg.compiler_options,
                   "unroll_substeps": cfg.unroll_substeps},
        "batch_members": train.size,
        "methods": summ, "derivative_cost": cost, "forward_seconds": forward_s,
        "split_derivative_cost": {str(n): v for n, v in split_costs.items()}, "host_devices": len(jax.devices()),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--budget-s", type=float, default=240.0, help="wall-time budget per method and problem")
    ap.add_argument("--check-every", type=int, default=5, help="gradient steps between hard checks "
                    "(CMA checks every check_every/4 generations: a generation costs ~4 gradient steps)")
    ap.add_argument("--popsize", type=int, help="CMA-ES population (default 4 + 3 ln n)")
    ap.add_argument("--layout", choices=("tree", "vec", "vec_opts"), default=None,
                    help="plant layout and compile options of every method's loss (LossConfig.vectorised, "
                         ".compiler_options; default: the tuning file's)")
    ap.add_argument("--methods", default="lm,adam,cma", help="comma-separated subset of lm, lm_check2 (LM, hard check every second step), "
                    "lm_exact (LM without Broyden updates), lm_shared, lm_coarse, lm_shared_coarse, lm_coarse2, lm_coarse1 "
                    "(lm_check2 on an inexact Jacobian), adam, cma")
    ap.add_argument("--lm-options", default="", help="LMOptions fields for lm and lm_check2 over lm_tune's own, "
                    "e.g. damping0=1.0,max_broyden=2,ratio_damping=false")
    ap.add_argument("--sizes", default="8,20", help="the problems to race: 8 (pitch and yaw gains free), 20 (all)")
    ap.add_argument("--loss-options", default="", help="LossConfig fields for every method, e.g. unroll_substeps=10")
    ap.add_argument("--host-devices", default="1", help="comma list of device counts to run every method on "
                    "(e.g. 1,2: LM's Jacobian and CMA-ES's population split over 2 XLA CPU devices)")
    args = ap.parse_args()
    devices = tuple(int(x) for x in args.host_devices.split(","))
    if any(d < 1 for d in devices) or max(devices) > len(jax.devices()):
        ap.error(f"--host-devices: counts from 1 to {len(jax.devices())}, got {args.host_devices}")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if args.lm_options:
        global LM_OPTIONS
        try:
            LM_OPTIONS = parse_lm_options(args.lm_options)
        except ValueError as exc:
            ap.error(str(exc))
    known = ("lm", "lm_check2", "lm_exact", "adam", "cma", *INEXACT)
    bad = [m for m in methods if m not in known]
    if bad or not methods:
        ap.error(f"--methods: unknown {bad or methods}; choose from {', '.join(known)}")
    # the nominal problem: the paper vehicle only (the file's robustness sets are tune_gains.py's),
    # noise seeds 0 and 1: 3 commands x 2 seeds = 6 members
    full = io.load_tuning(SCENARIO)
    spec = full._replace(plants=full.plants[:1], seeds=(0, 1))
    if args.layout is not None:  # the same loss for every method: only its compiled layout moves
        spec = spec._replace(loss=dataclasses.replace(spec.loss, vectorised=args.layout != "tree",
                                                      compiler_options=args.layout == "vec_opts"))
    if args.loss_options:
        try:
            spec = spec._replace(loss=dataclasses.replace(spec.loss, **parse_loss_options(args.loss_options)))
        except (ValueError, TypeError) as exc:
            ap.error(f"--loss-options: {exc}")
    hand = io.load_gains(HAND)
    problems = {8: ("pitch", "yaw"), 20: AXES}
    sizes = [int(x) for x in args.sizes.split(",")]
    if not sizes or any(n not in problems for n in sizes):
        ap.error(f"--sizes: a comma list of 8 and 20, got {args.sizes!r}")
    out = [run(problems[n], spec, hand, args.budget_s, args.check_every, args.popsize, methods, devices)
           for n in sizes]
    if args.json:
        print(json.dumps(out, allow_nan=False))
        return
    f = lambda x, p=1: "not reached" if x is None else f"{x:.{p}f}"  # noqa: E731
    for r in out:
        print(f"{r['n_params']} free gains, batch of {r['batch_members']} rollouts, budget {r['budget_s']:.0f} s, "
              f"one forward evaluation of the batch {1e3 * r['forward_seconds']:.1f} ms:")
        for name, m in r["methods"].items():
            fin = m["final"]
            print(f"  {name:4s}: to target {f(m['seconds_to_target'])} s "
                  f"({f(m['forward_equivalents_to_target'], 0)} forward rollouts' worth; "
                  f"{m['iterations_to_target']} iterations; compile {r['compile_seconds'].get(name, 0):.0f} s); "
                  f"{fin['members_meeting']}/{fin['members']} members meet")
        if r["grad_seconds_to_target"] and r["baseline_seconds_to_target"]:
            print(f"  best gradient ({r['grad_method']}) vs CMA-ES ({r['baseline_method']}): "
                  f"{r['baseline_seconds_to_target'] / r['grad_seconds_to_target']:.1f}x wall")
        for c in [r["derivative_cost"], *r["split_derivative_cost"].values()]:
            if c:
                rev = f"reverse/forward {c['reverse_over_forward']:.1f}, " if "reverse_s" in c else ""
                print(f"  derivative cost on {c['host_devices']} device(s): {rev}"
                      f"jacfwd({c['tangents']})/forward {c['jacfwd_over_forward']:.1f}")


if __name__ == "__main__":
    main()
