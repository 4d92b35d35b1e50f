"""The hardware path's subcommands: ``jaxauv hil``, ``jaxauv virtual-due``, ``jaxauv deploy``.

``register(sub)`` adds them to the main parser; ``handlers()`` maps their
names to functions.  Nothing here imports pyserial until a command runs.
"""

from __future__ import annotations

import os


def register(sub) -> None:
    s = sub.add_parser("hil", help="run the 10 Hz host loop against a Due (or an emulated one)")
    s.add_argument("--port", required=True, help="serial port, pyserial URL (socket://, spy://) or 'auto' "
                                                 "(the Due's native USB port, 2341:003e)")
    s.add_argument("--scenario", help="scenario TOML (default: built-in Table IV set 1)")
    s.add_argument("--gains", help="gains JSON, 'paper' or 'recommended' (default)")
    s.add_argument("--mode", default="tethered", help="tethered (default) | onboard | paper-hil")
    s.add_argument("--duration", type=float, help="seconds to run (default: the scenario's duration_s)")
    s.add_argument("--out", required=True, help="output directory for trajectory.csv and hil.json")
    s.add_argument("--baud", type=int, default=115200, help="line speed (ignored by the native port; 1200 "
                                                            "is refused)")
    s.add_argument("--lockstep", action="store_true",
                   help="one period per SENSORS frame, for an emulated Due started with --lockstep")
    s.add_argument("--upload-gains", action="store_true", help="onboard mode: send the gains before arming")
    s.add_argument("--realtime", action="store_true", help="run the loop under SCHED_FIFO where permitted (root "
                                                           "or CAP_SYS_NICE); hil.json's 'scheduling' says which")
    s = sub.add_parser("virtual-due", help="an emulated Due on a pty: the firmware's link and failsafe rules "
                                           "with the simulator as its vehicle")
    s.add_argument("--scenario", help="scenario TOML (default: built-in Table IV set 1)")
    s.add_argument("--gains", help="compiled-in default gains of the emulated firmware (default recommended)")
    s.add_argument("--seed", type=int, help="sensor noise seed (default: the scenario's [sensors] seed)")
    s.add_argument("--lockstep", action="store_true", help="advance one control period per command frame")
    s.add_argument("--reset-delay-s", type=float, default=0.2,
                   help="silence after each open, as the programming port's auto-reset (default 0.2 s)")
    s.add_argument("--max-seconds", type=float, help="exit after this long (default: run until killed)")
    s.add_argument("--realtime", action="store_true", help="serve under SCHED_FIFO where permitted, as the real "
                                                           "Due's loop owns its processor")
    s = sub.add_parser("deploy", help="validate gains, upload them to the Due, read them back, optionally save")
    s.add_argument("gains", help="gains JSON")
    s.add_argument("--port", required=True, help="serial port, pyserial URL or 'auto'")
    s.add_argument("--scenario", help="scenario TOML whose [controller] options and period go with the gains")
    s.add_argument("--save", action="store_true", help="persist in the Due's flash (erased by a firmware upload)")
    s.add_argument("--baud", type=int, default=115200, help="line speed (1200 is refused)")


def cmd_hil(args):
    import numpy as np

    from .. import io
    from ..cli import _Fail, _builtin_scenario_path, _gains
    from .host import MODES, HostLoop
    from .link import Link, check_baud, open_port
    from .models import World

    if args.mode not in MODES:
        raise io.ConfigError(f"--mode: {args.mode!r} is not one of {', '.join(MODES)}")
    check_baud(args.baud)  # before anything is loaded or opened
    if args.duration is not None and not (np.isfinite(args.duration) and args.duration > 0):
        raise io.ConfigError(f"--duration: must be finite and > 0, got {args.duration}")
    path = args.scenario or _builtin_scenario_path()
    vehicle, scenario, seed = io.load_scenario_with_seed(path)
    gains = _gains(args.gains, float(np.asarray(scenario.control_period)))
    world = World(vehicle, gains, scenario, seed, where=str(path))
    world.warm_up()  # compile before the port opens: the first period must not be late
    os.makedirs(args.out, exist_ok=True)
    link = Link(open_port(args.port, args.baud))
    try:
        loop = HostLoop(world, link, mode=args.mode, duration=args.duration, out_dir=args.out,
                        lockstep=args.lockstep, port_name=args.port, send_gains=args.upload_gains,
                        realtime=args.realtime)
        try:
            code = loop.run()
        except RuntimeError as exc:
            raise _Fail(f"hil: {exc}", 1) from None
    finally:
        link.close()
    st = loop.stats()
    lat = st["controller_latency_ms"]
    print(f"wrote {args.out}/trajectory.csv, hil.json: {st['periods']} periods, {st['overruns']} overruns, "
          f"latency median {lat['median'] or 0:.2f} ms p99 {lat['p99'] or 0:.2f} ms, "
          f"{st['frames']['rejected']} frames rejected, {len(st['failsafe_events'])} failsafe events")
    if code:
        raise _Fail(f"hil: the run ended in {loop.state}: {loop.transitions[-1]['why']}", code)


def cmd_virtual_due(args):
    from .virtual_due import run

    run(args)


def cmd_deploy(args):
    from .deploy import run
    from .link import check_baud

    check_baud(args.baud)
    run(args)


def handlers() -> dict:
    return {"hil": cmd_hil, "virtual-due": cmd_virtual_due, "deploy": cmd_deploy}
