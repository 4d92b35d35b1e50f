"""What makes the pumps chatter while the vehicle holds, sensors on: one lever at a time.

    python experiments/quiet_pumps.py [--seeds 4] [--first-seed 10] [--levers a,b,c,f] [--only LABELS]
                                      [--commands] [--perfect] [--command-filter TAU] [--gains FILE] [--json]
                                      [--derivative-from-rate AXES] [--hold SPEC]
    python experiments/quiet_pumps.py --search SWEEPS [--settle-weight 1] --gains G --command-filter TAU --out G2
                                      [--derivative-from-rate AXES]

Both Table IV sets against the -0.05 m/s flow (experiments/scenarios/table4_robust.toml),
sensors on, hard logic, the recommended gains unless ``--gains``.  For each variant: the
median over seeds of the worst pump's activity (RMS flow change per control period over
the last 20 s, % of full flow), each axis's PID output activity over the same window
(RMS change per period, % of full command), the median settling time of each stepped
axis in the 5 % band, and the members meeting every target.  Levers: (a) the derivative
filter N and gain D per axis group; (b) the estimator (Kalman acceleration noise q, the
attitude filter's gain); (c) the mixer (the square root of the thrust demand near zero),
measured through the per-axis command activity it is fed; (f) the controller's command
low-pass (``[controller] command_filter_s``) at a few time constants, on all axes and per axis;
(h) the hold mode (``[controller] hold_*``, ``HOLD_VARIANTS``) on top of the rate form on sway, pitch
and yaw and the low-pass 1/0.1/0.1/0.1/0.1 s;
(r) the derivative from the measured rate (``[controller] derivative_from_rate``: the Kalman
velocity, the gyro's Euler rates) on sway, heave, pitch and yaw, with their N lowered (N is then
the pole of a low-pass on a rate), with and without the low-pass.
``--command-filter`` puts a low-pass on every variant that does not set its own
(one time constant [s] or five comma-separated in AXES order); ``--derivative-from-rate``
(``true`` or axis names) the rate form on every variant that does not set its own, and on
``--search``; ``--hold`` (as tune_targets.py's) the controller's hold mode on every variant and on
``--search``.  ``--perfect`` adds
each variant's perfect-sensing targets on the paper vehicle (2 % band): the Table X
5 deg pitch and yaw steps (settle, overshoot) and both Table IV sets (every axis's
settle time, wall contact); the lag of a low-pass costs phase there too.  ``--search``
replaces the table by a coordinate search on the hard logic (``search``, ``search_score``) over
the P, I, D, N of the stepped axes and the low-pass per axis group, from ``--gains`` and
``--command-filter``, against the perfect-sensing and sensors-on targets and the pumps' 3 %.
"""

import argparse
import dataclasses
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxauv import io
from jaxauv.jets import AXES
from jaxauv.pid import Gains
from jaxauv.simulate import simulate_batch
from jaxauv.tune import make_batch, pump_activity, verify

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
# one definition of the filter option
from tune_targets import (command_filter_arg, hold_arg, load, rate_arg, set_command_filter,  # noqa: E402
                          set_derivative_from_rate, set_hold)


def table4_cases(spec, band_pct=5.0):
    return [(name, scen, targ.with_band(band_pct)) for name, scen, targ in spec.cases]


def with_sensors(cases, *, kalman_q=None, attitude_gain=None, actuation=None, command_filter=None,
                 derivative_from_rate=None, hold=None):
    """The cases with the estimator's parameters, the actuation, the command low-pass, the derivative from
    the rate (a (5,) mask) or the hold mode (a HoldMode) replaced (None keeps it)."""
    out = []
    for name, scen, targ in cases:
        if hold is not None:
            scen = set_hold(scen, hold)
        if derivative_from_rate is not None:
            scen = set_derivative_from_rate(scen, derivative_from_rate)
        if actuation is not None:
            scen = dataclasses.replace(scen, actuation=actuation)
        if command_filter is not None:
            scen = set_command_filter(scen, command_filter)
        s = scen.sensors
        if s is None:
            out.append((name, scen, targ))
            continue
        if kalman_q is not None:
            s = dataclasses.replace(s, kalman=dataclasses.replace(s.kalman, accel_noise_density=jnp.asarray(kalman_q)))
        if attitude_gain is not None:
            s = dataclasses.replace(s, attitude_filter=dataclasses.replace(s.attitude_filter,
                                                                           gain=jnp.asarray(attitude_gain)))
        out.append((name, dataclasses.replace(scen, sensors=s), targ))
    return out


