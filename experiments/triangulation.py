"""The sonar dry test of Figs. 12-16 / Table IX, in simulation.

    python experiments/triangulation.py [--json] [--out DIR]

A stationary vehicle at the pipe centre (0.4 m pipe) whose three sonars are
mounted a few millimetres and degrees away from the drawing the triangulation
assumes.  450 s at 0.1 s of noisy readings (noise, 1 mm quantisation,
dropouts, out-of-range spikes, Hampel filter) give the uncalibrated bias and
error range; the constant-bias calibration from that record is then applied to
a fresh 205 s record, as in the paper.  A third column fits the mounting itself
(jacfwd + Levenberg-Marquardt on 27 known poses: offsets across the pipe and
rolled) and triangulates a third, fresh record with the fitted geometry.
"""

import argparse
import json
import os

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxauv.calibration import constant_bias, fit_mounting  # noqa: E402
from jaxauv.filters import hampel_init, hampel_step  # noqa: E402
from jaxauv.sensors import _sonar_readings, draw_noise, make_sensors  # noqa: E402
from jaxauv.sonar import make_pipe, triangulate, wall_distances  # noqa: E402

# planted mounting errors (unknown to the triangulation): y, z offsets [m] and angle errors [deg]
# (sonars recessed into the hull by 6, 4 and 2 mm along their beams, plus a few mm sideways)
MOUNT_OFFSETS = np.array([[0.0, 0.002, 0.006], [0.0, 0.0028 + 0.001, -0.0028 + 0.001],
                          [0.0, -0.0014 - 0.002, -0.0014 + 0.002]])
ANGLE_ERRORS_DEG = np.array([1.5, -2.0, 1.0])
TABLE_IX = {"calibrated_bias_m": [-0.005, 0.004], "error_range_m": {"y": [-0.004, 0.006], "z": [-0.007, 0.004]}}


def record(sensors, pipe, nominal, eta, key, n):
    """n ticks of (fix (2,), valid) at a fixed pose, through the sensor model and the Hampel filter."""
    r0 = wall_distances(pipe, sensors.sonars, eta)

    def tick(h, k):
        ranges, echo = _sonar_readings(sensors, pipe, eta, draw_noise(sensors, k))
        h, filtered = hampel_step(sensors.hampel, h, ranges, echo)
        fix, valid = triangulate(filtered, nominal.angles, nominal.mounts, pipe_radius=pipe.radius,
                                 valid_mask=h.accepted, min_range=nominal.min_range, max_range=nominal.max_range)
        return h, (fix, valid, filtered)

    _, (fixes, valid, ranges) = jax.lax.scan(tick, hampel_init(sensors.hampel, 3, r0), jax.random.split(key, n))
    return np.asarray(fixes), np.asarray(valid), np.asarray(ranges)


def summary(fixes, valid, truth=(0.0, 0.0)):
    f = fixes[valid] - np.asarray(truth)
    bias = f.mean(axis=0)
    dev = f - bias
    return {"bias_m": bias.tolist(), "error_range_m": {"y": [float(dev[:, 0].min()), float(dev[:, 0].max())],
                                                        "z": [float(dev[:, 1].min()), float(dev[:, 1].max())]},
            "std_m": dev.std(axis=0).tolist(), "valid_fraction": float(valid.mean())}


