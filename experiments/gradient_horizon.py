"""Do gradients through the closed loop explode over long horizons?

    python experiments/gradient_horizon.py [--json] [--gains FILE] [--duration 60]

Forward-mode sensitivities of the true pitch and yaw angles to each of the 8
pitch/yaw gains (log-parameterised, as the tuner sees them), at every tick of
one 60 s rollout of the combined 5 deg pitch + yaw step (smooth logic, sensor
chain without rounding, as in tuning).  If the closed loop is stable the
sensitivities settle instead of growing, and plain backpropagation through the
whole horizon is sound; ``[tuning] gradient_window_s`` (truncated
backpropagation) is for loops that are not.  Prints the largest |d angle /
d log gain| [deg] in each 10 s window, and the ratio of the last window to the
first peak.
"""

import argparse
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from jaxauv import io
from jaxauv.simulate import rollout
from jaxauv.tune import GainMap, for_gradients

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--gains", default=None, help="gains JSON (default: recommended)")
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    spec = io.load_tuning(os.path.join(HERE, "scenarios", "table10.toml"))
    gains = io.recommended_gains() if args.gains is None else io.load_gains(args.gains)
    name, scen, _ = spec.cases[2]  # pitch + yaw 5 deg
    period = float(np.asarray(scen.control_period))
    scen = for_gradients(dataclasses.replace(scen, ticks=int(round(args.duration / period))))
    gmap = GainMap.for_axes(gains, ("pitch", "yaw"), period)
    key = jax.random.key(spec.seed)

    @jax.jit
    def angles(theta):
        traj = rollout(spec.vehicle, gmap.gains(theta), scen, key=key)
        return jnp.degrees(traj.eta[:, 4:6])

    sens = np.asarray(jax.jacfwd(angles)(gmap.theta0()))  # (ticks, 2, 8) deg per unit log-gain
    mag = np.max(np.abs(sens), axis=(1, 2))
    per = int(round(10.0 / period))
    windows = [float(np.max(mag[i:i + per])) for i in range(0, len(mag), per)]
    out = {"case": name, "duration_s": args.duration, "finite": bool(np.all(np.isfinite(sens))),
           "max_sensitivity_deg_per_window": windows, "window_s": 10.0,
           "last_over_peak": windows[-1] / max(windows), "free_gains": gmap.names()}
    if args.json:
        print(json.dumps(out, allow_nan=False))
        return
    print(f"{name}: max |d angle / d log gain| [deg] per 10 s window over {args.duration:.0f} s")
    for i, w in enumerate(windows):
        print(f"  {10 * i:3d}-{10 * (i + 1):3d} s  {w:9.4f}")
    print(f"last window / peak = {out['last_over_peak']:.3f} (finite: {out['finite']}); "
          f"{'decays: plain backpropagation is sound' if out['last_over_peak'] < 1 else 'grows'}")


if __name__ == "__main__":
    main()
