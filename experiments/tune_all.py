"""One Levenberg-Marquardt tune over every batch the issue's targets need at once.

    python experiments/tune_all.py [--axes sway,yaw] [--steps 12] [--start FILE] [--out FILE]
                                   [--surge-n-factor 1] [--pump-weight 1] [--command-filter TAU] [--json]

The parts (:class:`jaxauv.tune.Batches`, each its own ``vmap``; sensors on and
off cannot share one): the Table X commands with perfect sensing on every
Table II set (2 % band, the other sets held to 2x settle and 15 %), the same
with sensors on on the paper vehicle (5 % band, the file's seeds), both
Table IV sets with perfect sensing on every Table II set (table4_perfect.toml)
and with sensors on on the paper vehicle (table4_robust.toml, with the pump
activity residual, ``--pump-weight``).  The hard-logic verification of the
same parts (the tuner's seeds) keeps the best gains seen; the figures to
quote come from ``experiments/tune_targets.py`` on unseen seeds.
``--surge-n-factor`` scales the start's surge derivative filter N (surge has
no step target: its derivative path only differentiates the speed reading's
noise, which drives the surge pump).  ``--command-filter`` sets the
controller's command low-pass (one time constant [s] or five in AXES order)
on every scenario of every part, training and check alike: the gains are
tuned for the controller they will run with.
"""

import argparse
import dataclasses
import json
import os
import sys
import time

import jax.numpy as jnp
import numpy as np

from jaxauv import io
from jaxauv.jets import AXES
from jaxauv.lm import LMOptions
from jaxauv.pid import Gains
from jaxauv.tune import Batches, GainMap, for_gradients, lm_tune, make_batch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from tune_targets import command_filter_arg, load  # noqa: E402  (one definition of the filter option)


def parts(pump_weight: float, weights=(1.0, 1.0, 1.0, 1.0), table4_horizon_s=None, command_filter=None):
    """(train Batches, verify Batches, names, control period, loss config) over the four parts."""
    t10 = load("table10.toml", command_filter)
    t4 = load("table4_perfect.toml", command_filter)
    t4s = load("table4_robust.toml", command_filter)
    if table4_horizon_s is not None:
        # the relaxed settle targets of the other sets (40 s) lie past the files' 30 s horizon
        ticks = int(round(table4_horizon_s / float(np.asarray(t4.scenario.control_period))))
        t4, t4s = t4._replace(horizon_ticks=ticks), t4s._replace(horizon_ticks=ticks)
    train, check, names, cfgs = [], [], [], []

    def add(name, spec, sensors, band, plants, seeds, cfg):
        def relaxed(targ, p):
            return targ if p == 0 else targ.relaxed(spec.robust_settle_factor, spec.robust_overshoot_pct)
        cases = [(n, s if sensors else dataclasses.replace(s, sensors=None), t.with_band(band)) for n, s, t in spec.cases]
        check.append(make_batch(cases, plants, seeds, relaxed=relaxed))
        train.append(make_batch([(n, for_gradients(s, horizon_ticks=spec.horizon_ticks), t) for n, s, t in cases],
                                plants, seeds, relaxed=relaxed))
        names.append(name)
        cfgs.append(cfg)

    add("Table X perfect", t10, False, 2.0, t10.plants, [0], t10.loss)
    add("Table X sensors", t10, True, 5.0, t10.plants[:1], t10.seeds, t10.loss)
    add("Table IV perfect", t4, False, 2.0, t4.plants, [0], t4.loss)
    add("Table IV sensors", t4s, True, 5.0, t4s.plants[:1], t4s.seeds,
        dataclasses.replace(t4s.loss, pump_weight=pump_weight))
    return (Batches(parts=tuple(train), weights=tuple(weights), configs=tuple(cfgs)), Batches(parts=tuple(check)), names,
            float(np.asarray(t10.scenario.control_period)), t10.loss)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--axes", default="sway,yaw")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--start", default="recommended")
    ap.add_argument("--out")
    ap.add_argument("--surge-n-factor", type=float, default=1.0)
    ap.add_argument("--pump-weight", type=float, default=1.0)
    ap.add_argument("--weights", default="1,1,1,1", help="loss weight of each part, in the order above")
    ap.add_argument("--table4-horizon-s", type=float, help="training horizon of the Table IV parts (default the files')")
    ap.add_argument("--ftol", type=float, default=1e-3, help="LM stops when a step gains less than this fraction")
    ap.add_argument("--command-filter", type=command_filter_arg, default=None,
                    help="command low-pass time constant [s], one or five (AXES order); default: the files'")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    start = io.recommended_gains() if args.start == "recommended" else io.load_gains(args.start)
    if args.surge_n_factor != 1.0:
        n = np.asarray(start.N).copy()
        n[AXES.index("surge")] *= args.surge_n_factor
        start = Gains(P=start.P, I=start.I, D=start.D, N=jnp.asarray(n, start.N.dtype))
    train, check, names, period, cfg = parts(args.pump_weight, [float(w) for w in args.weights.split(",")],
                                             args.table4_horizon_s, args.command_filter)
    gmap = GainMap.for_axes(start, tuple(args.axes.split(",")), period)
    t0 = time.perf_counter()

    def progress(step, cost, _aux, _lam):
        print(f"step {step}: cost {cost:.5g} ({time.perf_counter() - t0:.0f} s)", flush=True)
    res = lm_tune(gmap, train, cfg, steps=args.steps, verify_batch=check, check_every=1, progress=progress,
                  options=LMOptions(ftol=args.ftol))
    wall = time.perf_counter() - t0
    rep, rep0 = res.report, res.start_report
    per_part, i = [], 0
    for name, b in zip(names, check.parts):
        sl = slice(i, i + b.size)
        per_part.append({"part": name, "members": b.size, "start_meeting": int(np.sum(rep0.meets[sl])),
                         "result_meeting": int(np.sum(rep.meets[sl])),
                         "result_worst_pump_pct": float(np.max(rep.pump_activity_pct[sl]))})
        i += b.size
    doc = {"command_filter_s": args.command_filter, "wall_s": wall, "iterations": len(res.history),
           "improved": res.improved, "parts": per_part,
           "start_score": list(rep0.score()), "result_score": list(rep.score()), "gains": res.gains.to_dict(),
           "history": [{k: h[k] for k in ("step", "loss", "seconds")} for h in res.history]}
    if args.out:
        io.save_gains(res.gains, args.out)
    print(json.dumps(doc) if args.json else json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
