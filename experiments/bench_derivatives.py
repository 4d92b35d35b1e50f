"""Cost of the tuner's derivatives against one forward evaluation, before and after, in one process.

    python experiments/bench_derivatives.py [--axes all|pitch,yaw] [--repeats 5] [--layouts before,after]
        [--derivatives forward,reverse,jacfwd,split,population,population_split] [--tangents 1,5,10,20]
        [--host-devices 2]   (split and population_split need it)
        [--hlo-stats 2]      (op counts of the compiled primal and of the jvp along 2 tangents)

The batch of tune_compare.py (table10 on the nominal paper vehicle, sensors
on, smooth logic, seeds 0 and 1: 6 members).  For each rollout layout of the
loss (``before``: the tree carry and the wall contact computed every period;
``wall``: the batch skips the contact when no member is near the wall;
``after``: that and the flat carry, the tuner's default; ``batched``: ``after`` in the batched
plant layout, ``vectorised=True``; ``noremat``: ``after`` without the
checkpointed tick, ``checkpoint_ticks=False``; ``unrolled`` / ``unroll2``: ``after`` with the plant's 10 substeps
per tick unrolled fully / by 2, ``unroll_substeps``; ``shared``, ``coarse5``, ``shared_coarse5``: the
inexact Jacobians LM may steer with, ``jacobian_shared_seeds`` and ``jacobian_substeps = 5``
(``coarse1``: 1, what ``jaxauv tune --method lm`` uses), whose
cost is reported as ``lm_jacobian_s``, not as the true ``jacfwd_s``) it times the forward
residuals, value_and_grad of the summed loss (reverse) and the jacfwd of the
residuals (forward mode over the free log-gains): medians of repeated calls
after compilation.  ``split`` is the jacfwd with its tangents split over
``--host-devices`` XLA CPU devices (one per core); ``population`` and
``population_split`` time CMA-ES's population call (``--popsize``) on one
device and split the same way.  ``--tangents 1,5,10,20`` times the residuals'
jvps along the first k unit tangents (how a Jacobian's cost grows with its
width).  ``--hlo-stats K`` counts the kernels (fusions) and the ops the
tangent program adds: the compiled HLO of the forward residuals against that of
their jvp along K tangents (the StableHLO before optimisation in brackets),
with XLA's flop and byte estimates.  Prints JSON.
"""

import argparse
import dataclasses
import json
import os
import sys
import re
import time

from jaxauv._util import host_devices_arg, request_host_devices  # noqa: E402  (starts no backend)

_N_HOST = host_devices_arg(sys.argv[1:], default=1)
request_host_devices(_N_HOST)  # --host-devices must act before the backend starts (XLA reads XLA_FLAGS once)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxauv import io  # noqa: E402
from jaxauv.jets import AXES  # noqa: E402
from jaxauv.tune import _jitted, _lm_jacobian, _lm_residuals, _loss_and_grad, _options, problem_from_spec  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
LAYOUTS = {"before": dict(skip_far=False, flat_carry=False), "wall": dict(skip_far=True, flat_carry=False),
           "after": dict(skip_far=True, flat_carry=True),
           "batched": dict(skip_far=True, flat_carry=True, vectorised=True),
           "noremat": dict(skip_far=True, flat_carry=True, checkpoint_ticks=False),
           "unrolled": dict(skip_far=True, flat_carry=True, unroll_substeps=10),
           "unroll2": dict(skip_far=True, flat_carry=True, unroll_substeps=2),
           # inexact Jacobians for LM (LossConfig.jacobian_*): their cost is reported as lm_jacobian_s, never as jacfwd_s
           "shared": dict(skip_far=True, flat_carry=True, jacobian_shared_seeds=True),
           "coarse5": dict(skip_far=True, flat_carry=True, jacobian_substeps=5),
           "shared_coarse5": dict(skip_far=True, flat_carry=True, jacobian_shared_seeds=True, jacobian_substeps=5),
           "coarse1": dict(skip_far=True, flat_carry=True, jacobian_substeps=1)}  # jaxauv tune's LM default


def median_seconds(fn, repeats, label=""):
    t = time.perf_counter()
    jax.block_until_ready(fn())
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    if label:  # progress on stderr: a long compile later in the row does not hide this figure
        print(json.dumps({label: {"median_s": float(np.median(times)), "compile_s": compile_s,
                                  "load_1min": os.getloadavg()[0]}}), file=sys.stderr, flush=True)
    return float(np.median(times)), compile_s


HLO_OPS = ("fusion", "copy", "transpose", "select", "broadcast", "dynamic-slice", "dynamic-update-slice",
           "gather", "scatter", "sort")


