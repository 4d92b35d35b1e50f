"""Command line: ``jaxauv simulate | evaluate | openloop | jets``.

Bad input exits with status 2 and one line ``jaxauv: error: FILE: KEY: what``;
nothing is written unless every output is ready and finite.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import warnings
from importlib import resources

import numpy as np

from .jets import AXES

EXIT_BAD_INPUT = 2
EXIT_NONFINITE = 3
EXIT_POOR_FIT = 4
"""``identify``: the fit does not explain the logs; nothing is written."""
#: Gain sets a ``--gains`` name (not a file) can choose.
BUILTIN_GAINS = ("recommended", "paper")


class _Fail(Exception):
    def __init__(self, message, code=EXIT_BAD_INPUT):
        super().__init__(message)
        self.code = code


def _builtin_scenario_path():
    return resources.files("jaxauv") / "data" / "table4_set1.toml"


def _load(args):
    from . import io

    path = args.scenario or _builtin_scenario_path()
    vehicle, scenario = io.load_scenario(path)
    gains = _gains(args.gains, float(np.asarray(scenario.control_period)))
    return vehicle, scenario, gains, str(path)


def _run(vehicle, scenario, gains):
    from .simulate import simulate

    # no key: the run draws from the scenario's own [sensors] seed, exactly as the Python API does
    traj = simulate(vehicle, gains, scenario)
    for name in ("eta", "nu", "flows", "pump_flows"):
        if not np.all(np.isfinite(np.asarray(getattr(traj, name)))):
            raise _Fail(f"simulation produced non-finite {name}; nothing written", EXIT_NONFINITE)
    return traj


def _metrics(traj, vehicle=None, band_pct=2.0):
    from .evaluate import contact_warning, run_metrics

    max_flow = None if vehicle is None else float(np.asarray(vehicle.pumps.max_flow))
    metrics = run_metrics(traj, band_pct=band_pct, max_flow=max_flow)
    warning = contact_warning(metrics)
    if warning:
        print(warning, file=sys.stderr)
    return metrics


def cmd_simulate(args):
    from . import io, plotting

    vehicle, scenario, gains, path = _load(args)
    traj = _run(vehicle, scenario, gains)
    # everything is rendered in memory first, so a failure leaves no partial output
    csv_text = io.trajectory_csv(traj, scenario)
    metrics_text = io.json_text(_metrics(traj, vehicle), traj.eta.dtype)
    title = f"{os.path.basename(path)} ({args.gains or 'recommended'} gains)"
    states_png = plotting.states_figure(traj, title, pipe_radius=float(scenario.pipe.radius),
                                        hull_radius=float(vehicle.radius))
    flows_png = plotting.flows_figure(traj, title)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, data in (("trajectory.csv", csv_text), ("metrics.json", metrics_text),
                       ("states.png", states_png), ("flows.png", flows_png)):
        io.atomic_write(out / name, data)
    print(f"wrote {out / 'trajectory.csv'}, metrics.json, states.png, flows.png")


def cmd_evaluate(args):
    from . import io
    from .evaluate import AXIS_UNITS, metric_names

    vehicle, scenario, gains, _ = _load(args)
    if not (math.isfinite(args.band_pct) and 0 < args.band_pct < 100):
        raise io.ConfigError(f"--band-pct: expected a settling band in (0, 100) %, got {args.band_pct}")
    traj = _run(vehicle, scenario, gains)
    metrics = io.json_numbers(_metrics(traj, vehicle, args.band_pct), traj.eta.dtype)
    if args.json:
        print(json.dumps(metrics, allow_nan=False))
        return
    print(f"{'axis':6s} {'unit':4s} {'rise_s':>8s} {'settle_s':>9s} {'OS_%':>7s} {'peak':>10s} {'t_peak_s':>8s} "
          f"{'e_ss':>10s}   (settling in a {args.band_pct:g} % band)")
    for axis, m in metrics.items():
        if axis not in AXES:
            continue
        if m is None:
            print(f"{axis:6s}  (no step)")
            continue
        rise, settle, os_, peak, t_peak, e_ss = (m[k] for k in metric_names(axis))
        unit = AXIS_UNITS[axis][0]
        f = lambda x, w=8: f"{'n/a':>{w}s}" if x is None else f"{x:{w}.3f}"  # noqa: E731
        g = lambda x: f"{'n/a':>10s}" if x is None else f"{x:10.4g}"  # noqa: E731  4 significant digits
        print(f"{axis:6s} {unit:4s} {f(rise)} {f(settle, 9)} {f(os_, 7)} {g(peak)} {f(t_peak)} {g(e_ss)}")
    print(f"min wall clearance {metrics['min_wall_clearance_m']:.4f} m, wall contact: {metrics['wall_contact']}, "
          f"sonar fixes {100 * metrics['sonar_fix_fraction']:.0f} % of ticks, controller faults "
          f"{metrics['controller_faults']}")
    if metrics["wall_contact"]:
        print(f"wall contact from t = {metrics['first_contact_time_s']:.2f} s, peak force "
              f"{metrics['peak_contact_force_n']:.3g} N at the {metrics['contact_place'] or 'wall'}, max penetration "
              f"{1e3 * metrics['max_penetration_m']:.3g} mm")
    print("pump activity (RMS flow change per control period, last 20 s) "
          + " ".join(f"J{j + 1} {a:.1f}" for j, a in enumerate(metrics["pump_activity_pct"])) + " % of full flow")


def _gains(name, period):
    """Gains named on the command line (a JSON file, 'paper' or 'recommended'), checked for N Ts."""
    from . import io
    from ._util import decimal_period
    from .pid import check_filter

    if name in (None, "recommended"):
        gains, name = io.recommended_gains(), "recommended"
    elif name == "paper":
        gains = io.paper_gains()
    elif not os.path.exists(name) and not name.lower().endswith(".json"):
        raise io.ConfigError(f"--gains {name}: no such file, and not a built-in gain set "
                             f"(choose {' or '.join(BUILTIN_GAINS)}, or give a gains JSON file)")
    else:
        gains = io.load_gains(name)
    # the period as the file wrote it: the run's float32 Ts (0.01 * 10 = 0.099999994) would let N Ts = 2,
    # the filter's marginally stable pole, through
    period = float(decimal_period(period))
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
    from .tune import LM_CHECK_EVERY, cma_tune, lm_default_config, lm_tune, problem_from_spec, tune

    if args.resume and not args.checkpoint:
        raise io.ConfigError("--resume: needs --checkpoint F.npz (the file to resume from)")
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
        loss = lm_default_config(spec.loss, train)  # the Jacobian's rollouts coarser; trials and checks exact
        result = lm_tune(gmap, train, loss, steps=steps, verify_batch=verify_batch, check_every=LM_CHECK_EVERY,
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
    outputs = {args.out: io.gains_json(gains, args.out)}
    if args.plots:
        cases = []
        key = jax.random.key(spec.seed)  # the file's seed, as a plain simulate of the file draws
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
        outputs[os.path.join(args.plots, "tuning.json")] = io.json_text(summary)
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
    from .jets import TABLE_III_ROWS, derive_switching_table
    from .vehicle import paper_vehicle

    v = paper_vehicle()
    # all 12 rows of Table III in the paper's order, roll (K) rows included: derived, not padded
    table = derive_switching_table(v.jets, float(v.pumps.max_flow), float(v.rho), rows=TABLE_III_ROWS)
    if args.json:
        print(json.dumps({row: [round(float(x), 6) for x in table[i]] for i, row in enumerate(TABLE_III_ROWS)}))
        return
    print("row   " + " ".join(f"{'J' + str(i + 1):>6s}" for i in range(7)))
    for i, row in enumerate(TABLE_III_ROWS):
        print(f"{row:5s} " + " ".join(f"{x:6.3f}" for x in table[i]))


def cmd_identify(args):
    import jax

    from . import identify, io
    from .vehicle import paper_vehicle

    if args.current_mps is not None and not all(math.isfinite(c) for c in args.current_mps):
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
    print(identify.format_report(values, info))
    problems = identify.fit_problems(info)
    if problems:
        raise _Fail("the fit does not explain the logs, nothing written: " + "; ".join(problems), EXIT_POOR_FIT)
    io.atomic_write(args.out, json.dumps(io.json_numbers(values, np.float64), indent=2, allow_nan=False) + "\n")
    print(f"wrote {args.out} (paste its keys into a scenario's [vehicle] section)")


_EXTRA_HANDLERS = {}  # subcommands registered by their own modules

#: Per command, the options that name outputs: (option, "dir" | "file").  Checked before any work, so a
#: file in the way of --out is a one-line error, not a traceback after a long tune.
OUTPUTS = {"simulate": (("out", "dir"),), "robustness": (("out", "dir"),), "export-c": (("out", "dir"),),
           "pil": (("out", "dir"),), "hil": (("out", "dir"),),
           "tune": (("out", "file"), ("plots", "dir"), ("checkpoint", "file")), "identify": (("out", "file"),)}


def check_outputs(args) -> None:
    """ConfigError naming the option for an output path that cannot be written: an existing path of the
    wrong kind, a file where a folder must be, or (for a file) a folder that does not exist."""
    from .io import ConfigError

    for option, kind in OUTPUTS.get(args.command, ()):
        value = getattr(args, option, None)
        if not value:
            continue
        path = pathlib.Path(value)
        flag = f"--{option} {value}"
        if kind == "dir" and path.exists() and not path.is_dir():
            raise ConfigError(f"{flag}: exists and is not a directory")
        if kind == "file" and path.is_dir():
            raise ConfigError(f"{flag}: is a directory; give a file name")
        parent = path if kind == "dir" else path.parent
        while not parent.exists():  # folders are created; a file on the way is not one
            if kind == "file":
                raise ConfigError(f"{flag}: the directory {parent} does not exist")
            parent = parent.parent
        if not parent.is_dir():
            raise ConfigError(f"{flag}: {parent} is a file, not a directory")
        if not os.access(parent, os.W_OK):
            raise ConfigError(f"{flag}: {parent} is not writable")


def build_parser():
    from .identify import JITTER_FRACTION
    from .vehicle import COEFFICIENT_SETS

    p = argparse.ArgumentParser(prog="jaxauv", description="Differentiable simulator of the in-pipe AUV.")
    sub = p.add_subparsers(dest="command", required=True)
    gains_help = (f"gains JSON file, or a built-in set: {' | '.join(BUILTIN_GAINS)} "
                  "(paper = Table VI as printed; default recommended)")
    for name, helptext in (("simulate", "run a scenario and write CSV, metrics and figures"),
                           ("evaluate", "run a scenario and print its step metrics")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("--scenario", help="scenario TOML (default: built-in Table IV set 1)")
        s.add_argument("--gains", help=gains_help)
        if name == "simulate":
            s.add_argument("--out", required=True,
                           help="output directory (created): trajectory.csv, metrics.json, states.png, flows.png")
        else:
            s.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
            s.add_argument("--band-pct", type=float, default=2.0,
                           help="settling band, %% of the step (default 2, MATLAB's)")
    s = sub.add_parser("tune", help="tune PID gains through the closed loop (LM, Adam or CMA-ES), verify on the hard logic")
    s.add_argument("--scenario", required=True, help="tuning TOML: a scenario plus [targets], [tuning], [[cases]]")
    s.add_argument("--out", required=True, help="gains JSON to write")
    s.add_argument("--gains", help="starting " + gains_help)
    s.add_argument("--plots", help="directory for step_responses.png, loss.png and tuning.json")
    s.add_argument("--steps", type=int, help="optimiser steps (default: [tuning] steps): accepted steps for lm, "
                   "generations for cma")
    s.add_argument("--method", choices=("lm", "adam", "cma"),
                   help="search: lm (Levenberg-Marquardt on forward-mode Jacobians), adam or cma (CMA-ES) "
                        "(default: [tuning] method, else lm)")
    s.add_argument("--checkpoint", help="checkpoint file (.npz), written every 10 steps")
    s.add_argument("--resume", action="store_true", help="continue from --checkpoint if it exists (needs --checkpoint)")
    s = sub.add_parser("openloop", help="steady full-flow velocities (Table V)")
    s.add_argument("--coefficients", default="paper", choices=COEFFICIENT_SETS,
                   help="Table II coefficient set (default paper)")
    s.add_argument("--json", action="store_true", help="print the velocities as one JSON object")
    s = sub.add_parser("jets", help="the switching table derived from the jet geometry (Table III)")
    s.add_argument("--json", action="store_true", help="print the table as one JSON object")
    s = sub.add_parser("identify", help="fit Table II coefficients (and jet geometry) to logged trajectory.csv files",
                       description="Fits on the logged times: sampling jitter up to "
                                   f"{100 * JITTER_FRACTION:g} %% of the median period is accepted, longer gaps "
                                   "end a fit window; non-monotonic time and non-finite values are refused. "
                                   f"A fit that does not explain the logs exits with status {EXIT_POOR_FIT} "
                                   "and writes nothing.")
    s.add_argument("--log", action="append", required=True, help="trajectory.csv to fit (repeat for several)")
    s.add_argument("--out", required=True, help="JSON file for the fitted [vehicle] keys")
    s.add_argument("--coefficients", default="paper", choices=COEFFICIENT_SETS,
                   help="Table II set to start from (default paper)")
    s.add_argument("--geometry", action="store_true", help="also fit A_1_m2, A_7_m2, L_J_m")
    s.add_argument("--current-mps", nargs=3, type=float, default=None, metavar=("X", "Y", "Z"),
                   help="water current, earth frame [m/s], for logs that do not record it (a log's "
                        "'# current_mps' line is used when present; a different value here is an error); "
                        "default still water")
    s.add_argument("--window-s", type=float, help="multiple-shooting window length (default 10 s)")
    from .hil.cli import register as register_hardware  # hil, virtual-due, deploy
    register_hardware(sub)
    from .hil.export_c import register as _register_firmware  # export-c, pil
    _EXTRA_HANDLERS.update(_register_firmware(sub))
    from .robustness.cli import register as register_robustness
    register_robustness(sub)
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    from .io import ConfigError

    handlers = {"simulate": cmd_simulate, "evaluate": cmd_evaluate, "openloop": cmd_openloop, "jets": cmd_jets,
                "tune": cmd_tune, "identify": cmd_identify, **_EXTRA_HANDLERS}
    from .hil.cli import handlers as hardware_handlers
    handlers.update(hardware_handlers())
    try:
        check_outputs(args)
        handlers.get(args.command, getattr(args, "handler", None))(args)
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
    except OSError as exc:  # writing an output failed after the checks (disk full, removed folder)
        print(f"jaxauv: error: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