def scaled(gains: Gains, **factors) -> Gains:
    """``scaled(g, D_sway=0.5, N_pitch=0.5)``: multiply single entries."""
    cols = {k: np.asarray(getattr(gains, k)).copy() for k in "PIDN"}
    for key, f in factors.items():
        g, axis = key.split("_")
        cols[g][AXES.index(axis)] *= f
    return Gains(**{k: jnp.asarray(v) for k, v in cols.items()})


def command_activity(gains, batch):
    """(B, 5) RMS change of each axis's command per period over the pump window [% of full command].

    The command is what the switching logic is fed: the PID output, after the low-pass where there is
    one.  The same measure as the pumps' (full command is 1), so the two read side by side."""
    tr = simulate_batch(batch.vehicles, gains, batch.scenarios, keys=batch.keys, in_axes=(0, None, 0))
    return np.asarray(jax.vmap(lambda t, c: pump_activity(t, c, 1.0))(tr.t, tr.command))


def mixer_offline(gains, batch):
    """(c) The mixer alone: the commands one closed-loop run produced, fed again through the switching
    logic with ``actuation`` thrust (flow = sqrt of the demand, the shipped loop) and flow (linear).
    Returns {actuation: worst pump's median activity of the *demanded* flow [%]} for the same command
    sequences (the delivered flow is the pumps' lagged response to it), and the run's own demanded
    flow's figure (``run``, equal to ``thrust``: the check that the replay is the loop's mixer)."""
    import jax

    from jaxauv.jets import axis_flows_squared, mix
    tr = simulate_batch(batch.vehicles, gains, batch.scenarios, keys=batch.keys, in_axes=(0, None, 0))
    veh = jax.tree.map(lambda x: x[0], batch.vehicles)
    table, qmax = veh.switching_table, veh.pumps.max_flow
    activity = jax.vmap(lambda t, q: pump_activity(t, q, qmax))  # (B, 7) per member
    out = {}
    for act in ("thrust", "flow"):
        flows = jax.vmap(jax.vmap(lambda c: mix(axis_flows_squared(table, c, qmax, actuation=act), qmax,
                                                mixer="desaturate")))(tr.command)
        out[act] = round(float(np.max(np.median(np.asarray(activity(tr.t, flows)), axis=0))), 2)
    out["run"] = round(float(np.max(np.median(np.asarray(activity(tr.t, tr.flows)), axis=0))), 2)
    return out


def perfect_targets(gains, t10_cases, t4_cases, plants, command_filter=None, derivative_from_rate=None, hold=None):
    """The perfect-sensing figures on the paper vehicle, 2 % band: Table X pitch and yaw steps, Table IV sets."""
    row = {}
    for key, cases in (("X", t10_cases), ("IV", t4_cases)):
        cases = [(n, dataclasses.replace(s, sensors=None), t.with_band(2.0)) for n, s, t in cases]
        rep = verify(gains, make_batch(with_sensors(cases, command_filter=command_filter, hold=hold,
                                                    derivative_from_rate=derivative_from_rate), plants[:1], [0]))
        row[f"perfect_{key}_meeting"] = [int(np.sum(rep.meets)), int(rep.meets.size)]
        for i, (case, _, _) in enumerate(rep.labels):
            for k, axis in enumerate(AXES):
                if np.isfinite(rep.overshoot_pct[i, k]):
                    ts = rep.settling_time_s[i, k]
                    row[f"perfect {case} {axis}"] = [None if not np.isfinite(ts) else round(float(ts), 2),
                                                     round(float(rep.overshoot_pct[i, k]), 2)]
        if key == "IV":
            row["perfect_IV_wall_contact"] = bool(np.any(rep.wall_contact))
    return row


