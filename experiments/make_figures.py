"""The figures of docs/model.md: the controller options of §4 and §7 and the Table IV closed loop of §10.

    python experiments/make_figures.py [--out docs/figures] [--duration 60]

Every run: paper vehicle, recommended gains, hard switching logic, Table IV's -0.05 m/s opposing
current in the 0.8 m pipe of the Table IV scenarios; perfect sensing unless a figure says
otherwise (sensor noise seed 0).  Writes

* ``actuation.png`` (§4): Table IV set 1 with the command read as a fraction of full thrust (the
  default) and as a fraction of full flow (the paper's), same gains;
* ``mixer.png`` (§4): the same runs with the desaturating mixer (default) and with each pump
  clipped on its own (the paper's);
* ``derivative.png`` (§7): a 10 deg pitch step with the derivative on the measurement (default)
  and on the error (Simulink's default and the paper's): pitch and the pitch PID output;
* ``table4_closed_loop.png`` (§10): both Table IV command sets, perfect sensing and the sensor
  chain (IMU + sonar triangulation, Kalman fusion), every stepped axis.

and prints, per figure, each run's 2 % settling time / overshoot / final error of every stepped
axis (hard logic, true state; n/s = not settled) and the file's size.  The PNGs are small (dpi 90)
so they can be committed.
"""

import argparse
import os
import sys

import jax
import numpy as np

import jaxauv
from jaxauv.evaluate import run_metrics
from jaxauv.io import recommended_gains
from jaxauv.sensors import make_sensors

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from closed_loop import CURRENT, PIPE, SETS  # noqa: E402  (the Table IV runs, one definition)

DPI = 90
# (label, trajectory field, column, scale to the plotted unit, unit) of each controlled axis
AXES = {"sway": ("eta", 1, 1.0, "m"), "heave": ("eta", 2, 1.0, "m"),
        "pitch": ("eta", 4, 180.0 / np.pi, "deg"), "yaw": ("eta", 5, 180.0 / np.pi, "deg")}
SETPOINT_INDEX = {"sway": 1, "heave": 2, "pitch": 3, "yaw": 4}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def simulate(setpoint, duration, **options):
    scenario = jaxauv.make_scenario(setpoint, current=CURRENT, duration=duration, pipe_diameter=PIPE, **options)
    return jaxauv.simulate(jaxauv.paper_vehicle(), recommended_gains(), scenario, key=jax.random.key(0))


def _series(traj, axis):
    field, i, scale, _ = AXES[axis]
    return np.asarray(traj.t), np.asarray(getattr(traj, field))[:, i] * scale


def _setpoint(traj, axis):
    return np.asarray(traj.setpoint)[:, SETPOINT_INDEX[axis]] * AXES[axis][2]


def report(label, traj):
    """One line: settle / overshoot / final error per stepped axis, as docs/model.md quotes them."""
    m = run_metrics(traj)
    parts = []
    for axis, (_, _, scale, unit) in AXES.items():
        a = m[axis]
        if a is None:
            continue
        settle = "n/s" if a["settling_time_s"] is None else f"{a['settling_time_s']:.1f} s"
        final = _series(traj, axis)[1][-1] - _setpoint(traj, axis)[-1]  # the end's offset, plotted unit
        final = f"{1e3 * final:+.1f} mm" if unit == "m" else f"{final:+.2f} deg"
        parts.append(f"{axis} {settle} / {a['overshoot_pct']:.1f} % / {final}")
    print(f"  {label}: " + "; ".join(parts))


def _save(fig, path):
    fig.savefig(path, dpi=DPI)
    _plt().close(fig)
    print(f"wrote {path} ({os.path.getsize(path) / 1024:.0f} KiB)")


def compare_options(runs, title, path):
    """One panel per stepped axis, each run overlaid (runs: label -> trajectory)."""
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(9, 5.6), sharex=True)
    for ax, axis in zip(axes.ravel(), AXES):
        for (label, traj), style in zip(runs.items(), ("-", "--", ":")):
            ax.plot(*_series(traj, axis), style, lw=1.3, label=label)
        first = next(iter(runs.values()))
        ax.plot(np.asarray(first.t), _setpoint(first, axis), "k-", lw=0.7, alpha=0.6, label="setpoint")
        ax.set_ylabel(f"{axis} [{AXES[axis][3]}]")
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.suptitle(title, fontsize=11)
    fig.legend(handles, labels, loc="upper center", ncol=len(labels), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 0.95))
    fig.tight_layout(rect=(0, 0, 1, 0.91))
    _save(fig, path)
    for label, traj in runs.items():
        report(label, traj)


