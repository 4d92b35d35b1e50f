"""CMA-ES on the hard switching logic itself, over many noise seeds: can the gains buy seed robustness?

    python experiments/hard_cma.py [--scenario experiments/scenarios/table10.toml] [--gains START.json]
                                   [--train-seeds 0-7] [--test-seeds 10-19] [--seconds 240]
                                   [--out gains.json] [--json]

The gradient tuner differentiates the smooth logic; here CMA-ES (the ``cma``
package, ``pip install ".[experiments]"``) scores each candidate directly with
:func:`jaxauv.tune.verify`, the hard logic with the quantised sensors, on the
file's cases for the nominal vehicle and every training seed, over the log of
the free gains (:class:`jaxauv.tune.GainMap`, the file's ``tune`` axes).  The
score per member and stepped axis is (settling time - 0.9 target)_+^2 +
10 (overshoot % - 0.9 target)_+^2 (a run that never settles counts as the run's
length plus 5 s), mean plus 0.3 x worst over the members, minus 2 per member
meeting all its targets.  Prints how many members meet their targets for the
start and the best gains on the training seeds and on unseen test seeds;
``--out`` writes the best gains (for ``tune_gains.py --tuned FILE``).
"""

import argparse
import json
import time

import jax.numpy as jnp
import numpy as np

from _args import seed_list
from jaxauv import io
from jaxauv.tune import GainMap, make_batch, verify


def score(report, targets, run_s):
    # an axis is stepped where its overshoot is defined; an infinite target gives a zero term
    stepped = np.isfinite(report.overshoot_pct)
    ts = np.nan_to_num(report.settling_time_s, nan=run_s + 5.0)
    os_ = np.nan_to_num(report.overshoot_pct, nan=0.0)
    pen = (np.maximum(ts - 0.9 * np.asarray(targets.settling_time_s), 0.0) ** 2
           + 10.0 * np.maximum(os_ - 0.9 * np.asarray(targets.overshoot_pct), 0.0) ** 2)
    per_member = np.sum(np.where(stepped, pen, 0.0), axis=1)
    return float(per_member.mean() + 0.3 * per_member.max() - 2.0 * np.sum(report.meets))


def main():
    import cma

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="experiments/scenarios/table10.toml")
    ap.add_argument("--gains", default=None, help="start gains (default: the recommended gains)")
    ap.add_argument("--train-seeds", type=seed_list, default=list(range(8)))
    ap.add_argument("--test-seeds", type=seed_list, default=list(range(10, 20)))
    ap.add_argument("--seconds", type=float, default=240.0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    spec = io.load_tuning(args.scenario)
    start = io.recommended_gains() if args.gains is None else io.load_gains(args.gains)
    gmap = GainMap.for_axes(start, spec.axes, float(np.asarray(spec.scenario.control_period)))
    train = make_batch(spec.cases, spec.plants[:1], args.train_seeds)
    test = make_batch(spec.cases, spec.plants[:1], args.test_seeds)
    targets = train.targets
    run_s = float(np.asarray(spec.scenario.duration))
    dtype = gmap.base.P.dtype

    def evaluate(theta):
        return score(verify(gmap.gains(jnp.asarray(theta, dtype)), train), targets, run_s)

    x0 = np.asarray(gmap.theta0(), np.float64)
    t0 = time.perf_counter()
    best = (evaluate(x0), x0)
    start_score = best[0]
    es = cma.CMAEvolutionStrategy(x0, 0.3, {"popsize": 12, "seed": 1, "verbose": -9})
    generations = 0
    while time.perf_counter() - t0 < args.seconds and not es.stop():
        xs = es.ask()
        vals = [evaluate(x) for x in xs]
        es.tell(xs, vals)
        generations += 1
        i = int(np.argmin(vals))
        if vals[i] < best[0]:
            best = (vals[i], np.asarray(xs[i]))
    tuned = gmap.gains(jnp.asarray(best[1], dtype))
    result = {"seconds": time.perf_counter() - t0, "generations": generations, "score_start": start_score,
              "score_best": best[0], "free": gmap.names(), "train_seeds": args.train_seeds,
              "test_seeds": args.test_seeds, "tuned_gains": tuned.to_dict()}
    for label, g in (("start", gmap.gains(jnp.asarray(x0, dtype))), ("best", tuned)):
        for split, batch in (("train", train), ("test", test)):
            rep = verify(g, batch)
            result[f"{label}_{split}_members_meeting"] = f"{int(np.sum(rep.meets))}/{batch.size}"
            per_case = {}
            for (case, _, _), ok in zip(batch.labels, rep.meets):
                per_case.setdefault(case, [0, 0])
                per_case[case][0] += int(ok)
                per_case[case][1] += 1
            result[f"{label}_{split}_per_case"] = {c: f"{a}/{n}" for c, (a, n) in per_case.items()}
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(io.gains_json(tuned, args.out))
    if args.json:
        print(json.dumps(result))
        return
    print(f"CMA-ES on the hard logic over {', '.join(gmap.names())}: {generations} generations in "
          f"{result['seconds']:.0f} s, score {start_score:.1f} -> {best[0]:.1f}")
    for label in ("start", "best"):
        for split in ("train", "test"):
            print(f"  {label:5s} {split:5s} seeds: {result[f'{label}_{split}_members_meeting']} members meet "
                  f"({', '.join(f'{c} {v}' for c, v in result[f'{label}_{split}_per_case'].items())})")
    print(json.dumps(result["tuned_gains"]))


if __name__ == "__main__":
    main()