def evaluate(gains, cases, plants, seeds, with_commands=False):
    batch = make_batch(cases, plants[:1], seeds)
    rep = verify(gains, batch)
    pump = np.median(rep.pump_activity_pct, axis=0)  # per pump, median over members
    row = {"worst_pump_pct": float(np.max(pump)), "pump_pct": [round(float(x), 2) for x in pump],
           "members_meeting": [int(np.sum(rep.meets)), int(rep.meets.size)]}
    ts = np.where(np.isnan(rep.settling_time_s), np.inf, rep.settling_time_s)
    stepped = np.isfinite(rep.overshoot_pct)
    for k, axis in enumerate(AXES):
        if np.any(stepped[:, k]):
            m = float(np.median(ts[stepped[:, k], k]))
            row[f"{axis}_settle_s"] = None if not np.isfinite(m) else round(m, 2)
            row[f"{axis}_os_pct"] = round(float(np.median(rep.overshoot_pct[stepped[:, k], k])), 2)
    if with_commands:
        row["command_pct"] = dict(zip(AXES, np.round(np.median(command_activity(gains, batch), axis=0), 3).tolist()))
        row["same_commands_through_mixer"] = mixer_offline(gains, batch)
    return row


#: what the search moves: multiplicative factors on these gains, and the low-pass per axis group
SEARCH_GAINS = tuple(f"{g}_{a}" for a in ("yaw", "heave", "sway", "pitch") for g in "PIDN" if (g, a) != ("I", "heave"))
SEARCH_TAUS = {"tau_lateral": ("sway", "heave"), "tau_pitch": ("pitch",), "tau_yaw": ("yaw",)}


def search_score(gains, taus, cases, t10, t4, plants, seeds, pump_target=3.0, settle_weight=1.0):
    """(score, figures) of one gain set and low-pass on the hard logic; score 0 is every target met.

    The sum of ``HardReport.excess`` over the perfect-sensing Table X and Table IV runs on the paper
    vehicle (2 % band), the sensors-on Table IV runs (5 % band, divided by the seed count) and each
    pump's relative excess over ``pump_target`` (median over the members); the settle parts are
    weighted by ``settle_weight`` (large: keep the settle targets, then quieten the pumps)."""
    sens = with_sensors(cases, command_filter=taus)
    rep = verify(gains, make_batch(sens, plants[:1], seeds))
    pump = np.median(rep.pump_activity_pct, axis=0)
    parts = {"IV sensors": rep.excess() / len(seeds),
             "pumps": float(np.sum(np.maximum(pump - pump_target, 0.0) / pump_target))}
    for name, spec in (("X perfect", t10), ("IV perfect", t4)):
        perf = [(n, dataclasses.replace(sc, sensors=None), t.with_band(2.0)) for n, sc, t in spec.cases]
        parts[name] = verify(gains, make_batch(with_sensors(perf, command_filter=taus), plants[:1], [0])).excess()
    total = parts["pumps"] + settle_weight * sum(v for k, v in parts.items() if k != "pumps")
    return total, {"pump_pct": [round(float(x), 2) for x in pump], **{k: round(v, 3) for k, v in parts.items()}}


def search(base, tau0, score, sweeps=3, factor=1.5, period=0.1, progress=print):
    """Coordinate search over SEARCH_GAINS and SEARCH_TAUS: each coordinate times ``factor`` and
    divided by it, the first that lowers ``score(gains, taus) -> (value, figures)`` kept; the factor
    shrinks to its square root after a sweep that moved nothing.  N is held to N Ts <= 1.8
    (``period`` Ts [s]: the derivative filter's range, with margin).
    Returns (gains, taus (5,), value, history of the improvements)."""
    x = {k: 1.0 for k in SEARCH_GAINS}
    tau = {k: float(tau0[AXES.index(v[0])]) for k, v in SEARCH_TAUS.items()}

    def build(x, tau):
        g = scaled(base, **x)
        n = np.minimum(np.asarray(g.N), 1.8 / period)
        g = Gains(P=g.P, I=g.I, D=g.D, N=jnp.asarray(n, g.N.dtype))
        t = list(tau0)
        for k, axes in SEARCH_TAUS.items():
            for a in axes:
                t[AXES.index(a)] = tau[k]
        return g, tuple(float(v) for v in t)

    best, parts = score(*build(x, tau))
    history = [{"score": best, **parts, "x": dict(x), "tau": dict(tau)}]
    evaluations = 1
    progress(json.dumps(history[-1]))
    for _ in range(sweeps):
        moved = False
        for key in (*SEARCH_GAINS, *SEARCH_TAUS):
            for f in (factor, 1.0 / factor):
                xt, tt = dict(x), dict(tau)
                (xt if key in xt else tt)[key] *= f
                sc, parts = score(*build(xt, tt))
                evaluations += 1
                if sc < best - 1e-6:
                    best, x, tau, moved = sc, xt, tt, True
                    history.append({"score": best, **parts, "x": dict(x), "tau": dict(tau), "evaluation": evaluations})
                    progress(json.dumps(history[-1]))
                    break
        if not moved:
            factor = factor ** 0.5
    g, t = build(x, tau)
    return g, t, best, history


