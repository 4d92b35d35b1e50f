"""Table IV with the sensors on: can the sway and heave gains alone reach the 20 s target?

    python experiments/lateral_cma.py [--seconds 240] [--train-seeds 0,1,2] [--test-seeds 3-9] [--json]

CMA-ES (the ``cma`` package, ``pip install ".[experiments]"``) on the *hard*
switching logic over the eight sway and heave gains (log P, I, D, N), the
other gains as recommended.  Each candidate runs both Table IV command sets
against the -0.05 m/s current in the 0.8 m pipe, with the sensor chain on
(the training seeds) and with perfect sensing, in one vmapped batch per
generation; metrics on the true state.  The score per member and axis is
(settling time - target)_+^2 + 10 (overshoot % - 5)_+^2, mean plus 0.3 x worst
over the members, with targets 18 s for sway and heave (sensors and perfect),
12 s for pitch and yaw with perfect sensing (weight 10: what the recommended
gains do now) and 20 s for pitch with the sensors; yaw with the sensors is left
out (its band is below the IMU's drift, docs/model.md §10).  A run that never
settles scores 60 s plus 20 s per band-width of final error.  Prints the best
gains and, on the training and on unseen seeds, each axis's median and worst
settling time, worst overshoot and how many runs settle within 20 s, next to
the recommended gains.
"""

import argparse
import json
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxauv
from jaxauv.io import recommended_gains
from jaxauv.metrics import step_info
from jaxauv.sensors import make_sensors

from _args import seed_list
from closed_loop import CURRENT, PIPE
from closed_loop import SETS as TABLE_IV

SETS = np.array(list(TABLE_IV.values()))  # sets 1 and 2
AXES = {"sway": (1, 1), "heave": (2, 2), "pitch": (4, 3), "yaw": (5, 4)}  # eta index, setpoint column
FREE = np.array([1, 2])  # sway, heave
NEVER_S = 60.0
# (sensors?, axis) -> (target settling time [s], weight); missing: not scored
TARGETS = {(True, "sway"): (18.0, 1.0), (True, "heave"): (18.0, 1.0), (True, "pitch"): (20.0, 1.0),
           (False, "sway"): (18.0, 1.0), (False, "heave"): (18.0, 1.0), (False, "pitch"): (12.0, 10.0),
           (False, "yaw"): (12.0, 10.0)}


class Problem:
    def __init__(self):
        self.vehicle, self.base = jaxauv.paper_vehicle(), recommended_gains()
        kw = dict(current=CURRENT, duration=60.0, pipe_diameter=PIPE)
        self.runs = {True: self._compile(jaxauv.make_scenario(SETS[0], sensors=make_sensors(), **kw)),
                     False: self._compile(jaxauv.make_scenario(SETS[0], **kw))}

    def gains(self, x):
        x = jnp.reshape(x, (2, 4))
        g = self.base
        fields = [jnp.asarray(getattr(g, f)).at[FREE].set(jnp.exp(x[:, i])) for i, f in enumerate("PIDN")]
        return eqx.tree_at(lambda g: (g.P, g.I, g.D, g.N), g, tuple(fields))

    def x0(self):
        g = self.base
        cols = [np.asarray(getattr(g, f))[FREE] for f in "PIDN"]
        cols[1] = np.maximum(cols[1], 1e-2)  # log of a zero integral gain: start it small instead
        return np.log(np.stack(cols, -1)).ravel()

    def _compile(self, sc):
        def one(x, sp, k):
            key = None if sc.sensors is None else jax.random.key(k)
            return jaxauv.rollout(self.vehicle, self.gains(x), eqx.tree_at(lambda s: s.setpoint, sc, sp), key=key,
                                  vectorised=True)
        return jax.jit(jax.vmap(one))

    def metrics(self, X, seeds, sensors):
        """Per candidate (C,) x member (M,): settling time [s] (NEVER_S + 20 per band of final error if
        never), overshoot [%] per axis, and the smallest wall clearance [m]."""
        X = np.atleast_2d(np.asarray(X))
        members = [(s, k) for s in range(2) for k in (seeds if sensors else [0])]
        sp = np.array([SETS[s] for s, _ in members])
        keys = np.array([k for _, k in members])
        c, m = X.shape[0], len(members)
        tr = self.runs[sensors](jnp.asarray(np.repeat(X, m, 0), jnp.result_type(float)),
                                jnp.asarray(np.tile(sp, (c, 1)), jnp.result_type(float)), jnp.asarray(np.tile(keys, c)))
        t = np.asarray(tr.t)[0]
        sps = np.tile(sp, (c, 1))
        out = {}
        for axis, (i, col) in AXES.items():
            y = np.asarray(tr.eta[..., i])
            info = step_info(t, y, 0.0, sps[:, col])
            bands = np.abs(y[:, -1] - sps[:, col]) / (0.02 * np.abs(sps[:, col]))
            ts = np.asarray(info.settling_time)
            out[axis] = (np.where(np.isnan(ts), NEVER_S + 20.0 * bands, ts).reshape(c, m),
                         np.asarray(info.overshoot).reshape(c, m))
        out["clearance"] = np.asarray(jnp.min(tr.wall_clearance, -1)).reshape(c, m)
        return out

    def score(self, X, seeds):
        total = 0.0
        for sensors in (True, False):
            mt = self.metrics(X, seeds, sensors)
            for axis in AXES:
                if (sensors, axis) not in TARGETS:
                    continue
                target, weight = TARGETS[(sensors, axis)]
                ts, os_ = mt[axis]
                pen = weight * (np.maximum(ts - target, 0.0) ** 2 + 10.0 * np.maximum(os_ - 5.0, 0.0) ** 2)
                total = total + pen.mean(1) + 0.3 * pen.max(1)
            total = total + 1e4 * np.maximum(0.05 - mt["clearance"], 0.0).sum(1)
        return total


