"""Identify Table II coefficients (and jet geometry) from synthetic noisy logs; print the recovery errors.

    python experiments/identify_logs.py [--json | --markdown] [--windows 2,5,10,20] [--duration 40]

The logs are closed-loop runs (perfect sensing, recommended gains) of a vehicle whose seven
Table II coefficients are the `paper` set scaled by 0.75-1.35: three runs, each stepping some
axes every 10 s (sway +-0.3 m; heave +-0.3 m; pitch and yaw +-10 deg; surge setpoints in all
three), written through ``io.trajectory_csv`` with white noise on every logged state (2 mm,
0.1 deg, 2 mm/s, 0.1 deg/s).  Every fit starts from the `paper` set.  Printed: error of each
fitted value against the truth and the fit's own relative standard error, for several
multiple-shooting window lengths; with the jet geometry free; with logs that step every axis at
once; noise-free; and with a current that the fit is told (right) or not told (wrong).  The
first set of logs is the one tests/test_identify.py fits.  ``--markdown`` prints the table of
docs/model.md §12 as it stands there.
"""

import argparse
import json
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import numpy as np  # noqa: E402

import jaxauv  # noqa: E402
from jaxauv import identify, io  # noqa: E402
from jaxauv.vehicle import COEFFICIENT_SETS  # noqa: E402

SCALE = dict(X_udot=1.3, Y_vdot=0.8, X_uu=1.25, Y_vv=0.75, Z_ww=1.35, M_qq=0.8, N_rr=1.2)
TRUE = {k: -COEFFICIENT_SETS["paper"][k] * s for k, s in SCALE.items()}
TRUE.update(zip(identify.GEOMETRY_KEYS, (1.935e-5, 1.368e-5, 0.3105)))
NOISE = np.array([0.002] * 3 + [np.radians(0.1)] * 3 + [0.002] * 3 + [np.radians(0.1)] * 3)
D10 = np.radians(10.0)
RUNS = (({1: 0.3}, (0.15, 0.0)), ({2: 0.3}, (0.05, 0.2)), ({3: D10, 4: D10}, (0.1, 0.0)))
# the same three runs' surge steps, but every axis stepped at once (Table IV set 1 style, +- alternating)
ALL_AT_ONCE = tuple(({1: 0.3, 2: -0.3, 3: D10, 4: D10}, surge) for _, surge in RUNS)


def schedule(steps, surge, duration, hold=10.0):
    sp = np.zeros((int(round(duration / 0.1)), 5))
    for k in range(int(np.ceil(duration / hold))):
        rows = slice(int(k * hold / 0.1), int((k + 1) * hold / 0.1))
        sp[rows, 0] = surge[k % len(surge)]
        for axis, amp in steps.items():
            sp[rows, axis] = amp * (1 if k % 2 == 0 else -1)
    return sp


def make_logs(duration, *, noise=NOISE, current=(0.0, 0.0, 0.0), seed=7, runs=RUNS):
    """Column dicts as io.read_trajectory_csv returns them (rendered through the CSV writer)."""
    rng = np.random.default_rng(seed)
    truth = jaxauv.make_vehicle(hydro=jaxauv.coefficients("paper", **{k: TRUE[k] for k in SCALE}))
    logs = []
    for steps, surge in runs:
        scenario = jaxauv.make_scenario(schedule(steps, surge, duration), current=current, duration=duration,
                                        pipe_diameter=0.8)
        traj = jaxauv.simulate(truth, jaxauv.recommended_gains(), scenario)
        e = rng.normal(size=(traj.t.shape[0], 12)) * noise
        traj = eqx.tree_at(lambda t: (t.eta, t.nu), traj, (traj.eta + e[:, :6], traj.nu + e[:, 6:]))
        lines = io.trajectory_csv(traj).splitlines()
        header = lines[0].split(",")
        table = np.array([[float(x) for x in line.split(",")] for line in lines[1:]])
        logs.append({name: table[:, i] for i, name in enumerate(header)})
    return logs