def variants(base):
    """(lever, label, gains, overrides of the sensors, the actuation or the command low-pass)."""
    yield "base", "base", base, {}
    for axis in ("surge", "sway", "heave", "pitch", "yaw"):
        for f in (0.5, 0.25) + ((0.1,) if axis == "surge" else ()):
            yield "a: N", f"N_{axis} x{f}", scaled(base, **{f"N_{axis}": f}), {}
        yield "a: D", f"D_{axis} x0.5", scaled(base, **{f"D_{axis}": 0.5}), {}
    yield "a: N", "N all x0.5", scaled(base, N_sway=0.5, N_heave=0.5, N_pitch=0.5, N_yaw=0.5), {}
    yield "a: N", "N all x0.25", scaled(base, N_sway=0.25, N_heave=0.25, N_pitch=0.25, N_yaw=0.25), {}
    quiet = scaled(base, N_surge=0.1, N_sway=0.5, N_heave=0.5, N_pitch=0.5, N_yaw=0.5)
    yield "a: N", "N_surge x0.1 others x0.5", quiet, {}
    yield "a+b", "N_surge x0.1 others x0.5 q 0.002 K 0.02", quiet, {"kalman_q": 0.002, "attitude_gain": 0.02}
    yield "a+b", "N_surge x0.1 q 0.002 K 0.02", scaled(base, N_surge=0.1), {"kalman_q": 0.002, "attitude_gain": 0.02}
    for n in (0.25, 0.1):
        g = scaled(base, N_surge=0.05, N_sway=n, N_heave=n, N_pitch=n, N_yaw=n)
        for q, k in ((0.002, 0.02), (0.001, 0.01), (0.0005, 0.005)):
            yield "a+b", f"N_surge x0.05 others x{n} q {q} K {k}", g, {"kalman_q": q, "attitude_gain": k}
    yield "c: mixer", "actuation flow", base, {"actuation": "flow"}
    for q in (0.01, 0.005, 0.002):
        yield "b: kalman q", f"q = {q} m/s^2/sqrt(Hz)", base, {"kalman_q": q}
    for k in (0.05, 0.02):
        yield "b: attitude K", f"attitude gain {k}", base, {"attitude_gain": k}
    for tau in (0.1, 0.2, 0.3, 0.5, 0.8):
        yield "f: low-pass", f"tau {tau} s", base, {"command_filter": tau}
    # per axis (surge, sway, heave, pitch, yaw): the slow lateral loops take more lag than pitch and yaw
    for taus in ((1.0, 0.1, 0.1, 0.1, 0.1), (0.5, 0.5, 0.5, 0.2, 0.2), (0.5, 0.3, 0.3, 0.2, 0.3),
                 (1.0, 0.5, 0.5, 0.3, 0.3), (1.0, 0.3, 0.3, 0.1, 0.2), (0.5, 0.8, 0.8, 0.3, 0.5)):
        yield "f: low-pass", "tau " + "/".join(f"{x:g}" for x in taus) + " s", base, {"command_filter": taus}
    # the derivative from the measured rate: N is now a low-pass on a rate (no differencing noise to roll off)
    rate = (False, True, True, True, True)
    yield "r: rate", "rate", base, {"derivative_from_rate": rate}
    for n in (0.5, 0.25, 0.1):
        g = scaled(base, N_sway=n, N_heave=n, N_pitch=n, N_yaw=n)
        yield "r: rate", f"rate + N x{n}", g, {"derivative_from_rate": rate}
        yield "r+f", f"rate + N x{n} + tau 1/0.1/0.1/0.1/0.1 s", g, {"derivative_from_rate": rate,
                                                                  "command_filter": (1.0, 0.1, 0.1, 0.1, 0.1)}
    yield "r+f", "rate + tau 1/0.1/0.1/0.1/0.1 s", base, {"derivative_from_rate": rate,
                                                         "command_filter": (1.0, 0.1, 0.1, 0.1, 0.1)}
    # with the rate form the angle estimate feeds only the P paths: a slower attitude filter (and Kalman q)
    # quietens those without touching the derivative
    chosen = (1.0, 0.1, 0.1, 0.1, 0.1)
    for n in (0.5, 0.25, 0.1):
        g = scaled(base, N_sway=n, N_heave=n, N_pitch=n, N_yaw=n)
        for q, k in ((None, 0.02), (0.002, 0.02), (0.002, 0.01)):
            label = f"rate + N x{n}" + ("" if q is None else f" + q {q}") + f" + K {k}"
            est = {"attitude_gain": k, **({} if q is None else {"kalman_q": q})}
            yield "r+b", label, g, {"derivative_from_rate": rate, **est}
            yield "r+b+f", label + " + tau 1/0.1/0.1/0.1/0.1 s", g, {"derivative_from_rate": rate,
                                                                     "command_filter": chosen, **est}


