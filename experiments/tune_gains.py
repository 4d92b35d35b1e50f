"""Paper Table X in simulation: 5 deg pitch, 5 deg yaw and both, paper gains vs tuned gains.

    python experiments/tune_gains.py [--json] [--tuned FILE] [--method lm|adam|cma] [--steps N] [--out FILE]
                                     [--seeds 10] [--first-seed 0] [--two-stage]

Tunes the pitch and yaw gains (8 free) through the closed loop on
``experiments/scenarios/table10.toml`` (sensors on, 5 % band, the five Table
II sets, the file's noise seeds), by default with Levenberg-Marquardt on the
whole batch in one run, from the hand-tuned gains of the core issue, unless
``--tuned`` gives a gains file to evaluate instead.  ``--two-stage`` runs the
recipe the earlier shipped gains came from instead (Adam, the paper vehicle
with seeds 0-2 and no hold term, then the whole batch).  Every figure printed
is measured on the hard switching logic with the quantised sensor chain, on
the true state: the first evaluation seed in the table, and the median and
worst over ``--seeds`` seeds (``--first-seed`` on, default 0..n-1; the tuner
saw the file's seeds) below it, then the same gains on the other Table II sets
against the relaxed targets.  Settling times are in each target's band (the
file's 5 %).  The paper's REF column and refs [22], [23] are quoted from its
Table X.  The bang-bang time is the model's own lower bound
(jaxauv.evaluate.bang_bang_time).
"""

import argparse
import dataclasses
import json
import math
import os
import time

import numpy as np

from jaxauv import io
from jaxauv.evaluate import bang_bang_time
from jaxauv.tune import cma_tune, lm_tune, make_batch, problem_from_spec, tune, verify

HERE = os.path.dirname(os.path.abspath(__file__))
SCENARIO = os.path.join(HERE, "scenarios", "table10.toml")
HAND = os.path.join(HERE, "gains", "hand_tuned.json")

# Paper Table X: criterion -> (pitch REF, [22], [23], yaw REF, [22], [23])
TABLE_X = {
    "target_deg": (5, 0, 0, -5, 0, 0),
    "settling_time_s": (12, 2.3, 5.4, 12, 1.5, 23),
    "overshoot_deg": (0.6, 2.6, -5, -1.5, 1.2, -3.3),
    "rise_time_s": (8, 1, 2.5, 5.3, 0.8, 5.2),
    "initial_deg": (-1, -10, 13, 0, 5, -8),
    "overshoot_pct": (10, 26.5, 38.5, 30, 24, 41),
}


def _row(rep, i, k):
    ts, os_, tr = rep.settling_time_s[i, k], rep.overshoot_pct[i, k], rep.rise_time_s[i, k]
    f = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731
    return {"settling_time_s": f(ts), "overshoot_pct": f(os_), "overshoot_deg": f(os_ / 100 * 5.0),
            "rise_time_s": f(tr), "initial_deg": 0.0, "target_deg": 5.0}


