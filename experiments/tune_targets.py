"""Every tuning target of the gradient-tuning issue, measured on the hard logic for one gains file.

    python experiments/tune_targets.py [--gains FILE] [--command-filter TAU] [--derivative-from-rate AXES]
                                       [--hold SPEC] [--before] [--json] [--seeds 10] [--first-seed 10]

Perfect sensing (2 % band, the paper's simulation condition): the Table X
commands (5 deg pitch, 5 deg yaw, both) on the paper vehicle, the two Table IV
sets against the -0.05 m/s flow in the 0.8 m pipe (every axis settled within
20 s, no wall contact), and the same commands on every other Table II set
against 2x the settle times and 15 % overshoot.  Sensors on (5 % band, the 2 %
figure beside it): the same, median over ``--seeds`` noise seeds from
``--first-seed`` (default 10-19, which no tuning file uses), plus the pump
activity over the last 20 s of the Table IV sets (target <= 3 % of full flow
per pump).  Each figure is printed beside its target with met / missed, and
the settle times beside the bang-bang minimum (jaxauv.evaluate.bang_bang_time).
``--command-filter`` sets the controller's command low-pass (one time constant
[s], or five comma-separated in AXES order) on every scenario the script loads, and
``--derivative-from-rate`` the controller's derivative from the measured rate (``true``: sway,
heave, pitch, yaw, or comma-separated axis names), ``--hold`` the controller's hold mode
(``band=..,release=..,dwell=..,tau=..,scale=..,efilter=..``, see ``hold_arg``); ``--before`` measures
the recommended gains without any of them as well, side by side.
"""

import argparse
import dataclasses
import json
import math
import os

import jax.numpy as jnp
import numpy as np

from jaxauv import io
from jaxauv.evaluate import bang_bang_time
from jaxauv.jets import AXES
from jaxauv.tune import make_batch, verify

HERE = os.path.dirname(os.path.abspath(__file__))
SCEN = os.path.join(HERE, "scenarios")
PUMP_TARGET_PCT = 3.0


def command_filter_arg(text: str):
    """``--command-filter``: one time constant [s] for every axis, or five comma-separated in AXES order."""
    try:
        taus = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not one or five time constants [s]") from None
    if len(taus) not in (1, 5) or not all(math.isfinite(x) and 0.0 <= x <= 60.0 for x in taus):
        raise argparse.ArgumentTypeError(f"{text!r}: one or five time constants [s], each in 0-60 s")
    return taus[0] if len(taus) == 1 else tuple(taus)


def rate_arg(text: str):
    """``--derivative-from-rate``: ``true``, ``false`` or comma-separated axis names (as the file key)."""
    from jaxauv.controller import RATE_AXES, rate_axes

    if text.lower() in ("true", "false"):
        return rate_axes(text.lower() == "true")
    names = [x.strip() for x in text.split(",") if x.strip()]
    bad = [x for x in names if x not in RATE_AXES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"{text!r}: true, false or axes among {', '.join(RATE_AXES)}")
    return rate_axes(names)


def set_derivative_from_rate(scen, mask):
    """``scen`` with the controller's derivative from the measured rate on the axes of ``mask`` (5 bools)."""
    return dataclasses.replace(scen, derivative_from_rate=tuple(bool(x) for x in mask))