#: (h) the hold mode on top of the rate form on sway, pitch, yaw and the chosen low-pass: ``tune_targets.py --hold``
#: specifications (bands and release bands in m/s, m, m, deg, deg)
HOLD_VARIANTS = (
    ("tau only (scale 1)", "band=0/0.0015/0.001/0.15/0.1,release=0/0.006/0.004/0.45/0.3,dwell=2,tau=0.3,efilter=1"),
    ("raw error + wide bands", "band=0/0.004/0.004/0.3/0.3,release=0/0.01/0.01/0.6/0.6,dwell=1,tau=0.3,scale=0.5"),
    ("heave as the rest", "band=0/0.0015/0.0015/0.15/0.08,release=0/0.006/0.006/0.45/0.4,dwell=1,tau=0.3,"
                          "scale=0.5,efilter=1"),
    ("heave band 1 mm + dwell 2 s", "band=0/0.0015/0.001/0.15/0.08,release=0/0.006/0.004/0.45/0.4,dwell=2,tau=0.3,"
                                   "scale=0.5,efilter=1"),
    ("heave scale 0.3", "band=0/0.0015/0.001/0.15/0.1,release=0/0.006/0.004/0.45/0.3,dwell=2,"
                        "tau=0/0.3/0.3/0.3/0.3,scale=1/0.5/0.3/0.5/0.6,efilter=1"),
    ("yaw scale 0.3", "band=0/0.0015/0.001/0.15/0.08,release=0/0.006/0.004/0.45/0.4,dwell=2,"
                      "tau=0/0.3/0.3/0.3/0.3,scale=1/0.5/0.5/0.5/0.3,efilter=1"),
    ("heave tau 0.5 + yaw scale 0.6", "band=0/0.0015/0.001/0.15/0.1,release=0/0.006/0.004/0.45/0.3,dwell=2,"
                                     "tau=0/0.3/0.5/0.3/0.3,scale=1/0.5/0.5/0.5/0.6,efilter=1"),
    ("sway and heave tau 0.5", "band=0/0.0015/0.001/0.15/0.1,release=0/0.006/0.004/0.45/0.3,dwell=2,"
                                    "tau=0/0.5/0.5/0.3/0.3,scale=1/0.5/0.5/0.5/0.5,efilter=1"),
    ("sway and heave tau 0.5 + dwell 3 s", "band=0/0.0015/0.001/0.15/0.1,release=0/0.006/0.004/0.45/0.3,dwell=3,"
                                       "tau=0/0.5/0.5/0.3/0.3,scale=1/0.5/0.5/0.5/0.5,efilter=1"),
    ("sway and heave tau 0.5 + error filter 2 s", "band=0/0.0015/0.001/0.15/0.1,release=0/0.006/0.004/0.45/0.3,"
                                              "dwell=2,tau=0/0.5/0.5/0.3/0.3,scale=1/0.5/0.5/0.5/0.5,efilter=2"),
    ("the same + sway and heave tau 0.7 (recommended)", "band=0/0.0015/0.001/0.15/0.1,release=0/0.006/0.004/0.45/0.3,"
                                                         "dwell=2,tau=0/0.7/0.7/0.3/0.3,scale=1/0.5/0.5/0.5/0.5,efilter=2"),
)