def summary(problem, x, seeds):
    out = {}
    for sensors in (True, False):
        mt = problem.metrics(x, seeds, sensors)
        out["sensors" if sensors else "perfect"] = {
            axis: {"settling_time_s_median": float(np.median(mt[axis][0])),
                   "settling_time_s_worst": float(mt[axis][0].max()),
                   "overshoot_pct_worst": float(mt[axis][1].max()),
                   "settled_within_20s": f"{int((mt[axis][0] <= 20.0).sum())}/{mt[axis][0].size}"}
            for axis in AXES} | {"min_wall_clearance_m": float(mt["clearance"].min())}
    return out


def main():
    import cma

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=240.0, help="CMA-ES wall-clock budget")
    ap.add_argument("--train-seeds", type=seed_list, default=[0, 1, 2])
    ap.add_argument("--test-seeds", type=seed_list, default=list(range(3, 10)))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    problem = Problem()
    x0 = problem.x0()
    t0 = time.perf_counter()
    es = cma.CMAEvolutionStrategy(x0, 0.5, {"popsize": 16, "seed": 1, "verbose": -9})
    best_score, best = float(problem.score(x0, args.train_seeds)[0]), x0
    start_score, generations = best_score, 0
    while time.perf_counter() - t0 < args.seconds and not es.stop():
        X = np.asarray(es.ask())
        scores = problem.score(X, args.train_seeds)
        es.tell(list(X), scores.tolist())
        generations += 1
        i = int(np.argmin(scores))
        if scores[i] < best_score:
            best_score, best = float(scores[i]), X[i]
    g = problem.gains(best)
    result = {"seconds": time.perf_counter() - t0, "generations": generations,
              "score_start": start_score, "score_best": best_score,
              "gains": {f: [float(v) for v in np.asarray(getattr(g, f))[FREE]] for f in "PIDN"},
              "train_seeds": args.train_seeds, "test_seeds": args.test_seeds,
              "recommended": {"train": summary(problem, x0, args.train_seeds),
                              "test": summary(problem, x0, args.test_seeds)},
              "cma": {"train": summary(problem, best, args.train_seeds),
                      "test": summary(problem, best, args.test_seeds)}}
    if args.json:
        print(json.dumps(result))
        return
    print(f"CMA-ES over the sway/heave gains, hard logic: {generations} generations in {result['seconds']:.0f} s, "
          f"score {start_score:.0f} -> {best_score:.0f}")
    for f in "PIDN":
        print(f"  {f}: sway {result['gains'][f][0]:.4g}, heave {result['gains'][f][1]:.4g}")
    for who in ("recommended", "cma"):
        for split in ("train", "test"):
            for sensing, per in result[who][split].items():
                cells = " | ".join(f"{a} {v['settling_time_s_median']:5.1f}/{v['settling_time_s_worst']:5.1f} s "
                                   f"{v['overshoot_pct_worst']:4.1f}% {v['settled_within_20s']}"
                                   for a, v in per.items() if a in AXES)
                print(f"  {who:11s} {split:5s} {sensing:7s} | {cells} | clearance {per['min_wall_clearance_m']:.3f} m")


if __name__ == "__main__":
    main()