def run():
    sensors = make_sensors(mount_offsets=MOUNT_OFFSETS, angle_errors=np.radians(ANGLE_ERRORS_DEG))
    pipe = make_pipe(0.4)
    nominal = sensors.nominal
    centre = jnp.zeros(6)
    k1, k2, k3, k4 = jax.random.split(jax.random.key(12), 4)
    fixes_u, valid_u, _ = record(sensors, pipe, nominal, centre, k1, 4500)  # 450 s
    uncal = summary(fixes_u, valid_u)
    bias = constant_bias(fixes_u, valid_u)
    fixes_c, valid_c, _ = record(sensors, pipe, nominal, centre, k2, 2050)  # 205 s, fresh noise
    cal = summary(fixes_c - bias, valid_c)
    # mounting fit from known poses of the dry-test rig, 20 s each: offsets across the pipe and
    # rolled by +-0.2 rad (roll makes the angle errors observable; offsets alone barely do)
    grid = [(y, z, roll) for y in (-0.05, 0.0, 0.05) for z in (-0.05, 0.0, 0.05) for roll in (-0.2, 0.0, 0.2)]
    poses = np.zeros((len(grid), 6))
    poses[:, 1], poses[:, 2], poses[:, 3] = np.array(grid).T
    means = []
    for i, k in enumerate(jax.random.split(k3, len(grid))):
        _, v, r = record(sensors, pipe, nominal, jnp.asarray(poses[i]), k, 200)
        means.append(np.median(r, axis=0))
    fitted, rms = fit_mounting(nominal, pipe, poses, np.array(means))
    h = hampel_init(sensors.hampel, 3, wall_distances(pipe, sensors.sonars, centre))

    def tick(h, k):
        ranges, echo = _sonar_readings(sensors, pipe, centre, draw_noise(sensors, k))
        h, filtered = hampel_step(sensors.hampel, h, ranges, echo)
        fix, valid = triangulate(filtered, fitted.angles + fitted.angle_errors, fitted.mounts,
                                 pipe_radius=pipe.radius, valid_mask=h.accepted)
        return h, (fix, valid)

    _, (ff, vf) = jax.lax.scan(tick, h, jax.random.split(k4, 2050))
    fit = summary(np.asarray(ff), np.asarray(vf))
    planted = {"mount_offsets_yz_m": MOUNT_OFFSETS[:, 1:].tolist(), "angle_errors_deg": ANGLE_ERRORS_DEG.tolist()}
    recovered = {"mount_offsets_yz_m": (np.asarray(fitted.mounts - nominal.mounts)[:, 1:]).tolist(),
                 "angle_errors_deg": np.degrees(np.asarray(fitted.angle_errors)).tolist(), "rms_residual_m": rms}
    result = {"uncalibrated_bias_m": uncal["bias_m"], "calibrated_bias_m": cal["bias_m"],
              "error_range_m": cal["error_range_m"], "uncalibrated": uncal, "calibrated": cal,
              "mounting_fit": {**fit, "planted": planted, "recovered": recovered}, "table_ix": TABLE_IX}
    return result, (fixes_u[valid_u], fixes_c[valid_c] - bias, pipe)


def figure(fix_u, fix_c, pipe, path):
    from jaxauv import plotting

    with open(path, "wb") as fh:
        fh.write(plotting.triangulation_figure(fix_u, fix_c, pipe.radius))


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--out")
    args = ap.parse_args()
    result, (fu, fc, pipe) = run()
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        figure(fu, fc, pipe, os.path.join(args.out, "triangulation_dry_test.png"))
    if args.json:
        print(json.dumps({k: result[k] for k in ("uncalibrated_bias_m", "calibrated_bias_m", "error_range_m")}))
        return
    mm = lambda v: "(" + ", ".join(f"{1e3 * x:+.1f}" for x in v) + ") mm"  # noqa: E731
    print("sonar dry test, vehicle at the pipe centre (0.4 m pipe), planted mounting errors")
    print(f"  uncalibrated bias (y, z)       {mm(result['uncalibrated_bias_m'])}, "
          f"{100 * result['uncalibrated']['valid_fraction']:.0f} % valid fixes")
    print(f"  calibrated bias (205 s record) {mm(result['calibrated_bias_m'])}   Table IX: (-5.0, +4.0) mm")
    for ax in ("y", "z"):
        lo, hi = result["error_range_m"][ax]
        p = TABLE_IX["error_range_m"][ax]
        print(f"  error range {ax}                  [{1e3 * lo:+.1f}, {1e3 * hi:+.1f}] mm   "
              f"Table IX: [{1e3 * p[0]:+.0f}, {1e3 * p[1]:+.0f}] mm")
    f = result["mounting_fit"]
    print(f"  mounting fit: bias {mm(f['bias_m'])}, residual {1e3 * f['recovered']['rms_residual_m']:.2f} mm")
    print(f"    planted angle errors {f['planted']['angle_errors_deg']} deg, "
          f"recovered {[round(x, 2) for x in f['recovered']['angle_errors_deg']]} deg")
    print(f"    planted offsets {f['planted']['mount_offsets_yz_m']} m")
    print(f"    recovered       {[[round(x, 4) for x in r] for r in f['recovered']['mount_offsets_yz_m']]} m")


if __name__ == "__main__":
    main()