def hold_variants(base):
    rate = (False, True, False, True, True)
    chosen = (1.0, 0.1, 0.1, 0.1, 0.1)
    yield "h: hold", "rate sway/pitch/yaw + tau 1/0.1/0.1/0.1/0.1 (no hold)", base, {
        "derivative_from_rate": rate, "command_filter": chosen}
    for label, spec in HOLD_VARIANTS:
        yield "h: hold", label, base, {"derivative_from_rate": rate, "command_filter": chosen, "hold": hold_arg(spec)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", default="recommended")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--first-seed", type=int, default=10)
    ap.add_argument("--only", default=None, help="comma-separated labels to run (default all)")
    ap.add_argument("--levers", default=None, help="comma-separated lever letters to run, e.g. f (default all)")
    ap.add_argument("--commands", action="store_true", help="also the per-axis command activity (slower)")
    ap.add_argument("--perfect", action="store_true", help="also the perfect-sensing targets of each variant")
    ap.add_argument("--command-filter", type=command_filter_arg, default=None,
                    help="command low-pass [s] on every variant that sets none, one or five (AXES order)")
    ap.add_argument("--derivative-from-rate", type=rate_arg, default=None,
                    help="the derivative from the measured rate (true or comma-separated axes) on every variant "
                         "that sets none, and on --search")
    ap.add_argument("--hold", type=hold_arg, default=None,
                    help="the controller's hold mode on every variant and on --search (tune_targets.py --hold)")
    ap.add_argument("--search", type=int, default=0, metavar="SWEEPS",
                    help="instead of the lever table: a coordinate search on the hard logic from --gains and "
                         "--command-filter over SEARCH_GAINS and SEARCH_TAUS, SWEEPS sweeps")
    ap.add_argument("--out", help="with --search: write the gains found here")
    ap.add_argument("--settle-weight", type=float, default=1.0,
                    help="with --search: weight of the settle excess against the pumps' (100: keep the targets)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    gains = io.recommended_gains() if args.gains == "recommended" else io.load_gains(args.gains)
    rate = args.derivative_from_rate
    spec = load("table4_robust.toml", args.command_filter, rate, args.hold)
    cases = table4_cases(spec)
    t10 = load("table10.toml", args.command_filter, rate, args.hold)
    t4 = load("table4_perfect.toml", args.command_filter, rate, args.hold)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    if args.search:
        cf = args.command_filter if args.command_filter is not None else 0.0
        tau0 = tuple(cf) if isinstance(cf, tuple) else (cf,) * 5
        def score(g, taus):
            return search_score(g, taus, cases, t10, t4, spec.plants, seeds, settle_weight=args.settle_weight)
        g, taus, value, history = search(gains, tau0, score, sweeps=args.search,
                                         period=float(np.asarray(spec.scenario.control_period)))
        if args.out:
            io.save_gains(g, args.out)
        print(json.dumps({"score": value, "command_filter_s": taus, "gains": g.to_dict(),
                          "derivative_from_rate": [a for a, on in zip(AXES, rate or ()) if on],
                          "improvements": history}))
        return
    only = None if args.only is None else set(args.only.split(","))
    levers = None if args.levers is None else set(args.levers.split(","))
    rows = []
    for lever, label, g, sens in (*variants(gains), *hold_variants(gains)):
        if only is not None and label not in only:
            continue
        if levers is not None and lever != "base" and not levers & set(lever.split(":")[0].split("+")):
            continue
        row = {"lever": lever, "variant": label,
               **evaluate(g, with_sensors(cases, **sens), spec.plants, seeds, with_commands=args.commands)}
        if args.perfect:
            row.update(perfect_targets(g, t10.cases, t4.cases, t10.plants, sens.get("command_filter"),
                                       sens.get("derivative_from_rate"), sens.get("hold")))
        rows.append(row)
        if not args.json:
            print(json.dumps(row), flush=True)
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
