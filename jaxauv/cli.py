"""Command line: ``jaxauv simulate | evaluate | openloop | jets``.

Bad input exits with status 2 and one line ``jaxauv: error: FILE: KEY: what``;
nothing is written unless every output is ready and finite.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import warnings
from importlib import resources

import numpy as np

from .jets import AXES

EXIT_BAD_INPUT = 2
EXIT_NONFINITE = 3


class _Fail(Exception):
    def __init__(self, message, code=EXIT_BAD_INPUT):
        super().__init__(message)
        self.code = code


def _builtin_scenario_path():
    return resources.files("jaxauv") / "data" / "table4_set1.toml"


def _load(args):
    from . import io

    path = args.scenario or _builtin_scenario_path()
    vehicle, scenario, seed = io.load_scenario_with_seed(path)
    gains = _gains(args.gains, float(np.asarray(scenario.control_period)))
    args.seed_value = seed
    return vehicle, scenario, gains, str(path)


def _run(vehicle, scenario, gains, seed=0):
    import jax

    from .simulate import simulate

    traj = simulate(vehicle, gains, scenario, key=jax.random.key(seed))
    for name in ("eta", "nu", "flows", "pump_flows"):
        if not np.all(np.isfinite(np.asarray(getattr(traj, name)))):
            raise _Fail(f"simulation produced non-finite {name}; nothing written", EXIT_NONFINITE)
    return traj


def _metrics(traj, vehicle=None, band_pct=2.0):
    from .evaluate import run_metrics

    max_flow = None if vehicle is None else float(np.asarray(vehicle.pumps.max_flow))
    return run_metrics(traj, band_pct=band_pct, max_flow=max_flow)


def cmd_simulate(args):
    from . import io, plotting

    vehicle, scenario, gains, path = _load(args)
    traj = _run(vehicle, scenario, gains, args.seed_value)
    # everything is rendered in memory first, so a failure leaves no partial output
    csv_text = io.trajectory_csv(traj)
    metrics_text = json.dumps(_metrics(traj, vehicle), indent=2, allow_nan=False) + "\n"
    title = f"{os.path.basename(path)} ({args.gains or 'recommended'} gains)"
    states_png = plotting.states_figure(traj, title)
    flows_png = plotting.flows_figure(traj, title)
    os.makedirs(args.out, exist_ok=True)
    for name, data in (("trajectory.csv", csv_text), ("metrics.json", metrics_text),
                       ("states.png", states_png), ("flows.png", flows_png)):
        io.atomic_write(os.path.join(args.out, name), data)
    print(f"wrote {args.out}/trajectory.csv, metrics.json, states.png, flows.png")


def cmd_evaluate(args):
    vehicle, scenario, gains, _ = _load(args)
    if not (math.isfinite(args.band_pct) and 0 < args.band_pct < 100):
        from .io import ConfigError

        raise ConfigError(f"--band-pct: expected a settling band in (0, 100) %, got {args.band_pct}")
    metrics = _metrics(_run(vehicle, scenario, gains, args.seed_value), vehicle, args.band_pct)
    if args.json:
        print(json.dumps(metrics, allow_nan=False))
        return
    print(f"{'axis':6s} {'rise_s':>8s} {'settle_s':>9s} {'OS_%':>7s} {'peak':>9s} {'t_peak':>7s} {'e_ss':>9s}"
          f"   (settling in a {args.band_pct:g} % band)")
    for axis, m in metrics.items():
        if axis not in AXES:
            continue
        if m is None:
            print(f"{axis:6s}  (no step)")
            continue
        f = lambda x: "     n/a" if x is None else f"{x:8.3f}"  # noqa: E731
        print(f"{axis:6s} {f(m['rise_time_s'])} {f(m['settling_time_s']):>9s} {f(m['overshoot_pct']):>7s} "
              f"{f(m['peak']):>9s} {f(m['peak_time_s']):>7s} {f(m['steady_state_error']):>9s}")
    print(f"min wall clearance {metrics['min_wall_clearance_m']:.4f} m, wall contact: {metrics['wall_contact']}, "
          f"sonar fixes {100 * metrics['sonar_fix_fraction']:.0f} % of ticks, controller faults "
          f"{metrics['controller_faults']}")
    print("pump activity (RMS flow change per control period, last 20 s) "
          + " ".join(f"J{j + 1} {a:.1f}" for j, a in enumerate(metrics["pump_activity_pct"])) + " % of full flow")


def _gains(name, period):
    """Gains named on the command line (a JSON file, 'paper' or 'recommended'), checked for N Ts."""
    from . import io
    from .pid import check_filter

    if name in (None, "recommended"):
        gains, name = io.recommended_gains(), "recommended"
    elif name == "paper":
        gains = io.paper_gains()
    else:
        gains = io.load_gains(name)
    try:
        check_filter(gains, period)
    except ValueError as exc:
        raise io.ConfigError(f"{name}: N: {exc}") from None
    return gains


class _Progress:
    """One status line on stderr, rewritten in place (a plain line every 10 steps when not a terminal)."""

    def __init__(self, total, stream=None):
        self.total, self.stream = total, stream or sys.stderr
        self.tty = self.stream.isatty()

    def __call__(self, step, loss, metrics, lr):
        parts = []
        if metrics is not None:  # the smooth metrics Adam's loss saw (LM reports its cost only)
            with warnings.catch_warnings():  # axes nobody steps are all-NaN columns
                warnings.simplefilter("ignore", RuntimeWarning)
                os_ = np.nanmax(np.asarray(metrics.overshoot_pct, np.float64), axis=0)
                ts = np.nanmax(np.asarray(metrics.settling_time_s, np.float64), axis=0)
            parts = [f"{a} OS {o:.1f}% Ts {t:.1f}s" for a, o, t in zip(AXES, os_, ts) if np.isfinite(o)]
        width = 24
        done = int(width * (step + 1) / self.total)
        text = (f"[{'#' * done}{'.' * (width - done)}] {step + 1}/{self.total} loss "
                f"{'rejected' if loss is None else f'{loss:.4g}'}"
                + ("" if not math.isfinite(lr) else f" lr {lr:.3g}") + " | " + "; ".join(parts))
        if self.tty:
            print("\r" + text[:160], end="", file=self.stream, flush=True)
            if step + 1 == self.total:
                print(file=self.stream)
        elif step % 10 == 0 or step + 1 == self.total:
            print(text, file=self.stream, flush=True)


def _report_rows(report):
    t = report.targets
    rows = []
    for i, (case, plant, seed) in enumerate(report.labels):
        for k, axis in enumerate(AXES):
            if np.isfinite(report.overshoot_pct[i, k]):
                ts = report.settling_time_s[i, k]
                fin = lambda x: float(x) if np.isfinite(x) else None  # noqa: E731 - no target / never: null
                rows.append({"case": case, "plant": plant, "seed": seed, "axis": axis,
                             "overshoot_pct": float(report.overshoot_pct[i, k]),
                             "overshoot_target_pct": fin(t.overshoot_pct[i, k]),
                             "settling_time_s": fin(ts), "settling_target_s": fin(t.settling_time_s[i, k]),
                             "settling_band_pct": float(report.settling_band_pct[i, k]),
                             "max_pump_activity_pct": float(np.max(report.pump_activity_pct[i])),
                             "meets": bool(report.meets[i])})
    return rows


def _print_report(title, report):
    print(f"{title}: {int(np.sum(report.meets))}/{len(report.meets)} batch members meet their targets "
          f"(hard logic, sensors as in the file; target in brackets)")
    for r in _report_rows(report):
        ts = "never" if r["settling_time_s"] is None else f"{r['settling_time_s']:.2f} s"
        os_t = "" if r["overshoot_target_pct"] is None else f"<= {r['overshoot_target_pct']:g}"
        ts_t = "" if r["settling_target_s"] is None else f"<= {r['settling_target_s']:g}"
        print(f"  {r['case']:20s} {r['plant']:12s} seed {r['seed']!s:4s} {r['axis']:5s} "
              f"OS {r['overshoot_pct']:6.2f} % [{os_t:>7s}]  settle ({r['settling_band_pct']:g} % band) "
              f"{ts:>8s} [{ts_t:>6s}]  {'ok' if r['meets'] else 'MISSED'}")


def cmd_tune(args):
    import jax

    from . import io, plotting
    from .pid import check_filter
    from .simulate import simulate
    from .tune import cma_tune, lm_tune, problem_from_spec, tune

    spec = io.load_tuning(args.scenario)
    period = float(np.asarray(spec.scenario.control_period))
    gains0 = _gains(args.gains, period)
    steps = spec.steps if args.steps is None else args.steps
    method = args.method or spec.method
    if method != "adam" and (args.checkpoint or args.resume):
        raise io.ConfigError(f"--checkpoint: only the adam method writes checkpoints (method {method})")
    gmap, train, verify_batch = problem_from_spec(spec, gains0)
    unit = {"lm": "accepted Levenberg-Marquardt steps", "adam": "Adam steps", "cma": "CMA-ES generations"}[method]
    print(f"tuning {gmap.size} gains ({', '.join(spec.axes)}) over {train.size} rollouts, at most {steps} {unit}",
          file=sys.stderr)
    if method == "lm":
        if spec.loss.aggregate != "mean":
            raise io.ConfigError(f"{args.scenario}: [tuning] aggregate: the lm method needs \"mean\" "
                                 f"(got {spec.loss.aggregate!r}); use --method adam or cma")
        result = lm_tune(gmap, train, spec.loss, steps=steps, verify_batch=verify_batch, check_every=1,
                         stop_at_target=spec.stop_at_target, progress=_Progress(steps))
    elif method == "cma":
        lam = 4 + int(3 * math.log(gmap.size))
        result = cma_tune(gmap, train, spec.loss, max_evaluations=steps * lam, sigma0=0.3, popsize=lam,
                          verify_batch=verify_batch, check_every=1, stop_at_target=spec.stop_at_target)
    else:
        result = tune(gmap, train, spec.loss, steps=steps, learning_rate=spec.learning_rate,
                      clip_norm=spec.clip_norm, verify_batch=verify_batch, check_every=spec.check_every,
                      stop_at_target=spec.stop_at_target,
                      gradient_window=spec.gradient_window_ticks, checkpoint=args.checkpoint, resume=args.resume,
                      progress=_Progress(steps))
    gains = result.gains
    values = np.concatenate([np.asarray(getattr(gains, k)) for k in "PIDN"])
    if not np.all(np.isfinite(values)):
        raise _Fail("tuning produced non-finite gains; nothing written", EXIT_NONFINITE)
    check_filter(gains, period)
    before = result.start_report
    _print_report("before", before)
    _print_report("after", result.report)
    if not result.improved:
        print(f"nothing the {method} search tried verified better than the starting gains on the hard logic: "
              f"writing the starting gains unchanged")
    outputs = {args.out: io.gains_json(gains)}
    if args.plots:
        cases = []
        key = jax.random.key(spec.seed)
        for name, scen, _ in spec.cases:
            stepped = [k for k in range(len(AXES))
                       if abs(float(np.asarray(scen.setpoint)[k]) - _initial_value(scen, k)) > 1e-9]
            cases.append((name, stepped, simulate(spec.vehicle, gains0, scen, key=key),
                          simulate(spec.vehicle, gains, scen, key=key)))
        outputs[os.path.join(args.plots, "step_responses.png")] = plotting.step_responses_figure(cases)
        outputs[os.path.join(args.plots, "loss.png")] = plotting.loss_figure(result.history)
        summary = {"method": method, "improved": result.improved,
                   "before": _report_rows(before), "after": _report_rows(result.report),
                   "reached": None if result.reached is None else
                   {k: v for k, v in result.reached.items() if k != "theta"},
                   "steps": len(result.history), "free_gains": gmap.names(),
                   "seconds": result.history[-1]["seconds"] if result.history else 0.0}
        outputs[os.path.join(args.plots, "tuning.json")] = json.dumps(summary, indent=2, allow_nan=False) + "\n"
        os.makedirs(args.plots, exist_ok=True)
    for path, data in outputs.items():
        io.atomic_write(path, data)
    print(f"wrote {', '.join(outputs)}")


def _initial_value(scen, k):
    from .sensors import AXIS_STATE

    field, i = AXIS_STATE[k]
    return float(np.asarray(scen.eta0 if field == "eta" else scen.nu0)[i])


def cmd_openloop(args):
    from .openloop import openloop_velocities, TABLE_V
    from .vehicle import paper_vehicle

    vehicle = paper_vehicle(args.coefficients)
    vel = np.asarray(openloop_velocities(vehicle), np.float64)
    out = {"surge_mps": vel[0], "sway_mps": vel[1], "heave_mps": vel[2],
           "pitch_dps": math.degrees(vel[3]), "yaw_dps": math.degrees(vel[4])}
    if args.json:
        print(json.dumps({k: float(v) for k, v in out.items()}, allow_nan=False))
        return
    paper = np.asarray(TABLE_V, np.float64)
    paper = [paper[0], paper[1], paper[2], math.degrees(paper[3]), math.degrees(paper[4])]
    print(f"{'axis':10s} {'model':>9s} {'Table V':>9s} {'error':>8s}")
    for (k, v), p in zip(out.items(), paper):
        print(f"{k:10s} {v:9.4f} {p:9.4f} {100 * (v / p - 1):+7.2f}%")


def cmd_jets(args):
    from .jets import ROWS
    from .vehicle import paper_vehicle

    table = np.asarray(paper_vehicle().switching_table, np.float64)
    if args.json:
        print(json.dumps({row: [round(float(x), 6) for x in table[i]] for i, row in enumerate(ROWS)}))
        return
    print("row   " + " ".join(f"{'J' + str(i + 1):>6s}" for i in range(7)))
    for i, row in enumerate(ROWS):
        print(f"{row:5s} " + " ".join(f"{x:6.3f}" for x in table[i]))


def cmd_identify(args):
    import jax

    from . import identify, io
    from .vehicle import COEFFICIENT_SETS, paper_vehicle

    if args.coefficients not in COEFFICIENT_SETS:
        raise io.ConfigError(f"--coefficients: unknown set {args.coefficients!r} "
                             f"(choose {', '.join(COEFFICIENT_SETS)})")
    if not all(math.isfinite(c) for c in args.current_mps):
        raise io.ConfigError(f"--current-mps: must be finite, got {args.current_mps}")
    if args.window_s is not None and not (math.isfinite(args.window_s) and args.window_s > 0):
        raise io.ConfigError(f"--window-s: must be finite and > 0, got {args.window_s}")
    logs = [io.read_trajectory_csv(path) for path in args.log]
    options = {} if args.window_s is None else {"window_s": args.window_s}
    with jax.enable_x64(True):  # identification runs in float64 (DESIGN s8)
        try:
            values, info = identify.fit_coefficients(logs, paper_vehicle(args.coefficients), geometry=args.geometry,
                                                     current=args.current_mps, sources=args.log, **options)
        except ValueError as exc:  # names the log and the column
            raise io.ConfigError(str(exc).splitlines()[0]) from None
    if not all(math.isfinite(v) for v in values.values()):
        raise _Fail("identification produced non-finite coefficients; nothing written", EXIT_NONFINITE)
    io.atomic_write(args.out, json.dumps(values, indent=2, allow_nan=False) + "\n")
    print(identify.format_report(values, info))
    print(f"wrote {args.out} (paste its keys into a scenario's [vehicle] section)")


def build_parser():
    p = argparse.ArgumentParser(prog="jaxauv", description="Differentiable simulator of the in-pipe AUV.")
    sub = p.add_subparsers(dest="command", required=True)
    for name, helptext in (("simulate", "run a scenario and write CSV, metrics and figures"),
                           ("evaluate", "run a scenario and print its step metrics")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("--scenario", help="scenario TOML (default: built-in Table IV set 1)")
        s.add_argument("--gains", help="gains JSON, 'paper' (Table VI) or 'recommended' (default)")
        if name == "simulate":
            s.add_argument("--out", required=True, help="output directory")
        else:
            s.add_argument("--json", action="store_true")
            s.add_argument("--band-pct", type=float, default=2.0,
                           help="settling band, %% of the step (default 2, MATLAB's)")
    s = sub.add_parser("tune", help="tune PID gains through the closed loop (LM, Adam or CMA-ES), verify on the hard logic")
    s.add_argument("--scenario", required=True, help="tuning TOML: a scenario plus [targets], [tuning], [[cases]]")
    s.add_argument("--out", required=True, help="gains JSON to write")
    s.add_argument("--gains", help="starting gains: JSON, 'paper' or 'recommended' (default)")
    s.add_argument("--plots", help="directory for step_responses.png, loss.png and tuning.json")
    s.add_argument("--steps", type=int, help="optimiser steps (default: [tuning] steps): accepted steps for lm, "
                   "generations for cma")
    s.add_argument("--method", choices=("lm", "adam", "cma"),
                   help="search: lm (Levenberg-Marquardt on forward-mode Jacobians), adam or cma (CMA-ES) "
                        "(default: [tuning] method, else lm)")
    s.add_argument("--checkpoint", help="checkpoint file (.npz), written every 10 steps")
    s.add_argument("--resume", action="store_true", help="continue from --checkpoint if it exists")
    s = sub.add_parser("openloop", help="steady full-flow velocities (Table V)")
    s.add_argument("--coefficients", default="paper", help="Table II set")
    s.add_argument("--json", action="store_true")
    s = sub.add_parser("jets", help="the switching table derived from the jet geometry (Table III)")
    s.add_argument("--json", action="store_true")
    s = sub.add_parser("identify", help="fit Table II coefficients (and jet geometry) to logged trajectory.csv files")
    s.add_argument("--log", action="append", required=True, help="trajectory.csv to fit (repeat for several)")
    s.add_argument("--out", required=True, help="JSON file for the fitted [vehicle] keys")
    s.add_argument("--coefficients", default="paper", help="Table II set to start from (default paper)")
    s.add_argument("--geometry", action="store_true", help="also fit A_1_m2, A_7_m2, L_J_m")
    s.add_argument("--current-mps", nargs=3, type=float, default=[0.0, 0.0, 0.0], metavar=("X", "Y", "Z"),
                   help="known water current, earth frame (default still water)")
    s.add_argument("--window-s", type=float, help="multiple-shooting window length (default 10 s)")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    from .io import ConfigError

    handlers = {"simulate": cmd_simulate, "evaluate": cmd_evaluate, "openloop": cmd_openloop, "jets": cmd_jets,
                "tune": cmd_tune, "identify": cmd_identify}
    try:
        handlers[args.command](args)
    except _Fail as exc:
        print(f"jaxauv: error: {exc}", file=sys.stderr)
        return exc.code
    except ConfigError as exc:
        print(f"jaxauv: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except ValueError as exc:  # a parameter check that names its field
        where = getattr(args, "scenario", None) or "built-in scenario"
        print(f"jaxauv: error: {where}: {str(exc).splitlines()[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


if __name__ == "__main__":
    sys.exit(main())
