"""Table IV: does integral action on sway and heave remove their steady offset?  A grid search.

    python experiments/lateral_integral_search.py [--sway-i 0.05,0.5,1.5,4] [--heave-i 0,0.5,1.5,4]
                                                  [--seeds 3] [--json]

The recommended gains leave sway (I = 0.05) and heave (I = 0) with a steady
offset of 1.3-2 mm in their own measurement against the current (see
``closed_loop.py``'s error split).  This runs both Table IV command sets on the
hard logic, sensors on (``--seeds`` noise seeds) and with perfect sensing, for
every pair of sway and heave integral gains on the grid, the other gains as
recommended, in one vmapped batch each, and prints per pair the median and
worst 2 % settling time (99 = not settled in the 60 s) and the worst
overshoot of each axis, metrics on the true state.
"""

import argparse
import itertools
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxauv
from jaxauv.io import recommended_gains
from jaxauv.metrics import step_info
from jaxauv.sensors import make_sensors

from closed_loop import CURRENT, PIPE
from closed_loop import SETS as TABLE_IV

SETS = np.array(list(TABLE_IV.values()))  # sets 1 and 2
AXES = {"sway": ("eta", 1, 1), "heave": ("eta", 2, 2), "pitch": ("eta", 4, 3), "yaw": ("eta", 5, 4)}
NOT_SETTLED_S = 99.0


def _floats(text):
    return [float(x) for x in text.split(",")]


def search(sway_i, heave_i, seeds, duration=60.0):
    vehicle, base = jaxauv.paper_vehicle(), recommended_gains()
    combos = list(itertools.product(sway_i, heave_i))
    grid = [eqx.tree_at(lambda g: g.I, base, base.I.at[1].set(a).at[2].set(b)) for a, b in combos]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *grid)
    out = {}
    for label, sensors, n_seeds in (("sensors", make_sensors(), seeds), ("perfect", None, 1)):
        sc = jaxauv.make_scenario(SETS[0], current=CURRENT, duration=duration, pipe_diameter=PIPE,
                                  sensors=sensors)
        gi, si, ki = (a.ravel() for a in np.meshgrid(np.arange(len(combos)), np.arange(2), np.arange(n_seeds),
                                                     indexing="ij"))
        gains = jax.tree.map(lambda x: x[gi], stacked)
        sps = jnp.asarray(SETS[si], jnp.result_type(float))
        keys = jax.vmap(jax.random.key)(jnp.asarray(ki))

        def one(g, sp, k, sc=sc, sensors=sensors):
            return jaxauv.rollout(vehicle, g, eqx.tree_at(lambda s: s.setpoint, sc, sp),
                                  key=None if sensors is None else k, vectorised=True)

        tr = jax.jit(jax.vmap(one))(gains, sps, keys)
        t = np.asarray(tr.t)[0]
        clearance = np.asarray(jnp.min(tr.wall_clearance, axis=-1))
        rows = []
        for c, (a, b) in enumerate(combos):
            member = gi == c
            row = {"sway_I": a, "heave_I": b, "min_wall_clearance_m": float(clearance[member].min())}
            for axis, (field, i, col) in AXES.items():
                y = np.asarray(getattr(tr, field))[member][..., i]
                info = step_info(t, y, 0.0, np.asarray(sps)[member][:, col])
                ts = np.nan_to_num(np.asarray(info.settling_time), nan=NOT_SETTLED_S)
                row[axis] = {"settling_time_s_median": float(np.median(ts)), "settling_time_s_worst": float(ts.max()),
                             "overshoot_pct_worst": float(np.max(np.asarray(info.overshoot)))}
            rows.append(row)
        out[label] = rows
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sway-i", type=_floats, default=[0.05, 0.5, 1.5, 4.0])
    ap.add_argument("--heave-i", type=_floats, default=[0.0, 0.5, 1.5, 4.0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = search(args.sway_i, args.heave_i, args.seeds)
    if args.json:
        print(json.dumps(res))
        return
    for label, rows in res.items():
        print(f"{label} (Table IV sets 1-2, hard logic; settle median/worst s, worst overshoot %; "
              f"{NOT_SETTLED_S:.0f} = not settled)")
        for r in rows:
            cells = " | ".join(f"{ax} {r[ax]['settling_time_s_median']:4.1f}/{r[ax]['settling_time_s_worst']:4.1f} "
                               f"{r[ax]['overshoot_pct_worst']:4.1f}%" for ax in AXES)
            print(f"  I sway {r['sway_I']:4.2f} heave {r['heave_I']:4.2f} | {cells} | "
                  f"clearance {r['min_wall_clearance_m']:.3f} m")


if __name__ == "__main__":
    main()