def hold_arg(text: str):
    """``--hold``: ``band=..,release=..,dwell=..,tau=..,scale=..,efilter=..`` (each one value or five separated by ``/``
    in AXES order; band and release in the setpoint's file units m/s, m, m, deg, deg)."""
    from jaxauv.controller import make_hold

    fields = {"band": None, "release": None, "dwell": 2.0, "tau": 0.0, "scale": 1.0, "efilter": 0.0}
    try:
        for item in text.split(","):
            k, v = item.split("=")
            if k not in fields:
                raise ValueError(k)
            vals = [float(x) for x in v.split("/")]
            if len(vals) not in (1, 5) or not all(math.isfinite(x) for x in vals):
                raise ValueError(v)
            fields[k] = vals[0] if len(vals) == 1 else vals
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: band=B,release=R,dwell=S,tau=T,scale=G,efilter=F "
                                         "(each one value or five separated by /)") from None
    if fields["band"] is None:
        raise argparse.ArgumentTypeError(f"{text!r}: band= is required")
    si = np.array([1.0, 1.0, 1.0, math.pi / 180, math.pi / 180])
    band = np.broadcast_to(fields["band"], (5,)) * si
    release = 2.0 * band if fields["release"] is None else np.broadcast_to(fields["release"], (5,)) * si
    try:
        return make_hold(band, release, fields["dwell"], fields["tau"], fields["scale"], fields["efilter"])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--hold: {exc}") from None


def set_hold(scen, hold):
    """``scen`` with the controller's hold mode ``hold`` (a HoldMode in the scenario's dtype)."""
    import jax
    return dataclasses.replace(scen, hold=jax.tree.map(lambda x: jnp.asarray(x, scen.dt.dtype), hold))


def set_command_filter(scen, tau):
    """``scen`` with the command low-pass ``tau`` [s] (one, or five in axis order)."""
    return dataclasses.replace(scen, command_filter=jnp.broadcast_to(jnp.asarray(tau, scen.dt.dtype), (5,)))


def with_command_filter(spec, tau):
    """The tuning spec with the command low-pass ``tau`` [s] (None: as the file says) on every scenario."""
    if tau is None:
        return spec
    return spec._replace(scenario=set_command_filter(spec.scenario, tau),
                         cases=[(n, set_command_filter(s, tau), t) for n, s, t in spec.cases])


def load(name, command_filter=None, derivative_from_rate=None, hold=None):
    """A tuning file of experiments/scenarios with the command low-pass, the derivative from the rate
    and the hold mode set (None: as the file says)."""
    spec = with_command_filter(io.load_tuning(os.path.join(SCEN, name)), command_filter)
    if hold is not None:
        spec = spec._replace(scenario=set_hold(spec.scenario, hold),
                             cases=[(n, set_hold(s, hold), t) for n, s, t in spec.cases])
    if derivative_from_rate is None:
        return spec
    mask = derivative_from_rate
    return spec._replace(scenario=set_derivative_from_rate(spec.scenario, mask),
                         cases=[(n, set_derivative_from_rate(s, mask), t) for n, s, t in spec.cases])


def _cases(spec, sensors: bool, band_pct: float):
    out = []
    for name, scen, targ in spec.cases:
        s = scen if sensors else dataclasses.replace(scen, sensors=None)
        out.append((name, s, targ.with_band(band_pct)))
    return out