def derivative_figure(on_measurement, on_error, path):
    plt = _plt()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for (label, traj), style in zip((("derivative on the measurement (default)", on_measurement),
                                     ("derivative on the error (paper, Simulink)", on_error)), ("-", "--")):
        t, pitch = _series(traj, "pitch")
        top.plot(t, pitch, style, lw=1.3, label=label)
        bottom.plot(t, np.asarray(traj.command)[:, 3], style, lw=1.1, drawstyle="steps-post", label=label)
    top.plot(t, _setpoint(on_measurement, "pitch"), "k-", lw=0.7, alpha=0.6, label="setpoint")
    top.set_ylabel("pitch [deg]")
    bottom.set_ylabel("pitch PID output [-]")
    bottom.set_xlabel("t [s]")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
    top.legend(fontsize=8, loc="lower right")
    fig.suptitle("§7: a 10° pitch step, recommended gains, perfect sensing", fontsize=11)
    fig.tight_layout()
    _save(fig, path)
    for label, traj in (("on the measurement", on_measurement), ("on the error", on_error)):
        c = np.asarray(traj.command)[:5, 3]
        print(f"  derivative {label}: pitch PID output over the first 5 ticks " + " ".join(f"{x:+.2f}" for x in c))
        report(f"derivative {label}", traj)


def table4_figure(runs, path):
    """runs: (set, label) -> trajectory; rows are the stepped axes, columns the two command sets."""
    plt = _plt()
    fig, axes = plt.subplots(4, 2, figsize=(10, 8.4), sharex=True)
    for col, sname in enumerate(SETS):
        for row, axis in enumerate(AXES):
            ax = axes[row, col]
            for (label, style) in (("perfect sensing", "-"), ("sensors + Kalman", "--")):
                ax.plot(*_series(runs[(sname, label)], axis), style, lw=1.2, label=label)
            tr = runs[(sname, "perfect sensing")]
            ax.plot(np.asarray(tr.t), _setpoint(tr, axis), "k-", lw=0.7, alpha=0.6, label="setpoint")
            ax.set_ylabel(f"{axis} [{AXES[axis][3]}]")
            ax.grid(True, alpha=0.3)
        axes[0, col].set_title(f"Table IV {sname.replace('set', 'set ')}", fontsize=10)
        axes[-1, col].set_xlabel("t [s]")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.suptitle("§10: recommended gains against the -0.05 m/s current, 0.8 m pipe, hard logic", fontsize=11)
    fig.legend(handles, labels, loc="upper center", ncol=3, fontsize=8, frameon=False, bbox_to_anchor=(0.5, 0.96))
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    _save(fig, path)
    for (sname, label), traj in runs.items():
        report(f"{sname}, {label}", traj)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/figures", help="directory for the PNGs (default docs/figures)")
    ap.add_argument("--duration", type=float, default=60.0, help="length of each Table IV run [s]")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    set1 = SETS["set1"]
    default = simulate(set1, args.duration)
    compare_options({"thrust command (default)": default,
                     "flow command (paper)": simulate(set1, args.duration, actuation="flow")},
                    "§4: Table IV set 1, recommended gains, command as a fraction of full thrust or of full flow",
                    os.path.join(args.out, "actuation.png"))
    compare_options({"desaturate (default)": default,
                     "clip each pump (paper)": simulate(set1, args.duration, mixer="clip")},
                    "§4: Table IV set 1, recommended gains, desaturating mixer or pumps clipped one by one",
                    os.path.join(args.out, "mixer.png"))
    pitch_step = [0.0, 0.0, 0.0, np.radians(10.0), 0.0]
    derivative_figure(simulate(pitch_step, 20.0), simulate(pitch_step, 20.0, derivative_on_measurement=False),
                      os.path.join(args.out, "derivative.png"))
    runs = {}
    for sname, sp in SETS.items():
        runs[(sname, "perfect sensing")] = default if sname == "set1" else simulate(sp, args.duration)
        runs[(sname, "sensors + Kalman")] = simulate(sp, args.duration, sensors=make_sensors())
    table4_figure(runs, os.path.join(args.out, "table4_closed_loop.png"))


if __name__ == "__main__":
    main()
