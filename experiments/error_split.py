"""Where a tuning file's misses come from: the controller's offset against the estimator's error.

    python experiments/error_split.py [--scenario experiments/scenarios/table10.toml]
                                      [--gains jaxauv/data/recommended_gains.json] [--seeds 0-9]
                                      [--window-s 9] [--json]

Runs every ``[[cases]]`` command of the file on its nominal vehicle for each
noise seed (hard logic, sensors as in the file, one vmapped batch) and splits,
over the last ``--window-s`` seconds, each stepped axis's error into the
controller's offset in its own measurement and the estimator's bias and noise
(:func:`jaxauv.evaluate.error_split`), with the peak true error beside the 2 %
band.  For Table X's 15 s runs the default 9 s window is the part after the
6 s pitch target.
"""

import argparse
import json

import jax
import numpy as np

from _args import seed_list
from jaxauv import io
from jaxauv.evaluate import AXIS_UNITS, axis_signal, error_split
from jaxauv.jets import AXES
from jaxauv.simulate import simulate_batch
from jaxauv.tune import make_batch


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="experiments/scenarios/table10.toml")
    ap.add_argument("--gains", default=None, help="gains JSON (default: the recommended gains)")
    ap.add_argument("--seeds", type=seed_list, default=list(range(10)))
    ap.add_argument("--window-s", type=float, default=9.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    spec = io.load_tuning(args.scenario)
    gains = io.recommended_gains() if args.gains is None else io.load_gains(args.gains)
    batch = make_batch(spec.cases, spec.plants[:1], args.seeds)
    trajs = simulate_batch(batch.vehicles, gains, batch.scenarios, keys=batch.keys, in_axes=(0, None, 0))
    rows = {}
    for i, (case, _, seed) in enumerate(batch.labels):
        tr = jax.tree.map(lambda x: x[i], trajs)
        split = error_split(tr, args.window_s)
        t = np.asarray(tr.t)
        last = t >= t[-1] - args.window_s + 1e-9
        for k, axis in enumerate(AXES):
            y = axis_signal(tr, axis)
            sp = float(np.asarray(tr.setpoint)[-1, k])
            if abs(sp - y[0]) <= 1e-9:
                continue
            unit, scale = AXIS_UNITS[axis]
            entry = dict(split[axis])
            entry[f"peak_true_error_{unit}"] = float(scale * np.max(np.abs(y[last] - sp)))
            entry[f"band_{unit}"] = float(scale * 0.02 * abs(sp - y[0]))
            rows.setdefault(f"{case}/{axis}", {})[str(seed)] = entry
    if args.json:
        print(json.dumps(rows))
        return
    print(f"{args.scenario}: last {args.window_s:g} s of each run, hard logic, seeds {args.seeds[0]}-{args.seeds[-1]}")
    for name, per in rows.items():
        print(f"\n{name}")
        for seed, e in per.items():
            unit = next(iter(e)).rsplit("_", 1)[1]
            v = {k.rsplit("_", 1)[0]: x for k, x in e.items()}
            print(f"  seed {seed:>2}: controller offset {v['controller_offset']:+.3f}, estimator bias "
                  f"{v['estimator_bias']:+.3f} (std {v['estimator_std']:.3f}), peak true error "
                  f"{v['peak_true_error']:.3f} against a band of {v['band']:.3f} {unit}")


if __name__ == "__main__":
    main()