def _rows(rep, plant_filter=None):
    """Per (case, plant, axis): figures over the members (seeds), with the target."""
    groups = {}
    t = rep.targets
    for i, (case, plant, seed) in enumerate(rep.labels):
        if plant_filter is not None and plant not in plant_filter:
            continue
        for k, axis in enumerate(AXES):
            if not np.isfinite(rep.overshoot_pct[i, k]):
                continue
            g = groups.setdefault((case, plant, axis), {"os": [], "ts": [], "meets": [], "pump": [], "pumps": [],
                                                        "os_t": float(t.overshoot_pct[i, k]),
                                                        "ts_t": float(t.settling_time_s[i, k]),
                                                        "band": float(rep.settling_band_pct[i, k])})
            g["os"].append(float(rep.overshoot_pct[i, k]))
            ts = rep.settling_time_s[i, k]
            g["ts"].append(float(ts) if np.isfinite(ts) else math.inf)
            g["meets"].append(bool(rep.meets[i]))
            g["pump"].append(float(np.max(rep.pump_activity_pct[i])))
            g["pumps"].append(np.asarray(rep.pump_activity_pct[i], np.float64))
    out = []
    for (case, plant, axis), g in groups.items():
        fin = lambda x: None if not math.isfinite(x) else x  # noqa: E731
        os_m, ts_m = float(np.median(g["os"])), float(np.median(g["ts"]))
        ok_os = not math.isfinite(g["os_t"]) or os_m <= g["os_t"]
        ok_ts = not math.isfinite(g["ts_t"]) or ts_m <= g["ts_t"]
        out.append({"case": case, "plant": plant, "axis": axis, "members": len(g["os"]),
                    "overshoot_pct_median": os_m, "overshoot_pct_worst": float(np.max(g["os"])),
                    "overshoot_target_pct": fin(g["os_t"]),
                    "settling_time_s_median": fin(ts_m), "settling_time_s_worst": fin(float(np.max(g["ts"]))),
                    "settling_target_s": fin(g["ts_t"]), "settling_band_pct": g["band"],
                    "members_meeting": int(np.sum(g["meets"])),
                    "max_pump_activity_pct_median": float(np.median(g["pump"])),
                    "pump_activity_pct_median": np.median(np.stack(g["pumps"]), axis=0).tolist(),
                    "met": bool(ok_os and ok_ts)})
    return out


def measure(gains, seeds, command_filter=None, derivative_from_rate=None, hold=None):
    t10 = load("table10.toml", command_filter, derivative_from_rate, hold)
    t4 = load("table4_perfect.toml", command_filter, derivative_from_rate, hold)
    t4s = load("table4_robust.toml", command_filter, derivative_from_rate, hold)
    relax = lambda spec: (lambda targ, p: targ if p == 0 else  # noqa: E731
                          targ.relaxed(spec.robust_settle_factor, spec.robust_overshoot_pct))
    doc = {}
    # perfect sensing, 2 % band, every Table II set (the others against the relaxed targets)
    for key, spec in (("table10", t10), ("table4", t4)):
        rep = verify(gains, make_batch(_cases(spec, False, 2.0), spec.plants, [0], relaxed=relax(spec)))
        doc[f"perfect/{key}"] = _rows(rep)
        doc[f"perfect/{key}/members_meeting"] = [int(np.sum(rep.meets)), len(rep.meets)]
        doc[f"perfect/{key}/wall_contact"] = bool(np.any(rep.wall_contact))
    # sensors on, the nominal vehicle, unseen seeds: 5 % band, and the 2 % figures beside
    for key, spec in (("table10", t10), ("table4", t4s)):
        for band in (5.0, 2.0):
            rep = verify(gains, make_batch(_cases(spec, True, band), spec.plants[:1], seeds))
            doc[f"sensors/{key}/band{band:g}"] = _rows(rep)
            if key == "table4" and band == 5.0:
                pump = np.asarray(rep.pump_activity_pct)  # (members, 7)
                doc["pump_activity_pct"] = {"per_pump_median": np.median(pump, axis=0).tolist(),
                                            "worst_pump_median": float(np.max(np.median(pump, axis=0))),
                                            "worst": float(np.max(pump)), "target": PUMP_TARGET_PCT,
                                            "met": bool(np.max(np.median(pump, axis=0)) <= PUMP_TARGET_PCT)}
                doc["sensors/table4/wall_contact"] = bool(np.any(rep.wall_contact))
    veh = t10.vehicle
    doc["bang_bang_time_s"] = {"pitch 5 deg": bang_bang_time(veh, "pitch", math.radians(5.0)),
                               "yaw 5 deg": bang_bang_time(veh, "yaw", math.radians(5.0)),
                               "sway 0.1 m": bang_bang_time(veh, "sway", 0.1),
                               "heave 0.1 m": bang_bang_time(veh, "heave", 0.1),
                               "pitch 10 deg": bang_bang_time(veh, "pitch", math.radians(10.0))}
    doc["seeds"] = list(seeds)
    doc["command_filter_s"] = (None if t10.scenario.command_filter is None
                               else [round(float(x), 6) for x in np.asarray(t10.scenario.command_filter)])
    doc["derivative_from_rate"] = [a for a, on in zip(AXES, t10.scenario.derivative_from_rate) if on]
    h = t10.scenario.hold
    doc["hold"] = None if h is None else {k: [round(float(x), 6) for x in np.asarray(getattr(h, k))]
                                          for k in ("band", "release", "dwell_s", "tau", "gain_scale", "error_tau")}
    return doc


