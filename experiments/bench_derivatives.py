"""Cost of the tuner's derivatives against one forward evaluation, before and after, in one process.

    python experiments/bench_derivatives.py [--axes all|pitch,yaw] [--repeats 5] [--layouts before,after]
        [--derivatives forward,reverse,jacfwd]

The batch of tune_compare.py (table10 on the nominal paper vehicle, sensors
on, smooth logic, seeds 0 and 1: 6 members).  For each rollout layout of the
loss (``before``: the tree carry and the wall contact computed every period;
``wall``: the batch skips the contact when no member is near the wall;
``after``: that and the flat carry, the tuner's default; ``batched``: ``after`` in the batched
plant layout, ``vectorised=True``; ``noremat``: ``after`` without the
checkpointed tick, ``checkpoint_ticks=False``) it times the forward
residuals, value_and_grad of the summed loss (reverse) and the jacfwd of the
residuals (forward mode over the free log-gains): medians of repeated calls
after compilation.  Prints JSON.
"""

import argparse
import dataclasses
import json
import os
import time

import jax
import numpy as np

from jaxauv import io
from jaxauv.jets import AXES
from jaxauv.tune import _lm_jacobian, _lm_residuals, _loss_and_grad, problem_from_spec

HERE = os.path.dirname(os.path.abspath(__file__))
LAYOUTS = {"before": dict(skip_far=False, flat_carry=False), "wall": dict(skip_far=True, flat_carry=False),
           "after": dict(skip_far=True, flat_carry=True),
           "batched": dict(skip_far=True, flat_carry=True, vectorised=True),
           "noremat": dict(skip_far=True, flat_carry=True, checkpoint_ticks=False)}


def median_seconds(fn, repeats):
    t = time.perf_counter()
    jax.block_until_ready(fn())
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times)), compile_s


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--axes", default="all", help="free axes: all (20 gains) or a comma list, e.g. pitch,yaw")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--layouts", default="before,after", help=f"comma list of {', '.join(LAYOUTS)}")
    ap.add_argument("--derivatives", default="forward,reverse,jacfwd",
                    help="comma list of what to time (forward is always timed: the ratios need it)")
    args = ap.parse_args()
    which = set(args.derivatives.split(","))
    bad = [x for x in args.layouts.split(",") if x not in LAYOUTS] + sorted(which - {"forward", "reverse", "jacfwd"})
    if bad:
        ap.error(f"unknown layout or derivative {bad}")
    full = io.load_tuning(os.path.join(HERE, "scenarios", "table10.toml"))
    spec = full._replace(plants=full.plants[:1], seeds=(0, 1))
    axes = AXES if args.axes == "all" else tuple(args.axes.split(","))
    hand = io.load_gains(os.path.join(HERE, "gains", "hand_tuned.json"))
    gmap, train, _ = problem_from_spec(spec._replace(axes=axes), hand)
    th = gmap.theta0()
    out = {"tangents": gmap.size, "members": train.size}
    for name in args.layouts.split(","):
        cfg = dataclasses.replace(spec.loss, **LAYOUTS[name])
        row = {"load_1min": os.getloadavg()[0]}
        row["forward_s"], row["forward_compile_s"] = median_seconds(
            lambda: _lm_residuals(th, gmap, train, cfg), args.repeats)
        if "reverse" in which:
            row["reverse_s"], row["reverse_compile_s"] = median_seconds(
                lambda: _loss_and_grad(th, gmap, train, cfg, None), args.repeats)
            row["reverse_over_forward"] = row["reverse_s"] / row["forward_s"]
        if "jacfwd" in which:
            row["jacfwd_s"], row["jacfwd_compile_s"] = median_seconds(
                lambda: _lm_jacobian(th, gmap, train, cfg), args.repeats)
            row["jacfwd_over_forward"] = row["jacfwd_s"] / row["forward_s"]
        out[name] = row
        print(json.dumps({name: row}), flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