def summarise(rep, n_cases, n_seeds):
    """Per case and stepped axis: first-seed metrics, median and worst over the seeds, pass count."""
    out = {}
    for c in range(n_cases):
        idx = [c * n_seeds + s for s in range(n_seeds)]
        case = rep.labels[idx[0]][0]
        axes = [k for k in range(5) if np.isfinite(rep.overshoot_pct[idx[0], k])]
        entry = {}
        for k in axes:
            ts = np.nan_to_num(rep.settling_time_s[idx, k], nan=np.inf)
            os_ = rep.overshoot_pct[idx, k]
            name = ("surge", "sway", "heave", "pitch", "yaw")[k]
            fin = lambda x: float(x) if np.isfinite(x) else None  # noqa: E731 - never settled: null
            entry[name] = {"seed0": _row(rep, idx[0], k),
                           "settling_time_s_median": fin(np.median(ts)), "settling_time_s_worst": fin(np.max(ts)),
                           "overshoot_pct_median": fin(np.median(os_)), "overshoot_pct_worst": fin(np.max(os_))}
        entry["seeds_meeting_targets"] = int(np.sum(rep.meets[idx]))
        out[case] = entry
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--tuned", help="evaluate this gains file instead of tuning")
    ap.add_argument("--steps", type=int, help="optimiser steps of stage 1 (default: the file's)")
    ap.add_argument("--steps2", type=int, default=120, help="--two-stage: Adam steps of stage 2 (all Table II sets)")
    ap.add_argument("--method", choices=("lm", "adam", "cma"), default="lm", help="search of the one-stage tune")
    ap.add_argument("--two-stage", action="store_true", help="the earlier two-stage Adam recipe")
    ap.add_argument("--out", help="write the tuned gains here")
    ap.add_argument("--seeds", type=int, default=10, help="number of evaluation seeds")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="first evaluation seed (e.g. past the ones a tuning file used)")
    args = ap.parse_args()

    spec = io.load_tuning(SCENARIO)
    hand, paper = io.load_gains(HAND), io.paper_gains()
    tuning = None
    t0 = time.perf_counter()
    if args.tuned:
        tuned = io.load_gains(args.tuned)
    elif not args.two_stage:
        gmap, train, verify_batch = problem_from_spec(spec, hand)
        steps = args.steps or (20 if args.method == "lm" else spec.steps)
        if args.method == "lm":
            res = lm_tune(gmap, train, spec.loss, steps=steps, verify_batch=verify_batch, check_every=1)
        elif args.method == "cma":
            lam = 4 + int(3 * math.log(gmap.size))
            res = cma_tune(gmap, train, spec.loss, max_evaluations=steps * lam, sigma0=0.3, popsize=lam,
                           verify_batch=verify_batch)
        else:
            res = tune(gmap, train, spec.loss, steps=steps, learning_rate=spec.learning_rate,
                       clip_norm=spec.clip_norm, verify_batch=verify_batch, check_every=spec.check_every)
        tuned = res.gains
        tuning = {"wall_s": time.perf_counter() - t0, "method": args.method, "steps": [len(res.history)],
                  "reached": None if res.reached is None else {k: v for k, v in res.reached.items() if k != "theta"},
                  "improved": res.improved, "start_members_meeting": int(np.sum(res.start_report.meets)),
                  "stage2_members_meeting": int(np.sum(res.report.meets)), "stage2_members": len(res.report.meets)}
        if args.out:
            io.save_gains(tuned, args.out)
    else:
        # the two stages the earlier shipped gains came from (docs/model.md section 13): the paper
        # vehicle with seeds 0-2 and no hold term, then the file's whole batch (all Table II sets)
        stage1 = spec._replace(plants=spec.plants[:1], seeds=(0, 1, 2),
                               loss=dataclasses.replace(spec.loss, hold_weight=0.0))
        gmap, train, verify_batch = problem_from_spec(stage1, hand)
        res1 = tune(gmap, train, stage1.loss, steps=args.steps or spec.steps, learning_rate=spec.learning_rate,
                    clip_norm=spec.clip_norm, verify_batch=verify_batch, check_every=spec.check_every)
        gmap, train, verify_batch = problem_from_spec(spec, res1.gains)
        res = tune(gmap, train, spec.loss, steps=args.steps2, learning_rate=spec.learning_rate,
                   clip_norm=spec.clip_norm, verify_batch=verify_batch, check_every=spec.check_every)
        tuned = res.gains
        tuning = {"wall_s": time.perf_counter() - t0, "steps": [len(res1.history), len(res.history)],
                  "reached": None if res.reached is None else {k: v for k, v in res.reached.items() if k != "theta"},
                  "stage2_members_meeting": int(np.sum(res.report.meets)), "stage2_members": len(res.report.meets)}
        if args.out:
            io.save_gains(tuned, args.out)

    eval_seeds = range(args.first_seed, args.first_seed + args.seeds)
    batch = make_batch(spec.cases, spec.plants[:1], eval_seeds)
    results = {name: summarise(verify(g, batch), len(spec.cases), args.seeds)
               for name, g in (("paper", paper), ("hand_tuned", hand), ("tuned", tuned))}
    # the same tuned gains on every Table II set, against the relaxed targets (2x settle, 15 % overshoot)
    robust = {}
    for pname, veh in spec.plants[1:]:
        rb = make_batch([(n, s, t.relaxed(spec.robust_settle_factor, spec.robust_overshoot_pct))
                         for n, s, t in spec.cases], [(pname, veh)], eval_seeds)
        robust[pname] = summarise(verify(tuned, rb), len(spec.cases), args.seeds)
    bb = {axis: bang_bang_time(spec.vehicle, axis, math.radians(5.0)) for axis in ("pitch", "yaw")}
    doc = {"results": results, "robust_sets": robust, "bang_bang_time_s": bb, "table_x": TABLE_X, "tuning": tuning,
           "tuned_gains": tuned.to_dict(), "seeds": args.seeds, "first_seed": args.first_seed}
    if args.json:
        print(json.dumps(doc, allow_nan=False))
        return
    single = {"pitch": "pitch 5 deg", "yaw": "yaw 5 deg"}
    print(f"Table X, simulated (hard logic, sensors on, seed {args.first_seed}; paper columns quoted):")
    head = f"{'criterion':18s} {'REF':>6s} {'[22]':>6s} {'[23]':>6s} {'paperG':>7s} {'hand':>7s} {'tuned':>7s}"
    for j, axis in enumerate(("pitch", "yaw")):
        print(f"\n{axis.upper()}\n{head}")
        for crit, vals in TABLE_X.items():
            sims = []
            for g in ("paper", "hand_tuned", "tuned"):
                v = results[g][single[axis]][axis]["seed0"][crit]
                sims.append("  never" if v is None else f"{v:7.2f}")
            print(f"{crit:18s} {vals[3 * j]:6.1f} {vals[3 * j + 1]:6.1f} {vals[3 * j + 2]:6.1f} " + " ".join(sims))
        t = results["tuned"][single[axis]][axis]
        print(f"bang-bang minimum {bb[axis]:.2f} s; tuned settles in {t['seed0']['settling_time_s'] or float('nan'):.2f} s "
              f"= {(t['seed0']['settling_time_s'] or float('nan')) / bb[axis]:.2f}x it")
    print(f"\nOver {args.seeds} noise seeds {args.first_seed}-{args.first_seed + args.seeds - 1} "
          f"(median / worst; the tuner saw seeds {list(spec.seeds)}):")
    for g in ("paper", "hand_tuned", "tuned"):
        for case, entry in results[g].items():
            f = lambda x, p: "never" if x is None else f"{x:.{p}f}"  # noqa: E731
            parts = [f"{a} Ts {f(e['settling_time_s_median'], 2)}/{f(e['settling_time_s_worst'], 2)} s "
                     f"OS {f(e['overshoot_pct_median'], 1)}/{f(e['overshoot_pct_worst'], 1)} %"
                     for a, e in entry.items() if a != "seeds_meeting_targets"]
            print(f"  {g:10s} {case:18s} {'; '.join(parts)}  [{entry['seeds_meeting_targets']}/{args.seeds} meet]")
    print(f"\nTuned gains on the other Table II sets (targets {spec.robust_settle_factor:g}x settle time, "
          f"{spec.robust_overshoot_pct:g} % overshoot; median / worst over the seeds):")
    for pname, res in robust.items():
        for case, entry in res.items():
            f = lambda x, p: "never" if x is None else f"{x:.{p}f}"  # noqa: E731
            parts = [f"{a} Ts {f(e['settling_time_s_median'], 2)}/{f(e['settling_time_s_worst'], 2)} s "
                     f"OS {f(e['overshoot_pct_median'], 1)}/{f(e['overshoot_pct_worst'], 1)} %"
                     for a, e in entry.items() if a != "seeds_meeting_targets"]
            print(f"  {pname:12s} {case:18s} {'; '.join(parts)}  [{entry['seeds_meeting_targets']}/{args.seeds} meet]")
    if tuning:
        print(f"\ntuning ({tuning.get('method', 'adam, two stages')}): {tuning['steps']} steps in "
              f"{tuning['wall_s']:.0f} s incl. compile; the result met {tuning['stage2_members_meeting']}/"
              f"{tuning['stage2_members']} members of its batch")


if __name__ == "__main__":
    main()
