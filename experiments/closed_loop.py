"""Table IV command sets 1 and 2 against the -0.05 m/s opposing flow (paper Figs. 10-11).

    python experiments/closed_loop.py [--json] [--out DIR] [--duration 60]

Runs, on the hard switching logic and perfect sensing:
  * the paper's Table VI gains as printed, with the paper's controller: PID on
    the error, flow command (thrust grows as the square of the PID output),
    each pump clipped on its own;
  * Table VI read with its first two columns swapped (Kp <-> Ki), the reading
    the doubtful column order suggests, same controller;
  * the project's recommended gains with the defaults (thrust-linearised
    command, desaturating mixer, derivative on measurement).
and the recommended gains again with the sensor chain on (IMU + sonar
triangulation, fused by the Kalman filter or by the paper's 15 s sliding
average).  Prints per-axis 2 % settling time and overshoot, measured on the
true state, beside the paper's ~40 s, and for the sensor runs where the final
error comes from (the controller's offset in its own measurement, and the
estimator's bias and noise); writes comparison figures when --out is given.
"""

import argparse
import json
import os

import equinox as eqx
import jax
import numpy as np

import jaxauv
from jaxauv.evaluate import error_split, metric_names, run_metrics
from jaxauv.io import paper_gains, recommended_gains
from jaxauv.sensors import make_sensors

PIPE = 0.8  # m: the Table IV poses do not fit a 0.4 m pipe (docs/model.md)
CURRENT = [-0.05, 0.0, 0.0]  # m/s, earth frame: the opposing flow of Table IV
SETS = {"set1": [0.0, 0.1, -0.1, np.radians(10.0), np.radians(5.0)],
        "set2": [0.0, -0.1, 0.1, np.radians(-10.0), np.radians(-5.0)]}


def candidates():
    paper = paper_gains()
    swapped = eqx.tree_at(lambda g: (g.P, g.I), paper, (paper.I, paper.P))
    # the paper's controller: PID on the error, flows proportional to the PID output, each pump clipped
    as_paper = dict(actuation="flow", mixer="clip", derivative_on_measurement=False)
    rec = recommended_gains()
    return {
        "paper_table_vi (paper controller)": (paper, as_paper),
        "paper_swapped_P_I (paper controller)": (swapped, as_paper),
        "recommended, perfect sensing": (rec, dict()),
        "recommended, sensors + Kalman": (rec, dict(sensors=make_sensors())),
        "recommended, sensors + 15 s average": (rec, dict(sensors=make_sensors(estimator="sliding"))),
    }


def surge_hold(traj, after=20.0):
    t = np.asarray(traj.t)
    u = np.asarray(traj.nu)[:, 0]
    return {"max_abs_u_after_20s_mps": float(np.max(np.abs(u[t >= after]))), "final_u_mps": float(u[-1])}


def run(duration):
    vehicle = jaxauv.paper_vehicle()
    results, trajs = {}, {}
    for name, (gains, opts) in candidates().items():
        for sname, sp in SETS.items():
            sc = jaxauv.make_scenario(sp, current=CURRENT, duration=duration, pipe_diameter=PIPE, **opts)
            tr = jaxauv.simulate(vehicle, gains, sc, key=jax.random.key(0))
            m = run_metrics(tr)
            m["surge"] = surge_hold(tr)
            settles = [m[a]["settling_time_s"] for a in ("sway", "heave", "pitch", "yaw")]
            m["all_settled_s"] = None if any(s is None for s in settles) else max(settles)
            if "sensors" in opts:
                m["error_split_last_20s"] = error_split(tr, 20.0)
            results.setdefault(name, {})[sname] = m
            trajs[(name, sname)] = tr
    return results, trajs


def fmt(x, f="{:6.1f}"):
    return "   n/s" if x is None else f.format(x)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out", help="directory for comparison figures")
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    results, trajs = run(args.duration)
    if args.out:
        from jaxauv import plotting
        os.makedirs(args.out, exist_ok=True)
        for sname in SETS:
            runs = {name: trajs[(name, sname)] for name in results}
            png = plotting.comparison_figure(runs, ["surge", "sway", "heave", "pitch", "yaw"],
                                             f"Table IV {sname}, current -0.05 m/s")
            with open(os.path.join(args.out, f"closed_loop_{sname}.png"), "wb") as fh:
                fh.write(png)
    if args.json:
        print(json.dumps(results))
        return
    print(f"Table IV, current -0.05 m/s, {args.duration:.0f} s, hard logic, {PIPE} m pipe, metrics on the true "
          f"state (n/s = not settled inside the run; paper: ~40 s)")
    for name, per in results.items():
        print(f"\n{name}")
        print(f"  {'set':5s} {'axis':6s} {'settle_s':>8s} {'OS_%':>7s} {'e_ss':>9s} (m or deg)")
        for sname, m in per.items():
            for axis in ("sway", "heave", "pitch", "yaw"):
                a = m[axis]
                print(f"  {sname:5s} {axis:6s} {fmt(a['settling_time_s']):>8s} {fmt(a['overshoot_pct']):>7s} "
                      f"{fmt(a[metric_names(axis)[-1]], '{:9.4g}'):>9s}")
            s = m["surge"]
            print(f"  {sname:5s} surge  max|u| after 20 s = {s['max_abs_u_after_20s_mps']:.4f} m/s; "
                  f"all four settled by {fmt(m['all_settled_s'])} s; min wall clearance "
                  f"{m['min_wall_clearance_m']:+.3f} m")
            if "error_split_last_20s" in m:
                split = m["error_split_last_20s"]
                for part in ("controller_offset", "estimator_bias", "estimator_std"):
                    vals = []
                    for axis in ("sway", "heave", "pitch", "yaw"):
                        (key, v), = [(k, x) for k, x in split[axis].items() if k.startswith(part)]
                        unit = key.rsplit("_", 1)[1]
                        vals.append(f"{axis} {v * 1e3:+.2f} mm" if unit == "m" else f"{axis} {v:+.2f} {unit}")
                    print(f"  {sname:5s} last 20 s, {part.replace('_', ' '):17s}: {', '.join(vals)}")

if __name__ == "__main__":
    main()