def _print(doc):
    f = lambda x, p=2: "never" if x is None else f"{x:.{p}f}"  # noqa: E731
    for key, rows in doc.items():
        if not isinstance(rows, list) or not rows or not isinstance(rows[0], dict):
            continue
        print(f"\n{key} (median over {rows[0]['members']} member(s); target in brackets):")
        for r in rows:
            os_t = "" if r["overshoot_target_pct"] is None else f"<= {r['overshoot_target_pct']:g}"
            ts_t = "" if r["settling_target_s"] is None else f"<= {r['settling_target_s']:g}"
            print(f"  {r['case']:18s} {r['plant']:12s} {r['axis']:5s} OS {f(r['overshoot_pct_median'])} % "
                  f"[{os_t}]  settle ({r['settling_band_pct']:g} % band) {f(r['settling_time_s_median'])} s "
                  f"[{ts_t}] worst {f(r['settling_time_s_worst'])} s  {'met' if r['met'] else 'MISSED'}")
    p = doc["pump_activity_pct"]
    print(f"\npump activity, Table IV sensors on, last 20 s, median over seeds per pump: "
          f"{', '.join(f'{x:.1f}' for x in p['per_pump_median'])} % (target <= {p['target']:g}): "
          f"{'met' if p['met'] else 'MISSED'}")
    print(f"command low-pass: {doc['command_filter_s'] or 'none'} s; derivative from the rate: "
          f"{', '.join(doc['derivative_from_rate']) or 'none'}")
    print(f"hold mode (SI): {doc['hold'] or 'none'}")
    print("bang-bang minimum times: " + ", ".join(f"{k} {v:.2f} s" for k, v in doc["bang_bang_time_s"].items()))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", default="recommended", help="gains JSON or 'recommended'")
    ap.add_argument("--command-filter", type=command_filter_arg, default=None,
                    help="command low-pass time constant [s], one or five (AXES order); default: the files'")
    ap.add_argument("--derivative-from-rate", type=rate_arg, default=None,
                    help="true, false or comma-separated axes (sway, heave, pitch, yaw): the derivative from the "
                         "measured rate; default: the files'")
    ap.add_argument("--hold", type=hold_arg, default=None,
                    help="the hold mode: band=B,release=R,dwell=S,tau=T,scale=G,efilter=F, each one value or five "
                         "separated by / (band, release in m/s, m, m, deg, deg; dwell, tau, efilter in s; scale "
                         "the factor on P and D while holding; efilter the mode's error low-pass); default: the "
                         "files'")
    ap.add_argument("--before", action="store_true",
                    help="also measure the recommended gains with the files' controller (no --command-filter, "
                         "--derivative-from-rate or --hold): the JSON is then {before, after}")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=10)
    args = ap.parse_args()
    gains = io.recommended_gains() if args.gains == "recommended" else io.load_gains(args.gains)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    doc = measure(gains, seeds, args.command_filter, args.derivative_from_rate, args.hold)
    before = measure(io.recommended_gains(), seeds) if args.before else None
    if args.json:
        print(json.dumps(doc if before is None else {"before": before, "after": doc}, allow_nan=False))
    else:
        if before is not None:
            print("BEFORE (the recommended gains, the files' controller)")
            _print(before)
            print("\nAFTER")
        _print(doc)


if __name__ == "__main__":
    main()