def hlo_stats(jitted, *args) -> dict:
    """Op counts of one compiled program (optimised HLO, and the StableHLO it came from) and XLA's cost estimate."""
    lowered = jitted.lower(*args)
    compiled = lowered.compile()
    compiled = getattr(compiled, "compiled", compiled)  # equinox's wrapper holds jax's
    hlo, stable = compiled.as_text(), lowered.as_text()
    out = {op: len(re.findall(rf"= \S+ {re.escape(op)}\(", hlo)) for op in HLO_OPS}
    stable_names = {"transpose": "transpose", "select": "select", "broadcast": "broadcast_in_dim"}
    for op, name in stable_names.items():
        out[f"{op}_stablehlo"] = len(re.findall(rf"stablehlo\.{name}\b", stable))
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    out["flops"] = float(cost.get("flops", float("nan")))
    out["bytes_accessed"] = float(cost.get("bytes accessed", float("nan")))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--axes", default="all", help="free axes: all (20 gains) or a comma list, e.g. pitch,yaw")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--layouts", default="before,after", help=f"comma list of {', '.join(LAYOUTS)}")
    ap.add_argument("--derivatives", default="forward,reverse,jacfwd",
                    help="comma list of what to time (forward is always timed: the ratios need it)")
    ap.add_argument("--tangents", default="", help="comma list of jvp widths k to time (first k unit tangents)")
    ap.add_argument("--host-devices", type=int, default=_N_HOST, help="XLA CPU devices for split and population_split (default 1: those two need 2)")
    ap.add_argument("--popsize", type=int, default=12, help="CMA-ES population for population(_split)")
    ap.add_argument("--hlo-stats", type=int, default=0, metavar="K",
                    help="op counts of the compiled forward and of its jvp along K tangents (0: none)")
    args = ap.parse_args()
    which = set(args.derivatives.split(","))
    known = {"forward", "reverse", "jacfwd", "split", "population", "population_split"}
    bad = [x for x in args.layouts.split(",") if x not in LAYOUTS] + sorted(which - known)
    if bad:
        ap.error(f"unknown layout or derivative {bad}")
    full = io.load_tuning(os.path.join(HERE, "scenarios", "table10.toml"))
    spec = full._replace(plants=full.plants[:1], seeds=(0, 1))
    axes = AXES if args.axes == "all" else tuple(args.axes.split(","))
    hand = io.load_gains(os.path.join(HERE, "gains", "hand_tuned.json"))
    gmap, train, _ = problem_from_spec(spec._replace(axes=axes), hand)
    th = gmap.theta0()
    out = {"tangents": gmap.size, "members": train.size, "host_devices": len(jax.devices())}
    n_dev = min(args.host_devices, len(jax.devices()))
    for name in args.layouts.split(","):
        cfg = dataclasses.replace(spec.loss, **LAYOUTS[name])
        row = {"load_1min": os.getloadavg()[0]}
        row["forward_s"], row["forward_compile_s"] = median_seconds(
            lambda: _lm_residuals(th, gmap, train, cfg), args.repeats, f"{name}/forward")
        inexact = cfg.jacobian_shared_seeds or cfg.jacobian_substeps
        if "reverse" in which and not inexact:  # the Jacobian options do not touch the reverse pass
            row["reverse_s"], row["reverse_compile_s"] = median_seconds(
                lambda: _loss_and_grad(th, gmap, train, cfg, None), args.repeats, f"{name}/reverse")
            row["reverse_over_forward"] = row["reverse_s"] / row["forward_s"]
        if "jacfwd" in which:  # an inexact Jacobian (only LM's steering) is not the true derivative's cost
            key = "lm_jacobian" if inexact else "jacfwd"
            row[f"{key}_s"], row[f"{key}_compile_s"] = median_seconds(
                lambda: _lm_jacobian(th, gmap, train, cfg), args.repeats, f"{name}/{key}")
            row[f"{key}_over_forward"] = row[f"{key}_s"] / row["forward_s"]
        fns = _jitted(_options(cfg))
        if "split" in which and n_dev > 1:
            row["split_s"], row["split_compile_s"] = median_seconds(
                lambda: fns["jacobian_split"](th, gmap, train, cfg, n_dev), args.repeats)
            row["split_over_forward"] = row["split_s"] / row["forward_s"]
        pop = jnp.tile(th, (args.popsize, 1))
        if "population" in which:
            row["population_s"], row["population_compile_s"] = median_seconds(
                lambda: fns["population"](pop, gmap, train, cfg), args.repeats)
        if "population_split" in which and n_dev > 1:
            row["population_split_s"], row["population_split_compile_s"] = median_seconds(
                lambda: fns["population_split"](pop, gmap, train, cfg, n_dev), args.repeats)
        for k in [int(x) for x in args.tangents.split(",") if x]:
            tans = jnp.eye(gmap.size, dtype=th.dtype)[:k]
            row[f"jvp{k}_s"], row[f"jvp{k}_compile_s"] = median_seconds(
                lambda: fns["jvps"](th, tans, gmap, train, cfg), args.repeats)
            row[f"jvp{k}_over_forward"] = row[f"jvp{k}_s"] / row["forward_s"]
        if args.hlo_stats:
            tans = jnp.eye(gmap.size, dtype=th.dtype)[:args.hlo_stats]
            row["hlo_forward"] = hlo_stats(fns["residuals"], th, gmap, train, cfg)
            row[f"hlo_jvp{args.hlo_stats}"] = hlo_stats(fns["jvps"], th, tans, gmap, train, cfg)
        out[name] = row
        print(json.dumps({name: row}), flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