def run(label, logs, **kwargs):
    t0 = time.perf_counter()
    values, info = identify.fit_coefficients(logs, jaxauv.paper_vehicle("paper"), **kwargs)
    seconds = time.perf_counter() - t0
    rows = {k: {"fitted": values[k], "true": TRUE[k], "error_pct": 100 * (values[k] / TRUE[k] - 1),
                "rel_std_error_pct": 100 * info["relative_std_error"][k]} for k in info["fitted"]}
    return {"case": label, "seconds": seconds, "iterations": info["iterations"], "windows": info["windows"],
            "window_s": info["window_s"], "rms_scaled_residual": info["rms_scaled_residual"],
            "undetermined": info["undetermined"], "parameters": rows}


COLUMNS = (("X_udot", "X_u̇"), ("Y_vdot", "Y_v̇"), ("X_uu", "X_u\\|u\\|"), ("Y_vv", "Y_v\\|v\\|"),
           ("Z_ww", "Z_w\\|w\\|"), ("M_qq", "M_q\\|q\\|"), ("N_rr", "N_r\\|r\\|"))


def _cell(p):
    err, se = p["error_pct"], p["rel_std_error_pct"]
    if abs(err) < 0.005 and se < 0.005:
        return "< 0.005"
    e = f"{err:+.0f}" if abs(err) >= 10 else f"{err:+.1f}"
    return f"{e} ({se:.0f})" if se >= 10 else f"{e} ({se:.1f})"


def markdown(results):
    """The docs table: error vs truth (the fit's relative standard error), %, one row per case."""
    lines = ["| case | " + " | ".join(label for _, label in COLUMNS) + " | RMS scaled residual |",
             "| --- " * (len(COLUMNS) + 2) + "|"]
    for r in results:
        cells = [_cell(r["parameters"][k]) for k, _ in COLUMNS]
        lines.append(f"| {r['case']} | " + " | ".join(cells) + f" | {r['rms_scaled_residual']:.3f} |")
    for r in results:
        extra = [k for k in r["parameters"] if k not in dict(COLUMNS)]
        if extra:
            lines.append("")
            lines.append(f"{r['case']}: " + ", ".join(f"{k} {_cell(r['parameters'][k])}" for k in extra) + ".")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--markdown", action="store_true", help="print the table of docs/model.md section 12")
    ap.add_argument("--duration", type=float, default=40.0, help="length of each of the three logs [s]")
    ap.add_argument("--windows", default="2,5,10,20", help="window lengths to compare [s]")
    args = ap.parse_args()
    windows = [float(w) for w in args.windows.split(",")]
    logs = make_logs(args.duration)
    results = [run(f"window {w:g} s", logs, window_s=w) for w in windows]
    results.append(run("window 10 s, geometry free", logs, window_s=10.0, geometry=True))
    results.append(run("window 10 s, every axis stepped at once", make_logs(args.duration, runs=ALL_AT_ONCE),
                        window_s=10.0))
    results.append(run("window 10 s, noise-free logs", make_logs(args.duration, noise=0 * NOISE), window_s=10.0))
    current = (-0.05, 0.0, 0.0)
    with_current = make_logs(args.duration, current=current)
    results.append(run("current -0.05 m/s, given to the fit", with_current, window_s=10.0, current=current))
    results.append(run("current -0.05 m/s, fit told still water", with_current, window_s=10.0))
    if args.json:
        print(json.dumps(results))
        return
    if args.markdown:
        print(markdown(results))
        return
    print(f"three logs of {args.duration:g} s; error vs truth (fit's relative standard error), %")
    for r in results:
        print(f"\n{r['case']}: {r['windows']} windows, {r['iterations']} iterations, {r['seconds']:.1f} s, "
              f"RMS scaled residual {r['rms_scaled_residual']:.3f}"
              + (f", undetermined {r['undetermined']}" if r["undetermined"] else ""))
        print("  " + "  ".join(f"{k} {p['error_pct']:+.2f} ({p['rel_std_error_pct']:.2f})"
                               for k, p in r["parameters"].items()))


if __name__ == "__main__":
    main()
