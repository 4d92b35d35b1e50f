"""``jaxauv robustness``: a Monte Carlo study over an uncertainty file (registered by :func:`register`)."""

from __future__ import annotations

import os
import sys


def register(sub) -> None:
    """Add the ``robustness`` subcommand to the main parser's subparsers."""
    s = sub.add_parser("robustness", help="Monte Carlo over the model's uncertainty: failure probabilities, "
                                          "sensitivities, worst case")
    s.add_argument("--scenario", required=True, help="scenario TOML")
    s.add_argument("--spread", required=True, help="uncertainty TOML ([vehicle.Y_vv], [pumps.gain], ...)")
    s.add_argument("--samples", required=True, type=int, help="samples (base points of a Saltelli design)")
    s.add_argument("--out", required=True, help="output directory (manifest, chunks, summary, figures)")
    s.add_argument("--gains", help="gains JSON, 'paper' (Table VI) or 'recommended' (default)")
    s.add_argument("--chunk", type=int, default=1024,
                   help="runs per chunk (default 1024: a larger batch spreads the scan's per-step overhead)")
    s.add_argument("--resume", action="store_true", help="continue the study in --out, computing missing chunks")
    s.add_argument("--scheduler", help="local, local:W (a Dask LocalCluster of W workers) or tcp://HOST:PORT")
    s.add_argument("--worst-case", action="store_true", help="also search the worst case by gradients")
    s.add_argument("--worst-case-steps", type=int, default=20, help="gradient steps per start (default 20)")
    s.add_argument("--worst-case-pool", type=int, default=32,
                   help="take the starts from the first P Monte Carlo runs (default 32; they count as its rollouts)")
    s.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--host-devices", type=int, default=1,
                   help="XLA CPU devices for the in-process engine, one chunk each at a time (default 1: two "
                        "measured no faster on the 2-core machine, docs/model.md section 16)")
    s.set_defaults(handler=cmd_robustness)


def _host_devices(n: int):
    """On a CPU, ``n`` XLA devices for the in-process engine (before the backend starts; a count the
    user set in XLA_FLAGS wins)."""
    from .._util import request_host_devices
    if n < 1:
        from ..io import ConfigError
        raise ConfigError(f"--host-devices: expected an integer >= 1, got {n}")
    request_host_devices(n)


def cmd_robustness(args) -> None:
    from ..cli import _gains
    from ..io import ConfigError
    from . import report
    from .engines import make_engine
    from .study import run_study, spec_from_files

    if not args.scheduler:
        _host_devices(args.host_devices)  # before anything starts the XLA backend (loading the scenario does)
    if args.samples < 1:
        raise ConfigError(f"--samples: expected an integer >= 1, got {args.samples}")
    if args.chunk < 1:
        raise ConfigError(f"--chunk: expected an integer >= 1, got {args.chunk}")
    from ..io import load_scenario
    _, scenario = load_scenario(args.scenario)  # one-line errors before anything starts
    import numpy as np
    gains = _gains(args.gains, float(np.asarray(scenario.control_period)))
    spec = spec_from_files(args.scenario, args.spread, gains, args.samples, args.chunk)
    from .study import get_study
    get_study(spec)  # parses the spread file: its errors come before any engine starts
    engine = make_engine(args.scheduler)
    try:
        study, merged = run_study(spec, args.out, engine=engine, resume=args.resume, progress=not args.quiet,
                                  log=lambda m: print(m, file=sys.stderr))
        worst = None
        if args.worst_case:
            from .worst import gradient_worst_case
            worst = gradient_worst_case(study, merged, steps=args.worst_case_steps, pool=args.worst_case_pool)
    finally:
        if hasattr(engine, "close"):
            engine.close()
    summary = report.summarise(study, merged, engine=engine.name, worst_case=worst)
    paths = report.write_outputs(args.out, study, merged, summary, figures=not args.no_figures)
    print(report.format_table(summary))
    print("wrote " + ", ".join(os.path.relpath(p, args.out) for p in paths) + f" in {args.out}")
